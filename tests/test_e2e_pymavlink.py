"""End to end: a pymavlink script flies `cvpp-sitl run` over loopback UDP (simulated-time checks).

Parameters, a mission round trip, GUIDED setpoints, the 10 m square in AUTO, the fault injected
mid-flight, landing and disarm. The vehicle runs at speedup 20 in-process (the public
``cvpp_sitl.testing`` harness); one test starts the real ``cvpp-sitl run`` subprocess.
"""

import math
import socket
import time

import numpy as np
import pytest
from pymavlink import mavutil

from cvpp_sitl.testing import sitl, wait_until

pytestmark = pytest.mark.e2e


def connect(vehicle, timeout_s=10.0):
    gcs = mavutil.mavlink_connection(vehicle.connection, source_system=255, source_component=190)
    if hasattr(gcs, "port"):  # UDP: room for the streams while a loaded machine starves this
        # thread (the kernel's default 208 KB is ~200 datagrams, 0.2 s at 20x; STATUSTEXTs were
        # lost so in a loaded suite run)
        gcs.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                               0, 0, 0)
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if hb is not None and hb.get_srcSystem() == 1:
            gcs.target_system, gcs.target_component = 1, 1
            return gcs
    raise AssertionError("no HEARTBEAT from the vehicle")


def latest(gcs, msg_type, wait_s=0.5):
    """The newest message of a type after draining what is queued (plus ``wait_s`` more)."""
    last = None
    deadline = time.monotonic() + wait_s
    while True:
        msg = gcs.recv_match(type=msg_type, blocking=time.monotonic() < deadline, timeout=0.1)
        if msg is None and time.monotonic() >= deadline:
            return last
        last = msg or last


# The tests below check the true track (step hooks) against the commands to tens of
# centimetres. The GPS's wandering error (1.7 m by default, docs/sensors.md) would move the whole
# track by that much: it is off here; the rest of the sensor suite and the EKF fly as by default.
EXACT_GPS = ("--param", "SIM_GPS_ERR_H=0")


def arm(gcs, timeout_s=30.0):
    """Arm once the pre-arm checks pass: the navigation filter needs a couple of simulated
    seconds after boot to align (gyro calibration, first GPS fixes), as ArduPilot's EKF does;
    a ground station retries until it is ready. Returns the last COMMAND_ACK result."""
    deadline = time.monotonic() + timeout_s
    while True:
        result = command(gcs, 400, 1)
        if result == 0 or time.monotonic() > deadline:
            return result
        time.sleep(0.1)


def command(gcs, cmd, *params, timeout_s=5.0):
    """COMMAND_LONG with retransmission (confirmation 0, 1, 2, ...) as real clients do."""
    p = list(params) + [0.0] * (7 - len(params))
    deadline = time.monotonic() + timeout_s
    confirmation = 0
    while time.monotonic() < deadline:
        gcs.mav.command_long_send(1, 1, cmd, confirmation, *p)
        resend_at = time.monotonic() + 1.0
        while time.monotonic() < min(resend_at, deadline):
            ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
            if ack is not None and ack.command == cmd:
                return ack.result
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
        confirmation += 1
    raise AssertionError(f"no COMMAND_ACK for {cmd}")


