"""``python -m sim``: run one simulated aircraft as an ArduPlane-like MAVLink vehicle.

    python -m sim --model {kinematic,jsbsim} --listen URL [--start NAME] [--speedup K] [--seed N]
                  [--wind calm|random|SPEED_KT@DIR_DEG[Ggust] | --metar REPORT]
                  [--signing-key FILE | --signing-passphrase TEXT [--allow-unsigned-readonly]]
                  [--param NAME=VALUE]... [--parent PID] [--traffic N]

``--wind`` (default calm; ``core.wind.WindSpec``) is drawn once from ``--seed`` (``WindSpec.draw``): a mean wind
and its gusts. The kinematic model flies it with its Gauss-Markov gusts and the autopilot tracking error
``sim.kinematic_backend.DEFAULT_TRACKING_ERROR``; JSBSim flies the mean wind with its gusts as JSBSim's own
turbulence. ``--seed`` seeds the wind draw and all of these disturbances (without it the wind draw is that of
seed 0 and the disturbances differ from run to run). The backends are made by ``sim.inprocess.make_backend``,
the same as in-process evaluation flies.

``--signing-key`` / ``--signing-passphrase`` turn on MAVLink 2 signing (``mav.signing``): the vehicle signs
everything and refuses commands, mode changes and every other input not signed with the key (or replayed),
counting and reporting them as STATUSTEXT; ``--allow-unsigned-readonly`` still answers unsigned read-only
requests (heartbeats, parameter and mission reads).

``--traffic N`` (0-8, default 0): N other aircraft fly left-traffic circuits of the runway the wind favours
(``core.traffic.PatternTraffic``, drawn from ``--seed``), and the vehicle publishes each as ADSB_VEHICLE at 1 Hz,
as an ArduPilot with an ADS-B receiver forwards what it hears.

``--parent PID``: stop (as on SIGTERM) once PID is no longer this process's parent. ``app.simproc`` passes its
own pid, so a ``fly`` killed with SIGKILL leaves no simulator flying on.

Prints the wind drawn on stderr (one line, ``wind ...``) and then ``listening URL`` on stdout (one line per
listen URL, flushed) once it is serving, so a parent that asked for port 0 can read the port. Exit status: 0
after SIGTERM / SIGINT, 1 when the simulation fails or a port cannot be bound, 2 for bad arguments, ``--wind``
included (one plain sentence on stderr, never a traceback).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from types import FrameType
from typing import NoReturn

from core import airfield
from core.errors import ConfigError, ProjectError
from core.traffic import MAX_TRAFFIC, PatternTraffic
from core.wind import WindSpec, runway_into
from mav.signing import READ_ONLY_MESSAGES, add_signing_arguments, signing_from

MODELS = ("kinematic", "jsbsim")


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error as one sentence (raised, so main() decides the exit)."""

    def error(self, message: str) -> NoReturn:
        raise _UsageError(message)


