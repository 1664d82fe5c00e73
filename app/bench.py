"""`python -m app bench`: search speed, STL scoring speed against rtamt, and tree memory."""

from __future__ import annotations

import sys
import time
import tracemalloc
from collections.abc import Callable

import numpy as np

from app.output import EXIT_OK, print_json
from app.setup import build_setup
from core import airfield
from planner.policy import Policy
from planner.primitives import build_library
from planner.search import Search, SearchConfig
from planner.stl import rtamt_robustness

BENCH_SCENARIO = airfield.DEFAULT_SCENARIO
HISTORY_SAMPLES = 300


def bench_history() -> np.ndarray:
    """A 301-sample flown history for the landing scenario that keeps every goal out of the tree's reach, so
    that every simulation expands a new node (the expensive case): from the south-west start, 15 primitives of
    70 kt S-turns (left 90, right 90, ...) at pattern altitude, about 7 km from the field."""
    lib = build_library()  # the paper's turns: the history stays where it always was, whatever --turns is
    left = lib.index("70kt/0fpm/L90")
    right = lib.index("70kt/0fpm/R90")
    trace = [airfield.start_state(BENCH_SCENARIO.start)[None, :]]
    for k in range(HISTORY_SAMPLES // 20):
        trace.append(lib.rollout_one(trace[-1][-1], left if k % 2 == 0 else right))
    return np.concatenate(trace, axis=0)


def search_rate(policy: Policy | None, history: np.ndarray, simulations: int, repeats: int,
                policy_name: str = "heuristic") -> float:
    setup = build_setup(BENCH_SCENARIO, policy_name, simulations=simulations)
    search = Search(setup.scenario, policy or setup.policy, setup.value, setup.library, setup.rules.rules,
                    setup.config)
    search.run(history, seed=0)  # warm up
    best = 0.0
    for r in range(repeats):
        t0 = time.perf_counter()
        res = search.run(history, seed=r + 1)
        dt = time.perf_counter() - t0
        best = max(best, res.simulations / dt)
    return best


def children_timings(history: np.ndarray, repeats: int) -> dict[str, float]:
    """Scoring all 30 children of the root after a 300-sample history: compiled vs rtamt, and agreement.

    ``stl_children_us`` includes computing the children's signals from their samples; the rtamt timings get the
    signals ready-made."""
    setup = build_setup(BENCH_SCENARIO, "heuristic")
    rule = setup.rules.combined
    assert rule is not None
    kids = setup.library.rollout(history[-1])  # (30, 20, 6)
    summary = rule.summarize(history)
    rule.children(summary, kids)
    t0 = time.perf_counter()
    for _ in range(repeats):
        fast = rule.children(summary, kids)
    fast_us = (time.perf_counter() - t0) / repeats * 1e6
    # The same with the prefix summary rebuilt each time (what the first expansion of a decision costs).
    t0 = time.perf_counter()
    for _ in range(max(repeats // 10, 1)):
        rule.children(rule.summarize(history), kids)
    cold_us = (time.perf_counter() - t0) / max(repeats // 10, 1) * 1e6
    names = rule.compiled.signal_names
    traces = [{n: v for n, v in rule.ruleset.signals(np.concatenate([history, kids[k]], axis=0), names).items()}
              for k in range(kids.shape[0])]
    # rtamt as the authors' code used it: a fresh specification (parse + evaluate) per child, which is also
    # the safe way (a reused specification silently keeps variables left out of a later call) ...
    t0 = time.perf_counter()
    ref = [rtamt_robustness(rule.text, sig) for sig in traces]
    rtamt_us = (time.perf_counter() - t0) * 1e6
    # ... and at its fastest: one parsed specification, evaluated once per child.
    import rtamt

    spec = rtamt.StlDiscreteTimeSpecification(semantics=rtamt.Semantics.STANDARD)
    for n in names:
        spec.declare_var(n, "float")
    spec.spec = rule.text
    spec.parse()
    datasets = []
    for sig in traces:
        data: dict[str, list[float]] = {"time": [float(i) for i in range(len(sig[names[0]]))]}
        data.update({n: sig[n].tolist() for n in names})
        datasets.append(data)
    t0 = time.perf_counter()
    for data in datasets:
        spec.evaluate(data)
    rtamt_eval_us = (time.perf_counter() - t0) * 1e6
    return {
        "stl_children_us": fast_us,
        "stl_children_cold_us": cold_us,
        "rtamt_children_us": rtamt_us,
        "rtamt_children_eval_only_us": rtamt_eval_us,
        "stl_speedup_vs_rtamt": rtamt_us / fast_us,
        "stl_speedup_vs_rtamt_eval_only": rtamt_eval_us / fast_us,
        "stl_max_abs_diff_vs_rtamt": float(np.max(np.abs(np.asarray(ref) - fast))),
    }


def tree_memory_mb(history: np.ndarray, simulations: int) -> float:
    setup = build_setup(BENCH_SCENARIO, "heuristic", simulations=simulations)
    search = Search(setup.scenario, setup.policy, setup.value, setup.library, setup.rules.rules,
                    SearchConfig(simulations=simulations))
    tracemalloc.start()
    res = search.run(history, seed=0)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    del res
    return peak / 2**20


def run_bench(quick: bool = False, progress: Callable[[str], None] | None = None) -> dict[str, object]:
    say = progress or (lambda _msg: None)
    say("flying a landing to get a 300-sample history")
    history = bench_history()
    sims = 500 if quick else 2000
    repeats = 1 if quick else 3
    say(f"search speed: {sims} simulations x {repeats}, landing {BENCH_SCENARIO}, STL term on")
    by_policy = {name: search_rate(None, history, sims, repeats, name)
                 for name in ("heuristic", "uniform", "bc", "goalgail")}
    say("scoring 30 children: compiled evaluator vs rtamt")
    out: dict[str, object] = {
        "scenario": str(BENCH_SCENARIO),
        "history_samples": HISTORY_SAMPLES,
        "mcts_simulations_per_s": by_policy["heuristic"],
        "mcts_simulations_per_s_by_policy": by_policy,
    }
    out.update(children_timings(history, 50 if quick else 300))
    say("tree memory at 10,000 simulations")
    out["tree_10k_simulations_peak_mb"] = tree_memory_mb(history, 2000 if quick else 10_000)
    return out


def bench_command(quick: bool, as_json: bool) -> int:
    """The ``bench`` command: progress on stderr, then one line per figure or the ``--json`` object."""
    out = run_bench(quick=quick, progress=lambda m: print(m, file=sys.stderr, flush=True))
    if as_json:
        print_json(out)
    else:
        for k, v in out.items():
            print(f"{k}: {v}")
    return EXIT_OK
