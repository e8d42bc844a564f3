"""End to end: MAVProxy 1.8, driven headless through its stdin, flies the square mission.

The vehicle runs in-process at speedup 20 (the public ``cvpp_sitl.testing`` harness) on a free
loopback port; ``mavproxy.py --master=udpout:...`` runs in the test's ``tmp_path``. What a user
types: ``mode GUIDED``, ``arm throttle``, ``takeoff 5``, ``wp load missions/square.waypoints``,
``mode AUTO``. Checked against the simulation's true state (sampled in the runtime thread, every
20 ms of simulated time) and against what MAVProxy prints: parameters fetched by
PARAM_REQUEST_LIST after the FTP NAK, every command ACCEPTED, the upload acknowledged, the track
within 1 m of the square, the landing within 0.5 m of home, disarmed, and none of the cosmetic
warnings of docs/clients.md ("fence breach", "Arming checks disabled").
"""

from __future__ import annotations

import math
import re
import threading
from collections import Counter
from pathlib import Path

import pytest
from mavproxy_driver import MavProxy, find_mavproxy

from cvpp_sitl.testing import sitl, wait_until

pytestmark = pytest.mark.e2e

MAVPROXY = find_mavproxy()
MISSION = Path(__file__).resolve().parent.parent / "missions" / "square.waypoints"

# The square of missions/README.md, (East, North) metres around home: A B C D A.
SQUARE_EN_M = [(0.0, 0.0), (0.0, 10.0), (10.0, 10.0), (10.0, 0.0), (0.0, 0.0)]

# Wall-clock bounds (generous: a shared 2-core machine). Never asserted as timings, only there
# so the test ends by itself; at speedup 20 the whole flight takes about 6 s of wall time.
PARAMS_WALL_S = 30.0
ACK_WALL_S = 15.0
CLIMB_WALL_S = 40.0
UPLOAD_WALL_S = 30.0
MISSION_WALL_S = 90.0

_FTP_NAK = 129


def distance_to_polyline(x: float, y: float, points: list[tuple[float, float]]) -> float:
    """Shortest distance [m] from (x, y) to the polyline through ``points``."""
    best = math.inf
    for (ax, ay), (bx, by) in zip(points, points[1:], strict=False):
        dx, dy = bx - ax, by - ay
        seg2 = dx * dx + dy * dy
        t = 0.0 if seg2 == 0.0 else min(1.0, max(0.0, ((x - ax) * dx + (y - ay) * dy) / seg2))
        best = min(best, math.hypot(x - (ax + t * dx), y - (ay + t * dy)))
    return best


def test_distance_to_polyline():
    assert distance_to_polyline(5.0, 10.0, SQUARE_EN_M) == pytest.approx(0.0)
    assert distance_to_polyline(5.0, 5.0, SQUARE_EN_M) == pytest.approx(5.0)
    assert distance_to_polyline(-1.0, 11.0, SQUARE_EN_M) == pytest.approx(math.sqrt(2.0))
    assert distance_to_polyline(3.0, -4.0, [(0.0, 0.0), (0.0, 0.0)]) == pytest.approx(5.0)


