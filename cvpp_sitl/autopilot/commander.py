"""Flight modes, arming, pilot input and the reference the controller flies: the decision maker.

The commander turns link commands (``cvpp_sitl.autopilot.commands``) into decisions (a MAV_RESULT
and an optional sentence for the ground station) and, every reference step, into the reference
the controller tracks (:class:`cvpp_sitl.autopilot.mission.Setpoint`: a position, or for the
stick modes a lean and a collective). It behaves like ArduCopter where clients and pilots rely on
it; which modes it flies and why it refuses the others is :mod:`cvpp_sitl.autopilot.modes`
(docs/modes.md):

- Stick modes (STABILIZE, ACRO, SPORT, ALT_HOLD, LOITER, POSHOLD: :mod:`.pilot`; CIRCLE:
  :mod:`.circle`) read the pilot's sticks from :class:`~cvpp_sitl.autopilot.rc.RcInput`
  (RC_CHANNELS_OVERRIDE, MANUAL_CONTROL). Without any pilot input the sticks read centred (the
  throttle at mid stick, or at the bottom on the ground), so a mode selected from a ground
  station holds rather than drops.
- GUIDED flies TAKEOFF, position / velocity / yaw targets (a position with a velocity: a moving
  point; a velocity alone: the reference's velocity changes toward it at the legs'
  acceleration), DO_REPOSITION and attitude targets (SET_ATTITUDE_TARGET, also GUIDED_NOGPS); a
  target's velocity or attitude not refreshed for ``guided_timeout_s`` stops the vehicle
  (levels it). Landed, position and velocity targets are not flown: a takeoff lifts it.
- AUTO flies the uploaded mission; on the ground it waits for MAV_CMD_MISSION_START (which also
  switches to AUTO), in the air it starts at once from the current item.
- RTL, LAND and SMART_RTL run the mission executor on a short generated mission (RTL to
  :meth:`Commander.rtl_target`, LAND here, SMART_RTL the retraced path of :mod:`.smart_rtl` and
  home), so there is one implementation of climbing, flying legs and landing. BRAKE stops and
  holds. THROW waits armed with the motor stopped until the vehicle falls (:mod:`.throw`).
- The heading of AUTO, GUIDED, RTL and SMART_RTL follows :mod:`.yaw` (WP_YAW_BEHAVIOR,
  MAV_CMD_CONDITION_YAW, MAV_CMD_DO_SET_ROI).
- Home (HOME_POSITION, RTL's destination, relative altitudes) starts at the frame's origin, moves
  to where the vehicle arms (as ArduCopter) and to wherever MAV_CMD_DO_SET_HOME puts it, which
  also keeps it there (locked) until reboot. Missions may carry DO_SET_HOME, CONDITION_YAW and
  DO_SET_ROI items too (:meth:`Commander._apply_do`).
- The flight-mode switch: the FLTMODE_CH channel's position selects FLTMODE1..6 when it changes,
  and simple mode with it (SIMPLE, SUPER_SIMPLE bit per position): the roll and pitch sticks then
  fly in the frame of the heading at arming, or (super simple) forward = away from home.
- With a stuck propeller (:attr:`Commander.stuck_prop`, set by the vehicle from the controller's
  law in force: onboard knowledge) yaw cannot be controlled: the sticks fly in a pilot frame
  fixed to the ground (the heading when the fault law took over; simple mode), the yaw stick and
  the yaw of setpoints are ignored, each said once per fault, and CONDITION_YAW / DO_SET_ROI are
  refused with the reason.
- Arming refuses the modes ArduCopter does not arm in and failed pre-arm checks unless forced;
  disarming in the air needs force. After a LAND/RTL/mission landing the vehicle disarms at once;
  on the ground without taking off, or landed in a stick mode with the throttle at the bottom, it
  disarms after ``disarm_delay_s`` (DISARM_DELAY).
- Failsafes: GCS (``fs_gcs_enable``, off by default as in ArduPilot): no GCS heartbeat for
  ``fs_gcs_timeout_s`` disarms a landed vehicle at once (AUTO: before its mission started),
  else switches to RTL (1) or LAND (5), and refuses arming, as ArduCopter's. Radio
  (``fs_thr_enable``, FS_THR_ENABLE, on by default as in ArduCopter): pilot input that was
  present stops (RC_FS_TIMEOUT) or its throttle drops below FS_THR_VALUE; landed it disarms,
  else the vehicle acts (RTL, LAND, SMART_RTL, BRAKE as FS_THR_ENABLE says) unless FS_OPTIONS
  carries on in AUTO, GUIDED or a landing. RTL and SMART_RTL hold a landed vehicle on the
  ground.

Pure: time (``now_us``) and the vehicle state (:class:`cvpp_sitl.autopilot.mission.VehicleView`)
come in as arguments. Frames: the paper's local ENU around the frame's origin (the boot home),
metres, radians (ψ counter-clockwise from East).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from cvpp_sitl.model.frames import Home, enu_to_geodetic, heading_deg

from . import commands as lc
from .circle import CircleConfig, CircleNav
from .mission import (
    DoRequest,
    EventKind,
    ExecutorConfig,
    MissionEvent,
    MissionExecutor,
    MissionItem,
    Phase,
    Setpoint,
    VehicleView,
)
from .modes import MODES, STICK_MODES
from .pilot import (
    GROUND_IDLE_DEPTH_M,
    Acro,
    AltHold,
    AltitudeTarget,
    Loiter,
    PilotConfig,
    PilotContext,
    PosHold,
    Stabilize,
    stopping_point,
)
from .rc import RcConfig, RcInput, Sticks
from .safety import DISARM, TERMINATE, FailsafeOptions, Safety, SafetyAction
from .smart_rtl import PathRecorder, SmartRtlConfig
from .throw import ThrowConfig, ThrowMode
from .vocabulary import CopterMode, Result, Severity
from .vocabulary import MavNumbers as mav
from .yaw import AutoYaw, condition_yaw_args

__all__ = ["Commander", "CommanderConfig", "Decision", "GROUND_IDLE_DEPTH_M", "ACCEPTED", "DENIED",
           "FAILED"]

ACCEPTED, DENIED, FAILED = Result.ACCEPTED, Result.DENIED, Result.FAILED

_MAX_STEP_S = 0.1  # the stick modes integrate at most this much time per update
_HOME_MAX_DISTANCE_M = 50_000.0  # a home farther from the frame's origin is refused
_SUPER_SIMPLE_RADIUS_M = 10.0  # super simple follows the bearing from home beyond this
#: ArduCopter's modes whose is_autopilot() is true (FS_OPTIONS "continue in pilot control"
#: holds in the others, BRAKE and THROW among them)
_AUTOPILOT_MODES = frozenset({CopterMode.AUTO, CopterMode.GUIDED, CopterMode.GUIDED_NOGPS,
                              CopterMode.RTL, CopterMode.SMART_RTL, CopterMode.LAND,
                              CopterMode.CIRCLE})
# FS_THR_ENABLE actions: the mode to switch to, and the fallback when it cannot be entered.
_FS_THR_ACTIONS = {
    1: (CopterMode.RTL, CopterMode.LAND),
    2: (CopterMode.RTL, CopterMode.LAND),  # continue a mission in AUTO, else RTL
    3: (CopterMode.LAND, CopterMode.LAND),
    4: (CopterMode.SMART_RTL, CopterMode.RTL),
    5: (CopterMode.SMART_RTL, CopterMode.LAND),
    6: (CopterMode.RTL, CopterMode.LAND),  # AUTO's DO_LAND_START (none here), else RTL
    7: (CopterMode.BRAKE, CopterMode.LAND),
}


@dataclass(frozen=True)
class CommanderConfig:
    """Settings of the mode logic (mirrored by parameters of the same meaning)."""

    disarm_delay_s: float = 10.0  # DISARM_DELAY: armed on the ground without takeoff; 0 = never
    guided_timeout_s: float = 3.0  # GUID_TIMEOUT: a GUIDED target's velocity / attitude expires
    takeoff_speed_m_s: float = 1.0  # GUIDED takeoff climb rate
    fs_gcs_enable: int = 0  # FS_GCS_ENABLE: 0 off, 1 RTL, 5 LAND
    fs_gcs_timeout_s: float = 5.0  # FS_GCS_TIMEOUT
    airborne_altitude_m: float = 0.3  # above this (and off the ground) the vehicle is flying
    fs_thr_enable: int = 1  # FS_THR_ENABLE: 0 off, 1..7 as ArduCopter (see _FS_THR_ACTIONS)
    # WP_YAW_BEHAVIOR: 0 hold (here the default, see docs/modes.md), 1 face the next waypoint,
    # 2 the same except RTL (ArduCopter's default), 3 along the course
    wp_yaw_behavior: int = 0
    flight_modes: tuple[int, ...] = (0, 0, 0, 0, 0, 0)  # FLTMODE1..6 (ArduCopter: all STABILIZE)
    guided_options: int = 0  # GUID_OPTIONS; bit 3: SET_ATTITUDE_TARGET thrust is thrust
    yaw_rate_max_rad_s: float = 0.0  # ATC_RATE_Y_MAX: GUIDED yaw-rate targets; 0 = no limit
    simple_modes: int = 0  # SIMPLE: bit i = switch position i + 1 flies in simple mode
    super_simple: int = 0  # SUPER_SIMPLE: the same for super simple (wins over SIMPLE)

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
        if self.fs_thr_enable not in range(8):
            raise ValueError(f"fs_thr_enable must be 0..7, got {self.fs_thr_enable!r}")
        if self.wp_yaw_behavior not in (0, 1, 2, 3):
            raise ValueError(f"wp_yaw_behavior must be 0..3, got {self.wp_yaw_behavior!r}")
        for name in ("simple_modes", "super_simple"):
            if getattr(self, name) not in range(64):
                raise ValueError(f"{name} must be a bitmask 0..63, got {getattr(self, name)!r}")
        if len(self.flight_modes) != 6:
            raise ValueError("flight_modes needs six entries (FLTMODE1..6)")
        for m in self.flight_modes:
            CopterMode(m)  # ValueError for a number that is no ArduCopter mode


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


@dataclass
class _AttitudeHold:
    """The SET_ATTITUDE_TARGET in force (GUIDED, GUIDED_NOGPS) and its altitude target."""

    target: lc.AttitudeTarget | None
    updated_us: int
    alt: AltitudeTarget
    yaw_rad: float | None = None


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


#: a GUIDED reference point not moved for this long (attitude or velocity targets flew
#: meanwhile) starts again from the vehicle
_CARROT_STALE_US = 100_000


def _shaped_speed(speed: float, dist_m: float, v_max: float, accel: float, dt: float) -> float:
    """The reference's speed toward its point after ``speed`` for ``dt`` s with ``dist_m``
    to go: up or down to ``v_max`` at most ``accel`` (a negative speed, moving away, rises at
    ``accel``), and no faster than stopping at ``accel`` within ``dist_m`` in steps of ``dt``
    (v dt + (v - a dt) dt + ... = d: the continuous sqrt(2 a d) brakes harder than ``accel``
    over the last steps)."""
    if speed <= v_max:
        speed = min(speed + accel * dt, v_max)
    else:  # faster than this target's speed (a new target): slow down at accel
        speed = max(speed - accel * dt, v_max)
    half = 0.5 * accel * dt
    return min(speed, math.sqrt(half * half + 2.0 * accel * dist_m) - half)


def _param_or_zero(value: float) -> float:
    return 0.0 if math.isnan(value) else value


class Commander:
    """Mode state machine; see the module docstring for the behaviour."""

    def __init__(self, home: Home, config: CommanderConfig | None = None,
                 executor_config: ExecutorConfig | None = None, *,
                 pilot_config: PilotConfig | None = None, rc_config: RcConfig | None = None,
                 circle_config: CircleConfig | None = None,
                 smart_rtl_config: SmartRtlConfig | None = None,
                 throw_config: ThrowConfig | None = None):
        #: The frame's origin (the boot home): every ENU position here is around it.
        self.origin = home
        self.home_enu_m = np.zeros(3)  # home in that frame
        self.home_locked = False  # set by DO_SET_HOME: arming no longer moves home
        self._home_cache: tuple[list, Home] | None = None
        self.config = config or CommanderConfig()
        #: speeds from the parameters; ``executor_config`` is what flies now (DO_CHANGE_SPEED)
        self.default_executor_config = executor_config or ExecutorConfig()
        self.executor_config = self.default_executor_config
        self.pilot_config = pilot_config or PilotConfig()
        self.circle_config = circle_config or CircleConfig()
        self.throw_config = throw_config or ThrowConfig()
        self.rc = RcInput(rc_config)
        self.path = PathRecorder(smart_rtl_config)
        self.armed = False
        self.mode = CopterMode.STABILIZE
        self.gcs_failsafe = False
        self.radio_failsafe = False
        self.mission: tuple[MissionItem, ...] = ()
        self.mission_seq = 0  # wire seq of the current mission item, 0 = none
        self.mission_finished = False  # the mission ran to its end (MISSION_STATE_COMPLETE)
        self._executor: MissionExecutor | None = None  # AUTO, RTL, LAND and SMART_RTL
        self._executor_is_mission = False
        self._guided: _GuidedTarget | None = None
        self._attitude: _AttitudeHold | None = None
        self._hold_enu_m: np.ndarray | None = None
        self._stick = None  # the stick mode's reference (pilot.py / circle.py)
        self._throw: ThrowMode | None = None
        #: RTL or SMART_RTL entered landed (a failsafe's on the ground): held at ground idle
        #: until DISARM_DELAY or the next mode, as ArduCopter's (is_disarmed_or_landed)
        self._home_hold = False
        self.autoyaw = AutoYaw(self.config.wp_yaw_behavior, self.pilot_config.yaw_rate_limit_rad_s)
        self._took_off = False  # a takeoff was commanded since arming (or the vehicle flew)
        # ArduCopter's land_complete, in every mode: ``landed``; airborne since arming, the last
        # takeoff command or the last landing; on the ground since (while not asked to climb);
        # landed after a flight (the auto-disarm's message); the last reference asked to climb
        self.landed = True
        self._flew = False
        self._ground_since_us: int | None = None
        self._landed_after_flight = False
        self._climb_asked = False
        self._armed_on_ground_since_us: int | None = None
        self._events: list[MissionEvent] = []
        self._texts: list[tuple[int, str]] = []
        self.yaw_rad = 0.0  # the vehicle's heading ψ, kept current by the caller [rad]
        self.tilt_rad = 0.0  # and its tilt from level [rad] (THROW's uprighting)
        #: the stuck propeller of the law in force (0: healthy), kept current by the caller
        self.stuck_prop = 0
        self._fault_frame_yaw: float | None = None  # the pilot frame while yaw is lost
        # what was said once for the fault in force (and "guided_on_ground": once per arming)
        self._said: set[str] = set()
        self.crashed = False  # set by crash(): a wreck does not arm (reboot to start over)
        self._setpoint_warned = False
        self._no_input_warned = False
        self._switch_position: int | None = None  # the flight-mode switch position applied
        #: simple mode of the switch position: 0 off, 1 simple, 2 super simple
        self.simple_mode = 0
        self._simple_yaw = 0.0  # simple mode's frame: the heading at arming
        self._super_simple_yaw = 0.0  # super simple's: the bearing from home to the vehicle
        self._last_update_us: int | None = None
        self._last_view: VehicleView | None = None
        # GUIDED position targets are flown by a reference point (the carrot) that moves toward
        # them at the mission speeds, as ArduCopter's guided mode flies at WPNAV_SPEED.
        self._carrot: np.ndarray | None = None
        self._carrot_us = 0
        self._carrot_vel: np.ndarray | None = None  # its velocity (None: the vehicle's)
        # Geofence, rally points, battery failsafe (issue 13): autopilot/safety.py
        self.safety = Safety(home)

    # --- queries -----------------------------------------------------------------------------
    def flying(self, view: VehicleView) -> bool:
        return not view.on_ground and view.pos_enu_m[2] > self.config.airborne_altitude_m

    @property
    def failsafe(self) -> bool:
        """A failsafe is active (GCS or radio): HEARTBEAT system_status CRITICAL."""
        return self.gcs_failsafe or self.radio_failsafe

    @property
    def mission_active(self) -> bool:
        return self._executor is not None and self._executor_is_mission

    @property
    def yaw_controllable(self) -> bool:
        return self.stuck_prop == 0

    @property
    def home(self) -> Home:
        """Home as latitude, longitude, altitude AMSL (what HOME_POSITION reports)."""
        key = self.home_enu_m.tolist()  # (plain floats: issue 14, telemetry asks at 50 Hz)
        if self._home_cache is None or self._home_cache[0] != key:
            lat, lon, alt = enu_to_geodetic(self.origin, self.home_enu_m)
            self._home_cache = (key, Home(float(lat), float(lon), float(alt)))
        return self._home_cache[1]

    @property
    def simple_frame_yaw_rad(self) -> float | None:
        """The ground-fixed pilot frame's heading while yaw is lost (None: yaw controllable)."""
        return self._fault_frame_yaw

    def stick_frame_yaw(self) -> float:
        """The heading of the frame the roll and pitch sticks fly in [rad]: simple mode's
        (the heading at arming), super simple's (away from home) or :meth:`pilot_frame_yaw`."""
        if self.simple_mode == 2:
            return self._super_simple_yaw
        if self.simple_mode == 1:
            return self._simple_yaw
        return self.pilot_frame_yaw()

    def pilot_frame_yaw(self) -> float:
        """The heading of the frame the sticks and body-relative commands fly in [rad]: the
        vehicle's heading, or with yaw lost the heading held when the fault law took over."""
        return self.yaw_rad if self._fault_frame_yaw is None else self._fault_frame_yaw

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

    def _say_once(self, key: str, severity: int, text: str) -> None:
        """Say ``text`` once while the current fault lasts (``key`` names what it is about)."""
        if key not in self._said:
            self._said.add(key)
            self._say(severity, text)

    # --- commands ----------------------------------------------------------------------------
    def handle(self, cmd: lc.Command, now_us: int, view: VehicleView,
               prearm_failure: str | None = None) -> Decision | None:
        """Decide on one command; None for commands that are not the commander's business.

        ``prearm_failure`` is the first failed pre-arm check (None when all pass).
        """
        handler = getattr(self, f"_on_{type(cmd).__name__}", None)
        if handler is None:
            return None
        self._last_view = view
        return handler(cmd, now_us, view, prearm_failure)

    def _on_Arm(self, cmd: lc.Arm, now_us, view, prearm_failure):
        if self.armed:
            return Decision(ACCEPTED)
        if self.crashed:
            return Decision(DENIED, "Arm: the vehicle crashed; reboot it first")
        if not cmd.force:
            if not MODES[self.mode].armable:
                return Decision(DENIED, f"Arm: Mode not armable ({self.mode.name})")
            prearm_failure = (prearm_failure or self.safety.prearm_failure(view)
                              or ("GCS failsafe on" if self.gcs_failsafe else None))
            if prearm_failure:
                return Decision(DENIED, f"PreArm: {prearm_failure}")
        self.armed = True
        self._took_off = self._flew = self.flying(view)
        self.landed = not self._flew
        self._ground_since_us, self._landed_after_flight = None, False
        self._said.discard("guided_on_ground")  # said once per arming (and landing)
        self._armed_on_ground_since_us = now_us if view.on_ground else None
        if not self.home_locked:  # ArduCopter: home is where the vehicle arms
            self._move_home(view.pos_enu_m)
        self.path.start(view.pos_enu_m)
        # simple mode flies in the frame of the heading at arming; super simple starts so too
        self._simple_yaw = self._super_simple_yaw = self.yaw_rad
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
        return self._set_mode(CopterMode(cmd.custom_mode), now_us, view)

    def _set_mode(self, mode: CopterMode, now_us: int, view: VehicleView) -> Decision:
        info = MODES[mode]
        if info.refusal is not None:
            return Decision(DENIED, f"{mode.name}: {info.refusal}")
        if mode == self.mode:  # as ArduCopter: the mode in force is not restarted
            return Decision(ACCEPTED)
        if mode == CopterMode.AUTO and not self.mission:
            return Decision(DENIED, "AUTO: no mission uploaded")
        if mode == CopterMode.SMART_RTL and not (self.armed and self.path.available):
            why = "arm and fly first" if not self.armed else self.path.failure or "no path"
            return Decision(DENIED, f"SMART_RTL: no path to retrace ({why})")
        if mode == CopterMode.THROW and self.armed:
            return Decision(DENIED, "THROW: disarm first (ArduCopter enters THROW disarmed)")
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
        # As ArduCopter's do_user_takeoff: only from landed (land_complete: not in the air, nor
        # in the land detector's second after a touchdown; GUIDED's takeoff keeps it until the
        # rotor has run up, so a repeat while the vehicle is still on the ground is taken), and
        # never downwards (a vehicle landed above the altitude).
        if not (self.landed or self._taking_off_on_ground(view)):
            return Decision(FAILED, "Takeoff: not landed (can't take off again)")
        pos = view.pos_enu_m.copy()
        alt = self.home_enu_m[2] + cmd.alt_m  # above home
        if alt <= pos[2]:
            return Decision(FAILED, f"Takeoff: already at or above {cmd.alt_m:g} m above home")
        pos[2] = alt
        self._attitude = None
        self._guided = _GuidedTarget(pos, np.zeros(3), None, None, now_us, velocity_only=False,
                                     speed_z_m_s=self.config.takeoff_speed_m_s)
        self._carrot = None  # climb from where the vehicle is
        self._took_off = True
        self._armed_on_ground_since_us = None
        # a new takeoff: no longer landed, the land detector counts from its lift-off
        self.landed = self._landed_after_flight = self._flew = False
        self._ground_since_us = None
        self._say(Severity.INFO, f"Takeoff to {cmd.alt_m:.1f} m")
        return Decision(ACCEPTED)

    def land_complete(self, view: VehicleView) -> bool:
        """ArduCopter's land_complete as its landed state (EXTENDED_SYS_STATE) reads it:
        disarmed; landed and on the ground (a takeoff that has left the ground is not, before
        the land detector's 0.3 m); or a GUIDED takeoff still on the ground (spooling up)."""
        return (not self.armed or (self.landed and view.on_ground)
                or self._taking_off_on_ground(view))

    def _taking_off_on_ground(self, view: VehicleView) -> bool:
        """A GUIDED takeoff that has not left the ground yet (spooling up, breaking free)."""
        g = self._guided
        return (view.on_ground and not self._flew and g is not None
                and g.speed_z_m_s is not None)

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
        if self.mode != CopterMode.AUTO:
            self._enter_mode(CopterMode.AUTO, now_us, view, start_mission=False)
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
        if cmd.yaw_rad is not None:
            self._heading_ignored("setpoint", "the heading of targets")
        else:
            self.autoyaw.to_default()
        self._attitude = None
        self._guided = _GuidedTarget(np.array(cmd.pos_enu_m, float), np.zeros(3), cmd.yaw_rad,
                                     None, now_us, velocity_only=False, speed_m_s=cmd.speed_m_s)
        self._wait_for_takeoff(view)
        return Decision(ACCEPTED)

    def _on_PositionTarget(self, cmd: lc.PositionTarget, now_us, view, prearm_failure):
        if self.mode != CopterMode.GUIDED or not self.armed:
            if not self._setpoint_warned:  # once per mode entry: clients stream at 20 Hz
                self._setpoint_warned = True
                self._say(Severity.WARNING,
                          "Setpoint ignored: arm and switch to GUIDED first")
            return Decision(DENIED)
        if cmd.yaw_rad is not None or cmd.yaw_rate_rad_s is not None:
            self._heading_ignored("setpoint", "the heading of targets")
        else:
            self.autoyaw.to_default()
        self._attitude = None
        velocity_only = cmd.pos_enu_m is None
        vel = np.zeros(3) if cmd.vel_enu_m_s is None else np.array(cmd.vel_enu_m_s, float)
        prev_pos, prev_yaw = (self._extrapolate(self._guided, now_us) if self._guided is not None
                              else (view.pos_enu_m, None))
        if self._guided is not None and self._carrot is not None:
            prev_pos = self._carrot.copy()  # a target's reference is its carrot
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
        if not velocity_only and self._carrot is None:  # a position target flies from here
            self._carrot = np.array(prev_pos, float)
            self._carrot_us = now_us
            self._carrot_vel = None
        self._guided = _GuidedTarget(pos, vel, yaw, yaw_rate, now_us, velocity_only)
        self._wait_for_takeoff(view)
        return Decision(ACCEPTED)

    def _wait_for_takeoff(self, view: VehicleView) -> None:
        """A position or velocity target while landed is not flown: the vehicle stays at
        ground idle until a takeoff command, which replaces the target, and DISARM_DELAY runs.
        ArduCopter's GUIDED runs its position and velocity control only once the vehicle is no
        longer landed (land_complete), and a target replaces a takeoff that has not left the
        ground yet (its TakeOff sub mode; land_complete clears only once the vehicle moves), as
        it does here. Said once per arming or landing."""
        if view.on_ground and not self._flew:
            self.landed = True
        if self.landed:
            self._say_once("guided_on_ground", Severity.NOTICE,
                           "GUIDED: landed: take off first (MAV_CMD_NAV_TAKEOFF); targets are "
                           "not flown on the ground")

    def _detect_landing(self, now_us: int, view: VehicleView) -> None:
        """The land detector, in every mode (ArduCopter's land_complete): on the ground for
        ``landed_confirm_s`` after a flight, while the reference does not ask to climb (a
        takeoff spooling up, a climb from a touchdown), the vehicle is landed again. Landed,
        GUIDED flies no position or velocity target and DISARM_DELAY runs there."""
        if self.flying(view):
            self.landed, self._flew = False, True
        if not (self._flew and view.on_ground) or self._climb_asked:
            self._ground_since_us = None
            return
        if self._ground_since_us is None:
            self._ground_since_us = now_us
        elif now_us - self._ground_since_us >= round(
                self.executor_config.landed_confirm_s * 1e6):
            self.landed, self._flew = True, False
            self._landed_after_flight = True
            self._ground_since_us = None
            self._said.discard("guided_on_ground")

    def _on_AttitudeTarget(self, cmd: lc.AttitudeTarget, now_us, view, prearm_failure):
        if self.mode not in (CopterMode.GUIDED, CopterMode.GUIDED_NOGPS) or not self.armed:
            if not self._setpoint_warned:
                self._setpoint_warned = True
                self._say(Severity.WARNING,
                          "Attitude target ignored: arm and switch to GUIDED or GUIDED_NOGPS")
            return Decision(DENIED)
        if cmd.yaw_rad is not None or cmd.yaw_rate_rad_s is not None:
            self._heading_ignored("setpoint", "the heading of targets")
        if self._attitude is None:
            self._attitude = _AttitudeHold(cmd, now_us, AltitudeTarget())
        else:
            self._attitude.target, self._attitude.updated_us = cmd, now_us
        self._guided = None
        climb = cmd.climb_rate_m_s
        if (climb is not None and climb > 0.0) or (cmd.thrust_fraction or 0.0) > 0.5:
            self._took_off = True  # a climb takes off (ArduCopter's angle control clears
            self.landed = False  # land_complete for a climb)
        return Decision(ACCEPTED)

    def _on_RcOverride(self, cmd: lc.RcOverride, now_us, view, prearm_failure):
        self.rc.override(cmd.channels, now_us)
        return Decision(ACCEPTED)

    def _on_ManualControl(self, cmd: lc.ManualControl, now_us, view, prearm_failure):
        self.rc.manual_control(cmd.x, cmd.y, cmd.z, cmd.r, now_us)
        return Decision(ACCEPTED)

    def _on_ConditionYaw(self, cmd: lc.ConditionYaw, now_us, view, prearm_failure):
        if not self.yaw_controllable:
            return Decision(DENIED, f"CONDITION_YAW: propeller {self.stuck_prop} is stuck; the "
                                    "heading cannot be controlled (the vehicle spins)")
        self.autoyaw.set_fixed(self.yaw_rad, yaw_rad=cmd.yaw_rad, offset_rad=cmd.offset_rad,
                               rate_rad_s=cmd.rate_rad_s, direction=cmd.direction)
        return Decision(ACCEPTED)

    def _on_SetRoi(self, cmd: lc.SetRoi, now_us, view, prearm_failure):
        if cmd.pos_enu_m is not None and not self.yaw_controllable:
            return Decision(DENIED, f"DO_SET_ROI: propeller {self.stuck_prop} is stuck; the "
                                    "vehicle cannot face a point (it spins)")
        self.autoyaw.set_roi(cmd.pos_enu_m)
        return Decision(ACCEPTED)

    def _on_SetHome(self, cmd: lc.SetHome, now_us, view, prearm_failure):
        pos = view.pos_enu_m.copy() if cmd.current else np.array(cmd.pos_enu_m, float)
        if not np.all(np.isfinite(pos)):
            return Decision(FAILED, "Home: no valid position")
        if math.hypot(pos[0], pos[1]) > _HOME_MAX_DISTANCE_M:
            return Decision(DENIED, f"Home: more than {_HOME_MAX_DISTANCE_M / 1000:g} km from "
                                    "the origin")
        self._set_home(pos, lock=True)  # ArduPilot: a GCS-set home is locked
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

    def _heading_ignored(self, key: str, what: str) -> None:
        if not self.yaw_controllable:
            self._say_once(key, Severity.WARNING,
                           f"Ignoring {what}: propeller {self.stuck_prop} is stuck, the heading "
                           "cannot be controlled")

    # --- modes -------------------------------------------------------------------------------
    def _clamp_seq(self, seq: int) -> int:
        first, last = self.mission[0].seq, self.mission[-1].seq
        return min(max(int(seq), first), last)

    def _enter_mode(self, mode: CopterMode, now_us: int, view: VehicleView, *,
                    start_mission: bool = True) -> None:
        self.mode = mode
        self._setpoint_warned = False
        self._no_input_warned = False
        self._carrot = None
        self.executor_config = self.default_executor_config  # DO_CHANGE_SPEED lasts a mode
        self._executor = None
        self._executor_is_mission = False
        self._guided = None
        self._attitude = None
        self._stick = None
        self._throw = None
        self._home_hold = False
        self.autoyaw.reset()
        p = self.pilot_config
        self._hold_enu_m = (stopping_point(view, p.max_accel_xy_m_s2, p.max_accel_z_m_s2)
                            if self.flying(view) else view.pos_enu_m.copy())
        if mode == CopterMode.THROW:
            self._throw = ThrowMode(self.throw_config)
        if not self.armed:
            return
        if mode == CopterMode.AUTO and self.flying(view) and start_mission:
            self._start_mission(now_us)
        elif mode in (CopterMode.RTL, CopterMode.SMART_RTL) and self.landed:
            self._home_hold = True  # ArduCopter's RTL and SmartRTL keep it at ground idle
        elif mode == CopterMode.RTL:
            self._run_items((MissionItem(seq=1, command=mav.MAV_CMD_NAV_RETURN_TO_LAUNCH),))
        elif mode == CopterMode.LAND:
            self._run_items((MissionItem(seq=1, command=mav.MAV_CMD_NAV_LAND),))
        elif mode == CopterMode.SMART_RTL:
            self._run_items(self._smart_rtl_items(view))
        elif mode == CopterMode.GUIDED_NOGPS:
            self._attitude = _AttitudeHold(None, now_us, AltitudeTarget())
        elif mode == CopterMode.CIRCLE:
            self._stick = CircleNav(self.circle_config, p, view, self.pilot_frame_yaw())
        elif mode in STICK_MODES:
            self._stick = self._stick_mode(mode, view)

    def _stick_mode(self, mode: CopterMode, view: VehicleView):
        p = self.pilot_config
        if mode == CopterMode.STABILIZE:
            return Stabilize(p)
        if mode == CopterMode.ACRO:
            return Acro(p)
        if mode == CopterMode.SPORT:
            return Acro(p, sport=True)
        if mode == CopterMode.ALT_HOLD:
            return AltHold(p)
        if mode == CopterMode.LOITER:
            return Loiter(p, view)
        if mode == CopterMode.POSHOLD:
            return PosHold(p, view)
        raise ValueError(f"{mode.name} is not a stick mode")  # unreachable: STICK_MODES

    def _run_items(self, items) -> None:
        self._executor = MissionExecutor(items, self.origin, self.executor_config,
                                         home_enu_m=self.home_enu_m,
                                         return_planner=self._return_plan)
        self._executor_is_mission = False

    def _smart_rtl_items(self, view: VehicleView) -> tuple[MissionItem, ...]:
        """The retraced path as waypoints (AMSL, so the recorded altitudes are flown), then
        home at the last point's altitude, then LAND."""
        radius = self.path.config.accuracy_m
        points = self.path.return_path(view.pos_enu_m)
        home = self.home_enu_m.copy()
        last = points[-1] if points else view.pos_enu_m
        home[2] = max(float(last[2]), home[2] + self.config.airborne_altitude_m)
        points = [*points, home]
        items = []
        for p in points:
            lat, lon, alt = enu_to_geodetic(self.origin, p)
            items.append(MissionItem(seq=len(items) + 1, frame=mav.MAV_FRAME_GLOBAL,
                                     command=mav.MAV_CMD_NAV_WAYPOINT, param2=radius,
                                     x=float(lat), y=float(lon), z=float(alt)))
        items.append(MissionItem(seq=len(items) + 1, command=mav.MAV_CMD_NAV_LAND))
        return tuple(items)

    def _start_mission(self, now_us: int) -> None:
        # A finished mission starts again from its first item (ArduPilot's resume()).
        start = (self.mission[0].seq if self.mission_finished or not self.mission_seq
                 else self.mission_seq)
        self._executor = MissionExecutor(self.mission, self.origin, self.executor_config,
                                         start_seq=start, home_enu_m=self.home_enu_m,
                                         return_planner=self._return_plan)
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

    def _disarm(self, text: str, severity: int = Severity.INFO) -> None:
        self.armed = False
        self._executor = None
        self._executor_is_mission = False
        self._guided = None
        self._attitude = None
        self._armed_on_ground_since_us = None
        self._home_hold = False
        self.path.stop()
        if self._throw is not None:
            self._throw = ThrowMode(self.throw_config)
        self._say(severity, text)

    # --- every reference step ----------------------------------------------------------------
    def update(self, now_us: int, view: VehicleView,
               last_gcs_heartbeat_us: int | None = None) -> Setpoint | None:
        """The reference for this step, or None when disarmed (motor off)."""
        dt = (0.02 if self._last_update_us is None
              else min(max(now_us - self._last_update_us, 0) * 1e-6, _MAX_STEP_S))
        self._last_update_us = now_us
        self._last_view = view
        self._track_fault()
        self._check_gcs_failsafe(now_us, view, last_gcs_heartbeat_us)
        self._check_radio(now_us, view)
        self._check_safety(now_us, view)
        if not self.armed:
            return None
        if self.flying(view):
            self._took_off = True
            message = self.path.update(view.pos_enu_m)
            if message:
                self._say(Severity.WARNING, message)
        self._detect_landing(now_us, view)
        sp = self._reference(now_us, view, dt)
        self._climb_asked = sp.vel_enu_m_s[2] > 0.0  # (a takeoff's pull up, a climb)
        if sp.landed_request_disarm:
            self._disarm("Landed: disarming")
            return None
        if self._throw is not None and self._throw.next_mode is not None:
            self._throw_done(now_us, view)
        # Auto-disarm: on the ground for DISARM_DELAY (0 = never) without having taken off, or
        # landed in a stick mode with the throttle at the bottom (ArduCopter's throttle_zero).
        if self._idle_on_ground(now_us, view) and self.config.disarm_delay_s > 0.0:
            if self._armed_on_ground_since_us is None:
                self._armed_on_ground_since_us = now_us
            elif now_us - self._armed_on_ground_since_us >= self.config.disarm_delay_s * 1e6:
                self._disarm("Disarming: no takeoff"
                             if not (self._took_off or self._landed_after_flight)
                             else "Disarming: landed")
                return None
        else:
            self._armed_on_ground_since_us = None
        return sp

    def _idle_on_ground(self, now_us: int, view: VehicleView) -> bool:
        if not view.on_ground or self.mode == CopterMode.THROW:
            return False
        if not self._took_off or self._home_hold:
            return True
        if self.mode in (CopterMode.GUIDED, CopterMode.GUIDED_NOGPS) and self.landed:
            return True  # landed in GUIDED: the auto-disarm runs (ArduCopter's land_complete)
        if self.mode in STICK_MODES or self.mode == CopterMode.CIRCLE:
            thr = self.rc.throttle_pwm(now_us)
            return thr is None or self.rc.config.cal(self.rc.config.throttle_channel).range(
                thr) == 0.0
        return False

    def _context(self, now_us: int, view: VehicleView, dt: float) -> PilotContext:
        sticks = self.rc.sticks(now_us)
        if sticks is None:
            # No pilot: centred sticks, the throttle at mid stick (hold), or at the bottom on
            # the ground (the vehicle does not lift off by itself).
            sticks = Sticks(throttle=0.0 if view.on_ground else 0.5)
            if self.flying(view) and not self._no_input_warned:
                self._no_input_warned = True
                self._say(Severity.NOTICE, f"{self.mode.name}: no pilot input; sticks centred")
        elif sticks.yaw_right != 0.0 and not self.yaw_controllable:
            self._say_once("yaw_stick", Severity.WARNING,
                           f"Yaw stick ignored: propeller {self.stuck_prop} is stuck, the "
                           "heading cannot be controlled")
        if self.simple_mode == 2:
            self._update_super_simple(view)
        return PilotContext(now_us, dt, view, sticks, self.yaw_rad, self.stick_frame_yaw(),
                            self.yaw_controllable)

    def _update_super_simple(self, view: VehicleView) -> None:
        """Super simple's frame: forward = away from home, once 10 m out (ArduCopter's
        SUPER_SIMPLE_RADIUS), updated when the bearing moved by 5 degrees or more."""
        d = view.pos_enu_m[:2] - self.home_enu_m[:2]
        if float(np.hypot(d[0], d[1])) < _SUPER_SIMPLE_RADIUS_M:
            return
        bearing = math.atan2(float(d[1]), float(d[0]))
        if abs(math.remainder(bearing - self._super_simple_yaw, math.tau)) >= math.radians(5.0):
            self._super_simple_yaw = bearing

    def _reference(self, now_us: int, view: VehicleView, dt: float) -> Setpoint:
        mode = self.mode
        if self._executor is not None:
            sp = self._executor.update(now_us, view)
            for event in self._executor.pop_events():
                if event.kind == EventKind.CURRENT_CHANGED:
                    self.autoyaw.new_waypoint()
                if self._executor_is_mission:
                    self._events.append(event)
                    if event.kind == EventKind.MISSION_COMPLETE:
                        self.mission_finished = True
            for request in self._executor.pop_do_requests():  # after the events: see _apply_do
                self._apply_do(request, view)
            if self._executor_is_mission and self._executor.current_seq is not None:
                self.mission_seq = self._executor.current_seq
            if MODES[mode].auto_yaw:
                rtl = (mode in (CopterMode.RTL, CopterMode.SMART_RTL)
                       or self._executor.current_command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)
                yaw = self.autoyaw.update(dt, view.pos_enu_m, view.vel_enu_m_s,
                                          self._executor.target_enu_m, rtl)
                sp = replace(sp, yaw_rad=yaw)
            return sp
        if mode in (CopterMode.GUIDED, CopterMode.GUIDED_NOGPS) and self._attitude is not None:
            return self._attitude_reference(now_us, view, dt)
        guided_landed = mode == CopterMode.GUIDED and self.landed
        if mode == CopterMode.GUIDED and self._guided is not None and not guided_landed:
            return self._guided_reference(now_us, view, dt)
        if self._stick is not None:
            return self._stick.update(self._context(now_us, view, dt))
        if self._throw is not None:
            return self._throw.update(now_us, view, dt, self.tilt_rad)
        if (mode == CopterMode.AUTO or not self._took_off or guided_landed
                or self._home_hold):
            return self._ground_idle(view)  # AUTO on the ground waits for MISSION_START
        hold = self._hold_enu_m if self._hold_enu_m is not None else view.pos_enu_m
        return Setpoint(hold.copy(), np.zeros(3), None, Phase.LOITER, None)

    def _apply_do(self, request: DoRequest, view: VehicleView) -> None:
        """A mission's heading or home item. Applied after the step's events, so a
        CONDITION_YAW turns the vehicle on the leg after it, until the next waypoint starts
        (ArduCopter runs it alongside the waypoint before it)."""
        item, cmd = request.item, request.item.command
        what = f"Mission item {item.seq} {item.command_name.removeprefix('MAV_CMD_')}"
        if cmd == mav.MAV_CMD_DO_SET_HOME:
            here = _param_or_zero(item.param1) == 1.0 or request.pos_enu_m is None
            self._set_home(view.pos_enu_m if here else request.pos_enu_m, lock=False)
            return
        clears = cmd == mav.MAV_CMD_DO_SET_ROI_NONE or (
            cmd != mav.MAV_CMD_CONDITION_YAW and request.pos_enu_m is None)
        if clears:
            self.autoyaw.set_roi(None)
        elif not self.yaw_controllable:
            self._say_once(f"mission:{item.seq}", Severity.WARNING,
                           f"{what} skipped: propeller {self.stuck_prop} is stuck, the heading "
                           "cannot be controlled")
        elif cmd == mav.MAV_CMD_CONDITION_YAW:
            self.autoyaw.set_fixed(self.yaw_rad, **condition_yaw_args(
                item.param1, item.param2, item.param3, item.param4))
        else:
            self.autoyaw.set_roi(request.pos_enu_m)

    def _move_home(self, pos_enu_m) -> None:
        """Home is at ``pos_enu_m`` now; the fence's circle and altitudes follow it."""
        self.home_enu_m = np.array(pos_enu_m, float)
        self.safety.fence.home_enu_m = self.home_enu_m.copy()

    def _set_home(self, pos_enu_m, *, lock: bool) -> None:
        self._move_home(pos_enu_m)
        self.home_locked = self.home_locked or lock
        h = self.home
        self._say(Severity.INFO, f"Home set to {h.lat_deg:.7f}, {h.lon_deg:.7f}, "
                                 f"{h.alt_amsl_m:.1f} m AMSL")

    def _ground_idle(self, view: VehicleView) -> Setpoint:
        pos = view.pos_enu_m.copy()
        pos[2] = -GROUND_IDLE_DEPTH_M
        return Setpoint(pos, np.zeros(3), None, Phase.IDLE, None)

    def _throw_done(self, now_us: int, view: VehicleView) -> None:
        mode = self._throw.next_mode
        self._throw.next_mode = None
        if mode == CopterMode.THROW:
            return  # THROW_NEXTMODE 18: stay in THROW, holding
        decision = self._set_mode(mode, now_us, view)
        if decision.result != ACCEPTED:
            self._say(Severity.WARNING, f"Throw: {decision.text}; holding")

    def _extrapolate(self, g: _GuidedTarget, now_us: int) -> tuple[np.ndarray, float | None]:
        """Where a GUIDED target's point is at ``now_us``: moved along its velocity (a velocity
        target, or a position target given with one; for at most ``guided_timeout_s``),
        heading turned by a yaw-rate target."""
        dt_s = min((now_us - g.updated_us) * 1e-6, self.config.guided_timeout_s)
        moves = g.velocity_only or g.vel_enu_m_s.any()
        pos = g.pos_enu_m + g.vel_enu_m_s * dt_s if moves else g.pos_enu_m
        yaw = g.yaw_rad
        if g.yaw_rate_rad_s is not None:
            yaw = (self.yaw_rad if yaw is None else yaw) + g.yaw_rate_rad_s * dt_s
        return pos, yaw

    def _guided_reference(self, now_us: int, view: VehicleView, dt: float) -> Setpoint:
        g = self._guided
        if (np.any(g.vel_enu_m_s)
                and now_us - g.updated_us > self.config.guided_timeout_s * 1e6):
            # A target's velocity not refreshed: stop where it led, as ArduCopter does.
            g.pos_enu_m, g.yaw_rad = self._extrapolate(g, now_us)
            g.vel_enu_m_s = np.zeros(3)
            g.yaw_rate_rad_s = None
            g.updated_us = now_us
            self._say(Severity.WARNING, "GUIDED: velocity target timed out")
        if g.yaw_rate_rad_s is not None and g.yaw_rad is None:
            g.yaw_rad = self.yaw_rad  # integrate from the heading the target was given at
        pos, yaw = self._extrapolate(g, now_us)
        if yaw is None and g.yaw_rate_rad_s is None:  # no heading given: auto-yaw
            yaw = self.autoyaw.update(dt, view.pos_enu_m, view.vel_enu_m_s,
                                      None if g.velocity_only else pos)
        if g.velocity_only:
            ref, vel = self._shape_velocity(g.vel_enu_m_s, now_us, view)
            pos = ref
        else:
            ref, vel = self._advance_carrot(g, pos, now_us, view)
        climbing = view.on_ground or pos[2] > view.pos_enu_m[2] + 0.5
        phase = Phase.TAKEOFF if climbing else Phase.WAYPOINT
        return Setpoint(ref, vel, yaw, phase, None)

    def _shape_velocity(self, target: np.ndarray, now_us: int, view: VehicleView):
        """A velocity target flown as ArduCopter's GUIDED velocity control: the reference's
        velocity changes toward the target's by at most ``accel_m_s2`` (WPNAV_ACCEL) and its
        position integrates it; returns (reference position, velocity feed-forward). A target
        that starts, changes or times out (to zero) is so reached smoothly: the reference's
        velocity stepped to it before, and a timed-out target stopped it dead. The reference
        continues from the carrot of the target before (a position or velocity target), or
        starts at the vehicle.

        The target's speed is limited to what the controller flies (its shaped reference's
        3 m/s across, and WPNAV_SPEED_UP / _DN within its 1.5 m/s up and down), and the
        reference is kept within the distance it takes to stop from that speed of the vehicle
        (ArduCopter's position controller limits its position error likewise): a target the
        vehicle cannot follow ran the reference ahead of it (13 m after 10 s at 5 m/s), and the
        vehicle flew on that far after a stop."""
        if self._carrot is None or now_us - self._carrot_us > _CARROT_STALE_US:
            self._carrot = view.pos_enu_m.copy()
            self._carrot_us = now_us
            self._carrot_vel = None
        if self._carrot_vel is None:
            self._carrot_vel = view.vel_enu_m_s.copy()
        dt = (now_us - self._carrot_us) * 1e-6
        if dt <= 0.0:
            return self._carrot.copy(), self._carrot_vel.copy()
        self._carrot_us = now_us
        pc, cfg = self.pilot_config, self.executor_config
        accel = cfg.accel_m_s2
        v_xy = pc.max_speed_xy_m_s
        up = min(cfg.climb_speed_m_s, pc.max_speed_z_m_s)
        down = min(cfg.descent_speed_m_s, pc.max_speed_z_m_s)
        want = target.astype(float)
        h = math.hypot(want[0], want[1])
        if h > v_xy:
            want[:2] *= v_xy / h
        want[2] = min(max(want[2], -down), up)
        old = self._carrot_vel
        change = want - old
        n = math.sqrt(float(change @ change))
        budget = accel * dt
        new = want if n <= budget else old + change * (budget / n)
        carrot = self._carrot
        carrot += 0.5 * (old + new) * dt
        # the leash: within the stopping distance of the vehicle, across and along z
        ahead = carrot - view.pos_enu_m
        leash_xy = v_xy * v_xy / (2.0 * accel)
        d = math.hypot(ahead[0], ahead[1])
        if d > leash_xy:
            carrot[:2] = view.pos_enu_m[:2] + ahead[:2] * (leash_xy / d)
        leash_z = max(up, down) ** 2 / (2.0 * accel)
        if abs(ahead[2]) > leash_z:
            carrot[2] = view.pos_enu_m[2] + math.copysign(leash_z, ahead[2])
        self._carrot_vel = new
        return carrot.copy(), new.copy()

    def _attitude_reference(self, now_us: int, view: VehicleView, dt: float) -> Setpoint:
        """SET_ATTITUDE_TARGET flown: the lean and a climb rate (or the collective); level and
        holding the altitude without a target or once it is older than ``guided_timeout_s``."""
        a = self._attitude
        t = a.target
        if t is not None and now_us - a.updated_us > self.config.guided_timeout_s * 1e6:
            self._say(Severity.WARNING, "GUIDED: attitude target timed out; levelling")
            a.target = t = None
        lean = np.zeros(2) if t is None else np.array(t.lean_enu_rad, float)
        n = float(np.linalg.norm(lean))
        limit = self.pilot_config.angle_max_rad
        if n > limit:
            lean *= limit / n
        thrust = None
        if t is not None and t.thrust_fraction is not None:
            ttw = self.pilot_config.max_thrust_to_weight
            thrust = min(max(t.thrust_fraction, 0.0), 1.0) * ttw
            z, vz = float(view.pos_enu_m[2]), 0.0
            if view.on_ground and thrust <= 1.0:
                lean[:] = 0.0
        else:
            climb = 0.0 if t is None or t.climb_rate_m_s is None else t.climb_rate_m_s
            p = self.pilot_config
            climb = min(max(climb, -p.descent_max_m_s), p.climb_max_m_s)
            z, vz, landed = a.alt.update(PilotContext(now_us, dt, view, Sticks(), self.yaw_rad,
                                                      self.pilot_frame_yaw(),
                                                      self.yaw_controllable), climb)
            if landed:
                lean[:] = 0.0
        if not self.yaw_controllable or t is None:
            yaw = a.yaw_rad
        elif t.yaw_rad is not None:
            yaw = a.yaw_rad = t.yaw_rad
        else:
            base = self.yaw_rad if a.yaw_rad is None else a.yaw_rad
            yaw = a.yaw_rad = _wrap(base + (t.yaw_rate_rad_s or 0.0) * dt)
        pos = view.pos_enu_m.copy()
        pos[2] = z
        return Setpoint(pos, np.array([0.0, 0.0, vz]), yaw, Phase.PILOT, None,
                        lean_enu_rad=lean, thrust_to_weight=thrust)

    def _advance_carrot(self, g: _GuidedTarget, point: np.ndarray, now_us: int,
                        view: VehicleView):
        """Move the reference point toward a position target at the target's (or the mission)
        speeds, speeding up and braking at the acceleration of the mission's legs
        (``accel_m_s2``); returns (reference position, velocity feed-forward).

        The target is a point, at rest or moving at the target's velocity (``point`` is where
        it is now: a position target given with a velocity, as ArduCopter's GUIDED PosVel and
        MAVSDK's ``set_position_velocity_ned`` stream a trajectory). The reference moves with
        the point and closes on it in the point's frame: its speed toward the point (signed:
        a reference moving away, or left behind by a point that moves on, first slows down)
        changes at ``accel_m_s2`` and brakes to arrive on the point with its velocity, which
        is fed forward; with a velocity across the way to the point (a turn), the velocity
        changes straight toward the point's way at the speed it may have there, within the
        same acceleration (braking toward the point first, when it must). A point at rest
        is the case of a zero velocity: a target behind the reference is reached by slowing
        down, turning back and braking onto it.

        A reference that stops dead at the target leaves the vehicle, which lags it, to
        overshoot by its lag (0.45 m on a 1 m/s takeoff to 5 m); one that climbs while the
        vehicle still sits on the ground (spooling up, breaking free) runs ahead and the
        catch-up overshoots more (0.5 m 0.3 s after arming): so the reference stays at the
        vehicle until it leaves the ground, asking to climb at the speed it would climb at (the
        feed-forward that lifts it), as ArduCopter's takeoff holds its target until the vehicle
        flies (tests/test_takeoff.py). Like ArduCopter's position controller it brakes toward
        every point at rest, so a stream of position-only targets moving at u is followed
        u^2 / 2a behind (0.5 m at 1 m/s): give their velocity for a trajectory."""
        if self._carrot is None or now_us - self._carrot_us > _CARROT_STALE_US:
            # a new target, or one after a spell without (attitude or velocity targets)
            self._carrot = view.pos_enu_m.copy()
            self._carrot_us = now_us
            self._carrot_vel = None
        if self._carrot_vel is None:
            self._carrot_vel = view.vel_enu_m_s.copy()  # from the vehicle's velocity
        dt = max(0.0, (now_us - self._carrot_us) * 1e-6)
        if dt == 0.0:  # no time has passed (a target and an update at the same time)
            return self._carrot.copy(), self._carrot_vel.copy()
        self._carrot_us = now_us
        cfg = self.executor_config
        accel = cfg.accel_m_s2
        carrot = self._carrot
        v_pt = g.vel_enu_m_s  # the point's velocity (zero: a point at rest)
        lift_off = view.on_ground and point[2] > carrot[2]  # not yet off the ground: hold
        moving = bool(v_pt.any()) and not lift_off  # (held at the vehicle: not with the point)
        if moving:
            carrot += v_pt * dt  # the reference moves with the point's frame
        # the reference's velocity in the point's frame (held: the ground's)
        rel = self._carrot_vel - v_pt if moving else self._carrot_vel
        delta = point - carrot
        vel = np.zeros(3)  # in the point's frame, until the end
        dist = math.hypot(delta[0], delta[1])
        if dist > 0.0:
            ux, uy = delta[0] / dist, delta[1] / dist
        else:  # on the point: the way the point leaves the reference
            w = math.hypot(rel[0], rel[1])
            ux, uy = (-rel[0] / w, -rel[1] / w) if w > 0.0 else (0.0, 0.0)
        if (ux or uy) and not lift_off:
            # the speed toward the point, and the velocity across the way to it (a turn)
            along = float(rel[0]) * ux + float(rel[1]) * uy
            cx, cy = float(rel[0]) - along * ux, float(rel[1]) - along * uy
            v_max = g.speed_m_s or cfg.cruise_speed_m_s
            speed = _shaped_speed(along, dist, v_max, accel, dt)
            if cx or cy:  # one acceleration for the speed toward the point and across
                across = math.hypot(cx, cy)
                budget = accel * dt
                if speed >= along:  # not braking: straight (in velocity) toward the wanted
                    # velocity, the point's way at the speed the braking allows
                    half = 0.5 * budget
                    want = min(v_max, math.sqrt(half * half + 2.0 * accel * dist) - half)
                    d_along = max(0.0, want - along)
                    f = min(1.0, budget / math.hypot(d_along, across))
                    speed = min(speed, along + d_along * f)
                    cut = across * f
                else:  # braking toward the point (it must, to arrive) comes first
                    d = along - speed
                    cut = min(across, math.sqrt(max(0.0, budget * budget - d * d)))
                keep = (across - cut) / across
                cx, cy = cx * keep, cy * keep
            step = min(dist, speed * dt)
            carrot[0] += ux * step + cx * dt
            carrot[1] += uy * step + cy * dt
            if (cx or cy) or (step < dist and (carrot[0] != point[0] or carrot[1] != point[1])):
                vel[0], vel[1] = ux * speed + cx, uy * speed + cy
        dz = float(delta[2])
        up = dz > 0.0 or (dz == 0.0 and rel[2] < 0.0)  # toward the point, or the way it leaves
        v_z = g.speed_z_m_s or (cfg.climb_speed_m_s if up else cfg.descent_speed_m_s)
        dist_z = abs(dz)
        speed_z = _shaped_speed(float(rel[2]) if up else -float(rel[2]), dist_z, v_z, accel,
                                dt)
        step_z = min(dist_z, speed_z * dt)
        if lift_off:
            carrot[:2] = view.pos_enu_m[:2]
            carrot[2] = min(carrot[2], view.pos_enu_m[2])
        else:
            carrot[2] += step_z if up else -step_z
        if step_z < dist_z and carrot[2] != point[2]:
            vel[2] = speed_z if up else -speed_z
        if moving:
            vel += v_pt
        self._carrot_vel = vel
        return carrot.copy(), vel

    # --- the fault, the pilot's radio and the ground station ----------------------------------
    def _track_fault(self) -> None:
        """Freeze the pilot frame when the yaw is lost (simple mode) and say so once."""
        if not self.yaw_controllable and self._fault_frame_yaw is None:
            self._fault_frame_yaw = self.yaw_rad
            self._said.clear()
            self._say(Severity.WARNING,
                      f"Yaw lost (propeller {self.stuck_prop} stuck): sticks now fly fixed to "
                      f"the ground, forward = heading {heading_deg(self.yaw_rad):03.0f} deg")
        elif self.yaw_controllable and self._fault_frame_yaw is not None:
            self._fault_frame_yaw = None
            self._said.clear()
            self._say(Severity.INFO, "Yaw control back: sticks fly relative to the heading")

    def _check_radio(self, now_us: int, view: VehicleView) -> None:
        """The flight-mode switch and the radio failsafe."""
        rc = self.rc
        position = rc.mode_switch(now_us)
        if (position is not None and position != self._switch_position
                and not self.radio_failsafe):
            self._switch_position = position
            mode = CopterMode(self.config.flight_modes[position - 1])
            decision = self._set_mode(mode, now_us, view)
            bit = 1 << (position - 1)  # ArduCopter sets simple mode whatever the mode change did
            self.simple_mode = (2 if self.config.super_simple & bit
                                else 1 if self.config.simple_modes & bit else 0)
            if decision.result == ACCEPTED:
                self._say(Severity.INFO, f"Mode switch position {position}: {mode.name}")
            else:
                self._say(Severity.WARNING, f"Mode switch position {position}: {decision.text}")
        if not self.config.fs_thr_enable or not rc.ever_present:
            if self.radio_failsafe:
                self.radio_failsafe = False
            return
        thr = rc.throttle_pwm(now_us)
        low = thr is not None and thr < rc.config.fs_throttle_pwm
        lost = low or not rc.present(now_us)
        if lost and not self.radio_failsafe:
            self.radio_failsafe = True
            self._radio_failsafe_action(now_us, view, "throttle low" if low else "no input")
        elif not lost and self.radio_failsafe:
            self.radio_failsafe = False
            self._say(Severity.INFO, "Radio failsafe cleared")

    def _radio_failsafe_action(self, now_us: int, view: VehicleView, why: str) -> None:
        """ArduCopter's failsafe_radio_on_event: disarm where it should, carry on where
        FS_OPTIONS says (AUTO: bit 0 or FS_THR_ENABLE 2, GUIDED: bit 2, a landing: bit 3),
        else FS_THR_ENABLE's mode, whether flying or not."""
        if not self.armed:
            self._say(Severity.WARNING, f"Radio failsafe ({why})")
        elif self._should_disarm_on_failsafe(now_us, view):
            self._disarm(f"Radio failsafe ({why}): disarming")
        elif self._failsafe_keeps_landing():
            self._keep_landing(f"Radio failsafe ({why})", now_us, view)
        elif self._radio_failsafe_continues():
            self._say(Severity.WARNING, f"Radio failsafe ({why}): continuing in {self.mode.name}")
        else:
            first, fallback = _FS_THR_ACTIONS[self.config.fs_thr_enable]
            for mode in (first, fallback):
                if self._set_mode(mode, now_us, view).result == ACCEPTED:
                    self._say(Severity.CRITICAL, f"Radio failsafe ({why}): {mode.name}")
                    return

    def _radio_failsafe_continues(self) -> bool:
        """FS_OPTIONS exceptions of the radio failsafe (FS_THR_ENABLE 2: bit 0's; GUIDED's
        only while the GCS failsafe watches the ground station, as ArduCopter's)."""
        if self.mode == CopterMode.AUTO:
            return (self.safety.continues(FailsafeOptions.CONTINUE_AUTO_ON_RC)
                    or self.config.fs_thr_enable == 2)
        if self.mode in (CopterMode.GUIDED, CopterMode.GUIDED_NOGPS):
            return (self.safety.continues(FailsafeOptions.CONTINUE_GUIDED_ON_RC)
                    and self.config.fs_gcs_enable != 0)
        return False

    def _failsafe_keeps_landing(self) -> bool:
        """A landing under way goes on through a radio or GCS failsafe: one a battery
        failsafe forced (whatever FS_OPTIONS says), or with FS_OPTIONS bit 3."""
        return self.landing and (self.safety.battery_forces_landing()
                                 or self.safety.continues(FailsafeOptions.CONTINUE_LANDING))

    def _keep_landing(self, what: str, now_us: int, view: VehicleView) -> None:
        """Go on landing, in LAND (ArduCopter's action: an RTL's or a mission's landing
        becomes LAND there)."""
        self._say(Severity.CRITICAL, f"{what}: continuing to land")
        if self.mode != CopterMode.LAND:
            self._enter_mode(CopterMode.LAND, now_us, view)

    def _check_gcs_failsafe(self, now_us: int, view: VehicleView,
                            last_gcs_heartbeat_us: int | None) -> None:
        if not self.config.fs_gcs_enable or last_gcs_heartbeat_us is None:
            return
        lost = now_us - last_gcs_heartbeat_us > self.config.fs_gcs_timeout_s * 1e6
        if lost and not self.gcs_failsafe:
            # ArduCopter's failsafe_gcs_on_event: disarm where it should, else RTL or LAND
            # unless FS_OPTIONS carries on; whether flying or not (a takeoff spooling up)
            self.gcs_failsafe = True
            mode = CopterMode.RTL if self.config.fs_gcs_enable == 1 else CopterMode.LAND
            if not self.armed:
                self._say(Severity.CRITICAL, "GCS failsafe")
            elif self._should_disarm_on_failsafe(now_us, view):
                self._disarm("GCS failsafe: disarming", Severity.CRITICAL)
            elif self._failsafe_keeps_landing():
                self._keep_landing("GCS failsafe", now_us, view)
            elif self._gcs_failsafe_continues():
                self._say(Severity.CRITICAL, f"GCS failsafe: continuing in {self.mode.name} "
                                             "(FS_OPTIONS)")
            else:
                self._say(Severity.CRITICAL, f"GCS failsafe: {mode.name}")
                if self.mode != mode:
                    self._enter_mode(mode, now_us, view)
        elif not lost and self.gcs_failsafe:
            self.gcs_failsafe = False
            self._say(Severity.INFO, "GCS failsafe cleared")

    # --- geofence, rally, battery failsafe (issue 13; the state is autopilot/safety.py) -------
    @property
    def landing(self) -> bool:
        """ArduCopter's is_landing(): LAND, or the descent of an RTL's or a mission's landing
        (not the leg to a NAV_LAND's point: a failsafe landed the vehicle short of it)."""
        return self.mode == CopterMode.LAND or (self._executor is not None
                                                and self._executor.descending)

    def _should_disarm_on_failsafe(self, now_us: int, view: VehicleView) -> bool:
        """ArduCopter's should_disarm_on_failsafe: landed (land_complete) or a takeoff still
        on the ground; in STABILIZE and ACRO also with the throttle stick at the bottom (a
        PWM below FS_THR_VALUE is a receiver's failsafe, not the stick: ArduCopter ignores
        it); in AUTO only before its mission started."""
        landed = self.landed or self._taking_off_on_ground(view)
        if self.mode in (CopterMode.STABILIZE, CopterMode.ACRO):
            rc = self.rc
            thr = rc.throttle_pwm(now_us)
            return landed or (thr is not None and thr >= rc.config.fs_throttle_pwm
                              and rc.config.cal(rc.config.throttle_channel).range(thr) == 0.0)
        if self.mode == CopterMode.AUTO:
            return landed and not self.mission_active
        return landed

    def _gcs_failsafe_continues(self) -> bool:
        """FS_OPTIONS exceptions of the GCS failsafe (a landing's: _failsafe_keeps_landing)."""
        if self.mode == CopterMode.AUTO:
            return self.safety.continues(FailsafeOptions.CONTINUE_AUTO_ON_GCS)
        if self.mode not in _AUTOPILOT_MODES:  # the pilot flies it
            return self.safety.continues(FailsafeOptions.CONTINUE_PILOT_ON_GCS)
        return False

    def _check_safety(self, now_us: int, view: VehicleView) -> None:
        for action in self.safety.update(now_us, view, self.armed,
                                         self._should_disarm_on_failsafe(now_us, view),
                                         self.mode, self.landing):
            self._apply_safety(action, now_us, view)

    def _apply_safety(self, action: SafetyAction, now_us: int, view: VehicleView) -> None:
        if action.mode is None:
            self._say(action.severity, action.text)
        elif action.mode in (DISARM, TERMINATE):
            self._disarm(action.text)
            self._texts[-1] = (action.severity, action.text)
        else:
            mode = action.mode
            if (mode == CopterMode.SMART_RTL and not self.path.available
                    and action.fallback is not None):
                mode = action.fallback  # ArduCopter: no SmartRTL path, the fallback mode
            text = action.text
            if action.fallback is not None:  # say which of the two it is
                text = text.replace(f"{action.mode.name} or {action.fallback.name}", mode.name)
            self._say(action.severity, text)
            if mode != self.mode:
                self._enter_mode(mode, now_us, view)

    def _return_plan(self, pos_enu_m, rtl_alt_m: float):
        """The RTL plan the executor flies: rally point or home (where DO_SET_HOME put it)."""
        return self.safety.return_plan(pos_enu_m, rtl_alt_m, self.home_enu_m)

    def rtl_target(self, pos_enu_m) -> np.ndarray:
        """Where an RTL from ``pos_enu_m`` would go now (ENU, z = return altitude) [m]."""
        plan = self._return_plan(pos_enu_m, self.executor_config.rtl_altitude_m)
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
