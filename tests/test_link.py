"""MavlinkEndpoint: identity, streams and rates, commands and their ACKs, setpoints, services.

A fake ground station built on the generated codec (cvpp_sitl.testing.fake_gcs) drives the endpoint
in simulated time; no sockets.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cvpp_sitl.autopilot.commands import (
    Arm,
    ChangeSpeed,
    ClearFault,
    Disarm,
    InjectFault,
    Land,
    MissionStart,
    ParamStorage,
    PositionTarget,
    Reboot,
    ReplyKind,
    Reposition,
    ReturnToLaunch,
    SetMode,
    SpeedType,
    StorageAction,
    Takeoff,
)
from cvpp_sitl.autopilot.paramstore import ParamStore
from cvpp_sitl.autopilot.snapshot import VehicleSnapshot
from cvpp_sitl.autopilot.vocabulary import CopterMode, LandedState, Severity
from cvpp_sitl.link import CAPABILITIES, MavlinkEndpoint
from cvpp_sitl.link.dialect import MavResult, Packer
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.model import frames
from cvpp_sitl.testing.fake_gcs import FakeGcs

HOME = frames.PX4_DEFAULT_HOME
SECOND = 1_000_000


def make(**kw) -> tuple[MavlinkEndpoint, FakeGcs]:
    ep = MavlinkEndpoint(ParamStore(), **kw)
    gcs = FakeGcs(ep)
    gcs.poll()  # the endpoint now has a snapshot
    gcs.clear()
    return ep, gcs


# --------------------------------------------------------------------------------------------
# identity
# --------------------------------------------------------------------------------------------


def test_heartbeat_identity_and_base_mode():
    ep, gcs = make()
    gcs.poll(VehicleSnapshot(now_us=0))
    gcs.now_us = 2 * SECOND
    gcs.poll(
        VehicleSnapshot(
            now_us=2 * SECOND,
            armed=True,
            custom_mode=CopterMode.GUIDED,
            landed_state=LandedState.IN_AIR,
        )
    )
    gcs.now_us = 4 * SECOND
    gcs.poll(
        VehicleSnapshot(
            now_us=4 * SECOND,
            armed=True,
            custom_mode=CopterMode.LAND,
            failsafe=True,
            landed_state=LandedState.IN_AIR,
        )
    )
    hbs = gcs.take("HEARTBEAT")
    assert len(hbs) == 2
    for hb in hbs:
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
        assert hb.type == mav.MAV_TYPE_QUADROTOR
        assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    guided, land = hbs
    assert guided.custom_mode == CopterMode.GUIDED and land.custom_mode == CopterMode.LAND
    assert guided.base_mode & mav.MAV_MODE_FLAG_GUIDED_ENABLED
    assert not land.base_mode & mav.MAV_MODE_FLAG_GUIDED_ENABLED
    assert guided.system_status == mav.MAV_STATE_ACTIVE
    assert land.system_status == mav.MAV_STATE_CRITICAL


def test_disarmed_on_the_ground_is_standby_and_not_armed():
    ep, gcs = make()
    gcs.now_us = 2 * SECOND
    gcs.poll(VehicleSnapshot(now_us=gcs.now_us))
    (hb,) = gcs.take("HEARTBEAT")
    assert hb.system_status == mav.MAV_STATE_STANDBY
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED


def test_sys_status_health_bits():
    ep, gcs = make()
    gcs.now_us = 1 * SECOND
    gcs.poll(VehicleSnapshot(now_us=gcs.now_us, prearm_ok=True, gps_ok=True))
    (ok,) = gcs.take("SYS_STATUS")
    for bit in (mav.MAV_SYS_STATUS_SENSOR_GPS, mav.MAV_SYS_STATUS_PREARM_CHECK):
        assert ok.onboard_control_sensors_present & bit
        assert ok.onboard_control_sensors_health & bit
    assert ok.onboard_control_sensors_health & mav.MAV_SYS_STATUS_GEOFENCE
    gcs.now_us = 2 * SECOND
    gcs.poll(
        VehicleSnapshot(now_us=gcs.now_us, prearm_ok=False, gps_ok=False, fault_law_active=True)
    )
    (bad,) = gcs.take("SYS_STATUS")
    assert not bad.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_GPS
    assert not bad.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
    assert not bad.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    assert bad.onboard_control_sensors_present & mav.MAV_SYS_STATUS_SENSOR_GPS


@pytest.mark.parametrize("request_kind", ["request_message", "cmd_520"])
def test_autopilot_version_capabilities(request_kind):
    ep, gcs = make()
    if request_kind == "request_message":
        gcs.command_long(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    else:
        gcs.command_long(mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    (ack,) = gcs.acks()
    assert ack.result == MavResult.ACCEPTED
    (av,) = gcs.take("AUTOPILOT_VERSION")
    for bit in (
        mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
        mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
        mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT,
        mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
    ):
        assert av.capabilities & bit
    # geofence and rally points (issue 13): QGroundControl loads and offers them only with these
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_FTP  # read-only: the metadata
    assert av.capabilities == CAPABILITIES


# --------------------------------------------------------------------------------------------
# streams and rates
# --------------------------------------------------------------------------------------------


def _rates(gcs: FakeGcs, seconds: int, step_us: int = 10_000) -> dict[str, float]:
    gcs.clear()
    gcs.advance(seconds * SECOND, step_us)
    names: dict[str, int] = {}
    for m in gcs.inbox:
        names[m.get_type()] = names.get(m.get_type(), 0) + 1
    gcs.clear()
    return {k: v / seconds for k, v in names.items()}


def test_default_stream_rates():
    ep, gcs = make()
    rates = _rates(gcs, 10)
    expected = {
        "HEARTBEAT": 1,
        "SYS_STATUS": 2,
        "GPS_RAW_INT": 2,
        "MISSION_CURRENT": 1,
        "EXTENDED_SYS_STATE": 1,
        "SERVO_OUTPUT_RAW": 4,
        "GLOBAL_POSITION_INT": 5,
        "LOCAL_POSITION_NED": 5,
        "ATTITUDE": 10,
        "ATTITUDE_QUATERNION": 10,
        "VFR_HUD": 4,
        "BATTERY_STATUS": 1,
        "SYSTEM_TIME": 1,
        "CVPP_STATUS": 4,
        "HOME_POSITION": 0.5,
    }
    for name, hz in expected.items():
        assert rates.get(name, 0) == pytest.approx(hz, abs=0.11), name


def test_set_message_interval_changes_the_rate():
    ep, gcs = make()
    gcs.command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 20_000)
    assert [a.result for a in gcs.acks()] == [MavResult.ACCEPTED]
    assert _rates(gcs, 5)["ATTITUDE"] == pytest.approx(50, abs=0.3)
    gcs.command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, -1)
    assert "ATTITUDE" not in _rates(gcs, 3)
    gcs.command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 0)
    assert _rates(gcs, 5)["ATTITUDE"] == pytest.approx(10, abs=0.3)
    gcs.acks()
    gcs.command_long(mav.MAV_CMD_GET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE)
    (mi,) = gcs.take("MESSAGE_INTERVAL")
    assert mi.message_id == mav.MAVLINK_MSG_ID_ATTITUDE and mi.interval_us == 100_000


def test_set_message_interval_refuses_unknown_and_nan():
    ep, gcs = make()
    gcs.command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 10_000)
    gcs.command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, math.nan)
    # an unknown message is UNSUPPORTED (quietly: issue 13), a NaN interval DENIED
    assert [a.result for a in gcs.acks()] == [MavResult.UNSUPPORTED, MavResult.DENIED]
    assert ep.streams.interval_us(mav.MAVLINK_MSG_ID_ATTITUDE) == 100_000


def test_request_data_stream_sets_and_stops_groups():
    ep, gcs = make()
    ts, tc = gcs.target
    gcs.send(mav.MAVLink_request_data_stream_message(ts, tc, mav.MAV_DATA_STREAM_ALL, 2, 1))
    rates = _rates(gcs, 5)
    for name in ("ATTITUDE", "GLOBAL_POSITION_INT", "SYS_STATUS", "VFR_HUD", "CVPP_STATUS"):
        assert rates[name] == pytest.approx(2, abs=0.3), name
    assert rates["HEARTBEAT"] == pytest.approx(1, abs=0.3)  # not in any group
    gcs.send(mav.MAVLink_request_data_stream_message(ts, tc, mav.MAV_DATA_STREAM_EXTRA1, 0, 0))
    rates = _rates(gcs, 3)
    assert "ATTITUDE" not in rates and "ATTITUDE_QUATERNION" not in rates
    assert rates["VFR_HUD"] == pytest.approx(2, abs=0.4)


def test_home_position_waits_for_home_and_can_be_requested():
    ep, gcs = make()
    gcs.poll(VehicleSnapshot(now_us=0, home_set=False))
    gcs.clear()
    gcs.advance(5 * SECOND, snap_at=lambda t: VehicleSnapshot(now_us=t, home_set=False))
    assert gcs.count("HOME_POSITION") == 0
    gcs.command_long(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION)
    assert gcs.acks()[0].result == MavResult.TEMPORARILY_REJECTED
    gcs.poll(VehicleSnapshot(now_us=gcs.now_us))
    gcs.clear()
    gcs.command_long(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION)
    assert gcs.acks()[0].result == MavResult.ACCEPTED
    gcs.poll(VehicleSnapshot(now_us=gcs.now_us))
    (home,) = gcs.take("HOME_POSITION")
    assert home.latitude == frames.deg_to_e7(HOME.lat_deg)
    assert home.altitude == frames.m_to_mm(HOME.alt_amsl_m)


def _climb(t_us: int) -> VehicleSnapshot:
    t = t_us / SECOND
    return VehicleSnapshot(
        now_us=t_us,
        armed=True,
        landed_state=LandedState.IN_AIR,
        pos_enu_m=(3.0, 4.0, 2.0 * t),
        vel_enu_m_s=(0.0, 0.0, 2.0),
    )


def test_climbing_vehicle_has_decreasing_ned_z_and_increasing_relative_alt():
    ep, gcs = make()
    gcs.advance(3 * SECOND, snap_at=_climb)
    z = [m.z for m in gcs.take("LOCAL_POSITION_NED")]
    rel = [m.relative_alt for m in gcs.take("GLOBAL_POSITION_INT")]
    assert len(z) >= 10 and len(rel) >= 10
    assert all(b < a for a, b in zip(z, z[1:], strict=False))
    assert all(b > a for a, b in zip(rel, rel[1:], strict=False))
    vz = [m.vz for m in gcs.take("LOCAL_POSITION_NED")]
    assert vz == []  # taken above
    gcs.advance(SECOND // 5, snap_at=_climb)
    (lp,) = gcs.take("LOCAL_POSITION_NED")[-1:]
    assert lp.vz == pytest.approx(-2.0) and lp.x == pytest.approx(4.0)  # north = ENU y
    assert lp.y == pytest.approx(3.0)
    (gp,) = gcs.take("GLOBAL_POSITION_INT")[-1:]
    assert gp.vz == -200
    assert gp.lat > frames.deg_to_e7(HOME.lat_deg) and gp.lon > frames.deg_to_e7(HOME.lon_deg)
    (hud,) = gcs.take("VFR_HUD")[-1:]
    assert hud.climb == pytest.approx(2.0)


def test_attitude_is_converted_by_frames():
    ep, gcs = make()
    snap = VehicleSnapshot(
        now_us=SECOND,
        euler_rad=(0.1, 0.2, 0.3),
        body_rates_flu_rad_s=(0.01, 0.02, 0.03),
        quat_wxyz=tuple(frames.matrix_to_quat(frames.euler_to_matrix(0.1, 0.2, 0.3))),
    )
    gcs.now_us = SECOND
    gcs.poll(snap)
    (att,) = gcs.take("ATTITUDE")
    roll, pitch, yaw = frames.euler_paper_to_mavlink(0.1, 0.2, 0.3)
    np.testing.assert_allclose([att.roll, att.pitch, att.yaw], [roll, pitch, yaw], atol=1e-6)
    np.testing.assert_allclose(
        [att.rollspeed, att.pitchspeed, att.yawspeed], [0.01, -0.02, -0.03], atol=1e-7
    )
    (aq,) = gcs.take("ATTITUDE_QUATERNION")
    rot = frames.quat_to_matrix([aq.q1, aq.q2, aq.q3, aq.q4])
    np.testing.assert_allclose(frames.matrix_to_euler(rot), [roll, pitch, yaw], atol=1e-6)
    (hud,) = gcs.take("VFR_HUD")
    assert hud.heading == frames.vfr_hud_heading_deg(0.3)


def test_servo_output_and_cvpp_status():
    ep, gcs = make()
    lim = 0.3142
    snap = VehicleSnapshot(
        now_us=SECOND,
        pitch_cmd_rad=(-lim, 0.0, lim / 2, lim),
        pitch_limit_rad=lim,
        stuck_prop=2,
        stuck_angle_rad=0.1,
        omega0_rad_s=600.0,
        omega0_target_rad_s=620.0,
        r_star_rad_s=-0.12,
        c_dagger_rad=0.05,
        fault_law_active=True,
        body_rates_flu_rad_s=(0.0, 0.0, -0.11),
    )
    gcs.now_us = SECOND
    gcs.poll(snap)
    (servo,) = gcs.take("SERVO_OUTPUT_RAW")
    assert [servo.servo1_raw, servo.servo2_raw, servo.servo3_raw, servo.servo4_raw] == [
        1000,
        1500,
        1750,
        2000,
    ]
    (st,) = gcs.take("CVPP_STATUS")
    assert st.stuck_prop == 2 and st.stuck_angle_rad == pytest.approx(0.1)
    assert st.r_star_rad_s == pytest.approx(-0.12) and st.r_rad_s == pytest.approx(-0.11)
    assert st.omega0_target_rad_s == pytest.approx(620.0)
    assert st.flags & 1 and st.flags & 2 and st.flags & 16  # fault, fault law, saturated


def test_diverged_snapshot_still_streams():
    ep, gcs = make()
    nan, inf = math.nan, math.inf
    snap = VehicleSnapshot(
        now_us=SECOND,
        pos_enu_m=(nan, inf, -inf),
        vel_enu_m_s=(1e40, nan, 0),
        euler_rad=(nan, nan, nan),
        quat_wxyz=(nan, 0, 0, 0),
        body_rates_flu_rad_s=(inf, 0, 0),
        pitch_cmd_rad=(nan, inf, 0, 0),
        battery_voltage_v=nan,
        throttle_pct=inf,
        omega0_rad_s=1e300,
    )
    gcs.now_us = SECOND
    gcs.poll(snap)
    assert gcs.count("GLOBAL_POSITION_INT") == 1 and gcs.count("ATTITUDE") == 1
    assert ep.stats.handler_errors == 0


# --------------------------------------------------------------------------------------------
# commands: exactly one ACK each
# --------------------------------------------------------------------------------------------


def test_unknown_command_gets_exactly_one_unsupported():
    ep, gcs = make()
    assert gcs.command_long(31999) == []
    assert gcs.command_int(31999, mav.MAV_FRAME_GLOBAL) == []
    acks = gcs.acks()
    assert [(a.command, a.result) for a in acks] == [(31999, MavResult.UNSUPPORTED)] * 2
    assert all(a.target_system == 255 and a.target_component == 190 for a in acks)
    gcs.advance(SECOND)
    assert gcs.acks() == []


def test_vehicle_commands_wait_for_complete_and_ack_once():
    ep, gcs = make()
    (cmd,) = gcs.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0)
    assert isinstance(cmd, Arm) and not cmd.force
    assert gcs.acks() == [] and ep.pending_count == 1
    assert ep.complete(cmd, MavResult.DENIED, "PreArm: not ready") is True
    gcs._deliver(ep.flush())
    (ack,) = gcs.acks()
    assert ack.result == MavResult.DENIED and ack.command == mav.MAV_CMD_COMPONENT_ARM_DISARM
    (text,) = gcs.take("STATUSTEXT")
    assert text.text == "PreArm: not ready" and text.severity == Severity.WARNING
    assert ep.complete(cmd, MavResult.ACCEPTED) is False
    gcs._deliver(ep.flush())
    assert gcs.acks() == [] and ep.pending_count == 0


def test_notifications_cannot_be_completed():
    ep, gcs = make()
    ts, tc = gcs.target
    (cmd,) = gcs.send(mav.MAVLink_param_set_message(ts, tc, b"WPNAV_SPEED", 300.0, 9))
    with pytest.raises(ValueError, match="notification"):
        ep.complete(cmd, MavResult.ACCEPTED)


def test_ack_goes_to_the_sender_link_and_address():
    ep = MavlinkEndpoint(ParamStore())
    peers: list[FakeGcs] = []
    a = FakeGcs(ep, link_id=0, sysid=255, compid=190, peers=peers)
    b = FakeGcs(ep, link_id=1, sysid=254, compid=191, peers=peers)
    a.poll()
    (cmd,) = b.command_long(mav.MAV_CMD_NAV_LAND)
    assert cmd.origin.link_id == 1 and cmd.origin.sysid == 254
    ep.complete(cmd, MavResult.ACCEPTED)
    a._deliver(ep.flush())
    assert a.acks() == []
    (ack,) = b.acks()
    assert (ack.target_system, ack.target_component) == (254, 191)


@pytest.mark.parametrize(
    ("params", "expected"),
    [
        ((1, 0), Arm(force=False, origin=None)),
        ((1, 2989), Arm(force=True, origin=None)),
        ((0, 0), Disarm(force=False, origin=None)),
        ((0, 21196), Disarm(force=True, origin=None)),
    ],
)
def test_arm_disarm_decoding(params, expected):
    ep, gcs = make()
    (cmd,) = gcs.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, *params)
    assert type(cmd) is type(expected) and cmd.force == expected.force


@pytest.mark.parametrize("p1", [0.5, 2.0, math.nan, math.inf])
def test_arm_with_bad_param1_is_denied(p1):
    ep, gcs = make()
    assert gcs.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, p1) == []
    (ack,) = gcs.acks()
    assert ack.result == MavResult.DENIED


def test_confirmation_retransmission_does_not_execute_twice():
    ep, gcs = make()
    (cmd,) = gcs.command_long(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0)
    assert isinstance(cmd, Takeoff) and cmd.alt_m == 5.0
    # retransmissions while the vehicle decides: no new command, no early ACK
    assert gcs.command_long(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0, confirmation=1) == []
    assert gcs.acks() == []
    ep.complete(cmd, MavResult.ACCEPTED)
    gcs._deliver(ep.flush())
    assert [a.result for a in gcs.acks()] == [MavResult.ACCEPTED]
    # a late retransmission gets the same answer again, still without executing
    gcs.now_us += SECOND
    assert gcs.command_long(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0, confirmation=2) == []
    assert [a.result for a in gcs.acks()] == [MavResult.ACCEPTED]
    # long after, a retransmission is a new request
    gcs.now_us += 10 * SECOND
    assert (
        len(gcs.command_long(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0, confirmation=1)) == 1
    )
    # confirmation 0 is always a new request
    assert len(gcs.command_long(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0)) == 1


@pytest.mark.parametrize(
    ("p1", "p2", "p3", "mode"),
    [
        (1, 4, 0, CopterMode.GUIDED),  # MAVProxy `mode GUIDED`
        (129, 3, 0, CopterMode.AUTO),  # MAVSDK once armed: custom | armed
        (217, 6, 0, CopterMode.RTL),
        (1, 17, 0, CopterMode.BRAKE),
        (1, 4, 4, CopterMode.AUTO),  # PX4 AUTO.MISSION
        (1, 4, 6, CopterMode.LAND),  # PX4 AUTO.LAND
        (1, 6, 0, CopterMode.RTL),  # ArduPilot 6 (a PX4 OFFBOARD needs sub mode != 0)
        (1, 3, 0, CopterMode.AUTO),
        (1, 2, 0, CopterMode.ALT_HOLD),  # every ArduCopter number reaches the commander,
        (1, 16, 0, CopterMode.POSHOLD),  # which decides (autopilot/modes.py)
        (1, 14, 0, CopterMode.FLIP),
        (1, 2, 3, CopterMode.ALT_HOLD),  # PX4 ALTCTL (a sub mode marks PX4)
    ],
)
def test_do_set_mode_encodings(p1, p2, p3, mode):
    ep, gcs = make()
    (cmd,) = gcs.command_long(mav.MAV_CMD_DO_SET_MODE, p1, p2, p3)
    assert isinstance(cmd, SetMode) and cmd.custom_mode is mode
    assert gcs.acks() == []


@pytest.mark.parametrize(
    ("p1", "p2"),
    [(0, 4), (1, 8), (1, 29), (1, math.nan), (math.inf, 4), (1, 4.5), (300, 4)],
)
def test_do_set_mode_refusals(p1, p2):
    ep, gcs = make()
    assert gcs.command_long(mav.MAV_CMD_DO_SET_MODE, p1, p2) == []
    (ack,) = gcs.acks()
    assert ack.result == MavResult.DENIED
    assert len(gcs.texts()) == 1


def test_set_mode_message_acked_as_message_11():
    ep, gcs = make()
    (cmd,) = gcs.send(mav.MAVLink_set_mode_message(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5))
    assert isinstance(cmd, SetMode) and cmd.custom_mode is CopterMode.LOITER
    assert cmd.origin.command == mav.MAVLINK_MSG_ID_SET_MODE
    ep.complete(cmd, MavResult.ACCEPTED)
    gcs._deliver(ep.flush())
    (ack,) = gcs.acks()
    assert ack.command == mav.MAVLINK_MSG_ID_SET_MODE
    px4_rtl = (4 << 16) | (5 << 24)
    (cmd,) = gcs.send(mav.MAVLink_set_mode_message(1, 1, px4_rtl))
    assert cmd.custom_mode is CopterMode.RTL
    assert gcs.send(mav.MAVLink_set_mode_message(1, 0, 5)) == []
    assert gcs.acks()[0].result == MavResult.DENIED


def test_takeoff_altitude_frames_and_limits():
    ep, gcs = make()
    (cmd,) = gcs.command_int(mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_FRAME_GLOBAL, z=HOME.alt_amsl_m + 7)
    assert cmd.alt_m == pytest.approx(7.0)
    (cmd,) = gcs.command_int(mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, z=3)
    assert cmd.alt_m == 3.0
    for alt in (0.0, -1.0, math.nan, 5000.0):
        assert gcs.command_long(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == []
    assert [a.result for a in gcs.acks()] == [MavResult.DENIED] * 4


def test_simple_vehicle_commands():
    ep, gcs = make()
    assert isinstance(gcs.command_long(mav.MAV_CMD_NAV_LAND)[0], Land)
    assert isinstance(gcs.command_long(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)[0], ReturnToLaunch)
    (start,) = gcs.command_long(mav.MAV_CMD_MISSION_START, 2, 5)
    assert isinstance(start, MissionStart) and (start.first, start.last) == (2, 5)
    (speed,) = gcs.command_long(mav.MAV_CMD_DO_CHANGE_SPEED, 1, 3.5)
    assert isinstance(speed, ChangeSpeed) and speed.speed_m_s == 3.5
    assert speed.speed_type is SpeedType.GROUNDSPEED
    (default,) = gcs.command_long(mav.MAV_CMD_DO_CHANGE_SPEED, 1, -2)
    assert default.speed_m_s is None
    assert gcs.command_long(mav.MAV_CMD_DO_CHANGE_SPEED, 1, -1) == []  # no change: ACKed
    assert gcs.command_long(mav.MAV_CMD_DO_CHANGE_SPEED, 1, 500) == []
    assert [a.result for a in gcs.acks()] == [MavResult.ACCEPTED, MavResult.DENIED]
    (storage,) = gcs.command_long(mav.MAV_CMD_PREFLIGHT_STORAGE, 1)
    assert isinstance(storage, ParamStorage) and storage.action is StorageAction.WRITE
    (reboot,) = gcs.command_long(mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
    assert isinstance(reboot, Reboot)


def test_inject_failure_gated_by_sys_failure_en():
    ep, gcs = make()
    servo, stuck, ok = mav.FAILURE_UNIT_SYSTEM_SERVO, mav.FAILURE_TYPE_STUCK, mav.FAILURE_TYPE_OK
    assert gcs.command_long(mav.MAV_CMD_INJECT_FAILURE, servo, stuck, 2) == []
    (ack,) = gcs.acks()
    assert ack.result == MavResult.DENIED
    (text,) = gcs.texts()
    assert "set SYS_FAILURE_EN to 1" in text
    ep.params.set("SYS_FAILURE_EN", 1)
    (cmd,) = gcs.command_long(mav.MAV_CMD_INJECT_FAILURE, servo, stuck, 2)
    assert isinstance(cmd, InjectFault) and cmd.prop == 2 and cmd.angle_rad is None
    (cmd,) = gcs.command_long(mav.MAV_CMD_INJECT_FAILURE, servo, stuck, 0, 0.2)
    assert cmd.prop == 1 and cmd.angle_rad == pytest.approx(0.2)
    (cmd,) = gcs.command_long(mav.MAV_CMD_INJECT_FAILURE, servo, ok, 0)
    assert isinstance(cmd, ClearFault) and cmd.prop is None
    (cmd,) = gcs.command_long(mav.MAV_CMD_INJECT_FAILURE, servo, ok, 3)
    assert cmd.prop == 3
    gcs.acks()
    cases = [
        ((mav.FAILURE_UNIT_SYSTEM_MOTOR, stuck, 1), MavResult.UNSUPPORTED),
        ((servo, mav.FAILURE_TYPE_OFF, 1), MavResult.UNSUPPORTED),
        ((servo, stuck, 5), MavResult.DENIED),
        ((servo, stuck, 1, 0.5), MavResult.DENIED),  # beyond alpha_sat
        ((servo, stuck, 1, math.inf), MavResult.DENIED),
        ((servo, stuck, math.nan), MavResult.DENIED),
    ]
    for params, result in cases:
        assert gcs.command_long(mav.MAV_CMD_INJECT_FAILURE, *params) == []
        assert [a.result for a in gcs.acks()] == [result], params


def test_reposition_command_int_and_long():
    ep, gcs = make()
    lat, lon = HOME.lat_deg + 1e-4, HOME.lon_deg
    (cmd,) = gcs.command_int(
        mav.MAV_CMD_DO_REPOSITION,
        mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        p1=3.0,
        p2=1,
        p4=90.0,
        x=frames.deg_to_e7(lat),
        y=frames.deg_to_e7(lon),
        z=10.0,
    )
    assert isinstance(cmd, Reposition) and cmd.change_mode and cmd.speed_m_s == 3.0
    assert cmd.alt_m == pytest.approx(10.0)
    assert cmd.pos_enu_m[1] == pytest.approx(11.1, abs=0.1) and abs(cmd.pos_enu_m[0]) < 0.01
    assert cmd.pos_enu_m[2] == pytest.approx(10.0, abs=0.01)
    assert cmd.yaw_rad == pytest.approx(0.0, abs=1e-9)  # heading 90 deg = East = psi 0
    (cmd,) = gcs.command_long(
        mav.MAV_CMD_DO_REPOSITION, -1, 0, 0, math.nan, lat, lon, HOME.alt_amsl_m + 5
    )
    assert cmd.alt_m == pytest.approx(5.0) and cmd.yaw_rad is None and cmd.speed_m_s is None
    assert gcs.command_long(mav.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, 95.0, lon, 5) == []
    assert (
        gcs.command_int(
            mav.MAV_CMD_DO_REPOSITION,
            mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
            x=frames.deg_to_e7(lat),
            y=frames.deg_to_e7(lon),
            z=5,
        )
        == []
    )
    assert [a.result for a in gcs.acks()] == [MavResult.DENIED] * 2


# --------------------------------------------------------------------------------------------
# setpoints
# --------------------------------------------------------------------------------------------


def _local(
    frame: int, mask: int, x=0.0, y=0.0, z=0.0, vx=0.0, vy=0.0, vz=0.0, yaw=0.0, yaw_rate=0.0
):
    return mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, mask, x, y, z, vx, vy, vz, 0, 0, 0, yaw, yaw_rate
    )


POS_YAW = 0x09F8  # MAVSDK offboard position + yaw
POS = 0x0DF8
VEL_YAW = 0x09C7  # MAVSDK velocity NED + yaw
VEL = 0x0DC7
VEL_YAW_RATE = 0x05C7  # MAVSDK velocity body + yaw rate
POS_VEL = 0x0DC0


def test_local_ned_position_and_yaw_as_mavsdk_sends_them():
    ep, gcs = make()
    (sp,) = gcs.send(_local(mav.MAV_FRAME_LOCAL_NED, POS_YAW, x=10, y=5, z=-3, yaw=math.pi / 2))
    assert isinstance(sp, PositionTarget)
    assert sp.origin.reply is ReplyKind.NONE
    np.testing.assert_allclose(sp.pos_enu_m, (5, 10, 3))
    assert sp.vel_enu_m_s is None and sp.yaw_rate_rad_s is None
    assert sp.yaw_rad == pytest.approx(0.0, abs=1e-6)  # NED yaw 90 deg = East = psi 0


@pytest.mark.parametrize(
    ("mask", "has"),
    [
        (POS, {"pos"}),
        (POS_YAW, {"pos", "yaw"}),
        (VEL, {"vel"}),
        (VEL_YAW, {"vel", "yaw"}),
        (VEL_YAW_RATE, {"vel", "yaw_rate"}),
        (POS_VEL, {"pos", "vel"}),
        (POS_VEL & ~0x0400, {"pos", "vel", "yaw"}),
        (0x0000, {"pos", "vel", "yaw", "yaw_rate"}),  # accel given with pos/vel: ignored
    ],
)
def test_type_mask_combinations(mask, has):
    ep, gcs = make()
    (sp,) = gcs.send(_local(mav.MAV_FRAME_LOCAL_NED, mask, 1, 2, -3, 0.5, 0.1, -0.2, 0.3, 0.4))
    got = {
        name
        for name, value in (
            ("pos", sp.pos_enu_m),
            ("vel", sp.vel_enu_m_s),
            ("yaw", sp.yaw_rad),
            ("yaw_rate", sp.yaw_rate_rad_s),
        )
        if value is not None
    }
    assert got == has
    if sp.vel_enu_m_s is not None:
        np.testing.assert_allclose(sp.vel_enu_m_s, (0.1, 0.5, 0.2), rtol=1e-6)
    if sp.yaw_rate_rad_s is not None:
        assert sp.yaw_rate_rad_s == pytest.approx(-0.4)


@pytest.mark.parametrize(
    "mask",
    [
        0x0FFF,  # nothing
        0x0E3F,  # acceleration only
        0x0DF9,  # part of the position group
        0x0DFA & ~0x0004,
        0x0E38,  # FORCE_SET with the acceleration fields in use
    ],
)
def test_refused_type_masks_warn_and_produce_nothing(mask):
    ep, gcs = make()
    assert gcs.send(_local(mav.MAV_FRAME_LOCAL_NED, mask, 1, 2, 3)) == []
    assert len(gcs.texts()) == 1


def test_force_bit_without_acceleration_is_ignored_as_arducopter_does():
    ep, gcs = make()
    (sp,) = gcs.send(_local(mav.MAV_FRAME_LOCAL_NED, 0x0FF8, 1, 2, 3))  # "position only"
    np.testing.assert_allclose(sp.pos_enu_m, (2.0, 1.0, -3.0))
    assert sp.vel_enu_m_s is None and sp.yaw_rad is None


def test_setpoint_frames_offset_and_body():
    ep, gcs = make()
    psi = math.radians(30.0)
    here = VehicleSnapshot(now_us=0, pos_enu_m=(1.0, 2.0, 5.0), euler_rad=(0.0, 0.0, psi))
    gcs.poll(here)
    (sp,) = gcs.send(_local(mav.MAV_FRAME_LOCAL_OFFSET_NED, POS, x=1.0, y=0.0, z=-1.0))
    np.testing.assert_allclose(sp.pos_enu_m, (1.0, 3.0, 6.0))
    (sp,) = gcs.send(
        _local(mav.MAV_FRAME_BODY_OFFSET_NED, POS_YAW, x=2.0, y=0.0, z=0.0, yaw=math.radians(10))
    )
    # 2 m forward along the nose (psi = 30 deg from East, counter-clockwise)
    np.testing.assert_allclose(
        sp.pos_enu_m, (1 + 2 * math.cos(psi), 2 + 2 * math.sin(psi), 5), atol=1e-9
    )
    assert sp.yaw_rad == pytest.approx(psi - math.radians(10))  # 10 deg clockwise of the nose
    (sp,) = gcs.send(_local(mav.MAV_FRAME_BODY_NED, VEL, vx=0.0, vy=1.0, vz=0.0))
    # 1 m/s to the right of the nose
    np.testing.assert_allclose(sp.vel_enu_m_s, (math.sin(psi), -math.cos(psi), 0), atol=1e-7)
    assert gcs.send(_local(mav.MAV_FRAME_BODY_FRD, POS, 1, 1, 1)) == []
    assert gcs.send(_local(mav.MAV_FRAME_LOCAL_NED, POS, math.nan, 0, 0)) == []
    assert gcs.send(_local(mav.MAV_FRAME_LOCAL_NED, VEL, vx=1e4)) == []
    assert gcs.send(_local(mav.MAV_FRAME_LOCAL_NED, POS, 1e7, 0, 0)) == []


def _global(frame: int, mask: int, lat: float, lon: float, alt: float, yaw=0.0):
    return mav.MAVLink_set_position_target_global_int_message(
        0,
        1,
        1,
        frame,
        mask,
        frames.deg_to_e7(lat),
        frames.deg_to_e7(lon),
        alt,
        0,
        0,
        0,
        0,
        0,
        0,
        yaw,
        0,
    )


def test_global_int_setpoints():
    ep, gcs = make()
    lat, lon = HOME.lat_deg, HOME.lon_deg + 1e-4
    (sp,) = gcs.send(_global(mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, POS, lat, lon, 10.0))
    expected = frames.geodetic_to_enu(HOME, lat, lon, HOME.alt_amsl_m + 10.0)
    np.testing.assert_allclose(sp.pos_enu_m, expected, atol=1e-3)
    (sp,) = gcs.send(_global(mav.MAV_FRAME_GLOBAL_INT, POS, lat, lon, HOME.alt_amsl_m + 10.0))
    np.testing.assert_allclose(sp.pos_enu_m, expected, atol=1e-3)
    assert gcs.send(_global(mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, POS, lat, lon, 10)) == []
    assert gcs.send(_global(mav.MAV_FRAME_GLOBAL_INT, POS, lat, lon, math.inf)) == []
    assert gcs.send(_global(mav.MAV_FRAME_GLOBAL_INT, POS, 0.0, 0.0, 10)) == []  # far away


def test_bad_setpoint_warnings_are_rate_limited():
    ep, gcs = make()
    for _ in range(20):
        gcs.send(_local(mav.MAV_FRAME_LOCAL_NED, 0x0FFF))
        gcs.now_us += 50_000
    assert len(gcs.texts()) == 1


# --------------------------------------------------------------------------------------------
# addressing and small services
# --------------------------------------------------------------------------------------------


def test_messages_for_other_systems_and_components_are_ignored():
    ep, gcs = make()
    assert gcs.command_long(mav.MAV_CMD_NAV_LAND, target=(7, 1)) == []
    assert gcs.command_long(mav.MAV_CMD_NAV_LAND, target=(1, 100)) == []  # a camera
    assert gcs.inbox == []
    assert len(gcs.command_long(mav.MAV_CMD_NAV_LAND, target=(0, 0))) == 1
    assert ep.stats.rx_ignored == 2


def test_own_messages_looped_back_are_ignored():
    ep, gcs = make()
    own = Packer(1, 1).pack(mav.MAVLink_command_long_message(1, 1, 21, 0, 0, 0, 0, 0, 0, 0, 0))
    assert gcs.send_raw(own) == [] and gcs.inbox == []


def test_gcs_heartbeat_time_is_recorded():
    ep, gcs = make()
    assert ep.last_gcs_heartbeat_us is None
    gcs.now_us = 1_234_000
    gcs.heartbeat()
    assert ep.last_gcs_heartbeat_us == 1_234_000
    # a vehicle's heartbeat is not a GCS's
    gcs.now_us = 9 * SECOND
    gcs.send(mav.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3))
    assert ep.last_gcs_heartbeat_us == 1_234_000
    assert ep.gcs_heartbeats == {(0, 255, 190): 1_234_000}


def test_timesync_answered_with_sim_time():
    ep, gcs = make()
    gcs.now_us = 5 * SECOND
    gcs.send(mav.MAVLink_timesync_message(0, 123456789))
    (ts,) = gcs.take("TIMESYNC")
    assert ts.ts1 == 123456789 and ts.tc1 == 5 * SECOND * 1000
    gcs.send(mav.MAVLink_timesync_message(42, 7))  # a reply, not a request
    assert gcs.take("TIMESYNC") == []


def test_ftp_is_nakked_at_once():
    ep, gcs = make()
    ts, tc = gcs.target
    name = b"@PARAM/param.pck"
    payload = bytes([7, 0, 0, 4, len(name), 0, 0, 0, 0, 0, 0, 0]) + name
    gcs.send(mav.MAVLink_file_transfer_protocol_message(0, ts, tc, list(payload.ljust(251, b"\0"))))
    (reply,) = gcs.take("FILE_TRANSFER_PROTOCOL")
    body = bytes(reply.payload)
    assert (reply.target_system, reply.target_component) == (255, 190)
    assert body[0] | body[1] << 8 == 8  # seq + 1
    assert body[3] == 129 and body[5] == 4  # NAK of OpenFileRO
    assert body[4] == 1 and body[12] == 10  # FileNotFound
    gcs.send(mav.MAVLink_file_transfer_protocol_message(0, ts, tc, [9, 0, 0, 1] + [0] * 247))
    (reply,) = gcs.take("FILE_TRANSFER_PROTOCOL")
    assert bytes(reply.payload)[3] == 128  # TerminateSession: ACK


def test_statustext_chunks_long_messages():
    ep, gcs = make()
    ep.statustext(Severity.INFO, "x" * 120)
    gcs._deliver(ep.flush())
    chunks = gcs.take("STATUSTEXT")
    assert [len(c.text) for c in chunks] == [50, 50, 20]
    assert len({c.id for c in chunks}) == 1 and [c.chunk_seq for c in chunks] == [0, 1, 2]


def test_mission_events_and_runtime_announcements():
    ep, gcs = make()
    ep.mission_item_reached(3)
    ep.set_mission_current(4)
    ep.heartbeat()
    gcs._deliver(ep.flush())
    assert gcs.take("MISSION_ITEM_REACHED")[0].seq == 3
    assert gcs.take("MISSION_CURRENT")[0].seq == 4
    assert gcs.count("HEARTBEAT") == 1


def test_on_message_hook_sees_both_directions():
    seen = []
    ep = MavlinkEndpoint(
        ParamStore(),
        on_message=lambda d, link, t, raw, msg: seen.append((d, link, t, msg.get_type(), raw[:1])),
    )
    gcs = FakeGcs(ep, link_id=3)
    gcs.now_us = 77
    gcs.command_long(31999)
    assert ("in", 3, 77, "COMMAND_LONG", b"\xfd") in seen
    assert ("out", 3, 77, "COMMAND_ACK", b"\xfd") in seen
    gcs.poll()
    assert any(s[0] == "out" and s[1] is None and s[3] == "HEARTBEAT" for s in seen)


def test_all_outgoing_frames_are_mavlink2_with_one_sequence():
    ep, gcs = make()
    out = ep.poll(VehicleSnapshot(now_us=SECOND))
    assert out and all(data[0] == 0xFD for _, data in out)
    seqs = [data[4] for _, data in out]
    assert seqs == [(seqs[0] + i) % 256 for i in range(len(seqs))]


def test_relative_yaw_needs_a_valid_vehicle_yaw():
    ep, gcs = make()
    gcs.poll(VehicleSnapshot(now_us=0, euler_rad=(0.0, 0.0, math.nan)))
    flags = mav.MAV_DO_REPOSITION_FLAGS_RELATIVE_YAW
    assert (
        gcs.command_long(
            mav.MAV_CMD_DO_REPOSITION,
            -1,
            flags,
            0,
            10.0,
            HOME.lat_deg,
            HOME.lon_deg,
            HOME.alt_amsl_m + 5,
        )
        == []
    )
    assert gcs.acks()[0].result == MavResult.TEMPORARILY_REJECTED
    assert gcs.send(_local(mav.MAV_FRAME_BODY_OFFSET_NED, POS_VEL & ~0x0400, 1, 0, 0)) == []


def test_a_failing_hook_does_not_break_the_link():
    def broken(*args):
        raise RuntimeError("disk full")

    ep = MavlinkEndpoint(ParamStore(), on_message=broken)
    gcs = FakeGcs(ep)
    gcs.command_long(31999)
    assert [a.result for a in gcs.acks()] == [MavResult.UNSUPPORTED]
    assert ep.stats.hook_errors == 2 and ep.stats.handler_errors == 0


def test_benign_refusals_at_connect_send_no_warning():
    """Regression (issue 13): QGroundControl asks at connect for messages a vehicle may not have
    (COMPONENT_METADATA 397, COMPONENT_INFORMATION 395, AVAILABLE_MODES 435, the gimbal probe
    GIMBAL_MANAGER_INFORMATION 280) and sets intervals; each was refused with a WARNING
    STATUSTEXT, which QGroundControl shows the pilot. Now: the ACK alone."""
    ep, gcs = make()
    for msg_id in (395, 435, 280, 12345):  # (397, COMPONENT_METADATA, is answered now)
        gcs.command_long(mav.MAV_CMD_REQUEST_MESSAGE, msg_id)
    gcs.command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 435, 1_000_000)
    assert [a.result for a in gcs.acks()] == [MavResult.UNSUPPORTED] * 5
    assert gcs.texts() == []
    gcs.command_long(mav.MAV_CMD_REQUEST_MESSAGE, math.nan)  # a bad argument still says why
    assert gcs.acks()[0].result == MavResult.DENIED and gcs.texts()


# --------------------------------------------------------------------------------------------
# the vehicle's snapshot on demand (issue 14)
# --------------------------------------------------------------------------------------------


class _Source:
    """A vehicle's snapshot source that counts its calls; its home moves on request."""

    def __init__(self):
        self.now_us = 0
        self.calls = 0
        self.home = HOME

    def __call__(self) -> VehicleSnapshot:
        self.calls += 1
        return VehicleSnapshot(now_us=self.now_us, home=self.home)


