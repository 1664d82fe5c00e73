"""Demonstrations: TrajAir scenes read into per-aircraft tracks and training windows, and a stochastic pilot
model that generates KBTP traffic in TrajAir's format (the embedded default set).

Files (TrajAir's format, see ``planner.traces``): one scene per text file, space-delimited rows
``Frame ID x y z headwind crosswind``; Frame in seconds at 1 Hz, x y z in kilometres in the runway frame
(z MSL), wind in m/s. ``headwind`` is the wind component along +x (the direction the air moves toward), so it
is positive when the wind favours runway 26; ``crosswind`` is the component along +y. Together they are the
(wx, wy) air-mass velocity that ``core.kinematic.step`` takes.

Everything returned here is SI: metres (runway frame, z MSL), seconds, m/s.

Tracks. Rows are grouped by (file, aircraft id) and sorted by frame. Gaps of at most ``max_gap_s`` seconds
(default MAX_INTERPOLATED_GAP_S = 3 s, i.e. up to 2 missing samples) are filled by linear interpolation of
position and wind (flagged in ``Track.interpolated``); a longer gap splits the aircraft into separate tracks.
A repeated frame with the same values is dropped; with different values it is a DataError naming both lines.
Frames must be whole seconds apart (a 1 Hz file).

Goal label of a track: the goal its flight reached (``core.airfield.classify`` of its states): the last
runway goal (R08, R26) if its samples ever enter a landing box, otherwise the sector where it last crossed the
terminal circle outbound (the sector of the first sample of its final run of samples beyond
TERMINAL_RADIUS_M), otherwise -1 (no goal: pattern work, a track cut short).

Windows. For each track and each current sample k with HISTORY_S samples up to and including k and FUTURE_S
samples after it: ``history`` = positions k-10..k (11, 3), ``future`` = positions k+1..k+20 (20, 3), absolute,
metres, runway frame; plus the track's goal label and the wind at k. ``Windows.relative()`` gives both
relative to the current position (history[:, -1]), optionally rotated into the current course frame.

Generator (``generate_demos``, ``default_demos``). A stochastic pilot model flies KBTP traffic with
``core.kinematic.step`` (waypoint guidance with bank and roll-rate limits, in a slowly drifting wind) and writes
it in TrajAir's format. Each day draws a wind, which picks the runway (into the wind; 26 in light wind more
often than 08), and a Poisson number of flights at uniform times. Arrivals start 9.6-11.5 km out on a uniform
bearing; compliant ones fly the standard left-hand pattern: a 45-degree entry to the downwind (crossing
midfield 700-1000 ft above the pattern first when they come from the other side), base, final, ending just
past the threshold at 45-65 ft. About a third break the rules: straight-in (only from the approach side),
right-hand pattern, or an early base (turned within 400 m of the threshold). Departures lift off, climb
straight out to 750-1150 ft above the field, turn toward their sector's departure gate (6 km out) and leave
past 9.7-11 km; a tenth of those that must turn 45 degrees or more turn early (250-480 ft). Pilots differ in
pattern width (0.8-1.45 km), base extension (1-2.4 km), pattern altitude (+-200 ft), glide angle (3-4.5 deg),
speeds, bank (20-30 deg), climb and descent rates and guidance gains. Positions get ADS-B-like AR(1) noise
(4 m horizontal, 2 m vertical, correlation 0.95 per second) and are written in km to 0.1 m. ``FlightInfo`` holds
each flight's intent and its verdict under each default rule; ``DemoSet.compliance`` the fractions.
"""

from __future__ import annotations

import json
import logging
import math
import re
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from core import airfield, angles, units
from core.errors import ConfigError, DataError
from core.kinematic import CHI, STATE_DIM, VS, V, X, Y, Z, horizontal_speed, step
from planner.traces import TrajAirRow, read_trajair_scene, states_from_positions

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
Float32Array = NDArray[np.float32]

#: Samples of history (including the current one) and of future in a window, at 1 Hz.
HISTORY_S: Final = 11
FUTURE_S: Final = 20
#: Gaps up to this long (s, inclusive) between consecutive frames of one aircraft are interpolated.
MAX_INTERPOLATED_GAP_S: Final = 3.0
#: Frame spacing must be a whole number of seconds within this tolerance (s).
_FRAME_TOLERANCE_S: Final = 1e-6
NO_GOAL: Final = -1


# ---------------------------------------------------------------------------------------------------------------
# Tracks
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Track:
    """One aircraft's continuous 1 Hz trajectory from one scene file.

    ``t`` (T,) s (the file's frames); ``positions`` (T, 3) m, runway frame, z MSL; ``wind`` (T, 2) m/s
    (headwind = +x, crosswind = +y component of the air's motion); ``interpolated`` (T,) True where the
    sample was filled across a gap; ``goal`` the goal label (airfield goal index 0..9, or NO_GOAL = -1);
    ``source`` the file, ``aircraft`` its id in the file, ``line`` the file line of its first row.
    """

    source: str
    aircraft: str
    t: Array
    positions: Array
    wind: Array
    interpolated: BoolArray
    goal: int
    line: int

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def goal_name(self) -> str:
        """The goal label's name ("N" ... "R26"), or "none"."""
        return airfield.GOAL_NAMES[self.goal] if self.goal >= 0 else "none"

    def states(self) -> Array:
        """States (T, 6) in the ``core.kinematic`` layout, from positions (``planner.traces.states_from_positions``:
        course and speed of the ground velocity by central differences, so from this aircraft's own samples)."""
        return states_from_positions(self.positions)

    @property
    def runway(self) -> str:
        """The runway in use for this flight: "08" or "26". A landing's runway; else the departure runway when
        the track starts low over the field heading along the runway; else the wind's (headwind >= 0: 26)."""
        if self.goal == airfield.GOAL_R08:
            return "08"
        if self.goal == airfield.GOAL_R26:
            return "26"
        dep = departure_runway(self.positions)
        if dep is not None:
            return dep
        return "26" if float(np.mean(self.wind[:, 0])) >= 0.0 else "08"


#: A track that starts at or below this height above the field (m) over the runway may be a departure.
DEPARTURE_DETECT_AGL_M: Final = 150.0


def departure_runway(positions: Array) -> str | None:
    """"08" or "26" when the track (T, 3) starts within DEPARTURE_DETECT_AGL_M of the field, over the runway's
    extent (plus 1 km), climbing away along the runway; else None."""
    p = np.asarray(positions, dtype=float)
    n = min(len(p), 15)
    if n < 3:
        return None
    agl0 = p[0, 2] - airfield.FIELD_ELEVATION_M
    if agl0 > DEPARTURE_DETECT_AGL_M or abs(p[0, 1]) > 300.0:
        return None
    if not (-1000.0 <= p[0, 0] <= airfield.RUNWAY_LENGTH_M + 1000.0):
        return None
    d = p[n - 1] - p[0]
    if d[2] <= 0.0 or math.hypot(d[0], d[1]) < 1e-6:
        return None
    along = d[0] / math.hypot(d[0], d[1])
    if along >= 0.9:
        return "08"
    if along <= -0.9:
        return "26"
    return None


