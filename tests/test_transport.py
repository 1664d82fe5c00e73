"""Bytes in and out (mav/transport.py): URLs of both roles, the in-memory stand-ins, and the loopback sockets.

URL parsing was ``app.link.parse_link_url`` (client) and ``sim.vehicle.parse_listen_url`` (server) before both
became ``parse_url(url, listen=...)``; their tests moved here from tests/test_link.py and tests/test_vehicle.py.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core.errors import ConfigError, LinkError
from mav.link import Link
from mav.transport import (
    Listeners,
    MavUrl,
    MemoryPeer,
    MemoryTransport,
    Peer,
    UdpTransport,
    open_transport,
    parse_url,
)

#: Wall seconds any one wait on a condition may take.
WAIT_S = 5.0


def _wait_until(condition: Callable[[], bool], what: str, step: Callable[[], None] | None = None) -> None:
    """Call ``step`` (or sleep 10 ms) until ``condition`` holds; fail after WAIT_S wall seconds."""
    deadline = time.monotonic() + WAIT_S
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"not within {WAIT_S:g} s: {what}")
        if step is not None:
            step()
        else:
            time.sleep(0.01)  # paces the poll only


# --- URLs ----------------------------------------------------------------------------------------------------


def test_client_urls() -> None:
    """A link's URL (formerly ``app.link.parse_link_url``): tcp connects, udpin/udp binds, udpout sends."""
    assert parse_url("tcp:127.0.0.1:5760") == MavUrl("tcp", "127.0.0.1", 5760)
    assert parse_url("udpin:0.0.0.0:14550") == MavUrl("udpin", "0.0.0.0", 14550)
    assert parse_url("udp:14551") == MavUrl("udpin", "127.0.0.1", 14551)
    assert parse_url("udpout:10.0.0.2:14550") == MavUrl("udpout", "10.0.0.2", 14550)  # parsed only, never reached
    assert parse_url(" TCP:localhost:5760 ") == MavUrl("tcp", "localhost", 5760)
    assert parse_url("udpin:127.0.0.1:0").port == 0  # a bound client may take an ephemeral port
    assert str(parse_url("udp:14551")) == "udpin:127.0.0.1:14551"
    for bad in ("serial:/dev/ttyUSB0", "tcp:host:x", "tcp:127.0.0.1:0", "udpout:1.2.3.4:70000", "5760", "tcpin:5760",
                ""):
        with pytest.raises(ConfigError, match="link URL"):
            parse_url(bad)
    with pytest.raises(ConfigError, match="must be a string"):
        parse_url(5760)  # type: ignore[arg-type]


def test_listen_urls() -> None:
    """A server's URL (formerly ``sim.vehicle.parse_listen_url``). Changed with the move: a listening ``tcp:`` now
    parses to kind "tcpin" (was "tcp") and ``udpin:``/``udp:`` to "udpin" (was "udp")."""
    assert parse_url("tcp:127.0.0.1:5760", listen=True).kind == "tcpin"
    assert parse_url("tcpin:0.0.0.0:0", listen=True) == MavUrl("tcpin", "0.0.0.0", 0)
    spec = parse_url("udpin:localhost:14551", listen=True)
    assert (spec.kind, spec.host, spec.port) == ("udpin", "localhost", 14551)
    assert parse_url("udp:14551", listen=True) == MavUrl("udpin", "127.0.0.1", 14551)
    assert parse_url("tcp:5760", listen=True).host == "127.0.0.1"
    for bad in ("udpout:127.0.0.1:14550", "tcp:127.0.0.1:99999", "tcp:127.0.0.1:x", "serial:/dev/ttyS0", ""):
        with pytest.raises(ConfigError, match="listen URL"):
            parse_url(bad, listen=True)


def test_open_transport_takes_client_urls_only() -> None:
    with pytest.raises(ConfigError, match="not a client URL"):
        open_transport(parse_url("tcp:127.0.0.1:0", listen=True), 0.1)


# --- in memory -----------------------------------------------------------------------------------------------


def test_memory_transport_queues_records_and_fails() -> None:
    t = MemoryTransport()
    assert t.name == "memory" and t.recv(0.0) == b""
    t.deliver(b"one")
    t.deliver(bytearray(b"two"))
    assert (t.recv(0.0), t.recv(0.0), t.recv(0.0)) == (b"one", b"two", b"")  # in order, then nothing
    t.send(b"out")
    assert t.sent == [b"out"]

    # A recv waiting in one thread wakes up when another thread delivers.
    got: list[bytes] = []
    waiter = threading.Thread(target=lambda: got.append(t.recv(WAIT_S)))
    waiter.start()
    t.deliver(b"late")
    waiter.join(WAIT_S)
    assert got == [b"late"]

    # fail(): the next recv raises that error (before anything still queued).
    t.deliver(b"queued")
    error = LinkError("the vehicle went away")
    t.fail(error)
    with pytest.raises(LinkError) as raised:
        t.recv(0.0)
    assert raised.value is error
    t.close()
    assert t.closed
    with pytest.raises(LinkError, match="memory is closed"):
        t.send(b"after close")

    heard: list[bytes] = []
    u = MemoryTransport("vehicle", on_send=heard.append)
    u.send(bytearray(b"x"))
    assert heard == [b"x"] and u.sent == [] and u.name == "vehicle"


