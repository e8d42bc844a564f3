"""Auto-yaw: the heading of AUTO, GUIDED, RTL and SMART_RTL, as ArduCopter's Mode::AutoYaw.

Three sources, the latest command winning until the mode changes:

- **Default**, by WP_YAW_BEHAVIOR: 0 never turn (hold; this vehicle's default), 1 face the next
  waypoint, 2 the same except on the return of RTL (ArduCopter's default), 3 look ahead along the
  ground course. "Face
  the next waypoint" points at the leg's destination while the vehicle is more than 2 m from it
  (ArduCopter's WPNAV_YAW_DIST_MIN) and holds the last heading nearer; "look ahead" follows the
  course above 1 m/s of ground speed.
- **Fixed** (MAV_CMD_CONDITION_YAW): an absolute heading or an offset from the current target,
  reached at the given rate (0 = the default, the controller's heading slew), turning the way
  the command says: ArduCopter's set_fixed_yaw, so an absolute heading with direction "clockwise"
  (what QGroundControl sends) turns clockwise even when the other way is shorter. In AUTO a new
  waypoint returns to the default (unless WP_YAW_BEHAVIOR is 0), as ArduCopter.
- **ROI** (MAV_CMD_DO_SET_ROI / _LOCATION): face a point (held when within 1 m of it
  horizontally) until DO_SET_ROI_NONE or a mode change.

``update`` gives the heading target ψ [rad] (None: hold whatever the controller holds). With a
stuck propeller nothing here is obeyed (the fault law has no yaw input); the commander refuses
CONDITION_YAW and DO_SET_ROI then and says why.

Pure; the paper's frame: ψ counter-clockwise from East, positions ENU [m].
"""

from __future__ import annotations

import math
from enum import StrEnum

import numpy as np

from cvpp_sitl.model.frames import heading_deg_to_psi

__all__ = ["YawSource", "AutoYaw", "WP_YAW_NONE", "WP_YAW_NEXT_WP", "WP_YAW_NEXT_WP_NOT_RTL",
           "WP_YAW_COURSE", "condition_yaw_args"]

WP_YAW_NONE, WP_YAW_NEXT_WP, WP_YAW_NEXT_WP_NOT_RTL, WP_YAW_COURSE = 0, 1, 2, 3
_FACE_MIN_DIST_M = 2.0  # ArduCopter WPNAV_YAW_DIST_MIN
_COURSE_MIN_SPEED_M_S = 1.0
_ROI_MIN_DIST_M = 1.0


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def condition_yaw_args(angle_deg: float, rate_deg_s: float, direction: float,
                       relative: float) -> dict:
    """MAV_CMD_CONDITION_YAW's param1..4 (compass degrees, clockwise; NaN = 0) as the keyword
    arguments of :meth:`AutoYaw.set_fixed` in the paper frame. ValueError, saying why, for what
    ArduCopter refuses: an angle outside 0..360, a negative rate, a direction other than -1, 0,
    1, param4 other than 0 (absolute) or 1 (relative). A relative angle is a clockwise offset,
    times the direction when one is given (ArduCopter's set_fixed_yaw)."""
    rate = 0.0 if math.isnan(rate_deg_s) else rate_deg_s
    direction = 0.0 if math.isnan(direction) else direction
    relative = 0.0 if math.isnan(relative) else relative
    if not (math.isfinite(angle_deg) and 0.0 <= angle_deg <= 360.0):
        raise ValueError(f"CONDITION_YAW angle must be 0..360 deg, got {angle_deg:g}")
    if not (math.isfinite(rate) and rate >= 0.0):
        raise ValueError(f"CONDITION_YAW rate must be >= 0 deg/s, got {rate:g}")
    if direction not in (-1.0, 0.0, 1.0):
        raise ValueError(f"CONDITION_YAW direction must be -1, 0 or 1, got {direction:g}")
    if relative not in (0.0, 1.0):
        raise ValueError(f"CONDITION_YAW param4 must be 0 (absolute) or 1 (relative), got "
                         f"{relative:g}")
    rate_rad_s = math.radians(rate) if rate > 0.0 else None
    if relative:
        # a clockwise offset (compass sense); ψ is counter-clockwise: the sign flips
        return {"offset_rad": -math.radians(angle_deg * (direction or 1.0)),
                "rate_rad_s": rate_rad_s}
    return {"yaw_rad": heading_deg_to_psi(angle_deg), "rate_rad_s": rate_rad_s,
            "direction": -int(direction)}


class YawSource(StrEnum):
    DEFAULT = "default"
    FIXED = "fixed"
    ROI = "roi"


