"""Pilot input, heading and home from MAVLink: the decoders of issue 12's messages and commands.

Pure functions from a pymavlink message (or COMMAND_LONG / COMMAND_INT arguments) to the typed
:mod:`~cvpp_sitl.autopilot.commands`, in the paper's frame. Each refuses bad input with
:class:`~cvpp_sitl.link.command_decode.Refused` (a MAV_RESULT and a sentence) or returns None for a
message ArduPilot would drop silently.

- RC_CHANNELS_OVERRIDE: MAVLink's per-channel conventions into None (ignore) / 0 (release) / PWM:
  channels 1..8 UINT16_MAX = ignore, 0 = release; 9..18 0 or UINT16_MAX = ignore, UINT16_MAX - 1
  = release.
- MANUAL_CONTROL: x, y, r in -1000..1000 (clamped), z in 0..1000; INT16_MAX marks an unused axis;
  a negative z drops the message (ArduCopter: "Copter doesn't do negative thrust"); ``target``
  must be this vehicle (or 0).
- SET_ATTITUDE_TARGET: attitude and thrust must be used (ArduCopter); body rates alone are
  refused. The quaternion (NED/FRD) becomes the lean of its thrust axis on the ground and its
  heading (or the body yaw rate when that field is used); the thrust is a climb rate (0.5 = hold,
  0 / 1 = WPNAV_SPEED_DN / WPNAV_SPEED_UP) unless GUID_OPTIONS bit 3 says it is thrust.
- MAV_CMD_CONDITION_YAW (115): param1 0..360 deg, param2 deg/s (0 = default), param3 direction
  (-1 counter-clockwise, 1 clockwise, 0 shortest; compass sense), param4 0 absolute / 1 relative
  (an offset clockwise, times the direction when one is given: ArduCopter's set_fixed_yaw).
- MAV_CMD_DO_SET_ROI (201, param5..7 = the location, all zero = stop), DO_SET_ROI_LOCATION
  (195), DO_SET_ROI_NONE (197). COMMAND_LONG altitudes are above home (ArduPilot's frame for
  these commands); COMMAND_INT gives its frame.
- MAV_CMD_DO_SET_HOME (179): param1 = 1 (or lat = lon = 0) the current position, else param5..7
  (COMMAND_LONG: AMSL; COMMAND_INT: its frame).
"""

from __future__ import annotations

import math

import numpy as np

from cvpp_sitl.autopilot.commands import (
    AttitudeTarget,
    ConditionYaw,
    ManualControl,
    Origin,
    RcOverride,
    SetHome,
    SetRoi,
)
from cvpp_sitl.autopilot.snapshot import VehicleSnapshot
from cvpp_sitl.autopilot.yaw import condition_yaw_args
from cvpp_sitl.model import frames

from .command_decode import CommandArgs, Refused, finite
from .dialect import MavResult
from .dialect import mavlink as mav
from .setpoints import SetpointError, geodetic_target

__all__ = [
    "decode_rc_override",
    "decode_manual_control",
    "decode_attitude_target",
    "decode_condition_yaw",
    "decode_set_roi",
    "decode_set_home",
]