class WireProbe:
    """Counts what goes on the wire and samples the true state, in the runtime thread.

    ``install`` makes it the endpoint's ``on_message`` hook and wraps the vehicle's
    ``control_step``, so a sample is taken right after a step: one consistent state.
    ``track`` holds (now_us, x East, y North, z Up) every ``sample_us`` of simulated time.
    """

    def __init__(self, runtime, sample_us: int = 20_000) -> None:
        self.runtime = runtime
        self.sample_us = sample_us
        self.track: list[tuple[int, float, float, float]] = []
        self.events: list[tuple[str, int]] = []  # ("ftp_nak" | "param_list", now_us), in order
        self.ftp_in = 0
        self.commands_in: Counter[int] = Counter()
        self.acks_out: Counter[int] = Counter()
        self.ack_results: list[tuple[int, int]] = []  # (command, result) of every ACK sent
        self._next_sample_us = 0
        self._lock = threading.Lock()

    def __call__(self, direction, link_id, now_us, raw, msg) -> None:
        kind = msg.get_type()
        with self._lock:
            if direction == "in":
                if kind == "FILE_TRANSFER_PROTOCOL":
                    self.ftp_in += 1
                elif kind == "PARAM_REQUEST_LIST":
                    self.events.append(("param_list", now_us))
                elif kind in ("COMMAND_LONG", "COMMAND_INT"):
                    self.commands_in[msg.command] += 1
                return
            if kind == "FILE_TRANSFER_PROTOCOL" and msg.payload[3] == _FTP_NAK:
                self.events.append(("ftp_nak", now_us))
            elif kind == "COMMAND_ACK":
                self.acks_out[msg.command] += 1
                self.ack_results.append((msg.command, msg.result))

    def install(self) -> None:
        vehicle = self.runtime.vehicle
        step = vehicle.control_step

        def sampled_step() -> None:
            step()
            now_us = vehicle.now_us
            if now_us >= self._next_sample_us:
                x, y, z = (float(v) for v in vehicle.plant.state[:3])
                with self._lock:
                    self.track.append((now_us, x, y, z))
                self._next_sample_us = now_us + self.sample_us

        vehicle.control_step = sampled_step
        self.runtime.endpoint.on_message = self  # no recorder (log none): nothing to chain

    def snapshot_track(self) -> list[tuple[int, float, float, float]]:
        with self._lock:
            return list(self.track)


def _command(mp: MavProxy, line: str, ack_name: str) -> None:
    """Send a MAVProxy command and wait for its COMMAND_ACK line; assert ACCEPTED."""
    start = len(mp.snapshot())
    mp.send(line)
    m = mp.wait_for(rf"Got COMMAND_ACK: {ack_name}: (\w+)", ACK_WALL_S, start=start)
    assert m.group(1) == "ACCEPTED", f"{line!r}: {m.group(0)}\n{mp.tail()}"


