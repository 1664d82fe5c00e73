"""Tests of a real recorded flight and ``python -m app replay``: topics and schemas, Foxglove views, the summary,
JSON, the plot, errors, and recovery of a flight killed in mid-air."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from app.cli import main
from core.errors import DataError
from logs import topics as t
from logs.reader import read_flight

#: Every test here reads a flight flown by ``python -m app fly`` (a subprocess with its simulator).
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
#: Every wait on a flight process ends after this many wall seconds at most.
FLIGHT_TIMEOUT_S = 120.0
STEPS = 3


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def _app(*args: str, timeout: float = FLIGHT_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app", *args], capture_output=True, text=True, timeout=timeout,
                          env=_env())


def _last_json(text: str) -> dict[str, Any]:
    out = json.loads(text.strip().splitlines()[-1])
    assert isinstance(out, dict)
    return out


@pytest.fixture(scope="module")
def replay_flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """One real closed-loop flight (kinematic simulator over MAVLink), recorded; its path and fly's JSON."""
    path = tmp_path_factory.mktemp("replay") / "flight.mcap"
    done = _app("fly", "--sim", "kinematic", "--speedup", "20", "--max-steps", str(STEPS), "--log", str(path),
                "--json")
    assert done.returncode in (0, 1), done.stderr
    return path, _last_json(done.stdout)


def _summary(path: Path) -> Any:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return summary


# --- the recording ----------------------------------------------------------------------------------------


def test_every_topic_has_its_schema_and_encoding(replay_flight: tuple[Path, dict[str, Any]]) -> None:
    path, _ = replay_flight
    summary = _summary(path)
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == {tp.name for tp in t.TOPICS} | {fx.name for fx in t.FOXGLOVE_TOPICS}
    for tp in t.TOPICS:
        c = channels[tp.name]
        schema = summary.schemas[c.schema_id]
        assert (c.message_encoding, schema.encoding, schema.name) == ("json", "jsonschema", tp.schema_name)
        assert json.loads(schema.data) == tp.schema
    for fx in t.FOXGLOVE_TOPICS:
        c = channels[fx.name]
        schema = summary.schemas[c.schema_id]
        assert (c.message_encoding, schema.encoding, schema.name) == ("protobuf", "protobuf", fx.schema_name)
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    assert counts["/planner/decision"] == counts["/planner/tree"] == counts["/scene/tree"] == STEPS
    assert counts["/scene/regions"] == counts["/tf"] == 1
    assert counts["/flight/log"] == counts["/flight/event"] >= 2
    assert counts["/map/position"] == counts["/vehicle/state"] > 20 * STEPS


def test_each_json_message_validates_against_its_recorded_schema(replay_flight: tuple[Path, dict[str, Any]]) -> None:
    path, _ = replay_flight
    seen: dict[str, int] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding != "json":
                continue
            assert schema is not None
            jsonschema.validate(json.loads(message.data), json.loads(schema.data),
                                cls=jsonschema.Draft202012Validator)
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
    # every project topic has messages, bar /traffic: this flight has no other aircraft
    assert set(seen) == {tp.name for tp in t.TOPICS} - {t.TRAFFIC.name}


