"""`python -m app replay FILE`: what a recorded flight did, decision by decision, as text, JSON or a plot.

The pieces are functions over a read ``logs.FlightLog`` so that other front ends (re-streaming to a ground
station, notebooks) reuse them: ``summarize`` (scenario, result, decisions, flight time, final robustness per
rule, recovery, the quality measures of the flown path: ``flown_trace``, ``quality_of``), ``timeline`` (one row
per decision), ``format_summary`` / ``format_timeline`` (text), ``summary_json`` (the ``--json`` object
documented in the README) and ``plot`` (a PNG: the flown path in the runway frame over the rule regions and the
runway with one decision's search tree, and robustness over time).

Decisions are numbered from 1 here (K), as ``fly`` prints them; the file's ``step`` field counts from 0.
"""

from __future__ import annotations

import bisect
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.gcs import check_url
from app.output import EXIT_OK, print_json
from core import airfield, jsonfloat
from core.errors import ConfigError, DataError
from logs import foxglove as fg
from logs import topics as t
from logs.reader import FlightLog, read_flight
from planner.flight import EVENT_END, EVENT_START
from planner.primitives import DURATION_S
from planner.quality import FlightQuality, flight_quality

#: Region bounds (lower, upper: x m, y m, alt m MSL, +-inf when unbounded) and whether the flight's rules name it.
Box = tuple[tuple[float, float, float], tuple[float, float, float], bool]


@dataclass(frozen=True)
class DecisionRow:
    """One decision. ``decision``: K from 1; ``step``: the file's index from 0; ``time_s``: simulation time
    since the flight's start (s); ``visits``: root visits of the chosen primitive out of ``simulations``;
    ``planning_s``: wall time of the search (s); ``flown_robustness``: rule -> robustness (m) of the trace
    flown up to the decision; ``child_robustness``: rule -> robustness (m) predicted for the chosen
    primitive's child."""

    decision: int
    step: int
    time_s: float
    primitive: str
    primitive_index: int
    visits: int
    simulations: int
    planning_s: float
    flown_robustness: dict[str, float | None] = field(default_factory=dict)
    child_robustness: dict[str, float | None] = field(default_factory=dict)


@dataclass(frozen=True)
class FlightSummary:
    """What a recording says about its flight.

    result: the ``fly`` result from the end event (goal, timeout, ...), None when the recording stops before
    the end; robustness: rule -> final robustness (m) of the flown trace (from the end event; from the last
    decision when the end is missing, ``robustness_source`` says which); flight_time_s: first to last
    telemetry sample (s of simulation); recovered / recovery_note: from ``logs.reader``; topics: message
    count per topic as read; quality: ``planner.quality.flight_quality`` of the flown path resampled to 1 Hz
    (``flown_trace``), None without a known scenario or with fewer than 2 samples.
    """

    source: str
    scenario: str | None
    result: str | None
    complete: bool
    decisions: int
    flight_time_s: float
    states: int
    robustness: dict[str, float | None]
    robustness_source: str | None
    recovered: bool
    recovery_note: str | None
    topics: dict[str, int]
    last_sim_time_s: float | None
    quality: FlightQuality | None = None

    @property
    def combined_robustness(self) -> float | None:
        """The minimum over rules (m; -inf when a rule's is), None without any value (as ``fly --json`` reports
        it)."""
        values = [v for v in self.robustness.values() if v is not None]
        return min(values) if values else None

    @property
    def satisfied(self) -> bool | None:
        rho = self.combined_robustness
        return None if rho is None else rho > 0


# -- reading ------------------------------------------------------------------------------------------------
def load(path: str | Path) -> FlightLog:
    """Read a recorded flight; DataError (one sentence) when it is missing, not MCAP, or holds no flight."""
    log = read_flight(path)
    if not log.messages.get(t.VEHICLE_STATE.name) and not log.messages.get(t.PLANNER_DECISION.name):
        why = f" ({log.recovery_note})" if log.recovery_note else ""
        raise DataError(f"{path} holds no recorded flight: no telemetry and no decisions{why}")
    return log


def _events(log: FlightLog, kind: str) -> list[Mapping[str, Any]]:
    return [e for e in log.payloads(t.FLIGHT_EVENT.name) if isinstance(e, Mapping) and e.get("kind") == kind]


def _number(v: Any) -> float | None:
    """A recorded number: a float (the strings "inf" / "-inf" as infinities), None for null, NaN or no number."""
    return jsonfloat.from_json(v)