def _speedup(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def _traffic(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if not 0 <= value <= MAX_TRAFFIC:
        raise argparse.ArgumentTypeError(f"must be 0 to {MAX_TRAFFIC} aircraft, got {value}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative whole number, got {text!r}")
    return value


def _params(items: Sequence[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, sep, text = item.partition("=")
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not sep or not name.strip() or not math.isfinite(value):
            raise ConfigError(f"--param takes NAME=VALUE with a finite number, got {item!r}")
        out[name.strip().upper()] = value
    return out


#: Wall seconds between two looks at whether the parent given with --parent is still alive.
PARENT_POLL_S = 0.5


def _stop_with_parent(pid: int, stop: Callable[[], None]) -> None:
    """Call ``stop`` once process ``pid`` is no longer our parent (it died and we were handed to another)."""

    def watch() -> None:
        while os.getppid() == pid:
            time.sleep(PARENT_POLL_S)
        stop()
        try:  # the parent held the read end of our stderr: this may be a broken pipe now
            print(f"python -m sim: parent process {pid} is gone: stopping", file=sys.stderr, flush=True)
        except OSError:
            pass

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def _parser() -> _Parser:
    p = _Parser(prog="python -m sim", description="Serve a simulated aircraft over MAVLink as an ArduPlane.")
    p.add_argument("--model", required=True, choices=MODELS, help="aircraft model")
    p.add_argument(
        "--listen",
        action="append",
        metavar="URL",
        help="tcp:HOST:PORT or udpin:HOST:PORT to serve (repeatable; default tcp:127.0.0.1:5760; port 0 = any)",
    )
    p.add_argument(
        "--start",
        default=airfield.DEFAULT_SCENARIO.start,
        help=f"start name ({', '.join(airfield.START_NAMES)}; default {airfield.DEFAULT_SCENARIO.start})",
    )
    p.add_argument("--speedup", type=_speedup, default=1.0, help="simulation seconds per wall second")
    p.add_argument("--seed", type=_seed, default=None,
                   help="seed of the wind draw, the gusts / turbulence and the tracking error")
    wind = p.add_mutually_exclusive_group()
    wind.add_argument("--wind", default="calm", metavar="SPEC",
                      help="calm, random or SPEED_KT@DIR_DEG[Ggust] (e.g. 12@250G18; default calm)")
    wind.add_argument("--metar", metavar="REPORT",
                      help='the wind of a METAR report, e.g. "KBTP 151953Z 25012G18KT 10SM CLR 05/M03 A3012"')
    p.add_argument("--traffic", type=_traffic, default=0, metavar="N",
                   help=f"other aircraft flying left-traffic circuits of the runway in use (0-{MAX_TRAFFIC}; "
                        "published as ADSB_VEHICLE; drawn from --seed)")
    add_signing_arguments(p)
    p.add_argument("--allow-unsigned-readonly", action="store_true",
                   help="with signing: still answer unsigned parameter and mission reads (never a command)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set a vehicle parameter at start (repeatable), e.g. FS_GCS_ENABL=1 FS_LONG_ACTN=1")
    p.add_argument("--parent", type=_seed, default=None, metavar="PID",
                   help="stop when process PID stops being this one's parent (it died): how fly and the tests "
                        "keep no simulator behind")
    p.add_argument("-v", "--verbose", action="store_true", help="log what the vehicle does (stderr)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = _parser().parse_args(argv)
        spec = WindSpec.from_metar(args.metar) if args.metar is not None else WindSpec.parse(args.wind)
        wind = spec.draw(args.seed)
        if args.allow_unsigned_readonly and args.signing_key is None and args.signing_passphrase is None:
            raise ConfigError("--allow-unsigned-readonly needs --signing-key or --signing-passphrase")
        signing = signing_from(args.signing_key, args.signing_passphrase,
                               allow_unsigned=READ_ONLY_MESSAGES if args.allow_unsigned_readonly else ())
        params = _params(args.param)
    except (_UsageError, ValueError) as exc:  # ConfigError is a ValueError
        print(f"python -m sim: {exc}.", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        stream=sys.stderr,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    from sim.inprocess import make_backend
    from sim.vehicle import DEFAULT_LISTEN, Vehicle, initial_conditions

    try:
        initial, setpoint = initial_conditions(airfield.start_state(args.start))
        backend = make_backend(args.model, wind, args.seed)
        traffic = PatternTraffic(args.traffic, args.seed or 0, runway_into(spec, wind).runway)
        vehicle = Vehicle(backend, initial, setpoint, listen=args.listen or [DEFAULT_LISTEN], speedup=args.speedup,
                          signing=signing, params=params, traffic=traffic)
    except (ConfigError, ValueError) as exc:
        print(f"python -m sim: {exc}.", file=sys.stderr)
        return 2
    except (ProjectError, ImportError, OSError) as exc:
        print(f"python -m sim: cannot start the {args.model} model: {exc}.", file=sys.stderr)
        return 1

    def on_signal(signum: int, frame: FrameType | None) -> None:
        vehicle.request_stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if args.parent is not None:
        _stop_with_parent(args.parent, vehicle.request_stop)
    seeded = "unseeded" if args.seed is None else f"seed {args.seed}"
    asked = f"--metar {args.metar!r}" if args.metar is not None else f"--wind {args.wind}"
    print(f"python -m sim: wind {wind} ({asked}, {seeded})", file=sys.stderr, flush=True)
    if len(traffic):
        print(f"python -m sim: {len(traffic)} other aircraft in the {traffic.runway} pattern", file=sys.stderr,
              flush=True)
    try:
        urls = vehicle.open()
    except OSError as exc:
        print(f"python -m sim: cannot listen on {', '.join(args.listen or [DEFAULT_LISTEN])}: {exc}.", file=sys.stderr)
        return 1
    except ProjectError as exc:
        print(f"python -m sim: the {args.model} model failed to start: {exc}.", file=sys.stderr)
        return 1
    for url in urls:
        print(f"listening {url}", flush=True)
    try:
        vehicle.run()
    except ProjectError as exc:
        print(f"python -m sim: the simulation failed: {exc}.", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