def track_goal(positions: Array) -> int:
    """Goal label (0..9) of a track's positions (T, 3) m, or NO_GOAL; see the module docstring."""
    p = np.asarray(positions, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"positions must be (T, 3), got shape {p.shape}")
    if len(p) < 2:
        return NO_GOAL
    codes = airfield.classify(states_from_positions(p))
    runway_hits = np.flatnonzero((codes == airfield.GOAL_R08) | (codes == airfield.GOAL_R26))
    if runway_hits.size:
        return int(codes[runway_hits[-1]])
    cx, cy = airfield.FIELD_CENTER_XY_M
    far = np.hypot(p[:, 0] - cx, p[:, 1] - cy) >= airfield.TERMINAL_RADIUS_M
    if not far.any():
        return NO_GOAL
    last = int(np.flatnonzero(far)[-1])
    first = last
    while first > 0 and far[first - 1]:
        first -= 1
    if first == 0:
        return NO_GOAL  # never inside the terminal circle: it only passed by the edge of the area
    return int(airfield.sector_of_bearing(
        airfield.RUNWAY_BEARING_DEG - math.degrees(math.atan2(p[first, 1] - cy, p[first, 0] - cx))))


def _tracks_of_rows(source: str, rows: Sequence[TrajAirRow], max_gap_s: float, min_samples: int) -> list[Track]:
    by_id: dict[str, list[TrajAirRow]] = {}
    for r in rows:
        by_id.setdefault(r.aircraft, []).append(r)
    out: list[Track] = []
    for aircraft in sorted(by_id, key=_id_sort_key):
        mine = sorted(by_id[aircraft], key=lambda r: (r.frame, r.line))
        kept: list[TrajAirRow] = [mine[0]]
        for r in mine[1:]:
            prev = kept[-1]
            if abs(r.frame - prev.frame) <= _FRAME_TOLERANCE_S:
                if (r.x_m, r.y_m, r.z_m, r.headwind_m_s, r.crosswind_m_s) != (
                        prev.x_m, prev.y_m, prev.z_m, prev.headwind_m_s, prev.crosswind_m_s):
                    raise DataError(f"{source}, line {r.line}: aircraft {aircraft} has frame {r.frame:g} twice "
                                    f"with different values (first at line {prev.line})")
                continue
            dt = r.frame - prev.frame
            if abs(dt - round(dt)) > _FRAME_TOLERANCE_S:
                raise DataError(f"{source}, line {r.line}: aircraft {aircraft}: frame {r.frame:g} is not a whole "
                                f"number of seconds after frame {prev.frame:g}; the file must be 1 Hz")
            kept.append(r)
        # split at long gaps, interpolate short ones
        pieces: list[list[TrajAirRow]] = [[kept[0]]]
        for r in kept[1:]:
            if r.frame - pieces[-1][-1].frame > max_gap_s + _FRAME_TOLERANCE_S:
                pieces.append([r])
            else:
                pieces[-1].append(r)
        for piece in pieces:
            tr = _track_of_piece(source, aircraft, piece)
            if len(tr) >= min_samples:
                out.append(tr)
    return out


def _id_sort_key(aircraft: str) -> tuple[int, float, str]:
    try:
        return (0, float(aircraft), aircraft)
    except ValueError:
        return (1, 0.0, aircraft)


def _track_of_piece(source: str, aircraft: str, piece: list[TrajAirRow]) -> Track:
    t_raw = np.array([r.frame for r in piece])
    vals = np.array([[r.x_m, r.y_m, r.z_m, r.headwind_m_s, r.crosswind_m_s] for r in piece])
    t = np.arange(int(round(t_raw[-1] - t_raw[0])) + 1, dtype=float) + t_raw[0]
    if len(t) == len(t_raw):
        filled = vals
        interp = np.zeros(len(t), dtype=bool)
    else:
        filled = np.stack([np.interp(t, t_raw, vals[:, j]) for j in range(vals.shape[1])], axis=1)
        interp = np.ones(len(t), dtype=bool)
        interp[np.round(t_raw - t_raw[0]).astype(np.int64)] = False
    pos = np.ascontiguousarray(filled[:, :3])
    return Track(source, aircraft, t, pos, np.ascontiguousarray(filled[:, 3:]), interp, track_goal(pos),
                 piece[0].line)


def scene_files(path: str | Path) -> list[Path]:
    """The scene files of ``path``: the file itself, or every ``*.txt`` below a directory (recursive, sorted).
    DataError when the path does not exist or a directory holds no scene."""
    p = Path(path)
    if p.is_file():
        return [p]
    if p.is_dir():
        files = sorted(f for f in p.rglob("*.txt") if f.is_file())
        if not files:
            raise DataError(f"{p}: no TrajAir scene files (*.txt) in this directory tree")
        return files
    raise DataError(f"{p}: no such file or directory")


def read_tracks(path: str | Path, *, max_gap_s: float = MAX_INTERPOLATED_GAP_S, min_samples: int = 2) -> list[Track]:
    """Every track of a scene file or of a directory tree of them (``scene_files``), in file then id order.

    ``max_gap_s``: frame gaps up to this (s) are interpolated, longer ones split a track (0 or 1: split at
    every gap). Tracks shorter than ``min_samples`` are dropped. Malformed rows raise DataError with file and line.
    """
    if not (math.isfinite(max_gap_s) and max_gap_s >= 0):
        raise ValueError(f"max_gap_s must be a finite number >= 0, got {max_gap_s!r}")
    if min_samples < 1:
        raise ValueError(f"min_samples must be at least 1, got {min_samples!r}")
    tracks: list[Track] = []
    for f in scene_files(path):
        tracks.extend(_tracks_of_rows(str(f), read_trajair_scene(f), max(max_gap_s, 1.0), min_samples))
    return tracks


