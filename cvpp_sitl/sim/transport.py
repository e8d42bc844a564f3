"""Sockets for the MAVLink links: udpout / udpin / tcpin endpoints from pymavlink-style URLs.

No protocol logic here: bytes in, bytes out, non-blocking. Every remote peer is one *link* with
an integer id (never reused), which the MAVLink endpoint uses to answer on the link a request
came on:

- ``udpout:HOST:PORT`` sends to HOST:PORT from an ephemeral local port and learns nothing: one
  link from the start; the socket is connected, so replies from HOST:PORT (a GCS answers from
  the port it listens on) are read on that link and datagrams from elsewhere are not.
- ``udpin:HOST:PORT`` (also ``udp:``) binds HOST:PORT; every address that sends to it becomes a
  link of its own, and replies go to that address. See "Peers" below.
- ``tcpin:HOST:PORT`` listens on HOST:PORT; every accepted client is a link, up to
  ``max_tcp_clients`` (a client beyond that is accepted and closed at once, so it sees a refusal
  rather than a hang, and logged once per host). TCP is a stream, so each client's bytes are cut
  into whole MAVLink frames (:class:`cvpp_sitl.link.dialect.StreamFramer`) and delivered one
  frame per "datagram". A client that disconnects or does not read (its send buffer exceeds
  ``max_tcp_backlog``) is dropped. The TCP handshake proves the client's address, so a client
  gets telemetry from the moment it connects (as ArduPilot SITL's TCP ports do).

Peers of a udpin socket (anyone can send a UDP datagram, from any address, forged or not):

- A stranger's datagram is read only if it starts with a whole MAVLink frame whose CRC holds
  (:func:`cvpp_sitl.link.dialect.first_frame_ok`); anything else is dropped and counted, so an
  address that sends junk never becomes a peer.
- A new peer is *pending*: it gets the replies to what it asked, but no telemetry, until the
  vehicle's MAVLink endpoint confirms it (:meth:`Transport.confirm`: a frame it sent was valid
  for the vehicle, signed if signing is on). Only confirmed peers get what goes to every link.
- A peer silent for ``peer_timeout_s`` of wall time (the parameter NET_PEER_TIMEOUT) expires:
  its link is forgotten. Wall time, because peers are processes on the machine: a client that
  restarts comes back from a new port whatever the simulation's speed.
- At most ``max_peers`` peers per socket (NET_PEER_MAX). When a new one arrives and the table
  is full, the pending peer heard least recently makes room, else the confirmed peer silent
  longest if it has been silent for at least ``EVICT_SILENT_S``; otherwise the newcomer is
  refused, counted, and logged once per address. So a script restarted over and over always
  gets its heartbeat (the previous runs are silent), while live ground stations, which send a
  HEARTBEAT every second, are never pushed out.

Fairness: :meth:`Transport.recv_all` reads at most ``READ_PER_SOCKET`` datagrams from one UDP
socket per call and delivers at most ``budget_per_link`` per link; what a link sent beyond its
budget waits for the next calls (up to ``BACKLOG_BYTES_PER_PEER``; a flooding link's excess
beyond that is dropped and counted), so an honest burst is delayed, never lost, and a flood
costs its sender only. A TCP client gets at most ``TCP_READ_BYTES`` read and
``budget_per_link`` frames delivered per call, the rest waiting in the kernel (TCP's own flow
control then slows the sender). No link can starve the loop or the other links.

An empty HOST means 127.0.0.1: sockets bind to loopback unless the URL names another address
(``0.0.0.0`` for every interface). Port 0 in udpin/tcpin binds an ephemeral port (see
:meth:`Transport.local_addresses`). Bad URLs raise ValueError with a sentence; a socket that
cannot be opened raises OSError naming the URL. Send errors (ECONNREFUSED on a udpout nobody
listens to, a full buffer) are counted in :attr:`Transport.stats`, never raised.
"""

from __future__ import annotations

