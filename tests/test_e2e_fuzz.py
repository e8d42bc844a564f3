"""Hostile network input against the running vehicle, over real loopback UDP.

- 20,000 seeded malformed and hostile datagrams (garbage, truncated frames, bad CRC, unknown
  messages, messages for other systems, valid messages with NaN/Inf/extreme fields, arming,
  mode changes, fault injection, half uploads): the vehicle survives, its state and the
  controller's commands stay finite, and it still answers a command within one second of
  simulated time.
- A mission upload through a proxy that drops 10 % of the datagrams each way still succeeds,
  with the vehicle's sim-time retries and the client's own.

The datagram generator is the sans-I/O fuzz's (tests/test_link_fuzz.py), here sent over sockets
to the whole vehicle (endpoint, commander, controller, plant).
"""

import math
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil
from test_link_fuzz import datagrams

from cvpp_sitl.autopilot.mission import load_mission
from cvpp_sitl.control.controller import O_PITCH, O_W0
from cvpp_sitl.link.dialect import Packer, parse_datagram
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.testing import sitl

pytestmark = pytest.mark.e2e


def _wait_ack(sock, command, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            data = sock.recv(65535)
        except TimeoutError:
            continue
        msgs, _ = parse_datagram(data)
        for m in msgs:
            if (m.get_type() == "COMMAND_ACK" and m.command == command
                    and m.target_system == 77):  # ours, not an answer to the fuzz's commands
                return m
    return None


def test_20000_hostile_datagrams_leave_the_vehicle_flying_and_answering():
    with sitl(speedup=20, args=["--param", "SYS_FAILURE_EN=1"]) as vehicle:
        rt = vehicle.runtime
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.settimeout(0.2)
        addr = ("127.0.0.1", vehicle.port)
        # A MAVLink frame first, as every sender's: a udpin socket reads nothing from an
        # address that has sent no MAVLink yet (junk from a stranger is dropped unread).
        sock.sendto(Packer(66, 66).pack(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)), addr)
        sent = 1
        for data in datagrams(seed=4242, n=20_000):
            sock.sendto(data, addr)
            sent += 1
            if sent % 50 == 0:
                # Flow control, so the OS's socket buffer never overflows: let the vehicle read.
                deadline = time.monotonic() + 10
                while (rt.endpoint.stats.rx_datagrams < sent - 25
                       and time.monotonic() < deadline):
                    time.sleep(0.002)
                state = rt.vehicle.plant.state
                assert np.all(np.isfinite(state))
                out = rt.vehicle.ctl.out[0]
                assert np.all(np.isfinite(out[O_PITCH:O_PITCH + 4])) and math.isfinite(out[O_W0])
        assert sent == 20_001
        # Still answering: one command, ACKed within 1 s of simulated time. A sender id of its
        # own (77) tells its ACK apart from the answers to the fuzz's commands.
        packer = Packer(77, 77)
        sock.setblocking(False)  # drop the telemetry that piled up while we were sending
        try:
            while sock.recv(65535):
                pass
        except BlockingIOError:
            pass
        sock.settimeout(0.2)
        # Simulated times of our command's arrival and of its ACK, seen by the endpoint itself.
        seen = {}

        def hook(direction, link_id, now_us, raw, msg):
            if direction == "in" and msg.get_srcSystem() == 77:
                seen.setdefault("in", now_us)
            elif (direction == "out" and msg.get_type() == "COMMAND_ACK"
                  and msg.target_system == 77):
                seen.setdefault("out", now_us)

        rt.endpoint.on_message = hook
        sock.sendto(packer.pack(mav.MAVLink_command_long_message(
            1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
            0, 0, 0, 0, 0, 0)), addr)
        ack = _wait_ack(sock, mav.MAV_CMD_REQUEST_MESSAGE, timeout_s=10)
        assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
        assert seen["out"] - seen["in"] < 1_000_000  # answered within 1 s of simulated time
        assert rt.endpoint.stats.rx_datagrams == 20_002  # every one of them, and ours
        assert rt.endpoint.stats.handler_errors == 0
        assert np.all(np.isfinite(rt.vehicle.plant.state))
        sock.close()


