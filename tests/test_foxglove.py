"""Tests of logs.foxglove and the recorder's Foxglove views: Foxglove's well-known schemas, in memory."""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np
import pymap3d
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from core import airfield
from core.traffic import TrafficState
from logs import foxglove as fg
from logs import topics as t
from logs.reader import read_flight
from logs.recorder import Recorder
from planner import flight as fl
from planner.rules import Region, load_rules

FORMULA = "eventually(downwind_26 and eventually(base_26 and eventually(always(final_26))))"


def state_at(sim_time_s: float, x: float, y: float, alt: float, course_deg: float = 72.0) -> dict[str, Any]:
    lat, lon, _ = (float(v) for v in airfield.runway_to_geodetic(x, y, alt))
    return t.state_message(sim_time_s=sim_time_s, x_m=x, y_m=y, alt_m_msl=alt, lat_deg=lat, lon_deg=lon,
                           heading_deg=course_deg, course_deg=course_deg, airspeed_m_s=40.0, groundspeed_m_s=40.0,
                           vs_m_s=1.5, roll_deg=0.0, pitch_deg=2.0, mode="GUIDED")


def rotate(q: Any, v: np.ndarray) -> np.ndarray:
    """v (3,) rotated by the unit quaternion q (x, y, z, w)."""
    u = np.array([q.x, q.y, q.z])
    return np.asarray(v + 2.0 * np.cross(u, np.cross(u, v) + q.w * v))


# --- topics -----------------------------------------------------------------------------------------------


def test_foxglove_topics_name_the_maintained_schemas() -> None:
    names = {tp.name: tp.schema_name for tp in t.FOXGLOVE_TOPICS}
    assert names == {"/map/position": "foxglove.LocationFix", "/scene/tree": "foxglove.SceneUpdate",
                     "/scene/regions": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransform",
                     "/flight/log": "foxglove.Log", "/map/traffic": "foxglove.LocationFix",
                     "/scene/traffic": "foxglove.SceneUpdate"}
    assert not set(names) & {tp.name for tp in t.TOPICS}
    for tp in t.FOXGLOVE_TOPICS:
        assert (tp.message_encoding, tp.schema_encoding) == ("protobuf", "protobuf")
        assert tp.message_class.DESCRIPTOR.full_name == tp.schema_name
        assert len(tp.schema_data) > 100
    classes = [t.MAP_POSITION, t.SCENE_TREE, t.SCENE_REGIONS, t.FOXGLOVE_TRANSFORM, t.FLIGHT_LOG, t.MAP_TRAFFIC,
               t.SCENE_TRAFFIC]
    assert [tp.message_class for tp in classes] == [LocationFix, SceneUpdate, SceneUpdate, FrameTransform, Log,
                                                    LocationFix, SceneUpdate]
    with pytest.raises(ValueError, match="Foxglove"):
        _ = t.FoxgloveTopic("/x", "ftr.Thing").message_class


# --- builders ---------------------------------------------------------------------------------------------


def test_location_fix_of_a_state() -> None:
    s = state_at(12.5, 1000.0, -800.0, 700.0, course_deg=90.0)
    fix = fg.location_fix(s)
    assert fix is not None
    assert (fix.latitude, fix.longitude, fix.altitude) == (s["lat_deg"], s["lon_deg"], 700.0)
    assert fix.timestamp.seconds == 12 and fix.timestamp.nanos == 500_000_000
    assert fix.heading == pytest.approx(math.pi / 2)
    assert (fix.velocity.x, fix.velocity.y, fix.velocity.z) == pytest.approx((40.0, 0.0, 1.5), abs=1e-9)
    assert fg.location_fix({"sim_time_s": 1.0}) is None
    assert fg.location_fix({**s, "lat_deg": None}) is None
    assert fg.location_fix({**s, "lon_deg": math.nan}) is None


