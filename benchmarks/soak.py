"""The soak: closed-loop flights in a row against one simulator process, in-process episodes in one process, and a
flight flooded by a second client; resident memory, threads and open file descriptors sampled (``app.soak``).

    python benchmarks/soak.py [--flights 50] [--episodes 200] [--quick] [--json] [--speedup 50] [--steps 4]
                              [--simulations 50] [--flood-steps 10] [--flood-rate 1000] [--seed 0]

1. ``--flights`` flights against one ``python -m sim`` (kinematic, calm wind, 127.0.0.1, an ephemeral port,
   ``--speedup``): each a forced reboot of the vehicle (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN with ArduPilot's force
   value), then a FlightLoop of ``--steps`` decisions (heuristic prior, ``--simulations`` per decision) over a
   fresh Link in this process. This process and the simulator are sampled after flights 1, N/2 and N.
2. ``--episodes`` in-process episodes in this process (``app.evaluate.run_job``, evaluate's random wind, seeds
   seed+1..), sampled after episodes 1, M/2 and M.
3. The same flight of ``--flood-steps`` decisions twice against the same simulator, the second while
   ``python -m mav.flood`` sends it ``--flood-rate`` messages per wall second of junk, valid-CRC garbage and
   valid messages for other systems from a second TCP connection: boundary lag, late boundaries and outcome side
   by side.

A sample is VmRSS, Threads (/proc/PID/status) and /proc/PID/fd entries, plus the objects this process's garbage
collector tracks, after gc.collect(). Checks (exit 1 when one fails): no flight lost its link or its planner;
threads and descriptors the same at the last sample as at the first, in both processes; from the middle sample to
the last (the first run warms caches and the allocator up), resident memory within ``--rss-noise-mb`` (8 MB: the
drift measured over 80 episodes or 50 flights on this machine is below 0.5 MB, and the allocator keeps what it
got) and gc-tracked objects within 50 + 10 per run (a closed Link that stayed referenced is about 55 objects, a
whole flight about 80; the soak keeps a record of each run, about one object); and the flooded flight has the
quiet flight's result, decisions and late-boundary count, with no answer from the vehicle to the flood.
Reported, not checked: the effective speed-up of every flight (simulation s per wall s; on a busy host the
simulator runs slower than asked, which the loop, timed in simulation time, does not mind) and the simulator's
CPU share. ``--quick`` is 5 flights, 20 episodes and a 4-decision flood; ``--json`` prints one JSON object as the
last line. The simulator and the flood process are stopped by pid at the end, also on Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import statistics
import sys
import time
from types import FrameType
from typing import Any

from app.soak import (
    EpisodeSoak,
    FlightSoak,
    FloodComparison,
    Sample,
    SoakConfig,
    flood_comparison,
    keep_up_warnings,
    soak_episodes,
    soak_flights,
    start_simulator,
    summary,
    to_json,
)
from core.errors import ProjectError

RSS_NOISE_MB = 8.0
#: A run may add this many gc-tracked objects on average from the middle sample on, plus OBJECTS_SLACK.
OBJECTS_PER_RUN = 10
OBJECTS_SLACK = 50
#: Flights whose effective speed-up is below this share of the one asked are named in the report.
KEEP_UP_SHARE = 0.9
#: (what was checked, whether it held)
Checks = list[tuple[str, bool]]


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt  # SIGTERM as Ctrl-C: the context managers stop the child processes


def _fmt(value: float | None, spec: str = ".3f") -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def sample_table(samples: list[Sample], what: str) -> list[str]:
    head = f"{'':<22}" + "".join(f"{what + ' ' + str(s.index):>14}" for s in samples)
    rows = [head]

    def row(name: str, values: list[str]) -> None:
        rows.append(f"{name:<22}" + "".join(f"{v:>14}" for v in values))

    row("this process RSS MB", [f"{s.ours.rss_mb:.1f}" for s in samples])
    row("this process threads", [str(s.ours.threads) for s in samples])
    row("this process fds", [str(s.ours.fds) for s in samples])
    row("gc-tracked objects", [str(s.objects) for s in samples])
    if all(s.sim is not None for s in samples):
        row("simulator RSS MB", [f"{s.sim.rss_mb:.1f}" for s in samples if s.sim is not None])
        row("simulator threads", [str(s.sim.threads) for s in samples if s.sim is not None])
        row("simulator fds", [str(s.sim.fds) for s in samples if s.sim is not None])
    return rows


def sample_checks(samples: list[Sample], runs_from_mid: int, rss_noise_mb: float, what: str) -> Checks:
    first, mid, last = samples[0], samples[len(samples) // 2], samples[-1]
    out = [(f"{what}: threads of this process {first.ours.threads} -> {last.ours.threads}",
            first.ours.threads == last.ours.threads),
           (f"{what}: descriptors of this process {first.ours.fds} -> {last.ours.fds}",
            first.ours.fds == last.ours.fds)]
    rss = last.ours.rss_mb - mid.ours.rss_mb
    out.append((f"{what}: RSS of this process {rss:+.1f} MB from {mid.index} to {last.index} "
                f"(bound {rss_noise_mb:g} MB)", rss <= rss_noise_mb))
    objects = last.objects - mid.objects
    bound = OBJECTS_SLACK + OBJECTS_PER_RUN * runs_from_mid
    out.append((f"{what}: gc-tracked objects {objects:+d} from {mid.index} to {last.index} (bound {bound})",
                objects <= bound))
    if first.sim is not None and mid.sim is not None and last.sim is not None:
        out.append((f"{what}: simulator threads {first.sim.threads} -> {last.sim.threads}, descriptors "
                    f"{first.sim.fds} -> {last.sim.fds}",
                    (first.sim.threads, first.sim.fds) == (last.sim.threads, last.sim.fds)))
        sim_rss = last.sim.rss_mb - mid.sim.rss_mb
        out.append((f"{what}: simulator RSS {sim_rss:+.1f} MB from {mid.index} to {last.index}",
                    sim_rss <= rss_noise_mb))
    return out


def report_flights(soak: FlightSoak, warnings: list[str], rss_noise_mb: float) -> tuple[list[str], Checks]:
    c = soak.config
    flights = soak.flights
    speedups = [f.speedup for f in flights]
    lags = [x for f in flights for x in f.lags_s]
    acks = [x for f in flights for x in f.ack_latencies_s]
    wall = sum(f.wall_s for f in flights)
    lines = [f"{len(flights)} closed-loop flights against one simulator (pid {soak.sim_pid}, {c.model}, speed-up "
             f"{c.speedup:g}: effective {min(speedups):.1f}..{max(speedups):.1f}), {c.scenario}, {c.steps} decisions "
             f"each, {c.policy} prior, {c.simulations} simulations; {wall:.0f} s of wall time "
             f"({wall / len(flights):.2f} s per flight, reboot included)"]
    lines += sample_table(soak.samples, "flight")
    lines.append(f"outcomes: {', '.join(f'{n} x {k}' for k, n in soak.outcomes.items())}; "
                 f"{len({f.primitives for f in flights})} distinct primitive sequences; every flight began at "
                 f"vehicle time <= {max(f.start_sim_s for f in flights):.1f} s (rebooted)")
    lines.append(f"late boundaries {sum(f.late_boundaries for f in flights)}, searches cut at a boundary "
                 f"{sum(f.deadline_cuts for f in flights)}; boundary lag (sim s) max {_fmt(summary(lags)['max'])} "
                 f"median {_fmt(summary(lags)['median'])}; slowest setpoint ack (ms) max "
                 f"{_fmt(_ms(summary(acks)['max']), '.1f')} median {_fmt(_ms(summary(acks)['median']), '.1f')}")
    if warnings:
        lines.append(f"simulator: {warnings[-1]}")
    behind = [f.index for f in flights if f.speedup < KEEP_UP_SHARE * c.speedup]
    cpu = [f.sim_cpu_share for f in flights]
    lines.append(f"simulator CPU {statistics.median(cpu):.0%} of a core (median over the flights); "
                 + (f"below {KEEP_UP_SHARE:.0%} of the speed-up asked in flights {', '.join(map(str, behind))} "
                    "(a busy host: simulation time runs slower, the loop is timed in simulation time)"
                    if behind else f"at least {KEEP_UP_SHARE:.0%} of the speed-up asked in every flight"))
    checks = [(f"flights: none lost its link or planner ({sum(f.failed for f in flights)} did)",
               not any(f.failed for f in flights))]
    mid = soak.samples[len(soak.samples) // 2].index
    checks += sample_checks(soak.samples, len(flights) - mid, rss_noise_mb, "flights")
    return lines, checks


def _ms(v: float | None) -> float | None:
    return None if v is None else v * 1000.0


def report_episodes(soak: EpisodeSoak, rss_noise_mb: float) -> tuple[list[str], Checks]:
    c = soak.config
    eps = soak.episodes
    wall = sum(e.wall_s for e in eps)
    results: dict[str, int] = {}
    for e in eps:
        results[f"{e.result} after {e.steps}"] = results.get(f"{e.result} after {e.steps}", 0) + 1
    lines = [f"{len(eps)} in-process episodes in this process ({c.model}, random wind, {c.scenario}, {c.steps} "
             f"decisions, {c.simulations} simulations); {wall:.0f} s of wall time ({wall / len(eps):.2f} s each)"]
    lines += sample_table(soak.samples, "episode")
    lines.append(f"outcomes: {', '.join(f'{n} x {k}' for k, n in results.items())}")
    mid = soak.samples[len(soak.samples) // 2].index
    return lines, sample_checks(soak.samples, len(eps) - mid, rss_noise_mb, "episodes")


def report_flood(cmp: FloodComparison) -> tuple[list[str], Checks]:
    q, f, fl = cmp.quiet, cmp.flooded, cmp.flood
    lines = [f"flood: {fl['sent']} messages in {fl['seconds']:.1f} s ({fl['achieved_rate_hz']:.0f}/s of "
             f"{fl['rate_hz']:.0f} asked: {', '.join(f'{k} {v}' for k, v in sorted(fl['sent_by_kind'].items()))}) "
             f"from a second TCP client; the vehicle answered {sum(fl['answers'].values())} of them"
             + (f"; flooder: {fl['error']}" if fl.get("error") else "")]
    lines.append(f"{'':<30}{'without':>14}{'with flood':>14}")

    def row(name: str, a: str, b: str) -> None:
        lines.append(f"{name:<30}{a:>14}{b:>14}")

    row("result", q.result, f.result)
    row("decisions", str(q.steps), str(f.steps))
    row("late boundaries", str(q.late_boundaries), str(f.late_boundaries))
    row("searches cut at a boundary", str(q.deadline_cuts), str(f.deadline_cuts))
    for name, key in (("boundary lag max (sim s)", "max"), ("boundary lag median (sim s)", "median")):
        row(name, _fmt(summary(q.lags_s)[key]), _fmt(summary(f.lags_s)[key]))
    for name, key in (("setpoint ack max (ms)", "max"), ("setpoint ack median (ms)", "median")):
        row(name, _fmt(_ms(summary(q.ack_latencies_s)[key]), ".1f"), _fmt(_ms(summary(f.ack_latencies_s)[key]), ".1f"))
    row("effective speed-up", _fmt(q.speedup, ".1f"), _fmt(f.speedup, ".1f"))
    row("simulator CPU (share of a core)", _fmt(q.sim_cpu_share, ".0%"), _fmt(f.sim_cpu_share, ".0%"))
    row("same primitives", "", "yes" if cmp.same_primitives else "no")
    checks = [("flood: same result, decisions and late boundaries with the flood as without", cmp.same_outcome),
              (f"flood: the vehicle answered none of it ({sum(fl['answers'].values())})", not fl["answers"]),
              ("flood: no failed flight", not (q.failed or f.failed))]
    return lines, checks


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--flights", type=int, default=50)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--quick", action="store_true", help="5 flights, 20 episodes, a flood of 4 decisions")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    p.add_argument("--model", choices=("kinematic", "jsbsim"), default="kinematic")
    p.add_argument("--speedup", type=float, default=50.0)
    p.add_argument("--steps", type=int, default=4, help="decisions per flight and episode")
    p.add_argument("--simulations", type=int, default=50)
    p.add_argument("--flood-steps", type=int, default=10, help="decisions of the flood comparison's flights")
    p.add_argument("--flood-rate", type=float, default=1000.0, help="flood messages per wall second")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rss-noise-mb", type=float, default=RSS_NOISE_MB)
    args = p.parse_args()
    if args.quick:
        args.flights, args.episodes, args.flood_steps = 5, 20, 4
    if args.flights < 0 or args.episodes < 0 or args.steps < 1 or args.flood_steps < 0:
        p.error("--flights and --episodes must be >= 0, --steps >= 1, --flood-steps >= 0")
    signal.signal(signal.SIGTERM, _interrupt)
    config = SoakConfig(model=args.model, speedup=args.speedup, steps=args.steps, simulations=args.simulations,
                        seed=args.seed)
    say = (lambda m: print(m, file=sys.stderr, flush=True)) if args.json else (lambda m: print(m, flush=True))
    lines: list[str] = []
    checks: list[tuple[str, bool]] = []
    out: dict[str, Any] = {"config": vars(args)}
    t0 = time.monotonic()
    try:
        if args.flights or args.flood_steps:
            with start_simulator(config) as sim:
                say(f"simulator pid {sim.pid} serving {sim.url}")
                if args.flights:
                    flights = soak_flights(sim, config, args.flights, progress=lambda r: say(
                        f"  flight {r.index:3d}: {r.result} after {r.steps}, late {r.late_boundaries}, "
                        f"speed-up {r.speedup:.1f}, {r.wall_s:.2f} s"))
                    part, ok = report_flights(flights, keep_up_warnings(sim), args.rss_noise_mb)
                    lines += part + [""]
                    checks += ok
                    out["flights"] = to_json(flights)
                if args.flood_steps:
                    flood_config = SoakConfig(model=args.model, speedup=args.speedup, steps=args.flood_steps,
                                              simulations=args.simulations, seed=args.seed)
                    say(f"  flood comparison: two flights of {args.flood_steps} decisions")
                    cmp = flood_comparison(sim, flood_config, args.flood_rate, args.seed)
                    part, ok = report_flood(cmp)
                    lines += part + [""]
                    checks += ok
                    out["flood"] = to_json(cmp)
                out["simulator_warnings"] = keep_up_warnings(sim)
        if args.episodes:
            episodes = soak_episodes(config, args.episodes, progress=lambda r: say(
                f"  episode {r.index:3d}: {r.result} after {r.steps}, {r.wall_s:.2f} s")
                if r.index % 10 == 0 or r.index == 1 else None)
            part, ok = report_episodes(episodes, args.rss_noise_mb)
            lines += part + [""]
            checks += ok
            out["episodes"] = to_json(episodes)
    except KeyboardInterrupt:
        print("interrupted; the simulator and the flood process were stopped", file=sys.stderr)
        return 130
    except ProjectError as exc:
        print(f"the soak failed: {exc}", file=sys.stderr)
        return 1
    lines.append(f"checks ({time.monotonic() - t0:.0f} s of wall time in all):")
    lines += [f"  {'ok  ' if ok else 'FAIL'} {name}" for name, ok in checks]
    say("\n".join(lines))
    out["checks"] = [{"check": name, "ok": ok} for name, ok in checks]
    out["ok"] = all(ok for _, ok in checks)
    out["wall_s"] = time.monotonic() - t0
    if args.json:
        print(json.dumps(out))
    return 0 if out["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
