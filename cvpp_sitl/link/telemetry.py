"""Telemetry: VehicleSnapshot -> MAVLink messages, the stream table and its rate scheduler.

Every encoder is a pure function of one snapshot; NED/FRD and geodetic values come from
:mod:`cvpp_sitl.model.frames`. Encoders never raise on a bad snapshot: non-finite or out-of-range
values are clamped to what the wire field can hold (floats to +-FLT_MAX, NaN position to 0), so a
diverged simulation still produces telemetry.

Default rates (Hz of simulated time) and the REQUEST_DATA_STREAM group (ArduPilot's mapping) of
each streamed message, the table :data:`STREAMS`:

==================== ======= ==================
message              rate    group
==================== ======= ==================
HEARTBEAT            1       (none)
SYS_STATUS           2       EXTENDED_STATUS
GPS_RAW_INT          2       EXTENDED_STATUS
MISSION_CURRENT      1       EXTENDED_STATUS
EXTENDED_SYS_STATE   1       EXTENDED_STATUS
SERVO_OUTPUT_RAW     4       RC_CHANNELS
RC_CHANNELS          2       RC_CHANNELS
GLOBAL_POSITION_INT  5       POSITION
LOCAL_POSITION_NED   5       POSITION
ATTITUDE             10      EXTRA1
ATTITUDE_QUATERNION  10      EXTRA1
VFR_HUD              4       EXTRA2
BATTERY_STATUS       1       EXTRA3
SYSTEM_TIME          1       EXTRA3
CVPP_STATUS          4       EXTRA3
HOME_POSITION        0.5     (none; only once home is set)
SIMSTATE             4       EXTRA3 (the simulator's truth; the rest is the estimate)
FENCE_STATUS         1       EXTENDED_STATUS (only while the fence is enabled)
RAW_IMU              2       RAW_SENSORS
SCALED_IMU           2       RAW_SENSORS
SCALED_PRESSURE      2       RAW_SENSORS
EKF_STATUS_REPORT    1       EXTRA3
VIBRATION            1       EXTRA3
WIND                 1       EXTRA3
==================== ======= ==================

BATTERY_STATUS and SYS_STATUS carry the onboard battery monitor's readings (voltage, current,
consumed charge and energy, remaining, time remaining, charge state from the failsafe level);
with BATT_MONITOR 0 the battery is absent (SYS_STATUS voltage UINT16_MAX, BATTERY_STATUS not
sent). SYS_STATUS has the GEOFENCE bit present always, enabled while the fence is on and healthy
unless breached.

Rates are global (all links get the same stream); SET_MESSAGE_INTERVAL and REQUEST_DATA_STREAM
from any client change them for everyone, last request wins. A message is sent at most once per
poll, so a rate above the runtime's poll rate is capped by it. Requested intervals are raised to
each message's minimum, :func:`min_interval_us`: a tenth of its default interval and never below
20 ms (50 Hz), so one request cannot make the vehicle send more than about 8 times its default
traffic (SET_MESSAGE_INTERVAL of 1 us on every stream once made 130 KB/s).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from cvpp_sitl.autopilot.modes import MODES
from cvpp_sitl.autopilot.snapshot import VehicleSnapshot
from cvpp_sitl.autopilot.vocabulary import CopterMode
from cvpp_sitl.model import frames

from .dialect import CvppStatusFlags
from .dialect import mavlink as mav

__all__ = [
    "StreamDef",
    "STREAMS",
    "STREAMS_BY_ID",
    "StreamScheduler",
    "heartbeat",
    "base_mode",
    "system_status",
    "encode",
    "SENSORS_PRESENT",
    "MIN_STREAM_INTERVAL_US",
    "min_interval_us",
]

FLT_MAX = 3.4028234663852886e38
UINT16_MAX = 65535
INT16_MIN, INT16_MAX = -32768, 32767
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1

# ArduCopter modes that run position control (HEARTBEAT base_mode GUIDED_ENABLED).
_GUIDED_MODES = frozenset(m for m, info in MODES.items() if info.position_control)

SENSORS_PRESENT = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_GPS
    | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mav.MAV_SYS_STATUS_AHRS
    | mav.MAV_SYS_STATUS_SENSOR_BATTERY
    | mav.MAV_SYS_STATUS_PREARM_CHECK
)


# --- wire-safe conversions ------------------------------------------------------------------
def _f32(x: float) -> float:
    """A value a float32 field can hold: finite values clamped to +-FLT_MAX, NaN/inf kept."""
    x = float(x)
    if math.isfinite(x) and abs(x) > FLT_MAX:
        return math.copysign(FLT_MAX, x)
    return x


def _fin(x: float, default: float = 0.0) -> float:
    """``x`` if finite, else ``default`` (for fields where NaN means nothing to a client)."""
    x = float(x)
    return x if math.isfinite(x) else default


def _int(x: float, lo: int, hi: int, default: int = 0) -> int:
    """Round and clamp to [lo, hi]; non-finite gives ``default``."""
    x = float(x)
    if not math.isfinite(x):
        return default
    return int(min(max(round(x), lo), hi))


# --- frame conversions of one vector in plain floats (issue 14) ------------------------------
# model/frames.py's numpy functions on a single vector cost 5-40 µs each (small-array
# overhead). These do the same float operations in the same order, so every value is bit for
# bit the same (tests/test_telemetry_speed.py checks them against frames' functions).
_RZ90_W = _RZ90_Z = math.sqrt(0.5)  # frames._Q_RZ_90 = (w, 0, 0, z)


def _ned(v) -> tuple[float, float, float]:
    """:func:`frames.enu_to_ned` of one world vector (E, N, U) -> (N, E, D)."""
    x, y, z = v
    return (float(y), float(x), -float(z))


def _frd(v) -> tuple[float, float, float]:
    """:func:`frames.flu_to_frd` of one body vector (a product by (1, -1, -1), as numpy's)."""
    x, y, z = v
    return (float(x) * 1.0, float(y) * -1.0, float(z) * -1.0)


def _quat_ned(q) -> tuple[float, float, float, float]:
    """:func:`frames.quat_paper_to_mavlink` of one quaternion: Rz(pi/2) * (w, x, -y, -z)."""
    w, x, y, z = q
    bw, bx, by, bz = float(w) * 1.0, float(x) * 1.0, float(y) * -1.0, float(z) * -1.0
    aw, ax, ay, az = _RZ90_W, 0.0, 0.0, _RZ90_Z
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _yaw_ned(psi_rad: float) -> float:
    """:func:`frames.psi_to_yaw_ned` of one angle (Python's float % is numpy's np.mod)."""
    return math.pi - (math.pi - (math.pi / 2 - float(psi_rad))) % (2.0 * math.pi)


def _attitude_ned_angles(roll_rad: float, pitch_rad: float, psi_rad: float
                         ) -> tuple[float, float, float]:
    """:func:`frames.euler_paper_to_mavlink` of one attitude, as floats."""
    return float(roll_rad), float(-pitch_rad), _yaw_ned(psi_rad)


def _time_boot_ms(now_us: int) -> int:
    return (now_us // 1000) % 2**32


def _e7(angle_deg: float) -> int:
    return _int(angle_deg * 1e7, INT32_MIN, INT32_MAX)


def _mm(length_m: float) -> int:
    return _int(length_m * 1000.0, INT32_MIN, INT32_MAX)


def _psi(snap: VehicleSnapshot) -> float:
    return _fin(snap.euler_rad[2])


# --- the encoders ---------------------------------------------------------------------------
def base_mode(snap: VehicleSnapshot) -> int:
    """HEARTBEAT.base_mode as ArduCopter sets it (docs/clients.md)."""
    mode = (
        mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        | mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    )
    if snap.custom_mode in _GUIDED_MODES:
        mode |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
    if snap.armed:
        mode |= mav.MAV_MODE_FLAG_SAFETY_ARMED
    return mode


def system_status(snap: VehicleSnapshot) -> int:
    """STANDBY on the ground disarmed, ACTIVE armed or airborne, CRITICAL in failsafe."""
    if snap.failsafe:
        return mav.MAV_STATE_CRITICAL
    if snap.armed or not snap.on_ground:
        return mav.MAV_STATE_ACTIVE
    return mav.MAV_STATE_STANDBY


def heartbeat(snap: VehicleSnapshot) -> mav.MAVLink_message:
    return mav.MAVLink_heartbeat_message(
        type=mav.MAV_TYPE_QUADROTOR,
        autopilot=mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode=base_mode(snap),
        custom_mode=int(snap.custom_mode),
        system_status=system_status(snap),
        mavlink_version=3,
    )


def _sys_status(snap: VehicleSnapshot) -> mav.MAVLink_message:
    present = SENSORS_PRESENT | mav.MAV_SYS_STATUS_GEOFENCE
    if not snap.battery_present:
        present &= ~mav.MAV_SYS_STATUS_SENSOR_BATTERY
    enabled = present if snap.fence_enabled else present & ~mav.MAV_SYS_STATUS_GEOFENCE
    health = present
    if snap.fence_breached:
        health &= ~mav.MAV_SYS_STATUS_GEOFENCE
    if snap.battery_level:  # a battery failsafe (ArduPilot: the battery is unhealthy)
        health &= ~mav.MAV_SYS_STATUS_SENSOR_BATTERY
    if not snap.gps_ok:
        health &= ~mav.MAV_SYS_STATUS_SENSOR_GPS
    if not snap.prearm_ok:
        health &= ~mav.MAV_SYS_STATUS_PREARM_CHECK
    if snap.fault_law_active:
        health &= ~mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION  # yaw is not controllable (sec. 4.2)
    current = snap.battery_current_a
    voltage = (_int(snap.battery_voltage_v * 1000.0, 0, UINT16_MAX - 1, UINT16_MAX)
               if snap.battery_present else UINT16_MAX)
    return mav.MAVLink_sys_status_message(
        onboard_control_sensors_present=present,
        onboard_control_sensors_enabled=enabled,
        onboard_control_sensors_health=health,
        load=100,
        voltage_battery=voltage,
        current_battery=-1 if current is None else _int(current * 100.0, -1, INT16_MAX, -1),
        battery_remaining=_percent(snap.battery_remaining_pct),
        drop_rate_comm=0,
        errors_comm=0,
        errors_count1=0,
        errors_count2=0,
        errors_count3=0,
        errors_count4=0,
    )


def _course_cdeg(snap: VehicleSnapshot) -> int:
    ve, vn = _fin(snap.vel_enu_m_s[0]), _fin(snap.vel_enu_m_s[1])
    if math.hypot(ve, vn) < 0.1:
        return UINT16_MAX  # unknown: not moving
    return frames.heading_cdeg(math.atan2(vn, ve))  # direction of travel as a paper yaw


def _gps_raw_int(snap: VehicleSnapshot) -> mav.MAVLink_message:
    lat, lon, alt = snap.geodetic
    ok = snap.gps_ok and math.isfinite(lat)
    return mav.MAVLink_gps_raw_int_message(
        time_usec=snap.now_us,
        fix_type=mav.GPS_FIX_TYPE_3D_FIX if ok else mav.GPS_FIX_TYPE_NO_FIX,
        lat=_e7(lat),
        lon=_e7(lon),
        alt=_mm(alt),
        eph=80,  # HDOP 0.8
        epv=120,  # VDOP 1.2
        vel=_int(snap.groundspeed_m_s * 100.0, 0, UINT16_MAX - 1),
        cog=_course_cdeg(snap),
        satellites_visible=12 if ok else 0,
        alt_ellipsoid=_mm(alt),
        h_acc=300,
        v_acc=500,
        vel_acc=100,
        hdg_acc=0,
        yaw=0,  # no GPS yaw
    )


def _global_position_int(snap: VehicleSnapshot) -> mav.MAVLink_message:
    lat, lon, alt = snap.geodetic
    vel_ned = _ned([_fin(v) for v in snap.vel_enu_m_s])
    return mav.MAVLink_global_position_int_message(
        time_boot_ms=_time_boot_ms(snap.now_us),
        lat=_e7(lat),
        lon=_e7(lon),
        alt=_mm(alt),
        relative_alt=_mm(snap.alt_rel_m),
        vx=_int(vel_ned[0] * 100.0, INT16_MIN, INT16_MAX),
        vy=_int(vel_ned[1] * 100.0, INT16_MIN, INT16_MAX),
        vz=_int(vel_ned[2] * 100.0, INT16_MIN, INT16_MAX),
        hdg=frames.heading_cdeg(_psi(snap)),
    )


def _local_position_ned(snap: VehicleSnapshot) -> mav.MAVLink_message:
    pos = _ned([_f32(v) for v in snap.pos_enu_m])
    vel = _ned([_f32(v) for v in snap.vel_enu_m_s])
    return mav.MAVLink_local_position_ned_message(
        time_boot_ms=_time_boot_ms(snap.now_us),
        x=_f32(pos[0]),
        y=_f32(pos[1]),
        z=_f32(pos[2]),
        vx=_f32(vel[0]),
        vy=_f32(vel[1]),
        vz=_f32(vel[2]),
    )


def _attitude_ned(snap: VehicleSnapshot) -> tuple[tuple[float, float, float], list[float]]:
    angles = _attitude_ned_angles(*(_fin(v) for v in snap.euler_rad))
    rates = _frd([_f32(v) for v in snap.body_rates_flu_rad_s])
    return angles, [_f32(v) for v in rates]


def _attitude(snap: VehicleSnapshot) -> mav.MAVLink_message:
    (roll, pitch, yaw), rates = _attitude_ned(snap)
    return mav.MAVLink_attitude_message(
        time_boot_ms=_time_boot_ms(snap.now_us),
        roll=roll,
        pitch=pitch,
        yaw=yaw,
        rollspeed=rates[0],
        pitchspeed=rates[1],
        yawspeed=rates[2],
    )


def _attitude_quaternion(snap: VehicleSnapshot) -> mav.MAVLink_message:
    q = [_fin(v) for v in snap.quat_wxyz]
    if math.fsum(v * v for v in q) == 0.0:
        q = [1.0, 0.0, 0.0, 0.0]
    q_ned = _quat_ned(q)
    _, rates = _attitude_ned(snap)
    return mav.MAVLink_attitude_quaternion_message(
        time_boot_ms=_time_boot_ms(snap.now_us),
        q1=float(q_ned[0]),
        q2=float(q_ned[1]),
        q3=float(q_ned[2]),
        q4=float(q_ned[3]),
        rollspeed=rates[0],
        pitchspeed=rates[1],
        yawspeed=rates[2],
        repr_offset_q=[0.0, 0.0, 0.0, 0.0],  # not used
    )


def _vfr_hud(snap: VehicleSnapshot) -> mav.MAVLink_message:
    speed = _f32(snap.groundspeed_m_s)
    return mav.MAVLink_vfr_hud_message(
        airspeed=speed,  # no airspeed sensor: ground speed, as ArduCopter without one
        groundspeed=speed,
        heading=frames.vfr_hud_heading_deg(_psi(snap)),
        throttle=_int(snap.throttle_pct, 0, 100),
        alt=_f32(snap.alt_amsl_m),
        climb=_f32(snap.climb_rate_m_s),
    )


def _extended_sys_state(snap: VehicleSnapshot) -> mav.MAVLink_message:
    return mav.MAVLink_extended_sys_state_message(
        vtol_state=mav.MAV_VTOL_STATE_UNDEFINED, landed_state=int(snap.landed_state)
    )


def home_position(snap: VehicleSnapshot) -> mav.MAVLink_message | None:
    """HOME_POSITION, or None while home is not set; x, y, z: home in the local NED frame
    (0 until MAV_CMD_DO_SET_HOME or an arming elsewhere moves it from the origin)."""
    if not snap.home_set:
        return None
    home = snap.home
    local = frames.enu_to_ned([_fin(v) for v in snap.home_enu_m])
    return mav.MAVLink_home_position_message(
        latitude=_e7(home.lat_deg),
        longitude=_e7(home.lon_deg),
        altitude=_mm(home.alt_amsl_m),
        x=_f32(local[0]),
        y=_f32(local[1]),
        z=_f32(local[2]),
        q=[1.0, 0.0, 0.0, 0.0],
        approach_x=0.0,
        approach_y=0.0,
        approach_z=0.0,
        time_usec=snap.now_us,
    )


def _percent(value: float | None) -> int:
    return -1 if value is None else _int(value, 0, 100, -1)


# battery failsafe level (autopilot.battery.BatteryLevel) -> MAV_BATTERY_CHARGE_STATE
_CHARGE_STATES = (mav.MAV_BATTERY_CHARGE_STATE_OK, mav.MAV_BATTERY_CHARGE_STATE_LOW,
                  mav.MAV_BATTERY_CHARGE_STATE_CRITICAL)


def _battery_status(snap: VehicleSnapshot) -> mav.MAVLink_message | None:
    if not snap.battery_present:
        return None  # no monitor (BATT_MONITOR 0): no battery to report, as ArduPilot
    voltage_mv = _int(snap.battery_voltage_v * 1000.0, 0, UINT16_MAX - 1, UINT16_MAX)
    current = snap.battery_current_a
    consumed, energy, left = (snap.battery_consumed_mah, snap.battery_energy_wh,
                              snap.battery_time_remaining_s)
    return mav.MAVLink_battery_status_message(
        id=0,
        battery_function=mav.MAV_BATTERY_FUNCTION_ALL,
        type=mav.MAV_BATTERY_TYPE_LIPO,
        temperature=INT16_MAX,  # unknown
        voltages=[voltage_mv] + [UINT16_MAX] * 9,  # cells unknown: total in cell 0
        current_battery=-1 if current is None else _int(current * 100.0, -1, INT16_MAX, -1),
        current_consumed=-1 if consumed is None else _int(consumed, 0, INT32_MAX, -1),
        energy_consumed=-1 if energy is None else _int(energy * 36.0, 0, INT32_MAX, -1),  # hJ
        battery_remaining=_percent(snap.battery_remaining_pct),
        time_remaining=0 if left is None else _int(left, 0, INT32_MAX, 0),
        charge_state=_CHARGE_STATES[min(max(int(snap.battery_level), 0), 2)],
        voltages_ext=[0, 0, 0, 0],
        mode=0,
        fault_bitmask=0,
    )


def mission_current(snap: VehicleSnapshot, seq: int | None = None) -> mav.MAVLink_message:
    """MISSION_CURRENT with the snapshot's mission state (``seq`` overrides the snapshot's)."""
    total = snap.mission_total
    if total <= 0:
        state = mav.MISSION_STATE_NO_MISSION
    elif snap.mission_finished:
        state = mav.MISSION_STATE_COMPLETE
    elif snap.mission_active:
        state = mav.MISSION_STATE_ACTIVE
    elif snap.mission_seq > 1:
        state = mav.MISSION_STATE_PAUSED
    else:
        state = mav.MISSION_STATE_NOT_STARTED
    return mav.MAVLink_mission_current_message(
        seq=_int(snap.mission_seq if seq is None else seq, 0, UINT16_MAX),
        total=UINT16_MAX if total <= 0 else _int(total, 0, UINT16_MAX - 1),
        mission_state=state,
        mission_mode=1 if snap.custom_mode == CopterMode.AUTO else 2,
    )


def pitch_to_pwm(pitch_rad: float, limit_rad: float) -> int:
    """Servo PWM [us]: 1000..2000 for -alpha_sat..+alpha_sat (1500 = zero pitch)."""
    if not (math.isfinite(limit_rad) and limit_rad > 0.0):
        return 1500
    return _int(1500.0 + 500.0 * _fin(pitch_rad) / limit_rad, 1000, 2000, 1500)


def _servo_output_raw(snap: VehicleSnapshot) -> mav.MAVLink_message:
    pwm = [pitch_to_pwm(a, snap.pitch_limit_rad) for a in snap.pitch_cmd_rad]
    return mav.MAVLink_servo_output_raw_message(
        time_usec=snap.now_us % 2**32,
        port=0,
        servo1_raw=pwm[0],
        servo2_raw=pwm[1],
        servo3_raw=pwm[2],
        servo4_raw=pwm[3],
        servo5_raw=0,
        servo6_raw=0,
        servo7_raw=0,
        servo8_raw=0,
    )


def _rc_channels(snap: VehicleSnapshot) -> mav.MAVLink_message:
    """RC_CHANNELS: what the vehicle receives on channels 1..18 (overrides, MANUAL_CONTROL).

    ``chancount`` is the highest channel holding a value; a channel without one is UINT16_MAX
    (MAVLink's "unused"). RSSI is UINT8_MAX (unknown): there is no radio receiver.
    """
    pwm = list(snap.rc_channels_pwm[:18]) + [0] * (18 - len(snap.rc_channels_pwm[:18]))
    count = max((i + 1 for i, v in enumerate(pwm) if v), default=0)
    chans = [_int(v, 0, UINT16_MAX - 1) if v else UINT16_MAX for v in pwm]
    return mav.MAVLink_rc_channels_message(_time_boot_ms(snap.now_us), count, *chans, 255)


def cvpp_flags(snap: VehicleSnapshot) -> CvppStatusFlags:
    flags = CvppStatusFlags(0)
    if snap.stuck_prop:
        flags |= CvppStatusFlags.FAULT_PRESENT
    if snap.fault_law_active:
        flags |= CvppStatusFlags.FAULT_LAW_ACTIVE
    if snap.zero_spin_achievable:
        flags |= CvppStatusFlags.ZERO_SPIN_ACHIEVABLE
    if snap.omega0_auto:
        flags |= CvppStatusFlags.OMEGA0_AUTO
    limit = snap.pitch_limit_rad
    if any(abs(_fin(a)) >= 0.999 * limit for a in snap.pitch_cmd_rad):
        flags |= CvppStatusFlags.PITCH_SATURATED
    return flags


def _cvpp_status(snap: VehicleSnapshot) -> mav.MAVLink_message:
    return mav.MAVLink_cvpp_status_message(
        time_boot_ms=_time_boot_ms(snap.now_us),
        stuck_angle_rad=_f32(snap.stuck_angle_rad) if snap.stuck_prop else 0.0,
        omega0_rad_s=_f32(snap.omega0_rad_s),
        omega0_target_rad_s=_f32(snap.omega0_target_rad_s),
        r_star_rad_s=_f32(snap.r_star_rad_s),
        r_rad_s=_f32(snap.body_rates_flu_rad_s[2]),
        c_dagger_rad=_f32(snap.c_dagger_rad),
        flags=int(cvpp_flags(snap)),
        stuck_prop=snap.stuck_prop,
        # the onboard fault detector (issue 9), MAVLink 2 extension fields
        fdi_state=int(snap.fdi_state),
        fdi_prop=snap.fdi_prop,
        fdi_angle_rad=_f32(snap.fdi_angle_rad),
        fdi_detect_time_boot_ms=0 if snap.fdi_detect_us < 0 else _time_boot_ms(snap.fdi_detect_us),
    )


def _system_time(snap: VehicleSnapshot) -> mav.MAVLink_message:
    return mav.MAVLink_system_time_message(
        time_unix_usec=max(0, int(snap.time_unix_us)), time_boot_ms=_time_boot_ms(snap.now_us)
    )


# --- simulator truth (issue 10) ---------------------------------------------------------------
def _simstate(snap: VehicleSnapshot) -> mav.MAVLink_message | None:
    """SIMSTATE (ArduPilot SITL): the simulator's true attitude, accelerations, rates, position.

    The other messages carry the onboard estimate, as a flight controller reports it.
    """
    if snap.true_pos_enu_m is None or snap.true_euler_rad is None:
        return None
    roll, pitch, yaw = _attitude_ned_angles(*(_fin(v) for v in snap.true_euler_rad))
    rates = _frd([_f32(v) for v in snap.true_body_rates_flu_rad_s])
    acc = _frd([_f32(v) for v in (snap.true_accel_flu_m_s2 or (0, 0, 0))])
    if all(math.isfinite(v) for v in snap.true_pos_enu_m):
        lat, lon, _ = frames.enu_to_geodetic(snap.frame_origin, snap.true_pos_enu_m)
    else:
        lat = lon = math.nan
    return mav.MAVLink_simstate_message(
        roll=float(roll), pitch=float(pitch), yaw=float(yaw),
        # ArduPilot's SIMSTATE accelerations are the specific force in the body frame (FRD)
        xacc=_f32(acc[0]), yacc=_f32(acc[1]), zacc=_f32(acc[2]),
        xgyro=_f32(rates[0]), ygyro=_f32(rates[1]), zgyro=_f32(rates[2]),
        lat=_e7(_fin(lat)), lng=_e7(_fin(lon)),
    )


# --- issue 13: fence status, raw sensors, EKF status, vibration, wind -----------------------
def _fence_status(snap: VehicleSnapshot) -> mav.MAVLink_message | None:
    if not snap.fence_enabled:
        return None  # ArduPilot sends FENCE_STATUS only while the fence is enabled
    kinds = snap.fence_breach_types
    if kinds & 8:  # FenceType.ALT_MIN
        breach_type = mav.FENCE_BREACH_MINALT
    elif kinds & 1:  # FenceType.ALT_MAX
        breach_type = mav.FENCE_BREACH_MAXALT
    elif kinds & 6:  # CIRCLE or POLYGON
        breach_type = mav.FENCE_BREACH_BOUNDARY
    else:
        breach_type = mav.FENCE_BREACH_NONE
    return mav.MAVLink_fence_status_message(
        breach_status=int(snap.fence_breached),
        breach_count=_int(snap.fence_breach_count, 0, UINT16_MAX),
        breach_type=breach_type,
        breach_time=_time_boot_ms(snap.fence_breach_time_us),
        breach_mitigation=mav.FENCE_MITIGATE_NONE,
    )


_G = 9.80665  # m/s² per g (ArduPilot's GRAVITY_MSS) for the milli-g fields


def _imu_fields(snap: VehicleSnapshot) -> dict:
    """Body FRD: accelerometer [mG], gyro [mrad/s], magnetometer [mgauss] (SCALED_IMU units)."""
    sens = snap.sensors
    acc = _frd([_fin(v) for v in sens.accel_flu_m_s2])  # FLU -> FRD
    gyro = _frd([_fin(v) for v in sens.gyro_flu_rad_s])
    mag = _frd([_fin(v) for v in sens.mag_flu_gauss])
    out = {}
    for name, vec, scale in (("acc", acc, 1000.0 / _G), ("gyro", gyro, 1000.0),
                             ("mag", mag, 1000.0)):
        for axis, value in zip("xyz", vec, strict=True):
            out[f"{axis}{name}"] = _int(value * scale, INT16_MIN, INT16_MAX)
    return out


def _scaled_imu(snap: VehicleSnapshot) -> mav.MAVLink_message:
    return mav.MAVLink_scaled_imu_message(
        time_boot_ms=_time_boot_ms(snap.now_us), **_imu_fields(snap),
        temperature=_int(snap.sensors.temperature_c * 100.0, INT16_MIN, INT16_MAX))


def _raw_imu(snap: VehicleSnapshot) -> mav.MAVLink_message:
    # ArduPilot fills RAW_IMU with the scaled values of its first IMU (mG, mrad/s, mgauss).
    return mav.MAVLink_raw_imu_message(
        time_usec=snap.now_us, **_imu_fields(snap), id=0,
        temperature=_int(snap.sensors.temperature_c * 100.0, INT16_MIN, INT16_MAX))


def _scaled_pressure(snap: VehicleSnapshot) -> mav.MAVLink_message:
    sens = snap.sensors
    return mav.MAVLink_scaled_pressure_message(
        time_boot_ms=_time_boot_ms(snap.now_us),
        press_abs=_f32(sens.pressure_pa / 100.0),  # hPa
        press_diff=0.0,  # no airspeed sensor
        temperature=_int(sens.temperature_c * 100.0, INT16_MIN, INT16_MAX),
        temperature_press_diff=0,
    )


def _ekf_status_report(snap: VehicleSnapshot) -> mav.MAVLink_message:
    sens = snap.sensors
    return mav.MAVLink_ekf_status_report_message(
        flags=int(sens.ekf_flags) & 0xFFFF,
        velocity_variance=_f32(_fin(sens.ekf_velocity_ratio)),
        pos_horiz_variance=_f32(_fin(sens.ekf_pos_horiz_ratio)),
        pos_vert_variance=_f32(_fin(sens.ekf_pos_vert_ratio)),
        compass_variance=_f32(_fin(sens.ekf_compass_ratio)),
        terrain_alt_variance=0.0,
        airspeed_variance=0.0,
    )


def _vibration(snap: VehicleSnapshot) -> mav.MAVLink_message:
    sens = snap.sensors
    vib = [_f32(_fin(v)) for v in sens.vibration_m_s2]
    clip = [_int(c, 0, 2**32 - 1) for c in sens.clipping]
    return mav.MAVLink_vibration_message(
        time_usec=snap.now_us, vibration_x=vib[0], vibration_y=vib[1], vibration_z=vib[2],
        clipping_0=clip[0], clipping_1=clip[1], clipping_2=clip[2])


def _wind(snap: VehicleSnapshot) -> mav.MAVLink_message:
    """ArduPilot's WIND: the direction the wind comes FROM [deg, 0 = north, clockwise], the
    horizontal speed and the vertical speed (up positive) [m/s]."""
    e, n, u = (_fin(v) for v in snap.sensors.wind_enu_m_s)
    speed = math.hypot(e, n)
    direction = math.degrees(math.atan2(-e, -n)) % 360.0 if speed > 0.0 else 0.0
    return mav.MAVLink_wind_message(direction=_f32(direction), speed=_f32(speed),
                                    speed_z=_f32(u))


# --- the stream table -----------------------------------------------------------------------
@dataclass(frozen=True)
class StreamDef:
    """A streamable message: id, default interval [us of sim time], data-stream group, encoder."""

    msg_id: int
    name: str
    default_interval_us: int
    group: int | None
    encode: Callable[[VehicleSnapshot], mav.MAVLink_message | None]


STREAMS: tuple[StreamDef, ...] = (
    StreamDef(mav.MAVLINK_MSG_ID_HEARTBEAT, "HEARTBEAT", 1_000_000, None, heartbeat),
    StreamDef(
        mav.MAVLINK_MSG_ID_SYS_STATUS,
        "SYS_STATUS",
        500_000,
        mav.MAV_DATA_STREAM_EXTENDED_STATUS,
        _sys_status,
    ),
    StreamDef(
        mav.MAVLINK_MSG_ID_GPS_RAW_INT,
        "GPS_RAW_INT",
        500_000,
        mav.MAV_DATA_STREAM_EXTENDED_STATUS,
        _gps_raw_int,
    ),
    StreamDef(
        mav.MAVLINK_MSG_ID_MISSION_CURRENT,
        "MISSION_CURRENT",
        1_000_000,
        mav.MAV_DATA_STREAM_EXTENDED_STATUS,
        mission_current,
    ),
    StreamDef(
        mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        "EXTENDED_SYS_STATE",
        1_000_000,
        mav.MAV_DATA_STREAM_EXTENDED_STATUS,
        _extended_sys_state,
    ),
    StreamDef(
        mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
        "SERVO_OUTPUT_RAW",
        250_000,
        mav.MAV_DATA_STREAM_RC_CHANNELS,
        _servo_output_raw,
    ),
    StreamDef(  # pilot input (issue 12)
        mav.MAVLINK_MSG_ID_RC_CHANNELS,
        "RC_CHANNELS",
        500_000,
        mav.MAV_DATA_STREAM_RC_CHANNELS,
        _rc_channels,
    ),
    StreamDef(
        mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        "GLOBAL_POSITION_INT",
        200_000,
        mav.MAV_DATA_STREAM_POSITION,
        _global_position_int,
    ),
    StreamDef(
        mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        "LOCAL_POSITION_NED",
        200_000,
        mav.MAV_DATA_STREAM_POSITION,
        _local_position_ned,
    ),
    StreamDef(
        mav.MAVLINK_MSG_ID_ATTITUDE, "ATTITUDE", 100_000, mav.MAV_DATA_STREAM_EXTRA1, _attitude
    ),
    StreamDef(
        mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
        "ATTITUDE_QUATERNION",
        100_000,
        mav.MAV_DATA_STREAM_EXTRA1,
        _attitude_quaternion,
    ),
    StreamDef(mav.MAVLINK_MSG_ID_VFR_HUD, "VFR_HUD", 250_000, mav.MAV_DATA_STREAM_EXTRA2, _vfr_hud),
    StreamDef(
        mav.MAVLINK_MSG_ID_BATTERY_STATUS,
        "BATTERY_STATUS",
        1_000_000,
        mav.MAV_DATA_STREAM_EXTRA3,
        _battery_status,
    ),
    StreamDef(
        mav.MAVLINK_MSG_ID_SYSTEM_TIME,
        "SYSTEM_TIME",
        1_000_000,
        mav.MAV_DATA_STREAM_EXTRA3,
        _system_time,
    ),
    StreamDef(
        mav.MAVLINK_MSG_ID_CVPP_STATUS,
        "CVPP_STATUS",
        250_000,
        mav.MAV_DATA_STREAM_EXTRA3,
        _cvpp_status,
    ),
    StreamDef(mav.MAVLINK_MSG_ID_HOME_POSITION, "HOME_POSITION", 2_000_000, None, home_position),
    # --- simulator truth (issue 10): ArduPilot streams it in EXTRA3 ---------------------------
    StreamDef(mav.MAVLINK_MSG_ID_SIMSTATE, "SIMSTATE", 250_000, mav.MAV_DATA_STREAM_EXTRA3,
              _simstate),
    # issue 13: fence status, raw sensors, EKF status, vibration, wind
    StreamDef(mav.MAVLINK_MSG_ID_FENCE_STATUS, "FENCE_STATUS", 1_000_000,
              mav.MAV_DATA_STREAM_EXTENDED_STATUS, _fence_status),
    StreamDef(mav.MAVLINK_MSG_ID_RAW_IMU, "RAW_IMU", 500_000, mav.MAV_DATA_STREAM_RAW_SENSORS,
              _raw_imu),
    StreamDef(mav.MAVLINK_MSG_ID_SCALED_IMU, "SCALED_IMU", 500_000,
              mav.MAV_DATA_STREAM_RAW_SENSORS, _scaled_imu),
    StreamDef(mav.MAVLINK_MSG_ID_SCALED_PRESSURE, "SCALED_PRESSURE", 500_000,
              mav.MAV_DATA_STREAM_RAW_SENSORS, _scaled_pressure),
    StreamDef(mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT, "EKF_STATUS_REPORT", 1_000_000,
              mav.MAV_DATA_STREAM_EXTRA3, _ekf_status_report),
    StreamDef(mav.MAVLINK_MSG_ID_VIBRATION, "VIBRATION", 1_000_000, mav.MAV_DATA_STREAM_EXTRA3,
              _vibration),
    StreamDef(mav.MAVLINK_MSG_ID_WIND, "WIND", 1_000_000, mav.MAV_DATA_STREAM_EXTRA3, _wind),
)
STREAMS_BY_ID: dict[int, StreamDef] = {s.msg_id: s for s in STREAMS}


def encode(msg_id: int, snap: VehicleSnapshot) -> mav.MAVLink_message | None:
    """The message ``msg_id`` for ``snap`` (None if not streamable or not available now)."""
    spec = STREAMS_BY_ID.get(msg_id)
    return None if spec is None else spec.encode(snap)


DISABLED = -1  # interval meaning "not streamed"


MIN_STREAM_INTERVAL_US = 20_000  # 50 Hz: the runtime's telemetry poll rate


def min_interval_us(spec: StreamDef) -> int:
    """The shortest interval a client may ask for: a tenth of the default, at least 20 ms."""
    default = spec.default_interval_us
    return max(MIN_STREAM_INTERVAL_US, default // 10 if default > 0 else 0)


class StreamScheduler:
    """Per-message intervals in simulated microseconds and the next due time of each.

    Intervals start at the defaults of :data:`STREAMS`. A due message is sent and its next time
    is advanced by one interval (so the average rate is exact when polled faster than the rate);
    after a gap of more than one interval it restarts from the current time (no bursts).
    """

    def __init__(self, streams: tuple[StreamDef, ...] = STREAMS) -> None:
        self._defs = {s.msg_id: s for s in streams}
        self._interval = {s.msg_id: s.default_interval_us for s in streams}
        self._next: dict[int, int | None] = {s.msg_id: None for s in streams}

    def knows(self, msg_id: int) -> bool:
        return msg_id in self._defs

    def interval_us(self, msg_id: int) -> int:
        """Current interval [us], or -1 when disabled. KeyError if not streamable."""
        return self._interval[msg_id]

    def set_interval(self, msg_id: int, interval_us: int | None) -> bool:
        """Set one message's interval: >0 us (raised to :func:`min_interval_us`), -1 disable,
        None or 0 the default.

        Returns False (and changes nothing) if the message is not streamable.
        """
        if msg_id not in self._defs:
            return False
        spec = self._defs[msg_id]
        if interval_us is None or interval_us == 0:
            interval_us = spec.default_interval_us
        self._interval[msg_id] = (DISABLED if interval_us < 0
                                  else max(int(interval_us), min_interval_us(spec)))
        self._next[msg_id] = None  # restart from the next poll
        return True

    def set_group_rate(self, group: int, rate_hz: int) -> int:
        """REQUEST_DATA_STREAM: set every message of ``group`` (ALL = every grouped message).

        ``rate_hz`` 0 stops the group. Returns how many messages were changed.
        """
        changed = 0
        for msg_id, spec in self._defs.items():
            if spec.group is None:
                continue
            if group != mav.MAV_DATA_STREAM_ALL and spec.group != group:
                continue
            interval = DISABLED if rate_hz <= 0 else max(1, round(1_000_000 / rate_hz))
            self.set_interval(msg_id, interval)
            changed += 1
        return changed

    def due(self, now_us: int) -> list[int]:
        """Message ids due at ``now_us``, in table order; advances their schedule."""
        out = []
        for msg_id, interval in self._interval.items():
            if interval == DISABLED:
                continue
            nxt = self._next[msg_id]
            if nxt is None or now_us >= nxt:
                out.append(msg_id)
                nxt = now_us + interval if nxt is None else nxt + interval
                if nxt <= now_us:
                    nxt = now_us + interval
                self._next[msg_id] = nxt
        return out