class LossyProxy:
    """UDP proxy client <-> vehicle dropping one datagram in ``every`` each way.

    The pattern is fixed (the 3rd, 13th, 23rd, ... datagram of each direction), so the loss is
    exactly 1/every and always hits both directions, whatever the threads' timing.
    """

    def __init__(self, vehicle_port: int, every: int = 10):
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.sock_client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock_client.bind(("127.0.0.1", 0))
        self.sock_vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock_vehicle.bind(("127.0.0.1", 0))
        for s in (self.sock_client, self.sock_vehicle):
            s.settimeout(0.05)
        self.port = self.sock_client.getsockname()[1]
        self.every = every
        self.client_addr = None
        self.dropped = {"up": 0, "down": 0}
        self.passed = {"up": 0, "down": 0}
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._up, daemon=True),
                         threading.Thread(target=self._down, daemon=True)]

    def _keep(self, way: str) -> bool:
        k = self.passed[way] + self.dropped[way]
        keep = k % self.every != 2
        (self.passed if keep else self.dropped)[way] += 1
        return keep

    def _up(self):
        while not self._stop.is_set():
            try:
                data, addr = self.sock_client.recvfrom(65535)
            except TimeoutError:
                continue
            self.client_addr = addr
            if self._keep("up"):
                self.sock_vehicle.sendto(data, self.vehicle)

    def _down(self):
        while not self._stop.is_set():
            try:
                data = self.sock_vehicle.recv(65535)
            except TimeoutError:
                continue
            if self.client_addr is not None and self._keep("down"):
                self.sock_client.sendto(data, self.client_addr)

    def __enter__(self):
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5)
        self.sock_client.close()
        self.sock_vehicle.close()


def upload_with_retries(gcs, items, timeout_s=60.0):
    """MISSION_COUNT / REQUEST_INT / ITEM_INT / ACK, resending on silence like a real GCS."""
    deadline = time.monotonic() + timeout_s
    count = len(items)
    last_sent = None
    gcs.mav.mission_count_send(1, 1, count, mav.MAV_MISSION_TYPE_MISSION)
    last_activity = time.monotonic()
    while time.monotonic() < deadline:
        msg = gcs.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"],
                             blocking=True, timeout=0.2)
        if msg is None:
            if time.monotonic() - last_activity > 0.5:  # silence: repeat what we said last
                if last_sent is None:
                    gcs.mav.mission_count_send(1, 1, count, mav.MAV_MISSION_TYPE_MISSION)
                else:
                    gcs.mav.send(items[last_sent])
                gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
                last_activity = time.monotonic()
            continue
        last_activity = time.monotonic()
        if msg.get_type() == "MISSION_ACK":
            if last_sent is not None:
                return msg.type
            continue
        gcs.mav.send(items[msg.seq])
        last_sent = msg.seq
    raise AssertionError("mission upload did not finish")


def test_mission_upload_survives_10_percent_loss_each_way():
    mission = load_mission("missions/square.plan")
    wire = mission.to_wire_items()
    with sitl(speedup=5) as vehicle, LossyProxy(vehicle.port, every=10) as proxy:
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{proxy.port}", source_system=255,
                                         source_component=190)
        for _ in range(40):
            gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
            if gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.25):
                break
        items = [
            mav.MAVLink_mission_item_int_message(
                1, 1, it.seq, it.frame, it.command, 1 if it.seq == 0 else 0, int(it.autocontinue),
                it.param1, it.param2, it.param3, it.param4, round(it.x * 1e7),
                round(it.y * 1e7), it.z, mav.MAV_MISSION_TYPE_MISSION)
            for it in wire
        ]
        result = upload_with_retries(gcs, items)
        assert result == mav.MAV_MISSION_ACCEPTED
        uploaded = vehicle.runtime.vehicle.commander.mission
        assert len(uploaded) == len(mission.items)
        for got, want in zip(uploaded, mission.items, strict=True):
            assert got.command == want.command
            assert got.x == pytest.approx(want.x, abs=1e-7)
            assert got.y == pytest.approx(want.y, abs=1e-7)
        assert proxy.dropped["up"] > 0 and proxy.dropped["down"] > 0