def summarize(log: FlightLog) -> FlightSummary:
    """The summary of a read flight (see ``FlightSummary``)."""
    states = log.messages.get(t.VEHICLE_STATE.name, ())
    decisions = log.payloads(t.PLANNER_DECISION.name)
    ends = _events(log, EVENT_END)
    starts = _events(log, EVENT_START)
    end = ends[-1] if ends else None
    detail = end.get("detail", {}) if end is not None else {}
    scenario = log.config.get("scenario") or (starts[0].get("detail", {}).get("scenario") if starts else None)
    robustness: dict[str, float | None] = {}
    source: str | None = None
    if isinstance(detail.get("robustness"), Mapping):
        robustness = {str(k): _number(v) for k, v in detail["robustness"].items()}
        source = "end of flight"
    else:
        judged = log.payloads(t.RULES_ROBUSTNESS.name)
        if judged:
            robustness = {str(k): _number(v) for k, v in judged[-1].get("flown", {}).items()}
            source = f"decision {len(judged)} (the recording stops before the end of the flight)"
    flight_time = states[-1].sim_time_s - states[0].sim_time_s if states else 0.0
    last = log.timeline[-1].sim_time_s if log.timeline else None
    result = detail.get("result") if isinstance(detail.get("result"), str) else None
    return FlightSummary(source=log.source, scenario=scenario, result=result, complete=end is not None,
                         decisions=len(decisions), flight_time_s=flight_time, states=len(states),
                         robustness=robustness, robustness_source=source, recovered=log.recovered,
                         recovery_note=log.recovery_note, topics=log.counts, last_sim_time_s=last,
                         quality=quality_of(log, scenario))


#: Slack (s) when telemetry times are compared with the 1 Hz sample times (as in ``FlownHistory.add``).
_SAMPLE_SLACK_S = 1e-9


def primitive_end_errors_m(log: FlightLog) -> list[float]:
    """How far (m, horizontally) each primitive ended from where the planner predicted it: /planner/decision's
    predicted path's last point against the first /vehicle/state at or after its end (the decision's time + 20 s);
    the last decision is left out (a goal or an event cuts it short)."""
    states = [s for s in log.payloads(t.VEHICLE_STATE.name) if isinstance(s, Mapping)]
    times = [float(s["sim_time_s"]) for s in states]
    errors = []
    for d in log.payloads(t.PLANNER_DECISION.name)[:-1]:
        k = bisect.bisect_left(times, float(d["sim_time_s"]) + DURATION_S)
        if k < len(states) and d.get("predicted_path"):
            px, py, _ = d["predicted_path"][-1]
            errors.append(math.hypot(float(states[k]["x_m"]) - px, float(states[k]["y_m"]) - py))
    return errors


def flown_trace(log: FlightLog) -> np.ndarray:
    """The flown path as a 1 Hz trace (T, 6) in the ``core.kinematic`` layout, from /vehicle/state, sampled as
    ``planner.flight.FlownHistory`` samples the flown history that ``fly`` judges: sample k is the first
    telemetry sample at or after t0 + k s (t0: the first sample's ``sim_time_s``; 1e-9 s of slack for rounding),
    for every whole second k that telemetry reaches (a gap repeats that sample). x_m, y_m, alt_m_msl and the
    course (course_deg as a course angle; heading_deg when the course is missing) must be finite, or the sample
    is skipped; airspeed and vertical speed missing count as 0."""
    rows: list[tuple[float, list[float]]] = []
    for s in log.payloads(t.VEHICLE_STATE.name):
        if not isinstance(s, Mapping):
            continue
        course = _number(s.get("course_deg"))
        course = course if course is not None else _number(s.get("heading_deg"))
        when, x, y, z = (_number(s.get(k)) for k in ("sim_time_s", "x_m", "y_m", "alt_m_msl"))
        if when is None or x is None or y is None or z is None or course is None:
            continue
        chi = float(airfield.bearing_deg_to_course(course))
        rows.append((when, [x, y, z, chi, _number(s.get("airspeed_m_s")) or 0.0, _number(s.get("vs_m_s")) or 0.0]))
    if not rows:
        return np.zeros((0, 6))
    rows.sort(key=lambda r: r[0])  # stable: samples of one time stay in file order
    times = np.array([r[0] for r in rows])
    n = int(math.floor(times[-1] - times[0] + _SAMPLE_SLACK_S)) + 1
    due = times[0] + np.arange(n, dtype=float) - _SAMPLE_SLACK_S
    picks = np.searchsorted(times, due, side="left")  # the first sample at or after each due time
    return np.array([rows[i][1] for i in picks], dtype=float).reshape(-1, 6)