def split_tracks(tracks: Sequence[Track], val_fraction: float, seed: int = 0) -> tuple[list[Track], list[Track]]:
    """Split tracks into (train, validation) by scene file, so that no scene is in both; ``val_fraction`` of
    the files (at least one when there are two or more) go to validation, chosen by ``seed``."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction!r}")
    files = sorted({t.source for t in tracks})
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(files))
    n_val = int(round(val_fraction * len(files)))
    if val_fraction > 0 and n_val == 0 and len(files) >= 2:
        n_val = 1
    val_files = {files[i] for i in order[:n_val]}
    return [t for t in tracks if t.source not in val_files], [t for t in tracks if t.source in val_files]


# ---------------------------------------------------------------------------------------------------------------
# Windows
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Windows:
    """N training windows (float32 arrays; metres, runway frame, z MSL).

    ``history`` (N, HISTORY_S, 3): positions at t-10 .. t (the current position is ``history[:, -1]``);
    ``future`` (N, FUTURE_S, 3): positions at t+1 .. t+20; ``goal`` (N,) int64 goal label of the track
    (airfield goal index, or NO_GOAL); ``wind`` (N, 2) m/s (headwind, crosswind) at t; ``track`` (N,) int64 index
    of the window's track in the sequence given to ``make_windows``; ``t`` (N,) float64 the current frame, s.
    """

    history: Float32Array
    future: Float32Array
    goal: IntArray
    wind: Float32Array
    track: IntArray
    t: Array

    def __len__(self) -> int:
        return int(self.goal.shape[0])

    @property
    def current(self) -> Float32Array:
        """(N, 3) current positions, m."""
        return self.history[:, -1, :]

    def current_course(self) -> Float32Array:
        """(N,) course (rad, from +x, CCW) of the last history step (the chord t-1 -> t)."""
        d = self.history[:, -1, :2] - self.history[:, -2, :2]
        return np.arctan2(d[:, 1], d[:, 0]).astype(np.float32)

    def relative(self, heading_frame: bool = False) -> tuple[Float32Array, Float32Array]:
        """(history (N, 11, 3), future (N, 20, 3)) minus the current position: history[:, -1] becomes 0.

        With ``heading_frame`` the horizontal axes are also rotated by -course (``current_course``), so +x is
        the direction of the last history step and +y 90 degrees left of it; z stays an altitude difference (m).
        """
        c = self.current[:, None, :]
        h = self.history - c
        f = self.future - c
        if heading_frame:
            chi = self.current_course()
            cs, sn = np.cos(chi)[:, None], np.sin(chi)[:, None]
            for a in (h, f):
                x, y = a[..., 0].copy(), a[..., 1].copy()
                a[..., 0] = cs * x + sn * y
                a[..., 1] = -sn * x + cs * y
        return h, f

    def goal_onehot(self) -> Float32Array:
        """(N, 10) one-hot of the goal label (a zero row for NO_GOAL)."""
        out = np.zeros((len(self), airfield.N_GOALS), dtype=np.float32)
        ok = self.goal >= 0
        out[np.flatnonzero(ok), self.goal[ok]] = 1.0
        return out

    def subset(self, index: IntArray | BoolArray | slice) -> Windows:
        """The windows selected by ``index`` (any numpy index over N)."""
        return Windows(self.history[index], self.future[index], self.goal[index], self.wind[index],
                       self.track[index], self.t[index])


def make_windows(tracks: Sequence[Track], *, stride: int = 1, history_s: int = HISTORY_S, future_s: int = FUTURE_S,
                 require_goal: bool = True) -> Windows:
    """Windows from every track long enough (history_s + future_s samples), every ``stride`` samples.

    ``require_goal``: skip tracks whose goal label is NO_GOAL. Windows never span two tracks.
    """
    if stride < 1 or history_s < 1 or future_s < 1:
        raise ValueError(f"stride, history_s and future_s must be >= 1, got {stride}, {history_s}, {future_s}")
    span = history_s + future_s
    hs: list[Float32Array] = []
    fs: list[Float32Array] = []
    goals: list[IntArray] = []
    winds: list[Float32Array] = []
    idx: list[IntArray] = []
    ts: list[Array] = []
    for i, tr in enumerate(tracks):
        if len(tr) < span or (require_goal and tr.goal < 0):
            continue
        pos = tr.positions.astype(np.float32)
        w = np.lib.stride_tricks.sliding_window_view(pos, span, axis=0)[::stride]  # (n, 3, span)
        w = np.moveaxis(w, -1, 1)  # (n, span, 3)
        n = w.shape[0]
        cur = np.arange(n) * stride + history_s - 1
        hs.append(np.ascontiguousarray(w[:, :history_s]))
        fs.append(np.ascontiguousarray(w[:, history_s:]))
        goals.append(np.full(n, tr.goal, dtype=np.int64))
        winds.append(tr.wind[cur].astype(np.float32))
        idx.append(np.full(n, i, dtype=np.int64))
        ts.append(tr.t[cur])
    if not hs:
        return Windows(np.zeros((0, history_s, 3), np.float32), np.zeros((0, future_s, 3), np.float32),
                       np.zeros(0, np.int64), np.zeros((0, 2), np.float32), np.zeros(0, np.int64), np.zeros(0))
    return Windows(np.concatenate(hs), np.concatenate(fs), np.concatenate(goals), np.concatenate(winds),
                   np.concatenate(idx), np.concatenate(ts))


def load_windows(path: str | Path, *, stride: int = 1, max_gap_s: float = MAX_INTERPOLATED_GAP_S,
                 require_goal: bool = True) -> tuple[list[Track], Windows]:
    """``read_tracks(path)`` and ``make_windows`` of them in one call."""
    tracks = read_tracks(path, max_gap_s=max_gap_s)
    return tracks, make_windows(tracks, stride=stride, require_goal=require_goal)


# ---------------------------------------------------------------------------------------------------------------
# The stochastic pilot model (the embedded default demonstration set)
# ---------------------------------------------------------------------------------------------------------------
#
# Each flight is a list of waypoints with target altitudes and airspeeds, built in a "pattern frame" in which
# every runway looks like runway 26 (as in planner.guide): landing toward -x', left traffic on y' < 0. Runway 08's
# pattern frame is the runway frame rotated by 180 degrees about the runway midpoint (x' = L - x, y' = -y, an
# involution); a right-hand pattern mirrors y'. The pilots fly the waypoints with core.kinematic.step at
# PILOT_DT_S sub-steps: L1 lateral guidance (Park, Deyst and How 2004) with fly-by waypoints, bank and roll-rate
# limits, first-order altitude and airspeed control with climb/descent-rate limits, in the day's wind. Flights do
# not see each other (no sequencing or spacing between aircraft).

#: Seed and size of the embedded default set, and the generator's version (part of the cache directory name,
#: so that a changed generator never reuses an old cache).
DEFAULT_SEED: Final = 8026
DEFAULT_DAYS: Final = 20
GENERATOR_VERSION: Final = 1
MANIFEST_NAME: Final = "manifest.json"

#: Guidance sub-step (s); samples are recorded every 1 s.
PILOT_DT_S: Final = 0.5
_L: Final = airfield.RUNWAY_LENGTH_M
_FT: Final = units.FT_TO_M
_KT: Final = units.KT_TO_M_S
_FIELD: Final = airfield.FIELD_ELEVATION_M
_G: Final = 9.81

#: Strongest mean wind of a day (m/s, about 19 kt): stronger days are capped (training traffic stays home).
MAX_WIND_M_S: Final = 10.0

ARRIVAL_INTENTS: Final = ("compliant", "straight_in", "right_hand", "early_base")
DEPARTURE_INTENTS: Final = ("compliant", "early_turn")
BREAKING_INTENTS: Final = ("straight_in", "right_hand", "early_base", "early_turn")


@dataclass(frozen=True)
class PilotModelConfig:
    """Traffic and noise parameters of the generator (per day of ``day_length_s`` seconds of traffic).

    ``rule_breaking_fraction`` of the arrivals break the pattern rules (straight-in when they come from the
    approach side, right-hand pattern, early base); ``early_turn_fraction`` of the departures that must turn
    at least 45 degrees turn below 700 ft. ADS-B-like noise: an AR(1) error per axis with standard deviations
    ``noise_horizontal_m`` / ``noise_vertical_m`` and one-second correlation ``noise_correlation``. The days
    from ``days - round(test_fraction * days)`` on are written to ``processed_data/test``, the others to
    ``processed_data/train``.
    """

    flights_per_day: float = 24.0
    day_length_s: float = 10.0 * 3600.0
    arrival_fraction: float = 0.5
    rule_breaking_fraction: float = 1.0 / 3.0
    early_turn_fraction: float = 0.1
    mean_wind_m_s: float = 4.0
    noise_horizontal_m: float = 4.0
    noise_vertical_m: float = 2.0
    noise_correlation: float = 0.95
    max_flight_s: int = 1500
    test_fraction: float = 0.15

    def __post_init__(self) -> None:
        checks = {
            "flights_per_day": self.flights_per_day > 0,
            "day_length_s": self.day_length_s >= 600.0,
            "arrival_fraction": 0.0 <= self.arrival_fraction <= 1.0,
            "rule_breaking_fraction": 0.0 <= self.rule_breaking_fraction <= 1.0,
            "early_turn_fraction": 0.0 <= self.early_turn_fraction <= 1.0,
            "mean_wind_m_s": 0.0 <= self.mean_wind_m_s <= 15.0,
            "noise_horizontal_m": self.noise_horizontal_m >= 0.0,
            "noise_vertical_m": self.noise_vertical_m >= 0.0,
            "noise_correlation": 0.0 <= self.noise_correlation < 1.0,
            "max_flight_s": self.max_flight_s >= 60,
            "test_fraction": 0.0 <= self.test_fraction < 1.0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ConfigError(f"PilotModelConfig: bad {name} = {getattr(self, name)!r}")


@dataclass(frozen=True)
class FlightInfo:
    """What the generator meant a flight to do, and what it did.

    ``file`` is relative to the set's root; ``aircraft`` its id in that file; ``kind`` "arrival" or
    "departure"; ``intent`` one of ARRIVAL_INTENTS / DEPARTURE_INTENTS; ``runway`` "08" or "26"; ``start`` and
    ``goal`` the scenario names (an arrival's start is the sector of its entry bearing, a departure's the
    runway); ``reached`` the goal label of the written track (``track_goal``, "none" if none); ``samples`` its
    length (s). ``satisfied`` maps each default rule that applies to the flight to its verdict on the written
    (noisy) track.
    """

    file: str
    aircraft: str
    kind: str
    intent: str
    runway: str
    start: str
    goal: str
    reached: str
    samples: int
    day: int
    satisfied: dict[str, bool] = field(default_factory=dict)

    @property
    def breaks_rules(self) -> bool:
        return self.intent in BREAKING_INTENTS

    @property
    def scenario(self) -> airfield.Scenario:
        return airfield.Scenario(self.start, self.goal)


@dataclass(frozen=True)
class RuleCompliance:
    """How many of the flights of one intent (or "all") to which a rule applies satisfy it."""

    rule: str
    intent: str
    flights: int
    satisfied: int

    @property
    def fraction(self) -> float:
        return self.satisfied / self.flights if self.flights else float("nan")


@dataclass(frozen=True)
class DemoSet:
    """A generated demonstration set on disk: ``root`` holds ``processed_data/train`` and ``processed_data/test``
    (TrajAir layout) and MANIFEST_NAME (the flights and the compliance report)."""

    root: Path
    seed: int
    days: int
    flights: tuple[FlightInfo, ...]
    compliance: tuple[RuleCompliance, ...]

    @property
    def train_dir(self) -> Path:
        return self.root / "processed_data" / "train"

    @property
    def test_dir(self) -> Path:
        return self.root / "processed_data" / "test"

    def tracks(self, split: str = "train", **kwargs: Any) -> list[Track]:
        """``read_tracks`` of "train", "test" or "all" (the whole root); kwargs go to ``read_tracks``."""
        where = {"train": self.train_dir, "test": self.test_dir, "all": self.root / "processed_data"}
        if split not in where:
            raise ValueError(f"split must be train, test or all, got {split!r}")
        return read_tracks(where[split], **kwargs)

    def compliance_table(self) -> list[tuple[str, str, int, int, float]]:
        """(rule, intent, flights, satisfied, fraction) rows, for printing."""
        return [(c.rule, c.intent, c.flights, c.satisfied, c.fraction) for c in self.compliance]


ProgressFn = Callable[[int, int], None]


@dataclass
class _Plan:
    """One flight's plan in the runway frame (built in the pattern frame, converted)."""

    kind: str
    intent: str
    runway: str
    start: str
    goal: str
    day: int
    t0: int
    state0: Array  # (6,)
    wps: Array  # (K, 2) m
    alts: Array  # (K,) m MSL, target at each waypoint
    speeds: Array  # (K,) m/s airspeed on the leg that ends at each waypoint
    turn_agl: Array  # (K,) m: leave the leg ending at this waypoint once this high above the field (NaN: no)
    direct: BoolArray  # (K,) fly the leg ending at this waypoint direct to it (pursuit) rather than along it
    end_radius: float  # departures: done beyond this distance from the field centre (m); NaN for arrivals
    l1_m: float
    bank_max_rad: float
    roll_rate_rad_s: float
    climb_max_m_s: float
    descent_max_m_s: float
    alt_gain_1_s: float


