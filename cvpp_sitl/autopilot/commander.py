"""Flight modes, arming and the reference the controller flies: the vehicle's decision maker.

The commander turns link commands (``cvpp_sitl.autopilot.commands``) into decisions (a MAV_RESULT
and an optional sentence for the ground station) and, every control step, into the position
reference the controller tracks (:class:`cvpp_sitl.autopilot.mission.Setpoint`). It behaves like
ArduCopter where the MAVLink clients rely on it:

- STABILIZE is the landed default; with no pilot sticks it holds position if ever in the air.
- GUIDED flies TAKEOFF, position / velocity / yaw targets and DO_REPOSITION; a velocity target
  that is not refreshed for ``guided_timeout_s`` stops the vehicle.
- AUTO flies the uploaded mission; on the ground it waits for MAV_CMD_MISSION_START (which also
  switches to AUTO), in the air it starts at once from the current item.
- LOITER and BRAKE hold the position where they were entered.
- RTL and LAND run the mission executor on a one-item mission (RETURN_TO_LAUNCH, LAND here), so
  there is one implementation of climbing, flying home and landing.
- Arming refuses AUTO, RTL and LAND ("mode not armable", as ArduCopter) and failed pre-arm
  checks unless forced; disarming in the air needs force. After a LAND/RTL/mission landing the
  vehicle disarms at once; armed on the ground without taking off it disarms after
  ``disarm_delay_s`` (DISARM_DELAY).
- GCS failsafe (``fs_gcs_enable``, off by default as in ArduPilot): no GCS heartbeat for
  ``fs_gcs_timeout_s`` of simulated time while flying switches to RTL (1) or LAND (5).

Pure: time (``now_us``) and the vehicle state (:class:`cvpp_sitl.autopilot.mission.VehicleView`)
come in as arguments. Frames: the paper's local ENU around home, metres, radians (ψ,
counter-clockwise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from cvpp_sitl.model.frames import Home

from . import commands as lc
from .mission import (
    EventKind,
    ExecutorConfig,
    MissionEvent,
    MissionExecutor,
    MissionItem,
    Phase,
    Setpoint,
    VehicleView,
)
from .safety import DISARM, TERMINATE, FailsafeOptions, Safety, SafetyAction
from .vocabulary import CopterMode, Result, Severity

ACCEPTED, DENIED, FAILED = Result.ACCEPTED, Result.DENIED, Result.FAILED

#: How far below the ground the reference sits while armed on the ground without a takeoff, so
#: that the controller keeps the vehicle pressed down instead of hovering at z = 0 [m].
GROUND_IDLE_DEPTH_M = 1.0
#: Modes ArduCopter refuses to arm in.
_NOT_ARMABLE = frozenset({CopterMode.AUTO, CopterMode.RTL, CopterMode.LAND})


@dataclass(frozen=True)
class CommanderConfig:
    """Settings of the mode logic (mirrored by parameters of the same meaning)."""

    disarm_delay_s: float = 10.0  # DISARM_DELAY: armed on the ground without takeoff; 0 = never
    guided_timeout_s: float = 3.0  # a GUIDED velocity target expires after this long
    takeoff_speed_m_s: float = 1.0  # GUIDED takeoff climb rate
    fs_gcs_enable: int = 0  # FS_GCS_ENABLE: 0 off, 1 RTL, 5 LAND
    fs_gcs_timeout_s: float = 5.0  # FS_GCS_TIMEOUT
    airborne_altitude_m: float = 0.3  # above this (and off the ground) the vehicle is flying
    yaw_rate_max_rad_s: float = 0.0  # ATC_RATE_Y_MAX: GUIDED yaw-rate targets; 0 = no limit

    def __post_init__(self) -> None:
        if not (math.isfinite(self.disarm_delay_s) and self.disarm_delay_s >= 0.0):
            raise ValueError(f"disarm_delay_s must be a finite number >= 0 (0 = off), "
                             f"got {self.disarm_delay_s!r}")
        for name in ("guided_timeout_s", "takeoff_speed_m_s", "fs_gcs_timeout_s",
                     "airborne_altitude_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if self.fs_gcs_enable not in (0, 1, 5):
            raise ValueError(f"fs_gcs_enable must be 0 (off), 1 (RTL) or 5 (LAND), "
                             f"got {self.fs_gcs_enable!r}")


@dataclass
class Decision:
    """The vehicle's answer to one command."""

    result: int
    text: str | None = None


