"""Search cost in instructions (valgrind's callgrind), a count that other guests on the machine do not change.

    python benchmarks/search_instructions.py [--policy goalgail bc] [--searches 2] [CHECKOUT ...]

Wall-clock and even CPU-time rates of the same search vary by 20-30 % from run to run on a shared machine, too much
to compare two commits that differ by a few per cent. This script runs ``benchmarks/search_cpu.py`` (its search:
``app.bench``'s 301-sample history, landing SW->R26, the checkout's default rules and weights, STL term on, 2000
simulations, one thread) under ``valgrind --tool=callgrind`` twice per checkout and policy, once with the warm-up
search only and once with ``--searches`` more, and reports the difference divided by ``--searches``: instructions
per search, with imports, set-up and warm-up cancelled out. Each checkout's code is imported from its own
directory (default: the working directory). Runs go two at a time; one takes about 2.5 minutes here.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

#: ``search_cpu.py``'s search (warm-up seed 0, then seeds 1, 2, ...), run in the checkout being measured.
SEARCH_CPU = Path(__file__).with_name("search_cpu.py")


def instructions(checkout: Path, policy: str, searches: int) -> int:
    """Instructions of one process running the warm-up and ``searches`` more searches in ``checkout``."""
    cmd = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", sys.executable, str(SEARCH_CPU),
           "--policy", policy, "--simulations", "2000", "--repeats", str(searches), "--json"]
    proc = subprocess.run(cmd, cwd=checkout, capture_output=True, text=True, timeout=3600)
    found = re.search(r"Collected\s*:\s*(\d+)", proc.stderr)
    if proc.returncode != 0 or found is None:
        raise RuntimeError(f"valgrind in {checkout} ({policy}, {searches}) failed: {proc.stderr.strip()[-300:]}")
    return int(found.group(1))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkouts", nargs="*", type=Path, default=[Path.cwd()])
    parser.add_argument("--policy", nargs="+", default=["goalgail", "bc"])
    parser.add_argument("--searches", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.searches < 1:
        parser.error("--searches must be at least 1")
    if shutil.which("valgrind") is None:
        print("valgrind is not installed (apt-get install valgrind)", file=sys.stderr)
        return 2
    runs = [(c.resolve(), p, n) for c in args.checkouts for p in args.policy for n in (0, args.searches)]
    with ThreadPoolExecutor(max_workers=min(2, os.cpu_count() or 1)) as pool:
        counts = dict(zip(runs, pool.map(lambda r: instructions(*r), runs), strict=True))
    per_search = {str(c): {p: (counts[(c, p, args.searches)] - counts[(c, p, 0)]) / args.searches
                           for p in args.policy} for c in dict.fromkeys(r[0] for r in runs)}
    if args.json:
        print(json.dumps({"searches": args.searches, "instructions_per_search": per_search}))
    else:
        for checkout, by_policy in per_search.items():
            for policy, n in by_policy.items():
                print(f"{checkout} {policy}: {n / 1e9:.3f} G instructions per search of 2000 simulations")
    return 0


if __name__ == "__main__":
    sys.exit(main())