def test_tree_update_draws_one_segment_per_edge_coloured_by_visits() -> None:
    tree = {"step": 4, "sim_time_s": 80.0,
            "position": [[0, 0, 600], [900, 0, 600], [0, 900, 600], [1800, 0, 600], [None, None, None]],
            "parent": [-1, 0, 0, 1, 1], "visits": [20, 15, 4, 9, 0]}
    update = fg.tree_update(tree)
    (entity,) = update.entities
    assert entity.id == fg.TREE_ENTITY and entity.frame_id == t.RUNWAY_FRAME and entity.timestamp.seconds == 80
    (line,) = entity.lines
    assert line.type == LinePrimitive.LINE_LIST and line.scale_invariant
    pts = [(p.x, p.y, p.z) for p in line.points]
    # the node without a position is left out; each other edge joins parent -> node
    assert pts == [(0, 0, 600), (900, 0, 600), (0, 0, 600), (0, 900, 600), (900, 0, 600), (1800, 0, 600)]
    assert len(line.colors) == len(line.points)
    assert [c.r for c in line.colors[0::2]] == [c.r for c in line.colors[1::2]]
    # the most visited edge (15) is yellow-ish, the least (4) dark
    green = [c.g for c in line.colors[0::2]]
    assert green[0] > green[2] > green[1]
    assert green[0] == pytest.approx(0.906, abs=1e-3)
    assert {kv.key: kv.value for kv in entity.metadata}["step"] == "4"
    with pytest.raises(ValueError, match="one position"):
        fg.tree_update({**tree, "parent": [-1, 0]})


def test_regions_round_trip_with_active_ones_and_the_runway() -> None:
    rules = load_rules()
    active = fg.regions_named_in(rules.regions, [FORMULA])
    assert active == ["downwind_26", "base_26", "final_26"]
    assert fg.regions_named_in(["base_2", "final_26"], ["eventually(base_26)"]) == []
    region = Region("sky", (-math.inf, 100.0, -math.inf), (math.inf, 200.0, math.inf))
    update = fg.regions_update([*rules.regions.values(), region], active, sim_time_s=3.0)
    ids = [e.id for e in update.entities]
    assert ids == [*rules.regions, "sky", fg.RUNWAY_ENTITY]
    back = fg.region_boxes(update)
    assert set(back) == {*rules.regions, "sky"}
    for name, r in rules.regions.items():
        assert back[name] == (r.lower, r.upper, name in active)
    assert back["sky"] == (region.lower, region.upper, False)
    by_id = {e.id: e for e in update.entities}
    cube = by_id["downwind_26"].cubes[0]
    lo, hi = rules.regions["downwind_26"].lower, rules.regions["downwind_26"].upper
    assert (cube.pose.position.x, cube.size.y) == pytest.approx(((lo[0] + hi[0]) / 2, hi[1] - lo[1]))
    assert cube.color.a > by_id["gate_N"].cubes[0].color.a  # active boxes stand out
    sky = by_id["sky"].cubes[0]
    assert sky.size.x == pytest.approx(2 * airfield.BOUNDARY_RADIUS_M)
    assert sky.pose.position.z - sky.size.z / 2 == pytest.approx(airfield.FIELD_ELEVATION_M)
    runway = by_id[fg.RUNWAY_ENTITY].cubes[0]
    assert runway.size.x == pytest.approx(airfield.RUNWAY_LENGTH_M) and runway.pose.position.y == 0.0
    assert all(e.frame_id == t.RUNWAY_FRAME and e.timestamp.seconds == 3 for e in update.entities)


def test_map_transform_matches_the_geodesy() -> None:
    tf = fg.map_transform(0.0)
    assert (tf.parent_frame_id, tf.child_frame_id) == (t.MAP_FRAME, t.RUNWAY_FRAME)
    tr = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
    # the 26 threshold lies along the runway's +x, on the ground of the map frame
    end = rotate(tf.rotation, np.array([airfield.RUNWAY_LENGTH_M, 0.0, airfield.FIELD_ELEVATION_M])) + tr
    assert math.degrees(math.atan2(end[0], end[1])) == pytest.approx(airfield.RUNWAY_BEARING_DEG, abs=1e-9)
    assert end[2] == pytest.approx(0.0, abs=1e-9)
    # any point near the field: the map frame is ENU at the 08 threshold (flat earth: within a metre at 3 km)
    x, y, z = 2500.0, -1200.0, airfield.PATTERN_ALTITUDE_M_MSL
    lat, lon, alt = (float(v) for v in airfield.runway_to_geodetic(x, y, z))
    enu = pymap3d.geodetic2enu(lat, lon, alt, airfield.THRESHOLD_08_LAT_DEG, airfield.THRESHOLD_08_LON_DEG,
                               airfield.FIELD_ELEVATION_M)
    np.testing.assert_allclose(rotate(tf.rotation, np.array([x, y, z])) + tr, enu, atol=1.0)