def quality_of(log: FlightLog, scenario: str | None) -> FlightQuality | None:
    """The quality measures of the flown path (``flown_trace``) for ``scenario`` ("W->R26"); None when the
    scenario is unknown or unreadable, or the path has fewer than 2 samples."""
    if not scenario:
        return None
    try:
        parsed = airfield.Scenario.parse(scenario)
    except ConfigError:
        return None
    trace = flown_trace(log)
    return flight_quality(trace, parsed) if trace.shape[0] >= 2 else None


def timeline(log: FlightLog) -> list[DecisionRow]:
    """One row per recorded decision, in order, with the robustness recorded for the same step."""
    states = log.messages.get(t.VEHICLE_STATE.name, ())
    t0 = states[0].sim_time_s if states else 0.0
    judged = {int(r["step"]): r for r in log.payloads(t.RULES_ROBUSTNESS.name) if "step" in r}
    rows = []
    for k, d in enumerate(log.payloads(t.PLANNER_DECISION.name), start=1):
        step = int(d.get("step", k - 1))
        index = int(d.get("primitive", {}).get("index", -1))
        visits = d.get("visits") or []
        r = judged.get(step, {})
        children = r.get("children", {}) if isinstance(r.get("children"), Mapping) else {}
        child = {str(name): _number(v[index]) if 0 <= index < len(v) else None for name, v in children.items()}
        rows.append(DecisionRow(
            decision=k, step=step, time_s=float(d.get("sim_time_s", t0)) - t0,
            primitive=str(d.get("primitive", {}).get("name", "?")), primitive_index=index,
            visits=int(visits[index]) if 0 <= index < len(visits) else 0,
            simulations=int(d.get("simulations", 0)), planning_s=float(d.get("planning_wall_s", 0.0)),
            flown_robustness={str(n): _number(v) for n, v in r.get("flown", {}).items()},
            child_robustness=child))
    return rows


# -- text ---------------------------------------------------------------------------------------------------
def _metres(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.1f} m"


def format_summary(s: FlightSummary) -> str:
    """A few readable lines: scenario and result, decisions and flight time, robustness per rule, the quality of
    the flown path (when known), recovery."""
    what = s.result.replace("_", " ") if s.result else "not recorded (the recording stops before the end)"
    lines = [f"{s.source}",
             f"  scenario     {s.scenario or 'unknown'}",
             f"  result       {what}",
             f"  decisions    {s.decisions}",
             f"  flight time  {s.flight_time_s:.0f} s of simulation ({s.states} telemetry samples)"]
    if s.robustness:
        lines.append(f"  robustness   (of the flown trace, {s.robustness_source})")
        for name, v in s.robustness.items():
            verdict = "" if v is None else ("  satisfied" if v > 0 else "  violated")
            lines.append(f"    {name:<12} {_metres(v)}{verdict}")
    else:
        lines.append("  robustness   none recorded")
    if s.quality is not None:
        lines.append(f"  quality      {format_quality(s.quality)}")
    if s.recovered:
        end = f" up to t={s.last_sim_time_s:.1f} s" if s.last_sim_time_s is not None else ""
        lines.append(f"  recovered    yes: {s.recovery_note}; read {s.decisions} decisions and "
                     f"{sum(s.topics.values())} messages{end}")
    else:
        lines.append("  recovered    no (the file is complete)")
    return "\n".join(lines)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def format_quality(q: FlightQuality) -> str:
    """One line: full turns (and how many of them were flown in the pattern, when some were flown before it),
    reversals, straight final (km), time to the goal (s), path length (km)."""
    goal = "goal not reached" if q.time_to_goal_s is None else f"{q.time_to_goal_s:.0f} s to the goal"
    in_pattern = f" ({q.pattern_full_turns} in the pattern)" if q.pattern_full_turns != q.full_turns else ""
    return (f"{_plural(q.full_turns, 'full turn')}{in_pattern}, {_plural(q.turn_reversals, 'reversal')}, "
            f"straight final {q.straight_final_m * _KM:.1f} km, {goal}, path {q.path_length_m * _KM:.1f} km")


def _min_rho(values: Mapping[str, float | None]) -> float | None:
    finite = [v for v in values.values() if v is not None]
    return min(finite) if finite else None


