"""Displacement error of the learned policies' 20 s predictions against a constant-velocity extrapolation.

Windows (11 s history, 20 s future, every second) come from held-out scenes: the embedded default set's
``processed_data/test`` days (never trained on, nor used for validation), or ``--data DIR`` (its ``test``
subtree when it has one). For each policy (default: the shipped bc and goalgail weights; ``--policy`` takes
names or checkpoint paths) it prints ADE (mean 3-D displacement over t = 1 .. 20 s, m) and FDE (at 20 s, m),
the same for two constant-velocity baselines (velocity of the last 1 s step, and the mean over the last 3 s,
which is also the models' skip path), and the ratio of the policy's ADE to the better baseline's.

Run: ``python benchmarks/ade.py [--policy bc goalgail ...] [--data DIR] [--json]``.
Target: ratio <= 0.7 for both shipped policies.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from app.setup import cache_dir
from planner.demos.store import default_demos, default_demos_name
from planner.demos.tracks import read_tracks
from planner.demos.windows import make_windows
from planner.learned import load_checkpoint, load_default_checkpoint
from planner.train import evaluate_model, require_goals

TARGET_RATIO = 0.7


def test_root(data: str) -> Path:
    p = Path(data)
    for sub in (p / "processed_data" / "test", p / "test"):
        if sub.is_dir():
            return sub
    return p


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", nargs="+", default=["bc", "goalgail"], help="bc, goalgail or checkpoint paths")
    parser.add_argument("--data", metavar="DIR", help="TrajAir scenes (default: the embedded set's test days)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(2)
    if args.data:
        source = str(test_root(args.data))
        tracks = read_tracks(source)
    else:
        demo = default_demos(cache_dir())
        source = f"{default_demos_name()} test split"
        tracks = demo.tracks("test")
    windows = require_goals(make_windows(tracks))
    rows = {}
    for spec in args.policy:
        ck = load_default_checkpoint(spec) if spec in ("bc", "goalgail") else load_checkpoint(spec)
        rows[spec] = evaluate_model(ck.model, windows)
    if args.json:
        print(json.dumps({"data": source, "windows": len(windows), "policies": rows}))
    else:
        print(f"{len(windows)} held-out windows from {source}")
        print(f"{'policy':<12} {'ADE m':>8} {'FDE m':>8} {'CV ADE m':>9} {'CV FDE m':>9} {'ratio':>6}")
        for spec, r in rows.items():
            cv_key = "cv_chord" if r["cv_chord_ade_m"] <= r["cv_last_step_ade_m"] else "cv_last_step"
            print(f"{spec:<12} {r['model_ade_m']:>8.1f} {r['model_fde_m']:>8.1f} {r[cv_key + '_ade_m']:>9.1f} "
                  f"{r[cv_key + '_fde_m']:>9.1f} {r['ade_ratio_vs_best_cv']:>6.2f}")
        any_row = next(iter(rows.values()))
        print(f"constant velocity from the last 1 s step: ADE {any_row['cv_last_step_ade_m']:.1f} m, "
              f"FDE {any_row['cv_last_step_fde_m']:.1f} m; from the last 3 s: ADE {any_row['cv_chord_ade_m']:.1f} m"
              f", FDE {any_row['cv_chord_fde_m']:.1f} m")
    ok = all(r["ade_ratio_vs_best_cv"] <= TARGET_RATIO for r in rows.values())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