@pytest.mark.skipif(
    MAVPROXY is None, reason="mavproxy.py (MAVProxy 1.8, a test dependency) is not installed"
)
def test_mavproxy_flies_the_square_mission(tmp_path):
    # DISARM_DELAY 60 s: ArduCopter disarms after 10 s armed on the ground, which at speedup
    # 20 is half a second of wall time between "arm throttle" and "takeoff 5" -- less than a
    # loaded machine may take to read one line of MAVProxy output.
    assert MISSION.is_file(), f"{MISSION} is missing"
    # SIM_GPS_ERR_H=0: the square is checked on the true track to decimetres; the GPS's
    # wandering error (1.7 m by default) would move it whole (docs/sensors.md)
    with sitl(speedup=20, args=["--param", "DISARM_DELAY=60", "--param",
                                "SIM_GPS_ERR_H=0"]) as vehicle:
        rt = vehicle.runtime
        probe = WireProbe(rt)
        probe.install()
        home_x, home_y, _ = (float(v) for v in rt.vehicle.plant.state[:3])
        assert math.hypot(home_x, home_y) < 0.01  # the world frame is around home

        with MavProxy.start(vehicle.connection, tmp_path / "mavproxy") as mp:
            # --- parameters: FTP first, NAKed, then PARAM_REQUEST_LIST -------------------
            m = mp.wait_for(r"Received (\d+) parameters", PARAMS_WALL_S)
            assert int(m.group(1)) == len(rt.params)
            assert probe.ftp_in >= 1, "MAVProxy did not try FTP first (docs/clients.md)"
            kinds = [k for k, _ in probe.events]
            assert "ftp_nak" in kinds and "param_list" in kinds, kinds
            assert kinds.index("ftp_nak") < kinds.index("param_list"), kinds

            # --- GUIDED, arm, take off to 5 m ------------------------------------------
            _command(mp, "mode GUIDED", "DO_SET_MODE")
            start = len(mp.snapshot())
            _command(mp, "arm throttle", "COMPONENT_ARM_DISARM")
            assert rt.vehicle.commander.armed
            mp.wait_for(r"\bARMED\b", ACK_WALL_S, start=start)  # the armed HEARTBEAT, as a
            # user waits for it (else MAVProxy warns "Vehicle is DISARMED" on takeoff)
            _command(mp, "takeoff 5", "NAV_TAKEOFF")
            assert wait_until(lambda: rt.vehicle.plant.state[2] > 4.8, CLIMB_WALL_S), (
                f"no climb to 5 m: state {rt.vehicle.plant.state[:3]}\n{mp.tail()}"
            )
            assert rt.vehicle.plant.state[2] < 5.5

            # --- upload the square -----------------------------------------------------
            start = len(mp.snapshot())
            mp.send(f"wp load {MISSION}")
            m = mp.wait_for(r"Sent all (\d+) waypoints", UPLOAD_WALL_S, start=start)
            assert int(m.group(1)) == 8  # home row 0 and the 7 items
            m = mp.wait_for(r"Got MISSION_ACK: (\w+): (\w+)", UPLOAD_WALL_S, start=start)
            assert m.groups() == ("TYPE_MISSION", "ACCEPTED"), m.group(0)
            assert rt.endpoint.mission.total == 7

            # --- AUTO: fly the square, land, disarm ------------------------------------
            start = len(mp.snapshot())
            _command(mp, "mode AUTO", "DO_SET_MODE")
            commander, plant = rt.vehicle.commander, rt.vehicle.plant
            assert wait_until(
                lambda: not commander.armed and plant.on_ground, MISSION_WALL_S, interval_s=0.1
            ), (
                f"mission not finished: armed {commander.armed}, mode {commander.mode}, "
                f"state {plant.state[:3]}\n{mp.tail()}"
            )
            mp.wait_for(r"\bDISARMED\b", ACK_WALL_S, start=start)  # MAVProxy saw it too
            assert mp.matches(r"AP: Landed: disarming", start=start)
            output = mp.snapshot()
        # MAVProxy is stopped here (EOF, SIGTERM, SIGKILL) whatever happened above.

        x, y, _ = (float(v) for v in rt.vehicle.plant.state[:3])
        assert math.hypot(x - home_x, y - home_y) < 0.5
        assert not rt.vehicle.commander.armed and rt.vehicle.plant.on_ground

    text = "\n".join(output)
    track = probe.snapshot_track()
    worst = max(distance_to_polyline(x, y, SQUARE_EN_M) for _, x, y, _ in track)
    print(
        f"MAVProxy output:\n{text}\ncommands in {dict(probe.commands_in)}, ACKs out "
        f"{dict(probe.acks_out)}, FTP requests {probe.ftp_in}, {len(track)} samples over "
        f"{(track[-1][0] - track[0][0]) / 1e6:.1f} s simulated, worst distance {worst:.3f} m"
    )
    # every ACK MAVProxy printed says ACCEPTED, and the vehicle answered every command once
    acks = re.findall(r"Got COMMAND_ACK: (\w+): (\w+)", text)
    assert len(acks) >= 4 and all(res == "ACCEPTED" for _, res in acks), acks
    assert "Got MAVLink msg: COMMAND_ACK" not in text
    assert probe.commands_in and probe.acks_out == probe.commands_in, (
        probe.commands_in,
        probe.acks_out,
    )
    assert all(res == 0 for _, res in probe.ack_results), probe.ack_results
    # the cosmetic warnings of docs/clients.md, and no crash inside MAVProxy
    for bad in ("fence breach", "Arming checks disabled", "Vehicle is DISARMED", "Traceback"):
        assert bad not in text, f"MAVProxy printed {bad!r}:\n{text}"

    # the true track: near the square, through every corner, up at 5 m on the way
    assert len(track) > 1000  # > 20 s of flight at one sample per 20 ms
    assert worst < 1.0, f"track left the square by {worst:.2f} m"
    for cx, cy in SQUARE_EN_M[1:4]:
        closest = min(math.hypot(x - cx, y - cy) for _, x, y, _ in track)
        assert closest < 1.0, f"corner ({cx}, {cy}) missed by {closest:.2f} m"
    cruise = [z for _, x, y, z in track if math.hypot(x - 5.0, y - 10.0) < 1.0]
    assert cruise and all(abs(z - 5.0) < 0.5 for z in cruise), cruise[:5]

    # MAVProxy wrote nothing into its working directory (--no-state)
    assert list((tmp_path / "mavproxy" / "run").iterdir()) == []


