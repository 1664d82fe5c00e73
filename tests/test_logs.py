"""Tests of logs: MCAP recording and reading, schemas, crash recovery, metadata, JSON conversion."""

from __future__ import annotations

import io
import json
import math
import os
import subprocess
import sys
import textwrap
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.writer import Writer

from core import airfield
from core.errors import DataError
from logs import topics as t
from logs.reader import FlightLog, read_flight
from logs.recorder import Recorder, default_log_path, encode_json
from planner import flight as fl
from planner.policy import ProgressValue, make_policy
from planner.primitives import PrimitiveLibrary, build_library
from planner.rules import ScenarioRules, load_rules
from planner.search import Search, SearchConfig

SCENARIO = airfield.Scenario("W", "R26")
WALL0_NS = 1_700_000_000_000_000_000
N_DECISIONS = 3
#: Every wait for the child process of the kill test ends after this many wall seconds at most.
KILL_TIMEOUT_S = 20.0


class FakeClock:
    """Wall clock in ns that advances 1 ms per call, so publish times are known."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self) -> int:
        self.calls += 1
        return WALL0_NS + self.calls * 1_000_000


@pytest.fixture(scope="module")
def logs_planner() -> tuple[PrimitiveLibrary, ScenarioRules, Search]:
    library = build_library()
    rules = load_rules().compile_scenario(SCENARIO)
    search = Search(SCENARIO, make_policy("heuristic", library), ProgressValue(), library, rules.rules,
                    SearchConfig(simulations=24, batch=4))
    return library, rules, search


def state_of(sample: np.ndarray, sim_time_s: float) -> dict[str, Any]:
    lat, lon, _ = (float(v) for v in airfield.runway_to_geodetic(sample[0], sample[1], sample[2]))
    course = float(airfield.course_to_bearing_deg(sample[3]))
    return t.state_message(sim_time_s=sim_time_s, x_m=sample[0], y_m=sample[1], alt_m_msl=sample[2],
                           lat_deg=lat, lon_deg=lon, heading_deg=course, course_deg=course,
                           airspeed_m_s=sample[4], groundspeed_m_s=sample[4], vs_m_s=sample[5],
                           roll_deg=0.0, pitch_deg=float("nan"), mode="GUIDED")


Written = list[tuple[str, Any]]


def record_flight(target: Any, planner: tuple[PrimitiveLibrary, ScenarioRules, Search],
                  finish: bool = True) -> tuple[Recorder, Written, list[tuple[int, int]]]:
    """Fly N_DECISIONS kinematic decisions and record every topic. Returns the recorder, what was written
    (topic, message as plain JSON) in write order, and (stream offset, messages written) after each flush."""
    library, rules, search = planner
    written: Written = []
    flushes: list[tuple[int, int]] = []
    rec = Recorder(target, wall_clock_ns=FakeClock())
    rec.start()

    def put(method: Any, topic: str, message: dict[str, Any]) -> None:
        method(message)
        written.append((topic, t.jsonable(message)))

    rec.config({"scenario": str(SCENARIO), "search": SearchConfig(simulations=24, batch=4), "seed": 7})
    trace = airfield.start_state(SCENARIO.start)[None, :]
    put(rec.event, t.FLIGHT_EVENT.name, t.event_message(0.0, fl.EVENT_START, "flight started",
                                                         {"start": SCENARIO.start, "goal": SCENARIO.goal}))
    put(rec.state, t.VEHICLE_STATE.name, state_of(trace[-1], 0.0))
    for step in range(N_DECISIONS):
        now = float(trace.shape[0] - 1)
        res = search.run(trace, seed=step)
        path = library.rollout_one(trace[-1], res.action)
        put(rec.tree, t.PLANNER_TREE.name, t.tree_message(step, now, res.snapshot()))
        children = library.rollout(trace[-1][None])[0]
        put(rec.robustness, t.RULES_ROBUSTNESS.name, t.robustness_message(
            step, now, {r.name: float(r.robustness(trace)) for r in rules.rules},
            {r.name: r.children(r.summarize(trace), children) for r in rules.rules}))
        put(rec.decision, t.PLANNER_DECISION.name, t.decision_message(
            step, now, res, library.names[res.action], trace[-1], path))
        flushes.append((target.tell() if isinstance(target, io.BytesIO) else -1, len(written)))
        put(rec.command, t.LINK_COMMAND.name, t.command_message(
            now, 1.7e9 + now, "SET_POSITION_TARGET_GLOBAL_INT", {"airspeed_m_s": path[0, 4], "yaw_deg": 72.0},
            None if step == 1 else "MAV_RESULT_ACCEPTED", None if step == 1 else 0.012))
        for k, sample in enumerate(path):
            put(rec.state, t.VEHICLE_STATE.name, state_of(sample, now + k + 1))
        trace = np.concatenate([trace, path])
    put(rec.event, t.FLIGHT_EVENT.name, t.event_message(float(trace.shape[0] - 1), fl.EVENT_END, "flight ended",
                                                         {"result": "timeout"}))
    if finish:
        rec.close()
    return rec, written, flushes


@pytest.fixture(scope="module")
def logs_flight(logs_planner: tuple[PrimitiveLibrary, ScenarioRules, Search]
                ) -> tuple[bytes, Written, list[tuple[int, int]]]:
    buf = io.BytesIO()
    _, written, flushes = record_flight(buf, logs_planner)
    return buf.getvalue(), written, flushes


def as_written(log: FlightLog) -> Written:
    return [(m.topic, m.data) for m in log.timeline]


# --- topics and schemas -----------------------------------------------------------------------------------


def test_every_schema_is_valid_draft_2020_12_and_named() -> None:
    assert len({tp.name for tp in t.TOPICS}) == len(t.TOPICS) == 7
    for tp in t.TOPICS:
        jsonschema.Draft202012Validator.check_schema(tp.schema)
        assert tp.schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        assert tp.schema_name.startswith("ftr.") and tp.schema["title"] == tp.schema_name
        assert (tp.message_encoding, tp.schema_encoding) == ("json", "jsonschema")
        assert json.loads(tp.schema_data) == tp.schema
    assert t.topic("/planner/tree") is t.PLANNER_TREE
    with pytest.raises(ValueError, match="/vehicle/state"):
        t.topic("/nope")


def test_schemas_reject_missing_extra_and_wrong_fields() -> None:
    state = t.jsonable(state_of(airfield.start_state("W"), 1.0))
    validator = jsonschema.Draft202012Validator(t.VEHICLE_STATE.schema)
    validator.validate(state)
    assert state["pitch_deg"] is None  # nan became null and null is allowed
    for bad in ({k: v for k, v in state.items() if k != "mode"}, {**state, "extra": 1}, {**state, "x_m": "1"},
                {**state, "sim_time_s": -1.0}):
        assert not validator.is_valid(bad)
    event = t.event_message(3.0, fl.EVENT_GOAL, "goal reached")
    jsonschema.validate(event, t.FLIGHT_EVENT.schema)
    assert not jsonschema.Draft202012Validator(t.FLIGHT_EVENT.schema).is_valid({**event, "kind": "landed"})
    with pytest.raises(ValueError, match="landed"):
        t.event_message(3.0, "landed", "no such kind")


def test_sim_time_ns() -> None:
    assert t.sim_time_ns(0.0) == 0
    assert t.sim_time_ns(20.5) == 20_500_000_000
    assert t.sim_time_ns(np.float64(1e-9)) == 1
    for bad in (-0.5, math.nan, math.inf):
        with pytest.raises(ValueError):
            t.sim_time_ns(bad)


# --- round trip -------------------------------------------------------------------------------------------


def test_round_trip_every_topic_validates(logs_flight: tuple[bytes, Written, list[tuple[int, int]]],
                                          logs_planner: tuple[PrimitiveLibrary, ScenarioRules, Search]) -> None:
    data, written, _ = logs_flight
    log = read_flight(io.BytesIO(data))
    assert not log.recovered and log.recovery_note is None
    assert as_written(log) == written
    n_states = 1 + 20 * N_DECISIONS
    assert log.counts == {"/vehicle/state": n_states, "/planner/decision": N_DECISIONS,
                          "/planner/tree": N_DECISIONS, "/rules/robustness": N_DECISIONS,
                          "/link/command": N_DECISIONS, "/flight/event": 2, "/traffic": 0}
    validators = {tp.name: jsonschema.Draft202012Validator(tp.schema) for tp in t.TOPICS}
    for m in log.timeline:
        validators[m.topic].validate(m.data)
        assert m.log_time_ns == round(m.data["sim_time_s"] * 1e9)
        assert WALL0_NS < m.publish_time_ns < WALL0_NS + 10**12
    for topic, msgs in log.messages.items():
        assert [m.sequence for m in msgs] == list(range(len(msgs))), topic
    library = logs_planner[0]
    decisions = log.payloads("/planner/decision")
    assert [d["step"] for d in decisions] == list(range(N_DECISIONS))
    for d in decisions:
        assert len(d["visits"]) == len(d["q"]) == len(d["prior"]) == len(d["h"]) == library.n_actions == 30
        assert sum(d["visits"]) == d["simulations"] == 24
        assert d["primitive"]["name"] == library.names[d["primitive"]["index"]]
        assert len(d["predicted_path"]) == 20 and d["budget"] == {"simulations": 24, "seconds": None}
    # each decision plans from where the previous one's path ended
    for a, b in zip(decisions, decisions[1:], strict=False):
        np.testing.assert_allclose(b["planned_from"], a["predicted_path"][-1])
    trees = log.payloads("/planner/tree")
    assert all(tr["parent"][0] == -1 and len(tr["position"]) == len(tr["visits"]) > 1 for tr in trees)
    robust = log.payloads("/rules/robustness")[0]
    assert set(robust["flown"]) == set(robust["children"]) == {"landing"}
    assert len(robust["children"]["landing"]) == 30
    commands = log.payloads("/link/command")
    assert commands[1]["result"] is None and commands[0]["result"] == "MAV_RESULT_ACCEPTED"
    states = log.payloads("/vehicle/state")
    assert states[0]["roll_deg"] == 0.0 and states[0]["pitch_deg"] is None
    assert [s["sim_time_s"] for s in states] == [float(k) for k in range(n_states)]


def test_filter_by_topic_and_time_both_read_paths(logs_flight: tuple[bytes, Written, list[tuple[int, int]]]
                                                  ) -> None:
    data, written, _ = logs_flight
    want = [(tp, m) for tp, m in written if tp == "/vehicle/state" and 10.0 <= m["sim_time_s"] < 25.0]
    assert len(want) == 15
    complete = read_flight(io.BytesIO(data), topics="/vehicle/state", start_s=10.0, end_s=25.0)
    assert not complete.recovered
    assert as_written(complete) == want and complete.counts == {"/vehicle/state": 15}
    streamed = read_flight(io.BytesIO(data[:-1]), topics=["/vehicle/state"], start_s=10.0, end_s=25.0)
    assert streamed.recovered and as_written(streamed) == want
    full = read_flight(io.BytesIO(data))
    assert [(m.topic, m.data) for m in full.select("/vehicle/state", 10.0, 25.0)] == want
    events = full.select(["/flight/event", "/planner/decision"], start_s=20.0)
    assert [m.topic for m in events] == ["/planner/decision", "/planner/decision", "/flight/event"]
    with pytest.raises(ValueError):
        full.select(start_s=5.0, end_s=1.0)


def test_metadata_round_trip(logs_flight: tuple[bytes, Written, list[tuple[int, int]]]) -> None:
    log = read_flight(io.BytesIO(logs_flight[0]))
    cfg = log.config
    assert cfg["scenario"] == "W->R26" and cfg["seed"] == "7"
    assert cfg["search.simulations"] == "24" and cfg["search.budget_s"] == "null" and cfg["search.c1"] == "0.5"
    assert set(log.metadata) == {"config"}
    assert all(isinstance(v, str) for v in cfg.values())
    flat = t.flatten_metadata({"a": {"b": {"c": True}}, "l": (1, np.int64(2)), "x": np.nan, "s": "text"})
    assert flat == {"a.b.c": "true", "l": "[1, 2]", "x": "null", "s": "text"}
    buf = io.BytesIO()
    with Recorder(buf) as rec:
        rec.metadata("vehicle", {"model": "kinematic"})
        rec.metadata("vehicle", {"speedup": 4})
        rec.config(flat)
    log2 = read_flight(io.BytesIO(buf.getvalue()))
    assert log2.metadata == {"vehicle": {"model": "kinematic", "speedup": "4"}, "config": flat}
    assert log2.timeline == () and set(log2.counts) == {tp.name for tp in t.TOPICS}
    assert not any(log2.counts.values())
    with pytest.raises(TypeError):
        t.flatten_metadata([1, 2])


# --- crash safety -----------------------------------------------------------------------------------------


def test_truncated_file_keeps_every_flushed_message(logs_flight: tuple[bytes, Written, list[tuple[int, int]]]
                                                    ) -> None:
    data, written, flushes = logs_flight
    assert len(flushes) == N_DECISIONS and flushes[0][0] > 0
    cuts = set(range(8, len(data), 61)) | {len(data) - k for k in range(1, 40)}
    for off, _ in flushes:
        cuts |= {off - 1, off, off + 1}
    flushed_offsets = sorted(flushes)
    for cut in sorted(cuts):
        log = read_flight(io.BytesIO(data[:cut]))
        assert log.recovered and log.recovery_note, cut
        got = as_written(log)
        assert got == written[: len(got)], cut  # a prefix, nothing invented or reordered
        must = max((n for off, n in flushed_offsets if off <= cut), default=0)
        assert len(got) >= must, (cut, len(got), must)
        if cut >= flushes[0][0]:
            assert log.config["scenario"] == "W->R26"
    # once the last decision's chunk is complete, only what followed it can be lost
    last_off, last_n = flushes[-1]
    assert len(read_flight(io.BytesIO(data[:last_off])).timeline) >= last_n


def test_damaged_chunk_in_a_finished_file_is_read_up_to_the_damage(
        logs_flight: tuple[bytes, Written, list[tuple[int, int]]]) -> None:
    data, written, flushes = logs_flight
    (first_end, first_n), (second_end, _) = flushes[0], flushes[1]
    bad = bytearray(data)
    bad[(first_end + second_end) // 2] ^= 0xFF  # inside the second decision's compressed chunk
    log = read_flight(io.BytesIO(bytes(bad)))
    assert log.recovered and "damaged" in (log.recovery_note or "")
    assert as_written(log) == written[:first_n]


def test_cut_inside_an_unchunked_message_drops_only_that_message() -> None:
    """Another writer's unchunked file: a message record cut short is dropped, never returned half-read."""
    buf = io.BytesIO()
    writer = Writer(buf, use_chunking=False)
    writer.start()
    schema = writer.register_schema(t.VEHICLE_STATE.schema_name, "jsonschema", t.VEHICLE_STATE.schema_data)
    channel = writer.register_channel(t.VEHICLE_STATE.name, "json", schema)
    ends = []
    for k in range(3):
        writer.add_message(channel, log_time=k, data=json.dumps({"sim_time_s": k, "mode": "X" * 50}).encode(),
                           publish_time=k)
        ends.append(buf.tell())
    data = buf.getvalue()
    for cut in range(ends[1] - 40, ends[2] + 1):
        log = read_flight(io.BytesIO(data[:cut]))
        assert log.recovered
        assert [m.data["sim_time_s"] for m in log.timeline] == list(range(sum(e <= cut for e in ends))), cut


