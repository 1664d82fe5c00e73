"""`python -m app fly`: start (or connect to) a simulated aircraft and fly one scenario over MAVLink."""

from __future__ import annotations

import dataclasses
import math
import sys
import tempfile
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Final

import numpy as np

from app.gcs import GroundStation, check_url
from app.loop import FlightLoop, FlightOutcome
from app.output import EXIT_LINK, EXIT_NOT_REACHED, EXIT_OK, print_json
from app.phases import PhaseFailed, Phases
from app.setup import (
    DEFAULT_POLICY,
    DEFAULT_SIMULATIONS,
    DEFAULT_TURNS,
    DEFAULT_VALUE,
    build_setup,
    check_turns,
    ensure_writable,
    scenario_from,
)
from app.simproc import SimulatorProcess
from core import airfield
from core.airframe import CESSNA_172, ENVELOPE_PARAMS, Airframe
from core.errors import ConfigError, LinkError
from core.kinematic import STATE_DIM
from core.traffic import MAX_TRAFFIC
from core.wind import RUNWAY_IN_USE, WindSpec, resolve_runway_in_use
from logs.live import LiveView, parse_address
from logs.recorder import Recorder, default_log_path
from logs.sink import RecorderSink
from mav.link import Link
from mav.signing import Signing, signing_from, write_key_file
from planner.flight import (
    DEFAULT_MAX_STEPS,
    EVENT_END,
    EVENT_RUNWAY,
    RESULT_GOAL,
    RESULT_LANDED,
    RESULT_LINK_LOST,
    RESULT_PHASE_FAILED,
    RESULT_TAKEN_OVER,
    RESULT_TIMEOUT,
    RESULT_WRONG_GOAL,
    EventRecord,
    FlightSink,
)
from planner.primitives import LIBRARY_CHOICES, PrimitiveLibrary, library_for, scaled_steps
from sim.inprocess import MODELS

RUNS_DIR: Final = "runs"
CONNECT_TIMEOUT_S: Final = 10.0
#: Wall seconds to read the vehicle's envelope parameters.
PARAMS_TIMEOUT_S: Final = 5.0
SIMULATORS: Final = MODELS