@dataclass
class _GuidedTarget:
    pos_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    yaw_rad: float | None
    yaw_rate_rad_s: float | None
    updated_us: int
    velocity_only: bool
    speed_m_s: float | None = None  # horizontal speed to a position target (None: WPNAV_SPEED)
    speed_z_m_s: float | None = None  # vertical speed (None: WPNAV_SPEED_UP / _DN)


class Commander:
    """Mode state machine; see the module docstring for the behaviour."""

    def __init__(self, home: Home, config: CommanderConfig | None = None,
                 executor_config: ExecutorConfig | None = None):
        self.home = home
        self.config = config or CommanderConfig()
        #: speeds from the parameters; ``executor_config`` is what flies now (DO_CHANGE_SPEED)
        self.default_executor_config = executor_config or ExecutorConfig()
        self.executor_config = self.default_executor_config
        self.armed = False
        self.mode = CopterMode.STABILIZE
        self.failsafe = False
        self.mission: tuple[MissionItem, ...] = ()
        self.mission_seq = 0  # wire seq of the current mission item, 0 = none
        self.mission_finished = False  # the mission ran to its end (MISSION_STATE_COMPLETE)
        self._executor: MissionExecutor | None = None  # AUTO, RTL and LAND
        self._executor_is_mission = False
        self._guided: _GuidedTarget | None = None
        self._hold_enu_m: np.ndarray | None = None
        self._took_off = False  # a takeoff was commanded since arming (or the vehicle flew)
        self._armed_on_ground_since_us: int | None = None
        self._events: list[MissionEvent] = []
        self._texts: list[tuple[int, str]] = []
        self.yaw_rad = 0.0  # the vehicle's heading ψ, kept current by the caller [rad]
        self.crashed = False  # set by crash(): a wreck does not arm (reboot to start over)
        self._setpoint_warned = False
        # GUIDED position targets are flown by a reference point (the carrot) that moves toward
        # them at the mission speeds, as ArduCopter's guided mode flies at WPNAV_SPEED.
        self._carrot: np.ndarray | None = None
        self._carrot_us = 0
        # Geofence, rally points, battery failsafe (issue 13): autopilot/safety.py
        self.safety = Safety(home)
        self._phase: Phase | None = None  # phase of the last reference (landing or not)

    # --- queries -----------------------------------------------------------------------------
    def flying(self, view: VehicleView) -> bool:
        return not view.on_ground and view.pos_enu_m[2] > self.config.airborne_altitude_m

    @property
    def mission_active(self) -> bool:
        return self._executor is not None and self._executor_is_mission

    def pop_events(self) -> list[MissionEvent]:
        """Mission events (item reached, current changed, complete, landed) since last call."""
        events, self._events = self._events, []
        return events

    def pop_texts(self) -> list[tuple[int, str]]:
        """(MAV_SEVERITY, text) announcements since last call."""
        texts, self._texts = self._texts, []
        return texts

    def _say(self, severity: int, text: str) -> None:
        self._texts.append((severity, text))

    # --- commands ----------------------------------------------------------------------------
    def handle(self, cmd: lc.Command, now_us: int, view: VehicleView,
               prearm_failure: str | None = None) -> Decision | None:
        """Decide on one command; None for commands that are not the commander's business.

        ``prearm_failure`` is the first failed pre-arm check (None when all pass).
        """
        handler = getattr(self, f"_on_{type(cmd).__name__}", None)
        if handler is None:
            return None
        return handler(cmd, now_us, view, prearm_failure)

    def _on_Arm(self, cmd: lc.Arm, now_us, view, prearm_failure):
        if self.armed:
            return Decision(ACCEPTED)
        if self.crashed:
            return Decision(DENIED, "Arm: the vehicle crashed; reboot it first")
        if not cmd.force:
            if self.mode in _NOT_ARMABLE:
                return Decision(DENIED, f"Arm: Mode not armable ({self.mode.name})")
            prearm_failure = prearm_failure or self.safety.prearm_failure(view)
            if prearm_failure:
                return Decision(DENIED, f"PreArm: {prearm_failure}")
        self.armed = True
        self._took_off = self.flying(view)
        self._armed_on_ground_since_us = now_us if view.on_ground else None
        self._enter_mode(self.mode, now_us, view)
        self._say(Severity.INFO, "Arming motors")
        return Decision(ACCEPTED)

    def _on_Disarm(self, cmd: lc.Disarm, now_us, view, prearm_failure):
        if not self.armed:
            return Decision(ACCEPTED)
        if self.flying(view) and not cmd.force:
            return Decision(DENIED, "Disarm: vehicle is flying (use force to disarm in the air)")
        self._disarm("Disarming motors")
        return Decision(ACCEPTED)

    def _on_SetMode(self, cmd: lc.SetMode, now_us, view, prearm_failure):
        mode = CopterMode(cmd.custom_mode)
        if mode == self.mode:  # as ArduCopter: the mode in force is not restarted
            return Decision(ACCEPTED)
        if mode == CopterMode.AUTO and not self.mission:
            return Decision(DENIED, "AUTO: no mission uploaded")
        self.safety.fence.manual_recovery_start(now_us)  # the pilot takes over a breach
        self._enter_mode(mode, now_us, view)
        return Decision(ACCEPTED)

    def _on_Takeoff(self, cmd: lc.Takeoff, now_us, view, prearm_failure):
        if not self.armed:
            return Decision(FAILED, "Takeoff: arm first")
        if self.mode != CopterMode.GUIDED:
            return Decision(FAILED, f"Takeoff: switch to GUIDED first (mode is {self.mode.name})")
        if not (cmd.alt_m > 0.0):
            return Decision(DENIED, f"Takeoff: altitude must be > 0 m, got {cmd.alt_m:g}")
        pos = view.pos_enu_m.copy()
        pos[2] = max(cmd.alt_m, pos[2]) if self.flying(view) else cmd.alt_m
        self._guided = _GuidedTarget(pos, np.zeros(3), None, None, now_us, velocity_only=False,
                                     speed_z_m_s=self.config.takeoff_speed_m_s)
        self._carrot = None  # climb from where the vehicle is
        self._took_off = True
        self._armed_on_ground_since_us = None
        self._say(Severity.INFO, f"Takeoff to {pos[2]:.1f} m")
        return Decision(ACCEPTED)

    def _on_Land(self, cmd, now_us, view, prearm_failure):
        self._enter_mode(CopterMode.LAND, now_us, view)
        return Decision(ACCEPTED)

    def _on_ReturnToLaunch(self, cmd, now_us, view, prearm_failure):
        self._enter_mode(CopterMode.RTL, now_us, view)
        return Decision(ACCEPTED)

    def _on_MissionStart(self, cmd: lc.MissionStart, now_us, view, prearm_failure):
        if not self.mission:
            return Decision(DENIED, "Mission start: no mission uploaded")
        if not self.armed:
            return Decision(DENIED, "Mission start: arm first")
        if cmd.first:
            self.mission_seq = self._clamp_seq(cmd.first)
        self.mode = CopterMode.AUTO
        self._start_mission(now_us)
        return Decision(ACCEPTED)

    def _on_ChangeSpeed(self, cmd: lc.ChangeSpeed, now_us, view, prearm_failure):
        if cmd.speed_type in (lc.SpeedType.AIRSPEED, lc.SpeedType.GROUNDSPEED):
            speed = (self.default_executor_config.cruise_speed_m_s if cmd.speed_m_s is None
                     else cmd.speed_m_s)
            self.executor_config = replace(self.executor_config, cruise_speed_m_s=speed)
        elif cmd.speed_type == lc.SpeedType.CLIMB_SPEED and cmd.speed_m_s is not None:
            self.executor_config = replace(self.executor_config, climb_speed_m_s=cmd.speed_m_s)
        elif cmd.speed_type == lc.SpeedType.DESCENT_SPEED and cmd.speed_m_s is not None:
            self.executor_config = replace(self.executor_config, descent_speed_m_s=cmd.speed_m_s)
        if self._executor is not None:
            self._executor.change_speed(int(cmd.speed_type),
                                        -2.0 if cmd.speed_m_s is None else cmd.speed_m_s)
        return Decision(ACCEPTED)

    def _on_Reposition(self, cmd: lc.Reposition, now_us, view, prearm_failure):
        if not self.armed:
            return Decision(DENIED, "Reposition: arm first")
        if self.mode != CopterMode.GUIDED:
            if not cmd.change_mode:
                return Decision(DENIED, "Reposition: switch to GUIDED first")
            self._enter_mode(CopterMode.GUIDED, now_us, view)
        self._guided = _GuidedTarget(np.array(cmd.pos_enu_m, float), np.zeros(3), cmd.yaw_rad,
                                     None, now_us, velocity_only=False, speed_m_s=cmd.speed_m_s)
        self._took_off = True
        return Decision(ACCEPTED)

    def _on_PositionTarget(self, cmd: lc.PositionTarget, now_us, view, prearm_failure):
        if self.mode != CopterMode.GUIDED or not self.armed:
            if not self._setpoint_warned:  # once per mode entry: clients stream at 20 Hz
                self._setpoint_warned = True
                self._say(Severity.WARNING,
                          "Setpoint ignored: arm and switch to GUIDED first")
            return Decision(DENIED)
        velocity_only = cmd.pos_enu_m is None
        vel = np.zeros(3) if cmd.vel_enu_m_s is None else np.array(cmd.vel_enu_m_s, float)
        prev_pos, prev_yaw = (self._extrapolate(self._guided, now_us) if self._guided is not None
                              else (view.pos_enu_m, None))
        # A streamed velocity target continues from where the reference has got to.
        pos = np.array(prev_pos if velocity_only else cmd.pos_enu_m, float)
        if cmd.yaw_rad is None and cmd.yaw_rate_rad_s is None and self._guided is not None:
            yaw, yaw_rate = prev_yaw, self._guided.yaw_rate_rad_s
        elif cmd.yaw_rad is None and cmd.yaw_rate_rad_s is not None:
            yaw, yaw_rate = prev_yaw, cmd.yaw_rate_rad_s
        else:
            yaw, yaw_rate = cmd.yaw_rad, cmd.yaw_rate_rad_s
        limit = self.config.yaw_rate_max_rad_s
        if yaw_rate is not None and limit > 0.0:  # ATC_RATE_Y_MAX
            yaw_rate = float(np.clip(yaw_rate, -limit, limit))
        if velocity_only or self._carrot is None:  # a position target flies from here
            self._carrot = np.array(prev_pos, float)
            self._carrot_us = now_us
        self._guided = _GuidedTarget(pos, vel, yaw, yaw_rate, now_us, velocity_only)
        if pos[2] > self.config.airborne_altitude_m or vel[2] > 0.0:
            self._took_off = True
        return Decision(ACCEPTED)

    def _on_MissionUploaded(self, cmd: lc.MissionUploaded, now_us, view, prearm_failure):
        self.mission = tuple(cmd.items)
        self.mission_seq = self.mission[0].seq if self.mission else 0
        self.mission_finished = False
        if self.mission_active:  # ArduCopter: a new mission while in AUTO restarts it
            self._start_mission(now_us)
        return Decision(ACCEPTED)

    def _on_MissionCleared(self, cmd, now_us, view, prearm_failure):
        self.mission = ()
        self.mission_seq = 0
        self.mission_finished = False
        if self.mission_active:
            self._enter_mode(CopterMode.LOITER, now_us, view)
        return Decision(ACCEPTED)

    def _on_MissionSetCurrent(self, cmd: lc.MissionSetCurrent, now_us, view, prearm_failure):
        if not self.mission:
            return Decision(DENIED, "Set current: no mission")
        self.mission_seq = self._clamp_seq(cmd.seq)
        self.mission_finished = False
        if self.mission_active:
            self._executor.set_current(self.mission_seq, now_us)
        return Decision(ACCEPTED)

    # --- modes -------------------------------------------------------------------------------
    def _clamp_seq(self, seq: int) -> int:
        first, last = self.mission[0].seq, self.mission[-1].seq
        return min(max(int(seq), first), last)

    def _enter_mode(self, mode: CopterMode, now_us: int, view: VehicleView) -> None:
        self.mode = mode
        self._setpoint_warned = False
        self._carrot = None
        self.executor_config = self.default_executor_config  # DO_CHANGE_SPEED lasts a mode
        self._executor = None
        self._executor_is_mission = False
        self._guided = None
        self._hold_enu_m = view.pos_enu_m.copy()
        if not self.armed:
            return
        if mode == CopterMode.AUTO and self.flying(view):
            self._start_mission(now_us)
        elif mode == CopterMode.RTL:
            self._run_items((MissionItem(seq=1, command=mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH),))
        elif mode == CopterMode.LAND:
            self._run_items((MissionItem(seq=1, command=mavlink.MAV_CMD_NAV_LAND),))

    def _run_items(self, items) -> None:
        self._executor = MissionExecutor(items, self.home, self.executor_config,
                                         return_planner=self.safety.return_plan)
        self._executor_is_mission = False

    def _start_mission(self, now_us: int) -> None:
        # A finished mission starts again from its first item (ArduPilot's resume()).
        start = (self.mission[0].seq if self.mission_finished or not self.mission_seq
                 else self.mission_seq)
        self._executor = MissionExecutor(self.mission, self.home, self.executor_config,
                                         start_seq=start, return_planner=self.safety.return_plan)
        self._executor_is_mission = True
        self.mission_finished = False
        self._took_off = True
        self._armed_on_ground_since_us = None

    def crash(self, text: str) -> None:
        """The plant reports a crash: disarm, announce it, and refuse to arm again."""
        self.crashed = True
        self._disarm(text)
        self._texts[-1] = (Severity.EMERGENCY, text)

    def abort_arming(self, text: str) -> None:
        """A pre-flight check that runs once armed (the servo sweep) failed: disarm, and say
        why (CRITICAL, ``PreArm: ...`` as ArduCopter's refusals)."""
        self._disarm(text)
        self._texts[-1] = (Severity.CRITICAL, text)

    def _disarm(self, text: str) -> None:
        self.armed = False
        self._executor = None
        self._executor_is_mission = False
        self._guided = None
        self._armed_on_ground_since_us = None
        self._say(Severity.INFO, text)

    # --- every control step ------------------------------------------------------------------
    def update(self, now_us: int, view: VehicleView,
               last_gcs_heartbeat_us: int | None = None) -> Setpoint | None:
        """The reference for this control step, or None when disarmed (motor off)."""
        self._check_gcs_failsafe(now_us, view, last_gcs_heartbeat_us)
        self._check_safety(now_us, view)
        if not self.armed:
            return None
        if self.flying(view):
            self._took_off = True
        sp = self._reference(now_us, view)
        self._phase = sp.phase
        if sp.landed_request_disarm:
            self._disarm("Landed: disarming")
            return None
        # Auto-disarm: armed on the ground, never taken off, for DISARM_DELAY (0 = never).
        if view.on_ground and not self._took_off and self.config.disarm_delay_s > 0.0:
            if self._armed_on_ground_since_us is None:
                self._armed_on_ground_since_us = now_us
            elif now_us - self._armed_on_ground_since_us >= self.config.disarm_delay_s * 1e6:
                self._disarm("Disarming: no takeoff")
                return None
        else:
            self._armed_on_ground_since_us = None
        return sp

    def _reference(self, now_us: int, view: VehicleView) -> Setpoint:
        if self._executor is not None:
            sp = self._executor.update(now_us, view)
            for event in self._executor.pop_events():
                if self._executor_is_mission:
                    self._events.append(event)
                    if event.kind == EventKind.MISSION_COMPLETE:
                        self.mission_finished = True
            if self._executor_is_mission and self._executor.current_seq is not None:
                self.mission_seq = self._executor.current_seq
            return sp
        if self.mode == CopterMode.GUIDED and self._guided is not None:
            return self._guided_reference(now_us, view)
        if self.mode == CopterMode.AUTO or not self._took_off:
            return self._ground_idle(view)  # AUTO on the ground waits for MISSION_START
        hold = self._hold_enu_m if self._hold_enu_m is not None else view.pos_enu_m
        return Setpoint(hold.copy(), np.zeros(3), None, Phase.LOITER, None)

    def _ground_idle(self, view: VehicleView) -> Setpoint:
        pos = view.pos_enu_m.copy()
        pos[2] = -GROUND_IDLE_DEPTH_M
        return Setpoint(pos, np.zeros(3), None, Phase.IDLE, None)

    def _extrapolate(self, g: _GuidedTarget, now_us: int) -> tuple[np.ndarray, float | None]:
        """Where a GUIDED target's reference is at ``now_us``: position moved along a velocity
        target (for at most ``guided_timeout_s``), heading turned by a yaw-rate target."""
        dt_s = min((now_us - g.updated_us) * 1e-6, self.config.guided_timeout_s)
        pos = g.pos_enu_m + g.vel_enu_m_s * dt_s if g.velocity_only else g.pos_enu_m
        yaw = g.yaw_rad
        if g.yaw_rate_rad_s is not None:
            yaw = (self.yaw_rad if yaw is None else yaw) + g.yaw_rate_rad_s * dt_s
        return pos, yaw

    def _guided_reference(self, now_us: int, view: VehicleView) -> Setpoint:
        g = self._guided
        if (g.velocity_only and np.any(g.vel_enu_m_s)
                and now_us - g.updated_us > self.config.guided_timeout_s * 1e6):
            # A velocity target not refreshed: stop where it led, as ArduCopter does.
            g.pos_enu_m, g.yaw_rad = self._extrapolate(g, now_us)
            g.vel_enu_m_s = np.zeros(3)
            g.yaw_rate_rad_s = None
            g.updated_us = now_us
            self._say(Severity.WARNING, "GUIDED: velocity target timed out")
        if g.yaw_rate_rad_s is not None and g.yaw_rad is None:
            g.yaw_rad = self.yaw_rad  # integrate from the heading the target was given at
        pos, yaw = self._extrapolate(g, now_us)
        climbing = view.on_ground or pos[2] > view.pos_enu_m[2] + 0.5
        phase = Phase.TAKEOFF if climbing else Phase.WAYPOINT
        if g.velocity_only:
            return Setpoint(np.array(pos, float), g.vel_enu_m_s.copy(), yaw, phase, None)
        ref, vel = self._advance_carrot(g, now_us, view)
        return Setpoint(ref, vel, yaw, phase, None)

    def _advance_carrot(self, g: _GuidedTarget, now_us: int, view: VehicleView):
        """Move the reference point toward a position target at the target's (or the mission)
        speeds; returns (reference position, velocity feed-forward)."""
        if self._carrot is None:
            self._carrot = view.pos_enu_m.copy()
            self._carrot_us = now_us
        dt = max(0.0, (now_us - self._carrot_us) * 1e-6)
        self._carrot_us = now_us
        cfg = self.executor_config
        v_xy = g.speed_m_s or cfg.cruise_speed_m_s
        delta = g.pos_enu_m - self._carrot
        vel = np.zeros(3)
        dist = float(np.hypot(delta[0], delta[1]))
        if dist > 0.0:
            step = min(dist, v_xy * dt)
            self._carrot[:2] += delta[:2] / dist * step
            if dist > v_xy * dt:
                vel[:2] = delta[:2] / dist * v_xy
        v_z = g.speed_z_m_s or (cfg.climb_speed_m_s if delta[2] > 0 else cfg.descent_speed_m_s)
        self._carrot[2] += float(np.clip(delta[2], -v_z * dt, v_z * dt))
        if abs(delta[2]) > v_z * dt:
            vel[2] = np.sign(delta[2]) * v_z
        return self._carrot.copy(), vel

    def _check_gcs_failsafe(self, now_us: int, view: VehicleView,
                            last_gcs_heartbeat_us: int | None) -> None:
        if not self.config.fs_gcs_enable or last_gcs_heartbeat_us is None:
            return
        lost = now_us - last_gcs_heartbeat_us > self.config.fs_gcs_timeout_s * 1e6
        if lost and not self.failsafe:
            self.failsafe = True
            if self.armed and self.flying(view) and self._gcs_failsafe_continues():
                self._say(Severity.CRITICAL, f"GCS failsafe: continuing in {self.mode.name} "
                                             "(FS_OPTIONS)")
            elif self.armed and self.flying(view) and self.mode not in (CopterMode.RTL,
                                                                        CopterMode.LAND):
                mode = CopterMode.RTL if self.config.fs_gcs_enable == 1 else CopterMode.LAND
                self._say(Severity.CRITICAL, f"GCS failsafe: {mode.name}")
                self._enter_mode(mode, now_us, view)
            else:
                self._say(Severity.CRITICAL, "GCS failsafe")
        elif not lost and self.failsafe:
            self.failsafe = False
            self._say(Severity.INFO, "GCS failsafe cleared")

    # --- geofence, rally, battery failsafe (issue 13; the state is autopilot/safety.py) -------
    def _landing(self) -> bool:
        return self.mode == CopterMode.LAND or self._phase == Phase.LAND

    def _gcs_failsafe_continues(self) -> bool:
        """FS_OPTIONS exceptions of the GCS failsafe."""
        if self._landing() and self.safety.continues(FailsafeOptions.CONTINUE_LANDING):
            return True
        if self.mode == CopterMode.AUTO:
            return self.safety.continues(FailsafeOptions.CONTINUE_AUTO_ON_GCS)
        if self.mode in (CopterMode.STABILIZE, CopterMode.LOITER):  # pilot-controlled modes
            return self.safety.continues(FailsafeOptions.CONTINUE_PILOT_ON_GCS)
        return False

    def _check_safety(self, now_us: int, view: VehicleView) -> None:
        for action in self.safety.update(now_us, view, self.armed, self.flying(view),
                                         self.mode, self._landing()):
            self._apply_safety(action, now_us, view)

    def _apply_safety(self, action: SafetyAction, now_us: int, view: VehicleView) -> None:
        if action.mode is None:
            self._say(action.severity, action.text)
        elif action.mode in (DISARM, TERMINATE):
            self._disarm(action.text)
            self._texts[-1] = (action.severity, action.text)
        else:
            self._say(action.severity, action.text)
            if action.mode != self.mode:
                self._enter_mode(action.mode, now_us, view)

    def rtl_target(self, pos_enu_m) -> np.ndarray:
        """Where an RTL from ``pos_enu_m`` would go now (ENU, z = return altitude) [m]."""
        plan = self.safety.return_plan(pos_enu_m, self.executor_config.rtl_altitude_m)
        return np.array([*plan.target_en_m, plan.alt_m])

    def _on_FenceUploaded(self, cmd: lc.FenceUploaded, now_us, view, prearm_failure):
        self.safety.set_fence_items(cmd.items)
        return Decision(ACCEPTED)

    def _on_RallyUploaded(self, cmd: lc.RallyUploaded, now_us, view, prearm_failure):
        self.safety.set_rally_items(cmd.items)
        return Decision(ACCEPTED)

    def _on_FenceEnable(self, cmd: lc.FenceEnable, now_us, view, prearm_failure):
        fence = self.safety.fence
        if cmd.action == lc.FenceEnableAction.DISABLE_FLOOR:
            fence.disable_floor()
            return Decision(ACCEPTED, "Fence floor disabled")
        fence.enable(cmd.action == lc.FenceEnableAction.ENABLE)
        return Decision(ACCEPTED, f"Fence {'enabled' if fence.config.enabled else 'disabled'}")