def test_unfinished_recording_reads_back_after_flush(logs_planner: tuple[PrimitiveLibrary, ScenarioRules, Search],
                                                     tmp_path: Path) -> None:
    path = tmp_path / "deep" / "dir" / "flight.mcap"
    rec, written, _ = record_flight(path, logs_planner, finish=False)  # the end event flushed; no summary
    try:
        log = read_flight(path)
        assert log.recovered and "no summary" in (log.recovery_note or "")
        assert as_written(log) == written
    finally:
        rec.close()
    log = read_flight(str(path))
    assert not log.recovered and as_written(log) == written and log.source == str(path)


def test_killed_process_loses_at_most_the_last_decision(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    marker = tmp_path / "flushed"
    code = textwrap.dedent(f"""
        import pathlib, time
        from logs.recorder import Recorder
        rec = Recorder({str(path)!r}).start()
        rec.config({{"scenario": "W->R26"}})
        for step in range(2):
            for k in range(20):
                rec.state({{"sim_time_s": 20.0 * step + k, "mode": "GUIDED"}})
            rec.decision({{"step": step, "sim_time_s": 20.0 * step + 19}})
        rec.state({{"sim_time_s": 40.0, "mode": "GUIDED"}})  # after the last flush: may be lost
        pathlib.Path({str(marker)!r}).write_text("ok")
        time.sleep(60)
    """)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env)
    try:
        deadline = time.monotonic() + KILL_TIMEOUT_S
        while not marker.exists():
            assert proc.poll() is None, "the recording process died on its own"
            assert time.monotonic() < deadline, "the recording process did not flush in time"
            time.sleep(0.05)
    finally:
        proc.kill()
        proc.wait(timeout=KILL_TIMEOUT_S)
    log = read_flight(path)
    assert log.recovered
    assert log.counts["/planner/decision"] == 2 and log.counts["/vehicle/state"] == 40
    assert [d["step"] for d in log.payloads("/planner/decision")] == [0, 1]
    assert log.config == {"scenario": "W->R26"}