def test_heartbeat_identity_and_param_round_trip():
    with sitl(speedup=20) as vehicle:
        gcs = connect(vehicle)
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert hb.type == mavutil.mavlink.MAV_TYPE_QUADROTOR
        assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        gcs.mav.param_set_send(1, 1, b"SYS_FAILURE_EN", 1, mavutil.mavlink.MAV_PARAM_TYPE_INT32)
        pv = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
        assert pv.param_id == "SYS_FAILURE_EN" and pv.param_value == 1
        gcs.mav.param_set_send(1, 1, b"SIM_STUCK_ANGLE", 5.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        pv = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
        assert pv.param_id == "SIM_STUCK_ANGLE" and pv.param_value == 0.0  # refused, unchanged
        assert vehicle.runtime.params.get("SYS_FAILURE_EN") == 1


def test_guided_takeoff_setpoint_and_land():
    with sitl(speedup=20, args=list(EXACT_GPS)) as vehicle:
        gcs = connect(vehicle)
        rt = vehicle.runtime
        assert command(gcs, 176, 1, 4) == 0  # GUIDED
        assert arm(gcs) == 0  # arm
        assert command(gcs, 22, 0, 0, 0, 0, 0, 0, 5.0) == 0  # takeoff 5 m
        assert wait_until(lambda: rt.vehicle.plant.state[2] > 4.8, 20)
        # position setpoint 5 m north, 5 m up (NED z = -5), type_mask: position only
        mask = 0b0000_1111_1111_1000
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end and abs(rt.vehicle.plant.state[1] - 5.0) > 0.2:
            gcs.mav.set_position_target_local_ned_send(0, 1, 1, 1, mask, 5.0, 0.0, -5.0,
                                                       0, 0, 0, 0, 0, 0, 0, 0)
            time.sleep(0.05)
        assert abs(rt.vehicle.plant.state[1] - 5.0) < 0.2  # north is paper +y
        lp = latest(gcs, "LOCAL_POSITION_NED")
        assert lp.x == pytest.approx(5.0, abs=0.3) and lp.z == pytest.approx(-5.0, abs=0.3)
        assert command(gcs, 21) == 0  # land
        assert wait_until(lambda: not rt.vehicle.commander.armed, 60)
        assert rt.vehicle.plant.on_ground


def test_bad_datagrams_and_values_never_reach_the_controller():
    with sitl(speedup=20) as vehicle:
        gcs = connect(vehicle)
        gcs.port.sendto(b"\xfd\x09garbage" * 3, gcs.destination_addr)
        assert command(gcs, 176, 1, 4) == 0
        assert arm(gcs) == 0
        assert command(gcs, 22, 0, 0, 0, 0, 0, 0, math.nan) != 0  # NaN altitude refused
        gcs.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0b0000_1111_1111_1000,
                                                   math.inf, 0.0, -5.0, 0, 0, 0, 0, 0, 0, 0, 0)
        time.sleep(0.3)
        state = vehicle.runtime.vehicle.plant.state
        assert all(math.isfinite(v) for v in state)
        assert command(gcs, 31337) == mavutil.mavlink.MAV_RESULT_UNSUPPORTED


def test_cvpp_sitl_run_subprocess_answers_and_stops_cleanly(tmp_path):
    log = tmp_path / "run.mcap"
    with sitl(speedup=10, subprocess_mode=True, log_path=log) as vehicle:
        gcs = connect(vehicle, timeout_s=30)
        assert command(gcs, 520, 1) == 0
        av = gcs.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=5)
        assert av.capabilities & mavutil.mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert vehicle.process.returncode == 0
    from cvpp_sitl.logs.logtools import open_log

    assert open_log(log) is not None


def upload(gcs, wire_items):
    """Plain MAVLink mission upload (MISSION_COUNT, answer each MISSION_REQUEST_INT)."""
    gcs.mav.mission_count_send(1, 1, len(wire_items), mavutil.mavlink.MAV_MISSION_TYPE_MISSION)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        msg = gcs.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"],
                             blocking=True, timeout=1)
        if msg is None:
            continue
        if msg.get_type() == "MISSION_ACK":
            return msg.type
        it = wire_items[msg.seq]
        gcs.mav.mission_item_int_send(1, 1, it.seq, it.frame, it.command, 0,
                                      int(it.autocontinue), it.param1, it.param2, it.param3,
                                      it.param4, round(it.x * 1e7), round(it.y * 1e7), it.z,
                                      mavutil.mavlink.MAV_MISSION_TYPE_MISSION)
    raise AssertionError("upload did not finish")


def download(gcs):
    gcs.mav.mission_request_list_send(1, 1, mavutil.mavlink.MAV_MISSION_TYPE_MISSION)
    count = gcs.recv_match(type="MISSION_COUNT", blocking=True, timeout=5).count
    items = []
    for seq in range(count):
        gcs.mav.mission_request_int_send(1, 1, seq, mavutil.mavlink.MAV_MISSION_TYPE_MISSION)
        items.append(gcs.recv_match(type="MISSION_ITEM_INT", blocking=True, timeout=5))
    gcs.mav.mission_ack_send(1, 1, mavutil.mavlink.MAV_MISSION_ACCEPTED,
                             mavutil.mavlink.MAV_MISSION_TYPE_MISSION)
    return items


