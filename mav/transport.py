"""Bytes in and out: MAVLink URLs, the sockets of both sides, and in-memory stand-ins for tests.

URLs are pymavlink's. A client (``mav.link``) takes ``tcp:HOST:PORT`` (connect, as to SITL), ``udpin:HOST:PORT``
(``udp:``; bind there, answer the last sender) or ``udpout:HOST:PORT`` (send there). A server (the vehicle,
``mav.endpoint``) takes ``tcp:``/``tcpin:`` (listen, several clients) or ``udp:``/``udpin:`` (bind, answer the last
sender). A missing host means 127.0.0.1; port 0 binds an ephemeral port.

Client side: a ``Transport`` (``recv(timeout_s)``, ``send``, ``close``) over one socket; ``MemoryTransport`` in tests.
Server side: ``Listeners`` owns the bound sockets and their clients, each a ``Peer`` (its own parser, a way to send
bytes to it); ``poll`` waits on all of them with a timeout and hands every received chunk to a callback;
``MemoryPeer`` stands in for a socket. Nothing here blocks without a timeout, and nothing here decodes messages.
"""

from __future__ import annotations

import collections
import logging
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

from core.errors import ConfigError, LinkError
from mav.messages import codec

log = logging.getLogger(__name__)

#: A send that cannot complete within this many wall seconds (the peer stopped reading) fails the link.
SEND_TIMEOUT_S: Final = 2.0
#: Wall seconds between attempts to connect to a TCP port that refuses (the vehicle may be starting).
CONNECT_RETRY_S: Final = 0.2
#: A TCP client of a server that lets this many unsent bytes pile up is dropped (it is not reading).
MAX_PENDING_BYTES: Final = 1 << 20
#: Datagrams read per UDP socket and poll: bounded, so that a flood cannot starve the simulation.
MAX_DATAGRAMS_PER_POLL: Final = 64
RECV_BYTES: Final = 65536


@dataclass(frozen=True)
class MavUrl:
    """A parsed URL: ``kind`` "tcp" (connect), "tcpin" (listen), "udpin" (bind, answer the last sender) or
    "udpout" (send to), ``host`` and ``port``."""

    kind: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


_CLIENT_KINDS: Final = {"tcp": "tcp", "udpin": "udpin", "udp": "udpin", "udpout": "udpout"}
_SERVER_KINDS: Final = {"tcp": "tcpin", "tcpin": "tcpin", "udp": "udpin", "udpin": "udpin"}


def parse_url(url: str, *, listen: bool = False) -> MavUrl:
    """Parse a client URL (``listen=False``: tcp, udpin/udp, udpout) or a server URL (``listen=True``: tcp/tcpin,
    udp/udpin); see the module docstring. ConfigError naming what is wrong for anything else."""
    role, kinds = ("listen", _SERVER_KINDS) if listen else ("link", _CLIENT_KINDS)
    if not isinstance(url, str):
        raise ConfigError(f"{role} URL must be a string, got {url!r}")
    scheme, sep, rest = url.strip().partition(":")
    kind = kinds.get(scheme.lower())
    if not sep or kind is None:
        shapes = "tcp:HOST:PORT or udpin:HOST:PORT" if listen else "tcp:HOST:PORT, udpin:HOST:PORT or udpout:HOST:PORT"
        raise ConfigError(f"{role} URL {url!r} must look like {shapes} (schemes: {', '.join(kinds)})")
    host, sep, port_text = rest.rpartition(":")
    host = host if sep and host else "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"{role} URL {url!r} has no valid port number") from None
    low = 0 if kind in ("tcpin", "udpin") else 1
    if not low <= port <= 65535:
        raise ConfigError(f"{role} URL {url!r}: port must be in {low}..65535, got {port}")
    return MavUrl(kind, host, port)


