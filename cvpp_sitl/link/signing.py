"""MAVLink 2 message signing (authentication) as the specification defines it.

A signed MAVLink 2 frame has incompat flag 0x01 and 13 more bytes: the link id (1 byte), a
timestamp (6 bytes, little endian, units of 10 us since 2015-01-01 00:00 UTC) and the signature,
the first 6 bytes of ``SHA-256(secret_key + frame_up_to_and_including_the_timestamp)``.

:class:`Signing` holds the key and both directions of the state:

- **Incoming** (:meth:`Signing.check`, per frame, before the vehicle sees it): with signing off
  every frame passes. With signing on, a frame passes only if it is signed with the key and its
  timestamp is newer than the last one of its stream, a stream being (link id in the signature,
  system id, component id) as the specification says; a stream never seen before passes if its
  timestamp is no more than one minute (6,000,000 units) behind the vehicle's own. The signature
  is checked *before* any timestamp is recorded, so a forged frame with a future timestamp
  changes nothing and the next valid frames pass (pymavlink 2.4 records the timestamp of a frame
  before it checks its signature: one forged frame then blocks the stream). Unsigned frames
  (MAVLink 1 included) are refused, except the specification's example exception RADIO_STATUS
  (and ArduPilot's RADIO), which telemetry radios inject unsigned.
- **Outgoing** (:meth:`Signing.sign`): every frame the vehicle sends is signed with link id
  :data:`LINK_ID` (the vehicle's frames are one stream, whatever socket carries them) and a
  timestamp one above the previous one, never behind the wall clock the runtime reports with
  :meth:`Signing.observe_wall_clock` (the link layer reads no clock of its own). A correctly
  signed incoming frame with a newer timestamp moves the vehicle's timestamp up to it.

Keys (:func:`parse_key`): 64 hex digits are the 32-byte key itself; anything else is a
passphrase whose SHA-256 is the key, as MAVProxy's ``signing setup PASSPHRASE`` computes it. The
key never appears in a parameter or a log: :func:`log_safe` strips signatures from logged frames
and blanks the key of a logged SETUP_SIGNING (the specification's advice).
"""

from __future__ import annotations

import hashlib
import hmac
import re
import struct
from dataclasses import dataclass
from enum import Enum

from . import dialect
from .dialect import mavlink as mav

__all__ = [
    "EPOCH_2015_UNIX_S",
    "LINK_ID",
    "Signing",
    "SigningStats",
    "Verdict",
    "parse_key",
    "passphrase_key",
    "sign_frame",
    "strip_signature",
    "log_safe",
    "timestamp_of_unix",
]

EPOCH_2015_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC, the signing timestamps' origin
LINK_ID = 0  # the link id of the vehicle's own signed frames
NEW_STREAM_WINDOW = 6_000_000  # a new stream may be this far (1 minute) behind our timestamp
_SIG_BLOCK = 13  # link id (1) + timestamp (6) + signature (6)
_TS_MAX = (1 << 48) - 1
_MAX_STREAMS = 4096
#: Messages accepted unsigned while signing is on: what telemetry radios inject.
UNSIGNED_ALLOWED = frozenset({mav.MAVLINK_MSG_ID_RADIO_STATUS, 166})  # 166: ArduPilot's RADIO


def passphrase_key(passphrase: str) -> bytes:
    """The 32-byte key of a passphrase: its SHA-256, as MAVProxy's ``signing setup`` does."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def parse_key(text: str) -> bytes:
    """``--signing-key``: 64 hex digits (the key), or a passphrase (hashed). ValueError if
    empty."""
    if not isinstance(text, str) or not text:
        raise ValueError("--signing-key needs 64 hex digits or a passphrase")
    if re.fullmatch(r"[0-9a-fA-F]{64}", text):
        return bytes.fromhex(text)
    return passphrase_key(text)


def timestamp_of_unix(unix_s: float) -> int:
    """A signing timestamp (10 us units since 2015) of a Unix time [s]."""
    return max(0, min(_TS_MAX, int((unix_s - EPOCH_2015_UNIX_S) * 100_000)))


def _signature(key: bytes, signed_part: bytes) -> bytes:
    return hashlib.sha256(key + signed_part).digest()[:6]


def _crc(frame: bytes, end: int, msg_id: int) -> bytes:
    cls = mav.mavlink_map[msg_id]
    crc = mav.x25crc(frame[1:end])
    crc.accumulate(bytes([cls.crc_extra]))
    return struct.pack("<H", crc.crc)


def sign_frame(frame: bytes, key: bytes, link_id: int, timestamp: int) -> bytes:
    """``frame`` (an unsigned MAVLink 2 frame of a known id) signed: incompat flag set, CRC
    recomputed (it covers the flags), signature block appended. Other frames come back as
    they are."""
    if len(frame) < 12 or frame[0] != 0xFD or frame[2] & mav.MAVLINK_IFLAG_SIGNED:
        return frame
    msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
    if msg_id not in mav.mavlink_map:
        return frame
    end = 10 + frame[1]
    head = bytearray(frame[:end])
    head[2] |= mav.MAVLINK_IFLAG_SIGNED
    body = bytes(head) + _crc(bytes(head), end, msg_id) + struct.pack(
        "<BQ", link_id, timestamp)[:7]
    return body + _signature(key, body)


def strip_signature(frame: bytes) -> bytes:
    """A signed MAVLink 2 frame without its signature (flag cleared, CRC recomputed); any
    other frame as it is."""
    if len(frame) < 12 + _SIG_BLOCK or frame[0] != 0xFD or not frame[2] & mav.MAVLINK_IFLAG_SIGNED:
        return frame
    msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
    if msg_id not in mav.mavlink_map:
        return frame
    end = 10 + frame[1]
    head = bytearray(frame[:end])
    head[2] &= ~mav.MAVLINK_IFLAG_SIGNED & 0xFF
    return bytes(head) + _crc(bytes(head), end, msg_id)


def log_safe(frame: bytes) -> bytes:
    """What a log may keep of a frame: no signature, and a SETUP_SIGNING's key as 32 x 0xFF."""
    frame = strip_signature(frame)
    msg_id = (frame[7] | frame[8] << 8 | frame[9] << 16 if len(frame) >= 10 and frame[0] == 0xFD
              else frame[5] if len(frame) >= 6 else -1)
    if msg_id != mav.MAVLINK_MSG_ID_SETUP_SIGNING:
        return frame
    msgs, _ = dialect.parse_datagram(frame)
    if len(msgs) == 1 and msgs[0].get_type() == "SETUP_SIGNING":
        m = msgs[0]
        blank = mav.MAVLink_setup_signing_message(m.target_system, m.target_component,
                                                  [0xFF] * 32, m.initial_timestamp)
        packer = mav.MAVLink(None, srcSystem=m.get_srcSystem(), srcComponent=m.get_srcComponent())
        packer.seq = m.get_seq()
        return bytes(blank.pack(packer))
    return frame


