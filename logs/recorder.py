"""Record a flight to MCAP: one file per flight, every topic of ``logs.topics``, crash-safe.

Lifecycle (mcap's): ``start`` writes the header and registers every schema and channel; the topic methods add
messages; ``close`` writes the summary (indexes, statistics) and the footer. ``with Recorder(path) as rec:``
does both. Log time = simulation time in nanoseconds (from the message's ``sim_time_s``), publish time = the
wall clock in nanoseconds.

Crash safety: messages collect in an in-memory chunk; ``flush`` writes the chunk and flushes the stream.
``decision``, ``event`` and ``metadata`` flush by themselves, so a killed process loses at most what was
recorded since the last decision. Record a decision's tree and robustness before its decision message and
one flush covers all three. ``logs.reader.read_flight`` recovers a file that never got its summary.

Foxglove views (``logs.topics.FOXGLOVE_TOPICS``, protobuf): ``enable_foxglove(regions, formulas)`` registers
their channels and draws the rule regions and the runway (``/scene/regions``) and the frame transform (``/tf``);
from then on ``state`` also writes a foxglove.LocationFix (``/map/position``), ``tree`` a foxglove.SceneUpdate
(``/scene/tree``) and ``event`` a foxglove.Log (``/flight/log``), each at the log time of its JSON message.
The regions and the transform are static: they take the log time of the first message recorded after the call
(the flight's start, whatever the vehicle's clock reads then), or of the last one before it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Iterable, Mapping
from datetime import datetime
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Protocol

import numpy as np
from mcap.writer import CompressionType, Writer

from core.errors import ConfigError
from logs import foxglove as fg
from logs import topics as t

#: Chunks are written when they pass this size even without a flush (bytes, uncompressed).
DEFAULT_CHUNK_SIZE = 1 << 20
PROFILE = ""
LIBRARY = "follow-the-rules/logs"


class _Scenario(Protocol):
    @property
    def start(self) -> str: ...

    @property
    def goal(self) -> str: ...


def default_log_path(runs_dir: str | os.PathLike[str], scenario: _Scenario, now: datetime) -> Path:
    """``runs_dir/<YYYYmmdd-HHMMSS>_<start>-<goal>.mcap``, e.g. ``runs/20250101-120000_W-R26.mcap``."""
    return Path(runs_dir) / f"{now:%Y%m%d-%H%M%S}_{scenario.start}-{scenario.goal}.mcap"


def _default(value: Any) -> Any:
    """json.dumps fallback for the types the fast path meets: numpy arrays and scalars, dataclasses, mappings."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return dict(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    raise TypeError(f"cannot record a value of type {type(value).__name__} as JSON: {value!r}")


def encode_json(message: Any) -> bytes:
    """``message`` (mapping or dataclass, possibly holding numpy values) as compact UTF-8 JSON, infinities as
    "inf" / "-inf" and NaN as null (``logs.topics.jsonable``)."""
    try:
        text = json.dumps(message, allow_nan=False, separators=(",", ":"), default=_default)
    except ValueError:  # a nan or inf somewhere: take the slow path that replaces them
        text = json.dumps(t.jsonable(message), allow_nan=False, separators=(",", ":"))
    return text.encode()


def _sim_time_of(message: Any) -> float:
    value = message.get("sim_time_s") if isinstance(message, Mapping) else getattr(message, "sim_time_s", None)
    if value is None:
        raise ValueError(f"a recorded message needs sim_time_s, got {type(message).__name__} without it")
    return float(value)


class Mirror(Protocol):
    """Whoever also gets every channel and message the recorder writes, as written (``logs.live.LiveView``)."""

    def add_channel(self, topic: str, message_encoding: str, schema_name: str, schema_encoding: str,
                    schema_data: bytes) -> None: ...

    def publish(self, topic: str, data: bytes, log_time_ns: int) -> None: ...