def test_foxglove_views_decode_and_lie_at_kbtp(replay_flight: tuple[Path, dict[str, Any]]) -> None:
    path, _ = replay_flight
    decoded: dict[str, list[Any]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, proto in reader.iter_decoded_messages(topics=[fx.name for fx in t.FOXGLOVE_TOPICS]):
            decoded.setdefault(channel.topic, []).append(proto)
    states = read_flight(path).payloads("/vehicle/state")
    fixes = decoded["/map/position"]
    lat = np.array([fx.latitude for fx in fixes])
    lon = np.array([fx.longitude for fx in fixes])
    # the SW start is 8.5 km from the field: every fix within 0.12 deg of KBTP (40.77 N, 79.95 W)
    assert np.all(np.abs(lat - 40.7766) < 0.12) and np.all(np.abs(lon + 79.951) < 0.12)
    assert lat.std() > 1e-4  # the aircraft moved
    assert [(s["lat_deg"], s["lon_deg"], s["alt_m_msl"]) for s in states] == \
        [(fx.latitude, fx.longitude, fx.altitude) for fx in fixes]
    (regions,) = decoded["/scene/regions"]
    ids = {e.id for e in regions.entities}
    assert {"downwind_26", "base_26", "final_26", "runway"} <= ids
    assert all(e.frame_id == t.RUNWAY_FRAME for e in regions.entities)
    (tf,) = decoded["/tf"]
    assert (tf.parent_frame_id, tf.child_frame_id) == (t.MAP_FRAME, t.RUNWAY_FRAME)
    trees = read_flight(path).payloads("/planner/tree")
    for scene, tree in zip(decoded["/scene/tree"], trees, strict=True):
        line = scene.entities[0].lines[0]
        assert len(line.points) == 2 * (len(tree["parent"]) - 1)
    assert [m.message for m in decoded["/flight/log"]] == [e["message"] for e in
                                                           read_flight(path).payloads("/flight/event")]


# --- replay -----------------------------------------------------------------------------------------------


def test_replay_json_matches_the_file_and_the_flight(replay_flight: tuple[Path, dict[str, Any]]) -> None:
    path, flown = replay_flight
    done = _app("replay", str(path), "--json", "--steps")
    assert done.returncode == 0, done.stderr
    out = _last_json(done.stdout)
    summary = _summary(path)
    # every channel of the file (MCAP's statistics leave out channels without messages, e.g. /traffic here)
    stats = summary.statistics.channel_message_counts
    file_counts = {c.topic: stats.get(cid, 0) for cid, c in summary.channels.items()}
    assert out["topics"] == file_counts
    assert out["decisions"] == flown["steps"] == STEPS
    assert out["result"] == flown["result"] and out["complete"] is True
    assert out["robustness"] == pytest.approx(flown["robustness"])
    assert out["robustness_by_rule"] == pytest.approx(flown["robustness_by_rule"])
    assert out["recovered"] is False and out["recovery_note"] is None
    assert out["scenario"] == f"{flown['start']}->{flown['goal']}"
    assert out["flight_time_s"] == pytest.approx(flown["sim_time_s"], abs=1.5)
    assert [row["decision"] for row in out["timeline"]] == [1, 2, 3]
    decisions = read_flight(path).payloads("/planner/decision")
    for row, d in zip(out["timeline"], decisions, strict=True):
        assert row["primitive"] == d["primitive"]["name"]
        assert row["visits"] == d["visits"][d["primitive"]["index"]] and row["simulations"] == d["simulations"]
    # the human summary goes to stderr with --json, so stdout is exactly one JSON line
    assert len(done.stdout.strip().splitlines()) == 1
    assert "scenario     SW->R26" in done.stderr and "recovered    no" in done.stderr


def test_replay_text_summary_and_timeline(replay_flight: tuple[Path, dict[str, Any]],
                                          capsys: pytest.CaptureFixture[str]) -> None:
    path, flown = replay_flight
    assert main(["replay", str(path), "--steps"]) == 0
    text = capsys.readouterr().out
    assert f"result       {flown['result']}" in text
    assert f"decisions    {STEPS}" in text
    assert "landing" in text and ("satisfied" in text or "violated" in text)
    rows = [line for line in text.splitlines() if line.strip()[:2].strip().isdigit()]
    assert [int(r.split()[0]) for r in rows] == [1, 2, 3]


def test_replay_plot_writes_a_png_with_path_regions_and_runway(replay_flight: tuple[Path, dict[str, Any]],
                                                               tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    from matplotlib.image import imread

    from logs.foxglove import REGION_PALETTE

    path, _ = replay_flight
    png = tmp_path / "flight.png"
    assert main(["replay", str(path), "--plot", str(png), "--decision", "2", "--json"]) == 0
    out = _last_json(capsys.readouterr().out)
    assert out["plot"] == str(png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = imread(png)[:, :, :3]
    assert img.shape[0] > 500 and img.shape[1] > 1000

    def pixels(rgb: tuple[float, float, float], tol: float = 0.04) -> int:
        return int(np.all(np.abs(img - np.array(rgb)) < tol, axis=2).sum())

    assert pixels((0xC0 / 255, 0x39 / 255, 0x2B / 255)) > 300  # the flown path
    assert pixels(REGION_PALETTE[0]) > 200  # the first named region's outline (downwind 26)
    assert pixels((0.15, 0.15, 0.15)) > 100  # the runway


def test_replay_errors_are_one_sentence_and_exit_2(replay_flight: tuple[Path, dict[str, Any]], tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = replay_flight
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(3000))
    hollow = tmp_path / "hollow.mcap"
    hollow.write_bytes(path.read_bytes()[:8] + os.urandom(3000))
    cases = [([str(tmp_path / "nope.mcap")], "cannot read"), ([str(junk)], "not an MCAP file"),
             ([str(hollow)], "holds no recorded flight"),
             ([str(path), "--plot", str(tmp_path / "p.png"), "--decision", "9"], "between 1 and 3"),
             ([str(path), "--plot", str(tmp_path / "no" / "dir" / "p.png")], "cannot write the plot")]
    for args, phrase in cases:
        assert main(["replay", *args]) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and phrase in err[0], (args, err)
    done = _app("replay", str(junk))
    assert done.returncode == 2 and "Traceback" not in done.stderr and done.stderr.count("\n") == 1


def test_replay_of_a_truncated_file_says_it_recovered(replay_flight: tuple[Path, dict[str, Any]], tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = replay_flight
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])
    assert main(["replay", str(cut), "--json"]) == 0
    captured = capsys.readouterr()
    out = _last_json(captured.out)
    assert out["recovered"] is True and "no summary" in out["recovery_note"]
    assert out["result"] is None and out["complete"] is False
    assert 1 <= out["decisions"] <= STEPS
    assert out["topics"] == read_flight(cut).counts
    assert "recovered    yes" in captured.err


# --- crash safety -----------------------------------------------------------------------------------------


def _decisions_in(path: Path) -> int:
    if not path.exists() or path.stat().st_size < 64:
        return 0
    try:
        return len(read_flight(path, topics="/planner/decision").timeline)
    except DataError:  # a file caught in its first bytes may not parse yet; try again
        return 0


def test_flight_killed_mid_air_is_recovered_but_for_at_most_one_decision(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    err = (tmp_path / "fly.err").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "app", "fly", "--sim", "kinematic", "--speedup", "20",
                             "--max-steps", "30", "--log", str(path)], stdout=subprocess.DEVNULL, stderr=err,
                            stdin=subprocess.DEVNULL, env=_env(), start_new_session=True)
    seen = 0
    try:
        deadline = time.monotonic() + FLIGHT_TIMEOUT_S
        while seen < 2:
            assert proc.poll() is None, f"fly ended before 2 decisions: {(tmp_path / 'fly.err').read_text()}"
            assert time.monotonic() < deadline, "fly did not record 2 decisions in time"
            time.sleep(0.2)
            seen = _decisions_in(path)
        os.killpg(proc.pid, signal.SIGKILL)  # fly and its simulator child, mid-air
        proc.wait(timeout=FLIGHT_TIMEOUT_S)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(timeout=FLIGHT_TIMEOUT_S)
        err.close()
    assert proc.returncode == -signal.SIGKILL
    done = _app("replay", str(path), "--json")
    assert done.returncode == 0, done.stderr
    out = _last_json(done.stdout)
    assert out["recovered"] is True and out["complete"] is False and out["result"] is None
    assert out["decisions"] >= seen - 1
    assert "recovered    yes" in done.stderr and "no summary" in done.stderr
    assert out["robustness_source"].startswith("decision")


# --- flight quality ---------------------------------------------------------------------------------------


def _quality_of_file(path: Path) -> tuple[Any, np.ndarray]:
    """``planner.quality.flight_quality`` of the file's /vehicle/state messages, resampled here to 1 Hz (the first
    sample at or after each whole second since the first sample, as ``fly``'s flown history) with the scenario of
    the start event; and that trace (T, 6)."""
    import math

    from core import airfield
    from planner.quality import flight_quality

    log = read_flight(path)
    keys = ("sim_time_s", "x_m", "y_m", "alt_m_msl", "course_deg")
    states = [s for s in log.payloads("/vehicle/state") if all(isinstance(s.get(k), int | float) for k in keys)]
    (start,) = [e for e in log.payloads("/flight/event") if e["kind"] == "start"]
    scenario = airfield.Scenario.parse(start["detail"]["scenario"])
    rows = []
    t0 = states[0]["sim_time_s"]
    for s in states:
        while s["sim_time_s"] >= t0 + len(rows) - 1e-9:
            rows.append([s["x_m"], s["y_m"], s["alt_m_msl"], float(airfield.bearing_deg_to_course(s["course_deg"])),
                         s["airspeed_m_s"], s["vs_m_s"]])
    assert len(rows) == math.floor(states[-1]["sim_time_s"] - t0 + 1e-9) + 1
    return flight_quality(np.array(rows), scenario), np.array(rows)


def test_replay_quality_line_and_json_match_flight_quality_of_the_flown_states(
        replay_flight: tuple[Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path, flown = replay_flight
    want, trace = _quality_of_file(path)
    assert main(["replay", str(path), "--json"]) == 0
    captured = capsys.readouterr()
    out = _last_json(captured.out)
    assert set(out["quality"]) == {"full_turns", "pattern_full_turns", "turn_reversals", "straight_final_m",
                                   "time_to_goal_s", "path_length_m"}
    assert out["quality"] == pytest.approx(want.to_dict())
    # three decisions from 8.5 km out: a minute of flight, no circle, no runway yet
    assert out["quality"]["time_to_goal_s"] is None and out["quality"]["full_turns"] == 0
    # the 1 Hz path is no longer than the path through every telemetry sample, nor shorter than its own chord
    xy = np.array([[s["x_m"], s["y_m"]] for s in read_flight(path).payloads("/vehicle/state")])
    fine_m = float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))
    chord_m = float(np.hypot(*(trace[-1, :2] - trace[0, :2])))
    assert chord_m - 1e-6 <= out["quality"]["path_length_m"] <= fine_m + 1e-6
    (line,) = [ln for ln in captured.err.splitlines() if ln.startswith("  quality")]
    turns = "full turn" if want.full_turns == 1 else "full turns"
    reversals = "reversal" if want.turn_reversals == 1 else "reversals"
    in_pattern = f" ({want.pattern_full_turns} in the pattern)" if want.pattern_full_turns != want.full_turns else ""
    assert line == (f"  quality      {want.full_turns} {turns}{in_pattern}, {want.turn_reversals} {reversals}, "
                    f"straight final {want.straight_final_m / 1000:.1f} km, goal not reached, "
                    f"path {want.path_length_m / 1000:.1f} km")
    # a recording cut short is judged on what it holds
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.8)])
    assert main(["replay", str(cut), "--json"]) == 0
    out = _last_json(capsys.readouterr().out)
    assert out["quality"] == pytest.approx(_quality_of_file(cut)[0].to_dict())
    assert out["quality"]["path_length_m"] <= want.path_length_m


