"""What the MAVLink endpoint hands to the vehicle: small typed, frozen command objects.

Every command carries its :class:`Origin` (the link it came on, the sender's system and
component, and how the vehicle's decision is reported back). Commands whose class has
``needs_completion = True`` wait for the runtime's decision: the runtime calls
``MavlinkEndpoint.complete(cmd, result)`` exactly once and the endpoint sends exactly one
COMMAND_ACK (or MISSION_ACK for a guided-goto mission item) to the sender. The others are
notifications: the endpoint has already answered the sender.

Frames and units: the paper's world frame (ENU, z up, origin at home), SI units, radians. Yaw
``yaw_rad`` is the paper's psi (0 = East, counter-clockwise); ``yaw_rate_rad_s`` is d(psi)/dt.
Every float is finite; ``None`` means "not given". The one exception is :class:`MissionUploaded`,
whose items may carry NaN in param1..param4, MAVLink's "use the default" (mission.MissionItem
accepts exactly that and nothing else non-finite).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import ClassVar

from .fence import FenceItem
from .mission import MissionItem
from .rtl import RallyItem
from .vocabulary import CopterMode

__all__ = [
    "ReplyKind",
    "Origin",
    "Command",
    "Arm",
    "Disarm",
    "SetMode",
    "Takeoff",
    "Land",
    "ReturnToLaunch",
    "MissionStart",
    "SpeedType",
    "ChangeSpeed",
    "Reposition",
    "PositionTarget",
    "InjectFault",
    "ClearFault",
    "MissionUploaded",
    "MissionCleared",
    "MissionSetCurrent",
    "ParamChanged",
    "StorageAction",
    "ParamStorage",
    "Reboot",
    "RcOverride",
    "ManualControl",
    "ConditionYaw",
    "SetRoi",
    "SetHome",
    "AttitudeTarget",
    "FenceUploaded",
    "RallyUploaded",
    "FenceEnableAction",
    "FenceEnable",
]


class ReplyKind(IntEnum):
    """How the vehicle's decision on a command goes back to its sender."""

    NONE = 0  # a notification: nothing more to send
    COMMAND_ACK = 1  # one COMMAND_ACK with Origin.command
    MISSION_ACK = 2  # one MISSION_ACK (guided-goto MISSION_ITEM with current = 2)


@dataclass(frozen=True)
class Origin:
    """Where a command came from: link, sender address, the reply expected, a unique token."""

    link_id: int
    sysid: int
    compid: int
    reply: ReplyKind = ReplyKind.NONE
    command: int = 0  # MAV_CMD of the ACK (or the message id 11 for SET_MODE)
    token: int = 0  # unique per command of one endpoint; matches complete() to the request
    now_us: int = 0  # simulated time of reception


@dataclass(frozen=True)
class Command:
    """Base class. ``origin`` is keyword-only so that subclasses keep positional fields."""

    needs_completion: ClassVar[bool] = False
    origin: Origin = field(kw_only=True)


@dataclass(frozen=True)
class Arm(Command):
    """MAV_CMD_COMPONENT_ARM_DISARM param1 = 1; ``force`` skips pre-arm checks (param2 2989)."""

    needs_completion: ClassVar[bool] = True
    force: bool = False


@dataclass(frozen=True)
class Disarm(Command):
    """MAV_CMD_COMPONENT_ARM_DISARM param1 = 0; ``force`` disarms in flight (param2 21196)."""

    needs_completion: ClassVar[bool] = True
    force: bool = False


@dataclass(frozen=True)
class SetMode(Command):
    """DO_SET_MODE (ArduPilot or PX4 encoding) or the SET_MODE message, decoded."""

    needs_completion: ClassVar[bool] = True
    custom_mode: CopterMode


@dataclass(frozen=True)
class Takeoff(Command):
    """MAV_CMD_NAV_TAKEOFF: climb to ``alt_m`` above home [m] (param7, or z of COMMAND_INT)."""

    needs_completion: ClassVar[bool] = True
    alt_m: float


@dataclass(frozen=True)
class Land(Command):
    """MAV_CMD_NAV_LAND: land where the vehicle is."""

    needs_completion: ClassVar[bool] = True


@dataclass(frozen=True)
class ReturnToLaunch(Command):
    """MAV_CMD_NAV_RETURN_TO_LAUNCH."""

    needs_completion: ClassVar[bool] = True


