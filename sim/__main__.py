"""``python -m sim``: run one simulated aircraft as an ArduPlane-like MAVLink vehicle.

    python -m sim --model {kinematic,jsbsim} --listen URL [--start NAME] [--speedup K] [--seed N]

Prints ``listening URL`` on stdout (one line per listen URL, flushed) once it is serving, so a parent that
asked for port 0 can read the port. Exit status: 0 after SIGTERM / SIGINT, 1 when the simulation fails or a
port cannot be bound, 2 for bad arguments (one plain sentence on stderr, never a traceback).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
from collections.abc import Sequence
from types import FrameType
from typing import NoReturn

from core import airfield
from core.errors import ConfigError, ProjectError
from sim.backend import AircraftBackend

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
    p.add_argument("--seed", type=int, default=None, help="seed of the kinematic model's gusts")
    p.add_argument("-v", "--verbose", action="store_true", help="log what the vehicle does (stderr)")
    return p


def _backend(model: str, seed: int | None) -> AircraftBackend:
    if model == "kinematic":
        from sim.kinematic_backend import KinematicBackend

        return KinematicBackend(seed=seed)
    from sim.jsbsim_backend import JSBSimBackend  # deterministic: it takes no seed

    return JSBSimBackend()


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = _parser().parse_args(argv)
    except _UsageError as exc:
        print(f"python -m sim: {exc}.", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        stream=sys.stderr,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    from sim.vehicle import DEFAULT_LISTEN, Vehicle, initial_conditions

    try:
        initial, setpoint = initial_conditions(airfield.start_state(args.start))
        backend = _backend(args.model, args.seed)
        vehicle = Vehicle(backend, initial, setpoint, listen=args.listen or [DEFAULT_LISTEN], speedup=args.speedup)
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