@dataclass(frozen=True)
class FlyOptions:
    """What ``fly`` was asked (validated here, so that a bad value fails before anything starts).

    sim: the simulator to start ("kinematic", "jsbsim"), unless ``connect`` names a running vehicle's URL;
    start, goal: the scenario (None: the default's); policy, rules, value, stl: the planner; simulations per
    decision, or budget (wall seconds per decision) instead; speedup of the started simulator; max_steps:
    decisions before a timeout; seed; log: the MCAP path (None: runs/<time>_<scenario>.mcap); gcs: a ground
    station URL; json: print one JSON object as the last line; wind: the started simulator's wind
    (``core.wind.WindSpec``, drawn from the seed; a vehicle named by ``connect`` has its own); temperature: 0 flies
    the most visited primitive, 1 samples in proportion to the visits (the paper's); turns: how the primitives
    turn (``app.setup.TURNS``); signing_key (a file) or
    signing_passphrase: MAVLink 2 signing on the vehicle link and the ground station's (``mav.signing``); a
    simulator ``fly`` starts gets the same key; foxglove: HOST:PORT to serve the flight live to Foxglove
    (``logs.live``); traffic: other aircraft the started simulator flies in the pattern (``python -m sim
    --traffic``), recorded on /traffic as the vehicle reports them and kept apart from by the rules' separation rule
    (also with ``separation``, for the traffic a vehicle named by ``connect`` reports).
    """

    sim: str = "kinematic"
    connect: str | None = None
    start: str | None = None
    goal: str | None = None
    policy: str = DEFAULT_POLICY
    rules: str | None = None
    value: str = DEFAULT_VALUE
    stl: bool = True
    simulations: int | None = None
    budget: float | None = None
    speedup: float = 1.0
    max_steps: int | None = None
    seed: int = 0
    log: str | None = None
    gcs: str | None = None
    json: bool = False
    wind: str | None = None
    metar: str | None = None
    temperature: float = 0.0
    turns: str = DEFAULT_TURNS
    signing_key: str | None = None
    signing_passphrase: str | None = None
    foxglove: str | None = None
    primitives: str = "auto"
    reposition: bool = True
    land: bool = True
    traffic: int = 0
    separation: bool = False

    @property
    def keeps_separation(self) -> bool:
        """Whether the rules' separation rule applies: with the started simulator's traffic, or asked for
        (``--separation``: a vehicle named by ``--connect`` reports its own ADS-B traffic)."""
        return self.traffic > 0 or self.separation

    def __post_init__(self) -> None:
        if self.metar is not None and self.wind is not None:
            raise ConfigError("give --metar or --wind, not both")
        self.wind_spec()  # a bad --wind or --metar is a usage error, found before anything starts
        if self.temperature not in (0.0, 1.0):
            raise ConfigError(f"--temperature must be 0 (most visited) or 1 (proportional), got {self.temperature}")
        check_turns(self.turns)
        if self.sim not in SIMULATORS:
            raise ConfigError(f"unknown simulator {self.sim!r}; choose {' or '.join(SIMULATORS)}")
        if self.simulations is not None and self.budget is not None:
            raise ConfigError("give --simulations or --budget, not both")
        if not (math.isfinite(self.speedup) and self.speedup > 0):
            raise ConfigError(f"--speedup must be a positive number, got {self.speedup!r}")
        if self.primitives not in LIBRARY_CHOICES:
            raise ConfigError(f"--primitives must be one of {', '.join(LIBRARY_CHOICES)}, got {self.primitives!r}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"--max-steps must be at least 1, got {self.max_steps}")
        if self.gcs:
            check_url(self.gcs)  # a bad --gcs URL is a usage error, found before anything starts
        self.signing()  # a missing or bad key too
        if not 0 <= self.traffic <= MAX_TRAFFIC:
            raise ConfigError(f"--traffic must be 0 to {MAX_TRAFFIC} aircraft, got {self.traffic}")
        if self.traffic and self.connect:
            raise ConfigError("--traffic flies other aircraft in the simulator fly starts; a vehicle named by "
                              "--connect reports its own (ADSB_VEHICLE)")
        if self.foxglove is not None:
            parse_address(self.foxglove)

    def wind_spec(self) -> WindSpec:
        """The wind asked for: the METAR's, --wind's, or ``random``."""
        if self.metar is not None:
            return WindSpec.from_metar(self.metar)
        return WindSpec.parse(self.wind or "random")

    def signing(self) -> Signing | None:
        """The signing of ``signing_key`` / ``signing_passphrase`` (None: unsigned)."""
        return signing_from(self.signing_key, self.signing_passphrase)


def describe(out: FlightOutcome) -> str:
    goal = out.scenario.goal
    if out.result == RESULT_GOAL:
        head = f"reached {goal} after {out.steps} decisions ({out.sim_time_s:.0f} s of flight)"
    elif out.result == RESULT_LANDED:
        head = f"reached {goal} after {out.steps} decisions ({out.sim_time_s:.0f} s of flight) and landed"
    elif out.result == RESULT_TIMEOUT:
        head = f"did not reach {goal} within {out.steps} decisions ({out.sim_time_s:.0f} s)"
    elif out.result == RESULT_WRONG_GOAL:
        head = f"left toward {out.event} instead of {goal} after {out.steps} decisions"
    elif out.result == RESULT_TAKEN_OVER:
        head = f"the planner stopped commanding after {out.steps} decisions ({out.message})"
    elif out.result == RESULT_LINK_LOST:
        head = f"lost the link to the vehicle after {out.steps} decisions ({out.message})"
    else:
        head = f"flight ended ({out.result.replace('_', ' ')}) after {out.steps} decisions"
        if out.message:
            head += f": {out.message}"
    rules = ", ".join(f"{k} {v:.1f} m ({'satisfied' if v > 0 else 'violated'})" for k, v in out.robustness.items())
    return f"{out.scenario}: {head}; rules: {rules or 'none apply'}"


def outcome_json(out: FlightOutcome, log_path: str | None) -> dict[str, Any]:
    rho = out.combined_robustness
    return {
        "result": out.result,
        "start": out.scenario.start,
        "goal": out.scenario.goal,
        "steps": out.steps,
        "sim_time_s": out.sim_time_s,
        "robustness": rho,  # NaN (no rule applies) is printed as null, an infinity as "inf" / "-inf"
        "robustness_by_rule": out.robustness,
        "satisfied": out.satisfied,
        "late_boundaries": out.late_boundaries,
        "log": log_path,
        # the runway flown: the landing's, else the departure's (None for neither)
        "runway": next((n for n in (out.scenario.goal, out.scenario.start) if n in airfield.RUNWAY_GOALS), None),
        **({"reason": out.message} if out.message else {}),
    }


def fit_to_vehicle(link: Link, choice: str, say: Callable[[str], None]) -> tuple[Airframe, PrimitiveLibrary]:
    """Read the vehicle's envelope (``core.airframe.ENVELOPE_PARAMS``) and pick the primitive library for it
    (``planner.primitives.library_for``); ConfigError (one sentence) when it cannot be flown or, unless the
    Cessna library was asked for, when the vehicle does not report its envelope."""
    params = link.read_params(ENVELOPE_PARAMS, timeout_s=PARAMS_TIMEOUT_S)
    try:
        airframe = Airframe.from_params(params)
    except ConfigError:
        if choice != "c172":
            raise
        say(f"the vehicle at {link.name} does not report its envelope: flying the Cessna 172 primitives unchecked")
        return CESSNA_172, library_for(CESSNA_172, "c172")
    library = library_for(airframe, choice)
    if library.variant != "paper":
        speeds = sorted({float(v) for v in library.airspeed_m_s})
        say(f"primitives fitted to the vehicle: {speeds[0]:.1f} and {speeds[1]:.1f} m/s, "
            f"+-{float(library.vs_m_s.max()):.2f} m/s (AIRSPEED_MIN {airframe.airspeed_min_m_s:g}, "
            f"AIRSPEED_CRUISE {airframe.airspeed_cruise_m_s:g}, AIRSPEED_MAX {airframe.airspeed_max_m_s:g} m/s)")
    return airframe, library


def phase_failed(scenario: airfield.Scenario, reason: str, sinks: Sequence[FlightSink]) -> FlightOutcome:
    """The outcome of a flight whose start could not be reached; its end is recorded."""
    record = EventRecord(0.0, EVENT_END, f"flight ended: {RESULT_PHASE_FAILED}",
                         {"result": RESULT_PHASE_FAILED, "event": "none", "steps": 0, "robustness": {},
                          "satisfied": False, "late_boundaries": 0})
    for sink in sinks:
        sink.on_event(record)
    return FlightOutcome(scenario, RESULT_PHASE_FAILED, 0, np.zeros((0, STATE_DIM)), "none", message=reason)


def fly(options: FlyOptions) -> int:
    """The ``fly`` command; returns the exit code (LinkError propagates when the link cannot even be made)."""
    spec = options.wind_spec()
    if RUNWAY_IN_USE in (options.start, options.goal) and options.connect and not spec.reported:
        raise ConfigError(f"a runway '{RUNWAY_IN_USE}' is chosen by the reported wind: with --connect give "
                          "--metar or --wind SPEED_KT@DIR_DEG")
    default = airfield.DEFAULT_SCENARIO
    start, goal, choice = resolve_runway_in_use(options.start or default.start, options.goal or default.goal, spec,
                                                options.seed)
    scenario = scenario_from(start, goal)
    simulations = None if options.budget else (options.simulations or DEFAULT_SIMULATIONS)
    told = spec.draw(options.seed) if spec.reported else None  # the planner knows a reported wind's mean
    setup = build_setup(scenario, options.policy, options.rules, options.stl, simulations=simulations,
                        budget_s=options.budget, value=options.value, temperature=options.temperature, wind=told,
                        turns=options.turns, traffic=options.keeps_separation)
    out_stream = sys.stderr if options.json else sys.stdout

    def say(message: str) -> None:
        print(message, file=out_stream, flush=True)

    log_path = Path(options.log) if options.log else default_log_path(RUNS_DIR, scenario, datetime.now())
    ensure_writable(log_path, "flight log")  # before the simulator starts, which can take a while (JSBSim)
    signing = options.signing()
    live: LiveView | None = None
    if options.foxglove is not None:  # first, so that Foxglove can connect while the simulator starts
        live = LiveView.start(*parse_address(options.foxglove))
        say(f"Foxglove live view at {live.url} (in Foxglove: Open connection, Foxglove WebSocket)")
    sim: SimulatorProcess | None = None
    keydir: tempfile.TemporaryDirectory[str] | None = None
    try:
        if options.connect:
            url = options.connect
            say(f"connecting to {url}")
        else:
            extra: list[str] = []
            if signing is not None:  # the simulator gets the key in a file only we can read, not on its argv
                keydir = tempfile.TemporaryDirectory(prefix="fly-signing-")
                key_file = Path(keydir.name) / "key"
                write_key_file(key_file, signing.key)
                extra = ["--signing-key", str(key_file)]
            if options.traffic:
                extra += ["--traffic", str(options.traffic)]
            sim = SimulatorProcess(options.sim, scenario.start, speedup=options.speedup, seed=options.seed,
                                   wind=str(spec), extra_args=extra)
            say(f"starting the {options.sim} simulator (speed-up {options.speedup:g})")
            url = sim.start()
            say(f"simulator pid {sim.pid} serving {url}")
        with (Link.open(url, timeout_s=CONNECT_TIMEOUT_S, signing=signing) as link,
              Recorder(log_path, mirror=live) as rec,
              ExitStack() as stack):
            link.wait_heartbeat(timeout_s=CONNECT_TIMEOUT_S)
            airframe, library = fit_to_vehicle(link, options.primitives, say)
            if library.variant != setup.library.variant:
                setup = build_setup(scenario, options.policy, options.rules, options.stl, simulations=simulations,
                                    budget_s=options.budget, value=options.value,
                                    temperature=options.temperature, library=library, wind=told,
                                    turns=options.turns, traffic=options.keeps_separation)
            max_steps = options.max_steps or scaled_steps(DEFAULT_MAX_STEPS, library)
            sinks: list[FlightSink] = [RecorderSink(rec)]
            station = None
            if options.gcs:
                station = stack.enter_context(GroundStation.open(options.gcs, link,
                                                                 [r.name for r in setup.rules.rules],
                                                                 signing=signing))
                sinks.append(station)
                say(f"ground station {options.gcs}: forwarding the vehicle, with the plan as a mission")
            rec.config({
                "scenario": str(scenario), "sim": "connect" if options.connect else options.sim, "url": url,
                "policy": setup.policy.name, "value": setup.value.name, "rules": setup.ruleset.source,
                "rule_formulas": {r.name: r.text for r in setup.rules.rules}, "seed": options.seed,
                "speedup": options.speedup, "max_steps": max_steps,
                "wind": "vehicle's own" if options.connect and not spec.reported else str(spec),
                "runway_choice": choice.reason if choice else "",
                "wind_told_m_s": list(setup.library.wind_m_s),
                "search": dataclasses.asdict(setup.config), "primitives": setup.library.variant,
                "turns": options.turns,
                "airframe": airframe.as_dict(),
                "primitive_airspeeds_m_s": sorted({round(float(v), 3) for v in setup.library.airspeed_m_s}),
                "primitive_vertical_speed_m_s": round(float(setup.library.vs_m_s.max()), 3),
                "signing": signing is not None,
            })
            rec.enable_foxglove(setup.ruleset.regions, [r.text for r in setup.rules.rules])
            if choice is not None:  # in the log and, as a STATUSTEXT, at the ground station
                say(f"runway in use: {choice.runway} ({choice.reason})")
                latest = link.latest()
                record = EventRecord(latest.sim_time_s if latest else 0.0, EVENT_RUNWAY,
                                     f"runway {choice.runway}: {choice.headwind_kt:.0f} kt headwind, "
                                     f"{choice.crosswind_kt:.0f} kt cross",
                                     {"runway": choice.runway, "headwind_kt": choice.headwind_kt,
                                      "crosswind_kt": choice.crosswind_kt, "reason": choice.reason})
                for sink in sinks:
                    sink.on_event(record)
            say(f"flying {scenario}: policy {setup.policy.name}, "
                f"{'with' if setup.config.c2 > 0 else 'without'} the STL term, log {log_path}")
            phases = Phases(link, scenario, sinks, say)
            # The project's simulators do not fly ArduPlane's landing: with them the flight ends at the goal.
            landing = options.land and options.connect is not None and scenario.goal in airfield.RUNWAY_GOALS

            def land() -> tuple[str, str]:
                try:
                    phases.land()
                except PhaseFailed as exc:
                    say(f"  landing: {exc}")
                    return RESULT_GOAL, f"the landing after the goal failed: {exc}"
                return RESULT_LANDED, ""

            loop = FlightLoop(link, setup.planner(options.seed), max_steps, sinks, say=say,
                              on_goal=land if landing else None)
            if station is not None:
                station.bind(loop.request_stop)
            try:
                if options.reposition:
                    phases.prepare()
            except PhaseFailed as exc:
                outcome = phase_failed(scenario, str(exc), sinks)
            else:
                outcome = loop.run()
            if station is not None and station.signing_report():
                say(station.signing_report())
    except LinkError as exc:
        if options.json:
            print_json({"result": RESULT_LINK_LOST, "start": scenario.start, "goal": scenario.goal, "steps": 0,
                        "sim_time_s": 0.0, "robustness": None, "satisfied": False,
                        "log": str(log_path) if log_path.exists() else None, "error": str(exc)})
        raise
    finally:
        if sim is not None:
            sim.stop()
        if keydir is not None:
            keydir.cleanup()
        if live is not None:
            live.close()
    say(describe(outcome))
    if options.json:
        print_json(outcome_json(outcome, str(log_path)))
    if outcome.result == RESULT_LINK_LOST:
        return EXIT_LINK
    return EXIT_OK if outcome.success else EXIT_NOT_REACHED