class Recorder:
    """Writes one flight to ``target``: a path (parent directories are created; the file is overwritten) or a
    binary stream (left open on close, e.g. ``io.BytesIO``).

    Messages are mappings or dataclasses with the fields of their topic's schema (``logs.topics``'s builders
    make them). ``wall_clock_ns`` gives publish times (tests inject a fixed clock). ``mirror`` (a live view)
    gets every channel as it is registered and every message as it is written; the file is the same with or
    without it.
    """

    def __init__(self, target: str | os.PathLike[str] | IO[bytes], *,
                 wall_clock_ns: Callable[[], int] = time.time_ns, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 mirror: Mirror | None = None) -> None:
        if isinstance(target, (str, os.PathLike)):
            self.path: Path | None = Path(target)
            self._stream: IO[bytes] | None = None
        else:
            self.path = None
            self._stream = target
        self._owns_stream = self.path is not None
        self._wall_clock_ns = wall_clock_ns
        self._chunk_size = chunk_size
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._closed = False
        self._foxglove = False
        #: Static Foxglove messages waiting for the flight's first log time: (topic, builder of log time s).
        self._pending: list[tuple[str, Callable[[float], Any]]] = []
        self._last_log_ns: int | None = None
        self._mirror = mirror

    # -- lifecycle ------------------------------------------------------------------------------------------
    def start(self) -> Recorder:
        """Open the output, write the header and register every topic. Returns self."""
        if self._writer is not None or self._closed:
            raise RuntimeError("a Recorder can be started only once")
        if self.path is not None:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._stream = open(self.path, "wb")  # closed by close()
            except OSError as exc:
                raise ConfigError(f"{self.path}: cannot write the flight log ({exc.strerror or exc})") from None
        assert self._stream is not None
        writer = Writer(self._stream, chunk_size=self._chunk_size, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library=LIBRARY)
        for topic in t.TOPICS:
            schema_id = writer.register_schema(topic.schema_name, topic.schema_encoding, topic.schema_data)
            self._channels[topic.name] = writer.register_channel(topic.name, topic.message_encoding, schema_id)
            self._sequence[topic.name] = 0
            self._advertise(topic)
        self._writer = writer
        return self

    def close(self) -> None:
        """Write the summary and footer; close the file if the recorder opened it. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._writer is not None:
                self._emit_pending(self._last_log_ns or 0)
                self._writer.finish()
                assert self._stream is not None
                self._stream.flush()
        finally:
            if self._owns_stream and self._stream is not None:
                self._stream.close()

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def counts(self) -> dict[str, int]:
        """Messages recorded so far, per topic (the Foxglove topics once enabled)."""
        return dict(self._sequence)

    @property
    def foxglove(self) -> bool:
        """True once ``enable_foxglove`` was called."""
        return self._foxglove

    def flush(self) -> None:
        """Write everything recorded so far to the output and flush it (no fsync)."""
        self._live().flush()

    def _live(self) -> Writer:
        if self._writer is None:
            raise RuntimeError("the Recorder is not started (use start() or a with block)")
        if self._closed:
            raise RuntimeError("the Recorder is closed")
        return self._writer

    # -- messages -------------------------------------------------------------------------------------------
    def write(self, topic: str, message: Any) -> None:
        """Record ``message`` (mapping or dataclass with ``sim_time_s``) on ``topic`` (a name in logs.topics)."""
        writer = self._live()
        channel = self._channels.get(topic) if topic in t.TOPICS_BY_NAME else None
        if channel is None:
            raise ValueError(f"unknown topic {topic!r}; topics: {', '.join(t.TOPICS_BY_NAME)}")
        log_time = t.sim_time_ns(_sim_time_of(message))
        self._emit_pending(log_time)
        self._add(writer, topic, channel, log_time, encode_json(message))

    def _add(self, writer: Writer, topic: str, channel: int, log_time: int, data: bytes) -> None:
        sequence = self._sequence[topic]
        writer.add_message(channel, log_time=log_time, data=data, publish_time=self._wall_clock_ns(),
                           sequence=sequence)
        self._sequence[topic] = sequence + 1
        self._last_log_ns = log_time
        if self._mirror is not None:
            self._mirror.publish(topic, data, log_time)

    def _advertise(self, topic: t.Topic | t.FoxgloveTopic) -> None:
        if self._mirror is not None:
            self._mirror.add_channel(topic.name, topic.message_encoding, topic.schema_name, topic.schema_encoding,
                                     topic.schema_data)

    def _write_proto(self, topic: str, message: Any, log_time: int) -> None:
        """Add a protobuf ``message`` on the Foxglove ``topic`` at ``log_time`` (ns)."""
        assert self._writer is not None
        self._add(self._writer, topic, self._channels[topic], log_time, message.SerializeToString())

    def _emit_pending(self, log_time: int) -> None:
        while self._pending:
            topic, build = self._pending.pop(0)
            self._write_proto(topic, build(log_time / 1e9), log_time)

    # -- Foxglove views -------------------------------------------------------------------------------------
    def enable_foxglove(self, regions: Mapping[str, fg.RegionLike] | Iterable[fg.RegionLike],
                        formulas: Iterable[str] = ()) -> None:
        """Turn on the Foxglove views (see the module doc) and draw ``regions`` (``RuleSet.regions``: boxes in
        the runway frame) with the runway; regions named in ``formulas`` (the flight's rules' texts) are
        coloured, the others faint. Once per recorder; RuntimeError on a second call."""
        writer = self._live()
        if self._foxglove:
            raise RuntimeError("the Foxglove views are already enabled")
        items = list(regions.values()) if isinstance(regions, Mapping) else list(regions)
        active = fg.regions_named_in([r.name for r in items], formulas)
        schemas: dict[str, int] = {}
        for topic in t.FOXGLOVE_TOPICS:
            if topic.schema_name not in schemas:
                schemas[topic.schema_name] = writer.register_schema(topic.schema_name, topic.schema_encoding,
                                                                    topic.schema_data)
            self._channels[topic.name] = writer.register_channel(topic.name, topic.message_encoding,
                                                                 schemas[topic.schema_name])
            self._sequence[topic.name] = 0
            self._advertise(topic)
        self._foxglove = True
        self._pending.append((t.FOXGLOVE_TRANSFORM.name, fg.map_transform))
        self._pending.append((t.SCENE_REGIONS.name, lambda s: fg.regions_update(items, active, s)))
        if self._last_log_ns is not None:
            self._emit_pending(self._last_log_ns)

    # -- the topics -----------------------------------------------------------------------------------------
    def state(self, message: Any) -> None:
        """/vehicle/state (``topics.state_message``); with the Foxglove views, /map/position too when the sample
        has a latitude and longitude."""
        self.write(t.VEHICLE_STATE.name, message)
        if self._foxglove:
            fix = fg.location_fix(message)
            if fix is not None:
                self._write_proto(t.MAP_POSITION.name, fix, self._last_log_ns or 0)

    def decision(self, message: Any) -> None:
        """/planner/decision (``topics.decision_message``), then flush."""
        self.write(t.PLANNER_DECISION.name, message)
        self.flush()

    def tree(self, message: Any) -> None:
        """/planner/tree (``topics.tree_message``); with the Foxglove views, /scene/tree too."""
        self.write(t.PLANNER_TREE.name, message)
        if self._foxglove:
            self._write_proto(t.SCENE_TREE.name, fg.tree_update(message), self._last_log_ns or 0)

    def robustness(self, message: Any) -> None:
        """/rules/robustness (``topics.robustness_message``)."""
        self.write(t.RULES_ROBUSTNESS.name, message)

    def command(self, message: Any) -> None:
        """/link/command (``topics.command_message``)."""
        self.write(t.LINK_COMMAND.name, message)

    def traffic(self, message: Any) -> None:
        """/traffic (``topics.traffic_message``); with the Foxglove views, /map/traffic (one LocationFix per
        aircraft) and /scene/traffic too."""
        self.write(t.TRAFFIC.name, message)
        if self._foxglove:
            log_time = self._last_log_ns or 0
            for fix in fg.traffic_fixes(message):
                self._write_proto(t.MAP_TRAFFIC.name, fix, log_time)
            self._write_proto(t.SCENE_TRAFFIC.name, fg.traffic_update(message), log_time)

    def event(self, message: Any) -> None:
        """/flight/event (``topics.event_message``); with the Foxglove views, /flight/log too; then flush."""
        self.write(t.FLIGHT_EVENT.name, message)
        if self._foxglove:
            self._write_proto(t.FLIGHT_LOG.name, fg.log_entry(message), self._last_log_ns or 0)
        self.flush()

    def metadata(self, name: str, values: Mapping[str, Any] | Any) -> None:
        """A metadata record ``name``: ``values`` (mapping or dataclass, nested allowed) flattened by
        ``topics.flatten_metadata``; then flush."""
        writer = self._live()
        writer.add_metadata(name, t.flatten_metadata(values))
        writer.flush()

    def config(self, values: Mapping[str, Any] | Any) -> None:
        """The flight's configuration as the "config" metadata record."""
        self.metadata(t.CONFIG_METADATA, values)
