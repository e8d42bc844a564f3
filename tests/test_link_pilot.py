"""The link's side of issue 12: RC_CHANNELS_OVERRIDE, MANUAL_CONTROL, SET_ATTITUDE_TARGET,
CONDITION_YAW, DO_SET_ROI, DO_SET_HOME, and the RC_CHANNELS / HOME_POSITION telemetry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from cvpp_sitl.autopilot.commands import (
    AttitudeTarget,
    ConditionYaw,
    ManualControl,
    RcOverride,
    SetHome,
    SetRoi,
)
from cvpp_sitl.autopilot.paramstore import ParamStore
from cvpp_sitl.autopilot.snapshot import VehicleSnapshot
from cvpp_sitl.autopilot.vocabulary import CopterMode
from cvpp_sitl.link import MavlinkEndpoint
from cvpp_sitl.link.dialect import MavResult
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.link.telemetry import base_mode
from cvpp_sitl.model import frames
from cvpp_sitl.testing.fake_gcs import FakeGcs

HOME = frames.PX4_DEFAULT_HOME
U16 = 65535


def make(params: ParamStore | None = None):
    ep = MavlinkEndpoint(params or ParamStore())
    gcs = FakeGcs(ep)
    gcs.poll()
    gcs.clear()
    return ep, gcs


def test_rc_channels_override_conventions():
    ep, gcs = make()
    chans = [1500, 0, U16, 1200, 0, 0, 0, 0, 1700, 0, U16, U16 - 1, 0, 0, 0, 0, 0, 0]
    (cmd,) = gcs.send(mav.MAVLink_rc_channels_override_message(1, 1, *chans))
    assert isinstance(cmd, RcOverride)
    # 1..8: UINT16_MAX ignore, 0 release; 9..18: 0 / UINT16_MAX ignore, UINT16_MAX-1 release
    assert cmd.channels[:4] == (1500, 0, None, 1200)
    assert cmd.channels[8:12] == (1700, None, None, 0)
    assert gcs.acks() == []  # a message: no ACK
    # addressed to another vehicle: ignored
    assert gcs.send(mav.MAVLink_rc_channels_override_message(7, 1, *chans)) == []


def test_manual_control_axes_target_and_negative_thrust():
    ep, gcs = make()
    (cmd,) = gcs.send(mav.MAVLink_manual_control_message(1, 2000, -500, 700, 32767, 5))
    assert isinstance(cmd, ManualControl)
    assert (cmd.x, cmd.y, cmd.z, cmd.r, cmd.buttons) == (1000, -500, 700, None, 5)
    assert ep.last_gcs_heartbeat_us == gcs.now_us  # a GCS heartbeat for the failsafe
    assert gcs.send(mav.MAVLink_manual_control_message(2, 0, 0, 500, 0, 0)) == []  # not us
    assert gcs.send(mav.MAVLink_manual_control_message(1, 0, 0, -1, 0, 0)) == []  # z < 0


def _attitude(q, mask=0b0000_0100, thrust=0.5, yaw_rate=0.0):
    return mav.MAVLink_set_attitude_target_message(0, 1, 1, mask, q, 0.0, 0.0, yaw_rate, thrust)


def test_attitude_target_becomes_a_world_lean_heading_and_climb_rate():
    ep, gcs = make()
    # MAVSDK set_attitude(roll 0, pitch -10 deg, yaw 90 deg = East): nose down facing East
    roll, pitch, yaw = 0.0, math.radians(-10.0), math.radians(90.0)
    q = frames.quat_paper_to_mavlink(frames.matrix_to_quat(frames.euler_to_matrix(
        *frames.euler_mavlink_to_paper(roll, pitch, yaw))))
    (cmd,) = gcs.send(_attitude(list(q), thrust=0.75))
    assert isinstance(cmd, AttitudeTarget)
    assert_allclose(cmd.lean_enu_rad, [math.radians(10.0), 0.0], atol=1e-9)  # toward East
    assert cmd.yaw_rad == pytest.approx(0.0, abs=1e-9)  # psi of East
    assert cmd.climb_rate_m_s == pytest.approx(0.5 * 2.5)  # (0.75 - 0.5) x 2 x WPNAV_SPEED_UP
    params = ParamStore()
    params.set("GUID_OPTIONS", 8)
    ep2, gcs2 = make(params)
    (cmd,) = gcs2.send(_attitude([1.0, 0, 0, 0], thrust=0.3))
    assert cmd.thrust_fraction == pytest.approx(0.3) and cmd.climb_rate_m_s is None
    (cmd,) = gcs2.send(_attitude([1.0, 0, 0, 0], mask=0, yaw_rate=0.2))
    assert cmd.yaw_rad is None and cmd.yaw_rate_rad_s == pytest.approx(-0.2)
    assert gcs.send(_attitude([1.0, 0, 0, 0], mask=0b1000_0000)) == []  # rates only
    assert "attitude-rate targets are not supported" in gcs.texts()[-1]
    assert gcs.send(_attitude([0.0, 0, 0, 0])) == []


def test_condition_yaw_decoding_as_arducopter():
    ep, gcs = make()
    (cmd,) = gcs.command_long(mav.MAV_CMD_CONDITION_YAW, 0, 0, 1, 0)  # QGC: North, clockwise
    assert isinstance(cmd, ConditionYaw)
    assert cmd.yaw_rad == pytest.approx(math.pi / 2) and cmd.direction == -1
    assert cmd.rate_rad_s is None
    (cmd,) = gcs.command_long(mav.MAV_CMD_CONDITION_YAW, 30, 10, -1, 1)  # 30 deg ccw, relative
    assert cmd.offset_rad == pytest.approx(math.radians(30)) and cmd.yaw_rad is None
    assert cmd.rate_rad_s == pytest.approx(math.radians(10))
    for bad in [(400, 0, 0, 0), (90, -5, 0, 0), (90, 0, 2, 0), (90, 0, 0, 3), (math.nan, 0, 0, 0)]:
        assert gcs.command_long(mav.MAV_CMD_CONDITION_YAW, *bad) == []
        assert gcs.acks()[-1].result == MavResult.DENIED


def test_roi_and_home_locations():
    ep, gcs = make()
    lat, lon = HOME.lat_deg + 1e-4, HOME.lon_deg
    (cmd,) = gcs.command_long(mav.MAV_CMD_DO_SET_ROI_LOCATION, 0, 0, 0, 0, lat, lon, 10)
    assert isinstance(cmd, SetRoi)
    # 10 m above home; COMMAND_LONG carries lat/lon as float32 (0.4 m steps at this latitude)
    assert_allclose(cmd.pos_enu_m, [0.0, 11.13, 10.0], atol=0.5)
    (cmd,) = gcs.command_long(mav.MAV_CMD_DO_SET_ROI, 0, 0, 0, 0, 0, 0, 0)
    assert cmd.pos_enu_m is None  # a zero location stops the ROI
    (cmd,) = gcs.command_long(mav.MAV_CMD_DO_SET_ROI_NONE)
    assert cmd.pos_enu_m is None
    (cmd,) = gcs.command_long(mav.MAV_CMD_DO_SET_HOME, 1)
    assert isinstance(cmd, SetHome) and cmd.current
    (cmd,) = gcs.command_long(mav.MAV_CMD_DO_SET_HOME, 0, 0, 0, math.nan, lat, lon,
                              HOME.alt_amsl_m + 3)  # QGC: param4 NaN, altitude AMSL
    assert not cmd.current and cmd.alt_amsl_m == pytest.approx(HOME.alt_amsl_m + 3)
    assert_allclose(cmd.pos_enu_m, [0.0, 11.13, 3.0], atol=0.5)
    (cmd,) = gcs.command_int(mav.MAV_CMD_DO_SET_HOME, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                             x=frames.deg_to_e7(lat), y=frames.deg_to_e7(lon), z=2.0)
    assert cmd.pos_enu_m[2] == pytest.approx(2.0, abs=1e-3)
    assert gcs.command_long(mav.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 89.0, lon, 0) == []
    assert gcs.acks()[-1].result == MavResult.DENIED  # thousands of km away


def test_rc_channels_and_home_position_telemetry():
    ep, gcs = make()
    pwm = (1500, 1100, 0, 0, 1815) + (0,) * 13
    home = frames.Home(HOME.lat_deg + 1e-4, HOME.lon_deg, HOME.alt_amsl_m + 2)
    snap = VehicleSnapshot(now_us=0, home=home, origin=HOME, home_enu_m=(0.0, 11.13, 2.0),
                           rc_channels_pwm=pwm, rc_present=True, pos_enu_m=(0.0, 11.13, 7.0))
    ep.send_home_position()
    gcs.advance(1_000_000, snap_at=lambda t: VehicleSnapshot(**{**snap.__dict__, "now_us": t}))
    rc = gcs.take("RC_CHANNELS")
    assert len(rc) == 2  # 2 Hz
    m = rc[-1]
    assert m.chancount == 5 and (m.chan1_raw, m.chan2_raw, m.chan3_raw, m.chan5_raw) == (
        1500, 1100, U16, 1815)
    hp = gcs.take("HOME_POSITION")[0]  # at once, not only on the 0.5 Hz stream
    assert hp.latitude == frames.deg_to_e7(home.lat_deg) and hp.altitude == round(
        home.alt_amsl_m * 1000)
    assert (hp.x, hp.y, hp.z) == pytest.approx((11.13, 0.0, -2.0), abs=1e-3)  # NED
    gp = gcs.take("GLOBAL_POSITION_INT")[-1]
    assert gp.relative_alt == pytest.approx(5000, abs=2)  # above the current home
    lp = gcs.take("LOCAL_POSITION_NED")[-1]
    assert lp.z == pytest.approx(-7.0)  # the local frame stays around the origin


@pytest.mark.parametrize(("mode", "guided"), [
    (CopterMode.POSHOLD, True), (CopterMode.CIRCLE, True), (CopterMode.SMART_RTL, True),
    (CopterMode.ALT_HOLD, False), (CopterMode.STABILIZE, False), (CopterMode.LAND, False)])
def test_base_mode_guided_flag_as_arducopter(mode, guided):
    flag = base_mode(VehicleSnapshot(now_us=0, custom_mode=mode)) & mav.MAV_MODE_FLAG_GUIDED_ENABLED
    assert bool(flag) is guided


def test_body_frame_setpoints_use_the_fixed_pilot_frame_with_the_yaw_lost():
    ep, gcs = make()
    snap = VehicleSnapshot(now_us=0, euler_rad=(0.0, 0.0, 2.0), pilot_frame_yaw_rad=0.0)
    gcs.poll(snap)
    mask = 0x0DC7  # velocity only
    (cmd,) = gcs.send(mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mav.MAV_FRAME_BODY_NED, mask, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0))
    assert_allclose(cmd.vel_enu_m_s, [1.0, 0.0, 0.0], atol=1e-12)  # forward = East, not psi 2
    gcs.poll(VehicleSnapshot(now_us=0, euler_rad=(0.0, 0.0, np.pi / 2)))
    (cmd,) = gcs.send(mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mav.MAV_FRAME_BODY_NED, mask, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0))
    assert_allclose(cmd.vel_enu_m_s, [0.0, 1.0, 0.0], atol=1e-12)  # healthy: the heading


def test_simstate_gives_the_true_position_in_the_frame_s_origin_after_a_home_move():
    # SIMSTATE's truth is around the frame's origin (the boot home), as every position is; a
    # home moved by DO_SET_HOME (or by arming) must not shift it (the merge of issue 10's SIMSTATE
    # with issue 12's home once did: 11 m North here)
    from cvpp_sitl.link import telemetry

    home = frames.Home(HOME.lat_deg + 1e-4, HOME.lon_deg, HOME.alt_amsl_m + 2)
    truth = (3.0, 11.13, 7.0)
    snap = VehicleSnapshot(now_us=0, home=home, origin=HOME, home_enu_m=(0.0, 11.13, 2.0),
                           pos_enu_m=truth, true_pos_enu_m=truth, true_euler_rad=(0.0, 0.0, 0.0),
                           true_body_rates_flu_rad_s=(0.0, 0.0, 0.0))
    msg = telemetry.encode(mav.MAVLINK_MSG_ID_SIMSTATE, snap)
    lat, lon, _ = frames.enu_to_geodetic(HOME, truth)
    assert (msg.lat, msg.lng) == (frames.deg_to_e7(lat), frames.deg_to_e7(lon))
    gp = telemetry.encode(mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, snap)
    assert (msg.lat, msg.lng) == (gp.lat, gp.lon)  # the estimate equals the truth here
