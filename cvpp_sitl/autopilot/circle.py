"""CIRCLE: fly around a centre at a constant rate, facing it, as ArduCopter's AC_Circle.

On entry the centre is CIRCLE_RADIUS ahead of where the vehicle stops (ahead along the pilot
frame's forward axis: the heading, or with a stuck propeller the heading the sticks are fixed
to), so the circle starts where the vehicle is. The reference angle turns at CIRCLE_RATE
(positive clockwise seen from above, as ArduCopter), ramping up at the acceleration the
controller allows (a_max / R) and limited so that the speed stays within WPNAV_SPEED and the
centripetal acceleration within a_max. The heading faces the centre (CIRCLE_OPTIONS bit 1: the
direction of travel; radius 0: turns in place at the rate); once the pilot moves the yaw stick
the pilot has the heading, as in ArduCopter. CIRCLE_OPTIONS bit 0 (the default) lets the pitch
stick change the radius (back = larger, at WPNAV_SPEED) and the roll stick the rate (right =
more clockwise, 1 deg/s per second); the throttle is a climb rate as in ALT_HOLD. Bit 2 (start
at the centre) puts the centre where the vehicle stops. Bit 3 (mount ROI) does not apply: no
mount.

Pure; frames: the paper's ENU, ψ and the circle angle θ counter-clockwise from East.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .mission import Phase, Setpoint, VehicleView
from .pilot import (
    AltitudeTarget,
    PilotConfig,
    PilotContext,
    PilotYaw,
    climb_rate_m_s,
    stopping_point,
)

__all__ = ["CircleConfig", "CircleNav", "OPT_MANUAL", "OPT_FACE_TRAVEL", "OPT_START_CENTRE"]

OPT_MANUAL = 1  # CIRCLE_OPTIONS bit 0: pilot changes radius and rate
OPT_FACE_TRAVEL = 2  # bit 1: face the direction of travel
OPT_START_CENTRE = 4  # bit 2: the circle's centre is where the vehicle is
_RATE_STICK_RAD_S2 = math.radians(1.0)  # rate change per second at full roll stick
_MAX_RATE_RAD_S = math.radians(90.0)  # CIRCLE_RATE's range


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class CircleConfig:
    """CIRCLE_RADIUS [m], CIRCLE_RATE [rad/s, clockwise +], CIRCLE_OPTIONS, WPNAV_SPEED [m/s]."""

    radius_m: float = 10.0
    rate_cw_rad_s: float = math.radians(20.0)
    options: int = OPT_MANUAL
    speed_m_s: float = 2.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.radius_m) and self.radius_m >= 0.0):
            raise ValueError(f"circle radius must be >= 0 m, got {self.radius_m!r}")
        if not (math.isfinite(self.rate_cw_rad_s) and abs(self.rate_cw_rad_s) <= _MAX_RATE_RAD_S
                + 1e-9):
            raise ValueError(f"circle rate must be within +-90 deg/s, got {self.rate_cw_rad_s!r}")
        if not (math.isfinite(self.speed_m_s) and self.speed_m_s > 0.0):
            raise ValueError(f"circle speed must be > 0 m/s, got {self.speed_m_s!r}")


class CircleNav:
    """The moving reference of CIRCLE; see the module docstring."""

    def __init__(self, cfg: CircleConfig, pilot: PilotConfig, view: VehicleView,
                 frame_yaw_rad: float) -> None:
        self.cfg = cfg
        self.pilot = pilot
        self.radius_m = cfg.radius_m
        self.rate_cw_rad_s = cfg.rate_cw_rad_s
        stop = stopping_point(view, pilot.max_accel_xy_m_s2, pilot.max_accel_z_m_s2)
        if cfg.options & OPT_START_CENTRE or self.radius_m == 0.0:
            self.centre_xy = stop[:2].copy()
            self.angle_rad = frame_yaw_rad + math.pi
        else:
            ahead = np.array([math.cos(frame_yaw_rad), math.sin(frame_yaw_rad)])
            self.centre_xy = stop[:2] + self.radius_m * ahead
            self.angle_rad = frame_yaw_rad + math.pi  # the vehicle is on the circle
        self.omega_rad_s = 0.0  # dθ/dt, counter-clockwise +
        self.alt = AltitudeTarget()
        self.pilot_yaw = PilotYaw()
        self.pilot_has_yaw = False
        self._spin_yaw: float | None = None  # radius 0: the heading turned in place

    @property
    def centre_enu_m(self) -> np.ndarray:
        return self.centre_xy.copy()

    def _omega_limits(self) -> tuple[float, float]:
        """(largest |dθ/dt| [rad/s], angular acceleration [rad/s²]) for the current radius."""
        a = self.pilot.max_accel_xy_m_s2
        if self.radius_m < 1e-3:
            return abs(self.rate_cw_rad_s), 10.0
        speed = min(self.cfg.speed_m_s, self.pilot.max_speed_xy_m_s)
        w_max = min(abs(self.rate_cw_rad_s), speed / self.radius_m,
                    math.sqrt(a / self.radius_m))
        return w_max, a / self.radius_m

    def update(self, ctx: PilotContext) -> Setpoint:
        s, dt = ctx.sticks, ctx.dt_s
        if self.cfg.options & OPT_MANUAL:
            speed = min(self.cfg.speed_m_s, self.pilot.max_speed_xy_m_s)
            self.radius_m = max(0.0, self.radius_m - s.forward * speed * dt)
            self.rate_cw_rad_s = min(max(self.rate_cw_rad_s + s.right * _RATE_STICK_RAD_S2 * dt,
                                         -_MAX_RATE_RAD_S), _MAX_RATE_RAD_S)
        w_max, alpha = self._omega_limits()
        target = -math.copysign(w_max, self.rate_cw_rad_s) if self.rate_cw_rad_s else 0.0
        dw = target - self.omega_rad_s
        self.omega_rad_s += math.copysign(min(abs(dw), alpha * dt), dw)
        self.angle_rad = _wrap(self.angle_rad + self.omega_rad_s * dt)
        c, sn = math.cos(self.angle_rad), math.sin(self.angle_rad)
        r = self.radius_m
        xy = self.centre_xy + r * np.array([c, sn])
        vxy = r * self.omega_rad_s * np.array([-sn, c])
        z, vz, _ = self.alt.update(ctx, climb_rate_m_s(s.throttle, self.pilot, s.throttle_mid))
        yaw = self._yaw(ctx)
        return Setpoint(np.array([xy[0], xy[1], z]), np.array([vxy[0], vxy[1], vz]), yaw,
                        Phase.CIRCLE, None)

    def _yaw(self, ctx: PilotContext) -> float | None:
        if not ctx.yaw_controllable:
            return None
        if ctx.sticks.yaw_right != 0.0:
            self.pilot_has_yaw = True
        if self.pilot_has_yaw:
            rate = ctx.sticks.yaw_right * self.pilot.stick_yaw_rate_rad_s
            return self.pilot_yaw.update(ctx, rate)
        if self.radius_m < 1e-3:  # a pirouette at the circle rate
            if self._spin_yaw is None:
                self._spin_yaw = ctx.yaw_rad
            rate = min(abs(self.rate_cw_rad_s), self.pilot.yaw_rate_limit_rad_s)
            self._spin_yaw = _wrap(self._spin_yaw - math.copysign(rate, self.rate_cw_rad_s)
                                   * ctx.dt_s)
            return self._spin_yaw
        if self.cfg.options & OPT_FACE_TRAVEL and self.omega_rad_s != 0.0:
            return _wrap(self.angle_rad + math.copysign(math.pi / 2.0, self.omega_rad_s))
        return _wrap(self.angle_rad + math.pi)  # face the centre
