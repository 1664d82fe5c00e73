"""MAVLink 2 message signing, as ArduPilot and MAVProxy do it.

The key is 32 bytes; ``key_from_passphrase`` makes it as MAVProxy's ``signing setup PASSPHRASE`` does (the SHA-256
of the passphrase), and ``read_key_file`` reads it from a file (32 raw bytes or 64 hexadecimal digits).

``Signing`` arms pymavlink codecs with the key: everything they pack is signed (link id, a 48-bit timestamp in
10-microsecond units since 2015-01-01 UTC that never goes backwards, and the first 6 bytes of
SHA-256(key + frame)), and what they parse must be signed with the same key. A received frame is accepted when

- its signature is the key's (checked before anything else, so a forged frame changes nothing), and
- its timestamp is newer than the last one accepted on its stream (link id, system, component), across every
  codec the ``Signing`` armed (a frame replayed on another connection is still a replay), or, for a stream not
  seen before, not more than a minute older than this side's clock (a frame recorded yesterday is refused).

pymavlink's own check records a stream's timestamp before it verifies the signature, so a forged frame with a
far-future timestamp would lock the real sender out; ``Signing`` replaces that check on the codecs it arms.

Unsigned (or badly signed, or replayed) frames are refused, except the message ids in ``allow_unsigned`` (for a
vehicle, ``READ_ONLY_MESSAGES`` when the user allows unsigned read-only access). Every refusal is counted by
reason and by message (``refused``, ``last_refused``), so the vehicle can say what it refused.
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
import types
from collections import Counter
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core.errors import ConfigError

KEY_BYTES: Final = 32
#: The signing epoch: timestamps count 10-microsecond units from here.
EPOCH_UNIX_S: Final = datetime(2015, 1, 1, tzinfo=UTC).timestamp()
#: How much older than this side's clock the first frame of a new stream may be (timestamp units: 1 minute).
NEW_STREAM_WINDOW: Final = 60 * 100_000
#: What a vehicle may answer unsigned when the user allows read-only access: heartbeats, the parameter table
#: and the mission download (never a command, a mode change, a stream rate, a parameter or mission write). An
#: unsigned heartbeat is read, but never keeps the ground-station failsafe away (``mav.endpoint``).
READ_ONLY_MESSAGES: Final = frozenset({
    mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ, mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
    mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
    mavlink.MAVLINK_MSG_ID_MISSION_REQUEST, mavlink.MAVLINK_MSG_ID_MISSION_ACK,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink.MAVLINK_MSG_ID_TIMESYNC,
})
#: Reasons a frame is refused.
UNSIGNED: Final = "unsigned"
BAD_SIGNATURE: Final = "bad signature"
REPLAYED: Final = "replayed"


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key of a passphrase, as MAVProxy's ``signing setup`` makes it (SHA-256 of its UTF-8)."""
    if not passphrase:
        raise ConfigError("the signing passphrase is empty")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def read_key_file(path: str | os.PathLike[str]) -> bytes:
    """The key in ``path``: 32 raw bytes, or 64 hexadecimal digits (surrounding whitespace ignored)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the signing key ({exc.strerror or exc})") from None
    if len(data) == KEY_BYTES:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ConfigError(f"{path}: a signing key file holds 32 raw bytes or 64 hexadecimal digits, "
                      f"this one has {len(data)} bytes")


def write_key_file(path: str | os.PathLike[str], key: bytes) -> None:
    """Write ``key`` as 64 hexadecimal digits to ``path``, a file only its owner can read."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)  # an existing file keeps its mode through O_CREAT: narrow it
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(key.hex() + "\n")


def signing_from(key_file: str | os.PathLike[str] | None = None, passphrase: str | None = None, *,
                 allow_unsigned: Iterable[int] = (), link_id: int = 0) -> Signing | None:
    """The ``Signing`` of a command line's ``--signing-key FILE`` or ``--signing-passphrase TEXT`` (None when
    neither is given; ConfigError for both, or a bad key)."""
    if key_file is not None and passphrase is not None:
        raise ConfigError("give --signing-key or --signing-passphrase, not both")
    if key_file is None and passphrase is None:
        return None
    key = read_key_file(key_file) if key_file is not None else key_from_passphrase(str(passphrase))
    return Signing(key, link_id=link_id, allow_unsigned=allow_unsigned)


def add_signing_arguments(parser: Any) -> None:
    """``--signing-key FILE | --signing-passphrase TEXT`` on an argparse parser (read back with ``signing_from``)."""
    key = parser.add_mutually_exclusive_group()
    key.add_argument("--signing-key", metavar="FILE",
                     help="MAVLink 2 signing with the key in FILE (32 bytes, or 64 hex digits): sign everything sent, "
                          "refuse unsigned input")
    key.add_argument("--signing-passphrase", metavar="TEXT",
                     help="the same with the key made from TEXT as MAVProxy's `signing setup TEXT` makes it")


