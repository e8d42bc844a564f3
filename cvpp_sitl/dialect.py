"""The cvpp MAVLink dialect: the generated codec (common.xml + CVPP_STATUS) and the enums we use.

``mavlink`` is the module mavgen generated from ``mavlink/cvpp.xml`` (committed as
``_mavlink_cvpp.py``; regenerate with ``scripts/gen_dialect.py``, never at import time). The
enums below give names to the integers the link layer speaks, so that no magic number appears in
the code: ArduCopter's custom-mode numbers, command results, mission results, landed states.

:func:`parse_datagram` decodes one datagram with a fresh parser, so that a malformed datagram
costs only itself; :class:`Packer` frames outgoing messages with one sequence counter.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag

from . import _mavlink_cvpp as mavlink

__all__ = [
    "mavlink",
    "CVPP_STATUS_ID",
    "CopterMode",
    "CvppStatusFlags",
    "MavResult",
    "MissionResult",
    "LandedState",
    "Severity",
    "parse_datagram",
    "Packer",
]

CVPP_STATUS_ID = mavlink.MAVLINK_MSG_ID_CVPP_STATUS  # 52900, see mavlink/cvpp.xml


class CopterMode(IntEnum):
    """ArduCopter flight-mode numbers (HEARTBEAT.custom_mode) this vehicle implements."""

    STABILIZE = 0
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9
    BRAKE = 17


class CvppStatusFlags(IntFlag):
    """CVPP_STATUS.flags (mirrors the CVPP_STATUS_FLAGS enum of cvpp.xml; a test checks it)."""

    FAULT_PRESENT = 1
    FAULT_LAW_ACTIVE = 2
    ZERO_SPIN_ACHIEVABLE = 4
    OMEGA0_AUTO = 8
    PITCH_SATURATED = 16


class MavResult(IntEnum):
    """MAV_RESULT: the result field of COMMAND_ACK."""

    ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
    TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    DENIED = mavlink.MAV_RESULT_DENIED
    UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
    FAILED = mavlink.MAV_RESULT_FAILED
    IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS
    COMMAND_LONG_ONLY = mavlink.MAV_RESULT_COMMAND_LONG_ONLY
    COMMAND_INT_ONLY = mavlink.MAV_RESULT_COMMAND_INT_ONLY


class MissionResult(IntEnum):
    """MAV_MISSION_RESULT: the type field of MISSION_ACK."""

    ACCEPTED = mavlink.MAV_MISSION_ACCEPTED
    ERROR = mavlink.MAV_MISSION_ERROR
    UNSUPPORTED_FRAME = mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    UNSUPPORTED = mavlink.MAV_MISSION_UNSUPPORTED
    NO_SPACE = mavlink.MAV_MISSION_NO_SPACE
    INVALID = mavlink.MAV_MISSION_INVALID
    INVALID_PARAM1 = mavlink.MAV_MISSION_INVALID_PARAM1
    INVALID_PARAM2 = mavlink.MAV_MISSION_INVALID_PARAM2
    INVALID_PARAM3 = mavlink.MAV_MISSION_INVALID_PARAM3
    INVALID_PARAM4 = mavlink.MAV_MISSION_INVALID_PARAM4
    INVALID_PARAM5_X = mavlink.MAV_MISSION_INVALID_PARAM5_X
    INVALID_PARAM6_Y = mavlink.MAV_MISSION_INVALID_PARAM6_Y
    INVALID_PARAM7 = mavlink.MAV_MISSION_INVALID_PARAM7
    INVALID_SEQUENCE = mavlink.MAV_MISSION_INVALID_SEQUENCE
    DENIED = mavlink.MAV_MISSION_DENIED
    OPERATION_CANCELLED = mavlink.MAV_MISSION_OPERATION_CANCELLED


class LandedState(IntEnum):
    """MAV_LANDED_STATE: EXTENDED_SYS_STATE.landed_state."""

    UNDEFINED = mavlink.MAV_LANDED_STATE_UNDEFINED
    ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
    IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR
    TAKEOFF = mavlink.MAV_LANDED_STATE_TAKEOFF
    LANDING = mavlink.MAV_LANDED_STATE_LANDING


class Severity(IntEnum):
    """MAV_SEVERITY of STATUSTEXT."""

    EMERGENCY = mavlink.MAV_SEVERITY_EMERGENCY
    ALERT = mavlink.MAV_SEVERITY_ALERT
    CRITICAL = mavlink.MAV_SEVERITY_CRITICAL
    ERROR = mavlink.MAV_SEVERITY_ERROR
    WARNING = mavlink.MAV_SEVERITY_WARNING
    NOTICE = mavlink.MAV_SEVERITY_NOTICE
    INFO = mavlink.MAV_SEVERITY_INFO
    DEBUG = mavlink.MAV_SEVERITY_DEBUG


def parse_datagram(data: bytes) -> tuple[list[mavlink.MAVLink_message], int]:
    """Decode every MAVLink frame in one datagram with a fresh parser.

    Returns ``(messages, errors)``: the messages that decoded (CRC checked, unknown ids dropped)
    and the number of bad frames or junk runs. Never raises for any input bytes. pymavlink's
    parser keeps state across calls, so a parser per datagram keeps one bad datagram from
    corrupting the next; a frame split across datagrams is not reassembled (UDP never splits
    one, and the TCP transport delivers whole frames).
    """
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    messages: list[mavlink.MAVLink_message] = []
    errors = 0
    try:
        got = parser.parse_buffer(data)
    except Exception:  # noqa: BLE001 - pymavlink raises assorted errors on hostile bytes
        return messages, 1
    for msg in got or ():
        if isinstance(msg, mavlink.MAVLink_bad_data):
            errors += 1
        elif isinstance(msg, mavlink.MAVLink_unknown):
            continue
        else:
            messages.append(msg)
    if parser.buf_len() > 0:
        errors += 1  # a truncated frame at the end
    return messages, errors


class Packer:
    """Frames outgoing messages as MAVLink 2 with one source address and sequence counter."""

    def __init__(self, sysid: int, compid: int) -> None:
        self._mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)

    @property
    def sysid(self) -> int:
        return self._mav.srcSystem

    @sysid.setter
    def sysid(self, value: int) -> None:
        self._mav.srcSystem = value

    @property
    def compid(self) -> int:
        return self._mav.srcComponent

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        """The frame of ``msg`` with the next sequence number (wraps at 256)."""
        data = bytes(msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256
        return data