def format_timeline(rows: Sequence[DecisionRow]) -> str:
    """A table, one line per decision: K, time (s since the start), primitive, visits / simulations,
    planning time (ms), robustness of the flown trace and of the chosen child (m, minimum over rules)."""
    head = f"{'K':>3} {'time s':>7}  {'primitive':<18} {'visits':>11} {'planning':>9} {'flown rho':>11} " \
           f"{'child rho':>11}"
    out = [head]
    for r in rows:
        out.append(f"{r.decision:>3} {r.time_s:>7.0f}  {r.primitive:<18} {r.visits:>5}/{r.simulations:<5} "
                   f"{r.planning_s * 1000:>6.0f} ms {_metres(_min_rho(r.flown_robustness)):>11} "
                   f"{_metres(_min_rho(r.child_robustness)):>11}")
    return "\n".join(out)


def summary_json(s: FlightSummary, rows: Sequence[DecisionRow] | None = None,
                 plot_path: str | None = None) -> dict[str, Any]:
    """The ``--json`` object: topics, decisions, result, robustness (minimum over rules, m), recovered, and
    more (robustness_by_rule, flight time, quality (``FlightQuality.to_dict()`` or None), the timeline when
    ``rows`` is given, the plot's path)."""
    out: dict[str, Any] = {
        "file": s.source, "scenario": s.scenario, "result": s.result, "complete": s.complete,
        "decisions": s.decisions, "flight_time_s": s.flight_time_s, "robustness": s.combined_robustness,
        "robustness_by_rule": s.robustness, "robustness_source": s.robustness_source, "satisfied": s.satisfied,
        "recovered": s.recovered, "recovery_note": s.recovery_note, "topics": s.topics, "plot": plot_path,
        "quality": None if s.quality is None else s.quality.to_dict(),
    }
    if rows is not None:
        out["timeline"] = [{"decision": r.decision, "step": r.step, "time_s": r.time_s, "primitive": r.primitive,
                            "visits": r.visits, "simulations": r.simulations, "planning_s": r.planning_s,
                            "flown_robustness": r.flown_robustness, "child_robustness": r.child_robustness}
                           for r in rows]
    return out


# -- plot ---------------------------------------------------------------------------------------------------
def regions_of(log: FlightLog) -> dict[str, Box]:
    """The rule regions of the flight: from ``/scene/regions`` when recorded, else from the rules file named
    in the configuration (the shipped one, or a path that still exists), else none."""
    recorded = log.payloads(t.SCENE_REGIONS.name)
    if recorded:
        try:
            return fg.region_boxes(fg.decode(t.SCENE_REGIONS.name, recorded[-1]))
        except ValueError as e:
            raise DataError(f"{log.source}: the recorded regions cannot be read ({e})") from e
    from planner.rules import SHIPPED_RULES, load_rules

    name = log.config.get("rules")
    if not name:
        return {}
    shipped = {file: key for key, file in SHIPPED_RULES.items()}
    if name in shipped:
        ruleset = load_rules(shipped[name])
    elif Path(name).is_file():
        ruleset = load_rules(name)
    else:
        return {}
    formulas = [v for k, v in log.config.items() if k.startswith("rule_formulas.")]
    active = set(fg.regions_named_in(ruleset.regions, formulas))
    return {n: (r.lower, r.upper, n in active) for n, r in ruleset.regions.items()}


def _path_xy(log: FlightLog) -> tuple[np.ndarray, np.ndarray]:
    """(T,) times since the start (s) and (T, 3) runway-frame positions (x m, y m, alt m MSL) of telemetry."""
    states = log.payloads(t.VEHICLE_STATE.name)
    pts = np.array([[s.get("sim_time_s"), s.get("x_m"), s.get("y_m"), s.get("alt_m_msl")] for s in states],
                   dtype=float).reshape(-1, 4)
    pts = pts[np.isfinite(pts).all(axis=1)]
    return pts[:, 0] - (pts[0, 0] if pts.size else 0.0), pts[:, 1:]


def pick_decision(n: int, decision: int | None) -> int:
    """The 0-based index of decision K (1..n); the middle one when K is None. ConfigError out of range."""
    if n == 0:
        raise ConfigError("the recording has no decisions, so there is no tree to plot")
    if decision is None:
        return n // 2
    if not 1 <= decision <= n:
        raise ConfigError(f"--decision must be between 1 and {n} (the recording has {n} decisions), got {decision}")
    return decision - 1


_KM = 1e-3
#: The robustness axis is linear within +-this (m) and logarithmic beyond.
_RHO_LINEAR_M = 100.0
_PATH_RGB = "#c0392b"