@pytest.mark.skipif(
    MAVPROXY is None, reason="mavproxy.py (MAVProxy 1.8, a test dependency) is not installed"
)
def test_mavproxy_loads_a_fence_and_rally_points_with_the_mission_protocol(tmp_path):
    """`fence load` and `rally load` of QGC WPL 110 files (MAVProxy's fence and rally modules,
    mission_type 1 and 2): the vehicle gets the zones and the points; `fence list` reads back."""
    from cvpp_sitl.model import frames

    def row(seq, command, p1, east_m, north_m, alt_m, frame):
        lat, lon, _ = frames.enu_to_geodetic(frames.PX4_DEFAULT_HOME, (east_m, north_m, 0.0))
        return f"{seq}\t0\t{frame}\t{command}\t{p1}\t0\t0\t0\t{lat:.7f}\t{lon:.7f}\t{alt_m}\t1"

    corners = [(-40, -40), (40, -40), (40, 40), (-40, 40)]
    fence = ["QGC WPL 110", *(row(i, 5001, 4, e, n, 0, 0) for i, (e, n) in enumerate(corners)),
             row(4, 5004, 6, 15, 0, 0, 0)]
    rally = ["QGC WPL 110", row(0, 5100, 0, 10, 10, 12, 3), row(1, 5100, 0, -20, 5, 8, 3)]
    (tmp_path / "fence.txt").write_text("\n".join(fence) + "\n")
    (tmp_path / "rally.txt").write_text("\n".join(rally) + "\n")
    with sitl(speedup=10) as vehicle:
        safety = vehicle.runtime.vehicle.commander.safety
        with MavProxy.start(vehicle.connection, tmp_path / "mavproxy") as mp:
            mp.wait_for(r"Received \d+ parameters", PARAMS_WALL_S)
            start = len(mp.snapshot())
            mp.send(f"fence load {tmp_path / 'fence.txt'}")
            mp.wait_for(r"Loaded 5 fence items in", UPLOAD_WALL_S, start=start)
            assert wait_until(lambda: len(safety.fence.zones) == 2, 10.0)
            start = len(mp.snapshot())
            mp.send(f"rally load {tmp_path / 'rally.txt'}")
            mp.wait_for(r"Loaded 2 rally items in", UPLOAD_WALL_S, start=start)
            assert wait_until(lambda: len(safety.rally) == 2, 10.0)
            start = len(mp.snapshot())
            mp.send("fence list")
            mp.wait_for(r"(Saved|Requesting|Fence) ", UPLOAD_WALL_S, start=start)
            # what MAVProxy printed while it worked with the vehicle, as the other tests read
            # it: once stdin closes, MAVProxy's main thread unloads its modules while its daemon
            # main_loop thread may still be handling a message (a traceback of its own shutdown,
            # seen once in a loaded suite run)
            text = "\n".join(mp.snapshot())
    zone_in, zone_out = safety.fence.zones
    assert zone_in.inclusion and not zone_out.inclusion and zone_out.radius_m == 6.0
    assert [round(p[2], 3) for p in safety.rally.enu_m] == [12.0, 8.0]
    assert "Traceback" not in text, text[max(0, text.find("Traceback") - 500):][:4000]
