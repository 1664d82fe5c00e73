"""Generic MAVLink pieces: the codec, frames, names of commands and results, and small message builders.

The dialect is ardupilotmega (a superset of common), MAVLink 2. ``codec(system, component)`` makes the
pymavlink ``MAVLink`` object every endpoint packs and parses with (robust parsing: garbage is skipped, never
raised). Frame helpers work on bytes without decoding: the sequence number of a frame and re-numbering a frame
with its CRC recomputed (used by the ground-station bridge, see ``mav.station``).
"""

from __future__ import annotations

import math
import struct
from typing import Any, Final, TypeAlias

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from pymavlink.generator.mavcrc import x25crc

#: A decoded pymavlink message (only forwarding hooks and tests see these).
MAVMessage: TypeAlias = Any

#: Field sizes of STATUSTEXT.text and NAMED_VALUE_FLOAT.name.
STATUSTEXT_CHARS: Final = 50
VALUE_NAME_CHARS: Final = 10
#: STATUSTEXT severities by name (MAV_SEVERITY without its prefix).
SEVERITY: Final = {name: int(getattr(mavlink, f"MAV_SEVERITY_{name}")) for name in
                   ("EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG")}
#: Result of a command whose ack did not arrive within the timeout (not a MAV_RESULT name).
TIMEOUT_RESULT: Final = "TIMEOUT"
ACCEPTED_RESULT: Final = "ACCEPTED"

_V2_HEADER: Final = mavlink.HEADER_LEN_V2  # magic and 9 header bytes
_V1_HEADER: Final = mavlink.HEADER_LEN_V1


def codec(system: int, component: int) -> Any:
    """A pymavlink codec that packs as (``system``, ``component``) and parses robustly (bad bytes are skipped)."""
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.robust_parsing = True
    return mav


def pack(encoder: Any, msg: MAVMessage) -> bytes:
    """Pack ``msg`` with ``encoder``'s ids and next sequence number (then advance the sequence)."""
    data = bytes(msg.pack(encoder))
    encoder.seq = (encoder.seq + 1) % 256
    return data


def finite(*values: Any) -> bool:
    """Whether every value is a finite real number (received fields can be NaN or inf)."""
    return all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in values)


def clamp_int(value: float, low: int, high: int) -> int:
    """Round to the nearest integer and clamp into [low, high]; NaN gives ``low``, +-inf the nearer end."""
    if math.isnan(value):
        return low
    if math.isinf(value):
        return high if value > 0 else low
    return min(max(int(round(value)), low), high)


def _enum_name(enum: str, value: int, prefix: str) -> str:
    entry = mavlink.enums.get(enum, {}).get(int(value))
    name = entry.name if entry is not None else f"{prefix}{int(value)}"
    return str(name).removeprefix(prefix) if prefix == "MAV_RESULT_" else str(name)


def command_name(command: int) -> str:
    """MAV_CMD name of a command number, e.g. 43000 -> "MAV_CMD_GUIDED_CHANGE_SPEED"."""
    return _enum_name("MAV_CMD", command, "MAV_CMD_")


def result_name(result: int) -> str:
    """MAV_RESULT name without its prefix, e.g. 0 -> "ACCEPTED", 4 -> "FAILED"."""
    return _enum_name("MAV_RESULT", result, "MAV_RESULT_")


# --- frames --------------------------------------------------------------------------------------------------


def frame_seq(frame: bytes) -> int | None:
    """The sequence number of a MAVLink 1 or 2 frame (None if ``frame`` is not one)."""
    if len(frame) >= _V2_HEADER and frame[0] == mavlink.PROTOCOL_MARKER_V2:
        return frame[4]
    if len(frame) >= _V1_HEADER and frame[0] == mavlink.PROTOCOL_MARKER_V1:
        return frame[2]
    return None


def resequence(frame: bytes, seq: int) -> bytes | None:
    """``frame`` (one whole MAVLink 1 or 2 frame) with sequence number ``seq`` (mod 256) and its CRC recomputed.

    None when that is not possible: a signed frame (the signature covers the sequence), a message id this
    dialect does not know (no CRC extra byte), or bytes that are not exactly one frame.
    """
    if len(frame) >= _V2_HEADER and frame[0] == mavlink.PROTOCOL_MARKER_V2:
        if frame[2] & mavlink.MAVLINK_IFLAG_SIGNED:
            return None
        header, seq_at = _V2_HEADER, 4
        msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    elif len(frame) >= _V1_HEADER and frame[0] == mavlink.PROTOCOL_MARKER_V1:
        header, seq_at = _V1_HEADER, 2
        msg_id = frame[5]
    else:
        return None
    end = header + frame[1]
    cls = mavlink.mavlink_map.get(msg_id)
    if cls is None or len(frame) != end + 2:
        return None
    out = bytearray(frame)
    out[seq_at] = int(seq) % 256
    crc = x25crc(bytes(out[1:end]))
    crc.accumulate(bytes([cls.crc_extra]))
    out[end:end + 2] = struct.pack("<H", crc.crc)
    return bytes(out)


# --- builders ------------------------------------------------------------------------------------------------


def statustext(text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> MAVMessage:
    """A STATUSTEXT of ``text`` (ASCII, cut to 50 characters, one chunk)."""
    data = text.encode("ascii", "replace")[:STATUSTEXT_CHARS]
    return mavlink.MAVLink_statustext_message(severity, data, 0, 0)


def named_value(name: str, value: float, time_boot_ms: int) -> MAVMessage:
    """A NAMED_VALUE_FLOAT (``name`` at most 10 characters; ``time_boot_ms`` the vehicle's clock, ms)."""
    if len(name) > VALUE_NAME_CHARS:
        raise ValueError(f"NAMED_VALUE_FLOAT names have at most {VALUE_NAME_CHARS} characters, got {name!r}")
    return mavlink.MAVLink_named_value_float_message(int(time_boot_ms) & 0xFFFFFFFF, name.encode("ascii"),
                                                     float(value))


def value_names(names: list[str] | tuple[str, ...], prefix: str, taken: set[str] | None = None) -> dict[str, str]:
    """A NAMED_VALUE_FLOAT name per entry of ``names``: ``prefix`` + the name (other characters than letters,
    digits and _ become _) cut to 10 characters; a name already taken (or in ``taken``) gets its last characters
    replaced by a counter."""
    out: dict[str, str] = {}
    used = set(taken or ())
    for entry in names:
        clean = "".join(c if c.isalnum() or c == "_" else "_" for c in str(entry))
        name = f"{prefix}{clean}"[:VALUE_NAME_CHARS]
        k = 0
        while name in used:
            k += 1
            name = f"{name[:VALUE_NAME_CHARS - len(str(k))]}{k}"
        used.add(name)
        out[entry] = name
    return out


def command_ack(command: int, result: int, target: tuple[int, int]) -> MAVMessage:
    """A COMMAND_ACK of ``command`` with ``result`` (a MAV_RESULT) to ``target`` (system, component)."""
    return mavlink.MAVLink_command_ack_message(int(command), int(result), 0, 0, int(target[0]), int(target[1]))


def source(msg: MAVMessage) -> tuple[int, int]:
    """(system, component) a received message came from."""
    return int(msg.get_srcSystem()), int(msg.get_srcComponent())