class Verdict(Enum):
    """What :meth:`Signing.check` decided about one frame."""

    ACCEPTED = "accepted"  # signed correctly, or signing is off
    UNSIGNED_ALLOWED = "unsigned, allowed"  # RADIO_STATUS while signing is on
    UNSIGNED = "unsigned"  # refused: signing is on
    BAD_SIGNATURE = "bad signature"  # refused
    REPLAYED = "old timestamp"  # refused: not newer than its stream's last
    TOO_OLD = "timestamp too old"  # refused: a new stream more than a minute behind


@dataclass
class SigningStats:
    accepted_signed: int = 0
    accepted_unsigned: int = 0  # while signing is off, or an allowed exception
    refused_unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0
    too_old: int = 0


class Signing:
    """The vehicle's signing state. ``key`` None: signing off (frames pass, none is signed)."""

    def __init__(self, key: bytes | None = None, timestamp: int = 0) -> None:
        self.key: bytes | None = None
        self.timestamp = 0
        self.stats = SigningStats()
        self._streams: dict[tuple[int, int, int], int] = {}  # (link id, sysid, compid) -> ts
        self.set_key(key, timestamp)

    @property
    def enabled(self) -> bool:
        return self.key is not None

    def set_key(self, key: bytes | None, timestamp: int = 0) -> None:
        """Start signing with ``key`` (32 bytes), stop with None; the timestamp never goes
        back. Streams are forgotten (their timestamps belong to the old key)."""
        if key is not None and (not isinstance(key, bytes | bytearray) or len(key) != 32):
            raise ValueError("a signing key is 32 bytes")
        self.key = None if key is None else bytes(key)
        self.timestamp = max(self.timestamp, int(timestamp))
        self._streams.clear()

    def observe_wall_clock(self, unix_s: float) -> None:
        """The runtime's wall clock: the vehicle's timestamp never falls behind it."""
        self.timestamp = max(self.timestamp, timestamp_of_unix(unix_s))

    def check(self, msg) -> Verdict:
        """Decide on one decoded message (``msg.get_msgbuf()`` is its whole frame)."""
        st = self.stats
        frame = bytes(msg.get_msgbuf())
        signed = len(frame) >= 12 + _SIG_BLOCK and frame[0] == 0xFD and bool(
            frame[2] & mav.MAVLINK_IFLAG_SIGNED)
        if self.key is None:
            st.accepted_unsigned += 1
            return Verdict.ACCEPTED
        if not signed:
            if msg.get_msgId() in UNSIGNED_ALLOWED:
                st.accepted_unsigned += 1
                return Verdict.UNSIGNED_ALLOWED
            st.refused_unsigned += 1
            return Verdict.UNSIGNED
        signed_part, sig = frame[:-6], frame[-6:]
        if not hmac.compare_digest(_signature(self.key, signed_part), sig):
            st.bad_signature += 1  # nothing recorded: a forgery changes no timestamp
            return Verdict.BAD_SIGNATURE
        link_id = frame[-_SIG_BLOCK]
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, frame[5], frame[6])
        last = self._streams.get(stream)
        if last is not None and ts <= last:
            st.replayed += 1
            return Verdict.REPLAYED
        if last is None and ts + NEW_STREAM_WINDOW < self.timestamp:
            st.too_old += 1
            return Verdict.TOO_OLD
        if last is None and len(self._streams) >= _MAX_STREAMS:
            oldest = min(self._streams, key=self._streams.get)
            del self._streams[oldest]
        self._streams[stream] = ts
        self.timestamp = max(self.timestamp, ts)
        st.accepted_signed += 1
        return Verdict.ACCEPTED

    def sign(self, frame: bytes) -> bytes:
        """``frame`` signed with the next timestamp (unchanged while signing is off)."""
        if self.key is None:
            return frame
        self.timestamp = min(_TS_MAX, self.timestamp + 1)
        return sign_frame(frame, self.key, LINK_ID, self.timestamp)
