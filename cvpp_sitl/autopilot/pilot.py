"""Stick modes: the pilot's sticks turned into references as ArduCopter's STABILIZE, ACRO, SPORT,
ALT_HOLD, LOITER and POSHOLD do.

Each mode is a small object with ``update(ctx) -> Setpoint`` called at the commander's rate with
a :class:`PilotContext` (time step, vehicle view, sticks, heading). They share four pieces:

- **The pilot frame.** Roll and pitch sticks act along the pilot frame's right and forward axes,
  ``ctx.frame_yaw_rad``: the vehicle's heading while yaw is controllable (ArduCopter's body-frame
  sticks), the heading held when the stuck-propeller law took over otherwise, so that with the
  body spinning at r* "forward" keeps meaning the same direction on the ground (ArduCopter's
  simple mode; the controller turns the ground-fixed lean into the spinning heading frame, T(ψ)).
- **Lean** (STABILIZE, ALT_HOLD, POSHOLD): stick × ANGLE_MAX per axis, limited to ANGLE_MAX as
  a vector (ArduCopter's circular limit). ACRO and SPORT integrate stick × ACRO_RP_RATE into the
  lean instead (ACRO_TRAINER 1 and 2 level it at ACRO_BAL_ROLL / _PITCH per second, 2 limits it
  to ANGLE_MAX; SPORT always levels and limits, as ArduCopter's).
- **Vertical.** Manual throttle (STABILIZE, ACRO): the collective, 0 at the bottom, the weight
  at mid stick, the largest thrust at the top (ArduCopter's mid stick is MOT_THST_HOVER too; it
  uses a cubic through the same points, we use two straight lines). The others: a climb rate,
  zero within THR_DZ of mid stick, PILOT_SPEED_UP above, PILOT_SPEED_DN below, integrated into an
  altitude target; on the ground, climbing takes off and anything else keeps the vehicle pressed
  down (ground idle).
- **Yaw.** The yaw stick turns the heading target at PILOT_Y_RATE (ACRO_Y_RATE in ACRO and
  SPORT), both limited to the controller's heading slew; released, the heading holds. With the
  yaw uncontrollable there is no heading target at all (the commander says so once).

LOITER turns the sticks into a velocity (LOIT_SPEED at full stick) reached at LOIT_ACC_MAX and,
released, braked to a stop at LOIT_BRK_ACCEL after LOIT_BRK_DELAY (at LOIT_ACC_MAX scaled by
the speed before), flown as a moving position reference. POSHOLD flies the pilot's lean; on
release it brakes with a lean against the velocity (ArduCopter's gain from PHLD_BRAKE_RATE,
slewed at PHLD_BRAKE_RATE, limited to PHLD_BRAKE_ANGLE) and, stopped, holds the position; a
stick moved takes it back to the pilot. Simplifications against ArduCopter, all documented in
docs/modes.md: POSHOLD's roll and pitch axes change state together (ArduCopter runs them
separately), the brake-to-loiter blend is a switch, and there is no wind compensation lean (in
LOITER the controller's integrator holds against the wind).

Pure: time comes in the context. Frames: the paper's ENU, metres, radians, ψ counter-clockwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .mission import Phase, Setpoint, VehicleView
from .rc import Sticks

__all__ = [
    "PilotConfig",
    "PilotContext",
    "GROUND_IDLE_DEPTH_M",
    "climb_rate_m_s",
    "collective",
    "stick_lean",
    "to_world",
    "stopping_point",
    "Stabilize",
    "Acro",
    "AltHold",
    "Loiter",
    "PosHold",
    "PosHoldState",
    "AltitudeTarget",
    "PilotYaw",
]

#: How far below the ground the reference sits while armed on the ground without a takeoff, so
#: that the controller keeps the vehicle pressed down instead of hovering at z = 0 [m].
GROUND_IDLE_DEPTH_M = 1.0
_YAW_LEAD_RAD = 0.3  # the heading target never runs further than this ahead of the heading
_ALT_LEAD_M = 1.5  # nor the altitude target from the altitude
_LOITER_LEASH_M = 2.0  # nor the LOITER position target from the position
_POSHOLD_STOPPED_M_S = 0.1  # ArduCopter's POSHOLD_SPEED_0
_POSHOLD_RELEASE_DECAY_1_S = 5.0  # lean decay on stick release: 1.25 % per 400 Hz loop
_POSHOLD_BRAKE_MAX_S = 6.0


@dataclass(frozen=True)
class PilotConfig:
    """The stick modes' settings (ArduCopter parameters of the same meaning, in SI units).

    The ``max_*`` and ``yaw_rate_limit_rad_s`` fields are the controller's own limits, which the
    pilot's speeds are clipped to (the references must stay within what the shaping passes).
    """

    angle_max_rad: float = math.radians(30.0)  # ANGLE_MAX 3000 cdeg
    yaw_rate_rad_s: float = math.radians(15.0)  # PILOT_Y_RATE
    speed_up_m_s: float = 2.5  # PILOT_SPEED_UP 250 cm/s
    speed_dn_m_s: float = 0.0  # PILOT_SPEED_DN; 0 = PILOT_SPEED_UP
    throttle_deadzone: float = 0.1  # THR_DZ 100 (of 1000)
    loiter_speed_m_s: float = 12.5  # LOIT_SPEED 1250 cm/s
    loiter_accel_m_s2: float = 5.0  # LOIT_ACC_MAX 500 cm/s/s
    loiter_brake_accel_m_s2: float = 2.5  # LOIT_BRK_ACCEL 250 cm/s/s
    loiter_brake_delay_s: float = 1.0  # LOIT_BRK_DELAY
    poshold_brake_rate_rad_s: float = math.radians(8.0)  # PHLD_BRAKE_RATE 8 deg/s
    poshold_brake_angle_rad: float = math.radians(30.0)  # PHLD_BRAKE_ANGLE 3000 cdeg
    acro_rate_rad_s: float = math.radians(360.0)  # ACRO_RP_RATE
    acro_yaw_rate_rad_s: float = math.radians(202.5)  # ACRO_Y_RATE
    acro_trainer: int = 2  # ACRO_TRAINER: 0 off, 1 levelling, 2 levelling and limited
    acro_balance_roll_1_s: float = 1.0  # ACRO_BAL_ROLL
    acro_balance_pitch_1_s: float = 1.0  # ACRO_BAL_PITCH
    takeoff_alt_m: float = 0.0  # PILOT_TKOFF_ALT: a stick takeoff climbs this high; 0 = off
    max_speed_xy_m_s: float = 3.0  # controller limits
    max_speed_z_m_s: float = 1.5
    max_accel_xy_m_s2: float = 1.5
    max_accel_z_m_s2: float = 1.5
    yaw_rate_limit_rad_s: float = 0.3
    lean_limit_rad: float = 1.0
    max_thrust_to_weight: float = 1.8  # the collective at full throttle

    def __post_init__(self) -> None:
        for name in ("angle_max_rad", "yaw_rate_rad_s", "speed_up_m_s", "loiter_speed_m_s",
                     "loiter_accel_m_s2", "loiter_brake_accel_m_s2", "poshold_brake_rate_rad_s",
                     "poshold_brake_angle_rad", "acro_rate_rad_s", "acro_yaw_rate_rad_s",
                     "max_speed_xy_m_s", "max_speed_z_m_s", "max_accel_xy_m_s2",
                     "max_accel_z_m_s2", "yaw_rate_limit_rad_s", "lean_limit_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        for name in ("speed_dn_m_s", "loiter_brake_delay_s", "acro_balance_roll_1_s",
                     "acro_balance_pitch_1_s", "takeoff_alt_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not 0.0 <= self.throttle_deadzone < 0.5:
            raise ValueError(f"throttle_deadzone must be in [0, 0.5), got {self.throttle_deadzone}")
        if self.acro_trainer not in (0, 1, 2):
            raise ValueError(f"acro_trainer must be 0, 1 or 2, got {self.acro_trainer!r}")
        if not (math.isfinite(self.max_thrust_to_weight) and self.max_thrust_to_weight > 1.0):
            raise ValueError(f"max_thrust_to_weight must be > 1, got {self.max_thrust_to_weight}")

    @property
    def climb_max_m_s(self) -> float:
        return min(self.speed_up_m_s, self.max_speed_z_m_s)

    @property
    def descent_max_m_s(self) -> float:
        return min(self.speed_dn_m_s or self.speed_up_m_s, self.max_speed_z_m_s)

    @property
    def stick_yaw_rate_rad_s(self) -> float:
        return min(self.yaw_rate_rad_s, self.yaw_rate_limit_rad_s)


@dataclass(frozen=True)
class PilotContext:
    """What a stick mode needs for one update."""

    now_us: int
    dt_s: float
    view: VehicleView
    sticks: Sticks
    yaw_rad: float  # the estimated heading ψ
    frame_yaw_rad: float  # the pilot frame's heading (see the module docstring)
    yaw_controllable: bool


# --- shared pieces ----------------------------------------------------------------------------
def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def climb_rate_m_s(throttle: float, cfg: PilotConfig, mid: float = 0.5) -> float:
    """ALT_HOLD's climb rate [m/s, up +] for a throttle stick 0..1 with mid stick at ``mid``
    (ArduCopter's dead band of THR_DZ around it)."""
    top = min(mid + cfg.throttle_deadzone, 0.99)
    bottom = max(mid - cfg.throttle_deadzone, 0.01)
    if throttle > top:
        return cfg.climb_max_m_s * (throttle - top) / (1.0 - top)
    if throttle < bottom:
        return cfg.descent_max_m_s * (throttle - bottom) / bottom
    return 0.0


def collective(throttle: float, cfg: PilotConfig, mid: float = 0.5) -> float:
    """STABILIZE's collective as a multiple of the weight for a throttle stick 0..1: 0 at the
    bottom, the weight at mid stick ``mid``, the largest collective at the top."""
    t = min(max(throttle, 0.0), 1.0)
    if t <= mid:
        return t / mid
    return 1.0 + (cfg.max_thrust_to_weight - 1.0) * (t - mid) / (1.0 - mid)


def stick_lean(sticks: Sticks, angle_max_rad: float) -> tuple[float, float]:
    """(forward, right) lean [rad] of the sticks, limited to ``angle_max_rad`` as a vector."""
    fwd = sticks.forward * angle_max_rad
    right = sticks.right * angle_max_rad
    n = math.hypot(fwd, right)
    if n > angle_max_rad:
        fwd, right = fwd * angle_max_rad / n, right * angle_max_rad / n
    return fwd, right


def to_world(forward: float, right: float, frame_yaw_rad: float) -> np.ndarray:
    """A (forward, right) vector of the pilot frame in world ENU (2,)."""
    c, s = math.cos(frame_yaw_rad), math.sin(frame_yaw_rad)
    return np.array([forward * c + right * s, forward * s - right * c])


def to_pilot(world_xy, frame_yaw_rad: float) -> tuple[float, float]:
    """World ENU (2,) -> (forward, right) of the pilot frame."""
    c, s = math.cos(frame_yaw_rad), math.sin(frame_yaw_rad)
    return (world_xy[0] * c + world_xy[1] * s, world_xy[0] * s - world_xy[1] * c)


def stopping_point(view: VehicleView, accel_xy_m_s2: float,
                   accel_z_m_s2: float) -> np.ndarray:
    """Where the vehicle stops braking at the given decelerations from its velocity (3,)."""
    p = view.pos_enu_m.copy()
    v = view.vel_enu_m_s
    speed = math.hypot(v[0], v[1])
    if speed > 1e-6:
        p[:2] += v[:2] * speed / (2.0 * accel_xy_m_s2)
    p[2] += v[2] * abs(v[2]) / (2.0 * accel_z_m_s2)
    return p


class PilotYaw:
    """The heading target the yaw stick turns (None when yaw is not controllable)."""

    def __init__(self) -> None:
        self.target_rad: float | None = None

    def update(self, ctx: PilotContext, rate_cw_rad_s: float) -> float | None:
        if not ctx.yaw_controllable:
            self.target_rad = None
            return None
        if self.target_rad is None:
            self.target_rad = ctx.yaw_rad
        target = _wrap(self.target_rad - rate_cw_rad_s * ctx.dt_s)  # clockwise: ψ decreases
        lead = _wrap(target - ctx.yaw_rad)
        if abs(lead) > _YAW_LEAD_RAD:
            target = _wrap(ctx.yaw_rad + math.copysign(_YAW_LEAD_RAD, lead))
        self.target_rad = target
        return target


class AltitudeTarget:
    """ALT_HOLD's vertical: a climb rate integrated into an altitude target, with takeoff and
    ground idle. ``update`` returns (z reference, climb feed-forward, landed).

    With ``cfg.takeoff_alt_m`` > 0 (PILOT_TKOFF_ALT) a climb from the ground is ArduCopter's
    pilot takeoff: the vehicle climbs at the largest climb rate until it is that high above
    where it took off (the stick may add nothing beyond it), then the stick has the altitude.
    """

    def __init__(self, z_m: float | None = None, cfg: PilotConfig | None = None) -> None:
        self.z_m = z_m
        self.cfg = cfg
        self.takeoff_to_m: float | None = None  # the pilot takeoff's altitude while it runs

    def update(self, ctx: PilotContext, climb_m_s: float) -> tuple[float, float, bool]:
        view = ctx.view
        z_now = float(view.pos_enu_m[2])
        if view.on_ground and climb_m_s <= 0.0:
            self.z_m = None  # landed: the next climb takes off from where the vehicle stands
            self.takeoff_to_m = None
            return -GROUND_IDLE_DEPTH_M, 0.0, True
        if self.z_m is None:
            self.z_m = z_now
            cfg = self.cfg
            if view.on_ground and cfg is not None and cfg.takeoff_alt_m > 0.0:
                self.takeoff_to_m = z_now + cfg.takeoff_alt_m
        if self.takeoff_to_m is not None:
            climb_m_s = max(climb_m_s, self.cfg.climb_max_m_s)
            if self.z_m + climb_m_s * ctx.dt_s >= self.takeoff_to_m:
                self.z_m, climb_m_s, self.takeoff_to_m = self.takeoff_to_m, 0.0, None
                return self.z_m, 0.0, False
        self.z_m = min(max(self.z_m + climb_m_s * ctx.dt_s, z_now - _ALT_LEAD_M),
                       z_now + _ALT_LEAD_M)
        return self.z_m, climb_m_s, False


def _lean_setpoint(ctx: PilotContext, lean_fwd: float, lean_right: float, z: float, vz: float,
                   yaw: float | None, thrust: float | None) -> Setpoint:
    pos = ctx.view.pos_enu_m.copy()
    pos[2] = z
    return Setpoint(pos, np.array([0.0, 0.0, vz]), yaw, Phase.PILOT, None,
                    lean_enu_rad=to_world(lean_fwd, lean_right, ctx.frame_yaw_rad),
                    thrust_to_weight=thrust)


# --- the modes --------------------------------------------------------------------------------
class Stabilize:
    """STABILIZE: lean from the sticks, yaw rate, manual collective."""

    def __init__(self, cfg: PilotConfig) -> None:
        self.cfg = cfg
        self.yaw = PilotYaw()

    def update(self, ctx: PilotContext) -> Setpoint:
        s = ctx.sticks
        thrust = collective(s.throttle, self.cfg, s.throttle_mid)
        landed = ctx.view.on_ground and thrust <= 1.0
        fwd, right = (0.0, 0.0) if landed else stick_lean(s, self.cfg.angle_max_rad)
        yaw = self.yaw.update(ctx, s.yaw_right * self.cfg.stick_yaw_rate_rad_s)
        return _lean_setpoint(ctx, fwd, right, float(ctx.view.pos_enu_m[2]), 0.0, yaw, thrust)


class Acro:
    """ACRO (``manual_throttle``) and SPORT (climb rate): sticks to lean rates."""

    def __init__(self, cfg: PilotConfig, *, sport: bool = False) -> None:
        self.cfg = cfg
        self.sport = sport
        self.lean = [0.0, 0.0]  # (forward, right) in the pilot frame [rad]
        self.yaw = PilotYaw()
        self.alt = AltitudeTarget(cfg=cfg)

    def update(self, ctx: PilotContext) -> Setpoint:
        cfg, s, dt = self.cfg, ctx.sticks, ctx.dt_s
        balance = (cfg.acro_balance_pitch_1_s, cfg.acro_balance_roll_1_s)
        for i, stick in enumerate((s.forward, s.right)):
            rate = stick * cfg.acro_rate_rad_s
            if self.sport or cfg.acro_trainer >= 1:
                rate -= balance[i] * self.lean[i]  # levelling
            self.lean[i] += rate * dt
        limit = cfg.angle_max_rad if (self.sport or cfg.acro_trainer == 2) else cfg.lean_limit_rad
        n = math.hypot(*self.lean)
        if n > limit:
            self.lean = [v * limit / n for v in self.lean]
        yaw_rate = min(cfg.acro_yaw_rate_rad_s, cfg.yaw_rate_limit_rad_s)
        yaw = self.yaw.update(ctx, s.yaw_right * yaw_rate)
        if self.sport:
            z, vz, landed = self.alt.update(ctx, climb_rate_m_s(s.throttle, cfg, s.throttle_mid))
            thrust = None
        else:
            thrust = collective(s.throttle, cfg, s.throttle_mid)
            z, vz, landed = float(ctx.view.pos_enu_m[2]), 0.0, ctx.view.on_ground and thrust <= 1
        if landed:
            self.lean = [0.0, 0.0]
        return _lean_setpoint(ctx, self.lean[0], self.lean[1], z, vz, yaw, thrust)


class AltHold:
    """ALT_HOLD: lean from the sticks, yaw rate, climb rate with the altitude held."""

    def __init__(self, cfg: PilotConfig) -> None:
        self.cfg = cfg
        self.yaw = PilotYaw()
        self.alt = AltitudeTarget(cfg=cfg)

    def update(self, ctx: PilotContext) -> Setpoint:
        s = ctx.sticks
        z, vz, landed = self.alt.update(ctx, climb_rate_m_s(s.throttle, self.cfg, s.throttle_mid))
        fwd, right = (0.0, 0.0) if landed else stick_lean(s, self.cfg.angle_max_rad)
        yaw = self.yaw.update(ctx, s.yaw_right * self.cfg.stick_yaw_rate_rad_s)
        return _lean_setpoint(ctx, fwd, right, z, vz, yaw, None)


class Loiter:
    """LOITER: the sticks fly a velocity; released, the vehicle brakes and holds where it stops."""

    def __init__(self, cfg: PilotConfig, view: VehicleView) -> None:
        self.cfg = cfg
        stop = stopping_point(view, cfg.max_accel_xy_m_s2, cfg.max_accel_z_m_s2)
        self.pos_xy = stop[:2].copy()
        self.vel_xy = np.zeros(2)
        self.released_s = math.inf  # time since the sticks were centred
        self.yaw = PilotYaw()
        self.alt = AltitudeTarget(cfg=cfg)

    def update(self, ctx: PilotContext) -> Setpoint:
        cfg, s, dt, view = self.cfg, ctx.sticks, ctx.dt_s, ctx.view
        z, vz, landed = self.alt.update(ctx, climb_rate_m_s(s.throttle, cfg, s.throttle_mid))
        v_max = min(cfg.loiter_speed_m_s, cfg.max_speed_xy_m_s)
        a_max = min(cfg.loiter_accel_m_s2, cfg.max_accel_xy_m_s2)
        if landed:
            self.pos_xy = view.pos_enu_m[:2].copy()
            self.vel_xy[:] = 0.0
        elif not s.centred:
            self.released_s = 0.0
            desired = to_world(s.forward * v_max, s.right * v_max, ctx.frame_yaw_rad)
            n = float(np.linalg.norm(desired))
            if n > v_max:
                desired *= v_max / n
            self._accelerate_to(desired, a_max, dt)
        else:
            self.released_s += dt
            speed = float(np.linalg.norm(self.vel_xy))
            if self.released_s < cfg.loiter_brake_delay_s:
                decel = a_max * speed / v_max  # ArduCopter's drag before the brake delay ends
            else:
                decel = min(cfg.loiter_brake_accel_m_s2, cfg.max_accel_xy_m_s2)
            self._accelerate_to(np.zeros(2), max(decel, 1e-3), dt)
        self.pos_xy = self.pos_xy + self.vel_xy * dt
        lag = self.pos_xy - view.pos_enu_m[:2]
        dist = float(np.linalg.norm(lag))
        if dist > _LOITER_LEASH_M:  # the vehicle cannot keep up: do not run away from it
            self.pos_xy = view.pos_enu_m[:2] + lag * _LOITER_LEASH_M / dist
        yaw = self.yaw.update(ctx, s.yaw_right * cfg.stick_yaw_rate_rad_s)
        pos = np.array([self.pos_xy[0], self.pos_xy[1], z])
        vel = np.array([self.vel_xy[0], self.vel_xy[1], vz])
        return Setpoint(pos, vel, yaw, Phase.PILOT, None)

    def _accelerate_to(self, target: np.ndarray, accel: float, dt: float) -> None:
        dv = target - self.vel_xy
        n = float(np.linalg.norm(dv))
        step = accel * dt
        self.vel_xy = target.copy() if n <= step else self.vel_xy + dv * step / n


class PosHoldState:
    PILOT = "pilot"
    BRAKE = "brake"
    LOITER = "loiter"


class PosHold:
    """POSHOLD: lean from the sticks; released, brake against the velocity, then hold."""

    def __init__(self, cfg: PilotConfig, view: VehicleView) -> None:
        self.cfg = cfg
        self.state = PosHoldState.LOITER if view.on_ground else PosHoldState.PILOT
        self.lean = [0.0, 0.0]  # the pilot's filtered lean (forward, right) [rad]
        self.brake = [0.0, 0.0]  # brake lean (forward, right) [rad]
        self.brake_peak = 0.0
        self.brake_timer_s: float | None = None
        self.hold_xy = view.pos_enu_m[:2].copy()
        self.yaw = PilotYaw()
        self.alt = AltitudeTarget(cfg=cfg)
        # ArduCopter's brake gain [rad per m/s] from the brake rate in deg/s.
        self.gain = math.radians((15.0 * math.degrees(cfg.poshold_brake_rate_rad_s) + 95.0) * 0.01)

    def update(self, ctx: PilotContext) -> Setpoint:
        cfg, s, dt, view = self.cfg, ctx.sticks, ctx.dt_s, ctx.view
        z, vz, landed = self.alt.update(ctx, climb_rate_m_s(s.throttle, cfg, s.throttle_mid))
        yaw = self.yaw.update(ctx, s.yaw_right * cfg.stick_yaw_rate_rad_s)
        target = stick_lean(s, cfg.angle_max_rad)
        if landed:
            self.state = PosHoldState.LOITER
            self.hold_xy = view.pos_enu_m[:2].copy()
        elif not s.centred and self.state != PosHoldState.PILOT:
            self.state = PosHoldState.PILOT
            self.lean = [0.0, 0.0]
        if self.state == PosHoldState.PILOT:
            self._follow_sticks(target, dt)
            if s.centred and max(abs(v) for v in self.lean) < 2.0 * cfg.poshold_brake_rate_rad_s:
                self.state = PosHoldState.BRAKE
                self.brake = [0.0, 0.0]
                self.brake_peak = 0.0
                self.brake_timer_s = None
            else:
                return _lean_setpoint(ctx, self.lean[0], self.lean[1], z, vz, yaw, None)
        if self.state == PosHoldState.BRAKE:
            v_fwd, v_right = to_pilot(view.vel_enu_m_s[:2], ctx.frame_yaw_rad)
            for i, v in enumerate((v_fwd, v_right)):
                lean = -self.gain * v * (1.0 + 5.0 / (abs(v) + 0.6))
                step = cfg.poshold_brake_rate_rad_s * dt
                lean = min(max(lean, self.brake[i] - step), self.brake[i] + step)
                self.brake[i] = min(max(lean, -cfg.poshold_brake_angle_rad),
                                    cfg.poshold_brake_angle_rad)
            if self._braked(math.hypot(v_fwd, v_right), dt):
                self.state = PosHoldState.LOITER
                self.hold_xy = view.pos_enu_m[:2].copy()
            else:
                lim = cfg.angle_max_rad
                return _lean_setpoint(ctx, min(max(self.brake[0], -lim), lim),
                                      min(max(self.brake[1], -lim), lim), z, vz, yaw, None)
        pos = np.array([self.hold_xy[0], self.hold_xy[1], z])
        return Setpoint(pos, np.array([0.0, 0.0, vz]), yaw, Phase.PILOT, None)

    def _follow_sticks(self, target: tuple[float, float], dt: float) -> None:
        """The pilot's lean follows the sticks at once, and returns toward centre no faster
        than the brake rate or 5 %/s of itself (ArduCopter's smooth release)."""
        for i, raw in enumerate(target):
            cur = self.lean[i]
            if cur * raw < 0.0 or abs(raw) >= abs(cur):
                self.lean[i] = raw
                continue
            step = max(abs(cur) * _POSHOLD_RELEASE_DECAY_1_S * dt,
                       self.cfg.poshold_brake_rate_rad_s * dt)
            self.lean[i] = max(cur - step, raw) if cur > 0.0 else min(cur + step, raw)

    def _braked(self, speed: float, dt: float) -> bool:
        """ArduCopter's brake time: once the brake lean starts to shrink, 1.5 x the time to
        level at the brake rate (6 s at most), cut to 0.5 s when the vehicle has stopped."""
        peak = max(abs(v) for v in self.brake)
        if self.brake_timer_s is None:
            stopped_level = speed <= _POSHOLD_STOPPED_M_S and peak < 1e-3
            if peak >= self.brake_peak and not stopped_level:
                self.brake_peak = peak
                return False
            self.brake_timer_s = 0.0
        self.brake_timer_s += dt
        timeout = min(_POSHOLD_BRAKE_MAX_S,
                      1.5 * self.brake_peak / self.cfg.poshold_brake_rate_rad_s)
        if speed <= _POSHOLD_STOPPED_M_S:
            timeout = min(timeout, 0.5)
        return self.brake_timer_s >= timeout