def test_square_in_auto_with_the_fault_injected_mid_flight():
    """Mission round trip, the 10 m square in AUTO, propeller 1 stuck over MAVLink at 5 m,
    landing and disarm; the true track checked against the square (simulated-time samples)."""
    import numpy as np

    from cvpp_sitl.autopilot.mission import load_mission, path_distance_m

    mission = load_mission("missions/square.plan")
    wire = mission.to_wire_items()
    square = np.array([[0, 0], [0, 10], [10, 10], [10, 0], [0, 0]], float)
    with sitl(speedup=20, args=[*EXACT_GPS, "--param", "SYS_FAILURE_EN=1", "--param",
                                "DISARM_DELAY=60"]) as vehicle:
        gcs = connect(vehicle)
        rt = vehicle.runtime
        assert upload(gcs, wire) == mavutil.mavlink.MAV_MISSION_ACCEPTED
        got = download(gcs)
        assert [m.command for m in got[1:]] == [it.command for it in mission.items]
        assert [m.x for m in got[1:]] == [round(it.x * 1e7) for it in mission.items]
        samples = []  # one consistent true state per control period, from the loop's thread
        rt.step_hooks.append(
            lambda rt: samples.append((rt.vehicle.now_us, *rt.vehicle.plant.state[0:3])))
        assert arm(gcs) == 0  # arm
        assert command(gcs, 300) == 0  # MISSION_START (switches to AUTO)
        assert wait_until(lambda: samples and samples[-1][3] > 4.9
                          and rt.vehicle.commander.mission_seq >= 3, 60)
        t_fault_us = rt.vehicle.now_us
        assert command(gcs, 420, 102, 2, 1) == 0  # INJECT_FAILURE servo stuck, propeller 1
        assert rt.vehicle.plant.fault is not None and rt.vehicle.plant.fault.prop == 1
        assert wait_until(lambda: not rt.vehicle.commander.armed, 90)
        track = np.array(samples)
    assert rt.vehicle.plant.on_ground
    assert rt.vehicle.commander.mission_finished
    after = track[track[:, 0] >= t_fault_us]
    on_square = track[track[:, 3] > 4.0]
    assert np.max(path_distance_m(on_square[:, 1:3], square)) < 1.0
    assert 5.0 - np.min(after[after[:, 0] < t_fault_us + 5e6, 3]) < 1.0  # altitude lost < 1 m
    assert np.linalg.norm(track[-1, 1:3]) < 0.5  # landed at home


def test_reboot_keeps_simulated_time_running_and_logs_uploaded_missions(tmp_path):
    from cvpp_sitl.autopilot.mission import load_mission
    from cvpp_sitl.logs.logtools import read_log

    log = tmp_path / "reboot.mcap"
    with sitl(speedup=20, log_path=log) as vehicle:
        gcs = connect(vehicle)
        rt = vehicle.runtime
        assert upload(gcs, load_mission("missions/square.plan").to_wire_items()) == 0
        before_us = rt.vehicle.now_us
        assert command(gcs, 246, 1) == 0  # MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
        assert rt.vehicle.now_us >= before_us
        time.sleep(0.5)
    times = [m.now_us for m in read_log(log, topics=["/plant/state"])]
    assert times and all(b > a for a, b in zip(times, times[1:], strict=False))  # never back
    items = [m.data for m in read_log(log, topics=["/mission/items"])]
    assert items and len(items[0]["items"]) == 7 and items[0]["source"] == "mavlink"


def test_reposition_and_change_speed_with_the_sitl_vehicle_fixture(sitl_vehicle):
    """The public pytest fixture; DO_REPOSITION (COMMAND_INT, global frame) and DO_CHANGE_SPEED
    end to end: the vehicle goes to the new point at the new speed."""
    from cvpp_sitl.model import frames

    gcs = connect(sitl_vehicle)
    rt = sitl_vehicle.runtime
    peak = []
    rt.step_hooks.append(lambda rt: peak.append(float(np.hypot(*rt.vehicle.plant.state[3:5]))))
    assert command(gcs, 176, 1, 4) == 0
    assert arm(gcs) == 0
    assert command(gcs, 22, 0, 0, 0, 0, 0, 0, 5.0) == 0
    assert wait_until(lambda: rt.vehicle.plant.state[2] > 4.8, 30)
    assert command(gcs, 178, 1, 1.0) == 0  # DO_CHANGE_SPEED: ground speed 1 m/s
    lat, lon, _ = frames.enu_to_geodetic(frames.PX4_DEFAULT_HOME, (8.0, 0.0, 0.0))
    peak.clear()
    gcs.mav.command_int_send(1, 1, mavutil.mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 192, 0, 0,
                             -1, 1, 0, math.nan, round(lat * 1e7), round(lon * 1e7), 6.0)
    ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5,
                         condition="COMMAND_ACK.command==192")
    assert ack is not None and ack.result == 0
    # the point is where the vehicle's own estimate puts it (the fixture's GPS wanders by a
    # metre or two, docs/sensors.md); the speed below is the true one
    est = rt.vehicle.est.est
    assert wait_until(lambda: abs(est[0, 0] - 8.0) < 0.2 and abs(est[0, 2] - 6.0) < 0.2, 60)
    # flew at about the commanded 1 m/s (the shaper alone would allow 3 m/s)
    assert max(peak) < 2.0
