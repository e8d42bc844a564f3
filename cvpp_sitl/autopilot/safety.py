"""Geofence, rally points and the battery failsafe: what the commander consults every update.

The commander owns the modes; :class:`Safety` owns the state behind three of ArduCopter's
safety features and tells the commander what to do, as :class:`SafetyAction` s:

- the geofence (:mod:`.fence`): on a new breach while armed, ``FENCE_ACTION`` (1 RTL, 2 LAND,
  3 SMART_RTL else RTL, 4 BRAKE, 5 SMART_RTL else LAND; 0 only reports); farther than 100 m
  beyond the fence, LAND; landed (the commander's should_disarm_on_failsafe), disarm. In LAND
  the vehicle keeps landing;
- the battery failsafe (:mod:`.battery`): on a new level, ``BATT_FS_LOW_ACT`` or
  ``BATT_FS_CRT_ACT`` (1 LAND, 2 RTL, 3 SMART_RTL else RTL, 4 SMART_RTL else LAND, 5
  terminate: motor off, 6 RTL, 7 BRAKE), unless a higher-priority action was taken before
  (ArduCopter's order: terminate, land, RTL, SmartRTL or land, SmartRTL, none: a critical
  pack's RTL after a low pack's LAND keeps landing), only while armed; landed, disarm.
  ``FS_OPTIONS`` bit 3 keeps a landing landing, in LAND;
- the RTL target (:mod:`.rtl`): nearest rally point or home, at ArduCopter's return altitude,
  given to the mission executor (:meth:`Safety.return_plan`).

Each action names the mode (or a disarm) and the sentence for the ground station. ArduPilot's
"SmartRTL" actions name SMART_RTL with the fallback (RTL or LAND) the commander takes when there
is no SmartRTL path to retrace (:attr:`SafetyAction.fallback`), as ArduCopter does; a
"Terminate" stops the motor in the air, as ArduCopter's does.

Pure: time and the vehicle state come in as arguments; only onboard knowledge (the estimate,
the battery monitor's readings) is used.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntFlag

from cvpp_sitl.model.frames import Home

from .battery import MONITOR_OFF, BatteryConfig, BatteryLevel, BatteryMonitor
from .fence import GIVE_UP_DISTANCE_M, FenceConfig, FenceItem, FenceType, Geofence
from .mission import VehicleView
from .rtl import RallyItem, RallyPoints, ReturnConfig, ReturnPlan, plan_return
from .vocabulary import CopterMode, Severity

__all__ = ["Safety", "SafetyAction", "FailsafeOptions", "DISARM", "TERMINATE"]

DISARM = "disarm"  # SafetyAction.mode: disarm on the ground
TERMINATE = "terminate"  # SafetyAction.mode: stop the motor wherever the vehicle is


class FailsafeOptions(IntFlag):
    """FS_OPTIONS bits (ArduCopter)."""

    CONTINUE_AUTO_ON_RC = 1
    CONTINUE_AUTO_ON_GCS = 2
    CONTINUE_GUIDED_ON_RC = 4
    CONTINUE_LANDING = 8
    CONTINUE_PILOT_ON_GCS = 16
    RELEASE_GRIPPER = 32


# ArduCopter's FENCE_ACTION and BATT_FS_*_ACT numbers -> the mode this vehicle enters.
_FENCE_ACTION_MODES = {1: CopterMode.RTL, 2: CopterMode.LAND, 3: CopterMode.SMART_RTL,
                       4: CopterMode.BRAKE, 5: CopterMode.SMART_RTL}
_BATTERY_ACTION_MODES = {1: CopterMode.LAND, 2: CopterMode.RTL, 3: CopterMode.SMART_RTL,
                         4: CopterMode.SMART_RTL, 5: TERMINATE, 6: CopterMode.RTL,
                         7: CopterMode.BRAKE}
#: the mode a SMART_RTL action falls back to without a path: by action number
_FENCE_FALLBACKS = {3: CopterMode.RTL, 5: CopterMode.LAND}
_BATTERY_FALLBACKS = {3: CopterMode.RTL, 4: CopterMode.LAND}
#: ArduCopter's battery failsafe priorities by action number (0 highest: terminate, land, RTL,
#: SmartRTL or land, SmartRTL, none; the others last): a later level's action is taken only if
#: its priority is as high or higher than the highest taken (AP_BattMonitor::check_failsafes)
_BATTERY_PRIORITIES = {5: 0, 1: 1, 2: 2, 4: 3, 3: 4, 0: 5}
_BATTERY_PRIORITY_LAST = 6
_BATTERY_LAND_PRIORITY = _BATTERY_PRIORITIES[1]  # FAILSAFE_LAND_PRIORITY
_FENCE_NAMES = {FenceType.ALT_MAX: "max altitude", FenceType.CIRCLE: "circle",
                FenceType.POLYGON: "polygon", FenceType.ALT_MIN: "min altitude"}


@dataclass(frozen=True)
class SafetyAction:
    """What the commander should do: enter ``mode`` (a CopterMode, DISARM or TERMINATE, or
    None: only say ``text``), and announce ``text`` at ``severity``. ``fallback``: the mode to
    enter instead when ``mode`` (SMART_RTL) cannot be entered; ``text`` names both then."""

    mode: CopterMode | str | None
    text: str
    severity: int = Severity.CRITICAL
    fallback: CopterMode | None = None


def _names(mode: CopterMode, fallback: CopterMode | None) -> str:
    return mode.name if fallback is None else f"{mode.name} or {fallback.name}"


def fence_names(types: FenceType) -> str:
    return ", ".join(name for kind, name in _FENCE_NAMES.items() if types & kind)


@dataclass
class Safety:
    """The fence, the rally points, the RTL settings and the battery monitor of one vehicle."""

    home: Home
    fence: Geofence = field(default_factory=Geofence)
    rally: RallyPoints = field(default_factory=RallyPoints)
    return_config: ReturnConfig = field(default_factory=ReturnConfig)
    # no monitor until a vehicle with a battery configures one (SimVehicle does)
    battery: BatteryMonitor = field(
        default_factory=lambda: BatteryMonitor(BatteryConfig(monitor=MONITOR_OFF)))
    options: int = 16  # FS_OPTIONS (ArduCopter's default: continue pilot control on GCS loss)
    #: the highest priority of a battery failsafe action taken (None: none yet)
    battery_priority: int | None = None

    # --- configuration -----------------------------------------------------------------------
    def configure(self, fence: FenceConfig | None = None, battery: BatteryConfig | None = None,
                  return_config: ReturnConfig | None = None, options: int | None = None) -> None:
        if fence is not None:
            self.fence.configure(fence)
        if battery is not None:
            self.battery.config = battery
        if return_config is not None:
            self.return_config = return_config
        if options is not None:
            self.options = int(options)

    def set_fence_items(self, items: Sequence[FenceItem]) -> None:
        self.fence.set_items(items, self.home)

    def set_rally_items(self, items: Sequence[RallyItem]) -> None:
        self.rally.set_items(items, self.home)

    def set_home(self, home: Home) -> None:
        """Home moved: fence zones and rally points are re-projected around it."""
        self.home = home
        self.fence.set_home(home)
        self.rally.set_home(home)

    # --- queries -----------------------------------------------------------------------------
    def continues(self, option: FailsafeOptions) -> bool:
        return bool(self.options & option)

    def battery_forces_landing(self) -> bool:
        """A battery failsafe action that lands (LAND) or stops the motor (TERMINATE) was taken:
        ArduCopter's radio and GCS failsafes then let a landing go on
        (get_highest_failsafe_priority() <= FAILSAFE_LAND_PRIORITY)."""
        return self.battery_priority is not None and self.battery_priority <= _BATTERY_LAND_PRIORITY

    def prearm_failure(self, view: VehicleView) -> str | None:
        """The first failed fence or battery arming check, or None."""
        return self.fence.prearm_failure(view.pos_enu_m) or self.battery.prearm_failure()

    def return_plan(self, pos_enu_m, rtl_alt_m: float, home_enu_m=(0.0, 0.0, 0.0)
                    ) -> ReturnPlan:
        """Where an RTL from ``pos_enu_m`` goes (rally point or home, at ``home_enu_m`` in the
        frame: DO_SET_HOME moves it) and at what altitude."""
        return plan_return(pos_enu_m, rtl_alt_m, self.return_config, self.rally, self.fence,
                           home_enu_m)

    # --- every update ------------------------------------------------------------------------
    def update(self, now_us: int, view: VehicleView, armed: bool, landed: bool,
               mode: CopterMode, landing: bool) -> list[SafetyAction]:
        """Check the fence and the battery; the actions to take now, in order. ``landed``:
        a failsafe disarms rather than acts (the commander's should_disarm_on_failsafe);
        ``landing``: a landing's descent is under way (ArduCopter's is_landing). The battery
        acts only while armed, as ArduCopter's check_failsafes: a level reached disarmed acts
        at arming (a forced one: the arming check refuses the others)."""
        actions: list[SafetyAction] = []
        orig_breaches = self.fence.breaches
        new = self.fence.check(now_us, view.pos_enu_m, armed)
        if armed and new:
            actions.append(self._fence_action(new, landed, mode))
        elif orig_breaches and not self.fence.breaches:
            actions.append(SafetyAction(None, "Fence breach cleared", Severity.INFO))
        level = self.battery.pop_new_level() if armed else None
        if level is not None and self.battery.enabled:
            actions.append(self._battery_action(level, landed, landing, mode))
        return actions

    def _fence_action(self, new: FenceType, landed: bool, mode: CopterMode) -> SafetyAction:
        what = f"Fence breached: {fence_names(new)}"
        action = self.fence.config.action
        if action == 0:
            return SafetyAction(None, f"{what} (report only)", Severity.WARNING)
        if landed:
            return SafetyAction(DISARM, f"{what}; disarming")
        if mode == CopterMode.LAND:
            return SafetyAction(None, f"{what}; landing", Severity.CRITICAL)
        target = _FENCE_ACTION_MODES.get(action, CopterMode.RTL)
        fallback = _FENCE_FALLBACKS.get(action)
        if self.fence.breach_distance_m(new) > GIVE_UP_DISTANCE_M:
            target, fallback = CopterMode.LAND, None
        return SafetyAction(target, f"{what}; {_names(target, fallback)}", fallback=fallback)

    def _battery_action(self, level: BatteryLevel, landed: bool, landing: bool,
                        mode: CopterMode) -> SafetyAction:
        """As ArduCopter's handle_battery_failsafe, armed: landed it disarms (whatever the
        action, 0 too); a landing goes on with FS_OPTIONS bit 3; else the action."""
        cfg = self.battery.config
        text = self.battery.announcement()
        number = cfg.critical_action if level == BatteryLevel.CRITICAL else cfg.low_action
        severity = Severity.CRITICAL if level == BatteryLevel.CRITICAL else Severity.WARNING
        priority = _BATTERY_PRIORITIES.get(number, _BATTERY_PRIORITY_LAST)
        if self.battery_priority is not None and priority > self.battery_priority:
            # a lower-priority action after a higher one (a critical pack's RTL after a low
            # pack's LAND): ArduCopter keeps to the action taken
            return SafetyAction(None, text, severity)
        self.battery_priority = priority
        if landed:
            return SafetyAction(DISARM, f"{text}; disarming", severity)
        if number == 0:
            return SafetyAction(None, text, severity)
        if landing and self.continues(FailsafeOptions.CONTINUE_LANDING):
            # in LAND, as ArduCopter's action (an RTL's or a mission's descent becomes LAND)
            return SafetyAction(None if mode == CopterMode.LAND else CopterMode.LAND,
                                f"{text}; continuing to land", severity)
        target = _BATTERY_ACTION_MODES.get(number)
        fallback = _BATTERY_FALLBACKS.get(number)
        name = "motor off" if target == TERMINATE else _names(target, fallback)
        return SafetyAction(target, f"{text}; {name}", severity, fallback)