@dataclass(frozen=True)
class MissionStart(Command):
    """MAV_CMD_MISSION_START: run items ``first``..``last`` (wire seq; 0 = from the start/end)."""

    needs_completion: ClassVar[bool] = True
    first: int = 0
    last: int = 0


class SpeedType(IntEnum):
    """SPEED_TYPE of DO_CHANGE_SPEED param1."""

    AIRSPEED = 0
    GROUNDSPEED = 1
    CLIMB_SPEED = 2
    DESCENT_SPEED = 3


@dataclass(frozen=True)
class ChangeSpeed(Command):
    """MAV_CMD_DO_CHANGE_SPEED: ``speed_m_s`` > 0, or None = back to the default (param2 -2)."""

    needs_completion: ClassVar[bool] = True
    speed_type: SpeedType
    speed_m_s: float | None


@dataclass(frozen=True)
class Reposition(Command):
    """Go to a point and hold: MAV_CMD_DO_REPOSITION or a guided-goto MISSION_ITEM (current=2).

    ``lat_deg``/``lon_deg`` as sent, ``alt_m`` above home, ``pos_enu_m`` the same point in the
    local frame (via frames, around the current home). ``speed_m_s`` None = default speed;
    ``yaw_rad`` None = keep the yaw behaviour; ``change_mode`` = switch to GUIDED first
    (MAV_DO_REPOSITION_FLAGS_CHANGE_MODE; always True for a guided-goto item).
    """

    needs_completion: ClassVar[bool] = True
    lat_deg: float
    lon_deg: float
    alt_m: float
    pos_enu_m: tuple[float, float, float]
    speed_m_s: float | None = None
    yaw_rad: float | None = None
    change_mode: bool = False


@dataclass(frozen=True)
class PositionTarget(Command):
    """A GUIDED setpoint (SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT), in the paper frame.

    At least one of position and velocity is given. ``pos_enu_m`` [m] around home,
    ``vel_enu_m_s`` [m/s], ``yaw_rad`` psi, ``yaw_rate_rad_s`` d(psi)/dt. The message carries no
    reply; a setpoint that cannot be honoured is refused with a STATUSTEXT.
    """

    pos_enu_m: tuple[float, float, float] | None = None
    vel_enu_m_s: tuple[float, float, float] | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None


@dataclass(frozen=True)
class InjectFault(Command):
    """MAV_CMD_INJECT_FAILURE (servo): the pitch servo of propeller ``prop`` (1..4) fails.

    ``kind`` is a :data:`~cvpp_sitl.model.params.FAULT_KINDS` name: STUCK is "jam" (frozen where
    the servo is) or, with an angle, "jam-at"; WRONG is "runaway"; INTERMITTENT "intermittent".
    ``angle_rad`` is the angle of a jam-at or runaway [rad] (param4, if the caller gives a
    finite, in-range value: an extension of ours); None: where it is, or a hard-over.
    """

    needs_completion: ClassVar[bool] = True
    prop: int
    angle_rad: float | None = None
    kind: str | None = None


@dataclass(frozen=True)
class ClearFault(Command):
    """MAV_CMD_INJECT_FAILURE (servo, ok): clear the fault of ``prop`` (None = every propeller)."""

    needs_completion: ClassVar[bool] = True
    prop: int | None = None


@dataclass(frozen=True)
class MissionUploaded(Command):
    """A complete, validated mission upload (already answered with MISSION_ACK ACCEPTED).

    ``items`` are the wire items 1..n (seq 0, home, is not part of the mission, as in ArduPilot).
    """

    items: tuple[MissionItem, ...] = ()


@dataclass(frozen=True)
class MissionCleared(Command):
    """MISSION_CLEAR_ALL or an upload of count 0 (already answered)."""


@dataclass(frozen=True)
class MissionSetCurrent(Command):
    """MISSION_SET_CURRENT or MAV_CMD_DO_SET_MISSION_CURRENT: continue at wire seq ``seq``."""

    seq: int


@dataclass(frozen=True)
class ParamChanged(Command):
    """PARAM_SET accepted (already echoed with PARAM_VALUE); for the log.

    The runtime applies parameter changes from ``ParamStore.drain_changes()``, which sees every
    change whatever its source; this command only says who made this one.
    """

    name: str
    value: float


class StorageAction(IntEnum):
    """MAV_CMD_PREFLIGHT_STORAGE param1."""

    READ = 0  # reload parameters from persistent storage
    WRITE = 1  # save parameters
    RESET = 2  # reset parameters to their defaults


