"""End to end: geofence, rally points and the battery over MAVLink (pymavlink, in-process vehicle).

- a fence breach in flight triggers FENCE_ACTION (RTL): announced by STATUSTEXT, SYS_STATUS
  geofence health and FENCE_STATUS; the vehicle returns and lands at home;
- rally points uploaded with the mission protocol (mission_type 2); the battery failsafe's RTL
  goes to the nearest one and lands there; BATTERY_STATUS falls as the vehicle flies;
- DO_FENCE_ENABLE keeps FENCE_ENABLE in step.

The vehicle runs at speedup 20; assertions are on the vehicle's answers and on the simulated
truth (x East, y North, z Up [m] around home).
"""

import math

import numpy as np
import pytest
from pymavlink import mavutil
from test_e2e_pymavlink import arm, command, connect

from cvpp_sitl.logs.logtools import read_log
from cvpp_sitl.model import frames
from cvpp_sitl.testing import sitl, wait_until

pytestmark = pytest.mark.e2e
mavlink = mavutil.mavlink
HOME = frames.PX4_DEFAULT_HOME
EXACT_GPS = ("--param", "SIM_GPS_ERR_H=0")


def sent(log, *names):
    """(simulated time [us], decoded fields) of every message of ``names`` the vehicle sent,
    from its flight log (a test's UDP socket may drop datagrams while it is not reading)."""
    out = []
    for m in read_log(log, topics=["/mavlink/out"]):
        if m.data["name"] in names:
            out.append((m.now_us, m.data["name"], m.data["fields"]))
    return out


def texts(log):
    return [f["text"] for _, _, f in sent(log, "STATUSTEXT")]


def reposition(gcs, east_m, north_m, alt_m, speed_m_s):
    lat, lon, _ = frames.enu_to_geodetic(HOME, (east_m, north_m, 0.0))
    gcs.mav.command_int_send(1, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 192, 0, 0,
                             speed_m_s, 1, 0, math.nan, round(lat * 1e7), round(lon * 1e7),
                             alt_m)


def take_off(gcs, rt, alt_m=5.0):
    assert command(gcs, 176, 1, 4) == 0  # GUIDED
    assert arm(gcs) == 0  # once the pre-arm checks pass (the EKF aligns in 1.3 s)
    assert command(gcs, 22, 0, 0, 0, 0, 0, 0, alt_m) == 0
    assert wait_until(lambda: rt.vehicle.plant.state[2] > alt_m - 0.2, 30)


def upload(gcs, items, mission_type):
    gcs.mav.mission_count_send(1, 1, len(items), mission_type)
    while True:
        msg = gcs.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"],
                             blocking=True, timeout=5)
        assert msg is not None, "the vehicle stopped answering the upload"
        if msg.get_type() == "MISSION_ACK":
            return msg.type
        gcs.mav.send(items[msg.seq])


def test_fence_breach_in_flight_triggers_rtl_and_do_fence_enable(tmp_path):
    args = ["--param", "FENCE_TYPE=2", "--param", "FENCE_RADIUS=30", "--param",
            "RTL_LOIT_TIME=0", "--param", "DISARM_DELAY=0", "--param", "RTL_ALT=500"]
    log = tmp_path / "fence.mcap"
    # SIM_GPS_ERR_H=0: positions are checked on the true track to decimetres; the GPS's
    # wandering error (1.7 m by default, docs/sensors.md) would move it whole
    with sitl(speedup=20, args=[*args, *EXACT_GPS], log_path=log) as vehicle:
        gcs = connect(vehicle)
        rt = vehicle.runtime
        assert command(gcs, mavlink.MAV_CMD_DO_FENCE_ENABLE, 1) == 0
        gcs.mav.param_request_read_send(1, 1, b"FENCE_ENABLE", -1)
        pv = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=5,
                            condition="PARAM_VALUE.param_id=='FENCE_ENABLE'")
        assert pv is not None and pv.param_value == 1.0 and rt.params.get("FENCE_ENABLE") == 1
        samples = []
        rt.step_hooks.append(lambda rt: samples.append(rt.vehicle.plant.state[0:3].copy()))
        take_off(gcs, rt)
        reposition(gcs, 45.0, 0.0, 5.0, 4.0)  # beyond the 30 m circle
        assert wait_until(lambda: rt.vehicle.commander.mode.name == "RTL", 30)
        breach_us = rt.vehicle.now_us
        assert wait_until(lambda: not rt.vehicle.commander.armed, 60)
        track = np.array(samples)
    assert np.max(np.hypot(track[:, 0], track[:, 1])) < 34.0  # stopped soon after the breach
    assert np.hypot(*track[-1, :2]) < 0.6 and rt.vehicle.plant.on_ground  # landed at home
    said = texts(log)
    assert said.count("Fence breached: circle; RTL") == 1 and "Fence breach cleared" in said
    status = [(t, f) for t, _, f in sent(log, "FENCE_STATUS") if t >= breach_us]
    assert status[0][1]["breach_status"] == 1 and status[0][1]["breach_count"] == 1
    assert status[0][1]["breach_type"] == mavlink.FENCE_BREACH_BOUNDARY
    sys_status = [f for t, _, f in sent(log, "SYS_STATUS") if t >= breach_us][0]
    assert sys_status["onboard_control_sensors_enabled"] & mavlink.MAV_SYS_STATUS_GEOFENCE
    assert not sys_status["onboard_control_sensors_health"] & mavlink.MAV_SYS_STATUS_GEOFENCE