def _draw_regions(ax: Any, regions: Mapping[str, Box], labels: bool) -> None:
    """Regions from above (km): the named ones coloured, the others as faint dashed outlines; with ``labels``,
    each named one labelled outside the edge that faces away from the field, the others in grey inside."""
    from matplotlib.patches import Rectangle

    cx, cy = airfield.FIELD_CENTER_XY_M
    n_active = 0
    for name, (lo, hi, active) in regions.items():
        blo, bhi = fg.drawn_box(lo, hi)
        x0, y0, x1, y1 = blo[0] * _KM, blo[1] * _KM, bhi[0] * _KM, bhi[1] * _KM
        label = name.replace("_", " ")
        if not active:
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor="none", edgecolor=(0.6, 0.6, 0.6, 0.6),
                                   linewidth=0.7, linestyle=(0, (3, 3)), zorder=0))
            if labels:
                ax.text((x0 + x1) / 2, (y0 + y1) / 2, label, ha="center", va="center", fontsize=7,
                        color="0.6", zorder=0, clip_on=True)
            continue
        rgb = fg.REGION_PALETTE[n_active % len(fg.REGION_PALETTE)]
        n_active += 1
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor=(*rgb, 0.13), edgecolor=(*rgb, 0.95),
                               linewidth=1.4, zorder=1))
        if not labels:
            continue
        # the label sits just outside the edge that faces away from the field, so boxes never hide it
        dx, dy = (blo[0] + bhi[0]) / 2 - cx, (blo[1] + bhi[1]) / 2 - cy
        if abs(dy) >= abs(dx):
            at, ha, va = ((x0 + x1) / 2, y1 if dy > 0 else y0), "center", "bottom" if dy > 0 else "top"
            off = (0, 3 if dy > 0 else -3)
        else:
            at, ha, va = (x1 if dx > 0 else x0, (y0 + y1) / 2), "left" if dx > 0 else "right", "center"
            off = (3 if dx > 0 else -3, 0)
        ax.annotate(label, at, xytext=off, textcoords="offset points", ha=ha, va=va, fontsize=8.5, color=rgb,
                    weight="bold", zorder=9, annotation_clip=False,
                    bbox={"boxstyle": "round,pad=0.15", "facecolor": "white", "edgecolor": "none", "alpha": 0.75})


def _draw_runway(ax: Any) -> None:
    length = airfield.RUNWAY_LENGTH_M * _KM
    ax.plot([0, length], [0, 0], color="0.15", linewidth=5, solid_capstyle="butt", zorder=6)
    ax.plot([0, length], [0, 0], color="white", linewidth=0.7, linestyle=(0, (4, 3)), zorder=7)


def _draw_path(ax: Any, times: np.ndarray, path: np.ndarray, split_s: float | None, legend: bool,
               legend_ends: bool = True) -> None:
    """The flown path (km); after ``split_s`` (s since the start) lighter, so one decision's moment shows."""
    if not path.shape[0]:
        return
    cut = int(np.searchsorted(times, split_s, side="right")) if split_s is not None else path.shape[0]
    cut = max(cut, 1)
    ax.plot(path[:cut, 0] * _KM, path[:cut, 1] * _KM, color=_PATH_RGB, linewidth=1.9, zorder=4,
            label=("flown path" if split_s is None else "flown before the decision") if legend else None)
    if cut < path.shape[0]:
        ax.plot(path[cut - 1:, 0] * _KM, path[cut - 1:, 1] * _KM, color=_PATH_RGB, alpha=0.35, linewidth=1.5,
                zorder=4, label="flown after the decision" if legend else None)
    ax.plot(path[0, 0] * _KM, path[0, 1] * _KM, "o", color=_PATH_RGB, markersize=7, zorder=8,
            label="start" if legend and legend_ends else None)
    ax.plot(path[-1, 0] * _KM, path[-1, 1] * _KM, "s", color=_PATH_RGB, markerfacecolor="white", markersize=6,
            zorder=8, label="end" if legend and legend_ends else None)


def _draw_tree(ax: Any, tree: Mapping[str, Any], cmap: Any, norm: Any) -> None:
    """Each node joined to its parent (km), coloured and thickened by the visits of the edge (log scale)."""
    pos = np.asarray(tree["position"], dtype=float).reshape(-1, 3)
    parent = np.asarray(tree["parent"], dtype=int)
    visits = np.asarray(tree["visits"], dtype=float)
    kids = np.flatnonzero(parent >= 0)
    for node in kids[np.argsort(visits[kids], kind="stable")]:  # the most visited drawn last, on top
        a, b = pos[parent[node]], pos[node]
        f = float(norm(np.log1p(visits[node])))
        ax.plot([a[0] * _KM, b[0] * _KM], [a[1] * _KM, b[1] * _KM], color=cmap(f), linewidth=0.6 + 2.0 * f,
                alpha=0.9, zorder=3, solid_capstyle="round")
    ax.plot(pos[0, 0] * _KM, pos[0, 1] * _KM, "o", color="black", markersize=4, zorder=9)


