"""The cvpp MAVLink dialect: the generated codec (common.xml + CVPP_STATUS) and the enums we use.

``mavlink`` is the module mavgen generated from ``mavlink/cvpp.xml`` (committed as
``_mavlink_cvpp.py``; regenerate with ``scripts/gen_dialect.py``, never at import time). The
enums below give names to the integers only the link layer speaks (command and mission results,
CVPP_STATUS flags); the autopilot's own words (modes, landed states, severities) are in
``cvpp_sitl.autopilot.vocabulary``.

:func:`parse_datagram` decodes one datagram with a fresh parser, so that a malformed datagram
costs only itself; :class:`Packer` frames outgoing messages with one sequence counter.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag

from . import _mavlink_cvpp as mavlink

__all__ = [
    "mavlink",
    "CVPP_STATUS_ID",
    "CvppStatusFlags",
    "MavResult",
    "MissionResult",
    "parse_datagram",
    "split_frames",
    "decode_frame",
    "first_frame_ok",
    "StreamFramer",
    "Packer",
]

CVPP_STATUS_ID = mavlink.MAVLINK_MSG_ID_CVPP_STATUS  # 52900, see mavlink/cvpp.xml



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




def parse_datagram(data: bytes) -> tuple[list[mavlink.MAVLink_message], int]:
    """Decode every MAVLink frame in one datagram.

    Returns ``(messages, errors)``: the messages that decoded (CRC checked, unknown ids dropped)
    and the number of bad frames or junk runs. Never raises for any input bytes. Frames are
    found with :func:`split_frames` (magic byte, length, CRC, all at C speed), and only frames
    whose CRC holds go to pymavlink's decoder, so junk costs about a microsecond per datagram
    rather than pymavlink's byte-by-byte parser; a frame split across datagrams is not
    reassembled (UDP never splits one, and the TCP transport delivers whole frames).
    """
    frames, errors = split_frames(data)
    messages: list[mavlink.MAVLink_message] = []
    for frame in frames:
        msg = decode_frame(frame)
        if msg is None:
            errors += 1
        elif not isinstance(msg, mavlink.MAVLink_unknown):
            messages.append(msg)
    return messages, errors


_DECODER = mavlink.MAVLink(None)  # decode() keeps no state between frames (no signing key)


def decode_frame(frame: bytes) -> mavlink.MAVLink_message | None:
    """One whole frame (as :func:`split_frames` gives it) -> message, or None if it is bad."""
    try:
        return _DECODER.decode(bytearray(frame))
    except Exception:  # noqa: BLE001 - pymavlink raises assorted errors on hostile bytes
        return None


def split_frames(data: bytes) -> tuple[list[bytes], int]:
    """The whole MAVLink 1/2 frames in ``data`` and the number of bad regions between them.

    A frame is found by its magic byte and length; its CRC (with the dialect's CRC_EXTRA) is
    checked, so junk that happens to start with a magic byte costs one byte of resync. Each
    maximal run of bytes that is no good frame (junk, a bad CRC, a truncated frame) counts as
    one error. Frames of ids this dialect does not know cannot be checked and are returned as
    they are (the decoder drops them).
    """
    frames: list[bytes] = []
    errors, i, n = 0, 0, len(data)
    bad = False  # inside a bad region (already counted)

    def mark() -> None:
        nonlocal errors, bad
        if not bad:
            errors += 1
            bad = True

    while i < n:
        j = _next_magic(data, i)
        if j < 0:
            mark()  # trailing junk
            break
        if j > i:
            mark()  # junk before the next magic byte
        if n - j < 3:
            mark()  # truncated header
            break
        length = _frame_length(data, j)
        frame = bytes(data[j : j + length]) if n - j >= length else None
        if frame is not None and _crc_ok(frame):
            frames.append(frame)
            bad = False
            i = j + length
        else:  # a truncated frame, a bad CRC, or junk that starts with a magic byte
            mark()
            i = j + 1
    return frames, errors


def first_frame_ok(data: bytes) -> bool:
    """True if ``data`` starts with a whole MAVLink frame of a known id whose CRC holds: what
    every MAVLink sender's datagram looks like (the transport's cheap check on strangers)."""
    if len(data) < 3 or data[0] not in (_V1_MAGIC, _V2_MAGIC):
        return False
    length = _frame_length(data, 0)
    if len(data) < length:
        return False
    frame = bytes(data[:length])
    return _known_id(frame) and _crc_ok(frame)


_V1_MAGIC, _V2_MAGIC = 0xFE, 0xFD
_V1_OVERHEAD, _V2_OVERHEAD, _SIGNATURE_LEN = 8, 12, 13


def _next_magic(buf, start: int) -> int:
    """Index of the first MAVLink magic byte at or after ``start`` (-1 if none)."""
    a = buf.find(b"\xfd", start)
    b = buf.find(b"\xfe", start)
    if a < 0:
        return b
    if b < 0:
        return a
    return min(a, b)


class StreamFramer:
    """Cuts a byte stream (TCP) into whole MAVLink frames, one "datagram" each.

    Frames are found by magic byte and length; the CRC (with the dialect's CRC_EXTRA) is checked
    so that junk that happens to start with a magic byte costs one byte of resync instead of
    swallowing the frames behind it. Frames of message ids this dialect does not know cannot be
    checked and are passed on by length. ``max_buffer`` bounds the bytes kept while waiting.
    Junk is skipped with ``bytes.find`` (C speed), so a client sending junk at full rate costs
    microseconds per kilobyte.
    """

    def __init__(self, max_buffer: int = 1 << 16) -> None:
        self._buf = bytearray()
        self._max = max_buffer
        self.junk_bytes = 0

    def feed(self, data: bytes) -> list[bytes]:
        self._buf.extend(data)
        frames: list[bytes] = []
        buf = self._buf
        i = 0
        while True:
            j = _next_magic(buf, i)
            if j < 0:  # no magic byte left: all junk
                self.junk_bytes += len(buf) - i
                i = len(buf)
                break
            self.junk_bytes += j - i
            i = j
            if len(buf) - i < 3:
                break
            length = _frame_length(buf, i)
            if len(buf) - i < length:
                # incomplete: wait, unless a checked whole frame starts further on (then the
                # bytes from here to it were junk that merely began with a magic byte)
                j = _next_checked_frame(buf, i + 1)
                if j is None:
                    break
                self.junk_bytes += j - i
                i = j
                continue
            frame = bytes(buf[i : i + length])
            if _crc_ok(frame):
                frames.append(frame)
                i += length
            else:
                i += 1
                self.junk_bytes += 1
        del buf[:i]
        if len(buf) > self._max:  # a stalled partial frame: drop it
            self.junk_bytes += len(buf)
            buf.clear()
        return frames

    @property
    def buffered(self) -> int:
        """Bytes waiting for the rest of a frame."""
        return len(self._buf)


def _frame_length(buf, i: int) -> int:
    """Total length of the frame whose magic byte is at ``buf[i]`` (needs 3 bytes)."""
    if buf[i] == _V2_MAGIC:
        length = buf[i + 1] + _V2_OVERHEAD
        if buf[i + 2] & mavlink.MAVLINK_IFLAG_SIGNED:
            length += _SIGNATURE_LEN
        return length
    return buf[i + 1] + _V1_OVERHEAD


def _next_checked_frame(buf: bytearray, start: int) -> int | None:
    """Index of the first complete frame of a known id with a good CRC at or after ``start``."""
    j = _next_magic(buf, start)
    while 0 <= j and j < len(buf) - 2:
        length = _frame_length(buf, j)
        if len(buf) - j >= length:
            frame = bytes(buf[j : j + length])
            if _known_id(frame) and _crc_ok(frame):
                return j
        j = _next_magic(buf, j + 1)
    return None


def _msg_id(frame: bytes) -> int:
    if frame[0] == _V2_MAGIC:
        return frame[7] | (frame[8] << 8) | (frame[9] << 16)
    return frame[5]


def _known_id(frame: bytes) -> bool:
    return _msg_id(frame) in mavlink.mavlink_map


def _crc_ok(frame: bytes) -> bool:
    """True if the frame's CRC matches (or its message id is unknown here)."""
    if frame[0] == _V2_MAGIC and len(frame) < _V2_OVERHEAD:
        return False
    payload_end = (10 if frame[0] == _V2_MAGIC else 6) + frame[1]
    cls = mavlink.mavlink_map.get(_msg_id(frame))
    if cls is None:
        return True
    crc = mavlink.x25crc(frame[1:payload_end])
    crc.accumulate(bytes([cls.crc_extra]))
    return crc.crc == (frame[payload_end] | (frame[payload_end + 1] << 8))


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
