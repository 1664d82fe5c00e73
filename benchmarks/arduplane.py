"""Fly a few cells on ArduPilot's ArduPlane SITL and on the project's simulator, side by side.

    python benchmarks/arduplane.py --sitl PATH/arduplane [--cells R08->N,R26->S,SW->R26,N->R08] [--seeds 5]
                                   [--speedup 10] [--sim kinematic] [--extra "--policy goalgail"] [--json]

Each SITL flight gets a fresh ArduPlane (`-w`, ArduPilot's default plane parameters from `plane.parm` beside
the binary when present, logging off) in a temporary directory on a free port range, at home on the departure
runway's threshold (R26 departures at the 26 threshold facing 252, everything else at the 08 threshold), and is
flown with `python -m app fly --connect URL --seed K`: take-off, repositioning and landing included. The
project's flights are `python -m app fly --sim SIM --seed K`. The table lists, per cell and vehicle: goal reached
(landings: `goal` or `landed`), landed to touchdown, rules satisfied, mean decisions and flight time, the mean
flown path length, and how far each primitive ended from where the planner predicted it (median and 90th
percentile over the flights' primitives, from the logs: /planner/decision's predicted path against
/vehicle/state 20 s later).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from app.replay import flown_trace, primitive_end_errors_m  # noqa: E402
from core import airfield  # noqa: E402
from logs.reader import read_flight  # noqa: E402
from planner.quality import path_length_m  # noqa: E402

DEFAULT_CELLS = "R08->N,R26->S,SW->R26,N->R08"


def _home(start: str) -> str:
    field = f"{airfield.FIELD_ELEVATION_M:.0f}"
    if start == "R26":
        return f"{airfield.THRESHOLD_26_LAT_DEG},{airfield.THRESHOLD_26_LON_DEG},{field},252"
    return f"{airfield.THRESHOLD_08_LAT_DEG},{airfield.THRESHOLD_08_LON_DEG},{field},72"


def _free_instance() -> int:
    for instance in range(11, 200):
        try:
            for port in range(5760 + 10 * instance, 5764 + 10 * instance):
                with socket.socket() as s:
                    s.bind(("127.0.0.1", port))
        except OSError:
            continue
        return instance
    raise SystemExit("no free port range for the SITL")


def _from_log(log: Path) -> tuple[float, list[float]]:
    """The flown path length (km) and each primitive's end error against its prediction (m)."""
    try:
        flight = read_flight(log)
    except Exception:  # a flight that never started has no (readable) log
        return math.nan, []
    return path_length_m(flown_trace(flight)) / 1000.0, primitive_end_errors_m(flight)


def _run(cmd: list[str], timeout_s: float) -> dict[str, Any]:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=REPO)
    try:
        out: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        out = {"result": f"error (exit {proc.returncode}): {proc.stderr.strip()[-200:]}"}
    return out


def fly_sitl(binary: str, cell: str, seed: int, speedup: float, extra: list[str], work: Path) -> dict[str, Any]:
    start, goal = cell.split("->")
    run = work / f"sitl-{start}-{goal}-{seed}"
    run.mkdir()
    (run / "nolog.parm").write_text("LOG_BITMASK 0\n")
    defaults = Path(binary).parent / "plane.parm"
    files = f"{defaults},{run / 'nolog.parm'}" if defaults.exists() else str(run / "nolog.parm")
    instance = _free_instance()
    sitl = subprocess.Popen([binary, "-w", "--model", "plane", "--speedup", str(speedup), "-I", str(instance),
                             "--home", _home(start), "--defaults", files], cwd=run, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    log = run / "flight.mcap"
    try:
        out = _run([sys.executable, "-m", "app", "fly", "--connect", f"tcp:127.0.0.1:{5760 + 10 * instance}",
                    "--start", start, "--goal", goal, "--seed", str(seed), "--json", "--log", str(log), *extra],
                   timeout_s=3600.0)
    finally:
        os.killpg(sitl.pid, signal.SIGTERM)
        sitl.wait(timeout=10.0)
    out["path_km"], out["end_errors_m"] = _from_log(log)
    return out


def fly_own(sim: str, cell: str, seed: int, speedup: float, extra: list[str], work: Path) -> dict[str, Any]:
    start, goal = cell.split("->")
    log = work / f"{sim}-{start}-{goal}-{seed}.mcap"
    out = _run([sys.executable, "-m", "app", "fly", "--sim", sim, "--start", start, "--goal", goal, "--seed",
                str(seed), "--speedup", str(speedup), "--json", "--log", str(log), *extra], timeout_s=3600.0)
    out["path_km"], out["end_errors_m"] = _from_log(log)
    return out


def _mean(rows: list[dict[str, Any]], key: str) -> float:
    values = [float(r[key]) for r in rows if isinstance(r.get(key), int | float)]
    return sum(values) / len(values) if values else math.nan


def _percentile(values: list[float], q: float) -> float:
    return sorted(values)[min(int(q * len(values)), len(values) - 1)] if values else math.nan


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    errors = [e for r in rows for e in r.get("end_errors_m", [])]
    return {"end_error_m_median": _percentile(errors, 0.5), "end_error_m_p90": _percentile(errors, 0.9),
            "flights": len(rows), "goal": sum(r["result"] in ("goal", "landed") for r in rows),
            "landed": sum(r["result"] == "landed" for r in rows),
            "satisfied": sum(bool(r.get("satisfied")) for r in rows), "decisions": _mean(rows, "steps"),
            "sim_s": _mean(rows, "sim_time_s"), "path_km": _mean(rows, "path_km"),
            "results": [r["result"] for r in rows]}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sitl", default=os.environ.get("ARDUPLANE_SITL"), help="the arduplane binary")
    p.add_argument("--cells", default=DEFAULT_CELLS)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--speedup", type=float, default=10.0)
    p.add_argument("--sim", choices=("kinematic", "jsbsim"), default="kinematic")
    p.add_argument("--extra", default="", help="more fly arguments for both, e.g. '--policy heuristic'")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if not args.sitl or not Path(args.sitl).is_file():
        print("benchmarks/arduplane.py: give the ArduPlane SITL binary with --sitl PATH (or $ARDUPLANE_SITL).",
              file=sys.stderr)
        return 2
    binary = str(Path(args.sitl).resolve())  # the SITL runs in its own directory
    extra = shlex.split(args.extra)
    work = Path(tempfile.mkdtemp(prefix="arduplane_bench_"))
    report: dict[str, Any] = {}
    for cell in args.cells.split(","):
        sitl = [fly_sitl(binary, cell, k, args.speedup, extra, work) for k in range(args.seeds)]
        own = [fly_own(args.sim, cell, k, args.speedup, extra, work) for k in range(args.seeds)]
        report[cell] = {"arduplane": summary(sitl), args.sim: summary(own)}
        for name, s in report[cell].items():
            print(f"{cell:<8} {name:<10} goal {s['goal']}/{s['flights']}  landed {s['landed']}  satisfied "
                  f"{s['satisfied']}  decisions {s['decisions']:.1f}  flight {s['sim_s']:.0f} s  path "
                  f"{s['path_km']:.1f} km  primitive end vs prediction {s['end_error_m_median']:.0f} m median "
                  f"{s['end_error_m_p90']:.0f} m p90  {' '.join(s['results'])}", flush=True)
    if args.json:
        print(json.dumps(report))
    print(f"logs in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