@dataclass(frozen=True)
class ParamStorage(Command):
    """MAV_CMD_PREFLIGHT_STORAGE: the runtime does the file I/O and completes the command."""

    needs_completion: ClassVar[bool] = True
    action: StorageAction


@dataclass(frozen=True)
class Reboot(Command):
    """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN param1 = 1 (reboot the autopilot)."""

    needs_completion: ClassVar[bool] = True


# --- pilot input, heading and home (issue 12) ----------------------------------------------


@dataclass(frozen=True)
class RcOverride(Command):
    """RC_CHANNELS_OVERRIDE, decoded: per channel 1..18 None (ignore), 0 (release) or PWM [us]."""

    channels: tuple[int | None, ...]


@dataclass(frozen=True)
class ManualControl(Command):
    """MANUAL_CONTROL: x forward, y right, r clockwise in -1000..1000, z throttle 0..1000.

    None marks an axis the sender does not use (INT16_MAX on the wire). ``buttons`` is kept for
    the log; the vehicle has no button functions.
    """

    x: int | None
    y: int | None
    z: int | None
    r: int | None
    buttons: int = 0


@dataclass(frozen=True)
class ConditionYaw(Command):
    """MAV_CMD_CONDITION_YAW in the paper frame (psi counter-clockwise from East).

    Absolute: ``yaw_rad`` is the target psi and ``direction`` +1 turns counter-clockwise (psi
    increasing), -1 clockwise, 0 the shortest way. Relative: ``offset_rad`` is added to the
    current heading target. ``rate_rad_s`` None = the default turn rate.
    """

    needs_completion: ClassVar[bool] = True
    yaw_rad: float | None = None
    offset_rad: float | None = None
    rate_rad_s: float | None = None
    direction: int = 0


@dataclass(frozen=True)
class SetRoi(Command):
    """MAV_CMD_DO_SET_ROI(_LOCATION) / _NONE: face ``pos_enu_m`` [m], or None to stop."""

    needs_completion: ClassVar[bool] = True
    pos_enu_m: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class SetHome(Command):
    """MAV_CMD_DO_SET_HOME: ``current`` (param1 = 1) or the given point.

    ``lat_deg``/``lon_deg``/``alt_amsl_m`` the new home as sent (ignored when ``current``);
    ``pos_enu_m`` the same point in the local frame (around the frame's origin).
    """

    needs_completion: ClassVar[bool] = True
    current: bool = True
    lat_deg: float = 0.0
    lon_deg: float = 0.0
    alt_amsl_m: float = 0.0
    pos_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class AttitudeTarget(Command):
    """SET_ATTITUDE_TARGET (GUIDED, GUIDED_NOGPS), decoded into the paper frame.

    ``lean_enu_rad`` the world-frame lean of the thrust axis toward East and North [rad] (from
    the target quaternion's tilt), ``yaw_rad`` psi of the target quaternion (None: body yaw rate
    ``yaw_rate_rad_s`` instead, or neither: hold). Exactly one of ``climb_rate_m_s`` (the thrust
    field as ArduCopter reads it by default: 0.5 = hold, 0 / 1 = full descent / climb speed) and
    ``thrust_fraction`` (GUID_OPTIONS bit 3: the thrust field as the collective, 0..1 of the
    maximum) is given. The lean is what the target attitude does to the thrust axis on the
    ground, so it keeps its meaning when the heading cannot follow (a stuck propeller).
    """

    lean_enu_rad: tuple[float, float]
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None
    climb_rate_m_s: float | None = None
    thrust_fraction: float | None = None


# --- geofence and rally points (issue 13) -----------------------------------------------------
@dataclass(frozen=True)
class FenceUploaded(Command):
    """A complete, validated fence upload (mission_type 1), already answered with MISSION_ACK
    ACCEPTED; ``items`` empty = the fence was cleared."""

    items: tuple[FenceItem, ...] = ()


@dataclass(frozen=True)
class RallyUploaded(Command):
    """A complete rally-point upload (mission_type 2), already answered; empty = cleared."""

    items: tuple[RallyItem, ...] = ()


class FenceEnableAction(IntEnum):
    """MAV_CMD_DO_FENCE_ENABLE param1."""

    DISABLE = 0
    ENABLE = 1
    DISABLE_FLOOR = 2  # ArduPilot: stop checking the minimum altitude only


@dataclass(frozen=True)
class FenceEnable(Command):
    """MAV_CMD_DO_FENCE_ENABLE (the runtime keeps FENCE_ENABLE in step)."""

    needs_completion: ClassVar[bool] = True
    action: FenceEnableAction
