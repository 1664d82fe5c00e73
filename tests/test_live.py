"""The live Foxglove view (logs/live.py, ``fly --foxglove``): the recorder's mirror leaves the file as it is, and a
WebSocket client sees the recorder's channels and decodes LocationFix and SceneUpdate messages during a flight."""

from __future__ import annotations

import importlib.util
import io
import json
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from core.errors import ConfigError
from logs import topics as t
from logs.live import parse_address
from logs.recorder import Recorder

REPO = Path(__file__).resolve().parent.parent
needs_live = pytest.mark.skipif(importlib.util.find_spec("foxglove") is None
                                or importlib.util.find_spec("websockets") is None,
                                reason="foxglove-sdk or websockets is not installed")


class _Mirror:
    def __init__(self) -> None:
        self.channels: dict[str, tuple[str, str, str, bytes]] = {}
        self.messages: list[tuple[str, bytes, int]] = []

    def add_channel(self, topic: str, message_encoding: str, schema_name: str, schema_encoding: str,
                    schema_data: bytes) -> None:
        self.channels[topic] = (message_encoding, schema_name, schema_encoding, schema_data)

    def publish(self, topic: str, data: bytes, log_time_ns: int) -> None:
        self.messages.append((topic, bytes(data), log_time_ns))


def _record(mirror: _Mirror | None) -> bytes:
    out = io.BytesIO()
    with Recorder(out, wall_clock_ns=lambda: 7, mirror=mirror) as rec:
        rec.enable_foxglove({})
        for k in range(5):
            rec.event({"sim_time_s": float(k), "kind": "start", "message": f"event {k}", "detail": {}})
    return out.getvalue()


def test_the_mirror_sees_every_channel_and_message_and_the_file_is_unchanged() -> None:
    mirror = _Mirror()
    assert _record(mirror) == _record(None)
    assert set(mirror.channels) == {topic.name for topic in (*t.TOPICS, *t.FOXGLOVE_TOPICS)}
    assert mirror.channels[t.FLIGHT_EVENT.name][:3] == ("json", t.FLIGHT_EVENT.schema_name, "jsonschema")
    events = [m for m in mirror.messages if m[0] == t.FLIGHT_EVENT.name]
    assert [json.loads(data)["message"] for _, data, _ in events] == [f"event {k}" for k in range(5)]
    assert [log_time for *_, log_time in events] == [k * 1_000_000_000 for k in range(5)]
    assert {m[0] for m in mirror.messages} >= {t.FLIGHT_LOG.name, t.FOXGLOVE_TRANSFORM.name, t.SCENE_REGIONS.name}


def test_live_addresses() -> None:
    assert parse_address("127.0.0.1:0") == ("127.0.0.1", 0)
    assert parse_address(":9000") == ("127.0.0.1", 9000)
    assert parse_address("8765") == ("127.0.0.1", 8765)
    for bad in ("host:", "host:99999", "host:port", ""):
        with pytest.raises(ConfigError, match="HOST:PORT"):
            parse_address(bad)


