"""``python -m app demos generate --out DIR [--days N] [--seed N] [--json]``: the synthetic KBTP demonstration set.

Writes TrajAir scenes to ``DIR/processed_data/{train,test}`` and ``DIR/manifest.json``, shows progress on stderr
(tqdm) and prints, per default rule, the fraction of the flights it applies to that satisfy it (all flights,
then by intent: compliant ones must satisfy their rules, rule-breaking ones must not).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

from app.output import EXIT_OK, print_json
from planner.demos import store


def format_compliance(demo: store.DemoSet) -> list[str]:
    """Report lines: per rule, the fraction of applicable flights that satisfy it, overall and per intent."""
    lines = [f"{'rule':<14} {'flights':<12} {'n':>5} {'satisfied':>9} {'fraction':>9}"]
    for rule, intent, n, ok, frac in demo.compliance_table():
        lines.append(f"{rule:<14} {intent:<12} {n:>5} {ok:>9} {frac:>9.3f}")
    return lines


@dataclass(frozen=True)
class DemosOptions:
    """What ``demos generate`` was asked: ``out`` the directory, ``days`` and ``seed`` (None: the embedded set's),
    ``json``."""

    out: str
    days: int | None = None
    seed: int | None = None
    json: bool = False


def run_demos(args: DemosOptions) -> int:
    """Entry point of ``demos generate`` (the only demos subcommand)."""
    from tqdm import tqdm

    days = store.DEFAULT_DAYS if args.days is None else args.days
    seed = store.DEFAULT_SEED if args.seed is None else args.seed

    bar = tqdm(total=3 * days, desc="demos (plan, fly, write per day)", unit="day-step", file=sys.stderr,
               disable=None)

    def progress(done: int, total: int) -> None:
        bar.update(done - bar.n)

    try:
        demo = store.generate_demos(args.out, days=days, seed=seed, progress=progress)
    finally:
        bar.close()
    kinds: dict[str, int] = {}
    for f in demo.flights:
        kinds[f.kind] = kinds.get(f.kind, 0) + 1
    samples = sum(f.samples for f in demo.flights)
    print(f"{demo.root}: {days} days (seed {seed}), {len(demo.flights)} flights "
          f"({kinds.get('arrival', 0)} arrivals, {kinds.get('departure', 0)} departures), {samples} samples")
    for line in format_compliance(demo):
        print(line)
    if args.json:
        print_json({
            "out": str(demo.root), "days": days, "seed": seed, "flights": len(demo.flights),
            "arrivals": kinds.get("arrival", 0), "departures": kinds.get("departure", 0), "samples": samples,
            "compliance": [{"rule": c.rule, "intent": c.intent, "flights": c.flights, "satisfied": c.satisfied,
                            "fraction": c.fraction} for c in demo.compliance],
        })
    return EXIT_OK
