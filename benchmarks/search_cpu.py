"""Search speed by CPU time, for comparing two checkouts on a shared machine.

`python -m app bench` measures simulations per second of wall time; on a machine whose cores are shared with
other guests the wall time of the same search varies by 30 % from run to run. This script runs `app.bench`'s
search (its 301-sample history, landing SW->R26, the checkout's default rules and weights, STL term on) and
reports the best of ``--repeats`` runs in simulations per second of this process's CPU time (time.process_time,
which time stolen by other guests does not inflate), one thread for numpy's BLAS and for PyTorch.

It imports ``app`` from the working directory, so it measures whichever checkout it is run in:

    python benchmarks/search_cpu.py                      # this checkout
    (cd OTHER_CHECKOUT && python /path/to/benchmarks/search_cpu.py)

Run the two alternately, twice each, and compare the ratios of one session.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

# One thread everywhere (process_time adds up every thread's time): set before numpy and torch are imported.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"
sys.path.insert(0, str(Path.cwd()))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", nargs="+", default=["goalgail", "bc", "heuristic"])
    parser.add_argument("--simulations", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=5,
                        help="timed searches after the warm-up (0: the warm-up only, for search_instructions.py)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.simulations < 1 or args.repeats < 0:
        parser.error("--simulations must be at least 1 and --repeats at least 0")
    import torch

    torch.set_num_threads(1)
    from app.bench import BENCH_SCENARIO, bench_history
    from app.setup import build_setup
    from planner.search import Search

    history = bench_history()
    rates: dict[str, float] = {}
    for name in args.policy:
        setup = build_setup(BENCH_SCENARIO, name, simulations=args.simulations)
        search = Search(setup.scenario, setup.policy, setup.value, setup.library, setup.rules.rules, setup.config)
        search.run(history, seed=0)  # warm up
        best = 0.0
        for r in range(args.repeats):
            t0 = time.process_time()
            res = search.run(history, seed=r + 1)
            best = max(best, res.simulations / max(time.process_time() - t0, 1e-9))
        rates[name] = best
        if not args.json and args.repeats:
            print(f"{name}: {best:,.0f} simulations per CPU second", flush=True)
    if args.json:
        print(json.dumps({"checkout": str(Path.cwd()), "simulations": args.simulations,
                          "simulations_per_cpu_s": rates}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