def _frame(ax: Any, points: Sequence[np.ndarray], pad_frac: float, pad_km: float) -> None:
    """Axis limits (km) around the (N, 2) points given in metres, padded (``_fill_box`` makes them equal)."""
    pts = np.vstack([p.reshape(-1, 2) for p in points if p.size]) if points else np.zeros((0, 2))
    pts = pts[np.isfinite(pts).all(axis=1)] * _KM
    if pts.size:
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        pad = pad_frac * float(max(hi - lo)) + pad_km
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.grid(True, color="0.92", linewidth=0.6)
    ax.set_axisbelow(True)


def _fill_box(ax: Any) -> None:
    """Widen the x or the y limits so that one km is as long on both axes and the map fills its laid-out box
    (call after a layout pass)."""
    box = ax.get_window_extent()
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    want = (x1 - x0) / (y1 - y0) * box.height / box.width  # > 1: the y range must grow
    if want > 1:
        extra = (y1 - y0) * (want - 1) / 2
        ax.set_ylim(y0 - extra, y1 + extra)
    else:
        extra = (x1 - x0) * (1 / want - 1) / 2
        ax.set_xlim(x0 - extra, x1 + extra)
    ax.set_aspect("equal", adjustable="box")


def traffic_tracks(log: FlightLog) -> dict[str, np.ndarray]:
    """The other aircraft of /traffic: callsign (or ICAO address in hex) -> (K, 3) x, y, alt MSL (m) as recorded,
    in time order."""
    tracks: dict[str, list[tuple[float, float, float]]] = {}
    for picture in log.payloads(t.TRAFFIC.name):
        for a in picture.get("aircraft", ()):
            name = str(a.get("callsign") or f"{int(a.get('icao', 0)):06X}")
            tracks.setdefault(name, []).append((float(a["x_m"]), float(a["y_m"]), float(a["alt_m_msl"])))
    return {name: np.array(points) for name, points in tracks.items()}


