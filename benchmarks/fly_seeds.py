"""Fly the default scenario over MAVLink for many seeds and report how often the runway is reached.

    python benchmarks/fly_seeds.py --sim kinematic --seeds 20 --speedup 20 [--workers 2] [--extra "..."]

Each flight is `python -m app fly --sim SIM --seed K --speedup S --json` (its own simulator process); the
table lists result, decisions, flight time and the landing rule's robustness per seed.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def fly(sim: str, seed: int, speedup: float, extra: list[str], logdir: Path) -> dict[str, object]:
    cmd = [sys.executable, "-m", "app", "fly", "--sim", sim, "--seed", str(seed), "--speedup", str(speedup),
           "--json", "--log", str(logdir / f"{sim}-{seed}.mcap"), *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    try:
        out = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        out = {"result": f"error (exit {proc.returncode}): {proc.stderr.strip()[-200:]}"}
    out["seed"] = seed
    out["exit"] = proc.returncode
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sim", choices=("kinematic", "jsbsim"), default="kinematic")
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--speedup", type=float, default=20.0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--extra", default="", help="more fly arguments, e.g. '--start N --goal R08'")
    args = p.parse_args()
    logdir = Path(tempfile.mkdtemp(prefix="fly_seeds_"))
    extra = shlex.split(args.extra)
    with ThreadPoolExecutor(args.workers) as ex:
        rows = list(ex.map(lambda k: fly(args.sim, k, args.speedup, extra, logdir), range(args.seeds)))
    print(f"{'seed':>4} {'result':<14} {'steps':>5} {'sim s':>6} {'robustness':>10} satisfied")
    for r in rows:
        rho = r.get("robustness")
        print(f"{r['seed']:>4} {str(r['result']):<14} {str(r.get('steps', '')):>5} {str(r.get('sim_time_s', '')):>6} "
              f"{(f'{rho:.1f}' if isinstance(rho, float) else '-'):>10} {r.get('satisfied', '')}")
    n = len(rows)
    goal = sum(r["result"] == "goal" for r in rows)
    sat = sum(bool(r.get("satisfied")) for r in rows)
    print(f"{args.sim}: reached the runway in {goal}/{n} seeds ({goal / n:.0%}); rule satisfied in {sat}/{n}; "
          f"logs in {logdir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
