"""Traces from position-only data (CSV files, TrajAir scenes) in the state layout the rules read.

TrajAir scene format: one text file per scene, space-delimited rows ``Frame ID x y z headwind crosswind``;
Frame in seconds at 1 Hz, x y z in kilometres in the runway frame (z MSL), wind in m/s.

Numbers are plain decimal numbers (``1.5``, ``-2e3``): not NaN or infinite, no digit separators (``1_000``) or
non-ASCII digits (which Python's ``float`` would take), positions within ``airfield.MAX_COORDINATE_M`` of the
origin on every axis, wind speeds at most MAX_WIND_M_S. A malformed file is a DataError naming the file and
the line.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from core import airfield
from core.errors import DataError
from core.kinematic import CHI, STATE_DIM, VS, V, X, Y, Z

Array = NDArray[np.float64]

KM_TO_M = 1000.0
TRAJAIR_COLUMNS = ("Frame", "ID", "x", "y", "z", "headwind", "crosswind")
#: The strongest wind component (m/s, about 190 kt) a TrajAir row may hold.
MAX_WIND_M_S = 100.0
#: A plain decimal number, as the files hold them.
_DECIMAL = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


def _numbers(p: Path, lineno: int, fields: list[str], line: str) -> list[float]:
    """``fields`` as floats; DataError naming the file and line when one is not a plain finite number."""
    out: list[float] = []
    for text in fields:
        text = text.strip()
        if not _DECIMAL.fullmatch(text):
            raise DataError(f"{p}, line {lineno}: a field is not a number: {_excerpt(line)}")
        v = float(text)
        if not math.isfinite(v):
            raise DataError(f"{p}, line {lineno}: a field is not finite: {_excerpt(line)}")
        out.append(v)
    return out


def _excerpt(line: str, most: int = 80) -> str:
    """A line of a file as it can be quoted in a one-line message: repr'd (no control characters), cut short."""
    text = repr(line)
    return text if len(text) <= most else text[: most - 3] + "..."


def _check_position(p: Path, lineno: int, xyz_m: tuple[float, float, float]) -> None:
    if max(abs(v) for v in xyz_m) > airfield.MAX_COORDINATE_M:
        raise DataError(f"{p}, line {lineno}: the position is more than {airfield.MAX_COORDINATE_M / 1000:,.0f} km "
                        "from the runway frame's origin")


@dataclass(frozen=True)
class TrajAirRow:
    """One parsed TrajAir row in SI: frame (s), aircraft id, x y z (m), headwind and crosswind (m/s)."""

    frame: float
    aircraft: str
    x_m: float
    y_m: float
    z_m: float
    headwind_m_s: float
    crosswind_m_s: float
    line: int