import errno
import ipaddress
import logging
import socket
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

__all__ = ["DEFAULT_LINKS", "LinkUrl", "parse_url", "Transport", "TransportStats", "LinkInfo",
           "EVICT_SILENT_S", "READ_PER_SOCKET", "TCP_READ_BYTES"]

log = logging.getLogger(__name__)

#: PX4 SITL's two default outputs: the ground station (QGroundControl listens on 14550) and the
#: offboard API port (MAVSDK listens on 14540).
DEFAULT_LINKS = ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14540")

_KINDS = {"udpout": "udpout", "udpin": "udpin", "udp": "udpin", "tcpin": "tcpin"}
_MAX_DATAGRAM = 65535
#: Datagrams read from one UDP socket per recv_all() (the rest wait in the kernel's queue).
READ_PER_SOCKET = 256
#: Bytes read from one TCP client per recv_all() (at most 16 full-size MAVLink 2 frames wait).
TCP_READ_BYTES = 4096
#: A confirmed udpin peer silent this long [s] may make room for a newcomer when the table is
#: full: longer than any ground station's heartbeat period (1 s), shorter than a restart.
EVICT_SILENT_S = 2.0
#: Bytes of a udpin peer's datagrams kept beyond its budget, for the next calls; a flooding
#: peer's excess beyond this is dropped (counted), a burst of an honest client is not.
BACKLOG_BYTES_PER_PEER = 1 << 16
_MAX_REMEMBERED_REFUSALS = 4096  # addresses whose refusal was logged (then forgotten in bulk)


@dataclass(frozen=True)
class LinkUrl:
    """A parsed link URL: kind (udpout, udpin, tcpin), host and port."""

    kind: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_url(text: str) -> LinkUrl:
    """Parse ``udpout:HOST:PORT``, ``udpin:HOST:PORT`` (``udp:``) or ``tcpin:HOST:PORT``."""
    if not isinstance(text, str):
        raise ValueError(f"a link URL must be a string like udpout:127.0.0.1:14550, got {text!r}")
    parts = text.strip().split(":")
    if len(parts) != 3:
        raise ValueError(
            f"link URL {text!r} must look like KIND:HOST:PORT (e.g. udpout:127.0.0.1:14550), "
            "with KIND udpout, udpin or tcpin"
        )
    kind_text, host, port_text = (p.strip() for p in parts)
    kind = _KINDS.get(kind_text.lower())
    if kind is None:
        raise ValueError(
            f"link URL {text!r}: unknown kind {kind_text!r}; use udpout, udpin or tcpin"
        )
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"link URL {text!r}: port {port_text!r} is not a number") from None
    low = 1 if kind == "udpout" else 0
    if not low <= port <= 65535:
        raise ValueError(f"link URL {text!r}: port must be in {low}..65535, got {port}")
    host = host or "127.0.0.1"
    if not _valid_host(host):
        raise ValueError(f"link URL {text!r}: {host!r} is not an IPv4 address or host name")
    return LinkUrl(kind, host, port)


def _valid_host(host: str) -> bool:
    try:
        ipaddress.IPv4Address(host)
        return True
    except ValueError:
        pass
    labels = host.split(".")
    return (
        all(label and len(label) <= 63 and label.replace("-", "").isalnum() for label in labels)
        and not host[0].isdigit()
    )


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.IPv4Address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


@dataclass
class TransportStats:
    datagrams_in: int = 0
    datagrams_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    send_errors: int = 0
    recv_errors: int = 0
    peers_refused: int = 0  # udpin datagrams from new peers refused: the table was full
    peers_expired: int = 0  # udpin peers forgotten after NET_PEER_TIMEOUT of silence
    peers_evicted: int = 0  # udpin peers that made room for a newcomer
    strangers_dropped: int = 0  # udpin datagrams from unknown addresses that were no MAVLink
    over_budget: int = 0  # datagrams read but dropped: their link exceeded its budget
    tcp_dropped: int = 0  # TCP clients dropped (closed, error, or not reading)
    tcp_refused: int = 0  # TCP clients beyond max_tcp_clients, closed at once
    tcp_junk_bytes: int = 0


