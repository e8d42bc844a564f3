"""GUIDED setpoints and goto targets from MAVLink (NED / geodetic) into the paper frame (ENU).

Decodes SET_POSITION_TARGET_LOCAL_NED and SET_POSITION_TARGET_GLOBAL_INT the way ArduCopter does:

- ``type_mask`` groups (position x/y/z, velocity, acceleration) are all-or-nothing: a group is
  used when none of its three ignore bits is set and ignored when all three are; a partly masked
  group is refused. At least one of position and velocity must be used. Acceleration is ignored
  when position or velocity is given, and refused alone (no acceleration control); FORCE_SET
  (which qualifies the acceleration fields) is refused with an acceleration and ignored without
  one, as ArduCopter does with the common "position only" mask 0x0FF8. Yaw and yaw rate are
  each used when their ignore bit is clear (both may be given).
- LOCAL_NED frames: ``LOCAL_NED`` (absolute, origin at home), ``LOCAL_OFFSET_NED`` (position
  offset from the current position), ``BODY_NED`` and ``BODY_OFFSET_NED`` (offset and velocity
  rotated by the current heading; ``BODY_OFFSET_NED`` also makes yaw relative to the heading).
  With yaw lost to a stuck propeller "the heading" is the ground-fixed pilot frame
  (``VehicleSnapshot.frame_yaw_rad``), as for the sticks.
- GLOBAL_INT frames: ``GLOBAL_INT``/``GLOBAL`` (altitude AMSL), ``GLOBAL_RELATIVE_ALT_INT``/
  ``GLOBAL_RELATIVE_ALT`` (altitude above home); terrain frames are refused.

Every conversion goes through :mod:`cvpp_sitl.model.frames`. Values are checked before anything is
returned: finite, within :data:`MAX_DISTANCE_M` of home, speeds within :data:`MAX_SPEED_M_S`,
yaw rates within :data:`MAX_YAW_RATE_RAD_S`. A refusal raises :class:`SetpointError` whose message
is one sentence for a STATUSTEXT.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cvpp_sitl.autopilot.snapshot import VehicleSnapshot
from cvpp_sitl.model import frames

from .dialect import mavlink as mav

__all__ = [
    "SetpointError",
    "Setpoint",
    "decode_local_ned",
    "decode_global_int",
    "geodetic_target",
    "MAX_DISTANCE_M",
    "MAX_SPEED_M_S",
    "MAX_YAW_RATE_RAD_S",
]

MAX_DISTANCE_M = frames.MAX_LOCAL_DISTANCE_M  # a target farther than this from home is refused
MAX_ALT_M = frames.MAX_LOCAL_ALTITUDE_M  # |altitude above home| limit
MAX_SPEED_M_S = 50.0
MAX_YAW_RATE_RAD_S = 20.0
MAX_YAW_RAD = 2.0 * math.pi  # a yaw is an angle: within one turn either way

_POS = (
    mav.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
_VEL = (
    mav.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
_ACC = (
    mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)
_FORCE = mav.POSITION_TARGET_TYPEMASK_FORCE_SET
_YAW = mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE
_YAW_RATE = mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

_LOCAL_FRAMES = {
    mav.MAV_FRAME_LOCAL_NED: "LOCAL_NED",
    mav.MAV_FRAME_LOCAL_OFFSET_NED: "LOCAL_OFFSET_NED",
    mav.MAV_FRAME_BODY_NED: "BODY_NED",
    mav.MAV_FRAME_BODY_OFFSET_NED: "BODY_OFFSET_NED",
}
_ABSOLUTE_ALT_FRAMES = frozenset({mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT})
_RELATIVE_ALT_FRAMES = frozenset(
    {mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
)


class SetpointError(ValueError):
    """A setpoint or target refused; the message says why."""


@dataclass(frozen=True)
class Setpoint:
    """Decoded setpoint, paper frame: the fields of link.commands.PositionTarget."""

    pos_enu_m: tuple[float, float, float] | None
    vel_enu_m_s: tuple[float, float, float] | None
    yaw_rad: float | None
    yaw_rate_rad_s: float | None


def _group(mask: int, bits: int, name: str) -> bool:
    """True if the group is used; SetpointError for a partial mask."""
    got = mask & bits
    if got == bits:
        return False
    if got == 0:
        return True
    raise SetpointError(f"type_mask 0x{mask:04X} ignores only part of the {name}; not supported")


def _finite(name: str, *values: float) -> None:
    for v in values:
        if not math.isfinite(v):
            raise SetpointError(f"{name} must be finite, got {v!r}")


def _check_position(pos_enu: np.ndarray) -> tuple[float, float, float]:
    if not np.all(np.isfinite(pos_enu)):
        raise SetpointError("target position is not finite")
    if math.hypot(pos_enu[0], pos_enu[1]) > MAX_DISTANCE_M:
        raise SetpointError(f"target is more than {MAX_DISTANCE_M / 1000:g} km from home")
    if abs(pos_enu[2]) > MAX_ALT_M:
        raise SetpointError(f"target altitude is beyond +-{MAX_ALT_M:g} m of home")
    return (float(pos_enu[0]), float(pos_enu[1]), float(pos_enu[2]))


def _check_velocity(vel_enu: np.ndarray) -> tuple[float, float, float]:
    if not np.all(np.isfinite(vel_enu)):
        raise SetpointError("target velocity is not finite")
    if float(np.linalg.norm(vel_enu)) > MAX_SPEED_M_S:
        raise SetpointError(f"target speed is above {MAX_SPEED_M_S:g} m/s")
    return (float(vel_enu[0]), float(vel_enu[1]), float(vel_enu[2]))


def _heading_frame_to_enu(v_heading_frd, psi_rad: float) -> np.ndarray:
    """A vector in the heading-aligned FRD frame (x forward level, y right, z down) -> ENU."""
    v_flu = frames.frd_to_flu(v_heading_frd)
    return frames.euler_to_matrix(0.0, 0.0, psi_rad) @ v_flu


def _mask_groups(mask: int) -> tuple[bool, bool, bool, bool]:
    """(use position, use velocity, use yaw, use yaw rate) after the mask checks."""
    use_pos = _group(mask, _POS, "position")
    use_vel = _group(mask, _VEL, "velocity")
    use_acc = _group(mask, _ACC, "acceleration")
    if mask & _FORCE and use_acc:  # FORCE_SET only qualifies the acceleration fields
        raise SetpointError("force setpoints (type_mask FORCE_SET) are not supported")
    if not (use_pos or use_vel):
        if use_acc:
            raise SetpointError("acceleration-only setpoints are not supported")
        raise SetpointError("setpoint has neither position nor velocity")
    return use_pos, use_vel, not mask & _YAW, not mask & _YAW_RATE


def _yaw(use: bool, yaw_ned: float, relative: bool, snap: VehicleSnapshot) -> float | None:
    if not use:
        return None
    _finite("yaw", yaw_ned)
    if abs(yaw_ned) > MAX_YAW_RAD:
        raise SetpointError(f"yaw {yaw_ned:g} rad is beyond +-2 pi")
    if relative:
        _, psi = _current(snap)
        yaw_ned = frames.psi_to_yaw_ned(psi) + yaw_ned
    return float(frames.yaw_ned_to_psi(yaw_ned))


def _yaw_rate(use: bool, yaw_rate_ned: float) -> float | None:
    if not use:
        return None
    _finite("yaw rate", yaw_rate_ned)
    if abs(yaw_rate_ned) > MAX_YAW_RATE_RAD_S:
        raise SetpointError(f"yaw rate is above {MAX_YAW_RATE_RAD_S:g} rad/s")
    return float(frames.yaw_rate_ned_to_psi_rate(yaw_rate_ned))


def _current(snap: VehicleSnapshot) -> tuple[np.ndarray, float]:
    """The position and the heading of the body frame: with yaw lost (a stuck propeller) the
    ground-fixed pilot frame, so that "forward" keeps one direction while the body spins."""
    pos = np.asarray(snap.pos_enu_m, dtype=float)
    psi = snap.frame_yaw_rad
    if not (np.all(np.isfinite(pos)) and math.isfinite(psi)):
        raise SetpointError("vehicle state is not valid; relative setpoint refused")
    return pos, psi


def decode_local_ned(msg, snap: VehicleSnapshot) -> Setpoint:
    """SET_POSITION_TARGET_LOCAL_NED -> Setpoint (paper frame). SetpointError if refused."""
    frame = msg.coordinate_frame
    if frame not in _LOCAL_FRAMES:
        raise SetpointError(f"SET_POSITION_TARGET_LOCAL_NED frame {frame} is not supported")
    use_pos, use_vel, use_yaw, use_rate = _mask_groups(msg.type_mask)
    body = frame in (mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED)
    offset = frame != mav.MAV_FRAME_LOCAL_NED
    pos = vel = None
    if use_pos:
        _finite("position", msg.x, msg.y, msg.z)
        ned = np.array([msg.x, msg.y, msg.z], dtype=float)
        if body:
            cur, psi = _current(snap)
            pos_enu = _heading_frame_to_enu(ned, psi) + cur
        elif offset:
            cur, _ = _current(snap)
            pos_enu = frames.ned_to_enu(ned) + cur
        else:
            pos_enu = frames.ned_to_enu(ned)
        pos = _check_position(pos_enu)
    if use_vel:
        _finite("velocity", msg.vx, msg.vy, msg.vz)
        ned_v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if body:
            _, psi = _current(snap)
            vel = _check_velocity(_heading_frame_to_enu(ned_v, psi))
        else:
            vel = _check_velocity(frames.ned_to_enu(ned_v))
    relative_yaw = frame == mav.MAV_FRAME_BODY_OFFSET_NED
    return Setpoint(
        pos_enu_m=pos,
        vel_enu_m_s=vel,
        yaw_rad=_yaw(use_yaw, msg.yaw, relative_yaw, snap),
        yaw_rate_rad_s=_yaw_rate(use_rate, msg.yaw_rate),
    )


def geodetic_target(
    home: frames.Home, lat_deg: float, lon_deg: float, alt_m: float, relative_alt: bool,
    home_alt_amsl_m: float | None = None,
) -> tuple[tuple[float, float, float], float]:
    """(pos_enu_m, alt above home [m]) of a geodetic target; SetpointError if out of range.

    ``home`` is the local frame's origin; ``home_alt_amsl_m`` home's altitude, when DO_SET_HOME
    moved home away from the origin (None: the origin's). ``alt_m`` is above home when
    ``relative_alt``, else AMSL.
    """
    _finite("latitude/longitude/altitude", lat_deg, lon_deg, alt_m)
    if not -90.0 <= lat_deg <= 90.0 or not -180.0 <= lon_deg <= 180.0:
        raise SetpointError(f"latitude/longitude {lat_deg:g}, {lon_deg:g} out of range")
    home_alt = home.alt_amsl_m if home_alt_amsl_m is None else home_alt_amsl_m
    alt_amsl = alt_m + home_alt if relative_alt else alt_m
    pos = _check_position(frames.geodetic_to_enu(home, lat_deg, lon_deg, alt_amsl))
    return pos, alt_amsl - home_alt


def decode_global_int(msg, snap: VehicleSnapshot) -> Setpoint:
    """SET_POSITION_TARGET_GLOBAL_INT -> Setpoint (paper frame). SetpointError if refused."""
    frame = msg.coordinate_frame
    if frame in _ABSOLUTE_ALT_FRAMES:
        relative = False
    elif frame in _RELATIVE_ALT_FRAMES:
        relative = True
    else:
        raise SetpointError(f"SET_POSITION_TARGET_GLOBAL_INT frame {frame} is not supported")
    use_pos, use_vel, use_yaw, use_rate = _mask_groups(msg.type_mask)
    pos = vel = None
    if use_pos:
        pos, _ = geodetic_target(
            snap.frame_origin,
            frames.e7_to_deg(msg.lat_int),
            frames.e7_to_deg(msg.lon_int),
            msg.alt,
            relative,
            snap.home.alt_amsl_m,
        )
    if use_vel:
        _finite("velocity", msg.vx, msg.vy, msg.vz)
        vel = _check_velocity(frames.ned_to_enu([msg.vx, msg.vy, msg.vz]))
    return Setpoint(
        pos_enu_m=pos,
        vel_enu_m_s=vel,
        yaw_rad=_yaw(use_yaw, msg.yaw, False, snap),
        yaw_rate_rad_s=_yaw_rate(use_rate, msg.yaw_rate),
    )