def plot(log: FlightLog, png: str | Path, decision: int | None = None, dpi: int = 100) -> Path:
    """Write the flight's plot to ``png`` (runway frame from above, km):

    left, the whole flight: the rule regions (those the flight's rules name coloured), the runway, the other traffic
    the vehicle reported (/traffic, dashed grey) and the flown path; top right, decision K (``decision``, 1-based;
    default the middle one) close up: its search tree coloured by visits, the chosen primitive's predicted path, the
    path flown before (dark) and after (light); bottom right, the robustness (m) of the flown trace per rule at each
    decision and at the end.
    Returns the path written; ConfigError when it cannot be written or K is out of range."""
    from matplotlib import colormaps
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    summary = summarize(log)
    rows = timeline(log)
    decisions = log.payloads(t.PLANNER_DECISION.name)
    k = pick_decision(len(decisions), decision)
    dec = decisions[k]
    step = int(dec.get("step", k))
    tree = next((tr for tr in log.payloads(t.PLANNER_TREE.name) if int(tr.get("step", -1)) == step), None)
    times, path = _path_xy(log)
    regions = dict(sorted(regions_of(log).items(), key=lambda kv: kv[1][2]))  # faint ones first
    active_boxes = [np.array(fg.drawn_box(lo, hi))[:, :2] for lo, hi, on in regions.values() if on]
    runway = np.array([[0.0, 0.0], [airfield.RUNWAY_LENGTH_M, 0.0]])
    decision_s = rows[k].time_s
    chosen = f"decision {k + 1}: {dec.get('primitive', {}).get('name', '?')}"

    fig = Figure(figsize=(14.0, 7.6), layout="constrained")
    grid = fig.add_gridspec(2, 2, width_ratios=[1.3, 1.0], height_ratios=[1.15, 1.0])
    ax = fig.add_subplot(grid[:, 0])
    ax_tree = fig.add_subplot(grid[0, 1])
    ax_rho = fig.add_subplot(grid[1, 1])

    # the whole flight
    _draw_regions(ax, regions, labels=True)
    _draw_runway(ax)
    traffic = traffic_tracks(log)
    for i, (callsign, track) in enumerate(sorted(traffic.items())):
        ax.plot(track[:, 0] * _KM, track[:, 1] * _KM, color="0.45", linewidth=0.9, linestyle=(0, (3, 1.5)),
                zorder=4, label="other traffic (ADS-B)" if i == 0 else None)
        ax.annotate(callsign, track[-1, :2] * _KM, fontsize=7, color="0.3", zorder=4)
    _draw_path(ax, times, path, None, legend=True)
    if tree is not None:
        tp = np.asarray(tree["position"], dtype=float)[:, :2] * _KM
        lo, hi = np.nanmin(tp, axis=0), np.nanmax(tp, axis=0)
        from matplotlib.patches import Rectangle

        ax.add_patch(Rectangle(tuple(lo - 0.15), *(hi - lo + 0.3), facecolor="none", edgecolor="black",
                               linewidth=0.9, linestyle=(0, (1, 1.5)), zorder=9, label=f"tree of decision {k + 1}"))
    _frame(ax, [path[:, :2], runway, *active_boxes], 0.05, 0.4)
    ax.set_xlabel("x (km, along runway 08 \u2192 26)")
    ax.set_ylabel("y (km, left of runway 08 \u2192 26)")
    ax.legend(loc="best", fontsize=8, framealpha=0.9)
    what = summary.result.replace("_", " ") if summary.result else "recording cut short"
    ax.set_title(f"{summary.scenario or 'flight'}: {what} after {summary.decisions} decisions, "
                 f"{summary.flight_time_s:.0f} s", fontsize=11)

    # decision K close up
    cmap = colormaps["viridis"]
    _draw_regions(ax_tree, regions, labels=False)
    _draw_runway(ax_tree)
    _draw_path(ax_tree, times, path, decision_s, legend=True, legend_ends=False)
    near: list[np.ndarray] = []
    if tree is not None:
        visits = np.asarray(tree["visits"], dtype=float)
        top = float(visits[1:].max()) if visits.size > 1 else 1.0
        norm = Normalize(0.0, float(np.log1p(max(top, 1.0))))
        _draw_tree(ax_tree, tree, cmap, norm)
        near.append(np.asarray(tree["position"], dtype=float)[:, :2])
        from matplotlib.cm import ScalarMappable

        cbar = fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax_tree, shrink=0.85, pad=0.01, aspect=22)
        ticks = [v for v in (1, 3, 10, 30, 100, 300, 1000, 3000, 10000) if v <= top]
        cbar.set_ticks([float(np.log1p(v)) for v in ticks], labels=[str(v) for v in ticks])
        cbar.set_label("visits per edge", fontsize=9)
    predicted = np.asarray(dec.get("predicted_path") or [], dtype=float).reshape(-1, 3)
    start = np.asarray(dec.get("planned_from") or [np.nan] * 3, dtype=float).reshape(-1)[:3]
    if predicted.shape[0]:
        line = np.vstack([start[None, :], predicted]) if np.isfinite(start).all() else predicted
        ax_tree.plot(line[:, 0] * _KM, line[:, 1] * _KM, color="black", linewidth=2.4, linestyle=(0, (2, 1.2)),
                     zorder=10, label=chosen)
        near.append(line[:, :2])
    _frame(ax_tree, near or [path[:, :2]], 0.12, 0.25)
    ax_tree.set_xlabel("x (km)")
    ax_tree.set_ylabel("y (km)")
    ax_tree.legend(loc="best", fontsize=7.5, framealpha=0.9)
    ax_tree.set_title(f"search tree of decision {k + 1} at t = {decision_s:.0f} s "
                      f"({rows[k].simulations} simulations)", fontsize=10)

    # robustness over time
    names = sorted({n for r in rows for n in r.flown_robustness} | set(summary.robustness))
    for i, name in enumerate(names):
        rgb = fg.REGION_PALETTE[i % len(fg.REGION_PALETTE)]
        # an infinite robustness (a bounded operator past the end of the trace) has no place on the axis
        judged = [(r.time_s, v) for r in rows if (v := r.flown_robustness.get(name)) is not None and math.isfinite(v)]
        ts, vs = [a for a, _ in judged], [b for _, b in judged]
        final = summary.robustness.get(name)
        if final is not None and not math.isfinite(final):
            final = None
        if final is not None and summary.complete and times.size:
            ts, vs = [*ts, float(times[-1])], [*vs, final]
        if not ts:
            continue
        ax_rho.plot(ts, vs, "-o", color=rgb, markersize=3.2, linewidth=1.6, label=name)
        if final is not None:
            ax_rho.annotate(f"final {final:.1f} m", (ts[-1], vs[-1]), xytext=(-6, 9 if final > 0 else -12),
                            textcoords="offset points", ha="right", va="center", fontsize=8, color=rgb,
                            bbox={"boxstyle": "round,pad=0.15", "facecolor": "white", "edgecolor": "none",
                                  "alpha": 0.8})
    ax_rho.axhline(0.0, color="0.3", linewidth=0.9)
    ax_rho.axvline(decision_s, color="0.4", linewidth=0.9, linestyle=":", label=f"decision {k + 1}")
    ax_rho.set_yscale("symlog", linthresh=_RHO_LINEAR_M)
    y_lo, y_hi = ax_rho.get_ylim()
    y_lo, y_hi = min(y_lo, -_RHO_LINEAR_M), max(y_hi, 3 * _RHO_LINEAR_M)
    ax_rho.axhspan(0.0, y_hi, color=(0.2, 0.7, 0.3, 0.08), zorder=0)
    ax_rho.set_ylim(y_lo, y_hi)
    decades = sorted([0.0] + [v for e in range(2, 7) for v in (-(10.0**e), 10.0**e) if y_lo <= v <= y_hi])
    ax_rho.set_yticks(decades, labels=[f"{v:,.0f}" for v in decades])
    ax_rho.minorticks_off()
    ax_rho.text(0.01, 0.97, "satisfied (> 0)", transform=ax_rho.transAxes, fontsize=8, color=(0.1, 0.5, 0.2),
                va="top")
    ax_rho.set_xlabel("time since the start (s of simulation)")
    ax_rho.set_ylabel("robustness (m, symlog)")
    ax_rho.grid(True, color="0.92", linewidth=0.6)
    ax_rho.set_title("robustness of the flown trace at each decision", fontsize=10)
    ax_rho.legend(loc="lower right", fontsize=8, framealpha=0.9)
    if summary.recovered:
        fig.suptitle(f"recovered: {summary.recovery_note}", fontsize=9, color="#a04000")

    fig.draw_without_rendering()  # lay out once, then make the maps' km square in the boxes they got
    _fill_box(ax)
    _fill_box(ax_tree)
    fig.set_layout_engine("none")  # keep that layout: a second pass could resize the boxes
    out = Path(png)
    try:
        fig.savefig(out, dpi=dpi)
    except OSError as e:
        raise ConfigError(f"cannot write the plot to {out}: {e.strerror or e}") from e
    except ValueError as e:  # matplotlib: an unknown image format
        raise ConfigError(f"cannot write the plot to {out}: {e}") from e
    return out


