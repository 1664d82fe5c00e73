"""Training windows: fixed-length pieces of history and future cut from demonstration tracks.

Windows. For each track (``planner.demos.tracks.Track``) and each current sample k with HISTORY_S samples up to
and including k and FUTURE_S samples after it: ``history`` = positions k-10..k (11, 3), ``future`` = positions
k+1..k+20 (20, 3), absolute, metres, runway frame; plus the track's goal label and the wind at k.
``Windows.relative()`` gives both relative to the current position (history[:, -1]), optionally rotated into the
current course frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from core import airfield
from planner.demos.tracks import Track

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
Float32Array = NDArray[np.float32]


#: Samples of history (including the current one) and of future in a window, at 1 Hz.
HISTORY_S: Final = 11
FUTURE_S: Final = 20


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