def test_replay_quality_is_null_without_a_scenario_or_with_fewer_than_2_samples(
        replay_flight: tuple[Path, dict[str, Any]]) -> None:
    import dataclasses

    from app.replay import format_summary, summarize, summary_json
    from logs.reader import FlightLog, LoggedMessage

    path, _ = replay_flight
    log = read_flight(path)

    def keep(which: Any) -> FlightLog:
        timeline = tuple(m for m in log.timeline if which(m))
        messages = {topic: tuple(m for m in timeline if m.topic == topic) for topic in log.messages}
        return dataclasses.replace(log, timeline=timeline, messages=messages)

    def is_start(m: LoggedMessage) -> bool:
        return m.topic == "/flight/event" and m.data.get("kind") == "start"

    first_state = next(m for m in log.timeline if m.topic == "/vehicle/state")
    full = summarize(log)
    assert full.quality is not None and summary_json(full)["quality"] == full.quality.to_dict()
    no_scenario = dataclasses.replace(keep(lambda m: not is_start(m)), metadata={})
    one_sample = keep(lambda m: m.topic != "/vehicle/state" or m is first_state)
    for flight in (no_scenario, one_sample):
        s = summarize(flight)
        assert s.quality is None
        assert summary_json(s)["quality"] is None
        assert "quality" not in format_summary(s)
        assert set(summary_json(s)) == set(summary_json(full))