class UdpSocket:
    """A UDP socket bound to a URL (udpin: replies go to the last sender) or aimed at one (udpout: hears anyone).

    ``receive()`` reads what is waiting without blocking (at most MAX_DATAGRAMS_PER_POLL datagrams) and returns
    (data, sender) pairs; ``send`` goes to the remote (nowhere before anyone spoke to a bound socket). A lost
    datagram or an ICMP "port unreachable" is not an error: a gone peer shows as silence.
    """

    def __init__(self, url: MavUrl) -> None:
        self.url = url
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.remote: tuple[str, int] | None = None
        self.bound = url.kind == "udpin"
        try:
            if self.bound:
                self.sock.bind((url.host, url.port))
            else:
                self.remote = (url.host, url.port)
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"cannot listen on {url}: {exc.strerror or exc}") from None
        self.sock.setblocking(False)
        host, port = self.sock.getsockname()[:2]
        self.port: int = port
        self.local_url = f"udp:{host}:{port}"

    def receive(self) -> list[tuple[bytes, tuple[str, int]]]:
        out: list[tuple[bytes, tuple[str, int]]] = []
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, address = self.sock.recvfrom(RECV_BYTES)
            except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                break
            except OSError as exc:
                log.debug("%s: recvfrom failed: %s", self.url, exc)
                break
            if self.bound and address != self.remote:
                log.info("%s: talking to %s:%d", self.url, address[0], address[1])
                self.remote = address
            out.append((data, address))
        return out

    def send(self, data: bytes) -> None:
        if self.remote is None:
            return
        try:
            self.sock.sendto(data, self.remote)
        except (BlockingIOError, ConnectionRefusedError):
            pass
        except OSError as exc:
            raise LinkError(f"cannot send on {self.url}: {exc}") from None

    def close(self) -> None:
        self.sock.close()


# --- client side ---------------------------------------------------------------------------------------------


class Transport:
    """What a client link talks through: bytes in and out.

    ``recv(timeout_s)`` returns b"" when nothing arrived within ``timeout_s`` and raises LinkError when the
    connection is gone; ``send`` raises LinkError when the bytes cannot be sent; ``name`` names the peer in
    messages. One thread calls ``recv``; ``send`` is called under the link's send lock.
    """

    name: str

    def recv(self, timeout_s: float) -> bytes:
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class TcpTransport(Transport):
    """A TCP connection to a listening vehicle; a refused connection is retried until ``timeout_s``."""

    def __init__(self, url: MavUrl, timeout_s: float) -> None:
        self.name = str(url)
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            try:
                sock = socket.create_connection((url.host, url.port), timeout=max(remaining, 0.01))
                break
            except ConnectionRefusedError:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise LinkError(f"cannot connect to {url} within {timeout_s:g} s: connection refused "
                                    "(is the vehicle running?)") from None
                time.sleep(min(CONNECT_RETRY_S, remaining))
            except OSError as exc:
                raise LinkError(f"cannot connect to {url}: {exc.strerror or exc}") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(SEND_TIMEOUT_S)
        self.sock = sock

    def recv(self, timeout_s: float) -> bytes:
        try:
            readable, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
            if not readable:
                return b""
            data = self.sock.recv(RECV_BYTES)
        except ConnectionResetError:  # a peer that closes with unread data resets instead of ending the stream
            raise LinkError(f"the vehicle at {self.name} closed the connection (reset)") from None
        except (OSError, ValueError) as exc:
            raise LinkError(f"the connection to the vehicle at {self.name} failed: {exc}") from None
        if not data:
            raise LinkError(f"the vehicle at {self.name} closed the connection")
        return data

    def send(self, data: bytes) -> None:
        try:
            self.sock.sendall(data)
        except OSError as exc:
            raise LinkError(f"cannot send to the vehicle at {self.name}: {exc}") from None

    def close(self) -> None:
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()


class UdpTransport(Transport):
    """A client over ``UdpSocket`` (udpin or udpout)."""

    def __init__(self, url: MavUrl) -> None:
        self.name = str(url)
        self.udp = UdpSocket(url)
        self._ready: collections.deque[bytes] = collections.deque()

    def recv(self, timeout_s: float) -> bytes:
        if not self._ready:
            try:
                readable, _, _ = select.select([self.udp.sock], [], [], max(timeout_s, 0.0))
            except (OSError, ValueError) as exc:
                raise LinkError(f"receiving on {self.name} failed: {exc}") from None
            if readable:
                self._ready.extend(data for data, _ in self.udp.receive())
        return self._ready.popleft() if self._ready else b""

    def send(self, data: bytes) -> None:
        self.udp.send(data)

    def close(self) -> None:
        self.udp.close()


def open_transport(url: MavUrl, timeout_s: float) -> Transport:
    """The client transport of a parsed client URL (``timeout_s`` bounds a TCP connect)."""
    if url.kind == "tcp":
        return TcpTransport(url, timeout_s)
    if url.kind in ("udpin", "udpout"):
        return UdpTransport(url)
    raise ConfigError(f"{url} is not a client URL (tcp, udpin, udpout)")


