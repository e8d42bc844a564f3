"""The words the autopilot speaks: flight modes, landed states, command results, text severities.

The autopilot owns these enums; the link layer maps them onto the wire (``link.dialect`` and
``link.telemetry``). Their values are chosen so that the mapping is the identity, and a test
(``tests/test_dialect.py``) checks each one against pymavlink's numbers:

- :class:`CopterMode`: ArduCopter's custom-mode numbers (HEARTBEAT.custom_mode, DO_SET_MODE);
  the vehicle identifies as ArduCopter, so these are its own mode numbers (all of them; the
  ones it flies are listed in :mod:`cvpp_sitl.autopilot.modes`).
- :class:`LandedState`: MAV_LANDED_STATE's numbering.
- :class:`Result`: the decision on a command; MAV_RESULT's numbering.
- :class:`Severity`: the syslog levels of RFC 5424, which MAV_SEVERITY uses as well.
- :class:`FdiState`: the onboard fault detector's state, CVPP_STATUS.fdi_state of our dialect
  (the CVPP_FDI_STATE enum of ``mavlink/cvpp.xml``).
- :class:`MavNumbers`: the MAV_CMD and MAV_FRAME numbers of the mission items the autopilot
  flies (the mission file formats store them), under common.xml's names. The autopilot used to
  import pymavlink's 10,000-line common dialect for them (issue 14: ~5 MB and ~30 ms of every
  start-up); :func:`mav_enum_name` reads it only to name a number this table does not hold.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = ["CopterMode", "LandedState", "Result", "Severity", "FdiState", "MavNumbers",
           "mav_enum_name"]


class CopterMode(IntEnum):
    """Every ArduCopter flight-mode number (ardupilotmega.xml's COPTER_MODE).

    Which of them this vehicle flies, and why it refuses the others, is the table of
    :mod:`cvpp_sitl.autopilot.modes` (and docs/modes.md).
    """

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    AVOID_ADSB = 19
    GUIDED_NOGPS = 20
    SMART_RTL = 21
    FLOWHOLD = 22
    FOLLOW = 23
    ZIGZAG = 24
    SYSTEMID = 25
    AUTOROTATE = 26
    AUTO_RTL = 27
    TURTLE = 28


class LandedState(IntEnum):
    """Where the vehicle is in its flight, as EXTENDED_SYS_STATE reports it."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Result(IntEnum):
    """The vehicle's decision on a command (the COMMAND_ACK result)."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class Severity(IntEnum):
    """How urgent a text to the ground station is (syslog levels, RFC 5424)."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


class FdiState(IntEnum):
    """What the onboard fault detector believes (control/fdi.py); OFF: fault knowledge is given
    (``oracle``, the paper's assumption), no detector runs."""

    HEALTHY = 0
    SUSPECTED = 1
    ISOLATED = 2
    OFF = 3


class MavNumbers:
    """MAVLink's numbers for what the autopilot's missions, fences and rally points hold, under
    common.xml's names (plain ints; tests/test_dialect.py checks each against pymavlink)."""

    MAV_AUTOPILOT_ARDUPILOTMEGA = 3
    MAV_TYPE_QUADROTOR = 2
    MAV_FRAME_GLOBAL = 0
    MAV_FRAME_MISSION = 2
    MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
    MAV_FRAME_GLOBAL_INT = 5
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6
    MAV_CMD_NAV_WAYPOINT = 16
    MAV_CMD_NAV_LOITER_UNLIM = 17
    MAV_CMD_NAV_LOITER_TIME = 19
    MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
    MAV_CMD_NAV_LAND = 21
    MAV_CMD_NAV_TAKEOFF = 22
    MAV_CMD_CONDITION_YAW = 115
    MAV_CMD_DO_CHANGE_SPEED = 178
    MAV_CMD_DO_SET_HOME = 179
    MAV_CMD_DO_SET_ROI_LOCATION = 195
    MAV_CMD_DO_SET_ROI_NONE = 197
    MAV_CMD_DO_SET_ROI = 201
    MAV_CMD_NAV_FENCE_RETURN_POINT = 5000
    MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION = 5001
    MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION = 5002
    MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION = 5003
    MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION = 5004
    MAV_CMD_NAV_RALLY_POINT = 5100


_NAMES = {(enum, value): name for name, value in vars(MavNumbers).items()
          for enum in ("MAV_CMD", "MAV_FRAME") if name.startswith(enum + "_")}


def mav_enum_name(enum: str, value: int) -> str:
    """common.xml's name of ``value`` in ``enum`` ("MAV_CMD", "MAV_FRAME"), "unknown" if none.
    A number outside :class:`MavNumbers` (an unsupported item, named in its error) is looked
    up in pymavlink's common dialect, imported then."""
    name = _NAMES.get((enum, value))
    if name is not None:
        return name
    from pymavlink.dialects.v20 import common

    entry = common.enums[enum].get(value)
    return entry.name if entry is not None else "unknown"