def _pattern_to_runway(xy: Array, runway: str) -> Array:
    """Pattern frame <-> runway frame (an involution), points (..., 2)."""
    p = np.array(xy, dtype=float)
    if runway == "08":
        p[..., 0] = _L - p[..., 0]
        p[..., 1] = -p[..., 1]
    return p


def _course_to_runway(chi: float, runway: str) -> float:
    return float(angles.wrap_course_rad(chi + (math.pi if runway == "08" else 0.0)))


def _wind_at(day_wind: Array, t_abs: Array) -> Array:
    """(T, 2) wind (m/s) at absolute times (s) of a day: the day's mean plus a slow drift."""
    mean, amp, period, phase = day_wind[0:2], day_wind[2:4], day_wind[4], day_wind[5]
    s = np.sin(2.0 * np.pi * np.asarray(t_abs, dtype=float)[:, None] / period + phase + np.array([0.0, 1.3]))
    return mean[None, :] + amp[None, :] * s


def _draw_day_wind(rng: np.random.Generator, cfg: PilotModelConfig) -> Array:
    speed = min(rng.gamma(2.0, cfg.mean_wind_m_s / 2.0), MAX_WIND_M_S)
    theta = rng.uniform(-math.pi, math.pi)
    mean = np.array([speed * math.cos(theta), speed * math.sin(theta)])
    amp = rng.uniform(0.0, 1.0, size=2)
    return np.array([mean[0], mean[1], amp[0], amp[1], rng.uniform(3600.0, 4 * 3600.0),
                     rng.uniform(0, 2 * math.pi)])


def _day_runway(rng: np.random.Generator, day_wind: Array) -> str:
    """Runway into the wind; in light wind (|headwind| < 1 m/s) the calm-wind runway 26 with p = 0.6."""
    h = float(day_wind[0])
    if h >= 1.0:
        return "26"
    if h <= -1.0:
        return "08"
    return "26" if rng.random() < 0.6 else "08"