def test_log_entry_levels() -> None:
    start = fg.log_entry(t.event_message(1.0, fl.EVENT_START, "flying W->R26"))
    assert (start.level, start.message, start.name) == (Log.INFO, "flying W->R26", "flight.start")
    assert fg.log_entry(t.event_message(2.0, fl.EVENT_LINK_LOST, "gone")).level == Log.WARNING
    assert fg.log_entry(t.event_message(2.0, fl.EVENT_ERROR, "bad")).level == Log.ERROR
    with pytest.raises(ValueError, match="not a Foxglove topic"):
        fg.decode("/vehicle/state", b"")


# --- the recorder -----------------------------------------------------------------------------------------


def _record(enable_after_first: bool) -> bytes:
    buf = io.BytesIO()
    rules = load_rules()
    with Recorder(buf) as rec:
        rec.config({"scenario": "W->R26"})
        if not enable_after_first:
            rec.enable_foxglove(rules.regions, [FORMULA])
        rec.state(state_at(7.0, -3000.0, -1000.0, 685.0))
        if enable_after_first:
            rec.enable_foxglove(rules.regions, [FORMULA])
        rec.event(t.event_message(7.0, fl.EVENT_START, "flying W->R26"))
        rec.state({"sim_time_s": 7.5, "mode": "GUIDED"})  # no position: no LocationFix
        rec.state(state_at(8.0, -2960.0, -1000.0, 686.0))
        rec.tree({"step": 0, "sim_time_s": 8.0, "position": [[0, 0, 600], [900, 0, 600]], "parent": [-1, 0],
                  "visits": [3, 3]})
        rec.event(t.event_message(9.0, fl.EVENT_END, "flight ended: timeout"))
        assert rec.foxglove
        with pytest.raises(RuntimeError, match="already"):
            rec.enable_foxglove(rules.regions)
        with pytest.raises(ValueError, match="unknown topic"):
            rec.write("/map/position", {"sim_time_s": 1.0})
    return buf.getvalue()


@pytest.mark.parametrize("enable_after_first", [False, True], ids=["before", "after-first-message"])
def test_recorder_writes_the_views_beside_the_json_topics(enable_after_first: bool) -> None:
    data = _record(enable_after_first)
    log = read_flight(io.BytesIO(data))
    assert not log.recovered
    assert log.counts == {"/vehicle/state": 3, "/planner/decision": 0, "/planner/tree": 1, "/rules/robustness": 0,
                          "/link/command": 0, "/flight/event": 2, "/map/position": 1 if enable_after_first else 2,
                          "/scene/tree": 1, "/scene/regions": 1, "/tf": 1, "/flight/log": 2, "/traffic": 0,
                          "/map/traffic": 0, "/scene/traffic": 0}
    # the static views take the first message's time (7 s), whenever they were enabled
    for topic in ("/scene/regions", "/tf"):
        (m,) = log.messages[topic]
        assert m.log_time_ns == 7_000_000_000
    for topic, msgs in log.messages.items():
        assert [m.sequence for m in msgs] == list(range(len(msgs))), topic
    # decoded by the file's own schemas (mcap-protobuf-support), not by the project's classes
    reader = make_reader(io.BytesIO(data), decoder_factories=[DecoderFactory()])
    summary = reader.get_summary()
    assert summary is not None
    schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert schemas["/scene/tree"].id == schemas["/scene/regions"].id  # one SceneUpdate schema, two channels
    decoded: dict[str, list[Any]] = {}
    for _, channel, message, proto in reader.iter_decoded_messages(
            topics=[tp.name for tp in t.FOXGLOVE_TOPICS]):
        decoded.setdefault(channel.topic, []).append(proto)
        ts = proto.entities[0].timestamp if channel.topic.startswith("/scene/") else proto.timestamp
        assert ts.seconds * 10**9 + ts.nanos == message.log_time, channel.topic
    fixes = decoded["/map/position"]
    assert [f.altitude for f in fixes] == ([686.0] if enable_after_first else [685.0, 686.0])
    assert [m.message for m in decoded["/flight/log"]] == ["flying W->R26", "flight ended: timeout"]
    assert len(decoded["/scene/tree"][0].entities[0].lines[0].points) == 2


