"""Sockets for the MAVLink links: udpout / udpin / tcpin endpoints from pymavlink-style URLs.

No protocol logic here: bytes in, bytes out, non-blocking. Every remote peer is one *link* with
an integer id (never reused), which the MAVLink endpoint uses to answer on the link a request
came on:

- ``udpout:HOST:PORT`` sends to HOST:PORT from an ephemeral local port and learns nothing: one
  link from the start; the socket is connected, so replies from HOST:PORT (a GCS answers from
  the port it listens on) are read on that link and datagrams from elsewhere are not.
- ``udpin:HOST:PORT`` (also ``udp:``) binds HOST:PORT; every address that sends to it becomes a
  link of its own (up to ``max_peers``), and replies go to that address.
- ``tcpin:HOST:PORT`` listens on HOST:PORT; every accepted client is a link. TCP is a stream, so
  each client's bytes are cut into whole MAVLink frames
  (:class:`cvpp_sitl.link.dialect.StreamFramer`) and delivered one frame per "datagram". A client
  that disconnects or does not read (its send buffer exceeds ``max_tcp_backlog``) is dropped.

An empty HOST means 127.0.0.1: sockets bind to loopback unless the URL names another address
(``0.0.0.0`` for every interface). Port 0 in udpin/tcpin binds an ephemeral port (see
:meth:`Transport.local_addresses`). Bad URLs raise ValueError with a sentence; a socket that
cannot be opened raises OSError naming the URL. Send errors (ECONNREFUSED on a udpout nobody
listens to, a full buffer) are counted in :attr:`Transport.stats`, never raised.
"""

from __future__ import annotations

import errno
import ipaddress
import select
import socket
from collections.abc import Iterable
from dataclasses import dataclass, field

__all__ = ["DEFAULT_LINKS", "LinkUrl", "parse_url", "Transport", "TransportStats", "LinkInfo"]

#: PX4 SITL's two default outputs: the ground station (QGroundControl listens on 14550) and the
#: offboard API port (MAVSDK listens on 14540).
DEFAULT_LINKS = ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14540")

_KINDS = {"udpout": "udpout", "udpin": "udpin", "udp": "udpin", "tcpin": "tcpin"}
_MAX_DATAGRAM = 65535
_RECV_PER_CALL = 1000  # per socket per recv_all(), so one flooding peer cannot starve the loop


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
    peers_refused: int = 0  # udpin peers beyond max_peers
    tcp_dropped: int = 0  # TCP clients dropped (closed, error, or not reading)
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


class _Udp:
    """A UDP socket (udpout or udpin) and its peers."""

    def __init__(self, transport: Transport, url: LinkUrl) -> None:
        self.url = url
        self.t = transport
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.peers: dict[tuple[str, int], int] = {}  # remote address -> link id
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
        for _ in range(_RECV_PER_CALL):
            try:
                data, addr = self.sock.recvfrom(_MAX_DATAGRAM)
            except BlockingIOError:
                return
            except OSError:  # e.g. ECONNREFUSED reported for an earlier udpout send
                self.t.stats.recv_errors += 1
                continue
            if self.url.kind == "udpout":
                link = self.link_id
            else:
                link = self.peers.get(addr)
                if link is None:
                    if len(self.peers) >= self.t.max_peers:
                        self.t.stats.peers_refused += 1
                        continue
                    link = self.t._new_link(self.url, addr)
                    self.peers[addr] = link
            out.append((link, data))
            self.t.stats.datagrams_in += 1
            self.t.stats.bytes_in += len(data)

    def targets(self) -> list[tuple[int, tuple[str, int]]]:
        if self.url.kind == "udpout":
            return [(self.link_id, self.dest)]
        return [(link, addr) for addr, link in self.peers.items()]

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
        for link, client in list(self.clients.items()):
            for _ in range(_RECV_PER_CALL):
                try:
                    data = client.sock.recv(_MAX_DATAGRAM)
                except BlockingIOError:
                    break
                except OSError:
                    self.t.stats.recv_errors += 1
                    self._drop(link)
                    break
                if not data:  # orderly close
                    self._drop(link)
                    break
                self.t.stats.bytes_in += len(data)
                before = client.framer.junk_bytes
                for frame in client.framer.feed(data):
                    out.append((link, frame))
                    self.t.stats.datagrams_in += 1
                self.t.stats.tcp_junk_bytes += client.framer.junk_bytes - before
            self._flush(link)

    def targets(self) -> list[int]:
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
    with ``link_id`` None for every link; ``close()`` (or use as a context manager)."""

    def __init__(
        self, urls: Iterable[str | LinkUrl], *, max_peers: int = 16, max_tcp_backlog: int = 1 << 20
    ) -> None:
        parsed = [u if isinstance(u, LinkUrl) else parse_url(u) for u in urls]
        self.max_peers = max_peers
        self.max_tcp_backlog = max_tcp_backlog
        self.stats = TransportStats()
        self.links: dict[int, LinkInfo] = {}
        self._next_link = 0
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

    def pending(self) -> bool:
        """Whether :meth:`recv_all` has anything to do: a UDP socket is readable, or there is a
        TCP link (whose accepts, reads and output backlog recv_all serves each call). One
        ``select`` with no timeout instead of a ``recvfrom`` raising BlockingIOError per socket
        per loop iteration (issue 14)."""
        udp = [ep.sock for ep in self._endpoints if isinstance(ep, _Udp)]
        if len(udp) != len(self._endpoints):
            return True
        try:
            return bool(select.select(udp, [], [], 0.0)[0])
        except (OSError, ValueError):  # a closed socket: let recv_all count it
            return True

    def recv_all(self) -> list[tuple[int, bytes]]:
        """Everything that arrived since the last call: (link_id, datagram or TCP frame)."""
        out: list[tuple[int, bytes]] = []
        for ep in self._endpoints:
            ep.recv(out)
        return out

    def send(self, link_id: int | None, data: bytes) -> None:
        """Send to one link, or to every link (``None``). Unknown links are ignored."""
        data = bytes(data)
        for ep in self._endpoints:
            if isinstance(ep, _Udp):
                for link, addr in ep.targets():
                    if link_id is None or link == link_id:
                        ep.send_to(addr, data)
            else:
                for link in ep.targets():
                    if link_id is None or link == link_id:
                        ep.send_to(link, data)

    def close(self) -> None:
        for ep in self._endpoints:
            ep.close()
        self._endpoints = []