# -- the command --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReplayOptions:
    """What ``replay`` was asked: the file; ``steps`` the timeline; ``plot`` a PNG path and ``decision`` the tree it
    draws (1-based); ``gcs`` a station URL to re-stream to at ``speed`` times real time; ``json`` the last line."""

    file: str
    steps: bool = False
    plot: str | None = None
    decision: int | None = None
    gcs: str | None = None
    speed: float = 1.0
    json: bool = False

    def __post_init__(self) -> None:
        if self.gcs:
            check_url(self.gcs)  # a bad URL is found before any work
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise ConfigError(f"--speed must be a positive number, got {self.speed!r}")


def replay(options: ReplayOptions) -> int:
    """The ``replay`` command: summary (always), timeline (``steps``), plot (``plot``), JSON (``json``, the last
    line). Exit 0; a missing or unreadable file raises DataError (exit 2)."""
    log = load(options.file)
    summary = summarize(log)
    rows = timeline(log)
    out = sys.stderr if options.json else sys.stdout
    print(format_summary(summary), file=out, flush=True)
    if options.steps:
        print(format_timeline(rows), file=out, flush=True)
    plot_path = None
    if options.plot:
        plot_path = str(plot(log, options.plot, options.decision))
        print(f"plot written to {plot_path}", file=out, flush=True)
    elif options.decision is not None:
        pick_decision(len(rows), options.decision)  # validate it even without --plot
    if options.gcs:
        from app.restream import restream

        sent = restream(options.file, options.gcs, options.speed, say=lambda m: print(m, file=out, flush=True))
        how = "stopped by Ctrl-C" if sent.interrupted else "done"
        print(f"re-streaming {how}: {sent.states} telemetry samples, {sent.decisions} decision(s), "
              f"{sent.missions_served} mission(s) fetched by the station, in {sent.wall_s:.1f} s", file=out,
              flush=True)
    if options.json:
        print_json(summary_json(summary, rows if options.steps else None, plot_path))
    return EXIT_OK