@dataclass
class LinkInfo:
    """One link: its id, the URL it belongs to and the remote address."""

    link_id: int
    url: LinkUrl
    remote: tuple[str, int]


def _new_framer():
    # The codec loads only when a TCP client connects: UDP-only start-up stays light.
    from cvpp_sitl.link.dialect import StreamFramer

    return StreamFramer()


@dataclass
class _TcpClient:
    sock: socket.socket
    info: LinkInfo
    framer: object = field(default_factory=_new_framer)  # dialect.StreamFramer
    out: bytearray = field(default_factory=bytearray)
    frames: list[bytes] = field(default_factory=list)  # cut but not yet delivered (budget)


@dataclass
class _Peer:
    """A udpin peer: its link, when it was last heard (wall clock), whether it is confirmed, and
    the datagrams read beyond its budget that wait for the next call (bounded)."""

    link_id: int
    last_heard_s: float
    confirmed: bool = False
    backlog: deque = field(default_factory=deque)
    backlog_bytes: int = 0


class _Udp:
    """A UDP socket (udpout or udpin) and its peers."""

    def __init__(self, transport: Transport, url: LinkUrl) -> None:
        self.url = url
        self.t = transport
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.peers: dict[tuple[str, int], _Peer] = {}  # remote address -> peer (udpin)
        self._by_link: dict[int, tuple[str, int]] = {}  # link id -> remote address (udpin)
        self._next_expiry_check_s = -1.0
        try:
            if url.kind == "udpout":
                dest = (socket.gethostbyname(url.host), url.port)
                local = "127.0.0.1" if _is_loopback(url.host) else "0.0.0.0"
                self.sock.bind((local, 0))
                # connected: only the destination's replies are read, and ICMP "port
                # unreachable" comes back as ECONNREFUSED (counted) instead of vanishing
                self.sock.connect(dest)
                self.dest = dest
                self.link_id = transport._new_link(url, dest)
            else:
                self.sock.bind((url.host, url.port))
                self.dest = None
                self.link_id = None
        except OSError:
            self.sock.close()
            raise

    def recv(self, out: list[tuple[int, bytes]]) -> None:
        t = self.t
        budget = t.budget_per_link
        if self.url.kind == "udpout":
            for _ in range(budget):  # connected: one link, the rest waits in the kernel
                try:
                    data = self.sock.recv(_MAX_DATAGRAM)
                except BlockingIOError:
                    return
                except OSError:  # e.g. ECONNREFUSED reported for an earlier udpout send
                    t.stats.recv_errors += 1
                    continue
                self._deliver(out, self.link_id, data)
            return
        now = t.clock()
        self._expire(now)
        for _ in range(READ_PER_SOCKET):
            try:
                data, addr = self.sock.recvfrom(_MAX_DATAGRAM)
            except BlockingIOError:
                break
            except OSError:
                t.stats.recv_errors += 1
                continue
            peer = self.peers.get(addr)
            if peer is None:
                peer = self._admit(addr, data, now)
                if peer is None:
                    continue
            peer.last_heard_s = now
            if peer.backlog_bytes + len(data) > BACKLOG_BYTES_PER_PEER:
                t.stats.over_budget += 1  # a flood: this link's excess is dropped
                continue
            peer.backlog.append(data)
            peer.backlog_bytes += len(data)
        for peer in self.peers.values():  # at most the budget per link, in arrival order
            for _ in range(min(budget, len(peer.backlog))):
                data = peer.backlog.popleft()
                peer.backlog_bytes -= len(data)
                self._deliver(out, peer.link_id, data)

    @property
    def pending(self) -> bool:
        """True if datagrams read earlier wait for delivery."""
        return any(p.backlog for p in self.peers.values())

    def _deliver(self, out: list[tuple[int, bytes]], link: int, data: bytes) -> None:
        out.append((link, data))
        self.t.stats.datagrams_in += 1
        self.t.stats.bytes_in += len(data)

    def _admit(self, addr: tuple[str, int], data: bytes, now: float) -> _Peer | None:
        """A new peer for ``addr`` (pending), or None: not MAVLink, or no room."""
        from cvpp_sitl.link.dialect import first_frame_ok

        t = self.t
        if not first_frame_ok(data):
            t.stats.strangers_dropped += 1
            return None
        if len(self.peers) >= t.max_peers and not self._make_room(now):
            t.stats.peers_refused += 1
            t._log_refusal(addr, f"{self.url}: peer {addr[0]}:{addr[1]} refused: "
                                 f"{len(self.peers)} peers already (NET_PEER_MAX), none silent "
                                 f"for {EVICT_SILENT_S:g} s")
            return None
        link = t._new_link(self.url, addr)
        peer = _Peer(link, now)
        self.peers[addr] = peer
        self._by_link[link] = addr
        return peer

    def _make_room(self, now: float) -> bool:
        """Drop one peer for a newcomer: the stalest pending one, else the longest-silent
        confirmed one if silent for EVICT_SILENT_S. False if every peer is live."""
        pending = [(p.last_heard_s, a) for a, p in self.peers.items() if not p.confirmed]
        if pending:
            self._forget(min(pending)[1])
            self.t.stats.peers_evicted += 1
            return True
        stale, addr = min((p.last_heard_s, a) for a, p in self.peers.items())
        if now - stale >= EVICT_SILENT_S:
            self._forget(addr)
            self.t.stats.peers_evicted += 1
            return True
        return False

    def _expire(self, now: float) -> None:
        if now < self._next_expiry_check_s:
            return
        self._next_expiry_check_s = now + 0.1  # a scan of at most max_peers entries
        timeout = self.t.peer_timeout_s
        for addr in [a for a, p in self.peers.items() if now - p.last_heard_s > timeout]:
            self._forget(addr)
            self.t.stats.peers_expired += 1

    def _forget(self, addr: tuple[str, int]) -> None:
        peer = self.peers.pop(addr)
        self._by_link.pop(peer.link_id, None)
        self.t.links.pop(peer.link_id, None)

    def confirm(self, link: int) -> bool:
        addr = self._by_link.get(link)
        if addr is None:
            return False
        self.peers[addr].confirmed = True
        return True

    def targets(self, everyone: bool) -> list[tuple[int, tuple[str, int]]]:
        """(link, address) to send to: one link (``everyone`` False: any peer, pending too)
        or every link (only confirmed peers)."""
        if self.url.kind == "udpout":
            return [(self.link_id, self.dest)]
        return [(p.link_id, addr) for addr, p in self.peers.items() if p.confirmed or not everyone]

    def send_to(self, addr: tuple[str, int], data: bytes) -> None:
        try:
            if self.dest is not None:
                self.sock.send(data)
            else:
                self.sock.sendto(data, addr)
            self.t.stats.datagrams_out += 1
            self.t.stats.bytes_out += len(data)
        except OSError:  # ECONNREFUSED, ENOBUFS, EAGAIN...: counted, never raised
            self.t.stats.send_errors += 1

    def close(self) -> None:
        self.sock.close()


