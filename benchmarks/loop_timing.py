"""How promptly the closed loop sends each primitive's setpoints after its boundary, flying over MAVLink.

Runs ``python -m app fly --sim SIM --speedup K --max-steps N --start S --goal G --json --log FILE`` (its own
simulator process), reads the recording and prints, per decision:

- ``lag``: the setpoints' simulation-time stamp minus the nominal boundary (the decision's ``sim_time_s``);
  decision 0 is made on the spot, so its boundary is the moment it is sent and its lag is 0 by definition;
- ``lag@send``: a lower bound, from the wall clock, of how far the vehicle's clock was past the boundary when
  the commands actually went out (a state recorded at wall time p was generated at or before p, and the
  vehicle's clock runs K times the wall clock), which also checks that the stamps are not stale;
- the planning wall time of the decision and the share of the primitive's wall duration (20 s / K) it used.

Then the max and median of each. Exits 1 when any lag (or lag@send) exceeds ``--max-lag`` (0.5 s), when the
flight failed to run, or when fewer than two decisions were recorded.

Run: ``python benchmarks/loop_timing.py --sim kinematic`` and ``python benchmarks/loop_timing.py --sim jsbsim``.
The default scenario NE->R08 keeps flying for 20 decisions (400 s of flight, 40 s of wall time at K = 10).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from logs import topics
from logs.reader import FlightLog, LoggedMessage, read_flight
from planner.primitives import DURATION_S

SETPOINT_COMMANDS = ("MAV_CMD_GUIDED_CHANGE_SPEED", "MAV_CMD_GUIDED_CHANGE_ALTITUDE", "MAV_CMD_GUIDED_CHANGE_HEADING")
MAX_LAG_S = 0.5
#: Wall seconds allowed beyond the flight's nominal duration (simulator start, planning, slow machine).
SLACK_S = 120.0


@dataclass(frozen=True)
class Row:
    """One decision: step, boundary (s since the first), primitive name, lag and lag@send (sim s), planning
    wall time (s), simulations run, and the planning time as a share of the primitive's wall duration."""

    step: int
    t_s: float
    primitive: str
    lag_s: float
    lag_at_send_s: float
    planning_wall_s: float
    simulations: int
    budget_share: float


def vehicle_time_at_least(states: list[LoggedMessage], wall_time_s: float, speedup: float) -> float:
    """Lower bound of the vehicle's simulation time (s) at wall time ``wall_time_s`` (s since the epoch)."""
    w_ns = round(wall_time_s * 1e9)
    bounds = [s.data["sim_time_s"] + speedup * (w_ns - s.publish_time_ns) / 1e9
              for s in states if s.publish_time_ns <= w_ns]
    if not bounds:
        raise ValueError(f"no telemetry recorded before wall time {wall_time_s}")
    return max(bounds)


def setpoints_by_decision(log: FlightLog) -> list[tuple[dict[str, Any], list[dict[str, Any]]]]:
    """Each decision with its setpoint commands (those stamped at one simulation time; the k-th such group
    belongs to decision k, checked by primitive). ValueError when they do not pair up."""
    decisions = log.payloads(topics.PLANNER_DECISION.name)
    groups: list[list[dict[str, Any]]] = []
    for c in log.payloads(topics.LINK_COMMAND.name):
        if c["command"] not in SETPOINT_COMMANDS or "track_s" in c["params"]:  # a tracked primitive's renewals
            continue
        if groups and groups[-1][0]["sim_time_s"] == c["sim_time_s"]:
            groups[-1].append(c)
        else:
            groups.append([c])
    if len(groups) != len(decisions):
        raise ValueError(f"{len(groups)} setpoints for {len(decisions)} decisions")
    for d, cmds in zip(decisions, groups, strict=True):
        if {c["params"].get("primitive") for c in cmds} != {d["primitive"]["index"]}:
            raise ValueError(f"decision {d['step']}: its setpoints carry another primitive")
    return list(zip(decisions, groups, strict=True))


def rows_of(log: FlightLog, speedup: float) -> list[Row]:
    states = log.select(topics.VEHICLE_STATE.name)
    pairs = setpoints_by_decision(log)
    t_first = pairs[0][0]["sim_time_s"] if pairs else 0.0
    wall_per_primitive_s = DURATION_S / speedup
    rows = []
    for d, cmds in pairs:
        boundary = d["sim_time_s"]
        lag = max(c["sim_time_s"] for c in cmds) - boundary
        at_send = max(vehicle_time_at_least(states, c["wall_time_s"], speedup) for c in cmds) - boundary
        rows.append(Row(d["step"], boundary - t_first, d["primitive"]["name"], lag, at_send, d["planning_wall_s"],
                        d["simulations"], d["planning_wall_s"] / wall_per_primitive_s))
    return rows