def timestamp_now(unix_s: float | None = None) -> int:
    """The signing timestamp of ``unix_s`` (default now): 10-microsecond units since 2015-01-01 UTC."""
    return int(((time.time() if unix_s is None else unix_s) - EPOCH_UNIX_S) * 100_000)


class Signing:
    """One side's signing: the key, its link id (0-255), the message ids it takes unsigned, the replay state
    shared by every codec it arms, and the count of what it refused (see the module docstring)."""

    def __init__(self, key: bytes, link_id: int = 0, allow_unsigned: Iterable[int] = (),
                 clock: Callable[[], float] = time.time) -> None:
        if len(key) != KEY_BYTES:
            raise ConfigError(f"a signing key has {KEY_BYTES} bytes, got {len(key)}")
        if not 0 <= link_id <= 255:
            raise ConfigError(f"the signing link id must be 0..255, got {link_id}")
        self.key = bytes(key)
        self.link_id = int(link_id)
        self.allow_unsigned = frozenset(allow_unsigned)
        self._clock = clock
        self._lock = threading.Lock()
        self._streams: dict[tuple[int, int, int], int] = {}
        self._newest = 0
        #: Frames refused, by reason (UNSIGNED, BAD_SIGNATURE, REPLAYED).
        self.refused: Counter[str] = Counter()
        #: The last refused frame: (message name, reason, (system, component) or None when unsigned), or None.
        self.last_refused: tuple[str, str, tuple[int, int] | None] | None = None

    def for_link(self, link_id: int) -> Signing:
        """A ``Signing`` with the same key and allowances for another link id (its own replay state and counts):
        frames one side packs for two streams must not share a timestamp sequence."""
        return Signing(self.key, link_id=link_id, allow_unsigned=self.allow_unsigned, clock=self._clock)

    @property
    def refused_total(self) -> int:
        with self._lock:
            return sum(self.refused.values())

    def refused_counts(self) -> dict[str, int]:
        """The frames refused so far, by reason (a copy)."""
        with self._lock:
            return dict(self.refused)

    def now(self) -> int:
        """This side's timestamp: its clock, or the newest timestamp accepted if that is ahead (as ArduPilot and
        pymavlink send, so that a peer whose clock runs ahead still takes our frames as a fresh stream)."""
        with self._lock:
            return max(timestamp_now(self._clock()), self._newest)

    def arm(self, mav: Any) -> Any:
        """Make the pymavlink codec ``mav`` sign what it packs and check what it parses; returns it."""
        s = mav.signing
        s.secret_key = self.key
        s.link_id = self.link_id
        s.sign_outgoing = True
        s.timestamp = max(int(s.timestamp), self.now())
        s.allow_unsigned_callback = self._allow_unsigned
        mav.check_signature = types.MethodType(self._check_signature, mav)
        return mav

    @staticmethod
    def armed(mav: Any) -> bool:
        return mav.signing.secret_key is not None

    def refresh(self, mav: Any) -> None:
        """Keep ``mav``'s outgoing timestamp at least this side's clock (call before packing)."""
        mav.signing.timestamp = max(int(mav.signing.timestamp), self.now())

    # -- pymavlink's hooks: ``decode`` calls the check for a signed frame, and asks the callback whether to take a
    # frame anyway when it is unsigned or its check failed.

    def _check_signature(self, mav: Any, msgbuf: bytearray, system: int, component: int) -> bool:
        h = hashlib.sha256()
        h.update(self.key)
        h.update(bytes(msgbuf[:-6]))
        if h.digest()[:6] != bytes(msgbuf[-6:]):
            self._refuse(mav, BAD_SIGNATURE, system, component)
            return False
        link_id = msgbuf[-13]
        timestamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        stream = (int(link_id), int(system), int(component))
        with self._lock:
            last = self._streams.get(stream)
            clock = max(timestamp_now(self._clock()), self._newest)
            fresh = timestamp > last if last is not None else timestamp + NEW_STREAM_WINDOW >= clock
            if fresh:
                self._streams[stream] = timestamp
                self._newest = max(self._newest, timestamp)
        if not fresh:
            self._refuse(mav, REPLAYED, system, component)
            return False
        mav.signing.timestamp = max(int(mav.signing.timestamp), timestamp)
        return True

    def _allow_unsigned(self, mav: Any, msg_id: int) -> bool:
        failed = getattr(mav, "_signing_refusal", None)  # set by the check when a signed frame failed it
        mav._signing_refusal = None
        if msg_id in self.allow_unsigned:
            return True
        reason, source = failed if failed is not None else (UNSIGNED, None)
        with self._lock:
            self.refused[reason] += 1
            self.last_refused = (_name(msg_id), reason, source)
        return False

    @staticmethod
    def _refuse(mav: Any, reason: str, system: int, component: int) -> None:
        mav._signing_refusal = (reason, (int(system), int(component)))


def _name(msg_id: int) -> str:
    cls = mavlink.mavlink_map.get(msg_id)
    return str(cls.msgname) if cls is not None else f"message {msg_id}"