class MemoryTransport(Transport):
    """A client transport without a socket, for tests: ``deliver(data)`` queues bytes for ``recv``; what is sent
    goes to ``on_send(data)`` (default: kept in ``sent``). ``fail(error)`` makes the next ``recv`` raise it."""

    def __init__(self, name: str = "memory", on_send: Callable[[bytes], None] | None = None) -> None:
        self.name = name
        self.sent: list[bytes] = []
        self._on_send = on_send or self.sent.append
        self._inbox: collections.deque[bytes] = collections.deque()
        self._error: LinkError | None = None
        self.closed = False
        self._cond = threading.Condition()

    def deliver(self, data: bytes) -> None:
        with self._cond:
            self._inbox.append(bytes(data))
            self._cond.notify_all()

    def fail(self, error: LinkError) -> None:
        with self._cond:
            self._error = error
            self._cond.notify_all()

    def recv(self, timeout_s: float) -> bytes:
        with self._cond:
            if not self._inbox and self._error is None:
                self._cond.wait(max(timeout_s, 0.0))
            if self._error is not None:
                raise self._error
            return self._inbox.popleft() if self._inbox else b""

    def send(self, data: bytes) -> None:
        if self.closed:
            raise LinkError(f"{self.name} is closed")
        self._on_send(bytes(data))

    def close(self) -> None:
        self.closed = True


# --- server side ---------------------------------------------------------------------------------------------


class Peer:
    """One party a server talks to: its own MAVLink parser (``system``/``component`` are the server's ids, used
    by the parser only for its own bookkeeping) plus a way to send bytes to it."""

    def __init__(self, name: str, ids: tuple[int, int] = (1, 1)) -> None:
        self.name = name
        self._ids = ids
        self.parser = codec(*ids)
        self.closed = False

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        self.closed = True

    def reset_parser(self) -> None:
        """Start parsing this peer's stream afresh (after a parser error or a new UDP sender)."""
        self.parser = codec(*self._ids)


class MemoryPeer(Peer):
    """A peer without a socket: everything sent to it accumulates in ``outbox`` (bytes) for tests."""

    def __init__(self, name: str = "memory") -> None:
        super().__init__(name)
        self.outbox = bytearray()

    def send(self, data: bytes) -> None:
        if not self.closed:
            self.outbox += data

    def take(self) -> bytes:
        """Return and clear what was sent so far."""
        data = bytes(self.outbox)
        self.outbox.clear()
        return data


