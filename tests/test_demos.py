"""Demonstrations: the TrajAir loader, training windows, and the stochastic pilot-model generator."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from core import airfield
from core.errors import ConfigError, DataError
from planner.demos import store
from planner.demos.pilot import ARRIVAL_INTENTS
from planner.demos.tracks import NO_GOAL, Track, read_tracks, split_tracks, track_goal
from planner.demos.windows import FUTURE_S, HISTORY_S, make_windows
from planner.rules import load_rules
from planner.stl import rtamt_robustness

L = airfield.RUNWAY_LENGTH_M


def _row(frame: float, aircraft: int, xyz_m: np.ndarray, wind: tuple[float, float] = (2.5, -1.0),
         float_ids: bool = True) -> str:
    x, y, z = (float(v) / 1000.0 for v in xyz_m)
    if float_ids:
        return f"{frame:.1f} {aircraft:.1f} {x:.6f} {y:.6f} {z:.6f} {wind[0]:.2f} {wind[1]:.2f}"
    return f"{int(frame)} {aircraft} {x:.6f} {y:.6f} {z:.6f} {wind[0]:.2f} {wind[1]:.2f}"


def _landing_positions() -> np.ndarray:
    """(70, 3) m: a straight-in final to runway 26, 40 m/s, ending over the threshold at 50 ft."""
    t = np.arange(70.0)
    x = L + 2800.0 - 40.0 * t
    z = airfield.FIELD_ELEVATION_M + 15.0 + (x - L) * math.tan(math.radians(3.0))
    return np.stack([x, np.full_like(x, 20.0), z], axis=1)


def _departure_positions() -> np.ndarray:
    """(300, 3) m: from over the field outbound on true bearing 0 (north) at 45 m/s, climbing, past 9 km."""
    chi = float(airfield.bearing_deg_to_course(0.0))
    cx, cy = airfield.FIELD_CENTER_XY_M
    r = 1000.0 + 45.0 * np.arange(300.0)
    z = airfield.FIELD_ELEVATION_M + 300.0 + 0.5 * np.arange(300.0)
    return np.stack([cx + r * math.cos(chi), cy + r * math.sin(chi), z], axis=1)


# ---------------------------------------------------------------------------------------------------------------
# Loader
# ---------------------------------------------------------------------------------------------------------------


def test_loader_rejects_malformed_rows_with_file_and_line(tmp_path: Path) -> None:
    good = [_row(i, 1, np.array([100.0 * i, 0.0, 600.0])) for i in range(5)]
    cases = {
        "short.txt": good[:2] + ["2.0 1.0 0.2 0.0 0.6 2.5"] + good[3:],  # six fields on line 3
        "word.txt": good[:4] + ["4.0 1.0 0.4 zero 0.6 2.5 -1.0"],  # not a number on line 5
        "nan.txt": good[:1] + ["1.0 1.0 nan 0.0 0.6 2.5 -1.0"] + good[2:],  # not finite on line 2
    }
    for name, lines in cases.items():
        (tmp_path / name).write_text("\n".join(lines) + "\n")
    for name, line in (("short.txt", 3), ("word.txt", 5), ("nan.txt", 2)):
        with pytest.raises(DataError, match=rf"{name}, line {line}\b"):
            read_tracks(tmp_path / name)
    # a malformed file anywhere in a directory tree names that file
    tree = tmp_path / "tree" / "processed_data" / "train"
    tree.mkdir(parents=True)
    (tree / "a.txt").write_text("\n".join(good) + "\n")
    (tree / "b.txt").write_text("\n".join(cases["word.txt"]) + "\n")
    with pytest.raises(DataError, match=r"b\.txt, line 5\b"):
        read_tracks(tmp_path / "tree")


def test_loader_rejects_conflicting_repeat_and_fractional_frames(tmp_path: Path) -> None:
    rows = [_row(i, 3, np.array([50.0 * i, 0.0, 600.0])) for i in range(4)]
    (tmp_path / "dup.txt").write_text("\n".join(rows + [_row(2, 3, np.array([999.0, 0.0, 600.0]))]) + "\n")
    with pytest.raises(DataError, match=r"dup\.txt, line 5: aircraft 3 has frame 2 twice.*line 3"):
        read_tracks(tmp_path / "dup.txt")
    (tmp_path / "same.txt").write_text("\n".join(rows + [rows[2]]) + "\n")
    assert len(read_tracks(tmp_path / "same.txt")[0]) == 4  # an identical repeat is dropped
    (tmp_path / "half.txt").write_text("\n".join(rows + [_row(4.5, 3, np.array([0.0, 0.0, 600.0]))]) + "\n")
    with pytest.raises(DataError, match=r"half\.txt, line 5: .*whole number of seconds"):
        read_tracks(tmp_path / "half.txt")
    with pytest.raises(DataError, match="no such file"):
        read_tracks(tmp_path / "missing")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(DataError, match="no TrajAir scene files"):
        read_tracks(tmp_path / "empty_dir")


def test_reads_a_directory_of_trajair_scenes_into_tracks_and_windows(tmp_path: Path) -> None:
    land = _landing_positions()
    dep = _departure_positions()
    train = tmp_path / "111_days" / "processed_data" / "train"
    (train / "sub").mkdir(parents=True)
    # scene 1: two aircraft interleaved by frame (TrajAir's row order), float-formatted ids, a header row
    rows = ["Frame ID x y z headwind crosswind"]
    for k in range(300):
        if k < len(land):
            rows.append(_row(1000 + k, 7, land[k], (3.0, -1.5)))
        rows.append(_row(1000 + k, 9, dep[k], (3.0, -1.5)))
    (train / "scene_a.txt").write_text("\n".join(rows) + "\n")
    # scene 2 (in a sub-directory, integer-formatted): one aircraft with a 3 s gap (interpolated, 2 samples
    # missing) and a 10 s gap (split into two tracks)
    keep = [k for k in range(70) if k not in (20, 21)]
    rows2 = [_row(k, 4, land[k], float_ids=False) for k in keep]
    rows2 += [_row(k + 79, 4, dep[k], float_ids=False) for k in range(40)]
    (train / "sub" / "scene_b.txt").write_text("\n".join(rows2) + "\n")
    (tmp_path / "111_days" / "readme.md").write_text("not a scene\n")

    tracks = read_tracks(tmp_path / "111_days")
    assert [(Path(t.source).name, t.aircraft, len(t)) for t in tracks] == [
        ("scene_a.txt", "7", 70), ("scene_a.txt", "9", 300), ("scene_b.txt", "4", 70), ("scene_b.txt", "4", 40)]
    a7, a9, b4, b4b = tracks
    # units: km in the file -> m; frames in s; wind in m/s
    np.testing.assert_allclose(a7.positions, land, atol=1e-3)
    np.testing.assert_allclose(a7.t, 1000.0 + np.arange(70))
    np.testing.assert_allclose(a7.wind, np.tile([3.0, -1.5], (70, 1)))
    assert a7.line == 2 and b4.line == 1
    # goal labels: the landing reached R26 (and so uses runway 26), the departure the N sector
    assert (a7.goal, a7.goal_name, a7.runway) == (airfield.GOAL_R26, "R26", "26")
    assert a9.goal_name == "N"
    # the gap of 3 s is filled by linear interpolation (the track is straight, so exactly) and flagged
    np.testing.assert_allclose(b4.positions, land, atol=1e-3)
    assert np.flatnonzero(b4.interpolated).tolist() == [20, 21]
    assert b4b.t[0] == 79.0 and not b4b.interpolated.any()
    # with max_gap_s=0 every gap splits
    assert [len(t) for t in read_tracks(train / "sub", max_gap_s=0)] == [20, 48, 40]

    w = make_windows(tracks)
    n7, n9, n4 = 70 - 30, 300 - 30, 70 - 30  # the 40-sample departure piece has a goal but 40 - 30 windows
    n4b_goal = b4b.goal >= 0
    assert len(w) == n7 + n9 + n4 + (10 if n4b_goal else 0)
    assert w.history.shape == (len(w), HISTORY_S, 3) and w.future.shape == (len(w), FUTURE_S, 3)
    assert w.history.dtype == np.float32 and w.goal.dtype == np.int64
    # window 0 of aircraft 7: history = samples 0..10, future = 11..30, in metres
    np.testing.assert_allclose(w.history[0], land[:11], atol=0.05)
    np.testing.assert_allclose(w.future[0], land[11:31], atol=0.05)
    assert w.t[0] == 1010.0 and w.track[0] == 0 and w.goal[0] == airfield.GOAL_R26
    np.testing.assert_allclose(w.wind[0], [3.0, -1.5])
    # the last window of a track ends at its last sample; windows never span two tracks
    last7 = np.flatnonzero(w.track == 0)[-1]
    np.testing.assert_allclose(w.future[last7, -1], land[-1], atol=0.05)
    assert set(np.unique(w.track).tolist()) <= {0, 1, 2, 3}
    # relative windows: current position at the origin; 40 m per sample along the course
    h, f = w.relative()
    np.testing.assert_allclose(h[:, -1], 0.0, atol=1e-6)
    np.testing.assert_allclose(f[0, 0], land[11] - land[10], atol=0.05)
    hh, fh = w.relative(heading_frame=True)
    np.testing.assert_allclose(fh[0, :, 0], 40.0 * np.arange(1, 21), atol=0.1)  # straight ahead, +x
    np.testing.assert_allclose(fh[0, :, 1], 0.0, atol=0.1)
    onehot = w.goal_onehot()
    assert onehot.shape == (len(w), airfield.N_GOALS) and np.all(onehot.sum(axis=1) == 1)
    assert make_windows(tracks, stride=5).history.shape[0] == sum(
        len(range(0, len(t) - 30, 5)) for t in tracks if t.goal >= 0)
    # split by scene file: no file in both halves
    tr, va = split_tracks(tracks, 0.5, seed=1)
    assert {t.source for t in tr}.isdisjoint({t.source for t in va}) and len(tr) + len(va) == len(tracks)


def test_track_goal_labels() -> None:
    assert track_goal(_landing_positions()) == airfield.GOAL_R26
    assert track_goal(_departure_positions()) == airfield.GOAL_N
    # an arrival from beyond 9 km is labelled by its landing, not by the sector where it started
    far_in = np.concatenate([_departure_positions()[::-1][:200], _landing_positions()])
    assert track_goal(far_in) == airfield.GOAL_R26
    # circling over the field: no goal
    a = np.linspace(0, 2 * np.pi, 100)
    circle = np.stack([700 + 2000 * np.cos(a), 2000 * np.sin(a), np.full_like(a, 700.0)], axis=1)
    assert track_goal(circle) == NO_GOAL


# ---------------------------------------------------------------------------------------------------------------
# Generator
# ---------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> store.DemoSet:
    return store.generate_demos(tmp_path_factory.mktemp("demos") / "set", days=6, seed=11)


def _tracks_by_flight(demo: store.DemoSet) -> dict[tuple[str, str], Track]:
    return {(Path(t.source).relative_to(demo.root).as_posix(), t.aircraft): t for t in demo.tracks("all")}


def test_generated_files_are_in_trajair_format(generated: store.DemoSet) -> None:
    files = sorted((generated.root / "processed_data").rglob("*.txt"))
    assert files and generated.train_dir.is_dir() and generated.test_dir.is_dir()
    assert any(f.parent == generated.test_dir for f in files)  # round(0.15 * 6) = 1 test day
    multi = 0
    for f in files:
        lines = f.read_text().splitlines()
        cols = np.array([[float(v) for v in ln.split(" ")] for ln in lines])
        assert cols.shape[1] == 7  # Frame ID x y z headwind crosswind, space-delimited
        assert np.all(cols[:, 0] == np.round(cols[:, 0])) and np.all(cols[:, 1] == np.round(cols[:, 1]))
        # km in the runway frame: within 13 km of the field, z about 0.38-1.6 km MSL
        assert np.abs(cols[:, 2:4]).max() < 14.0 and 0.37 < cols[:, 4].min() and cols[:, 4].max() < 1.7
        assert np.abs(cols[:, 5:7]).max() < 12.0  # wind, m/s
        assert np.all(np.diff(cols[:, 0]) >= 0)  # rows in frame order
        for aircraft in np.unique(cols[:, 1]):
            fr = cols[cols[:, 1] == aircraft, 0]
            assert np.all(np.diff(fr) == 1.0)  # 1 Hz, no gaps
        multi += len(np.unique(cols[:, 1])) > 1
    assert multi >= 3  # several aircraft in a scene where traffic overlaps
    # the manifest lists every flight, each a track of the files
    by_flight = _tracks_by_flight(generated)
    assert len(by_flight) == len(generated.flights)
    for fl in generated.flights:
        assert len(by_flight[fl.file, fl.aircraft]) == fl.samples
    doc = json.loads((generated.root / store.MANIFEST_NAME).read_text())
    assert doc["seed"] == 11 and doc["days"] == 6 and len(doc["flights"]) == len(generated.flights)
    assert store.load_demo_set(generated.root).flights == generated.flights


def test_generated_traffic_is_varied_and_noisy(generated: store.DemoSet) -> None:
    flights = generated.flights
    arrivals = [f for f in flights if f.kind == "arrival"]
    departures = [f for f in flights if f.kind == "departure"]
    assert len(arrivals) > 40 and len(departures) > 40
    assert {f.start for f in arrivals} == set(airfield.SECTOR_GOALS)  # arrivals from every bearing
    assert {f.goal for f in departures} == set(airfield.SECTOR_GOALS)
    assert {f.runway for f in flights} == {"08", "26"}
    breaking = [f for f in arrivals if f.breaks_rules]
    assert 0.2 <= len(breaking) / len(arrivals) <= 0.45  # roughly a third
    assert {f.intent for f in arrivals} == set(ARRIVAL_INTENTS)
    # every compliant flight reaches the goal it meant to
    assert all(f.reached == f.goal for f in flights if not f.breaks_rules)
    by_flight = _tracks_by_flight(generated)
    # pilot-to-pilot variation: downwind offsets of compliant runway-26 arrivals differ by hundreds of metres
    offsets = []
    for f in arrivals:
        if f.intent == "compliant":
            p = by_flight[f.file, f.aircraft].positions
            pattern_y = p[:, 1] if f.runway == "26" else -p[:, 1]
            pattern_x = p[:, 0] if f.runway == "26" else L - p[:, 0]
            on_dw = (pattern_x > 0) & (pattern_x < L) & (pattern_y < -300) & (pattern_y > -2000)
            if on_dw.sum() > 10:
                offsets.append(float(np.median(pattern_y[on_dw])))
    assert len(offsets) > 10 and np.ptp(offsets) > 400.0
    # ADS-B-like noise: straight flight is not exactly straight (second differences of metres)
    p = by_flight[departures[0].file, departures[0].aircraft].positions
    acc = np.diff(p[:30, :2], n=2, axis=0)
    assert 0.2 < float(np.std(acc)) < 5.0


def test_generator_is_reproducible_by_seed(tmp_path: Path) -> None:
    a = store.generate_demos(tmp_path / "a", days=1, seed=5)
    b = store.generate_demos(tmp_path / "b", days=1, seed=5)
    c = store.generate_demos(tmp_path / "c", days=1, seed=6)
    d = store.generate_demos(tmp_path / "d", days=2, seed=5)

    def texts(root: Path, day: int = 0) -> dict[str, str]:
        return {f.name: f.read_text() for f in sorted((root / "processed_data").rglob(f"{day:03d}_*.txt"))}

    assert texts(a.root) and texts(a.root) == texts(b.root)
    assert a.flights == b.flights
    assert texts(c.root) != texts(a.root)
    assert texts(d.root, 0) == texts(a.root, 0)  # day 0 does not depend on how many days follow


def _verdict(rule: str, scenario: airfield.Scenario, track: Track) -> float:
    rules = load_rules()
    compiled = next(r for r in rules.compile_scenario(scenario).rules if r.name == rule)
    return float(compiled.robustness(track.states()))


def test_compliant_flights_satisfy_the_default_rules_and_rule_breakers_do_not(generated: store.DemoSet) -> None:
    by_flight = _tracks_by_flight(generated)
    checked = {"compliant": 0, "straight_in": 0, "right_hand": 0, "early_base": 0, "early_turn": 0}
    for f in generated.flights:
        tr = by_flight[f.file, f.aircraft]  # re-read from the written files, noise included
        if f.kind == "arrival":
            rho = _verdict("landing", f.scenario, tr)
            assert (rho > 0) == (f.intent == "compliant"), (f, rho)
        else:
            assert _verdict("departure", f.scenario, tr) > 0, f
            rho = _verdict("straight_out", f.scenario, tr)
            assert (rho > 0) == (f.intent == "compliant"), (f, rho)
        assert all(ok == (f.intent == "compliant") or rule == "departure" for rule, ok in f.satisfied.items())
        checked[f.intent] += 1
    assert all(n > 0 for n in checked.values()), checked
    # the compiled evaluator's verdicts agree with rtamt's on a few of them
    rules = load_rules()
    for f in [g for g in generated.flights if g.kind == "arrival"][:3]:
        compiled = next(r for r in rules.compile_scenario(f.scenario).rules if r.name == "landing")
        states = by_flight[f.file, f.aircraft].states()
        names = [n for n in rules.signal_names if n in compiled.text]
        assert (rtamt_robustness(compiled.text, rules.signals(states, names)) > 0) == (f.intent == "compliant")


def test_compliance_report_counts(generated: store.DemoSet) -> None:
    rows = {(c.rule, c.intent): c for c in generated.compliance}
    arrivals = [f for f in generated.flights if f.kind == "arrival"]
    assert rows["landing", "all"].flights == len(arrivals)
    assert rows["landing", "compliant"].fraction == 1.0
    for intent in ("straight_in", "right_hand", "early_base"):
        assert rows["landing", intent].fraction == 0.0
    n_ok = sum(f.intent == "compliant" for f in arrivals)
    assert rows["landing", "all"].fraction == pytest.approx(n_ok / len(arrivals))
    assert rows["departure", "all"].fraction == 1.0
    assert rows["straight_out", "early_turn"].fraction == 0.0 and rows["straight_out", "compliant"].fraction == 1.0


def test_default_demos_generate_once_into_the_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(store, "DEFAULT_DAYS", 1)
    calls: list[int] = []
    first = store.default_demos(tmp_path / "cache", progress=lambda done, total: calls.append(done))
    assert calls and calls[-1] == 3
    assert first.root == tmp_path / "cache" / store.default_demos_name(store.DEFAULT_SEED, 1)
    assert first.seed == store.DEFAULT_SEED and first.days == 1
    mtime = (first.root / store.MANIFEST_NAME).stat().st_mtime_ns
    calls.clear()
    second = store.default_demos(tmp_path / "cache", progress=lambda done, total: calls.append(done))
    assert not calls and second.flights == first.flights  # loaded, not generated again
    assert (first.root / store.MANIFEST_NAME).stat().st_mtime_ns == mtime
    assert [p.name for p in (tmp_path / "cache").iterdir()] == [first.root.name]  # no temporary left behind
    assert second.tracks("train")


def test_cli_demos_generate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demos", "generate", "--out", str(tmp_path / "g"), "--days", "1", "--seed", "3", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert any(line.startswith("landing") for line in out)
    doc = json.loads(out[-1])
    assert doc["days"] == 1 and doc["seed"] == 3 and doc["flights"] == doc["arrivals"] + doc["departures"]
    rules = {(c["rule"], c["intent"]) for c in doc["compliance"]}
    assert ("landing", "all") in rules and ("departure", "all") in rules
    assert list((tmp_path / "g" / "processed_data" / "train").glob("000_*.txt"))
    with pytest.raises(SystemExit):
        main(["demos", "generate", "--out", str(tmp_path / "h"), "--days", "0"])


def test_generating_again_replaces_the_set_and_refuses_foreign_scenes(tmp_path: Path) -> None:
    store.generate_demos(tmp_path / "g", days=3, seed=1)
    again = store.generate_demos(tmp_path / "g", days=1, seed=1)
    files = {f.relative_to(again.root).as_posix() for f in (again.root / "processed_data").rglob("*.txt")}
    assert files == {f.file for f in again.flights}  # no scene of day 1 or 2 left behind
    foreign = tmp_path / "f" / "processed_data" / "train"
    foreign.mkdir(parents=True)
    (foreign / "real.txt").write_text("0 1 0.0 0.0 0.5 0.0 0.0\n")
    with pytest.raises(ConfigError, match="not a generated set"):
        store.generate_demos(tmp_path / "f", days=1, seed=1)
    assert (foreign / "real.txt").exists()