def read_trajair_scene(path: str | Path) -> list[TrajAirRow]:
    """Every row of a TrajAir scene file; DataError naming the file and line for a malformed row."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise DataError(f"{p}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise DataError(f"{p}: not a text file") from None
    rows: list[TrajAirRow] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if lineno == 1 and parts[0].lower() == "frame":
            continue  # a header row
        if len(parts) != len(TRAJAIR_COLUMNS):
            raise DataError(f"{p}, line {lineno}: expected {len(TRAJAIR_COLUMNS)} space-separated fields "
                            f"({' '.join(TRAJAIR_COLUMNS)}), got {len(parts)}")
        frame, x, y, z, hw, cw = _numbers(p, lineno, [parts[i] for i in (0, 2, 3, 4, 5, 6)], line)
        xyz = (x * KM_TO_M, y * KM_TO_M, z * KM_TO_M)
        _check_position(p, lineno, xyz)
        if max(abs(hw), abs(cw)) > MAX_WIND_M_S:
            raise DataError(f"{p}, line {lineno}: a wind component is stronger than {MAX_WIND_M_S:g} m/s")
        aircraft = parts[1]
        if not aircraft.isprintable() or len(aircraft) > 32:
            raise DataError(f"{p}, line {lineno}: the aircraft id {_excerpt(aircraft, 40)} is not a short printable "
                            "name")
        if aircraft.endswith(".0"):
            aircraft = aircraft[:-2]
        rows.append(TrajAirRow(frame, aircraft, *xyz, hw, cw, lineno))
    if not rows:
        raise DataError(f"{p}: no data rows")
    return rows


def trajair_track(path: str | Path, aircraft: str | None = None) -> tuple[Array, Array]:
    """Times (T,) s and positions (T, 3) m of one aircraft of a scene; ``aircraft`` may be omitted when the
    scene has only one. The frames must be consecutive 1 Hz samples."""
    rows = read_trajair_scene(path)
    ids = sorted({r.aircraft for r in rows})
    if aircraft is None:
        if len(ids) != 1:
            raise DataError(f"{path}: the scene has aircraft {', '.join(ids)}; choose one with --id")
        aircraft = ids[0]
    mine = [r for r in rows if r.aircraft == str(aircraft)]
    if not mine:
        raise DataError(f"{path}: no aircraft with id {aircraft} (ids: {', '.join(ids)})")
    mine.sort(key=lambda r: r.frame)
    t = np.array([r.frame for r in mine])
    gaps = np.flatnonzero(np.abs(np.diff(t) - 1.0) > 1e-6)
    if gaps.size:
        r = mine[int(gaps[0]) + 1]
        raise DataError(f"{path}, line {r.line}: aircraft {aircraft} has a gap or repeat in its frames "
                        f"({mine[int(gaps[0])].frame:g} -> {r.frame:g} s); the trace must be 1 Hz")
    return t, np.array([[r.x_m, r.y_m, r.z_m] for r in mine])


def read_csv_trace(path: str | Path) -> tuple[Array, Array]:
    """Times (T,) s and positions (T, 3) m from a CSV with header ``t,x,y,alt`` (s, m, m, m MSL) at 1 Hz."""
    p = Path(path)
    reader = None
    try:
        with p.open(newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                raise DataError(f"{p}: empty file")
            names = [h.strip() for h in header]
            if names[:4] != ["t", "x", "y", "alt"]:
                raise DataError(f"{p}, line 1: the header must start with t,x,y,alt, got "
                                f"{_excerpt(','.join(names))}")
            t_list: list[float] = []
            pos: list[list[float]] = []
            for row in reader:
                lineno = reader.line_num
                if not row or all(not c.strip() for c in row):
                    continue
                if len(row) < 4:
                    raise DataError(f"{p}, line {lineno}: expected 4 fields t,x,y,alt, got {len(row)}")
                vals = _numbers(p, lineno, row[:4], ",".join(row))
                _check_position(p, lineno, (vals[1], vals[2], vals[3]))
                if t_list and abs(vals[0] - t_list[-1] - 1.0) > 1e-6:
                    raise DataError(f"{p}, line {lineno}: t must advance by 1 s per row "
                                    f"({t_list[-1]:g} -> {vals[0]:g})")
                t_list.append(vals[0])
                pos.append(vals[1:])
    except OSError as exc:
        raise DataError(f"{p}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise DataError(f"{p}: not a text file") from None
    except csv.Error as exc:  # a field longer than the csv module's limit, a quote left open at the end
        raise DataError(f"{p}, line {reader.line_num if reader is not None else 1}: not a CSV row ({exc})") from None
    if not t_list:
        raise DataError(f"{p}: no data rows")
    return np.array(t_list), np.array(pos)


def states_from_positions(positions: Array, dt: float = 1.0) -> Array:
    """States (T, 6) from positions (T, 3) m sampled every ``dt`` s: course from the velocity (central
    differences), speed = ground speed (the airspeed of still air) and vertical speed from differences."""
    p = np.asarray(positions, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise DataError(f"positions must be (T >= 1, 3), got shape {p.shape}")
    out = np.zeros((p.shape[0], STATE_DIM))
    out[:, X], out[:, Y], out[:, Z] = p[:, 0], p[:, 1], p[:, 2]
    if p.shape[0] >= 2:
        vel = np.gradient(p, dt, axis=0)
        out[:, CHI] = np.arctan2(vel[:, 1], vel[:, 0])
        out[:, V] = np.linalg.norm(vel, axis=1)
        out[:, VS] = vel[:, 2]
    return out