def test_the_flown_trace_is_sampled_each_second_after_the_first_sample_so_the_goal_sample_is_kept() -> None:
    """Telemetry at 10 Hz from t = 0.6 s ends, as ``fly`` ends it, on the 1 Hz sample that meets the R26 box
    (entered at t = 40.3 s): the trace is sampled at 0.6 + k s (not at whole seconds of the clock, where the
    sample at 40.0 s would still be outside), so the goal is reached at 40 s."""
    from app.replay import flown_trace, format_summary, summarize
    from core import airfield
    from logs.reader import FlightLog, LoggedMessage

    t0, k_goal, v = 0.6, 40, 46.3
    x0 = airfield.R26_BOX_X_MAX_M + v * (k_goal + 0.3 - t0)
    states = [{"sim_time_s": t0 + i / 10, "x_m": x0 - v * i / 10, "y_m": 20.0,
               "alt_m_msl": airfield.FIELD_ELEVATION_M + 100.0, "course_deg": 251.9 + 1.0, "heading_deg": 251.9,
               "airspeed_m_s": v, "vs_m_s": 0.0} for i in range(10 * k_goal + 1)]
    start = {"sim_time_s": t0, "kind": "start", "detail": {"scenario": "E->R26"}, "message": "flying E->R26"}

    def message(topic: str, data: dict[str, Any], seq: int) -> LoggedMessage:
        ns = round(data["sim_time_s"] * 1e9)
        return LoggedMessage(topic, ns, ns, seq, data)

    timeline = (message("/flight/event", start, 0),
                *(message("/vehicle/state", s, i + 1) for i, s in enumerate(states)))
    log = FlightLog(source="synthetic", timeline=timeline, metadata={}, recovered=False,
                    messages={"/vehicle/state": timeline[1:], "/flight/event": timeline[:1]})
    trace = flown_trace(log)
    assert trace.shape == (k_goal + 1, 6)
    np.testing.assert_allclose(trace[:, 0], [x0 - v * k for k in range(k_goal + 1)])
    code, index = airfield.first_event(trace)
    assert (int(code), int(index)) == (airfield.GOAL_R26, k_goal)
    quality = summarize(log).quality
    assert quality is not None
    assert quality.time_to_goal_s == k_goal
    # the final flown, and on from the goal sample to the threshold
    assert quality.straight_final_m == pytest.approx(v * k_goal + trace[k_goal, 0] - airfield.RUNWAY_LENGTH_M)
    assert quality.path_length_m == pytest.approx(v * k_goal)
    assert "40 s to the goal" in format_summary(summarize(log))
