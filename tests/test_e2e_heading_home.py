"""End to end with pymavlink: heading commands healthy and with the pitch stuck, DO_SET_HOME with
SMART_RTL and RTL going to the new home, and THROW with a SIM_SHOVE push.

QGroundControl's "change heading" (CONDITION_YAW, absolute, clockwise), "ROI"
(DO_SET_ROI_LOCATION) and "set home" (DO_SET_HOME) as it sends them; checks on the ACKs, the
STATUSTEXTs, HOME_POSITION and the true state (a step hook in the loop's thread).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from e2e_pilot import TrackProbe, heading
from pymavlink import mavutil
from test_e2e_pymavlink import EXACT_GPS, arm, command, connect

from cvpp_sitl.autopilot.vocabulary import CopterMode
from cvpp_sitl.model import frames
from cvpp_sitl.model import plant as pl
from cvpp_sitl.testing import sitl, wait_until

pytestmark = pytest.mark.e2e
mav = mavutil.mavlink
HOME = frames.PX4_DEFAULT_HOME
WALL_S = 60.0


def texts_and(gcs, kinds=("STATUSTEXT",), wait_s=0.5):
    got = []
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        m = gcs.recv_match(type=list(kinds), blocking=True, timeout=0.1)
        if m is not None:
            got.append(m)
    return got


def goto(gcs, rt, x, y, z):
    """A GUIDED position target in LOCAL_NED (x East, y North, z up here), until the vehicle is
    there and has stopped (a loaded machine may take a while to answer the next command: the
    vehicle must not be passing through)."""
    def there():
        gcs.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0x0DF8,
                                                   y, x, -z, 0, 0, 0, 0, 0, 0, 0, 0)
        s = rt.vehicle.plant.state
        return np.linalg.norm(s[:3] - (x, y, z)) < 0.3 and np.linalg.norm(s[3:6]) < 0.2
    assert wait_until(there, WALL_S, interval_s=0.1), rt.vehicle.plant.state[:3]


def test_heading_commands_healthy_then_refused_with_the_pitch_stuck():
    # SIM_GPS_ERR_H=0 (test_e2e_pymavlink): the true heading and track are checked to 0.05 rad
    # and 0.3 m, the GPS's wandering error (1.7 m) would move the estimate by more
    with sitl(speedup=20, args=["--param", "SYS_FAILURE_EN=1", "--param", "DISARM_DELAY=0",
                                *EXACT_GPS]) as vehicle:
        gcs = connect(vehicle)
        rt = vehicle.runtime
        probe = TrackProbe(rt)
        assert command(gcs, 176, 1, CopterMode.GUIDED) == 0
        assert arm(gcs) == 0  # once the pre-arm checks pass (the EKF aligned)
        assert command(gcs, 22, 0, 0, 0, 0, 0, 0, 5.0) == 0
        assert wait_until(lambda: rt.vehicle.plant.state[2] > 4.8, WALL_S)
        # QGroundControl: heading 000 (North), direction 1 = clockwise: from East (090) that is
        # the long way round, 270 deg, as ArduCopter does it
        t0 = rt.vehicle.now_us
        assert command(gcs, mav.MAV_CMD_CONDITION_YAW, 0, 0, 1, 0) == 0
        assert wait_until(lambda: abs(math.remainder(heading(rt.vehicle.plant.state)
                                                     - math.pi / 2, 2 * math.pi)) < 0.05, WALL_S)
        turned = np.unwrap([heading(s) for s in probe.between(t0, rt.vehicle.now_us)])
        assert turned[-1] - turned[0] == pytest.approx(-1.5 * math.pi, abs=0.1)  # clockwise
        # ROI 20 m to the South-East: the nose turns to it and holds it
        lat, lon, _ = frames.enu_to_geodetic(HOME, (20.0, -20.0, 0.0))
        assert command(gcs, mav.MAV_CMD_DO_SET_ROI_LOCATION, 0, 0, 0, 0, lat, lon, 0) == 0
        assert wait_until(lambda: abs(math.remainder(heading(rt.vehicle.plant.state)
                                                     + math.pi / 4, 2 * math.pi)) < 0.05, WALL_S)
        # the stuck propeller: heading commands are refused with the reason
        assert command(gcs, mav.MAV_CMD_INJECT_FAILURE, 102, 2, 1, 0.18) == 0
        texts_and(gcs)
        assert command(gcs, mav.MAV_CMD_CONDITION_YAW, 90, 0, 1, 0) == mav.MAV_RESULT_DENIED
        said = [m.text for m in texts_and(gcs)]
        assert any("propeller 1 is stuck" in t for t in said), said
        assert command(gcs, mav.MAV_CMD_DO_SET_ROI_LOCATION, 0, 0, 0, 0, lat, lon, 0) == \
            mav.MAV_RESULT_DENIED
        assert command(gcs, mav.MAV_CMD_DO_SET_ROI_NONE) == 0
        goto(gcs, rt, 5.0, 0.0, 5.0)  # position targets with a yaw: the yaw is ignored, said
        assert rt.vehicle.ctl.fault is not None
        assert command(gcs, 21) == 0
        assert wait_until(lambda: rt.vehicle.plant.on_ground and not rt.vehicle.commander.armed,
                          WALL_S)


def test_set_home_then_smart_rtl_and_rtl_go_to_the_new_home():
    args = ["--param", "DISARM_DELAY=0", "--param", "RTL_ALT=800", "--param", "SRTL_ACCURACY=1",
            *EXACT_GPS]
    with sitl(speedup=20, args=args) as vehicle:
        gcs = connect(vehicle)
        rt = vehicle.runtime
        probe = TrackProbe(rt)
        assert command(gcs, 176, 1, CopterMode.GUIDED) == 0
        assert arm(gcs) == 0  # once the pre-arm checks pass (the EKF aligned)
        assert command(gcs, 22, 0, 0, 0, 0, 0, 0, 5.0) == 0
        assert wait_until(lambda: rt.vehicle.plant.state[2] > 4.8, WALL_S)
        goto(gcs, rt, 15.0, 0.0, 5.0)
        texts_and(gcs, wait_s=0.2)
        assert command(gcs, mav.MAV_CMD_DO_SET_HOME, 1) == 0  # here
        got = texts_and(gcs, ("STATUSTEXT", "HOME_POSITION"), wait_s=1.0)
        assert any(m.get_type() == "STATUSTEXT" and m.text.startswith("Home set to")
                   for m in got), got
        hp = [m for m in got if m.get_type() == "HOME_POSITION"][-1]
        assert (hp.y, hp.x) == pytest.approx((15.0, 0.0), abs=0.3)  # local NED: East is y
        assert hp.latitude / 1e7 == pytest.approx(HOME.lat_deg, abs=1e-6)
        goto(gcs, rt, 15.0, 15.0, 6.0)
        goto(gcs, rt, 0.0, 15.0, 6.0)
        t_srtl = rt.vehicle.now_us
        assert command(gcs, 176, 1, CopterMode.SMART_RTL) == 0
        assert wait_until(lambda: not rt.vehicle.commander.armed, WALL_S)
        back = probe.between(t_srtl, rt.vehicle.now_us)
        # retraced: it passed the corner (15, 15) again on the way to the new home
        assert min(np.linalg.norm(s[:2] - (15.0, 15.0)) for s in back) < 1.5
        assert np.linalg.norm(rt.vehicle.plant.state[:2] - (15.0, 0.0)) < 0.5  # landed at home
        # once more, and RTL (climbing to RTL_ALT above home first)
        assert command(gcs, 400, 1) == mav.MAV_RESULT_DENIED  # SMART_RTL is not armable
        assert command(gcs, 176, 1, CopterMode.GUIDED) == 0
        assert arm(gcs) == 0  # once the pre-arm checks pass (the EKF aligned)
        assert command(gcs, 22, 0, 0, 0, 0, 0, 0, 5.0) == 0
        assert wait_until(lambda: rt.vehicle.plant.state[2] > 4.8, WALL_S)
        goto(gcs, rt, 0.0, -10.0, 5.0)
        t_rtl = rt.vehicle.now_us
        assert command(gcs, 20) == 0
        assert wait_until(lambda: not rt.vehicle.commander.armed, WALL_S)
        rtl = probe.between(t_rtl, rt.vehicle.now_us)
        # home was set in the air, 5 m up: as in ArduPilot its altitude is home's, so RTL_ALT is
        # 8 m above that, and the landing ends on the ground below it (true altitude: within
        # the barometer's and the EKF's vertical error at the two moments, a few decimetres)
        assert max(s[2] for s in rtl) == pytest.approx(5.0 + 8.0, abs=0.6)
        assert np.linalg.norm(rt.vehicle.plant.state[:2] - (15.0, 0.0)) < 0.5


def test_throw_mode_catches_a_pushed_vehicle():
    with sitl(speedup=20, args=["--param", "THROW_NEXTMODE=5"]) as vehicle:
        gcs = connect(vehicle)
        rt = vehicle.runtime
        probe = TrackProbe(rt)
        assert command(gcs, 176, 1, CopterMode.THROW) == 0
        assert arm(gcs) == 0  # once the pre-arm checks pass (the EKF aligned)
        assert rt.vehicle.plant.state[pl.OMEGA0] == 0.0  # armed, the motor stopped
        for name, value in (("SIM_SHOVE_Z", -25.0), ("SIM_SHOVE_TIME", 500)):
            gcs.mav.param_set_send(1, 1, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32
                                   if name != "SIM_SHOVE_TIME" else mav.MAV_PARAM_TYPE_INT32)
        assert wait_until(lambda: rt.vehicle.commander.mode == CopterMode.LOITER, WALL_S)
        t = rt.vehicle.now_us
        assert wait_until(lambda: rt.vehicle.now_us > t + 5_000_000, WALL_S)
        held = probe.between(t, rt.vehicle.now_us)
        peak = max(s[2] for _, s in probe.samples)
    assert peak > 3.0 and all(s[2] > 2.0 for s in held)  # caught in the air, holding
    assert max(abs(s[5]) for s in held) < 0.2
