"""THROW: armed with the motor stopped; thrown, the vehicle catches itself and holds, as ArduCopter.

ArduCopter's ModeThrow, in four stages here:

1. **Detecting.** Armed in THROW the motor stays stopped (THROW_MOT_START 0; 1 lets it run at
   zero pitch). A throw is possible while the vehicle is off the ground and moving up faster
   than 0.5 m/s (THROW_TYPE 0; a drop, THROW_TYPE 1: down faster than 0.5 m/s) or faster than
   5 m/s; it is confirmed when, within 0.5 s of such a moment, the vertical speed has fallen by
   2.5 m/s: the vehicle left the hand and is in free fall (ArduCopter also checks the
   accelerometer; the velocity drop is the same free fall seen one integration later).
2. **Uprighting.** The motor starts; the vehicle levels and brakes its vertical speed with the
   collective (1 - 0.5 s/m x the climb rate, times the weight: no thrust while it still rises at
   2 m/s, full thrust when it falls fast; ArduCopter levels at half throttle).
3. **Stabilising.** Once level and slower than 0.5 m/s vertically, it holds that height and the
   position where it would stop.
4. **Done.** Settled for 1 s, the commander switches to THROW_NEXTMODE (18, the default, stays in
   THROW holding the position).

On a simulated vehicle a throw is a push: the SIM_SHOVE_* parameters (ArduPilot SITL's) apply
one. Pure; the paper's ENU frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from .mission import Phase, Setpoint, VehicleView
from .pilot import GROUND_IDLE_DEPTH_M, stopping_point
from .vocabulary import CopterMode

__all__ = ["ThrowConfig", "ThrowMode", "ThrowStage", "THROW_NEXT_MODES"]

#: THROW_NEXTMODE's choices (ArduCopter's).
THROW_NEXT_MODES = (CopterMode.AUTO, CopterMode.GUIDED, CopterMode.LOITER, CopterMode.RTL,
                    CopterMode.LAND, CopterMode.BRAKE, CopterMode.THROW)
_VERTICAL_SPEED_M_S = 0.5  # ArduCopter's THROW_VERTICAL_SPEED
_HIGH_SPEED_M_S = 5.0  # THROW_HIGH_SPEED
_CONFIRM_WINDOW_US = 500_000
_CONFIRM_DROP_M_S = 2.5
_LEVEL_RAD = math.radians(30.0)  # ArduCopter uprights to within 30 deg of level
_SETTLE_US = 1_000_000
_BRAKE_GAIN_S_M = 0.5  # uprighting collective: 1 - gain x climb rate (times the weight)


class ThrowStage(StrEnum):
    DETECTING = "detecting"
    UPRIGHTING = "uprighting"
    STABILISING = "stabilising"
    DONE = "done"


@dataclass(frozen=True)
class ThrowConfig:
    next_mode: int = int(CopterMode.THROW)  # THROW_NEXTMODE
    throw_type: int = 0  # THROW_TYPE: 0 upward, 1 drop
    motor_start: int = 0  # THROW_MOT_START: 0 stopped, 1 running (zero pitch)

    def __post_init__(self) -> None:
        if self.next_mode not in THROW_NEXT_MODES:
            raise ValueError(f"THROW_NEXTMODE must be one of "
                             f"{[int(m) for m in THROW_NEXT_MODES]}, got {self.next_mode!r}")
        if self.throw_type not in (0, 1) or self.motor_start not in (0, 1):
            raise ValueError("THROW_TYPE and THROW_MOT_START must be 0 or 1")


class ThrowMode:
    """THROW's state; :meth:`update` gives the reference (motor stopped before the throw)."""

    def __init__(self, config: ThrowConfig | None = None) -> None:
        self.config = config or ThrowConfig()
        self.stage = ThrowStage.DETECTING
        self.next_mode: CopterMode | None = None  # set once settled: the commander switches
        self._possible_us: int | None = None
        self._possible_vz = 0.0
        self._hold_z = 0.0
        self._hold_xy: np.ndarray | None = None
        self._settled_since_us: int | None = None

    def _detected(self, now_us: int, view: VehicleView) -> bool:
        v = view.vel_enu_m_s
        vz = float(v[2])
        rising = vz > _VERTICAL_SPEED_M_S if self.config.throw_type == 0 \
            else vz < -_VERTICAL_SPEED_M_S
        fast = float(np.linalg.norm(v)) > _HIGH_SPEED_M_S
        possible = not view.on_ground and (rising or fast)
        if possible and (self._possible_us is None
                         or now_us - self._possible_us > _CONFIRM_WINDOW_US):
            self._possible_us, self._possible_vz = now_us, vz
        return (self._possible_us is not None
                and now_us - self._possible_us < _CONFIRM_WINDOW_US
                and vz - self._possible_vz < -_CONFIRM_DROP_M_S)

    def update(self, now_us: int, view: VehicleView, dt_s: float, tilt_rad: float = 0.0
               ) -> Setpoint:
        pos = view.pos_enu_m
        if self.stage == ThrowStage.DETECTING:
            if not self._detected(now_us, view):
                idle = pos.copy()
                idle[2] = -GROUND_IDLE_DEPTH_M
                return Setpoint(idle, np.zeros(3), None, Phase.IDLE, None,
                                motors_stopped=self.config.motor_start == 0)
            self.stage = ThrowStage.UPRIGHTING
        if self.stage == ThrowStage.UPRIGHTING:
            vz = float(view.vel_enu_m_s[2])
            if abs(tilt_rad) < _LEVEL_RAD and abs(vz) < _VERTICAL_SPEED_M_S:
                self.stage = ThrowStage.STABILISING
                self._hold_xy = stopping_point(view, 1.5, 1.5)[:2]
                self._hold_z = float(pos[2])
            else:
                return Setpoint(pos.copy(), np.zeros(3), None, Phase.PILOT, None,
                                lean_enu_rad=np.zeros(2),
                                thrust_to_weight=max(0.0, 1.0 - _BRAKE_GAIN_S_M * vz))
        ref = np.array([self._hold_xy[0], self._hold_xy[1], self._hold_z])
        if self.stage == ThrowStage.STABILISING:
            settled = float(np.linalg.norm(view.vel_enu_m_s)) < _VERTICAL_SPEED_M_S
            if not settled:
                self._settled_since_us = None
            elif self._settled_since_us is None:
                self._settled_since_us = now_us
            elif now_us - self._settled_since_us >= _SETTLE_US:
                self.stage = ThrowStage.DONE
                self.next_mode = CopterMode(self.config.next_mode)
        return Setpoint(ref, np.zeros(3), None, Phase.LOITER, None)