def test_battery_failsafe_rtl_goes_to_the_nearest_rally_point_and_battery_status_falls(tmp_path):
    # a small pack: at hover (about 5.4 A) the low-capacity failsafe comes within seconds
    args = ["--param", "SIM_BATT_CAP_AH=0.1", "--param", "BATT_CAPACITY=100", "--param",
            "BATT_LOW_MAH=70", "--param", "BATT_FS_LOW_ACT=2", "--param", "RTL_LOIT_TIME=0",
            "--param", "DISARM_DELAY=0", "--param", "RALLY_LIMIT_KM=0"]
    log = tmp_path / "rally.mcap"
    # SIM_GPS_ERR_H=0: positions are checked on the true track to decimetres; the GPS's
    # wandering error (1.7 m by default, docs/sensors.md) would move it whole
    with sitl(speedup=20, args=[*args, *EXACT_GPS], log_path=log) as vehicle:
        gcs = connect(vehicle)
        rt = vehicle.runtime
        points = [(12.0, 0.0), (-15.0, 25.0)]  # east, north [m]
        items = []
        for seq, (e, n) in enumerate(points):
            lat, lon, _ = frames.enu_to_geodetic(HOME, (e, n, 0.0))
            items.append(gcs.mav.mission_item_int_encode(
                1, 1, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                mavlink.MAV_CMD_NAV_RALLY_POINT, 0, 1, 0, 0, 0, 0, round(lat * 1e7),
                round(lon * 1e7), 6.0, mavlink.MAV_MISSION_TYPE_RALLY))
        assert upload(gcs, items, mavlink.MAV_MISSION_TYPE_RALLY) == mavlink.MAV_MISSION_ACCEPTED
        take_off(gcs, rt, alt_m=4.0)
        reposition(gcs, 8.0, 3.0, 4.0, 3.0)  # nearer the first rally point than home
        assert wait_until(lambda: rt.vehicle.commander.mode.name == "RTL", 60)
        assert wait_until(lambda: not rt.vehicle.commander.armed, 60)
        final = rt.vehicle.plant.state[0:2].copy()
    np.testing.assert_allclose(final, points[0], atol=0.6)  # landed at the nearest rally point
    assert any(t.startswith("Battery 1 is low") and t.endswith("RTL") for t in texts(log))
    # the failsafe's time from the log, not from when this thread saw the mode change (a wall
    # clock poll: the first status after it read 30 mAh or more by chance, and "> 30" failed
    # when the poll was prompt: BATT_LOW_MAH 70 of 100 is crossed at 30 mAh used, sent whole)
    rtl_us = next(t for t, _, f in sent(log, "STATUSTEXT")
                  if f["text"].startswith("Battery 1 is low"))
    status = [(t, f) for t, _, f in sent(log, "BATTERY_STATUS")]
    first, at_rtl = status[0][1], [f for t, f in status if t >= rtl_us][0]
    assert at_rtl["current_consumed"] >= 30 > first["current_consumed"]
    assert at_rtl["battery_remaining"] < first["battery_remaining"]
    assert at_rtl["voltages"][0] < first["voltages"][0]  # discharged and under load
    assert at_rtl["charge_state"] == mavlink.MAV_BATTERY_CHARGE_STATE_LOW
    remaining = [f["battery_remaining"] for _, f in status]
    assert all(b <= a for a, b in zip(remaining, remaining[1:], strict=False))  # only falls