def _arrival_plan(rng: np.random.Generator, cfg: PilotModelConfig, runway: str, day: int, t0: int) -> _Plan:
    bearing = rng.uniform(0.0, 360.0)
    radius = rng.uniform(9600.0, 11500.0)
    course_out = float(airfield.bearing_deg_to_course(bearing))
    cx, cy = airfield.FIELD_CENTER_XY_M
    start_rw = np.array([cx + radius * math.cos(course_out), cy + radius * math.sin(course_out)])
    xs, ys = _pattern_to_runway(start_rw, runway)
    intent = "compliant"
    if rng.random() < cfg.rule_breaking_fraction:
        options = ["right_hand", "early_base"] + (["straight_in"] if xs >= _L + 2000.0 else [])
        intent = options[int(rng.integers(len(options)))]
    tpa = airfield.PATTERN_ALTITUDE_M_MSL + float(np.clip(rng.normal(0.0, 25.0), -60.0, 60.0))
    cruise = rng.uniform(2800.0, 4500.0) * _FT
    past = rng.uniform(20.0, 90.0)
    end_alt = _FIELD + rng.uniform(45.0, 65.0) * _FT
    gamma = math.radians(rng.uniform(3.0, 4.5))
    v_cruise = rng.uniform(95.0, 115.0) * _KT
    v_final = rng.uniform(60.0, 70.0) * _KT
    bank = math.radians(rng.uniform(20.0, 30.0))
    pts: list[tuple[float, float]] = [(xs, ys)]
    alts = [cruise]
    speeds = [v_cruise]
    direct_to: set[int] = set()
    if intent == "straight_in":
        d = rng.uniform(2500.0, 6000.0)
        side = 1.0 if ys >= 0 else -1.0
        pts += [(_L + d + rng.uniform(1000.0, 1800.0), side * rng.uniform(600.0, 1200.0)), (_L + d, 0.0)]
        alts += [min(cruise, _FIELD + 15.0 + (d + 1400.0) * math.tan(gamma) + 60.0),
                 _FIELD + 15.0 + d * math.tan(gamma)]
        speeds += [rng.uniform(80.0, 95.0) * _KT, rng.uniform(70.0, 85.0) * _KT]
    else:
        sigma = 1.0 if intent == "right_hand" else -1.0
        width = rng.uniform(800.0, 1450.0)
        join_x = _L / 2.0 + rng.uniform(-400.0, 300.0)
        a = (rng.uniform(900.0, 1600.0) + 1500.0) / math.sqrt(2.0)
        e0 = (join_x - a, sigma * (width + a))
        if intent == "early_base":
            ext = rng.uniform(250.0, 400.0)
            descent_x = _L + ext - rng.uniform(1200.0, 1600.0)
            base_alt = _FIELD + rng.uniform(400.0, 550.0) * _FT
            bank = math.radians(rng.uniform(27.0, 30.0))
            v_base = rng.uniform(62.0, 68.0) * _KT
            v_final = rng.uniform(60.0, 65.0) * _KT
        else:
            ext = rng.uniform(1000.0, 2400.0)
            descent_x = _L + rng.uniform(-300.0, 200.0)
            base_alt = min(_FIELD + rng.uniform(600.0, 850.0) * _FT, tpa - 30.0)
            v_base = rng.uniform(68.0, 78.0) * _KT
        final_alt = min(_FIELD + 15.0 + ext * math.tan(gamma), base_alt - 30.0)
        v_downwind = rng.uniform(75.0, 90.0) * _KT
        if np.sign(ys) == -sigma and abs(ys) > 1000.0:
            # from the side away from the pattern: cross midfield 700-1000 ft above the pattern, then turn
            # back onto the 45-degree entry
            xc = _L / 2.0 + rng.uniform(-300.0, 300.0)
            cross_alt = max(tpa + rng.uniform(700.0, 1000.0) * _FT, 2750.0 * _FT)
            pts += [(xc, -sigma * 1500.0), (xc, sigma * (width + rng.uniform(2200.0, 2800.0)))]
            alts += [cross_alt, cross_alt]
            speeds += [rng.uniform(85.0, 100.0) * _KT] * 2
            direct_to.add(len(pts))  # the turn back toward the entry: direct to its first point
        pts += [e0, (join_x, sigma * width), (descent_x, sigma * width), (_L + ext, sigma * width),
                (_L + ext, 0.0)]
        alts += [tpa, tpa, tpa, base_alt, final_alt]
        speeds += [v_downwind, v_downwind, v_downwind, v_base, v_final]
    pts.append((_L - past, 0.0))
    alts.append(end_alt)
    speeds.append(v_final)
    wps = _pattern_to_runway(np.array(pts), runway)
    first = wps[1] - wps[0]
    chi0 = math.atan2(first[1], first[0]) + math.radians(rng.uniform(-20.0, 20.0))
    state0 = np.array([wps[0, 0], wps[0, 1], cruise, float(angles.wrap_course_rad(chi0)), v_cruise, 0.0])
    start = airfield.SECTOR_GOALS[int(airfield.sector_of_bearing(bearing))]
    return _Plan("arrival", intent, runway, start, "R" + runway, day, t0, state0, wps, np.array(alts),
                 np.array(speeds), np.full(len(pts), np.nan), np.isin(np.arange(len(pts)), list(direct_to)),
                 math.nan, rng.uniform(220.0, 380.0), bank,
                 math.radians(rng.uniform(10.0, 15.0)), rng.uniform(2.5, 4.0),
                 rng.uniform(3.0, 4.5) if intent != "early_base" else 5.5, rng.uniform(0.08, 0.15))


def _departure_plan(rng: np.random.Generator, cfg: PilotModelConfig, runway: str, day: int, t0: int) -> _Plan:
    k = int(rng.integers(8))
    goal = airfield.SECTOR_GOALS[k]
    sector_course = float(airfield.bearing_deg_to_course(45.0 * k))
    runway_course = _course_to_runway(math.pi, runway)
    turn = abs(float(angles.wrap_course_rad(sector_course - runway_course)))
    intent = "compliant"
    if turn >= math.radians(45.0) and rng.random() < cfg.early_turn_fraction:
        intent = "early_turn"
    turn_agl = (rng.uniform(250.0, 480.0) if intent == "early_turn" else rng.uniform(750.0, 1150.0)) * _FT
    x0 = _L - rng.uniform(350.0, 700.0)
    y0 = rng.normal(0.0, 3.0)
    z0 = _FIELD + rng.uniform(20.0, 50.0) * _FT
    cruise = rng.uniform(2500.0, 5000.0) * _FT
    cx, cy = airfield.FIELD_CENTER_XY_M
    gate_c = sector_course + math.radians(rng.uniform(-4.0, 4.0))
    gate_r = 6000.0 + rng.uniform(-500.0, 500.0)
    exit_c = sector_course + math.radians(rng.uniform(-4.0, 4.0))
    pattern_pts = _pattern_to_runway(np.array([[x0, y0], [-6000.0, 0.0]]), runway)
    gate = (cx + gate_r * math.cos(gate_c), cy + gate_r * math.sin(gate_c))
    exit_pt = (cx + 13000.0 * math.cos(exit_c), cy + 13000.0 * math.sin(exit_c))
    wps = np.vstack([pattern_pts, [gate, exit_pt]])
    v_climb = rng.uniform(65.0, 78.0) * _KT
    v_out = rng.uniform(80.0, 105.0) * _KT
    climb = rng.uniform(2.5, 4.5)
    state0 = np.array([wps[0, 0], wps[0, 1], z0, runway_course, v_climb, climb])
    turn_at = np.array([np.nan, turn_agl, np.nan, np.nan])
    return _Plan("departure", intent, runway, "R" + runway, goal, day, t0, state0, wps,
                 np.array([z0, cruise, cruise, cruise]), np.array([v_climb, v_climb, v_out, v_out]), turn_at,
                 np.array([False, False, True, False]),
                 rng.uniform(9700.0, 11000.0), rng.uniform(220.0, 380.0), math.radians(rng.uniform(20.0, 30.0)),
                 math.radians(rng.uniform(10.0, 15.0)), climb, rng.uniform(3.0, 4.5), rng.uniform(0.08, 0.15))