def test_traffic_views_place_each_aircraft_where_it_was_reported() -> None:
    aircraft = [TrafficState(0xA00000, "TFC1", 9.0, 500.0, -900.0, 700.0, 0.0, 40.0, 1.5),
                TrafficState(0xA00001, "TFC2", 9.5, 2500.0, 0.0, 500.0, math.pi, 35.0, math.nan)]
    message = t.traffic_message(10.0, aircraft)
    buf = io.BytesIO()
    with Recorder(buf) as rec:
        rec.enable_foxglove([Region("box", (0.0, 0.0, 400.0), (100.0, 100.0, 500.0))])
        rec.traffic(message)
    log = read_flight(io.BytesIO(buf.getvalue()))
    assert log.counts["/traffic"] == 1 and log.counts["/map/traffic"] == 2 and log.counts["/scene/traffic"] == 1
    fixes = [fg.decode("/map/traffic", m.data) for m in log.timeline if m.topic == "/map/traffic"]
    assert [f.frame_id for f in fixes] == ["TFC1", "TFC2"]
    for fix, a in zip(fixes, aircraft, strict=True):
        x, y, _ = airfield.geodetic_to_runway(fix.latitude, fix.longitude, fix.altitude)
        assert (float(x), float(y), fix.altitude) == pytest.approx((a.x_m, a.y_m, a.alt_m_msl), abs=1e-3)
        assert fix.timestamp.seconds == 10
    # course 0 in the runway frame is the runway's bearing; east-north velocity along it, climbing
    bearing = math.radians(airfield.RUNWAY_BEARING_DEG)
    assert fixes[0].heading == pytest.approx(bearing)
    assert (fixes[0].velocity.x, fixes[0].velocity.y, fixes[0].velocity.z) == pytest.approx(
        (40.0 * math.sin(bearing), 40.0 * math.cos(bearing), 1.5))
    (scene,) = [fg.decode("/scene/traffic", m.data) for m in log.timeline if m.topic == "/scene/traffic"]
    assert [e.id for e in scene.entities] == ["traffic/TFC1", "traffic/TFC2"]
    cube = scene.entities[1].cubes[0].pose.position
    assert (cube.x, cube.y, cube.z) == (2500.0, 0.0, 500.0)
    assert scene.entities[0].lifetime.seconds + scene.entities[0].lifetime.nanos * 1e-9 == fg.TRAFFIC_LIFETIME_S
    assert scene.entities[1].frame_id == t.RUNWAY_FRAME and scene.entities[1].texts[0].text == "TFC2"


def test_static_views_of_a_flight_without_messages_land_at_zero() -> None:
    buf = io.BytesIO()
    with Recorder(buf) as rec:
        rec.enable_foxglove([Region("box", (0.0, 0.0, 400.0), (100.0, 100.0, 500.0))])
    log = read_flight(io.BytesIO(buf.getvalue()))
    assert [(m.topic, m.log_time_ns) for m in log.timeline] == [("/tf", 0), ("/scene/regions", 0)]
    assert fg.region_boxes(fg.decode("/scene/regions", log.timeline[1].data)) == {
        "box": ((0.0, 0.0, 400.0), (100.0, 100.0, 500.0), False)}


def test_views_are_off_unless_enabled() -> None:
    buf = io.BytesIO()
    with Recorder(buf) as rec:
        rec.state(state_at(1.0, 0.0, 0.0, 500.0))
        assert not rec.foxglove
    log = read_flight(io.BytesIO(buf.getvalue()))
    assert set(log.counts) == {tp.name for tp in t.TOPICS}