def fly(args: argparse.Namespace, log_path: Path) -> tuple[int, dict[str, Any] | None, str]:
    """Run the flight; returns its exit code, its JSON line (None if absent) and its stderr."""
    cmd = [sys.executable, "-m", "app", "fly", "--sim", args.sim, "--speedup", repr(args.speedup), "--max-steps",
           str(args.max_steps), "--start", args.start, "--goal", args.goal, "--seed", str(args.seed), "--json",
           "--log", str(log_path)]
    if args.simulations:
        cmd += ["--simulations", str(args.simulations)]
    timeout_s = args.max_steps * DURATION_S / args.speedup + SLACK_S
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return -1, None, f"the flight did not end within {timeout_s:.0f} s of wall time"
    finally:
        if proc.poll() is None:  # kill fly and the simulator it started (its process group)
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5.0)
    lines = out.strip().splitlines()
    try:
        result = json.loads(lines[-1]) if lines else None
    except json.JSONDecodeError:
        result = None
    return proc.returncode, result, err


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sim", choices=("kinematic", "jsbsim"), default="kinematic")
    p.add_argument("--speedup", type=float, default=10.0)
    p.add_argument("--max-steps", type=int, default=20)
    p.add_argument("--start", default="NE")
    p.add_argument("--goal", default="R08")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--simulations", type=int, default=None, help="simulations per decision (fly's default if unset)")
    p.add_argument("--max-lag", type=float, default=MAX_LAG_S, help="largest admissible lag (sim s)")
    p.add_argument("--log", help="keep the recording here (default: a temporary file)")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = p.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        log_path = Path(args.log) if args.log else Path(tmp) / "loop_timing.mcap"
        code, result, err = fly(args, log_path)
        if result is None or code not in (0, 1):
            print(f"the flight failed (exit {code}): {err.strip()[-500:]}", file=sys.stderr)
            return 1
        rows = rows_of(read_flight(log_path), args.speedup)
    if len(rows) < 2:
        print(f"only {len(rows)} decision(s) recorded; nothing to measure", file=sys.stderr)
        return 1

    print(f"{args.sim}, speed-up {args.speedup:g}, {args.start}->{args.goal}: {result['result']} after "
          f"{result['steps']} decisions; late_boundaries {result.get('late_boundaries')}")
    print(f"{'step':>4} {'t (s)':>7} {'primitive':<18} {'lag (s)':>8} {'lag@send':>9} {'plan (ms)':>10} "
          f"{'sims':>5} {'share':>6}")
    for r in rows:
        print(f"{r.step:>4} {r.t_s:>7.1f} {r.primitive:<18} {r.lag_s:>8.3f} {r.lag_at_send_s:>9.3f} "
              f"{r.planning_wall_s * 1e3:>10.1f} {r.simulations:>5} {r.budget_share:>6.1%}")
    later = rows[1:]  # decision 0's lag is 0 by definition
    lags = [r.lag_s for r in later]
    at_send = [r.lag_at_send_s for r in rows]
    plan = [r.planning_wall_s for r in rows]
    summary = {
        "sim": args.sim, "speedup": args.speedup, "scenario": f"{args.start}->{args.goal}",
        "result": result["result"], "decisions": len(rows), "late_boundaries": result.get("late_boundaries"),
        "lag_max_s": max(lags), "lag_median_s": statistics.median(lags),
        "lag_at_send_max_s": max(at_send), "lag_at_send_median_s": statistics.median(at_send),
        "planning_wall_max_s": max(plan), "planning_wall_median_s": statistics.median(plan),
    }
    print(f"lag (decisions >= 1): max {summary['lag_max_s']:.3f} s, median {summary['lag_median_s']:.3f} s; "
          f"lag@send (all): max {summary['lag_at_send_max_s']:.3f} s, median {summary['lag_at_send_median_s']:.3f} s")
    print(f"planning wall time: max {summary['planning_wall_max_s'] * 1e3:.0f} ms, "
          f"median {summary['planning_wall_median_s'] * 1e3:.0f} ms "
          f"(of {DURATION_S / args.speedup * 1e3:.0f} ms per primitive)")
    if len(rows) < args.max_steps:
        print(f"note: the flight ended after {len(rows)} of {args.max_steps} decisions ({result['result']})")
    bad = [r for r in rows if (r.step > 0 and r.lag_s > args.max_lag) or r.lag_at_send_s > args.max_lag]
    if args.json:
        print(json.dumps({**summary, "ok": not bad, "rows": [asdict(r) for r in rows]}))
    if bad:
        print(f"{len(bad)} decision(s) sent their setpoints more than {args.max_lag:g} s after the boundary: "
              f"steps {', '.join(str(r.step) for r in bad)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