def _anticipation(wps: Array, speeds: Array, bank: float, wind_m_s: float) -> Array:
    """(K,) distance (m) before waypoint k at which to turn onto the next leg (fly-by): R tan(turn / 2), with
    the turn radius R of the next leg's airspeed plus the wind speed (a tailwind widens the turn)."""
    k = len(wps)
    out = np.zeros(k)
    for i in range(1, k - 1):
        a = wps[i] - wps[i - 1]
        b = wps[i + 1] - wps[i]
        turn = abs(math.atan2(a[0] * b[1] - a[1] * b[0], float(a @ b)))
        radius = (speeds[i + 1] + wind_m_s) ** 2 / (_G * math.tan(bank))
        out[i] = radius * math.tan(min(turn, math.radians(100.0)) / 2.0)
    return out


def _fly(plans: Sequence[_Plan], winds: Array, max_s: int) -> tuple[Array, IntArray]:
    """Fly every plan at once: positions (B, max_s, 3) m sampled at 1 Hz from the start state, and lengths (B,).

    ``winds`` (B, max_s, 2) m/s is the wind over each flight, second by second."""
    b = len(plans)
    kmax = max(len(p.wps) for p in plans)
    wps = np.zeros((b, kmax, 2))
    alts = np.zeros((b, kmax))
    speeds = np.zeros((b, kmax))
    turn_agl = np.full((b, kmax), np.nan)
    direct = np.zeros((b, kmax), dtype=bool)
    antic = np.zeros((b, kmax))
    n_wp = np.array([len(p.wps) for p in plans])
    for i, p in enumerate(plans):
        n = len(p.wps)
        wps[i, :n], alts[i, :n], speeds[i, :n], turn_agl[i, :n] = p.wps, p.alts, p.speeds, p.turn_agl
        direct[i, :n] = p.direct
        wps[i, n:], alts[i, n:], speeds[i, n:] = p.wps[-1], p.alts[-1], p.speeds[-1]
        antic[i, :n] = _anticipation(p.wps, p.speeds, p.bank_max_rad, float(np.hypot(*winds[i, 0])))
    l1 = np.array([p.l1_m for p in plans])
    bank_max = np.array([p.bank_max_rad for p in plans])
    roll_rate = np.array([p.roll_rate_rad_s for p in plans])
    climb_max = np.array([p.climb_max_m_s for p in plans])
    descent_max = np.array([p.descent_max_m_s for p in plans])
    k_alt = np.array([p.alt_gain_1_s for p in plans])
    end_radius = np.array([p.end_radius for p in plans])
    is_dep = np.isfinite(end_radius)
    state = np.array([p.state0 for p in plans]).reshape(b, STATE_DIM)
    # departures lift off crabbed into the wind, so that their ground track starts along the runway
    v2d0 = np.maximum(horizontal_speed(state[:, V], state[:, VS]), 1.0)
    c0 = state[:, CHI]
    w_perp = -winds[:, 0, 0] * np.sin(c0) + winds[:, 0, 1] * np.cos(c0)
    state[:, CHI] = np.where(is_dep, c0 - np.arcsin(np.clip(w_perp / v2d0, -0.5, 0.5)), c0)
    phi = np.zeros(b)
    leg = np.ones(b, dtype=np.int64)
    active = np.ones(b, dtype=bool)
    length = np.full(b, max_s, dtype=np.int64)
    out = np.zeros((b, max_s, 3))
    rows = np.arange(b)
    cx, cy = airfield.FIELD_CENTER_XY_M
    sub = int(round(1.0 / PILOT_DT_S))
    for t in range(max_s):
        out[:, t] = state[:, :3]
        # termination, judged on the recorded sample
        r = np.hypot(state[:, X] - cx, state[:, Y] - cy)
        a_pt, b_pt = wps[rows, leg - 1], wps[rows, leg]
        seg = b_pt - a_pt
        seg_len = np.maximum(np.hypot(seg[:, 0], seg[:, 1]), 1e-6)
        u = seg / seg_len[:, None]
        rel = state[:, :2] - a_pt
        along = rel[:, 0] * u[:, 0] + rel[:, 1] * u[:, 1]
        done = np.where(is_dep, r >= end_radius, (leg >= n_wp - 1) & (along >= seg_len))
        finished = active & done
        length[finished] = t + 1
        active &= ~done
        if not active.any():
            break
        wind = winds[:, t]
        for _ in range(sub):
            a_pt, b_pt = wps[rows, leg - 1], wps[rows, leg]
            seg = b_pt - a_pt
            seg_len = np.maximum(np.hypot(seg[:, 0], seg[:, 1]), 1e-6)
            u = seg / seg_len[:, None]
            rel = state[:, :2] - a_pt
            along = rel[:, 0] * u[:, 0] + rel[:, 1] * u[:, 1]
            cross = u[:, 0] * rel[:, 1] - u[:, 1] * rel[:, 0]
            # leg switching: fly-by anticipation, or the departure's turn once high enough
            agl = state[:, Z] - _FIELD
            trig = turn_agl[rows, leg]
            by_alt = np.isfinite(trig) & (agl >= trig)
            by_pos = (seg_len - along <= antic[rows, leg]) & (leg < n_wp - 1)
            switch = active & (by_alt | by_pos)
            if switch.any():
                hit = rows[switch & by_alt]
                wps[hit, leg[hit]] = state[hit, :2]
                alts[hit, leg[hit]] = state[hit, Z]
                leg = np.where(switch, np.minimum(leg + 1, n_wp - 1), leg)
                a_pt, b_pt = wps[rows, leg - 1], wps[rows, leg]
                seg = b_pt - a_pt
                seg_len = np.maximum(np.hypot(seg[:, 0], seg[:, 1]), 1e-6)
                u = seg / seg_len[:, None]
                rel = state[:, :2] - a_pt
                along = rel[:, 0] * u[:, 0] + rel[:, 1] * u[:, 1]
                cross = u[:, 0] * rel[:, 1] - u[:, 1] * rel[:, 0]
            # L1 lateral guidance on the ground track
            v2d = horizontal_speed(state[:, V], state[:, VS])
            vg = np.stack([v2d * np.cos(state[:, CHI]) + wind[:, 0], v2d * np.sin(state[:, CHI]) + wind[:, 1]], 1)
            vg_n = np.maximum(np.hypot(vg[:, 0], vg[:, 1]), 1.0)
            ahead = np.sqrt(np.maximum(l1 * l1 - cross * cross, (0.3 * l1) ** 2))
            aim = a_pt + u * (along + ahead)[:, None] - state[:, :2]
            aim = np.where(direct[rows, leg][:, None], b_pt - state[:, :2], aim)
            eta = np.arctan2(vg[:, 0] * aim[:, 1] - vg[:, 1] * aim[:, 0], vg[:, 0] * aim[:, 0] + vg[:, 1] * aim[:, 1])
            s_eta = np.where(np.abs(eta) > np.pi / 2, np.sign(eta), np.sin(eta))
            a_lat = 2.0 * vg_n * vg_n / l1 * s_eta
            phi_cmd = np.clip(-np.arctan(a_lat / _G), -bank_max, bank_max)
            phi = phi + np.clip(phi_cmd - phi, -roll_rate * PILOT_DT_S, roll_rate * PILOT_DT_S)
            # altitude along the leg, with a feed-forward of the leg's gradient
            frac = np.clip(along / seg_len, 0.0, 1.0)
            a0, a1 = alts[rows, leg - 1], alts[rows, leg]
            h_ref = a0 + frac * (a1 - a0)
            vs = np.clip((a1 - a0) / seg_len * vg_n + k_alt * (h_ref - state[:, Z]), -descent_max, climb_max)
            v_ref = speeds[rows, leg]
            v = state[:, V] + np.clip(v_ref - state[:, V], -0.7 * PILOT_DT_S, 0.7 * PILOT_DT_S)
            ctrl = np.stack([v, vs, phi], axis=1)
            new = step(state, ctrl, PILOT_DT_S, wind)
            state = np.where(active[:, None], new, state)
    return out, length


