"""TrajAir scenes read into per-aircraft tracks, and the goal label of a track.

The file format is described in ``planner.demos`` (rows are parsed by ``planner.traces``). Everything returned
here is SI: metres (runway frame, z MSL), seconds, m/s.

Tracks. Rows are grouped by (file, aircraft id) and sorted by frame. Gaps of at most ``max_gap_s`` seconds
(default MAX_INTERPOLATED_GAP_S = 3 s, i.e. up to 2 missing samples) are filled by linear interpolation of
position and wind (flagged in ``Track.interpolated``); a longer gap splits the aircraft into separate tracks.
A repeated frame with the same values is dropped; with different values it is a DataError naming both lines.
Frames must be whole seconds apart (a 1 Hz file).

Goal label of a track: the goal its flight reached (``core.airfield.classify`` of its states): the last
runway goal (R08, R26) if its samples ever enter a landing box, otherwise the sector where it last crossed the
terminal circle outbound (the sector of the first sample of its final run of samples beyond
TERMINAL_RADIUS_M), otherwise -1 (no goal: pattern work, a track cut short).

``split_tracks`` splits tracks into training and validation by scene file, so that no scene is in both.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray

from core import airfield
from core.errors import DataError
from planner.traces import TrajAirRow, read_trajair_scene, states_from_positions

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


#: Gaps up to this long (s, inclusive) between consecutive frames of one aircraft are interpolated.
MAX_INTERPOLATED_GAP_S: Final = 3.0
#: Frame spacing must be a whole number of seconds within this tolerance (s).
_FRAME_TOLERANCE_S: Final = 1e-6
NO_GOAL: Final = -1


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