class AutoYaw:
    """The auto-yaw state of the mode in force; see the module docstring."""

    def __init__(self, wp_yaw_behavior: int = WP_YAW_NEXT_WP_NOT_RTL,
                 default_rate_rad_s: float = 0.3) -> None:
        if wp_yaw_behavior not in (0, 1, 2, 3):
            raise ValueError(f"WP_YAW_BEHAVIOR must be 0..3, got {wp_yaw_behavior!r}")
        self.wp_yaw_behavior = wp_yaw_behavior
        self.default_rate_rad_s = default_rate_rad_s
        self.source = YawSource.DEFAULT
        self.last_yaw_rad: float | None = None
        self.roi_enu_m: np.ndarray | None = None
        self._fixed_final: float | None = None
        self._fixed_left_rad = 0.0  # signed angle still to turn (ψ sense)
        self._fixed_rate = default_rate_rad_s

    def reset(self) -> None:
        """A new mode: back to the default behaviour, forgetting the last heading."""
        self.source = YawSource.DEFAULT
        self.last_yaw_rad = None
        self.roi_enu_m = None

    def to_default(self) -> None:
        """A GUIDED target without a heading: the default behaviour again (ArduCopter's
        set_mode_to_default), keeping the last heading to hold."""
        self.source = YawSource.DEFAULT
        self.roi_enu_m = None

    def new_waypoint(self) -> None:
        """AUTO moved to the next item: a fixed heading gives way to the default (not ROI)."""
        if self.source == YawSource.FIXED and self.wp_yaw_behavior != WP_YAW_NONE:
            self.source = YawSource.DEFAULT

    def set_fixed(self, yaw_now_rad: float, *, yaw_rad: float | None = None,
                  offset_rad: float | None = None, rate_rad_s: float | None = None,
                  direction: int = 0) -> None:
        """CONDITION_YAW: ``yaw_rad`` absolute (``direction`` +1 counter-clockwise, -1
        clockwise, 0 shortest) or ``offset_rad`` from the current target."""
        start = self.last_yaw_rad if self.last_yaw_rad is not None else yaw_now_rad
        if offset_rad is not None:
            turn = float(offset_rad)
        else:
            turn = _wrap(float(yaw_rad) - start)
            if direction > 0 and turn < 0.0:
                turn += 2.0 * math.pi
            elif direction < 0 and turn > 0.0:
                turn -= 2.0 * math.pi
        self._fixed_final = _wrap(start + turn)
        self._fixed_left_rad = turn
        rate = self.default_rate_rad_s if not rate_rad_s else rate_rad_s
        self._fixed_rate = min(abs(rate), self.default_rate_rad_s)
        self.last_yaw_rad = start
        self.source = YawSource.FIXED

    def set_roi(self, roi_enu_m) -> None:
        """DO_SET_ROI: face ``roi_enu_m``; None goes back to the default."""
        if roi_enu_m is None:
            self.roi_enu_m = None
            if self.source == YawSource.ROI:
                self.source = YawSource.DEFAULT
            return
        self.roi_enu_m = np.array(roi_enu_m, float)
        self.source = YawSource.ROI

    def update(self, dt_s: float, pos_enu_m, vel_enu_m_s, destination_enu_m=None,
               rtl: bool = False) -> float | None:
        """The heading target for this step (None: hold)."""
        if self.source == YawSource.FIXED:
            step = self._fixed_rate * dt_s
            left = self._fixed_left_rad
            move = math.copysign(min(abs(left), step), left)
            self._fixed_left_rad = left - move
            self.last_yaw_rad = _wrap(self.last_yaw_rad + move)
            if self._fixed_left_rad == 0.0:
                self.last_yaw_rad = self._fixed_final
            return self.last_yaw_rad
        yaw = None
        if self.source == YawSource.ROI:
            yaw = self._bearing(pos_enu_m, self.roi_enu_m, _ROI_MIN_DIST_M)
        elif self.wp_yaw_behavior in (WP_YAW_NEXT_WP, WP_YAW_NEXT_WP_NOT_RTL):
            if destination_enu_m is not None and not (
                    rtl and self.wp_yaw_behavior == WP_YAW_NEXT_WP_NOT_RTL):
                yaw = self._bearing(pos_enu_m, destination_enu_m, _FACE_MIN_DIST_M)
        elif self.wp_yaw_behavior == WP_YAW_COURSE:
            v = np.asarray(vel_enu_m_s, float)
            if math.hypot(v[0], v[1]) > _COURSE_MIN_SPEED_M_S:
                yaw = math.atan2(v[1], v[0])
        if yaw is not None:
            self.last_yaw_rad = yaw
        return self.last_yaw_rad

    @staticmethod
    def _bearing(from_enu, to_enu, min_dist_m: float) -> float | None:
        d = np.asarray(to_enu, float)[:2] - np.asarray(from_enu, float)[:2]
        if math.hypot(d[0], d[1]) <= min_dist_m:
            return None
        return math.atan2(d[1], d[0])