@pytest.mark.slow
@needs_live
def test_a_websocket_client_watches_a_flight_live(tmp_path: Path) -> None:
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from websockets.sync.client import connect

    # Long enough (40 decisions) that a slow machine's client subscribes while it flies; stopped once seen.
    fly = subprocess.Popen([sys.executable, "-m", "app", "fly", "--sim", "kinematic", "--speedup", "10",
                            "--policy", "heuristic", "--simulations", "30", "--max-steps", "40",
                            "--foxglove", "127.0.0.1:0", "--log", str(tmp_path / "f.mcap")],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
                           # a child inherits an ignored SIGINT (an earlier test of the suite can leave it so)
                           preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    lines: queue.Queue[str] = queue.Queue()
    assert fly.stdout is not None
    threading.Thread(target=lambda: [lines.put(x) for x in fly.stdout], daemon=True).start()  # type: ignore[union-attr]
    try:
        deadline = time.monotonic() + 60.0
        url = ""
        while not url:
            line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
            if line.startswith("Foxglove live view at "):
                url = line.split()[4]
        channels: dict[int, dict[str, Any]] = {}
        # SceneUpdates come on /scene/tree (each decision) and /scene/regions (latched: sent again on subscribing).
        topics = ("/map/position", "/scene/tree", "/scene/regions")
        got: dict[str, list[bytes]] = {t: [] for t in topics}
        with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=10.0) as ws:  # type: ignore[list-item]
            subscribed = False
            while not (got["/map/position"] and (got["/scene/tree"] or got["/scene/regions"])):
                assert time.monotonic() < deadline, (sorted(c["topic"] for c in channels.values()),
                                                     {t: len(v) for t, v in got.items()})
                frame = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        channels.update({c["id"]: c for c in msg["channels"]})
                    wanted = {c["topic"]: i for i, c in channels.items()}
                    if not subscribed and set(topics) <= set(wanted):
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": k, "channelId": wanted[t]} for k, t in enumerate(topics)]}))
                        subscribed = True
                elif frame[0] == 0x01:  # message data: opcode, subscription id, receive time, payload
                    (sub_id,) = struct.unpack_from("<I", frame, 1)
                    got[topics[sub_id]].append(frame[13:])
        by_topic = {c["topic"]: c for c in channels.values()}
        assert by_topic["/map/position"]["schemaName"] == "foxglove.LocationFix"
        assert by_topic["/map/position"]["encoding"] == "protobuf"
        assert {by_topic[t]["schemaName"] for t in ("/scene/tree", "/scene/regions")} == {"foxglove.SceneUpdate"}
        assert by_topic["/vehicle/state"]["encoding"] == "json"  # the JSON topics are advertised too
        assert {"/planner/decision", "/rules/robustness", "/tf"} <= set(by_topic)
        fix = LocationFix.FromString(got["/map/position"][0])
        assert abs(fix.latitude - 40.77) < 0.1 and abs(fix.longitude + 79.96) < 0.1
        for data in got["/scene/tree"][:1]:
            scene = SceneUpdate.FromString(data)
            assert scene.entities and scene.entities[0].lines  # the tree as lines
        for data in got["/scene/regions"][:1]:
            scene = SceneUpdate.FromString(data)
            assert scene.entities and any(e.cubes for e in scene.entities)  # the rule regions as boxes
        # Ctrl-C once the flight loop runs (its first decision printed): the flight ends cleanly and its log is
        # closed. (A Ctrl-C before the loop, while fly still sets up, is another path, not what this test checks.)
        while True:
            line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
            if line.lstrip().startswith("step"):
                break
        fly.send_signal(signal.SIGINT)
        fly.wait(timeout=60.0)
    finally:
        if fly.poll() is None:
            fly.kill()
            fly.wait(timeout=10.0)
    assert fly.returncode == 130
    from logs.reader import read_flight

    assert not read_flight(tmp_path / "f.mcap").recovered


@needs_live
def test_a_client_that_subscribes_late_still_gets_the_latched_topics() -> None:
    from websockets.sync.client import connect

    from logs.live import LiveView

    with LiveView.start("127.0.0.1", 0) as view:
        view.add_channel("/tf", "json", "tf", "jsonschema", b"{}")
        view.add_channel("/vehicle/state", "json", "state", "jsonschema", b"{}")
        view.publish("/tf", b'{"frame": "map"}', 5)
        view.publish("/vehicle/state", b'{"t": 1}', 6)  # not latched: gone for a late client
        with connect(view.url, subprotocols=["foxglove.sdk.v1"], open_timeout=10.0) as ws:  # type: ignore[list-item]
            got: list[bytes] = []
            deadline = time.monotonic() + 10.0
            while not got:
                assert time.monotonic() < deadline, "the latched /tf never came"
                frame = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": k, "channelId": c["id"]} for k, c in enumerate(msg["channels"])]}))
                elif frame[0] == 0x01:
                    got.append(frame[13:])
            assert got == [b'{"frame": "map"}']
