"""The cost map: visit frequency of demonstrations as the search's value."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from core import airfield
from core.errors import DataError
from planner import costmap
from planner.costmap import CostMapValue
from planner.demos import store
from planner.demos.tracks import NO_GOAL, Track, read_tracks
from planner.policy import ValueFunction

L = airfield.RUNWAY_LENGTH_M
TPA = airfield.PATTERN_ALTITUDE_M_MSL


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> store.DemoSet:
    return store.generate_demos(tmp_path_factory.mktemp("cm") / "set", days=4, seed=21)


@pytest.fixture(scope="module")
def cmap(demo: store.DemoSet) -> CostMapValue:
    return CostMapValue.from_tracks(demo.tracks("all"))


def _states(xy: np.ndarray, z: float | np.ndarray, chi: float | np.ndarray) -> np.ndarray:
    s = np.zeros((len(xy), 6))
    s[:, 0], s[:, 1], s[:, 2], s[:, 3], s[:, 4] = xy[:, 0], xy[:, 1], z, chi, 40.0
    return s


def _track(xyz: np.ndarray, aircraft: str, goal: int, source: str = "scene.txt") -> Track:
    n = len(xyz)
    return Track(source, aircraft, np.arange(n, dtype=float), xyz, np.zeros((n, 2)), np.zeros(n, bool),
                 goal, 1)


def test_costmap_is_higher_on_the_pattern_than_off_it(cmap: CostMapValue) -> None:
    assert isinstance(cmap, ValueFunction) and cmap.name == "costmap"
    for runway, sign in (("26", 1.0), ("08", -1.0)):
        sc = airfield.Scenario("S", "R" + runway)
        # downwind abeam the runway on the traffic side, at pattern altitude, flying the downwind direction
        x = np.linspace(300.0, L, 8)
        dw = _states(np.stack([x if sign > 0 else L - x, np.full(8, -sign * 1000.0)], axis=1), TPA,
                     0.0 if sign > 0 else -math.pi)
        # final: on the centre line 1-2 km out, low, flying the landing direction
        xf = L + np.linspace(800.0, 2000.0, 6)
        fin = _states(np.stack([xf if sign > 0 else L - xf, np.zeros(6)], axis=1),
                      airfield.FIELD_ELEVATION_M + 80.0, -math.pi if sign > 0 else 0.0)
        on = np.concatenate([cmap.value(dw, sc), cmap.value(fin, sc)])
        # off: the same downwind flown the wrong way, and places 6 km out between the sectors' routes
        wrong = dw.copy()
        wrong[:, 3] += math.pi
        rng = np.random.default_rng(0)
        ang = rng.uniform(-math.pi, math.pi, 200)
        far = _states(np.stack([700 + 7000 * np.cos(ang), 7000 * np.sin(ang)], axis=1), TPA - 150.0,
                      rng.uniform(-math.pi, math.pi, 200))
        off_wrong = cmap.value(wrong, sc)
        off_far = cmap.value(far, sc)
        assert on.min() > 0.2 and on.mean() > 0.4, (runway, on)
        assert off_wrong.mean() < 0.5 * on.mean(), (runway, off_wrong)
        assert off_far.mean() < 0.1 and np.median(off_far) < 0.05, (runway, off_far)
    # a departure's value follows departures: high on the climb-out, and a landing's final is worth more to an
    # arrival than to a departure
    dep = airfield.Scenario("R26", "W")
    climb = _states(np.stack([L - np.linspace(600.0, 1800.0, 5), np.zeros(5)], axis=1),
                    airfield.FIELD_ELEVATION_M + 100.0, -math.pi)
    assert cmap.value(climb, dep).min() > 0.3


def test_costmap_is_normalised_and_vectorised(cmap: CostMapValue) -> None:
    g = cmap.grid
    assert g.dtype == np.float32 and g.min() >= 0.0 and g.max() <= 1.0
    for r in range(g.shape[0]):
        for p in range(g.shape[1]):
            if g[r, p].any():
                assert g[r, p].max() == pytest.approx(1.0)
    rng = np.random.default_rng(1)
    s = np.zeros((500, 6))
    s[:, 0] = rng.uniform(-20000, 20000, 500)
    s[:, 1] = rng.uniform(-20000, 20000, 500)
    s[:, 2] = rng.uniform(300.0, 2000.0, 500)
    s[:, 3] = rng.uniform(-10.0, 10.0, 500)  # unwrapped courses are fine
    sc = airfield.Scenario("W", "R26")
    v = cmap.value(s, sc)
    assert v.shape == (500,) and np.all((v >= 0) & (v <= 1))
    one_by_one = np.array([cmap.value(s[i:i + 1], sc)[0] for i in range(500)])
    np.testing.assert_array_equal(v, one_by_one)
    outside = np.hypot(s[:, 0] - L / 2, s[:, 1]) > 18000
    assert np.all(v[outside] == 0.0)
    # course wraps: chi and chi + 2 pi fall in the same sector
    s2 = s.copy()
    s2[:, 3] += 2 * math.pi
    np.testing.assert_array_equal(cmap.value(s2, sc), v)
    # (..., 6) batches keep their shape
    assert cmap.lookup(s.reshape(20, 25, 6), "26", "arrival").shape == (20, 25)


def test_costmap_counts_pairs_of_one_aircraft_only(tmp_path: Path) -> None:
    # two aircraft in one scene, rows interleaved: A flies +x along y = -1000, B flies +x along y = +1000
    n = 60
    xa = np.stack([np.linspace(-2000, 600, n), np.full(n, -1000.0), np.full(n, TPA)], axis=1)
    xb = np.stack([np.linspace(-2000, 600, n), np.full(n, 1000.0), np.full(n, TPA)], axis=1)
    rows = []
    for k in range(n):
        for aid, p in (("1", xa[k]), ("2", xb[k])):
            rows.append(f"{k}.0 {aid}.0 {p[0] / 1000:.6f} {p[1] / 1000:.6f} {p[2] / 1000:.6f} 0.0 0.0")
    (tmp_path / "s.txt").write_text("\n".join(rows) + "\n")
    tracks = read_tracks(tmp_path / "s.txt")
    assert len(tracks) == 2
    counts, total = CostMapValue.counts(tracks, by_phase=False)
    assert total == 2 * (n - 1)
    # every count is in course sector 0 (+x): no chord from A to B (which would point along +-y)
    assert counts[:, :, :, 0].sum() == total and counts.sum() == total


def test_costmap_smoothing_reaches_beside_the_tracks_but_not_far() -> None:
    n = 80
    xyz = np.stack([np.linspace(-3000, 3000, n), np.full(n, -1000.0), np.full(n, TPA)], axis=1)
    tracks = [_track(xyz, "1", airfield.GOAL_R26)]
    cm = CostMapValue.from_tracks(tracks)
    sc = airfield.Scenario("S", "R26")
    x = np.full(4, 100.0)
    beside = _states(np.stack([x, np.array([-1000.0, -1150.0, -1250.0, -4000.0])], axis=1), TPA, 0.0)
    v = cm.value(beside, sc)
    assert v[0] == pytest.approx(1.0, abs=0.02)
    assert 0.0 < v[2] < v[1] < v[0] and v[3] == 0.0
    # a neighbouring course sector and altitude band get some value, the opposite course none
    assert 0.0 < cm.value(_states(beside[:1, :2], TPA, math.radians(45.0)), sc)[0] < v[0]
    assert 0.0 < cm.value(_states(beside[:1, :2], TPA + 200.0, 0.0), sc)[0] < v[0]
    assert cm.value(_states(beside[:1, :2], TPA, math.pi), sc)[0] == 0.0
    # no smoothing: only the exact cells
    raw = CostMapValue.from_tracks(tracks, smooth_sigma_m=0.0)
    assert raw.value(beside[1:2], sc)[0] == 0.0 or raw.value(beside[2:3], sc)[0] == 0.0
    # phases: an arrival's map is empty for a departure of the same runway
    assert cm.value(beside[:1], airfield.Scenario("R26", "W"))[0] == 0.0
    with pytest.raises(ValueError, match="no demonstration samples"):
        CostMapValue.from_tracks([_track(xyz, "1", NO_GOAL)])


def test_costmap_save_and_load(cmap: CostMapValue, tmp_path: Path) -> None:
    path = tmp_path / "cm.npz"
    cmap.save(path)
    back = CostMapValue.load(path)
    assert back.samples == cmap.samples and back.grid.shape == cmap.grid.shape
    np.testing.assert_allclose(back.grid, cmap.grid, atol=6e-4)
    assert path.stat().st_size < 8_000_000
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match=r"bad\.npz"):
        CostMapValue.load(tmp_path / "bad.npz")
    np.savez(tmp_path / "other.npz", something=np.zeros(3))
    with pytest.raises(DataError, match=r"other\.npz: not a cost map"):
        CostMapValue.load(tmp_path / "other.npz")


def test_default_costmap_is_cached(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(store, "DEFAULT_DAYS", 1)
    first = costmap.default_costmap(tmp_path)
    files = sorted(p.name for p in tmp_path.iterdir())
    assert any(f.endswith(".npz") for f in files) and len(files) == 2
    second = costmap.default_costmap(tmp_path)
    np.testing.assert_allclose(second.grid, first.grid, atol=6e-4)
