"""Issue 11, items 1 and 6: udpin peers expire, only MAVLink peers get telemetry, caps are
parameters and refusals are logged once; each link reads a bounded budget per loop iteration.

Wall-clock peer expiry runs on a fake clock here (the transport's ``clock``); nothing asserts a
wall-clock duration.
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time

import pytest
from test_transport import _recv_until

from cvpp_sitl.link.dialect import Packer, parse_datagram
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.sim.runtime import RunConfig, Runtime
from cvpp_sitl.sim.transport import Transport

DEADLINE_S = 5.0  # generous bound for loopback delivery; never asserted as a timing


class ManualClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _heartbeat(sysid: int = 255) -> bytes:
    return Packer(sysid, 190).pack(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))


def _client() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _drain(sock: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(sock.recv(65535))
        except BlockingIOError:
            return out


def _wait_readable(sock: socket.socket, timeout_s: float = DEADLINE_S) -> bool:
    return bool(select.select([sock], [], [], timeout_s)[0])


def _runtime(**params) -> Runtime:
    rt = Runtime(RunConfig(links=("udpin:127.0.0.1:0",), speedup=0.0, params=params))
    rt.open()
    return rt


def _port(rt: Runtime) -> int:
    return int(rt.bound_links()[0].rsplit(":", 1)[1])


def _steps(rt: Runtime, n: int) -> None:
    for _ in range(n):
        rt.step()


# --- item 1: peers ------------------------------------------------------------------------------


def test_an_address_that_sends_junk_gets_no_telemetry():
    # Found: a udpin link made a peer of any address that sent one byte, and streamed it
    # telemetry forever.
    rt = _runtime()
    junk, gcs = _client(), _client()
    try:
        port = _port(rt)
        junk.sendto(b"\x00", ("127.0.0.1", port))
        gcs.sendto(_heartbeat(), ("127.0.0.1", port))
        for _ in range(50):  # 50 x 20 control periods: 4 s of simulated time
            _steps(rt, 20)
            if _wait_readable(gcs, 0.01):
                break
        _steps(rt, 250)  # one more simulated second of streams
        assert _wait_readable(gcs)  # the MAVLink peer is streamed to
        assert _drain(junk) == []  # the junk sender never is
        assert rt.transport.stats.strangers_dropped == 1
    finally:
        rt.close()
        junk.close()
        gcs.close()


def test_a_peer_whose_frames_are_not_for_a_vehicle_gets_replies_but_no_telemetry():
    # A CRC-valid frame is read (a pending peer) but only a frame the endpoint accepts confirms
    # it: a looped-back copy of our own heartbeat confirms nothing.
    rt = _runtime()
    echo = _client()
    try:
        echo.sendto(Packer(1, 1).pack(
            mav.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)), ("127.0.0.1", _port(rt)))
        _steps(rt, 500)
        assert _drain(echo) == []
        (link,) = rt.transport.links
        assert not rt.transport.confirmed(link)
    finally:
        rt.close()
        echo.close()


def test_thirty_restarted_clients_each_get_heartbeats():
    # Found: udpin kept 16 peers and never forgot one, so the 17th restart of a pymavlink script
    # got no heartbeat until the vehicle restarted. Each "restart" here is a new socket (a new
    # port); between two, the transport's clock moves 3 s (a script's start-up time).
    rt = _runtime()
    clock = ManualClock()
    rt.transport.clock = clock
    try:
        port = _port(rt)
        for i in range(30):
            clock.t += 3.0
            c = _client()
            try:
                c.sendto(_heartbeat(), ("127.0.0.1", port))
                got_heartbeat = False
                for _ in range(60):  # up to 60 x 25 control periods = 6 s simulated
                    _steps(rt, 25)
                    if _wait_readable(c, 0.01):
                        msgs = [m for d in _drain(c) for m in parse_datagram(d)[0]]
                        if any(m.get_type() == "HEARTBEAT" for m in msgs):
                            got_heartbeat = True
                            break
                assert got_heartbeat, f"restart {i + 1} got no heartbeat"
            finally:
                c.close()
        assert len(rt.transport.links) <= 16
        assert rt.transport.stats.peers_refused == 0
    finally:
        rt.close()


def test_peers_expire_after_net_peer_timeout_of_silence():
    clock = ManualClock()
    with Transport(["udpin:127.0.0.1:0"], clock=clock, peer_timeout_s=10.0) as t:
        port = t.local_addresses()[0][1][1]
        c = _client()
        try:
            c.sendto(_heartbeat(), ("127.0.0.1", port))
            ((link, _),) = _recv_until(t, 1)
            t.confirm(link)
            t.send(None, b"telemetry")
            assert _wait_readable(c) and _drain(c) == [b"telemetry"]
            clock.t += 10.5
            t.recv_all()
            assert link not in t.links and t.stats.peers_expired == 1
            t.send(None, b"telemetry")
            assert not _wait_readable(c, 0.2)  # forgotten: no more telemetry
            c.sendto(_heartbeat(), ("127.0.0.1", port))  # back: a new link
            ((again, _),) = _recv_until(t, 1)
            assert again != link
        finally:
            c.close()


def test_the_peer_cap_is_a_parameter_and_a_refused_peer_is_logged_once(caplog):
    rt = _runtime(NET_PEER_MAX=2)
    clock = ManualClock()
    rt.transport.clock = clock
    clients = [_client() for _ in range(3)]
    try:
        assert rt.transport.max_peers == 2
        port = _port(rt)
        def heartbeats(senders, expected_rx):
            clock.t += 1.0
            for c in senders:
                c.sendto(_heartbeat(), ("127.0.0.1", port))
            end = time.monotonic() + DEADLINE_S
            while rt.endpoint.stats.rx_datagrams < expected_rx and time.monotonic() < end:
                _steps(rt, 1)
            _steps(rt, 5)

        heartbeats(clients[:2], 2)  # two ground stations connect
        with caplog.at_level(logging.WARNING, logger="cvpp_sitl.sim.transport"):
            for i in range(5):  # a third arrives; all three send a heartbeat a second: all live
                heartbeats(clients, 2 * (i + 2))
        refusals = [r for r in caplog.records if "refused" in r.getMessage()]
        assert len(refusals) == 1, [r.getMessage() for r in refusals]
        assert "NET_PEER_MAX" in refusals[0].getMessage()
        assert rt.transport.stats.peers_refused == 5
        assert len(rt.transport.links) == 2
        # PARAM_SET NET_PEER_MAX 3: the third gets in at its next heartbeat
        rt.feed(Packer(255, 190).pack(mav.MAVLink_param_set_message(
            1, 1, b"NET_PEER_MAX", 3.0, mav.MAV_PARAM_TYPE_INT32)), link_id=-1)
        assert rt.transport.max_peers == 3
        clients[2].sendto(_heartbeat(), ("127.0.0.1", port))
        end = time.monotonic() + DEADLINE_S
        while len(rt.transport.links) < 3 and time.monotonic() < end:
            _steps(rt, 1)
        assert len(rt.transport.links) == 3
    finally:
        rt.close()
        for c in clients:
            c.close()


def test_tcp_clients_are_capped_and_the_refused_one_sees_a_closed_connection():
    with Transport(["tcpin:127.0.0.1:0"], max_tcp_clients=2) as t:
        port = t.local_addresses()[0][1][1]
        conns = [socket.create_connection(("127.0.0.1", port), timeout=DEADLINE_S)
                 for _ in range(3)]
        try:
            end = time.monotonic() + DEADLINE_S
            while t.stats.tcp_refused < 1 and time.monotonic() < end:
                t.recv_all()
                time.sleep(0.002)
            assert len(t.links) == 2 and t.stats.tcp_refused == 1
            conns[2].settimeout(DEADLINE_S)
            assert conns[2].recv(100) == b""  # closed by the vehicle
        finally:
            for c in conns:
                c.close()


def test_tcp_clients_beyond_the_default_cap_are_closed():
    # Found: no cap on TCP clients. The default NET_TCP_MAX is 8: the ninth is closed at once.
    with Transport(["tcpin:127.0.0.1:0"]) as t:
        port = t.local_addresses()[0][1][1]
        conns = [socket.create_connection(("127.0.0.1", port), timeout=DEADLINE_S)
                 for _ in range(9)]
        try:
            end = time.monotonic() + DEADLINE_S
            while time.monotonic() < end and len(t.links) < 9:
                t.recv_all()
                if select.select([conns[8]], [], [], 0.002)[0]:  # closed by the vehicle
                    break
            assert len(t.links) == 8
            assert conns[8].recv(100) == b""
        finally:
            for c in conns:
                c.close()


# --- item 6: fairness ----------------------------------------------------------------------------


def test_one_flooding_udp_peer_is_read_within_a_budget_and_others_still_get_through():
    # Found: one recv_all() read up to 1000 datagrams per socket, all of them processed.
    with Transport(["udpin:127.0.0.1:0"]) as t:
        port = t.local_addresses()[0][1][1]
        flood, other = _client(), _client()
        try:
            flood.sendto(_heartbeat(1), ("127.0.0.1", port))
            other.sendto(_heartbeat(2), ("127.0.0.1", port))
            first = _recv_until(t, 2)
            links = {d: lk for lk, d in first}
            flood_link, other_link = links[_heartbeat(1)], links[_heartbeat(2)]
            n = 200  # below READ_PER_SOCKET: a flood the kernel buffer holds whole
            for _ in range(n):
                flood.sendto(_heartbeat(1), ("127.0.0.1", port))
            other.sendto(_heartbeat(2), ("127.0.0.1", port))
            time.sleep(0.05)  # let loopback deliver (not a timing assertion)
            got = t.recv_all()
            per_link = {lk: sum(1 for g, _ in got if g == lk) for lk, _ in got}
            # the other peer's datagram is delivered now, the flood's a budget (32) at a time
            assert per_link[other_link] == 1 and per_link[flood_link] <= 32, per_link  # was 200
            assert per_link == {flood_link: t.budget_per_link, other_link: 1}
            delivered = t.budget_per_link
            while delivered < n:  # the flood's rest follows, a budget per call
                got = t.recv_all()
                assert 0 < len(got) <= t.budget_per_link
                delivered += len(got)
            assert delivered == n
        finally:
            flood.close()
            other.close()


def test_a_tcp_client_sending_junk_at_full_rate_is_read_within_a_budget():
    # Found: one TCP client sending junk at full rate starved the loop (10 s without a
    # heartbeat): each recv_all() read up to 1000 x 64 KB from it and scanned it byte by byte.
    with Transport(["tcpin:127.0.0.1:0"]) as t:
        port = t.local_addresses()[0][1][1]
        client = socket.create_connection(("127.0.0.1", port), timeout=DEADLINE_S)
        stop = threading.Event()

        def spew():
            junk = bytes(range(256)) * 256  # 64 KB, magic bytes included
            while not stop.is_set():
                try:
                    client.sendall(junk)
                except OSError:
                    return

        thread = threading.Thread(target=spew, daemon=True)
        try:
            end = time.monotonic() + DEADLINE_S
            while not t.links and time.monotonic() < end:
                t.recv_all()
            thread.start()
            time.sleep(0.1)  # the kernel's buffers fill (not a timing assertion)
            for _ in range(20):
                before = t.stats.bytes_in
                t.recv_all()
                # a fixed bound, not tr.TCP_READ_BYTES (4 KB), so that the old code, which read
                # whatever the kernel held, fails here rather than on a missing name
                assert t.stats.bytes_in - before <= 64 * 1024
            assert t.stats.tcp_junk_bytes > 0
        finally:
            stop.set()
            client.close()
            thread.join(timeout=5)


@pytest.mark.parametrize("kind", ["udp", "tcp"])
def test_the_loop_keeps_heartbeating_and_answering_under_a_junk_flood(kind):
    """A whole vehicle (no pacing): with a junk flood on one link, a ground station on another
    gets every COMMAND_ACK and a heartbeat every simulated second. The ground station has a
    socket of its own: on the flooded one the kernel itself drops datagrams when its buffer
    overflows, whatever the vehicle does (the whole suite under load once lost one there)."""
    rt = Runtime(RunConfig(links=("udpin:127.0.0.1:0", "tcpin:127.0.0.1:0",
                                  "udpin:127.0.0.1:0"), speedup=0.0))
    rt.open()
    udp_port = int(rt.bound_links()[0].rsplit(":", 1)[1])
    tcp_port = int(rt.bound_links()[1].rsplit(":", 1)[1])
    gcs_port = int(rt.bound_links()[2].rsplit(":", 1)[1])
    stop = threading.Event()
    gcs = _client()
    if kind == "tcp":
        flooder = socket.create_connection(("127.0.0.1", tcp_port), timeout=DEADLINE_S)

        def spew():
            junk = bytes(range(256)) * 64
            while not stop.is_set():
                try:
                    flooder.sendall(junk)
                except OSError:
                    return
    else:
        flooder = _client()
        flooder.sendto(_heartbeat(3), ("127.0.0.1", udp_port))  # a peer, then junk

        def spew():
            junk = bytes(range(256)) * 4
            while not stop.is_set():
                try:
                    flooder.sendto(junk, ("127.0.0.1", udp_port))
                except BlockingIOError:
                    time.sleep(0)
                except OSError:
                    return

    thread = threading.Thread(target=spew, daemon=True)
    try:
        thread.start()
        gcs.sendto(_heartbeat(), ("127.0.0.1", gcs_port))
        packer = Packer(255, 190)
        acks, beats = 0, 0
        for _ in range(5):  # five commands, one per simulated second
            gcs.sendto(packer.pack(mav.MAVLink_command_long_message(
                1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                0, 0, 0, 0, 0, 0)), ("127.0.0.1", gcs_port))
            for _ in range(250):
                rt.step()
                for m in (m for d in _drain(gcs) for m in parse_datagram(d)[0]):
                    acks += m.get_type() == "COMMAND_ACK" and m.target_system == 255
                    beats += m.get_type() == "HEARTBEAT"
        assert acks == 5
        assert beats >= 4
        assert rt.transport.stats.bytes_in > 0
    finally:
        stop.set()
        flooder.close()
        thread.join(timeout=5)
        rt.close()
        gcs.close()
