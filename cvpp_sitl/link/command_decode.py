"""COMMAND_LONG / COMMAND_INT argument decoding: flight modes, failures, speeds, positions.

Pure functions from MAVLink command parameters to typed values, each raising :class:`Refused`
(with the MAV_RESULT and a sentence) for what cannot be honoured. The endpoint turns the values
into :mod:`~cvpp_sitl.autopilot.commands` objects.

Flight modes (DO_SET_MODE and SET_MODE):

- ArduPilot encoding (what MAVProxy, MAVSDK and QGroundControl send to an ArduPilot vehicle):
  param1 has MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (tested by mask: MAVSDK sends 129 once it has seen
  the vehicle armed, and the armed bit is never read as a request to arm), param2 is the
  ArduCopter mode number, param3 is 0.
- PX4 encoding: param3 (PX4 sub mode) non-zero, param2 the PX4 main mode; and for the SET_MODE
  message, a custom_mode above 0xFFFF (PX4 packs main << 16 | sub << 24). Mapped onto the nearest
  ArduCopter mode (:data:`PX4_MAIN_MODES`, :data:`PX4_AUTO_SUB_MODES`). A PX4 request with sub
  mode 0 cannot be told from ArduPilot's encoding and is read as ArduPilot's.

Failure injection (MAV_CMD_INJECT_FAILURE, 420): param1 unit, param2 type, param3 instance.
Only FAILURE_UNIT_SYSTEM_SERVO (a pitch servo) is supported, with these failure types (else
UNSUPPORTED), each a fault kind of :class:`~cvpp_sitl.model.params.FaultSpec`:

- FAILURE_TYPE_STUCK (2): the servo jams, frozen where it is ("jam"), or, with param4 an angle,
  it slews at its rate limit to that angle and stays there ("jam-at");
- FAILURE_TYPE_WRONG (4): runaway, the servo drives at its rate limit to param4 and stays there,
  or, with param4 0 or NaN, hard-over to the positive end stop ("runaway");
- FAILURE_TYPE_INTERMITTENT (7): it sticks and frees again on a seeded random schedule
  ("intermittent"; param4 ignored);
- FAILURE_TYPE_OK (0): cleared (the servo follows its commands again).

Instance 1..4 is the propeller (paper numbering); instance 0 means propeller 1 for a failure
(the paper's case) and every propeller for OK. param4, a reserved field, carries the angle [rad]
as an extension: 0 or NaN = none, otherwise it must lie within +-``pitch_limit_rad``. The
SYS_FAILURE_EN gate is the endpoint's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cvpp_sitl.autopilot.commands import SpeedType
from cvpp_sitl.autopilot.mission import MAX_YAW_DEG, MIN_SPEED_M_S
from cvpp_sitl.autopilot.vocabulary import CopterMode

from .dialect import MavResult
from .dialect import mavlink as mav

__all__ = [
    "Refused",
    "CommandArgs",
    "decode_do_set_mode",
    "decode_set_mode_message",
    "decode_fault",
    "PX4_MAIN_MODES",
    "PX4_AUTO_SUB_MODES",
    "MAX_TAKEOFF_ALT_M",
    "MAX_SPEED_M_S",
    "MIN_SPEED_M_S",
    "MAX_YAW_DEG",
]

MAX_TAKEOFF_ALT_M = 1000.0
MAX_SPEED_M_S = 50.0
FORCE_ARM_MAGIC = 2989  # MAV_CMD_COMPONENT_ARM_DISARM param2: arm despite pre-arm checks
FORCE_DISARM_MAGIC = 21196  # param2: disarm in flight

# PX4 main modes (px4_custom_mode.h) -> nearest ArduCopter mode; AUTO (4) looks at the sub mode.
PX4_AUTO = 4
PX4_MAIN_MODES: dict[int, CopterMode] = {
    1: CopterMode.STABILIZE,  # MANUAL
    2: CopterMode.ALT_HOLD,  # ALTCTL
    3: CopterMode.LOITER,  # POSCTL: sticks to velocity, as LOITER
    5: CopterMode.ACRO,  # ACRO
    6: CopterMode.GUIDED,  # OFFBOARD
    7: CopterMode.STABILIZE,  # STABILIZED
    8: CopterMode.STABILIZE,  # RATTITUDE (legacy)
}
PX4_AUTO_SUB_MODES: dict[int, CopterMode] = {
    1: CopterMode.LOITER,  # READY
    2: CopterMode.GUIDED,  # TAKEOFF (the climb itself comes with NAV_TAKEOFF)
    3: CopterMode.LOITER,  # LOITER
    4: CopterMode.AUTO,  # MISSION
    5: CopterMode.RTL,  # RTL
    6: CopterMode.LAND,  # LAND
    7: CopterMode.RTL,  # RTGS (reserved)
    9: CopterMode.LAND,  # PRECLAND
}


class Refused(Exception):
    """A command that cannot be executed: the COMMAND_ACK result and a reason sentence.

    ``quiet`` refusals are answered by the ACK alone, without a WARNING STATUSTEXT: benign
    ones a ground station expects at connect (a message the vehicle does not have, asked for by
    REQUEST_MESSAGE), which QGroundControl would otherwise show the pilot.
    """

    def __init__(self, result: MavResult, text: str, *, quiet: bool = False) -> None:
        super().__init__(text)
        self.result = result
        self.quiet = quiet


@dataclass(frozen=True)
class CommandArgs:
    """COMMAND_LONG and COMMAND_INT seen the same way.

    ``p`` are param1..param7 as floats; for COMMAND_INT, ``p[4]``/``p[5]`` are x/y as floats
    and ``x_int``/``y_int`` keep the integers (latitude/longitude * 1e7 in global frames).
    ``frame`` is None for COMMAND_LONG.
    """

    command: int
    p: tuple[float, float, float, float, float, float, float]
    frame: int | None = None
    x_int: int | None = None
    y_int: int | None = None
    confirmation: int = 0

    @classmethod
    def from_msg(cls, msg) -> CommandArgs:
        if msg.get_type() == "COMMAND_INT":
            return cls(
                command=msg.command,
                p=(
                    msg.param1,
                    msg.param2,
                    msg.param3,
                    msg.param4,
                    float(msg.x),
                    float(msg.y),
                    msg.z,
                ),
                frame=msg.frame,
                x_int=msg.x,
                y_int=msg.y,
            )
        return cls(
            command=msg.command,
            p=(msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7),
            confirmation=msg.confirmation,
        )

    @property
    def is_int(self) -> bool:
        return self.frame is not None


def finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise Refused(MavResult.DENIED, f"{name} must be finite, got {value!r}")
    return value


def integer(name: str, value: float, lo: int, hi: int) -> int:
    """An integral float within [lo, hi] as int; Refused(DENIED) otherwise."""
    finite(name, value)
    if value != int(value) or not lo <= value <= hi:
        raise Refused(MavResult.DENIED, f"{name} must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def _ardupilot_mode(number: int) -> CopterMode:
    """An ArduCopter mode number; which of them the vehicle flies is the commander's decision
    (autopilot/modes.py), which says why it refuses the others."""
    try:
        return CopterMode(number)
    except ValueError:
        raise Refused(MavResult.DENIED, f"mode {number} is not an ArduCopter mode (0..28 without "
                                        "8, 10 and 12)") from None


def _px4_mode(main: int, sub: int) -> CopterMode:
    mode = PX4_AUTO_SUB_MODES.get(sub) if main == PX4_AUTO else PX4_MAIN_MODES.get(main)
    if mode is None:
        raise Refused(MavResult.DENIED, f"PX4 mode {main}/{sub} has no equivalent here")
    return mode


def decode_do_set_mode(p1: float, p2: float, p3: float) -> CopterMode:
    """MAV_CMD_DO_SET_MODE param1..3 -> the requested mode (ArduPilot or PX4 encoding)."""
    base = integer("base mode param1", p1, 0, 255)
    if not base & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        raise Refused(
            MavResult.DENIED, "DO_SET_MODE needs MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in param1"
        )
    main = integer("custom mode param2", p2, 0, 2**31 - 1)
    sub = 0 if math.isnan(p3) else integer("sub mode param3", p3, 0, 255)
    if sub:
        return _px4_mode(main, sub)
    return _ardupilot_mode(main)


def decode_set_mode_message(base_mode: int, custom_mode: int) -> CopterMode:
    """SET_MODE message -> the requested mode (ArduPilot number, or PX4 packed above 0xFFFF)."""
    if not base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        raise Refused(MavResult.DENIED, "SET_MODE needs MAV_MODE_FLAG_CUSTOM_MODE_ENABLED")
    if custom_mode > 0xFFFF:
        return _px4_mode((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)
    return _ardupilot_mode(custom_mode)


@dataclass(frozen=True)
class FaultRequest:
    """Decoded MAV_CMD_INJECT_FAILURE: ``stuck`` True = inject (``kind``), False = clear."""

    stuck: bool
    prop: int | None
    angle_rad: float | None
    kind: str | None = None


#: MAVLink FAILURE_TYPE -> fault kind (see the module docstring).
_FAILURE_KINDS = {mav.FAILURE_TYPE_STUCK: "jam", mav.FAILURE_TYPE_WRONG: "runaway",
                  mav.FAILURE_TYPE_INTERMITTENT: "intermittent"}


def decode_fault(p: tuple[float, ...], pitch_limit_rad: float) -> FaultRequest:
    """MAV_CMD_INJECT_FAILURE params -> what to do; Refused (UNSUPPORTED / DENIED)."""
    unit = integer("failure unit param1", p[0], 0, 255)
    ftype = integer("failure type param2", p[1], 0, 255)
    if unit != mav.FAILURE_UNIT_SYSTEM_SERVO:
        raise Refused(
            MavResult.UNSUPPORTED, f"failure unit {unit} is not supported (only SYSTEM_SERVO 102)"
        )
    if ftype not in _FAILURE_KINDS and ftype != mav.FAILURE_TYPE_OK:
        raise Refused(
            MavResult.UNSUPPORTED, f"failure type {ftype} is not supported (OK 0, STUCK 2, "
            "WRONG 4 = runaway, INTERMITTENT 7)"
        )
    instance = integer("failure instance param3", p[2], 0, 4)
    if ftype == mav.FAILURE_TYPE_OK:
        return FaultRequest(stuck=False, prop=instance or None, angle_rad=None)
    angle = p[3]
    if math.isnan(angle) or angle == 0.0 or ftype == mav.FAILURE_TYPE_INTERMITTENT:
        angle_rad = None
    else:
        finite("stuck angle param4", angle)
        if not -pitch_limit_rad <= angle <= pitch_limit_rad:
            raise Refused(
                MavResult.DENIED, f"stuck angle {angle:g} rad is outside +-{pitch_limit_rad:g} rad"
            )
        angle_rad = float(angle)
    kind = _FAILURE_KINDS[ftype]
    if kind == "jam" and angle_rad is not None:
        kind = "jam-at"
    return FaultRequest(stuck=True, prop=instance or 1, angle_rad=angle_rad, kind=kind)


def decode_speed(p1: float, p2: float) -> tuple[SpeedType, float | None] | None:
    """DO_CHANGE_SPEED -> (type, speed or None = default); None = "no change" (param2 -1)."""
    stype = (
        SpeedType.GROUNDSPEED
        if math.isnan(p1)
        else SpeedType(integer("speed type param1", p1, 0, 3))
    )
    if math.isnan(p2) or p2 == -1.0:
        return None
    if p2 == -2.0:
        return stype, None
    finite("speed param2", p2)
    if not MIN_SPEED_M_S <= p2 <= MAX_SPEED_M_S:
        raise Refused(
            MavResult.DENIED,
            f"speed must be in [{MIN_SPEED_M_S:g}, {MAX_SPEED_M_S:g}] m/s (or -1, -2), got {p2:g}",
        )
    return stype, float(p2)