def test_exception_in_with_block_still_finishes_the_file() -> None:
    buf = io.BytesIO()
    with pytest.raises(RuntimeError, match="boom"), Recorder(buf) as rec:
        rec.state({"sim_time_s": 1.0})
        raise RuntimeError("boom")
    log = read_flight(io.BytesIO(buf.getvalue()))
    assert not log.recovered and log.payloads("/vehicle/state") == [{"sim_time_s": 1.0}]


# --- errors and lifecycle ---------------------------------------------------------------------------------


@pytest.mark.parametrize("content", [b"", b"\x89MCA", b"t,x,y,alt\n0,0,0,300\n", b"\x00" * 100],
                         ids=["empty", "short", "csv", "zeros"])
def test_not_mcap_raises_data_error(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "trace.csv"
    path.write_bytes(content)
    with pytest.raises(DataError, match="not an MCAP file"):
        read_flight(path)


def test_missing_file_raises_data_error(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="cannot read"):
        read_flight(tmp_path / "nope.mcap")


def test_lifecycle_errors() -> None:
    rec = Recorder(io.BytesIO())
    with pytest.raises(RuntimeError, match="not started"):
        rec.state({"sim_time_s": 0.0})
    rec.start()
    with pytest.raises(RuntimeError, match="only once"):
        rec.start()
    with pytest.raises(ValueError, match="unknown topic"):
        rec.write("/nope", {"sim_time_s": 0.0})
    with pytest.raises(ValueError, match="sim_time_s"):
        rec.state({"x_m": 1.0})
    with pytest.raises(ValueError, match="simulation time"):
        rec.state({"sim_time_s": -1.0})
    rec.state({"sim_time_s": 0.0})
    assert rec.counts["/vehicle/state"] == 1
    rec.close()
    rec.close()
    assert rec.closed
    with pytest.raises(RuntimeError, match="closed"):
        rec.state({"sim_time_s": 1.0})


def test_default_log_path() -> None:
    p = default_log_path("runs", SCENARIO, datetime(2025, 3, 4, 5, 6, 7))
    assert p == Path("runs") / "20250304-050607_W-R26.mcap"


# --- JSON conversion ----------------------------------------------------------------------------------------


def test_numpy_and_non_finite_values_become_plain_json() -> None:
    msg = {"sim_time_s": np.float64(2.5), "i": np.int64(3), "f32": np.float32(0.5), "b": np.bool_(True),
           "arr": np.array([1.0, np.nan, np.inf, -np.inf]), "ints": np.arange(3), "t": (1, 2.0),
           "nested": {"m": np.array([[1, 2], [3, 4]]), "n": float("nan")}, "s": np.str_("x"), "none": None}
    want = {"sim_time_s": 2.5, "i": 3, "f32": 0.5, "b": True, "arr": [1.0, None, "inf", "-inf"], "ints": [0, 1, 2],
            "t": [1, 2.0], "nested": {"m": [[1, 2], [3, 4]], "n": None}, "s": "x", "none": None}
    assert json.loads(encode_json(msg)) == want
    assert t.jsonable(msg) == want
    finite = {"a": np.array([1.5, 2.5]), "k": np.int32(4)}
    assert encode_json(finite) == b'{"a":[1.5,2.5],"k":4}'  # the fast path, compact
    assert json.loads(encode_json(SearchConfig(simulations=5)))["simulations"] == 5
    with pytest.raises(TypeError, match="object"):
        encode_json({"x": object()})
    with pytest.raises(TypeError, match="set"):
        t.jsonable({1, 2})
    # what the recorder writes is what the reader returns, nan as null
    buf = io.BytesIO()
    with Recorder(buf) as rec:
        rec.robustness({"step": 0, "sim_time_s": 0.0, "flown": {"landing": np.float64(np.nan)},
                        "children": {"landing": np.array([np.nan, -3.0])}})
    got = read_flight(io.BytesIO(buf.getvalue())).payloads("/rules/robustness")
    assert got == [{"step": 0, "sim_time_s": 0.0, "flown": {"landing": None}, "children": {"landing": [None, -3.0]}}]
    jsonschema.validate(got[0], t.RULES_ROBUSTNESS.schema)


def test_infinities_are_written_as_strings_and_read_back_as_floats() -> None:
    msg = {"step": 1, "sim_time_s": 20.0, "flown": {"landing": -math.inf, "departure": math.inf},
           "children": {"landing": np.array([-np.inf, 2.0, np.inf, np.nan])}}
    written = json.loads(encode_json(msg))
    assert written == {"step": 1, "sim_time_s": 20.0, "flown": {"landing": "-inf", "departure": "inf"},
                       "children": {"landing": ["-inf", 2.0, "inf", None]}}
    jsonschema.validate(written, t.RULES_ROBUSTNESS.schema)  # the strings are part of the schema
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**written, "flown": {"landing": "minus infinity"}}, t.RULES_ROBUSTNESS.schema)
    buf = io.BytesIO()
    with Recorder(buf) as rec:
        rec.robustness(msg)
        rec.event({"sim_time_s": 30.0, "kind": fl.EVENT_END, "message": "end",
                   "detail": {"robustness": {"landing": -math.inf}}})
    log = read_flight(io.BytesIO(buf.getvalue()))
    (back,) = log.payloads("/rules/robustness")
    assert back["flown"] == {"landing": -math.inf, "departure": math.inf}
    assert back["children"]["landing"][:3] == [-math.inf, 2.0, math.inf] and back["children"]["landing"][3] is None
    # a free-form object (an event's detail) has no schema to say it holds numbers: the string stays a string
    (end,) = log.payloads("/flight/event")
    assert end["detail"] == {"robustness": {"landing": "-inf"}}
    # a string field that happens to read "inf" is not a number
    assert t.decode({"mode": "inf", "x_m": "inf"}, t.VEHICLE_STATE.schema) == {"mode": "inf", "x_m": math.inf}


def test_publish_time_is_the_wall_clock_and_log_time_the_sim_time() -> None:
    buf = io.BytesIO()
    clock = FakeClock()
    with Recorder(buf, wall_clock_ns=clock) as rec:
        rec.state({"sim_time_s": 100.25})
        rec.state({"sim_time_s": 3.0})  # out of order in sim time: the reader sorts by log time
    msgs = read_flight(io.BytesIO(buf.getvalue())).timeline
    assert [(m.log_time_ns, m.publish_time_ns) for m in msgs] == [
        (3_000_000_000, WALL0_NS + 2_000_000), (100_250_000_000, WALL0_NS + 1_000_000)]
    assert msgs[1].sim_time_s == 100.25
