"""Transport: URL parsing and real sockets on 127.0.0.1 free ports (udpin, udpout, tcpin)."""

from __future__ import annotations

import socket
import time

import pytest

from cvpp_sitl.link.dialect import Packer, StreamFramer, mavlink, parse_datagram
from cvpp_sitl.sim.transport import LinkUrl, Transport, parse_url

DEADLINE_S = 5.0  # a generous bound for loopback delivery; never asserted as a timing


def _frame(i: int = 0) -> bytes:
    packer = Packer(255, 190)
    packer._mav.seq = i % 256
    return packer.pack(mavlink.MAVLink_heartbeat_message(6, 8, 0, i, 4, 3))


def _recv_until(t: Transport, n: int) -> list[tuple[int, bytes]]:
    got: list[tuple[int, bytes]] = []
    end = time.monotonic() + DEADLINE_S
    while len(got) < n and time.monotonic() < end:
        got.extend(t.recv_all())
        if len(got) < n:
            time.sleep(0.002)
    return got


def _sock_recv(sock: socket.socket) -> bytes:
    sock.settimeout(DEADLINE_S)
    return sock.recv(65535)


def _port(t: Transport, i: int = 0) -> int:
    return t.local_addresses()[i][1][1]


@pytest.mark.parametrize(
    ("text", "url"),
    [
        ("udpout:127.0.0.1:14550", LinkUrl("udpout", "127.0.0.1", 14550)),
        ("udpin:0.0.0.0:14540", LinkUrl("udpin", "0.0.0.0", 14540)),
        ("udp::14550", LinkUrl("udpin", "127.0.0.1", 14550)),
        ("tcpin:localhost:5760", LinkUrl("tcpin", "localhost", 5760)),
        (" UDPOUT:127.0.0.1:1 ", LinkUrl("udpout", "127.0.0.1", 1)),
        ("udpin:127.0.0.1:0", LinkUrl("udpin", "127.0.0.1", 0)),
    ],
)
def test_parse_url(text, url):
    assert parse_url(text) == url


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("udpout:127.0.0.1", "KIND:HOST:PORT"),
        ("serial:/dev/ttyUSB0:57600", "unknown kind"),
        ("udpout:127.0.0.1:abc", "not a number"),
        ("udpout:127.0.0.1:0", "1..65535"),
        ("udpin:127.0.0.1:70000", "0..65535"),
        ("tcpin:bad host:5760", "not an IPv4"),
        ("udpin:300.1.1.1:5", "not an IPv4"),
        ("", "KIND:HOST:PORT"),
    ],
)
def test_bad_urls_are_value_errors_with_a_sentence(text, message):
    with pytest.raises(ValueError, match=message):
        parse_url(text)
    with pytest.raises(ValueError):
        Transport([text])


def test_udpin_answers_each_peer():
    with Transport(["udpin:127.0.0.1:0"]) as t:
        port = _port(t)
        a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            a.sendto(_frame(1), ("127.0.0.1", port))
            b.sendto(_frame(2), ("127.0.0.1", port))
            got = _recv_until(t, 2)
            assert sorted(d for _, d in got) == sorted([_frame(1), _frame(2)])
            links = {data: link for link, data in got}
            link_a, link_b = links[_frame(1)], links[_frame(2)]
            assert link_a != link_b
            assert t.links[link_a].remote[1] == a.getsockname()[1]
            t.send(link_b, b"only-b")  # a reply reaches a pending peer
            assert _sock_recv(b) == b"only-b"
            t.confirm(link_a)  # the endpoint accepted their frames: telemetry from now on
            t.confirm(link_b)
            t.send(None, b"everyone")
            assert _sock_recv(a) == b"everyone" and _sock_recv(b) == b"everyone"
            a.sendto(_frame(3), ("127.0.0.1", port))  # the same peer keeps its link
            assert _recv_until(t, 1) == [(link_a, _frame(3))]
        finally:
            a.close()
            b.close()


def test_udpout_sends_and_reads_replies():
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    try:
        with Transport([f"udpout:127.0.0.1:{gcs.getsockname()[1]}"]) as t:
            (link,) = t.links
            t.send(None, _frame(5))
            gcs.settimeout(DEADLINE_S)
            data, vehicle_addr = gcs.recvfrom(65535)
            assert data == _frame(5)
            assert vehicle_addr[0] == "127.0.0.1"  # bound to loopback
            gcs.sendto(_frame(6), vehicle_addr)
            assert _recv_until(t, 1) == [(link, _frame(6))]
    finally:
        gcs.close()