class _TcpServer:
    """A listening TCP socket and its clients."""

    def __init__(self, transport: Transport, url: LinkUrl) -> None:
        self.url = url
        self.t = transport
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.setblocking(False)
        try:
            self.sock.bind((url.host, url.port))
            self.sock.listen(8)
        except OSError:
            self.sock.close()
            raise
        self.clients: dict[int, _TcpClient] = {}

    def _accept(self) -> None:
        while True:
            try:
                conn, addr = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.t.stats.recv_errors += 1
                return
            if len(self.clients) >= self.t.max_tcp_clients:
                conn.close()  # the client sees the connection closed, not a hang
                self.t.stats.tcp_refused += 1
                self.t._log_refusal(addr[0], f"{self.url}: client {addr[0]}:{addr[1]} refused: "
                                             f"{len(self.clients)} clients already (NET_TCP_MAX)")
                continue
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            link = self.t._new_link(self.url, addr)
            self.clients[link] = _TcpClient(conn, self.t.links[link])

    def _drop(self, link: int) -> None:
        client = self.clients.pop(link, None)
        if client is not None:
            client.sock.close()
            self.t.stats.tcp_dropped += 1
            self.t.links.pop(link, None)

    def recv(self, out: list[tuple[int, bytes]]) -> None:
        self._accept()
        budget = self.t.budget_per_link
        for link, client in list(self.clients.items()):
            if len(client.frames) < budget:  # read only what the budget can use soon
                try:
                    data = client.sock.recv(TCP_READ_BYTES)
                except BlockingIOError:
                    data = None
                except OSError:
                    self.t.stats.recv_errors += 1
                    self._drop(link)
                    continue
                if data == b"":  # orderly close
                    self._drop(link)
                    continue
                if data:
                    self.t.stats.bytes_in += len(data)
                    before = client.framer.junk_bytes
                    client.frames.extend(client.framer.feed(data))
                    self.t.stats.tcp_junk_bytes += client.framer.junk_bytes - before
            n = min(budget, len(client.frames))
            for frame in client.frames[:n]:
                out.append((link, frame))
            del client.frames[:n]
            self.t.stats.datagrams_in += n
            self._flush(link)

    def confirm(self, link: int) -> bool:
        return link in self.clients  # the handshake already proved the address

    def targets(self, everyone: bool) -> list[int]:
        return list(self.clients)

    def send_to(self, link: int, data: bytes) -> None:
        client = self.clients.get(link)
        if client is None:
            return
        if len(client.out) + len(data) > self.t.max_tcp_backlog:
            self.t.stats.send_errors += 1
            self._drop(link)  # not reading: give up on it rather than buffer without bound
            return
        client.out.extend(data)
        self.t.stats.datagrams_out += 1
        self._flush(link)

    def _flush(self, link: int) -> None:
        client = self.clients.get(link)
        if client is None or not client.out:
            return
        try:
            sent = client.sock.send(client.out)
        except BlockingIOError:
            return
        except OSError:
            self.t.stats.send_errors += 1
            self._drop(link)
            return
        self.t.stats.bytes_out += sent
        del client.out[:sent]

    def close(self) -> None:
        for link in list(self.clients):
            self.clients.pop(link).sock.close()
        self.sock.close()


