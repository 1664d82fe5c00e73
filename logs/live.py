"""The live Foxglove view of a flight: what the recorder writes, served as it is written over the Foxglove
WebSocket protocol (Foxglove's own SDK, ``foxglove-sdk``).

``LiveView.start(host, port)`` serves on HOST:PORT (port 0 picks a free one, see ``port``); a ``Recorder`` made
with ``mirror=view`` advertises each of its channels here as it registers them (same topic, message encoding and
schema) and publishes every message it records with the same bytes and log time, so the Foxglove app shows the
same map, 3-D scene, log and JSON plots live as it would from the MCAP file afterwards. The view has its own SDK
context: nothing else logged through the SDK reaches it.
"""

from __future__ import annotations

import logging
from typing import Any, Final

from core.errors import ConfigError

log = logging.getLogger(__name__)

DEFAULT_HOST: Final = "127.0.0.1"
DEFAULT_PORT: Final = 8765
#: Topics written once at the start of a flight (the runway transform, the rule regions): their last message is
#: sent again to every client that subscribes later, as the MCAP file has it from the start.
LATCHED: Final = frozenset({"/tf", "/scene/regions"})
#: Messages queued per client before the oldest are dropped (the SDK disconnects a client whose control queue of
#: this size fills): about 10 s of a flight at speed-up 10.
BACKLOG: Final = 10_000


def parse_address(text: str) -> tuple[str, int]:
    """HOST:PORT (or :PORT, or PORT alone) of a live view; the host defaults to 127.0.0.1."""
    host, sep, port_text = str(text).rpartition(":")
    if not sep:
        host, port_text = "", str(text)
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise ConfigError(f"--foxglove takes HOST:PORT with a port 0-65535 (0: any free one), got {text!r}")
    return host or DEFAULT_HOST, port


class LiveView:
    """A Foxglove WebSocket server that mirrors a recorder (see the module docstring)."""

    def __init__(self, context: Any, host: str) -> None:
        self.host = host
        self._server: Any = None
        self._context = context
        self._channels: dict[str, Any] = {}
        self._latched: dict[str, tuple[bytes, int]] = {}
        self._failed = False

    def _subscribed(self, topic: str) -> None:
        """A client subscribed to ``topic``: a latched topic's last message goes out again at once."""
        kept = self._latched.get(topic)
        if kept is not None:
            self.publish(topic, *kept)

    @classmethod
    def start(cls, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, name: str = "follow-the-rules") -> LiveView:
        """Serve on ``host``:``port``; ConfigError when the SDK is missing or the address cannot be bound."""
        try:
            import foxglove
        except ImportError as exc:
            raise ConfigError(f"the live Foxglove view needs the foxglove-sdk package ({exc})") from None
        from foxglove.websocket import ServerListener

        view = cls(foxglove.Context(), host)

        class _Listener(ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:
                view._subscribed(str(channel.topic))

        try:
            view._server = foxglove.start_server(name=name, host=host, port=port, context=view._context,
                                                 server_listener=_Listener(), message_backlog_size=BACKLOG)
        except Exception as exc:  # the SDK raises its own error types for a busy port or a bad host
            raise ConfigError(f"cannot serve the live Foxglove view on {host}:{port} ({exc})") from None
        return view

    @property
    def port(self) -> int:
        return int(self._server.port)

    @property
    def url(self) -> str:
        """The address to open in Foxglove (Open connection, Foxglove WebSocket)."""
        return f"ws://{self.host}:{self.port}"

    def add_channel(self, topic: str, message_encoding: str, schema_name: str, schema_encoding: str,
                    schema_data: bytes) -> None:
        """Advertise ``topic`` with its encoding and schema (a second call for a topic is ignored)."""
        if topic in self._channels:
            return
        import foxglove

        schema = foxglove.Schema(name=schema_name, encoding=schema_encoding, data=bytes(schema_data))
        try:
            self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding=message_encoding,
                                                     context=self._context)
        except Exception as exc:  # the flight and its log come first
            log.warning("live Foxglove view: cannot advertise %s (%s)", topic, exc)

    def publish(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Send one message of ``topic`` to the subscribed clients; a failure is logged once, never raised (the
        flight and its log come first)."""
        if topic in LATCHED:
            self._latched[topic] = (bytes(data), int(log_time_ns))
        channel = self._channels.get(topic)
        if channel is None:
            return
        try:
            channel.log(bytes(data), log_time=int(log_time_ns))
        except Exception as exc:
            if not self._failed:
                log.warning("live Foxglove view: cannot publish on %s (%s); the flight goes on", topic, exc)
                self._failed = True

    def close(self) -> None:
        """Unadvertise the channels and stop the server (idempotent)."""
        for channel in self._channels.values():
            try:
                channel.close()
            except Exception:
                pass
        self._channels.clear()
        if self._server is not None:
            self._server.stop()
            self._server = None

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