def _plan_day(seed: int, day: int, cfg: PilotModelConfig) -> tuple[list[_Plan], Array]:
    rng = np.random.default_rng([seed, day, 0])
    day_wind = _draw_day_wind(rng, cfg)
    runway = _day_runway(rng, day_wind)
    n = max(1, int(rng.poisson(cfg.flights_per_day)))
    t0s = np.sort(rng.uniform(0.0, cfg.day_length_s, size=n)).astype(np.int64)
    plans = []
    for t0 in t0s:
        if rng.random() < cfg.arrival_fraction:
            plans.append(_arrival_plan(rng, cfg, runway, day, int(t0)))
        else:
            plans.append(_departure_plan(rng, cfg, runway, day, int(t0)))
    return plans, day_wind


def _ar1_noise(rng: np.random.Generator, n: int, sigma: Array, rho: float) -> Array:
    """(n, 3) stationary AR(1) errors with per-axis standard deviations ``sigma`` (3,) and lag-1 correlation."""
    e = rng.standard_normal((n, 3)) * sigma * math.sqrt(1.0 - rho * rho)
    out = np.empty((n, 3))
    out[0] = rng.standard_normal(3) * sigma
    for i in range(1, n):
        out[i] = rho * out[i - 1] + e[i]
    return out


#: Written precision: km with 4 decimals (0.1 m), wind m/s with 2 decimals.
_POS_DECIMALS: Final = 4
_WIND_DECIMALS: Final = 2


def _format_rows(frames: IntArray, ids: IntArray, pos_m: Array, wind: Array) -> str:
    km = pos_m / 1000.0
    lines = [f"{f:d}.0 {i:d}.0 {x:.{_POS_DECIMALS}f} {y:.{_POS_DECIMALS}f} {z:.{_POS_DECIMALS}f} "
             f"{hw:.{_WIND_DECIMALS}f} {cw:.{_WIND_DECIMALS}f}"
             for f, i, (x, y, z), (hw, cw) in zip(frames.tolist(), ids.tolist(), km.tolist(), wind.tolist(),
                                                  strict=True)]
    return "\n".join(lines) + "\n"


def _scenes(t0: IntArray, t1: IntArray) -> list[list[int]]:
    """Groups of flight indices whose time intervals [t0, t1] overlap (transitively), in time order."""
    order = np.argsort(t0, kind="stable")
    groups: list[list[int]] = []
    end = -1
    for i in order.tolist():
        if groups and t0[i] <= end:
            groups[-1].append(i)
            end = max(end, int(t1[i]))
        else:
            groups.append([i])
            end = int(t1[i])
    return groups


def _default_rule_verdicts(plan: _Plan, positions: Array, compiled: dict[tuple[str, str], Any]) -> dict[str, bool]:
    from planner.rules import load_rules

    scenario = airfield.Scenario(plan.start, plan.goal)
    key = (plan.start, plan.goal)
    if key not in compiled:
        compiled[key] = load_rules().compile_scenario(scenario).rules
    states = states_from_positions(positions)
    return {r.name: bool(float(r.robustness(states)) > 0.0) for r in compiled[key]}


def _compliance(flights: Sequence[FlightInfo]) -> tuple[RuleCompliance, ...]:
    counts: dict[tuple[str, str], list[int]] = {}
    for f in flights:
        for rule, ok in f.satisfied.items():
            for intent in ("all", f.intent):
                c = counts.setdefault((rule, intent), [0, 0])
                c[0] += 1
                c[1] += int(ok)
    rules = sorted({r for r, _ in counts})
    intents = ("all",) + ARRIVAL_INTENTS + tuple(i for i in DEPARTURE_INTENTS if i not in ARRIVAL_INTENTS)
    return tuple(RuleCompliance(r, i, counts[r, i][0], counts[r, i][1])
                 for r in rules for i in intents if (r, i) in counts)