class Transport:
    """All the vehicle's sockets. ``recv_all()`` -> [(link_id, bytes)]; ``send(link_id, bytes)``
    with ``link_id`` None for every (confirmed) link; ``confirm(link_id)`` once the endpoint has
    accepted a frame from it; ``close()`` (or use as a context manager).

    ``max_peers`` (per udpin socket), ``peer_timeout_s`` and ``max_tcp_clients`` may be changed
    at any time (the runtime sets them from NET_PEER_MAX, NET_PEER_TIMEOUT and NET_TCP_MAX).
    ``clock`` is the wall clock of peer expiry (a fake one in tests).
    """

    def __init__(
        self,
        urls: Iterable[str | LinkUrl],
        *,
        max_peers: int = 16,
        peer_timeout_s: float = 60.0,
        max_tcp_clients: int = 8,
        budget_per_link: int = 32,
        max_tcp_backlog: int = 1 << 20,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        parsed = [u if isinstance(u, LinkUrl) else parse_url(u) for u in urls]
        self.max_peers = max_peers
        self.peer_timeout_s = peer_timeout_s
        self.max_tcp_clients = max_tcp_clients
        self.budget_per_link = budget_per_link
        self.max_tcp_backlog = max_tcp_backlog
        self.clock = clock
        self.stats = TransportStats()
        self.links: dict[int, LinkInfo] = {}
        self._next_link = 0
        self._refusals_logged: set = set()
        self._endpoints: list[_Udp | _TcpServer] = []
        try:
            for url in parsed:
                try:
                    ep = _TcpServer(self, url) if url.kind == "tcpin" else _Udp(self, url)
                except OSError as err:
                    reason = errno.errorcode.get(err.errno or 0, "")
                    raise OSError(
                        err.errno,
                        f"cannot open {url}: {err.strerror or err}"
                        + (f" ({reason})" if reason else ""),
                    ) from None
                self._endpoints.append(ep)
        except BaseException:
            self.close()
            raise

    def _new_link(self, url: LinkUrl, remote: tuple[str, int]) -> int:
        link = self._next_link
        self._next_link += 1
        self.links[link] = LinkInfo(link, url, remote)
        return link

    def _log_refusal(self, key, text: str) -> None:
        """Log a refused peer once (per address or host), not once per datagram."""
        if key in self._refusals_logged:
            return
        if len(self._refusals_logged) >= _MAX_REMEMBERED_REFUSALS:
            self._refusals_logged.clear()
        self._refusals_logged.add(key)
        log.warning("%s", text)

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def local_addresses(self) -> list[tuple[LinkUrl, tuple[str, int]]]:
        """(URL, bound local address) of every socket (the real port when the URL gave 0)."""
        return [(ep.url, ep.sock.getsockname()) for ep in self._endpoints]

    def bound_urls(self) -> list[str]:
        """The link URLs with the ports actually bound (udpout URLs as given)."""
        return [str(url) if url.kind == "udpout" else f"{url.kind}:{addr[0]}:{addr[1]}"
                for url, addr in self.local_addresses()]

    def fileno_list(self) -> list[int]:
        """File descriptors worth waiting on with select() (listening and connected sockets)."""
        fds = []
        for ep in self._endpoints:
            fds.append(ep.sock.fileno())
            if isinstance(ep, _TcpServer):
                fds.extend(c.sock.fileno() for c in ep.clients.values())
        return fds

    def pending_input(self) -> bool:
        """True if datagrams or TCP frames already read wait for delivery (beyond a link's
        budget): select() would not tell."""
        for ep in self._endpoints:
            if isinstance(ep, _Udp):
                if ep.pending:
                    return True
            elif any(c.frames for c in ep.clients.values()):
                return True
        return False

    def recv_all(self) -> list[tuple[int, bytes]]:
        """What arrived since the last call, within each link's budget: (link_id, datagram or
        TCP frame)."""
        out: list[tuple[int, bytes]] = []
        for ep in self._endpoints:
            ep.recv(out)
        return out

    def confirm(self, link_id: int) -> None:
        """The endpoint accepted a frame from ``link_id``: it gets telemetry from now on."""
        for ep in self._endpoints:
            if ep.confirm(link_id):
                return

    def confirmed(self, link_id: int) -> bool:
        """True if ``link_id`` gets what is sent to every link."""
        for ep in self._endpoints:
            if isinstance(ep, _Udp):
                if any(link == link_id for link, _ in ep.targets(everyone=True)):
                    return True
            elif link_id in ep.clients:
                return True
        return False

    def send(self, link_id: int | None, data: bytes) -> None:
        """Send to one link, or to every confirmed link (``None``). Unknown links are ignored."""
        data = bytes(data)
        everyone = link_id is None
        for ep in self._endpoints:
            if isinstance(ep, _Udp):
                for link, addr in ep.targets(everyone):
                    if everyone or link == link_id:
                        ep.send_to(addr, data)
            else:
                for link in ep.targets(everyone):
                    if everyone or link == link_id:
                        ep.send_to(link, data)

    def close(self) -> None:
        for ep in self._endpoints:
            ep.close()
        self._endpoints = []