def test_udpout_with_nobody_listening_never_raises_and_counts():
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # a free port nobody listens on
    with Transport([f"udpout:127.0.0.1:{port}"]) as t:
        end = time.monotonic() + DEADLINE_S
        while time.monotonic() < end:
            t.send(None, _frame())
            t.recv_all()
            if t.stats.send_errors + t.stats.recv_errors > 0:
                break
            time.sleep(0.002)
        assert t.stats.send_errors + t.stats.recv_errors > 0


def test_tcpin_splits_the_stream_into_frames():
    with Transport(["tcpin:127.0.0.1:0"]) as t:
        client = socket.create_connection(("127.0.0.1", _port(t)), timeout=DEADLINE_S)
        try:
            f1, f2, f3 = _frame(1), _frame(2), _frame(3)
            client.sendall(f1 + b"\x00junk\xfd" + f2 + f3[:5])
            got = _recv_until(t, 2)
            assert [d for _, d in got] == [f1, f2]
            client.sendall(f3[5:])
            rest = _recv_until(t, 1)
            assert [d for _, d in rest] == [f3]
            (link,) = {lk for lk, _ in got + rest}
            t.send(link, f1)
            t.send(None, f2)
            buf = b""
            client.settimeout(DEADLINE_S)
            while len(buf) < len(f1 + f2):
                buf += client.recv(65535)
            assert buf == f1 + f2
            assert t.stats.tcp_junk_bytes >= 5
        finally:
            client.close()
        end = time.monotonic() + DEADLINE_S
        while t.links and time.monotonic() < end:
            t.recv_all()
            time.sleep(0.002)
        assert t.links == {} and t.stats.tcp_dropped == 1


def test_tcpin_serves_several_clients():
    with Transport(["tcpin:127.0.0.1:0"]) as t:
        port = _port(t)
        clients = [
            socket.create_connection(("127.0.0.1", port), timeout=DEADLINE_S) for _ in range(3)
        ]
        try:
            for i, c in enumerate(clients):
                c.sendall(_frame(i))
            got = _recv_until(t, 3)
            assert len({link for link, _ in got}) == 3
        finally:
            for c in clients:
                c.close()


def test_an_endpoint_round_trip_over_udp():
    """The MAVLink endpoint behind a udpin transport answers a pymavlink-codec GCS."""
    from cvpp_sitl.autopilot.paramstore import ParamStore
    from cvpp_sitl.autopilot.snapshot import VehicleSnapshot
    from cvpp_sitl.link import MavlinkEndpoint

    ep = MavlinkEndpoint(ParamStore())
    with Transport(["udpin:127.0.0.1:0"]) as t:
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            cmd = mavlink.MAVLink_command_long_message(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
            gcs.sendto(Packer(255, 190).pack(cmd), ("127.0.0.1", _port(t)))
            for link, data in _recv_until(t, 1):
                ep.receive(data, link, now_us=0)
            for link, data in ep.poll(VehicleSnapshot(now_us=0)):
                t.send(link, data)
            gcs.settimeout(DEADLINE_S)
            seen = set()
            while "COMMAND_ACK" not in seen:
                msgs, _ = parse_datagram(gcs.recv(65535))
                seen.update(m.get_type() for m in msgs)
            assert "HEARTBEAT" in seen or "COMMAND_ACK" in seen
        finally:
            gcs.close()


def test_port_in_use_is_an_oserror_naming_the_url():
    with Transport(["udpin:127.0.0.1:0"]) as t:
        port = _port(t)
        with pytest.raises(OSError, match=f"udpin:127.0.0.1:{port}"):
            Transport([f"udpin:127.0.0.1:{port}"])


def test_stream_framer_resyncs_and_bounds_its_buffer():
    f = StreamFramer(max_buffer=1000)
    frames = [_frame(i) for i in range(5)]
    stream = b"".join(frames)
    out = []
    for i in range(0, len(stream), 7):  # byte-wise chunks
        out.extend(f.feed(stream[i : i + 7]))
    assert out == frames
    bad = bytearray(_frame(9))
    bad[-1] ^= 0xFF  # bad CRC: skipped, the next frame still comes out
    assert f.feed(bytes(bad) + frames[0]) == [frames[0]]
    assert f.feed(b"\xfd\xff" + b"\x00" * 2000) == []  # a huge bogus frame: dropped
    assert f.feed(frames[1]) == [frames[1]]