class _TcpPeer(Peer):
    """A client of a listening TCP socket: non-blocking, with a bounded buffer of unsent bytes."""

    def __init__(self, sock: socket.socket, address: tuple[str, int], ids: tuple[int, int]) -> None:
        super().__init__(f"tcp {address[0]}:{address[1]}", ids)
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock = sock
        self.pending = bytearray()

    def send(self, data: bytes) -> None:
        if self.closed:
            return
        self.pending += data
        self.flush()
        if len(self.pending) > MAX_PENDING_BYTES:
            log.warning("dropping %s: it is not reading (%d bytes unsent)", self.name, len(self.pending))
            self.close()

    def flush(self) -> None:
        while self.pending and not self.closed:
            try:
                n = self.sock.send(self.pending)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                log.info("%s: send failed (%s); closing", self.name, exc)
                self.close()
                return
            del self.pending[:n]

    def read(self) -> bytes | None:
        """What is waiting (b"" for nothing), or None when the client is gone (then it is closed)."""
        try:
            data = self.sock.recv(RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:
            log.info("%s: receive failed (%s); closing", self.name, exc)
            self.close()
            return None
        if not data:
            log.info("%s: disconnected", self.name)
            self.close()
            return None
        return data

    def close(self) -> None:
        if not self.closed:
            super().close()
            try:  # end the stream in order, so that the client sees a close rather than a reset
                self.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self.sock.close()


class _UdpPeer(Peer):
    """The last sender seen on a bound UDP socket; replies go to that address."""

    def __init__(self, udp: UdpSocket, ids: tuple[int, int]) -> None:
        super().__init__(f"udp {udp.local_url}", ids)
        self.udp = udp
        #: The sender whose stream the parser is in the middle of.
        self.address: tuple[str, int] | None = None

    def send(self, data: bytes) -> None:
        if self.closed:
            return
        try:
            self.udp.send(data)
        except LinkError as exc:  # the buffer may be full or the remote gone: a vehicle keeps serving
            log.debug("%s: %s", self.name, exc)


class _TcpListener:
    def __init__(self, url: MavUrl, ids: tuple[int, int]) -> None:
        self.ids = ids
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((url.host, url.port))
            self.sock.listen(8)
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        host, port = self.sock.getsockname()[:2]
        self.port: int = port
        self.url = f"tcp:{host}:{port}"
        self.clients: list[_TcpPeer] = []

    def peers(self) -> list[Peer]:
        self.clients = [c for c in self.clients if not c.closed]
        return list(self.clients)

    def accept(self) -> _TcpPeer | None:
        try:
            sock, address = self.sock.accept()
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:
            log.warning("accept on %s failed: %s", self.url, exc)
            return None
        client = _TcpPeer(sock, address, self.ids)
        self.clients.append(client)
        log.info("%s: client connected %s", self.url, client.name)
        return client

    def close(self) -> None:
        for client in self.clients:
            client.close()
        self.clients.clear()
        self.sock.close()


class _UdpListener:
    def __init__(self, url: MavUrl, ids: tuple[int, int]) -> None:
        try:
            self.udp = UdpSocket(url)
        except LinkError as exc:
            raise OSError(str(exc)) from None
        self.sock = self.udp.sock
        self.port = self.udp.port
        self.url = self.udp.local_url
        self.peer = _UdpPeer(self.udp, ids)

    def peers(self) -> list[Peer]:
        return [self.peer] if self.udp.remote is not None else []

    def close(self) -> None:
        self.peer.close()
        self.udp.close()


class Listeners:
    """The bound sockets of a server and their peers.

    ``Listeners(urls, ids)`` binds every URL (``parse_url(..., listen=True)``; OSError if one cannot be bound, and
    nothing stays bound). ``poll(timeout_s, on_data, on_connect)`` waits at most ``timeout_s`` for any socket,
    accepts new TCP clients (``on_connect(peer)``), flushes pending output and passes every received chunk to
    ``on_data(peer, data)``. ``peers()`` are the parties to send telemetry to.
    """

    def __init__(self, urls: list[MavUrl], ids: tuple[int, int]) -> None:
        self._sockets: list[_TcpListener | _UdpListener] = []
        try:
            for url in urls:
                self._sockets.append(_TcpListener(url, ids) if url.kind == "tcpin" else _UdpListener(url, ids))
        except OSError:
            self.close()
            raise

    @property
    def urls(self) -> list[str]:
        return [s.url for s in self._sockets]

    @property
    def ports(self) -> list[int]:
        return [s.port for s in self._sockets]

    def peers(self) -> list[Peer]:
        out: list[Peer] = []
        for s in self._sockets:
            out.extend(s.peers())
        return out

    def poll(self, timeout_s: float, on_data: Callable[[Peer, bytes], None],
             on_connect: Callable[[Peer], None]) -> None:
        readers: list[Any] = []
        writers: list[Any] = []
        for s in self._sockets:
            readers.append(s.sock)
            if isinstance(s, _TcpListener):
                for c in s.peers():
                    assert isinstance(c, _TcpPeer)
                    readers.append(c.sock)
                    if c.pending:
                        writers.append(c.sock)
        if not readers:
            time.sleep(timeout_s)
            return
        try:
            readable, writable, _ = select.select(readers, writers, [], timeout_s)
        except (OSError, ValueError):  # a socket closed under us; the next pass rebuilds the lists
            return
        ready, can_write = set(readable), set(writable)
        for s in list(self._sockets):
            if isinstance(s, _TcpListener):
                if s.sock in ready:
                    client = s.accept()
                    if client is not None:
                        on_connect(client)
                for c in list(s.clients):
                    if c.closed:
                        continue
                    if c.sock in can_write:
                        c.flush()
                    if c.sock in ready:
                        data = c.read()
                        if data:
                            on_data(c, data)
            elif s.sock in ready:
                for data, address in s.udp.receive():
                    if s.peer.address != address:  # a new sender: its frames do not continue the last one's
                        if s.peer.address is not None:
                            s.peer.reset_parser()
                        s.peer.address = address
                    on_data(s.peer, data)

    def close(self) -> None:
        for s in self._sockets:
            s.close()
        self._sockets = []