def test_a_snapshot_source_is_called_only_when_something_needs_the_vehicle():
    ep = MavlinkEndpoint(ParamStore())
    src = _Source()
    polls = 0
    for t in range(0, 10 * SECOND, 20_000):  # 10 s polled at 50 Hz, the runtime's rate
        src.now_us = t
        ep.poll(src, t)
        polls += 1
    # the default streams (the fastest at 10 Hz) need ~a fifth of the polls, never two calls
    # at one time
    assert 0 < src.calls <= polls // 4, (src.calls, polls)
    before = src.calls
    ep.poll(src, src.now_us)
    ep.heartbeat()  # the vehicle at the same time: built already
    assert src.calls <= before + 1


def test_a_command_between_polls_sees_the_vehicle_as_it_is_now():
    """A GLOBAL-frame takeoff is checked against the vehicle at the command's time, not the
    snapshot of the last stream (which may be a second old at low rates)."""
    ep = MavlinkEndpoint(ParamStore())
    gcs = FakeGcs(ep)
    src = _Source()
    ep.poll(src, 0)
    moved = frames.Home(HOME.lat_deg, HOME.lon_deg, HOME.alt_amsl_m + 100.0)
    src.now_us, src.home = 40_000, moved  # no poll since: the vehicle moved its home
    gcs.now_us = 40_000
    (cmd,) = gcs.command_int(mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_FRAME_GLOBAL, z=moved.alt_amsl_m + 7)
    assert cmd.alt_m == pytest.approx(7.0)  # above the home of now, not 107 m


def test_an_invalidated_snapshot_is_built_again_at_the_same_time():
    """Review of 384fe42: the snapshot was cached by simulated time alone, so a second
    datagram decided at the same time as a first that moved the home was checked against the
    old home. The runtime invalidates it after each command and each control period."""
    ep = MavlinkEndpoint(ParamStore())
    gcs = FakeGcs(ep)
    src = _Source()
    ep.poll(src, 0)
    gcs.now_us = 0
    src.home = frames.Home(HOME.lat_deg, HOME.lon_deg, HOME.alt_amsl_m + 100.0)
    (cmd,) = gcs.command_int(mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_FRAME_GLOBAL, z=HOME.alt_amsl_m + 7)
    assert cmd.alt_m == pytest.approx(7.0)  # the same time, not invalidated: built once
    ep.invalidate_snapshot()
    (cmd,) = gcs.command_int(mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_FRAME_GLOBAL,
                             z=src.home.alt_amsl_m + 7)
    assert cmd.alt_m == pytest.approx(7.0)  # against the new home
