"""``python -m app evaluate``: run the table's episodes (``app.evaluate``), print the table, write the report
(``app.report``) and the ``--json`` object."""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from app.evaluate import EvaluateOptions, evaluate, summarise
from app.output import EXIT_OK, print_json
from app.report import read_results, write_report
from app.setup import ensure_writable


def run_evaluate(options: EvaluateOptions) -> int:
    """The ``evaluate`` command: the table per cell and planner, totals, the ``--json`` object and the report."""
    from tqdm import tqdm

    if options.report:  # fail now rather than after hours of episodes
        ensure_writable(Path(options.report) / "report.md", "report")
    jobs = options.jobs()
    bar = tqdm(total=len(jobs), desc="episodes", unit="ep", file=sys.stderr, disable=None)

    def progress(done: int, total: int) -> None:
        bar.update(done - bar.n)

    t0 = time.monotonic()
    outcomes = evaluate(options, progress)
    wall_s = time.monotonic() - t0
    bar.close()
    rows = summarise(outcomes)
    traffic = any(o.job.traffic for o in outcomes)
    table = sys.stderr if options.json else sys.stdout  # --json: stdout is the JSON object alone
    print(f"{'planner':<26} {'scenario':<22} {'n':>4} {'success':>8} {'STL score':>10} {'mean rho (m)':>13}"
          + (f" {'lost sep.':>9}" if traffic else ""), file=table)
    for r in rows:
        print(f"{r.planner:<26} {r.scenario:<22} {r.episodes:>4} {r.success_rate:>8.2f} {r.stl_score:>10.2f} "
              f"{r.mean_robustness:>13.1f}" + (f" {r.loss_of_separation_rate:>9.2f}" if traffic else ""), file=table)
    print(f"{len(outcomes)} episodes in {wall_s:.0f} s ({options.sim}, wind {options.wind}"
          + (f", traffic {options.traffic}" if traffic else "") + ")", file=sys.stderr)
    if options.report:
        path = write_report(options.report, options, outcomes, wall_s)
        print(f"report written to {path}", file=sys.stderr)
    if options.json:
        print_json({"cells": [dataclasses.asdict(r) for r in rows if r.scenario != "total"],
                    "totals": [dataclasses.asdict(r) for r in rows if r.scenario == "total"], "wall_s": wall_s})
    return EXIT_OK


def rebuild_report(directory: str) -> int:
    """``evaluate --rebuild DIR``: the report of DIR again, from its results.json (nothing is flown)."""
    options, outcomes, wall_s, command = read_results(directory)
    path = write_report(directory, options, outcomes, wall_s, command)
    print(f"report rebuilt from {len(outcomes)} episodes: {path}", file=sys.stderr)
    return EXIT_OK
