"""MAVLink FTP, read-only, over a small in-memory file system (FILE_TRANSFER_PROTOCOL, id 110).

What the vehicle serves (:class:`FtpService`, files given as ``path -> bytes``): the component
metadata a ground station downloads at connect (``@CVPP/general.json`` and
``@CVPP/parameter.json``, :mod:`.param_metadata`), so QGroundControl and MAVSDK know the units,
ranges and descriptions of every parameter. There is no ``@PARAM/param.pck``: a request for it
gets a NAK FileNotFound at once, and QGroundControl and MAVProxy fall back to
PARAM_REQUEST_LIST, as they do with an ArduPilot built without it.

The protocol (MAVLink's FTP specification): every request's payload carries a sequence number,
a session, an opcode, a size, an offset and up to 239 data bytes; every reply has the request's
sequence number plus one, ``req_opcode`` the request's opcode and opcode ACK or NAK (data[0]
the error code). Supported:

- OpenFileRO (path in data): ACK with the file length (4 bytes) and a session; FileNotFound;
  NoSessionsAvailable beyond ``max_sessions`` open files;
- ReadFile: up to ``size`` bytes from ``offset``; EOF at or past the end;
- BurstReadFile: consecutive ACKs of 239 bytes (sequence numbers counting on), the last one of
  the burst flagged burst_complete, at most ``burst_packets`` per request, then the client asks
  again from where it got to; EOF past the end;
- ListDirectory: ``F<name>\\t<size>`` / ``D<name>`` entries from entry ``offset`` on; EOF after
  the last;
- CalcFileCRC32: the file's CRC-32 (the IEEE polynomial, as zlib);
- TerminateSession, ResetSessions: ACK.

Writing (CreateFile, WriteFile, RemoveFile, ...) gets a NAK FileProtected; an unknown opcode
UnknownCommand. Paths may come with or without a leading ``/`` (QGroundControl keeps one after
``mftp://``). Pure: bytes in, messages out.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from .dialect import mavlink as mav

__all__ = ["FtpService", "FtpOp", "FtpError", "DATA_MAX"]

DATA_MAX = 239  # payload data bytes
_HEADER = struct.Struct("<HBBBBBxI")  # seq, session, opcode, size, req_opcode, burst, -, offset
_PAYLOAD_LEN = 251

SendFn = Callable[[int, mav.MAVLink_message], None]


class FtpOp:
    """MAVLink FTP opcodes."""

    NONE, TERMINATE, RESET, LIST, OPEN_RO, READ, CREATE, WRITE, REMOVE = range(9)
    MKDIR, RMDIR, OPEN_WO, TRUNCATE, RENAME, CRC32, BURST_READ = range(9, 16)
    ACK, NAK = 128, 129


class FtpError:
    """MAVLink FTP error codes (data[0] of a NAK)."""

    NONE, FAIL, FAIL_ERRNO, INVALID_DATA_SIZE, INVALID_SESSION, NO_SESSIONS = range(6)
    EOF, UNKNOWN_COMMAND, FILE_EXISTS, FILE_PROTECTED, FILE_NOT_FOUND = range(6, 11)


_WRITES = frozenset({FtpOp.CREATE, FtpOp.WRITE, FtpOp.REMOVE, FtpOp.MKDIR, FtpOp.RMDIR,
                     FtpOp.OPEN_WO, FtpOp.TRUNCATE, FtpOp.RENAME})


@dataclass(frozen=True)
class _Request:
    seq: int
    session: int
    opcode: int
    size: int
    offset: int
    data: bytes

    @classmethod
    def decode(cls, payload) -> _Request:
        raw = bytes(payload).ljust(_PAYLOAD_LEN, b"\x00")
        seq, session, opcode, size, _req, _burst, offset = _HEADER.unpack_from(raw)
        size = min(size, DATA_MAX)
        return cls(seq, session, opcode, size, offset, raw[12:12 + size])

    @property
    def path(self) -> str:
        return _normalise(self.data.split(b"\x00", 1)[0].decode("utf-8", "replace"))


def _normalise(path: str) -> str:
    return path.strip().lstrip("/")


class FtpService:
    """A read-only MAVLink FTP server; see the module docstring."""

    def __init__(self, send: SendFn, files: Mapping[str, bytes] | None = None,
                 max_sessions: int = 4, burst_packets: int = 32) -> None:
        self._send = send
        self.files: dict[str, bytes] = {}
        for path, data in (files or {}).items():
            self.add_file(path, data)
        self.max_sessions = max_sessions
        self.burst_packets = burst_packets
        self._sessions: dict[int, str] = {}  # session id -> path
        self.requests = 0

    def add_file(self, path: str, data: bytes) -> None:
        self.files[_normalise(path)] = bytes(data)

    # --- replies -----------------------------------------------------------------------------
    def _reply(self, link_id: int, msg, req: _Request, opcode: int, data: bytes = b"",
               offset: int | None = None, seq: int | None = None, session: int | None = None,
               burst_complete: bool = False) -> None:
        header = _HEADER.pack(((req.seq + 1) if seq is None else seq) & 0xFFFF,
                              req.session if session is None else session, opcode, len(data),
                              req.opcode, int(burst_complete),
                              req.offset if offset is None else offset)
        payload = (header + data).ljust(_PAYLOAD_LEN, b"\x00")
        self._send(link_id, mav.MAVLink_file_transfer_protocol_message(
            target_network=0, target_system=msg.get_srcSystem(),
            target_component=msg.get_srcComponent(), payload=list(payload)))

    def _nak(self, link_id, msg, req, error: int) -> None:
        self._reply(link_id, msg, req, FtpOp.NAK, bytes([error]))

    # --- requests ----------------------------------------------------------------------------
    def handle(self, msg, link_id: int) -> None:
        """One FILE_TRANSFER_PROTOCOL message addressed to us."""
        req = _Request.decode(msg.payload)
        self.requests += 1
        op = req.opcode
        if op in (FtpOp.ACK, FtpOp.NAK):
            return  # a reply, not for a server
        if op == FtpOp.TERMINATE:
            self._sessions.pop(req.session, None)
            self._reply(link_id, msg, req, FtpOp.ACK)
        elif op == FtpOp.RESET:
            self._sessions.clear()
            self._reply(link_id, msg, req, FtpOp.ACK)
        elif op == FtpOp.OPEN_RO:
            self._open(link_id, msg, req)
        elif op in (FtpOp.READ, FtpOp.BURST_READ):
            self._read(link_id, msg, req, burst=op == FtpOp.BURST_READ)
        elif op == FtpOp.LIST:
            self._list(link_id, msg, req)
        elif op == FtpOp.CRC32:
            data = self.files.get(req.path)
            if data is None:
                self._nak(link_id, msg, req, FtpError.FILE_NOT_FOUND)
            else:
                self._reply(link_id, msg, req, FtpOp.ACK, struct.pack("<I", zlib.crc32(data)))
        elif op in _WRITES:
            self._nak(link_id, msg, req, FtpError.FILE_PROTECTED)
        else:
            self._nak(link_id, msg, req, FtpError.UNKNOWN_COMMAND)

    def _open(self, link_id, msg, req) -> None:
        data = self.files.get(req.path)
        if data is None:
            self._nak(link_id, msg, req, FtpError.FILE_NOT_FOUND)
            return
        session = next((s for s in range(self.max_sessions) if s not in self._sessions), None)
        if session is None:
            self._nak(link_id, msg, req, FtpError.NO_SESSIONS)
            return
        self._sessions[session] = req.path
        self._reply(link_id, msg, req, FtpOp.ACK, struct.pack("<I", len(data)), offset=0,
                    session=session)

    def _read(self, link_id, msg, req, burst: bool) -> None:
        path = self._sessions.get(req.session)
        if path is None:
            self._nak(link_id, msg, req, FtpError.INVALID_SESSION)
            return
        data = self.files[path]
        if req.offset >= len(data):
            self._nak(link_id, msg, req, FtpError.EOF)
            return
        chunk = max(1, min(req.size or DATA_MAX, DATA_MAX))
        if not burst:
            self._reply(link_id, msg, req, FtpOp.ACK, data[req.offset:req.offset + chunk])
            return
        offset, seq = req.offset, req.seq + 1
        for k in range(self.burst_packets):
            piece = data[offset:offset + chunk]
            last = k == self.burst_packets - 1 or offset + len(piece) >= len(data)
            self._reply(link_id, msg, req, FtpOp.ACK, piece, offset=offset, seq=seq,
                        burst_complete=last)
            offset += len(piece)
            seq += 1
            if last:
                return

    def _list(self, link_id, msg, req) -> None:
        prefix = req.path.rstrip("/")
        names: dict[str, int | None] = {}  # entry -> size (None: a directory)
        for path, data in self.files.items():
            parent, _, name = path.rpartition("/")
            if parent == prefix:
                names[name] = len(data)
            elif not prefix and "/" in path:
                names.setdefault(path.split("/", 1)[0], None)
            elif prefix and parent.startswith(prefix + "/"):
                names.setdefault(parent[len(prefix) + 1:].split("/", 1)[0], None)
        if not names and prefix and not any(p.startswith(prefix + "/") for p in self.files):
            self._nak(link_id, msg, req, FtpError.FILE_NOT_FOUND)
            return
        entries = sorted(names.items())[req.offset:]
        if not entries:
            self._nak(link_id, msg, req, FtpError.EOF)
            return
        out = b""
        for name, size in entries:
            text = (f"D{name}" if size is None else f"F{name}\t{size}").encode() + b"\x00"
            if len(out) + len(text) > DATA_MAX:
                break
            out += text
        self._reply(link_id, msg, req, FtpOp.ACK, out)
