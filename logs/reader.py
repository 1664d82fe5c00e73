"""Read a recorded flight back: every message decoded, the metadata, and whether the file had to be recovered.

A finished file (summary and footer present) is read through its indexes (mcap's SeekingReader). A file
without them, because the recorder was killed, is read front to back with mcap's StreamReader: every complete
record before the cut is kept, the partial record at the end is dropped, and the log says ``recovered``.
"""

from __future__ import annotations

import io
import json
import logging
import os
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import IO, Any, Final

import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from core.errors import DataError
from logs.topics import CONFIG_METADATA, TOPICS_BY_NAME, decode

log = logging.getLogger(__name__)

MAGIC: Final = b"\x89MCAP0\r\n"
_RECORD_HEADER: Final = struct.Struct("<BQ")  # opcode, content length
_FOOTER_OPCODE: Final = 0x02
_FOOTER_LENGTH: Final = 20
_FOOTER_SIZE: Final = _RECORD_HEADER.size + _FOOTER_LENGTH
#: What a damaged record can raise inside mcap (bad framing, CRC mismatch, undecompressible chunk).
_DAMAGE: Final = (McapError, ValueError, struct.error, EOFError, RuntimeError, zstandard.ZstdError)


@dataclass(frozen=True)
class LoggedMessage:
    """One recorded message. ``data``: the decoded JSON for JSON channels (on the topics of ``logs.topics``, the
    strings "inf" / "-inf" read back as floats where the schema allows them), the raw bytes otherwise."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: Any

    @property
    def sim_time_s(self) -> float:
        """Log time as simulation seconds."""
        return self.log_time_ns / 1e9


@dataclass(frozen=True)
class FlightLog:
    """A read flight.

    timeline: every message read, in log-time order (ties in file order); messages: the same by topic, with
    every channel of the file present (possibly empty); metadata: record name -> string map (records of one
    name merged in file order); recovered: True when the file had no usable summary and was read by
    streaming; recovery_note: one sentence on what recovery found (None when not recovered).
    """

    source: str
    timeline: tuple[LoggedMessage, ...]
    messages: Mapping[str, tuple[LoggedMessage, ...]]
    metadata: Mapping[str, Mapping[str, str]]
    recovered: bool
    recovery_note: str | None = None

    @property
    def counts(self) -> dict[str, int]:
        """Topic -> number of messages read."""
        return {topic: len(msgs) for topic, msgs in self.messages.items()}

    @property
    def config(self) -> Mapping[str, str]:
        """The flattened configuration (metadata "config"; see ``logs.topics.flatten_metadata``), {} if none."""
        return self.metadata.get(CONFIG_METADATA, {})

    def select(self, topics: str | Iterable[str] | None = None, start_s: float | None = None,
               end_s: float | None = None) -> list[LoggedMessage]:
        """Messages on ``topics`` (None: all) with ``start_s <= sim time < end_s`` (either bound optional)."""
        wanted = _topic_set(topics)
        lo, hi = _bounds_ns(start_s, end_s)
        source = self.timeline if wanted is None else (m for m in self.timeline if m.topic in wanted)
        return [m for m in source if (lo is None or m.log_time_ns >= lo) and (hi is None or m.log_time_ns < hi)]

    def payloads(self, topic: str, start_s: float | None = None, end_s: float | None = None) -> list[Any]:
        """The decoded messages of one topic, optionally within [start_s, end_s)."""
        return [m.data for m in self.select(topic, start_s, end_s)]


def _topic_set(topics: str | Iterable[str] | None) -> frozenset[str] | None:
    if topics is None:
        return None
    return frozenset([topics]) if isinstance(topics, str) else frozenset(topics)


def _bounds_ns(start_s: float | None, end_s: float | None) -> tuple[int | None, int | None]:
    lo = None if start_s is None else round(start_s * 1e9)
    hi = None if end_s is None else round(end_s * 1e9)
    if lo is not None and hi is not None and hi < lo:
        raise ValueError(f"end time {end_s} s is before start time {start_s} s")
    return lo, hi


def read_flight(source: str | os.PathLike[str] | IO[bytes], *, topics: str | Iterable[str] | None = None,
                start_s: float | None = None, end_s: float | None = None) -> FlightLog:
    """Read the flight recorded at ``source`` (a path, or a seekable binary stream), keeping the messages on
    ``topics`` (None: all) with ``start_s <= sim time < end_s``. DataError when it cannot be read or is not
    MCAP."""
    wanted = _topic_set(topics)
    bounds = _bounds_ns(start_s, end_s)
    if isinstance(source, (str, os.PathLike)):
        name = os.fspath(source)
        try:
            with open(source, "rb") as f:
                return _read(f, name, wanted, bounds)
        except OSError as e:
            raise DataError(f"cannot read {name}: {e.strerror or e}") from e
    return _read(source, str(getattr(source, "name", "the stream")), wanted, bounds)


_Raw = tuple[Channel, Message]


def _read(f: IO[bytes], name: str, wanted: frozenset[str] | None,
          bounds: tuple[int | None, int | None]) -> FlightLog:
    size = f.seek(0, io.SEEK_END)
    f.seek(0)
    if f.read(len(MAGIC)) != MAGIC:
        raise DataError(f"{name} is not an MCAP file (it does not start with the MCAP magic bytes)")
    indexed = None
    note: str
    if _has_footer(f, size):
        try:
            indexed = _read_indexed(f, wanted, bounds)
            note = "the file has a footer but no summary; read by streaming"
        except _DAMAGE as e:
            note = f"the file's summary or indexes are damaged ({e}); read by streaming"
    else:
        note = "the file has no summary (the recorder did not finish); read by streaming"
    if indexed is not None:
        channels, raw, metadata = indexed
        recovered = False
        recovery_note = None
    else:
        channels, raw, metadata, problem = _read_streaming(f, wanted, bounds)
        recovered = True
        recovery_note = note if problem is None else f"{note}; {problem}"
        log.warning("%s: %s", name, recovery_note)
    timeline = tuple(_decode(name, channel, msg) for channel, msg in raw)
    by_topic: dict[str, list[LoggedMessage]] = {c.topic: [] for c in channels if wanted is None or c.topic in wanted}
    for m in timeline:
        by_topic.setdefault(m.topic, []).append(m)
    return FlightLog(source=name, timeline=timeline, messages={k: tuple(v) for k, v in by_topic.items()},
                     metadata=metadata, recovered=recovered, recovery_note=recovery_note)


def _has_footer(f: IO[bytes], size: int) -> bool:
    """True when the file ends in a footer record and the closing magic."""
    if size < 2 * len(MAGIC) + _FOOTER_SIZE:
        return False
    f.seek(size - len(MAGIC) - _FOOTER_SIZE)
    tail = f.read(_FOOTER_SIZE + len(MAGIC))
    opcode, length = _RECORD_HEADER.unpack_from(tail)
    return opcode == _FOOTER_OPCODE and length == _FOOTER_LENGTH and tail.endswith(MAGIC)


def _read_indexed(f: IO[bytes], wanted: frozenset[str] | None, bounds: tuple[int | None, int | None]
                  ) -> tuple[list[Channel], list[_Raw], dict[str, dict[str, str]]] | None:
    """Read through the summary; None when the file has none."""
    f.seek(0)
    reader = SeekingReader(f, validate_crcs=True)
    summary = reader.get_summary()
    if summary is None:
        return None
    lo, hi = bounds
    raw = [(channel, msg) for _, channel, msg in reader.iter_messages(
        topics=None if wanted is None else sorted(wanted), log_time_order=True, starting_at=lo, ending_before=hi)]
    metadata: dict[str, dict[str, str]] = {}
    for record in reader.iter_metadata():
        metadata.setdefault(record.name, {}).update(record.metadata)
    return list(summary.channels.values()), raw, metadata


def _read_streaming(f: IO[bytes], wanted: frozenset[str] | None, bounds: tuple[int | None, int | None]
                    ) -> tuple[list[Channel], list[_Raw], dict[str, dict[str, str]], str | None]:
    """Read every complete record front to back. Returns channels, messages (log-time order), metadata and a
    sentence on a damaged record that stopped reading early (None when reading reached the end of the data)."""
    f.seek(0)
    channels: dict[int, Channel] = {}
    raw: list[_Raw] = []
    metadata: dict[str, dict[str, str]] = {}
    problem = None
    lo, hi = bounds
    try:
        # StreamReader reads a record's full length before yielding it, so a cut never yields a half-read one.
        for record in StreamReader(f, validate_crcs=True).records:
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    log.warning("message on unknown channel %d skipped", record.channel_id)
                    continue
                if wanted is not None and channel.topic not in wanted:
                    continue
                if (lo is not None and record.log_time < lo) or (hi is not None and record.log_time >= hi):
                    continue
                raw.append((channel, record))
            elif isinstance(record, Metadata):
                metadata.setdefault(record.name, {}).update(record.metadata)
    except EndOfFile:
        pass
    except _DAMAGE as e:
        problem = f"reading stopped at a damaged record ({e})"
    raw.sort(key=lambda cm: cm[1].log_time)
    return list(channels.values()), raw, metadata, problem


def _decode(name: str, channel: Channel, msg: Message) -> LoggedMessage:
    data: Any = msg.data
    if channel.message_encoding == "json":
        try:
            data = json.loads(msg.data)
        except ValueError as e:
            raise DataError(f"{name}: message {msg.sequence} on {channel.topic} at {msg.log_time / 1e9:.3f} s "
                            f"is not valid JSON ({e})") from e
        known = TOPICS_BY_NAME.get(channel.topic)
        if known is not None:  # infinities were written as "inf" / "-inf": floats again where the schema says
            data = decode(data, known.schema)
    return LoggedMessage(channel.topic, msg.log_time, msg.publish_time, msg.sequence, data)
