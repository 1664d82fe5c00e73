"""The cost map: where demonstrated aircraft fly, as a value in [0, 1] for the search's leaves.

Cells. Position in 100 m squares (CELL_M) over a square of +-EXTENT_M about the field centre (the 12 km area
fits); altitude band above the field (ALT_BAND_EDGES_FT_AGL: below 400 ft, 400-800, 800-1300, 1300-2200, above);
course sector (N_HEADING_SECTORS = 8 sectors of 45 degrees of course, sector k centred on k * 45 degrees from
+x, counter-clockwise); the runway in use ("08", "26"); and, unless built with ``by_phase=False``, the phase of
flight (arrival: tracks whose goal label is a runway; departure: tracks with a sector goal).

Counting. Each demonstration track contributes one count per pair of its consecutive samples (k, k+1), at the
pair's midpoint (position and altitude), with the course of the chord from sample k to k+1. The pairs never
span two aircraft (a ``Track`` is one aircraft's contiguous samples) and the course comes from metre positions,
never from rounded ones. Pairs closer than MIN_CHORD_M (on the ground) are skipped. Tracks without a goal label
count only in a phase-free map.

Smoothing (so that the value is informative off the exact demonstration tracks): the counts are convolved
with a Gaussian of SMOOTH_SIGMA_M (200 m) in x and y (truncated at 3 sigma), with [1/4, 1/2, 1/4] across
neighbouring course sectors (circular) and across neighbouring altitude bands.

Normalisation, per (runway, phase) slice: ``v = log(1 + d / d_ref) / log(1 + d_max / d_ref)`` where d is the
smoothed count, d_max its maximum over the slice and d_ref its mean over the slice's non-zero cells: 1 at the
busiest cell, 0 where no demonstration came near, and the log keeps the pattern's legs visible next to the
final approach (where every arrival converges). Outside the grid the value is 0.

Query: ``CostMapValue.value(states (B, 6), scenario) -> (B,)`` in [0, 1], vectorised; the scenario selects the
runway (``airfield.runway_in_use``; both runways' maximum for a scenario that uses none) and the phase
(arrival for a landing, departure otherwise).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray

from core import airfield, units
from core.errors import ConfigError, DataError
from core.kinematic import CHI, X, Y, Z
from planner.demos.tracks import Track

Array = NDArray[np.float64]

CELL_M: Final = 100.0
#: Half-width of the grid about the field centre, m (the grid spans [-EXTENT_M, EXTENT_M) in x and y).
EXTENT_M: Final = 12500.0
#: Altitude band edges, ft above the field; the first and last bands are open-ended.
ALT_BAND_EDGES_FT_AGL: Final = (400.0, 800.0, 1300.0, 2200.0)
N_ALT_BANDS: Final = len(ALT_BAND_EDGES_FT_AGL) + 1
N_HEADING_SECTORS: Final = 8
RUNWAYS: Final = ("08", "26")
PHASES: Final = ("arrival", "departure")
SMOOTH_SIGMA_M: Final = 200.0
MIN_CHORD_M: Final = 1.0
FORMAT_VERSION: Final = 1

_SECTOR_RAD: Final = 2.0 * math.pi / N_HEADING_SECTORS
_N_CELLS: Final = int(round(2 * EXTENT_M / CELL_M))
_ALT_EDGES_M: Final = np.array(ALT_BAND_EDGES_FT_AGL) * units.FT_TO_M + airfield.FIELD_ELEVATION_M


def _bins(x: Array, y: Array, z: Array, chi: Array) -> tuple[NDArray[np.int64], NDArray[np.int64],
                                                              NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
    """Cell indices (ix, iy, altitude band, course sector) and whether (x, y) is inside the grid."""
    cx, cy = airfield.FIELD_CENTER_XY_M
    fx = np.floor((x - cx + EXTENT_M) / CELL_M)
    fy = np.floor((y - cy + EXTENT_M) / CELL_M)
    inside = (fx >= 0) & (fx < _N_CELLS) & (fy >= 0) & (fy < _N_CELLS)
    ix = np.where(inside, fx, 0).astype(np.int64)
    iy = np.where(inside, fy, 0).astype(np.int64)
    band = np.searchsorted(_ALT_EDGES_M, z, side="right").astype(np.int64)
    sector = (np.floor((np.asarray(chi) + _SECTOR_RAD / 2.0) / _SECTOR_RAD).astype(np.int64)) % N_HEADING_SECTORS
    return ix, iy, band, sector, inside


def _gaussian_kernel(sigma_cells: float) -> Array:
    r = max(1, int(math.ceil(3.0 * sigma_cells)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_cells) ** 2)
    return k / k.sum()


def _convolve_axis(a: NDArray[np.float32], kernel: Array, axis: int, circular: bool) -> NDArray[np.float32]:
    """Convolve ``a`` with a symmetric ``kernel`` along ``axis`` (zero padding, or wrap-around if circular)."""
    r = len(kernel) // 2
    out = np.zeros_like(a)
    n = a.shape[axis]
    for j, w in enumerate(kernel):
        s = j - r
        if circular:
            out += np.float32(w) * np.roll(a, s, axis=axis)
            continue
        if abs(s) >= n:
            continue
        src = [slice(None)] * a.ndim
        dst = [slice(None)] * a.ndim
        if s >= 0:
            src[axis], dst[axis] = slice(0, n - s), slice(s, n)
        else:
            src[axis], dst[axis] = slice(-s, n), slice(0, n + s)
        out[tuple(dst)] += np.float32(w) * a[tuple(src)]
    return out


class CostMapValue:
    """Visit-frequency value from demonstrations (see the module docstring); a ``planner.policy.ValueFunction``.

    ``grid`` (runways 2, phases P, altitude bands, course sectors, nx, ny) float32 in [0, 1]; P = 2 (arrival,
    departure) or 1 (phase-free). Build with ``from_tracks``, store with ``save`` / ``load`` (.npz).
    """

    name = "costmap"

    def __init__(self, grid: NDArray[np.float32], samples: int = 0) -> None:
        g = np.asarray(grid, dtype=np.float32)
        expected = (len(RUNWAYS), None, N_ALT_BANDS, N_HEADING_SECTORS, _N_CELLS, _N_CELLS)
        if g.ndim != 6 or any(e is not None and e != s for e, s in zip(expected, g.shape, strict=True)) \
                or g.shape[1] not in (1, len(PHASES)):
            raise ValueError(f"cost map grid must have shape (2, 1 or 2, {N_ALT_BANDS}, {N_HEADING_SECTORS}, "
                             f"{_N_CELLS}, {_N_CELLS}), got {g.shape}")
        if not (np.all(np.isfinite(g)) and g.min(initial=0.0) >= 0.0 and g.max(initial=0.0) <= 1.0):
            raise ValueError("cost map grid values must be finite and in [0, 1]")
        self.grid = g
        #: Number of sample pairs counted.
        self.samples = int(samples)

    @property
    def by_phase(self) -> bool:
        return self.grid.shape[1] == len(PHASES)

    # -- building -------------------------------------------------------------------------------------------
    @classmethod
    def counts(cls, tracks: Sequence[Track], by_phase: bool = True) -> tuple[NDArray[np.float32], int]:
        """Raw counts (same shape as ``grid``) of the tracks' consecutive-sample pairs, and how many were counted."""
        n_phase = len(PHASES) if by_phase else 1
        shape = (len(RUNWAYS), n_phase, N_ALT_BANDS, N_HEADING_SECTORS, _N_CELLS, _N_CELLS)
        flat: list[NDArray[np.int64]] = []
        for tr in tracks:
            if len(tr) < 2:
                continue
            if by_phase:
                if tr.goal in airfield.RUNWAY_GOAL_INDICES:
                    phase = 0
                elif 0 <= tr.goal < 8:
                    phase = 1
                else:
                    continue
            else:
                phase = 0
            p = tr.positions
            d = p[1:] - p[:-1]
            chord = np.hypot(d[:, 0], d[:, 1])
            keep = chord >= MIN_CHORD_M
            mid = 0.5 * (p[1:] + p[:-1])[keep]
            chi = np.arctan2(d[keep, 1], d[keep, 0])
            ix, iy, band, sector, inside = _bins(mid[:, 0], mid[:, 1], mid[:, 2], chi)
            m = int(inside.sum())
            r = RUNWAYS.index(tr.runway)
            flat.append(np.ravel_multi_index((np.full(m, r), np.full(m, phase), band[inside], sector[inside],
                                              ix[inside], iy[inside]), shape).astype(np.int64))
        idx = np.concatenate(flat) if flat else np.zeros(0, np.int64)
        c = np.bincount(idx, minlength=int(np.prod(shape))).astype(np.float32).reshape(shape)
        total = int(idx.size)
        return c, total

    @classmethod
    def from_tracks(cls, tracks: Sequence[Track], by_phase: bool = True,
                    smooth_sigma_m: float = SMOOTH_SIGMA_M) -> CostMapValue:
        """Build from demonstration tracks (``planner.demos.tracks.read_tracks``); ValueError if nothing was counted."""
        if not (math.isfinite(smooth_sigma_m) and smooth_sigma_m >= 0):
            raise ConfigError(f"smooth_sigma_m must be a finite number >= 0, got {smooth_sigma_m!r}")
        c, total = cls.counts(tracks, by_phase)
        if total == 0:
            raise ValueError("no demonstration samples inside the cost map's grid (no tracks, or no goal labels)")
        if smooth_sigma_m > 0:
            k = _gaussian_kernel(smooth_sigma_m / CELL_M)
            c = _convolve_axis(c, k, 4, circular=False)
            c = _convolve_axis(c, k, 5, circular=False)
        neighbour = np.array([0.25, 0.5, 0.25])
        c = _convolve_axis(c, neighbour, 3, circular=True)
        c = _convolve_axis(c, neighbour, 2, circular=False)
        c = np.maximum(c, 0.0)  # rounding in the convolutions
        grid = np.zeros_like(c)
        for r in range(c.shape[0]):
            for ph in range(c.shape[1]):
                d = c[r, ph]
                pos = d[d > 1e-6]
                if pos.size == 0:
                    continue
                d_ref = float(pos.mean())
                v = np.log1p(np.where(d > 1e-6, d, 0.0) / d_ref) / math.log1p(float(pos.max()) / d_ref)
                grid[r, ph] = np.clip(v, 0.0, 1.0)
        return cls(grid, total)

    # -- querying -------------------------------------------------------------------------------------------
    def lookup(self, states: Array, runway: str | None, phase: str | None) -> Array:
        """(B,) values of states (B, 6) (or (..., 6): the result has shape (...)) for a runway ("08", "26" or
        None: the larger of both) and a phase ("arrival", "departure" or None: the larger of both)."""
        s = np.asarray(states, dtype=float)
        if s.shape[-1:] != (6,):
            raise ValueError(f"states must have last axis 6, got shape {s.shape}")
        ix, iy, band, sector, inside = _bins(s[..., X], s[..., Y], s[..., Z], s[..., CHI])
        rs = range(len(RUNWAYS)) if runway is None else (RUNWAYS.index(runway),)
        if not self.by_phase or phase is None:
            ps: Sequence[int] = range(self.grid.shape[1])
        else:
            ps = (PHASES.index(phase),)
        out = np.zeros(s.shape[:-1])
        for r in rs:
            for p in ps:
                out = np.maximum(out, self.grid[r, p][band, sector, ix, iy])
        return np.where(inside, out, 0.0)

    def value(self, states: Array, scenario: airfield.Scenario) -> Array:
        """(B,) in [0, 1]: the visit frequency of demonstrations near each state (B, 6) for the scenario's runway
        and phase."""
        return self.lookup(states, airfield.runway_used(scenario), "arrival" if scenario.is_landing else "departure")

    # -- files ----------------------------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Write an .npz (compressed; the grid as float16, values in [0, 1] to 5e-4)."""
        np.savez_compressed(Path(path), grid=self.grid.astype(np.float16), samples=np.int64(self.samples),
                            version=np.int64(FORMAT_VERSION), cell_m=np.float64(CELL_M),
                            extent_m=np.float64(EXTENT_M), alt_edges_ft_agl=np.array(ALT_BAND_EDGES_FT_AGL),
                            n_sectors=np.int64(N_HEADING_SECTORS))

    @classmethod
    def load(cls, path: str | Path) -> CostMapValue:
        """Read a file written by ``save``; DataError naming the file when it is not one."""
        p = Path(path)
        try:
            with np.load(p, allow_pickle=False) as f:
                version = int(f["version"])
                if version != FORMAT_VERSION:
                    raise DataError(f"{p}: cost map format version {version}, expected {FORMAT_VERSION}")
                same = (float(f["cell_m"]) == CELL_M and float(f["extent_m"]) == EXTENT_M
                        and tuple(f["alt_edges_ft_agl"].tolist()) == ALT_BAND_EDGES_FT_AGL
                        and int(f["n_sectors"]) == N_HEADING_SECTORS)
                if not same:
                    raise DataError(f"{p}: the cost map's cells differ from this version's")
                return cls(f["grid"].astype(np.float32), int(f["samples"]))
        except OSError as exc:
            raise DataError(f"{p}: cannot read ({exc.strerror or exc})") from None
        except (KeyError, ValueError) as exc:
            raise DataError(f"{p}: not a cost map file ({exc})") from None


def default_costmap(cache_dir: str | Path) -> CostMapValue:
    """The cost map of the embedded default demonstrations' training split, cached in ``cache_dir`` as .npz
    (built on first use, after ``planner.demos.store.default_demos(cache_dir)``)."""
    from planner.demos import store

    cache = Path(cache_dir)
    path = cache / f"costmap-v{FORMAT_VERSION}-{store.default_demos_name()}.npz"
    if path.is_file():
        return CostMapValue.load(path)
    demo = store.default_demos(cache)
    cm = CostMapValue.from_tracks(demo.tracks("train"))
    # A temporary file of its own, so that processes building the map at the same time never clash.
    fd, name = tempfile.mkstemp(prefix=path.stem + ".", suffix=".tmp.npz", dir=cache)
    os.close(fd)
    tmp = Path(name)
    try:
        cm.save(tmp)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return cm