def generate_demos(out_dir: str | Path, *, days: int = DEFAULT_DAYS, seed: int = DEFAULT_SEED,
                   config: PilotModelConfig | None = None, progress: ProgressFn | None = None) -> DemoSet:
    """Generate ``days`` days of KBTP traffic into ``out_dir`` and return the set. ``out_dir`` is created; a set
    generated there before is replaced; other scene files there are refused (ConfigError). Reproducible: the
    same (days, seed, config) give byte-identical files, and day d's traffic does not depend on ``days``.

    Layout: ``out_dir/processed_data/{train,test}/DDD_SSS.txt`` (day, scene), TrajAir rows with Frame = seconds
    since the start of the day, ID unique within the day; ``out_dir/manifest.json`` the flights and compliance.
    ``progress(done, total)`` is called as days are planned, flown and written (total = 3 * days).
    """
    if isinstance(days, bool) or not isinstance(days, int) or days < 1:
        raise ConfigError(f"days must be a whole number >= 1, got {days!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be a whole number >= 0, got {seed!r}")
    cfg = config or PilotModelConfig()
    root = Path(out_dir)
    train_dir, test_dir = _prepare_out_dir(root)
    total = 3 * days
    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total)

    plans: list[_Plan] = []
    day_winds: list[Array] = []
    for d in range(days):
        day_plans, w = _plan_day(seed, d, cfg)
        plans.extend(day_plans)
        day_winds.append(w)
        tick()
    t_rel = np.arange(cfg.max_flight_s, dtype=float)
    winds = np.stack([_wind_at(day_winds[p.day], p.t0 + t_rel) for p in plans])
    # fly in chunks so that progress moves (and memory stays bounded)
    per_chunk = max(1, int(math.ceil(len(plans) / days)) * 4)
    flown: list[Array] = []
    lengths: list[IntArray] = []
    flown_days = 0
    for c0 in range(0, len(plans), per_chunk):
        pos, ln = _fly(plans[c0:c0 + per_chunk], winds[c0:c0 + per_chunk], cfg.max_flight_s)
        flown.extend(pos[i, :ln[i]] for i in range(len(ln)))
        lengths.append(ln)
        new_days = plans[min(c0 + per_chunk, len(plans)) - 1].day + 1
        for _ in range(new_days - flown_days):
            tick()
        flown_days = new_days
    n_short = int(np.sum(np.concatenate(lengths) >= cfg.max_flight_s))
    if n_short:
        log.warning("%d flights were cut at %d s before finishing", n_short, cfg.max_flight_s)
    n_test = int(round(cfg.test_fraction * days))
    sigma = np.array([cfg.noise_horizontal_m, cfg.noise_horizontal_m, cfg.noise_vertical_m])
    compiled: dict[tuple[str, str], Any] = {}
    flights: list[FlightInfo] = []
    by_day: dict[int, list[int]] = {}
    for i, p in enumerate(plans):
        by_day.setdefault(p.day, []).append(i)
    for d in range(days):
        idx = by_day.get(d, [])
        rng = np.random.default_rng([seed, d, 1])
        noisy = []
        for i in idx:
            pos = flown[i] + _ar1_noise(rng, len(flown[i]), sigma, cfg.noise_correlation)
            noisy.append(np.round(pos / 1000.0, _POS_DECIMALS) * 1000.0)  # exactly what the file holds
        t0 = np.array([plans[i].t0 for i in idx], dtype=np.int64)
        t1 = t0 + np.array([len(flown[i]) for i in idx], dtype=np.int64) - 1
        split_dir = test_dir if d >= days - n_test else train_dir
        for s, group in enumerate(_scenes(t0, t1)):
            path = split_dir / f"{d:03d}_{s:03d}.txt"
            chunks = []
            for j in group:
                i = idx[j]
                n = len(flown[i])
                frames = plans[i].t0 + np.arange(n, dtype=np.int64)
                aircraft = j + 1
                wind = np.round(winds[i, :n], _WIND_DECIMALS)
                chunks.append((frames, np.full(n, aircraft, dtype=np.int64), noisy[j], wind))
                verdicts = _default_rule_verdicts(plans[i], noisy[j], compiled)
                reached = track_goal(noisy[j])
                flights.append(FlightInfo(
                    str(path.relative_to(root)), str(aircraft), plans[i].kind, plans[i].intent, plans[i].runway,
                    plans[i].start, plans[i].goal, airfield.GOAL_NAMES[reached] if reached >= 0 else "none", n, d,
                    verdicts))
            frames = np.concatenate([c[0] for c in chunks])
            order = np.lexsort((np.concatenate([c[1] for c in chunks]), frames))
            text = _format_rows(frames[order], np.concatenate([c[1] for c in chunks])[order],
                                np.concatenate([c[2] for c in chunks])[order],
                                np.concatenate([c[3] for c in chunks])[order])
            path.write_text(text, encoding="utf-8")
        tick()
    demo = DemoSet(root, seed, days, tuple(flights), _compliance(flights))
    _write_manifest(demo, cfg)
    return demo


_SCENE_NAME: Final = re.compile(r"\d{3,}_\d{3,}\.txt")


def _prepare_out_dir(root: Path) -> tuple[Path, Path]:
    """Create root/processed_data/{train,test}. A previous generated set there (it has a manifest) has its scene
    files removed, so that no stale scene survives; scene files without a manifest are not ours: ConfigError."""
    data = root / "processed_data"
    existing = sorted(data.rglob("*.txt")) if data.is_dir() else []
    if existing:
        if not (root / MANIFEST_NAME).is_file():
            raise ConfigError(f"{root}: already holds scene files ({existing[0]}) that are not a generated set; "
                              "choose an empty directory")
        for f in existing:
            if f.parent.parent == data and _SCENE_NAME.fullmatch(f.name):
                f.unlink()
        (root / MANIFEST_NAME).unlink()
    dirs = (data / "train", data / "test")
    for d in dirs:
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"{root}: cannot create the output directory ({exc.strerror or exc})") from None
    return dirs


def _write_manifest(demo: DemoSet, cfg: PilotModelConfig) -> None:
    doc = {
        "generator_version": GENERATOR_VERSION,
        "seed": demo.seed,
        "days": demo.days,
        "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
        "flights": [{k: getattr(f, k) for k in f.__dataclass_fields__} for f in demo.flights],
        "compliance": [{"rule": c.rule, "intent": c.intent, "flights": c.flights, "satisfied": c.satisfied,
                        "fraction": c.fraction} for c in demo.compliance],
    }
    tmp = demo.root / (MANIFEST_NAME + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    tmp.replace(demo.root / MANIFEST_NAME)


def load_demo_set(root: str | Path) -> DemoSet:
    """A set written by ``generate_demos`` (reads its manifest); DataError when it is missing or malformed."""
    r = Path(root)
    path = r / MANIFEST_NAME
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        flights = tuple(FlightInfo(**f) for f in doc["flights"])
        compliance = tuple(RuleCompliance(c["rule"], c["intent"], int(c["flights"]), int(c["satisfied"]))
                           for c in doc["compliance"])
        return DemoSet(r, int(doc["seed"]), int(doc["days"]), flights, compliance)
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{path}: not a demonstration-set manifest ({exc})") from None


def default_demos_name(seed: int | None = None, days: int | None = None) -> str:
    """Directory name of a generated set inside a cache directory (default: the embedded set's seed and days)."""
    seed = DEFAULT_SEED if seed is None else seed
    days = DEFAULT_DAYS if days is None else days
    return f"kbtp-synthetic-v{GENERATOR_VERSION}-seed{seed}-days{days}"


def default_demos(cache_dir: str | Path, progress: ProgressFn | None = None) -> DemoSet:
    """The embedded default set (DEFAULT_DAYS days from DEFAULT_SEED) in ``cache_dir``, generated on first use.

    The caller chooses ``cache_dir`` (the CLI uses ~/.cache/follow-the-rules or its --data option); generation
    writes to a temporary sibling directory and renames it into place, so an interrupted run leaves no
    half-written set behind.
    """
    cache = Path(cache_dir)
    root = cache / default_demos_name()
    if (root / MANIFEST_NAME).is_file():
        return load_demo_set(root)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=root.name + ".tmp-", dir=cache))
    try:
        generate_demos(tmp, days=DEFAULT_DAYS, seed=DEFAULT_SEED, progress=progress)
        try:
            tmp.rename(root)
        except OSError:
            if not (root / MANIFEST_NAME).is_file():
                # not a concurrent winner but a leftover without a manifest (sets are only ever renamed into
                # place complete, so it is garbage): replace it
                shutil.rmtree(root, ignore_errors=True)
                tmp.rename(root)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return load_demo_set(root)