_UINT16_MAX = 65535
_INT16_MAX = 32767
_INT32_MAX = 2**31 - 1
_ATT_IGNORE_YAW_RATE = mav.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
_ATT_IGNORE_THROTTLE = mav.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
_ATT_IGNORE_ATTITUDE = mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
_GUID_OPTIONS_THRUST = 8  # GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET's thrust is thrust
_RELATIVE_FRAMES = frozenset({mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                              mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
_ABSOLUTE_FRAMES = frozenset({mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT})


def decode_rc_override(msg, origin: Origin) -> RcOverride:
    channels: list[int | None] = []
    for i in range(1, 19):
        v = int(getattr(msg, f"chan{i}_raw"))
        if i <= 8:
            channels.append(None if v == _UINT16_MAX else v)
        elif v in (0, _UINT16_MAX):
            channels.append(None)
        else:
            channels.append(0 if v == _UINT16_MAX - 1 else v)
    return RcOverride(channels=tuple(channels), origin=origin)


def decode_manual_control(msg, sysid: int, origin: Origin) -> ManualControl | None:
    """None for a message ArduCopter ignores (another target, negative thrust)."""
    if msg.target not in (0, sysid) or msg.z < 0:
        return None

    def axis(v: int, lo: int, hi: int) -> int | None:
        return None if v == _INT16_MAX else min(max(int(v), lo), hi)

    return ManualControl(x=axis(msg.x, -1000, 1000), y=axis(msg.y, -1000, 1000),
                         z=axis(msg.z, 0, 1000), r=axis(msg.r, -1000, 1000),
                         buttons=int(msg.buttons), origin=origin)


def decode_attitude_target(msg, guid_options: int, speed_up_m_s: float, speed_dn_m_s: float,
                           origin: Origin) -> AttitudeTarget:
    mask = int(msg.type_mask)
    if mask & _ATT_IGNORE_ATTITUDE:
        raise Refused(MavResult.UNSUPPORTED, "attitude-rate targets are not supported; send an "
                                             "attitude")
    if mask & _ATT_IGNORE_THROTTLE:
        raise Refused(MavResult.DENIED, "SET_ATTITUDE_TARGET needs the thrust field")
    q = [float(v) for v in msg.q]
    if not all(math.isfinite(v) for v in (*q, msg.thrust, msg.body_yaw_rate)):
        raise Refused(MavResult.DENIED, "attitude target is not finite")
    norm = math.sqrt(sum(v * v for v in q))
    if norm < 0.5:
        raise Refused(MavResult.DENIED, f"attitude quaternion has norm {norm:.3f}, not 1")
    q_paper = frames.quat_mavlink_to_paper(np.array(q) / norm)
    axis = frames.quat_to_matrix(q_paper)[:, 2]  # the thrust axis in ENU
    horizontal = math.hypot(axis[0], axis[1])
    tilt = math.atan2(horizontal, axis[2])
    lean = ((0.0, 0.0) if horizontal < 1e-12
            else (tilt * axis[0] / horizontal, tilt * axis[1] / horizontal))
    yaw = yaw_rate = None
    if mask & _ATT_IGNORE_YAW_RATE:
        yaw = float(frames.matrix_to_euler(frames.quat_to_matrix(q_paper))[2])
    else:
        yaw_rate = float(frames.yaw_rate_ned_to_psi_rate(msg.body_yaw_rate))
    thrust = float(msg.thrust)
    if guid_options & _GUID_OPTIONS_THRUST:
        return AttitudeTarget(lean_enu_rad=lean, yaw_rad=yaw, yaw_rate_rad_s=yaw_rate,
                              thrust_fraction=min(max(thrust, 0.0), 1.0), origin=origin)
    thrust = min(max(thrust, 0.0), 1.0)
    climb = ((thrust - 0.5) * 2.0 * speed_up_m_s if thrust >= 0.5
             else (thrust - 0.5) * 2.0 * speed_dn_m_s)
    return AttitudeTarget(lean_enu_rad=lean, yaw_rad=yaw, yaw_rate_rad_s=yaw_rate,
                          climb_rate_m_s=climb, origin=origin)


def decode_condition_yaw(a: CommandArgs, origin: Origin) -> ConditionYaw:
    try:
        args = condition_yaw_args(a.p[0], a.p[1], a.p[2], a.p[3])
    except ValueError as err:
        raise Refused(MavResult.DENIED, str(err)) from None
    return ConditionYaw(**args, origin=origin)


def _location(a: CommandArgs, snap: VehicleSnapshot | None, default_relative: bool):
    """(lat, lon, alt as sent, pos_enu_m, alt AMSL) of params 5..7 / x, y, z; None if all 0."""
    if a.is_int:
        if a.x_int == 0 and a.y_int == 0 and a.p[6] == 0.0:
            return None
        if a.frame in _RELATIVE_FRAMES:
            relative = True
        elif a.frame in _ABSOLUTE_FRAMES:
            relative = False
        else:
            raise Refused(MavResult.DENIED, f"frame {a.frame} is not supported here")
        lat, lon = frames.e7_to_deg(a.x_int), frames.e7_to_deg(a.y_int)
    else:
        lat, lon = finite("latitude param5", a.p[4]), finite("longitude param6", a.p[5])
        if lat == 0.0 and lon == 0.0 and a.p[6] == 0.0:
            return None
        relative = default_relative
    alt = finite("altitude param7", a.p[6])
    if snap is None:
        raise Refused(MavResult.TEMPORARILY_REJECTED, "no vehicle state yet")
    try:
        pos, alt_rel = geodetic_target(snap.frame_origin, lat, lon, alt, relative,
                                       snap.home.alt_amsl_m)
    except SetpointError as err:
        raise Refused(MavResult.DENIED, str(err)) from None
    return lat, lon, pos, alt_rel + snap.home.alt_amsl_m


def decode_set_roi(a: CommandArgs, snap: VehicleSnapshot | None, origin: Origin) -> SetRoi:
    if a.command == mav.MAV_CMD_DO_SET_ROI_NONE:
        return SetRoi(pos_enu_m=None, origin=origin)
    loc = _location(a, snap, default_relative=True)
    return SetRoi(pos_enu_m=None if loc is None else loc[2], origin=origin)


def decode_set_home(a: CommandArgs, snap: VehicleSnapshot | None, origin: Origin) -> SetHome:
    use_current = 0.0 if math.isnan(a.p[0]) else finite("use current param1", a.p[0])
    if use_current == 1.0:
        return SetHome(current=True, origin=origin)
    if use_current != 0.0:
        raise Refused(MavResult.DENIED, f"DO_SET_HOME param1 must be 0 or 1, got {use_current:g}")
    zero = (a.x_int == 0 and a.y_int == 0) if a.is_int else (a.p[4] == 0.0 and a.p[5] == 0.0)
    if zero:  # ArduPilot: lat = lon = 0 means the current position
        return SetHome(current=True, origin=origin)
    loc = _location(a, snap, default_relative=False)
    lat, lon, pos, alt_amsl = loc
    return SetHome(current=False, lat_deg=float(lat), lon_deg=float(lon),
                   alt_amsl_m=float(alt_amsl), pos_enu_m=pos, origin=origin)