def test_a_failed_memory_transport_fails_the_link() -> None:
    t = MemoryTransport()
    link = Link(t, heartbeat_hz=0)
    link.start()
    try:
        t.fail(LinkError("cable cut"))
        with pytest.raises(LinkError, match="cable cut"):
            link.wait_state(timeout_s=WAIT_S)
        with pytest.raises(LinkError, match="cable cut"):
            link.check_alive()
    finally:
        link.close()
    assert t.closed


def test_memory_peer_keeps_what_is_sent() -> None:
    peer = MemoryPeer()
    assert isinstance(peer, Peer) and peer.name == "memory"
    peer.send(b"ab")
    peer.send(b"c")
    assert peer.take() == b"abc" and peer.take() == b""
    peer.close()
    peer.send(b"dropped")
    assert peer.closed and peer.take() == b""


# --- loopback sockets ----------------------------------------------------------------------------------------


def _frame(system: int = 255, component: int = 190) -> bytes:
    enc = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    return bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(enc))


def test_tcp_listener_and_client_over_loopback() -> None:
    listeners = Listeners([parse_url("tcp:127.0.0.1:0", listen=True)], (1, 1))
    try:
        (url,) = listeners.urls
        assert url.startswith("tcp:127.0.0.1:") and listeners.ports[0] > 0 and listeners.peers() == []
        client = open_transport(parse_url(url), timeout_s=WAIT_S)
        try:
            connected: list[Peer] = []
            received: list[tuple[Peer, bytes]] = []

            def poll() -> None:
                listeners.poll(0.05, lambda p, d: received.append((p, d)), connected.append)

            _wait_until(lambda: bool(connected), "the client is accepted", step=poll)
            frame = _frame()
            client.send(frame)
            _wait_until(lambda: b"".join(d for _, d in received) == frame, "the frame arrives", step=poll)
            (peer,) = listeners.peers()
            assert received[0][0] is peer is connected[0]
            (msg,) = peer.parser.parse_buffer(b"".join(d for _, d in received))  # the peer's own parser
            assert (msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent()) == ("HEARTBEAT", 255, 190)

            peer.send(b"reply")
            got = bytearray()

            def read() -> None:
                poll()  # flushes what did not fit at once
                got.extend(client.recv(0.05))

            _wait_until(lambda: bytes(got) == b"reply", "the reply arrives", step=read)
        finally:
            client.close()
        # A client that goes away is dropped.
        _wait_until(lambda: listeners.peers() == [], "the closed client is dropped",
                    step=lambda: listeners.poll(0.05, lambda p, d: None, lambda p: None))
    finally:
        listeners.close()
    assert listeners.urls == []


def test_udp_listener_answers_the_last_sender() -> None:
    listeners = Listeners([parse_url("udpin:127.0.0.1:0", listen=True)], (1, 1))
    try:
        (url,) = listeners.urls
        assert url.startswith("udp:127.0.0.1:")
        assert listeners.peers() == []  # nobody to send to before anyone spoke
        client = UdpTransport(parse_url(f"udpout:127.0.0.1:{listeners.ports[0]}"))
        try:
            received: list[bytes] = []
            client.send(_frame())
            _wait_until(lambda: bool(received), "the datagram arrives",
                        step=lambda: listeners.poll(0.05, lambda p, d: received.append(d), lambda p: None))
            assert received == [_frame()]
            (peer,) = listeners.peers()
            peer.send(b"reply")
            got: list[bytes] = []
            _wait_until(lambda: b"reply" in got, "the reply arrives", step=lambda: got.append(client.recv(0.05)))
        finally:
            client.close()
    finally:
        listeners.close()


def test_listeners_bind_all_or_nothing() -> None:
    first = Listeners([parse_url("tcp:127.0.0.1:0", listen=True)], (1, 1))
    try:
        taken = parse_url(f"tcp:127.0.0.1:{first.ports[0]}", listen=True)
        with pytest.raises(OSError):
            Listeners([parse_url("udpin:127.0.0.1:0", listen=True), taken], (1, 1))
    finally:
        first.close()
