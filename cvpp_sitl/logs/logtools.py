"""Flight-log reader: scan, decode, summarise, export, plot and recover MCAP files.

Works on complete files and on files a killed writer left without a summary: the scanner reads
records in order and stops at the first incomplete or corrupt one, so everything before it is
available. CDR topics are decoded from the ``ros2msg`` schema text stored in the file (flat
structs of primitives and fixed-size arrays, the kind :mod:`cvpp_sitl.logs.recorder` writes); JSON
topics with ``json.loads``. Times are simulated: ``now_us = log_time_ns // 1000``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from . import recorder as rec

_NP_TYPES = {
    "bool": "?",
    "int8": "i1",
    "uint8": "u1",
    "int16": "<i2",
    "uint16": "<u2",
    "int32": "<i4",
    "uint32": "<u4",
    "int64": "<i8",
    "uint64": "<u8",
    "float32": "<f4",
    "float64": "<f8",
}


class LogError(ValueError):
    """A file that cannot be read as a flight log (missing, not MCAP, empty)."""


@dataclass(frozen=True)
class SchemaInfo:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class ChannelInfo:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass(frozen=True)
class AttachmentInfo:
    name: str
    media_type: str
    log_time_ns: int
    create_time_ns: int
    data: bytes  # b"" when the reader was asked not to keep attachment data
    size_bytes: int = -1  # the attachment's size (-1: len(data))

    def __post_init__(self) -> None:
        if self.size_bytes < 0:
            object.__setattr__(self, "size_bytes", len(self.data))


@dataclass
class Scan:
    """Everything read from one MCAP file, in file order.

    ``complete`` is True when the file ends with a footer and the closing magic (a clean close);
    otherwise ``problem`` says what stopped the scan and ``good_end`` is the byte offset after
    the last complete record before it. ``messages`` holds ``(channel_id, log_time_ns, data)``
    for the channels that were asked for; ``counts`` counts every channel.
    """

    path: Path
    size: int
    profile: str = ""
    library: str = ""
    schemas: dict[int, SchemaInfo] = field(default_factory=dict)
    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    messages: list[tuple[int, int, bytes]] = field(default_factory=list)
    counts: dict[int, int] = field(default_factory=dict)
    time_range_ns: dict[int, tuple[int, int]] = field(default_factory=dict)
    attachments: list[AttachmentInfo] = field(default_factory=list)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    chunk_count: int = 0
    complete: bool = False
    has_summary: bool = False
    problem: str | None = None
    good_end: int = 0

    @property
    def needs_recovery(self) -> bool:
        return not self.complete

    def topic_channels(self) -> dict[str, int]:
        return {c.topic: c.id for c in self.channels.values()}


class _Body:
    """Cursor over one record body (little endian)."""

    __slots__ = ("buf", "pos")

    def __init__(self, buf: memoryview, pos: int = 0) -> None:
        self.buf, self.pos = buf, pos

    def u(self, fmt: str) -> int:
        (value,) = struct.unpack_from(fmt, self.buf, self.pos)
        self.pos += struct.calcsize(fmt)
        return value

    def s(self) -> str:
        n = self.u("<I")
        raw = bytes(self.buf[self.pos : self.pos + n])
        if len(raw) != n:
            raise struct.error("string runs past the record")
        self.pos += n
        return raw.decode("utf-8", errors="replace")

    def blob(self, fmt: str) -> bytes:
        n = self.u(fmt)
        raw = bytes(self.buf[self.pos : self.pos + n])
        if len(raw) != n:
            raise struct.error("data runs past the record")
        self.pos += n
        return raw

    def map_ss(self) -> dict[str, str]:
        end = self.u("<I") + self.pos
        out = {}
        while self.pos < end:
            key = self.s()
            out[key] = self.s()
        return out


#: The largest record (a chunk, an attachment) and the largest chunk once decompressed that the
#: tools read [bytes]: the recorder's chunks are some tens of kilobytes, so anything near this
#: is a crafted or damaged file, and reading it whole is what would cost memory.
MAX_RECORD_BYTES = 64 << 20
_READ_BLOCK = 1 << 20


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if size > MAX_RECORD_BYTES:
        raise ValueError(f"chunk of {size:,} bytes uncompressed is larger than the "
                         f"{MAX_RECORD_BYTES >> 20} MiB these tools read")
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        with lz4.frame.LZ4FrameDecompressor() as d:  # never more than the header's size
            out = d.decompress(data, max_length=size + 1)
        return out
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _open_file(path: str | os.PathLike):
    """The log opened for reading, after the checks that make a one-line error."""
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such file")
    if p.is_dir():
        raise LogError(f"{p} is a directory, not an MCAP file")
    try:
        f = p.open("rb")
    except OSError as exc:
        raise LogError(f"cannot read {p}: {exc.strerror or exc}") from None
    try:
        head = f.read(len(rec.MAGIC))
        if not head:
            raise LogError(f"{p} is empty (the recorder wrote nothing)")
        if len(head) < len(rec.MAGIC) and rec.MAGIC.startswith(head):
            raise LogError(f"{p} is too short to hold any MCAP record ({len(head)} bytes)")
        if head != rec.MAGIC:
            raise LogError(f"{p} is not an MCAP file (no MCAP magic at the start)")
    except BaseException:
        f.close()
        raise
    return f


class LogStream:
    """One pass over a log in file order, reading at most one record at a time.

    Iterating yields batches: the messages of one chunk (or one message outside chunks) as
    ``(channel_id, log_time_ns, data)`` of the channels of ``topics`` (all if None). Meanwhile
    :attr:`scan` fills in: schemas, channels, counts and time ranges of every channel,
    metadata, attachments (their data only if ``attachment_data``), and at the end whether the
    file is complete or what stopped the pass (a truncated or corrupt tail is no error).
    ``on_record(opcode, body)`` sees every data-section record that is not a message (for
    ``recover``). Memory is bounded by :data:`MAX_RECORD_BYTES`, whatever the file's size.
    Raises :class:`LogError` for a missing, empty or non-MCAP file.
    """

    def __init__(self, path: str | os.PathLike, topics: Iterable[str] | None = None, *,
                 attachment_data: bool = True, on_record=None) -> None:
        self.path = Path(path)
        self._want = None if topics is None else set(topics)
        self._attachment_data = attachment_data
        self._on_record = on_record
        self._f = _open_file(path)
        size = os.fstat(self._f.fileno()).st_size
        self.scan = Scan(path=self.path, size=size, good_end=len(rec.MAGIC))
        self._keep: dict[int, bool] = {}

    def __iter__(self) -> Iterator[list[tuple[int, int, bytes]]]:
        try:
            yield from self._records()
        finally:
            self._f.close()

    def messages(self) -> Iterator[tuple[int, int, bytes]]:
        """The kept messages one by one (the batches flattened)."""
        for batch in self:
            yield from batch

    def run(self) -> Scan:
        """Read the whole file (keeping nothing but :attr:`scan`) and return :attr:`scan`."""
        for _ in self:
            pass
        return self.scan

    def _records(self) -> Iterator[list[tuple[int, int, bytes]]]:
        out, f = self.scan, self._f
        pos, size = len(rec.MAGIC), out.size
        in_summary = False
        while True:
            head = f.read(9)
            if len(head) < 9:
                out.problem = (
                    f"no footer: the file ends at byte {size} "
                    "(the writer was killed or did not close the file)"
                    if pos >= size
                    else f"truncated record header at byte {pos}"
                )
                return
            opcode, length = struct.unpack("<BQ", head)
            end = pos + 9 + length
            if end > size:
                out.problem = f"truncated record (opcode {opcode}) at byte {pos}"
                return
            if length > MAX_RECORD_BYTES:
                out.problem = (f"record (opcode {opcode}) of {length:,} bytes at byte {pos} is "
                               f"larger than the {MAX_RECORD_BYTES >> 20} MiB these tools read")
                return
            if opcode == rec.OP_DATA_END:
                in_summary = True
                out.has_summary = True
            if in_summary and opcode != rec.OP_FOOTER:
                f.seek(length, os.SEEK_CUR)  # the summary repeats what the data section held
                pos = end
                continue
            body = memoryview(f.read(length))
            batch: list[tuple[int, int, bytes]] = []
            try:
                if opcode == rec.OP_FOOTER:
                    if f.read(len(rec.MAGIC) + 1) == rec.MAGIC:
                        out.complete = True
                    else:
                        out.problem = f"footer at byte {pos} is not followed by the closing magic"
                    return
                if opcode == rec.OP_CHUNK:
                    inner = _chunk_records(body)
                    out.chunk_count += 1
                    for op, sub in inner:
                        self._handle(op, sub, batch)
                else:
                    self._handle(opcode, body, batch)
            except Exception as exc:  # struct.error, CRC mismatch, a decompressor's own errors
                out.problem = f"corrupt record (opcode {opcode}) at byte {pos}: {exc}"
                return
            pos = end
            out.good_end = pos
            if batch:
                yield batch

    def _handle(self, opcode: int, body: memoryview, batch: list) -> None:
        out = self.scan
        if opcode == rec.OP_MESSAGE:
            channel_id, _seq, log_time = struct.unpack_from("<HIQ", body, 0)
            out.counts[channel_id] = out.counts.get(channel_id, 0) + 1
            lo, hi = out.time_range_ns.get(channel_id, (log_time, log_time))
            out.time_range_ns[channel_id] = (min(lo, log_time), max(hi, log_time))
            if self._keep.get(channel_id, self._want is None):
                batch.append((channel_id, log_time, bytes(body[22:])))
            return
        if self._on_record is not None:
            self._on_record(opcode, body)
        b = _Body(body)
        if opcode == rec.OP_HEADER:
            out.profile, out.library = b.s(), b.s()
        elif opcode == rec.OP_SCHEMA:
            sid = b.u("<H")
            name, encoding = b.s(), b.s()
            out.schemas[sid] = SchemaInfo(sid, name, encoding, b.blob("<I"))
        elif opcode == rec.OP_CHANNEL:
            cid, sid = b.u("<H"), b.u("<H")
            topic, encoding = b.s(), b.s()
            out.channels[cid] = ChannelInfo(cid, sid, topic, encoding, b.map_ss())
            self._keep[cid] = self._want is None or topic in self._want
        elif opcode == rec.OP_ATTACHMENT:
            log_time, create_time = b.u("<Q"), b.u("<Q")
            name, media_type = b.s(), b.s()
            data = b.blob("<Q")
            crc = b.u("<I")
            if crc and zlib.crc32(body[: b.pos - 4]) != crc:
                raise ValueError("attachment CRC mismatch")
            out.attachments.append(AttachmentInfo(
                name, media_type, log_time, create_time,
                data if self._attachment_data else b"", len(data)))
        elif opcode == rec.OP_METADATA:
            name = b.s()
            out.metadata.append((name, b.map_ss()))


def scan(path: str | os.PathLike, topics: Iterable[str] | None = None) -> Scan:
    """Read ``path`` record by record. Keep message data of ``topics`` (all if None).

    Raises :class:`LogError` for a missing, empty or non-MCAP file. A truncated or corrupt tail
    is not an error: the scan stops there and says so in ``problem``. The messages kept are in
    memory (the caller chose the topics); :class:`LogStream` reads without keeping them.
    """
    stream = LogStream(path, topics)
    messages = stream.scan.messages
    for batch in stream:
        messages.extend(batch)
    return stream.scan


def _chunk_records(body: memoryview) -> list[tuple[int, memoryview]]:
    b = _Body(body)
    b.u("<Q")
    b.u("<Q")
    uncompressed_size = b.u("<Q")
    crc = b.u("<I")
    compression = b.s()
    payload = b.blob("<Q")
    raw = _decompress(compression, payload, uncompressed_size)
    if len(raw) != uncompressed_size:
        raise ValueError("chunk size does not match its header")
    if crc and zlib.crc32(raw) != crc:
        raise ValueError("chunk CRC mismatch")
    view = memoryview(raw)
    records, pos = [], 0
    while pos < len(raw):
        opcode, length = struct.unpack_from("<BQ", view, pos)
        end = pos + 9 + length
        if end > len(raw):
            raise ValueError("record runs past the end of its chunk")
        records.append((opcode, view[pos + 9 : end]))
        pos = end
    return records


# --------------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------------


def parse_ros2msg(text: str) -> tuple[rec.Field, ...] | None:
    """Fields of a flat ros2msg definition, or None if it is not flat (strings, nested types,
    unbounded arrays)."""
    fields = []
    for line in text.splitlines():
        if line.startswith("==="):
            break
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        if "=" in line:  # a constant
            continue
        parts = line.split()
        if len(parts) != 2:
            return None
        kind, name = parts
        count = 1
        if kind.endswith("]"):
            kind, _, n = kind[:-1].partition("[")
            if not n.isdigit():
                return None
            count = int(n)
        if kind not in rec.PRIMITIVES:
            return None
        fields.append(rec.Field(name, kind, count))
    return tuple(fields) or None


class _CdrDecoder:
    def __init__(self, fields: tuple[rec.Field, ...]) -> None:
        self.fields = fields
        self.layout = rec.cdr_layout(fields)
        self.struct = struct.Struct(self.layout.fmt)
        self.dtype = np.dtype(
            {
                "names": [f.name for f in fields],
                "formats": [
                    _NP_TYPES[f.type] if f.count == 1 else (_NP_TYPES[f.type], (f.count,))
                    for f in fields
                ],
                "offsets": [o + 4 for o in self.layout.offsets],
                "itemsize": 4 + self.layout.size,
            }
        )

    def decode(self, data: bytes) -> dict[str, Any]:
        values = self.struct.unpack_from(data, 4)
        out, i = {}, 0
        for f in self.fields:
            out[f.name] = values[i] if f.count == 1 else values[i : i + f.count]
            i += f.count
        return out


class LogMessage(NamedTuple):
    """One decoded message: topic, simulated time [us], fields (dict) or raw bytes."""

    topic: str
    now_us: int
    data: Any


class Log:
    """A scanned log with decoders per channel. Use :func:`open_log`."""

    def __init__(self, scan_result: Scan) -> None:
        self.scan = scan_result
        self._by_channel: dict[int, list[tuple[int, bytes]]] | None = None
        self._decoders: dict[int, _CdrDecoder | str | None] = {}
        for cid, ch in scan_result.channels.items():
            schema = scan_result.schemas.get(ch.schema_id)
            if ch.message_encoding == "json":
                self._decoders[cid] = "json"
            elif ch.message_encoding == "cdr" and schema and schema.encoding == "ros2msg":
                fields = parse_ros2msg(schema.data.decode("utf-8", errors="replace"))
                self._decoders[cid] = _CdrDecoder(fields) if fields else None
            else:
                self._decoders[cid] = None

    def decoders_snapshot(self) -> dict[int, Any]:
        """Channel id -> decoder ("json", a CDR decoder, or None), for streaming readers."""
        return dict(self._decoders)

    def rows(self, channel_id: int) -> list[tuple[int, bytes]]:
        """``(log_time_ns, data)`` of one channel, in file order."""
        if self._by_channel is None:
            self._by_channel = {}
            for cid, t, data in self.scan.messages:
                self._by_channel.setdefault(cid, []).append((t, data))
        return self._by_channel.get(channel_id, [])

    @property
    def topics(self) -> list[str]:
        return [c.topic for c in self.scan.channels.values()]

    def decode(self, channel_id: int, data: bytes) -> Any:
        dec = self._decoders.get(channel_id)
        if dec == "json":
            return json.loads(data)
        if isinstance(dec, _CdrDecoder) and len(data) >= 4 + dec.layout.size:
            return dec.decode(data)
        return data

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        want = None if topics is None else set(topics)
        names = {cid: ch.topic for cid, ch in self.scan.channels.items()}
        for cid, t, data in self.scan.messages:
            topic = names.get(cid, f"<channel {cid}>")
            if want is None or topic in want:
                value = self.decode(cid, data)
                if topic in _MAVLINK_TOPICS:
                    value = decode_mavlink_fields(value)
                yield LogMessage(topic, t // 1000, value)

    def arrays(self, topic: str) -> dict[str, np.ndarray] | None:
        """Columns of a CDR topic: ``now_us`` (int64) plus one array per field ((n,) or
        (n, count)). None if the topic is absent or not a flat CDR topic."""
        cid = self.scan.topic_channels().get(topic)
        dec = self._decoders.get(cid) if cid is not None else None
        if not isinstance(dec, _CdrDecoder):
            return None
        size = dec.dtype.itemsize
        good = [(t, d[:size]) for t, d in self.rows(cid) if len(d) >= size]
        table = np.frombuffer(b"".join(d for _, d in good), dtype=dec.dtype)
        out = {"now_us": np.array([t // 1000 for t, _ in good], dtype=np.int64)}
        for f in dec.fields:
            out[f.name] = np.array(table[f.name])
        return out

    def json_messages(self, topic: str) -> list[tuple[int, Any]]:
        """``(now_us, value)`` of a JSON topic, in file order."""
        return [(m.now_us, m.data) for m in self.messages([topic])]


_MAVLINK_TOPICS = frozenset({"/mavlink/in", "/mavlink/out"})


def decode_mavlink_fields(value: Any) -> Any:
    """A /mavlink/* message recorded as its bytes only (empty ``fields``, the vehicle's
    outbound messages since issue 14) with its fields decoded from ``raw``, in the form the
    recorder writes decoded ones (pymavlink's ``to_dict`` through the recorder's JSON: NaN as
    null, bytes as base64). Anything else is returned as it is."""
    if not (isinstance(value, dict) and value.get("fields") == {} and value.get("name")
            and isinstance(value.get("raw"), str)):
        return value
    import base64

    from cvpp_sitl.link.dialect import parse_datagram

    try:
        msgs, _ = parse_datagram(base64.b64decode(value["raw"]))
        fields = msgs[0].to_dict() if len(msgs) == 1 else None
    except Exception:  # noqa: BLE001 - undecodable bytes stay as they are
        fields = None
    if fields is None:
        return value
    fields.pop("mavpackettype", None)
    return {**value, "fields": json.loads(rec.encode_json(fields))}


def open_log(path: str | os.PathLike, topics: Iterable[str] | None = None) -> Log:
    """Scan and wrap ``path`` (see :func:`scan`)."""
    return Log(scan(path, topics))


def read_log(path: str | os.PathLike, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
    """Decoded messages of ``path`` (all topics, or ``topics``) in file order."""
    return open_log(path, topics).messages(topics)


# --------------------------------------------------------------------------------------------
# Summary (log info)
# --------------------------------------------------------------------------------------------

_INFO_TOPICS = (
    "/plant/state",
    "/setpoint",
    "/fault",
    "/mission/items",
    "/mission/event",
    "/analysis/r_star",
)
_MAX_FAULTS_LISTED = 1000  # /fault messages kept for the summary (a crafted log may hold more)
_RESERVOIR = 100_000  # samples kept for a median: exact up to this many (2.8 h of r* at 10 Hz)


class _Reservoir:
    """A uniform sample of at most ``size`` values (seeded), for a median in bounded memory."""

    def __init__(self, size: int = _RESERVOIR, seed: int = 0) -> None:
        self.size, self.n = size, 0
        self.values = np.empty(size)
        self._rng = np.random.default_rng(seed)

    def add(self, x: np.ndarray) -> None:
        for v in np.asarray(x, dtype=float).ravel():
            if self.n < self.size:
                self.values[self.n] = v
            else:
                j = int(self._rng.integers(0, self.n + 1))
                if j < self.size:
                    self.values[j] = v
            self.n += 1

    def median(self) -> float | None:
        k = min(self.n, self.size)
        return float(np.median(self.values[:k])) if k else None


class _Columns:
    """Decoder of one flat CDR channel into numpy columns, a batch at a time."""

    def __init__(self, log_decoders: dict, cid: int | None) -> None:
        dec = log_decoders.get(cid) if cid is not None else None
        self.dec = dec if isinstance(dec, _CdrDecoder) else None

    def __call__(self, rows: list[tuple[int, bytes]]) -> dict[str, np.ndarray] | None:
        if self.dec is None or not rows:
            return None
        size = self.dec.dtype.itemsize
        good = [(t, d[:size]) for t, d in rows if len(d) >= size]
        if not good:
            return None
        table = np.frombuffer(b"".join(d for _, d in good), dtype=self.dec.dtype)
        out = {"now_us": np.array([t // 1000 for t, _ in good], dtype=np.int64)}
        for f in self.dec.fields:
            out[f.name] = np.array(table[f.name])
        return out


class _Summary:
    """``log info``'s figures, accumulated batch by batch (memory independent of the log)."""

    def __init__(self, planned_path: np.ndarray | None = None) -> None:
        self.path_tracker = None if planned_path is None else _PathTracking(planned_path)
        self.faults: list[dict] = []
        self.fault_count = 0
        self.items_last: Any = None
        self.uploads = 0
        self.events: dict[str, int] = {}
        self.last_event: tuple[int, Any] | None = None
        # tracking: state position against the setpoint held (zero-order hold)
        self.sp_last: tuple[int, np.ndarray] | None = None
        self.pending: dict[str, np.ndarray] | None = None  # states at the latest time so far
        self.trk_n, self.trk_sq, self.trk_xy, self.trk_z = 0, 0.0, 0.0, 0.0
        self.trk_max, self.trk_final = 0.0, 0.0
        # yaw rate with a stuck propeller
        self.stuck_t0: int | None = None
        self.stuck_t1 = 0
        self.r_all = [0, 0.0]
        self.r_settled = [0, 0.0]
        self.r_star, self.r_meas = _Reservoir(seed=1), _Reservoir(seed=2)
        self.has_rstar = False

    def add(self, names: dict[int, str], decoders: dict, batch: list) -> None:
        by_topic: dict[str, list[tuple[int, bytes]]] = {}
        for cid, t, data in batch:
            by_topic.setdefault(names.get(cid, ""), []).append((cid, t, data))
        for topic in ("/fault", "/mission/items", "/mission/event"):
            for cid, t, data in by_topic.get(topic, ()):
                self._json(topic, t // 1000, _json_value(decoders, cid, data))
        cid_of = {topic: rows[0][0] for topic, rows in by_topic.items()}
        state = _Columns(decoders, cid_of.get("/plant/state"))(
            [(t, d) for _, t, d in by_topic.get("/plant/state", ())])
        sp = _Columns(decoders, cid_of.get("/setpoint"))(
            [(t, d) for _, t, d in by_topic.get("/setpoint", ())])
        rs = _Columns(decoders, cid_of.get("/analysis/r_star"))(
            [(t, d) for _, t, d in by_topic.get("/analysis/r_star", ())])
        if state is not None:
            self._yaw(state)
        if self.path_tracker is not None:
            self.path_tracker.add(state, sp)
        self._track(state, sp)
        if rs is not None and "r_star_rad_s" in rs and len(rs["now_us"]):
            self.has_rstar = True
            self.r_star.add(rs["r_star_rad_s"])
            self.r_meas.add(rs.get("r_meas_rad_s", np.array([])))

    def _json(self, topic: str, now_us: int, value: Any) -> None:
        if topic == "/fault":
            self.fault_count += 1
            if len(self.faults) < _MAX_FAULTS_LISTED and isinstance(value, dict):
                self.faults.append({"t_s": now_us * 1e-6, **value})
        elif topic == "/mission/items":
            self.uploads += 1
            self.items_last = value
        else:
            name = str(value.get("event", "?")) if isinstance(value, dict) else "?"
            self.events[name] = self.events.get(name, 0) + 1
            self.last_event = (now_us, value)

    def _yaw(self, st: dict[str, np.ndarray]) -> None:
        if "stuck_prop" not in st or "rates_body_rad_s" not in st:
            return
        stuck = st["stuck_prop"] > 0
        if not stuck.any():
            return
        t = st["now_us"][stuck]
        r = st["rates_body_rad_s"][stuck][:, 2]
        if self.stuck_t0 is None:
            self.stuck_t0 = int(t[0])
        self.stuck_t1 = int(t[-1])
        settled = t >= self.stuck_t0 + 2_000_000  # ignore the first 2 s after the fault
        self.r_all[0] += len(r)
        self.r_all[1] += float(np.sum(r))
        self.r_settled[0] += int(settled.sum())
        self.r_settled[1] += float(np.sum(r[settled]))

    def _track(self, st: dict | None, sp: dict | None) -> None:
        """Zero-order hold of the setpoint at each state's time. States at the latest time
        seen wait for the next batch, which may still hold a setpoint of that same time."""
        if st is not None and "pos_enu_m" not in st:
            st = None
        if sp is not None and "pos_enu_m" not in sp:
            sp = None
        parts = [p for p in (self.pending, st) if p is not None and len(p["now_us"])]
        if not parts and sp is None:
            return
        sp_t = [] if sp is None else [sp["now_us"]]
        sp_p = [] if sp is None else [sp["pos_enu_m"]]
        if self.sp_last is not None:
            sp_t.insert(0, np.array([self.sp_last[0]]))
            sp_p.insert(0, self.sp_last[1][None, :])
        if sp_t:
            t_src, p_src = np.concatenate(sp_t), np.concatenate(sp_p)
            order = np.argsort(t_src, kind="stable")
            t_src, p_src = t_src[order], p_src[order]
            self.sp_last = (int(t_src[-1]), p_src[-1].copy())
        if not parts:
            return
        t = np.concatenate([p["now_us"] for p in parts])
        pos = np.concatenate([p["pos_enu_m"] for p in parts])
        latest = max(int(t.max()), self.sp_last[0] if self.sp_last else int(t.max()))
        hold = t >= latest
        self.pending = {"now_us": t[hold], "pos_enu_m": pos[hold]} if hold.any() else None
        t, pos = t[~hold], pos[~hold]
        self._score(t, pos, t_src if sp_t else None, p_src if sp_t else None)

    def _score(self, t, pos, t_src, p_src) -> None:
        if t_src is None or not len(t):
            return
        ref, valid = _hold(t, t_src, p_src)
        if not valid.any():
            return
        err = (pos - ref)[valid]
        norm = np.linalg.norm(err, axis=1)
        self.trk_n += int(valid.sum())
        self.trk_sq += float(np.sum(norm**2))
        self.trk_xy += float(np.sum(np.sum(err[:, :2] ** 2, axis=1)))
        self.trk_z += float(np.sum(err[:, 2] ** 2))
        self.trk_max = max(self.trk_max, float(norm.max()))
        self.trk_final = float(norm[-1])

    def finish(self) -> None:
        if self.pending is not None and self.sp_last is not None:
            t_src = np.array([self.sp_last[0]])
            self._score(self.pending["now_us"], self.pending["pos_enu_m"], t_src,
                        self.sp_last[1][None, :])
        self.pending = None

    def path_tracking(self) -> dict[str, Any] | None:
        return None if self.path_tracker is None else self.path_tracker.figures()

    def tracking(self) -> dict[str, Any] | None:
        if not self.trk_n:
            return None
        n = self.trk_n
        return {
            "samples": n,
            "rmse_m": math.sqrt(self.trk_sq / n),
            "rmse_xy_m": math.sqrt(self.trk_xy / n),
            "rmse_z_m": math.sqrt(self.trk_z / n),
            "max_error_m": self.trk_max,
            "final_error_m": self.trk_final,
        }

    def yaw_rate(self) -> dict[str, Any] | None:
        out: dict[str, Any] = {}
        if self.stuck_t0 is not None:
            n, total = self.r_settled if self.r_settled[0] else self.r_all
            out["fault_active_s"] = (self.stuck_t1 - self.stuck_t0) * 1e-6
            out["r_meas_mean_rad_s"] = total / n
        if self.has_rstar:
            out["r_star_rad_s"] = self.r_star.median()
            out["r_meas_median_rad_s"] = self.r_meas.median()
        return out or None

    def mission(self) -> dict[str, Any] | None:
        if not self.uploads and not self.events:
            return None
        last = self.items_last
        items = last.get("items", []) if isinstance(last, dict) else []
        return {
            "item_count": len(items) if isinstance(items, list) else 0,
            "uploads": self.uploads,
            "events": dict(self.events),
            "last_event": (
                {"t_s": self.last_event[0] * 1e-6, **self.last_event[1]}
                if self.last_event and isinstance(self.last_event[1], dict)
                else None
            ),
        }


def _last_planned_path(path: str | os.PathLike) -> np.ndarray | None:
    """The ``path_enu_m`` of the last /mission/items message (the planned path ``fly`` and
    ``log info`` measure tracking against), or None."""
    stream = LogStream(path, ["/mission/items"], attachment_data=False)
    last = None
    for _cid, _t, data in stream.messages():
        last = data
    if last is None:
        return None
    try:
        value = json.loads(last)
        p = value.get("path_enu_m") if isinstance(value, dict) else None
        arr = np.asarray(p, dtype=float) if p else None
    except (ValueError, TypeError, RecursionError):
        return None
    if arr is None or arr.ndim != 2 or arr.shape[1] != 3 or not len(arr):
        return None
    return arr


class _PathTracking:
    """``fly``'s tracking figures (:func:`cvpp_sitl.autopilot.tracking.tracking_figures`),
    accumulated: the true position at each /setpoint time (the state at the start of the
    control period) against the planned path; sums and maxima instead of the samples."""

    _KEEP_NS = 20_000_000  # states kept for a setpoint of the next batch (20 ms)

    def __init__(self, path_enu_m: np.ndarray) -> None:
        from cvpp_sitl.autopilot.mission import Phase
        from cvpp_sitl.autopilot.tracking import AIRBORNE_ALTITUDE_M, PHASE_CODES

        self.path = path_enu_m
        self.leg_code = PHASE_CODES.index(Phase.WAYPOINT)
        self.airborne_m = AIRBORNE_ALTITUDE_M
        self.n_legs = 0
        self.sq2 = self.sq3 = 0.0
        self.max2 = self.max3 = -math.inf
        self.dev2 = self.dev3 = -math.inf
        self.matched = 0
        self.states_t = np.zeros(0, dtype=np.int64)
        self.states_p = np.zeros((0, 3))
        self.pending_t = np.zeros(0, dtype=np.int64)
        self.pending_c = np.zeros(0, dtype=np.int64)

    def add(self, st: dict | None, sp: dict | None) -> None:
        from cvpp_sitl.autopilot.tracking import path_distance_3d_m

        if st is not None and "pos_enu_m" in st:
            self.states_t = np.concatenate([self.states_t, st["now_us"]])
            self.states_p = np.concatenate([self.states_p, st["pos_enu_m"]])
        if sp is not None and "phase" in sp:
            self.pending_t = np.concatenate([self.pending_t, sp["now_us"]])
            self.pending_c = np.concatenate([self.pending_c, sp["phase"].astype(np.int64)])
        if not len(self.states_t) or not len(self.pending_t):
            return
        order = np.argsort(self.states_t, kind="stable")
        t_s, p_s = self.states_t[order], self.states_p[order]
        idx = np.clip(np.searchsorted(t_s, self.pending_t), 0, len(t_s) - 1)
        exact = t_s[idx] == self.pending_t
        later = self.pending_t > t_s[-1]  # its state may still come in the next batch
        if exact.any():
            pos, codes = p_s[idx[exact]], self.pending_c[exact]
            finite = np.all(np.isfinite(pos), axis=1)
            pos, codes = pos[finite], codes[finite]
            if len(pos):
                self.matched += len(pos)
                from cvpp_sitl.autopilot.mission import path_distance_m

                d2 = path_distance_m(pos, self.path)
                d3 = path_distance_3d_m(pos, self.path)
                legs = codes == self.leg_code
                air = pos[:, 2] > self.airborne_m
                self.n_legs += int(legs.sum())
                self.sq2 += float(np.sum(d2[legs] ** 2))
                self.sq3 += float(np.sum(d3[legs] ** 2))
                if legs.any():
                    self.max2 = max(self.max2, float(d2[legs].max()))
                    self.max3 = max(self.max3, float(d3[legs].max()))
                if air.any():
                    self.dev2 = max(self.dev2, float(d2[air].max()))
                    self.dev3 = max(self.dev3, float(d3[air].max()))
        self.pending_t, self.pending_c = self.pending_t[later], self.pending_c[later]
        keep = t_s >= t_s[-1] - self._KEEP_NS // 1000
        self.states_t, self.states_p = t_s[keep], p_s[keep]

    def figures(self) -> dict[str, Any] | None:
        if not self.matched:
            return None

        def finite_or_nan(x: float) -> float:
            return x if math.isfinite(x) else math.nan

        n = self.n_legs
        return {
            "tracking_samples": n,
            "tracking_rmse_m": math.sqrt(self.sq2 / n) if n else math.nan,
            "max_tracking_error_m": finite_or_nan(self.max2),
            "tracking_rmse_3d_m": math.sqrt(self.sq3 / n) if n else math.nan,
            "max_tracking_error_3d_m": finite_or_nan(self.max3),
            "max_path_deviation_m": finite_or_nan(self.dev2),
            "max_path_deviation_3d_m": finite_or_nan(self.dev3),
        }


def _json_value(decoders: dict, cid: int, data: bytes) -> Any:
    """A JSON message's value, or None if it does not parse (a crafted log)."""
    if decoders.get(cid) != "json":
        return None
    try:
        return json.loads(data)
    except (ValueError, RecursionError):
        return None


def _decoders(s: Scan) -> dict[int, Any]:
    return Log(s).decoders_snapshot()


def summarize(path: str | os.PathLike) -> dict[str, Any]:
    """What ``log info`` prints, as a dict with unit-suffixed keys.

    Two streaming passes (:class:`LogStream`): the planned path of the last /mission/items
    first, then everything else; memory does not grow with the log's size.
    """
    acc = _Summary(planned_path=_last_planned_path(path))
    stream = LogStream(path, _INFO_TOPICS, attachment_data=False)
    s = stream.scan
    decoders: dict[int, Any] = {}
    names: dict[int, str] = {}
    for batch in stream:
        if len(decoders) != len(s.channels):
            decoders = _decoders(s)
            names = {cid: ch.topic for cid, ch in s.channels.items()}
        acc.add(names, decoders, batch)
    acc.finish()
    times = [t for lo_hi in s.time_range_ns.values() for t in lo_hi]
    start_ns, end_ns = (min(times), max(times)) if times else (0, 0)
    topics = {}
    for cid, ch in s.channels.items():
        n = s.counts.get(cid, 0)
        lo, hi = s.time_range_ns.get(cid, (0, 0))
        schema = s.schemas.get(ch.schema_id)
        topics[ch.topic] = {
            "count": n,
            "rate_hz": round((n - 1) / ((hi - lo) * 1e-9), 3) if n > 1 and hi > lo else None,
            "schema": schema.name if schema else "",
            "encoding": ch.message_encoding,
        }
    metadata = {name: data for name, data in s.metadata}
    out: dict[str, Any] = {
        "path": str(s.path),
        "size_bytes": s.size,
        "complete": s.complete,
        "needs_recovery": s.needs_recovery,
        "problem": s.problem,
        "library": s.library,
        "metadata": metadata,
        "start_s": start_ns * 1e-9,
        "end_s": end_ns * 1e-9,
        "duration_s": (end_ns - start_ns) * 1e-9,
        "message_count": sum(s.counts.values()),
        "chunk_count": s.chunk_count,
        "topics": topics,
        "attachments": [
            {"name": a.name, "media_type": a.media_type, "size_bytes": a.size_bytes}
            for a in s.attachments
        ],
        "faults": acc.faults,
        "mission": acc.mission(),
        "tracking": acc.path_tracking(),
        "setpoint_error": acc.tracking(),
        "yaw_rate": acc.yaw_rate(),
    }
    if acc.fault_count > len(acc.faults):
        out["faults_not_listed"] = acc.fault_count - len(acc.faults)
    return out


def _hold(t_query: np.ndarray, t_src: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, Any]:
    """Zero-order hold of ``values`` (sampled at t_src) at t_query; mask of valid samples."""
    idx = np.searchsorted(t_src, t_query, side="right") - 1
    valid = idx >= 0
    return values[np.clip(idx, 0, None)], valid


def format_info(info: dict[str, Any]) -> str:
    """Human-readable ``log info`` text."""
    lines = []
    status = "complete, indexed" if info["complete"] else "INCOMPLETE"
    lines.append(f"{info['path']}  ({info['size_bytes']:,} bytes, {status})")
    if info["needs_recovery"]:
        lines.append(
            f"needs recovery: run `cvpp-sitl log recover {info['path']}` ({info['problem']})"
        )
    meta = info["metadata"].get("cvpp_sitl", {})
    who = info["library"] or "unknown writer"
    extra = [f"started {meta['wall_clock_start_utc']}"] if "wall_clock_start_utc" in meta else []
    for key in ("seed", "command_line"):
        if key in meta:
            extra.append(f"{key} {meta[key]}")
    lines.append(f"written by {who}" + (", " + ", ".join(extra) if extra else ""))
    lines.append(
        f"simulated time {info['start_s']:.3f} .. {info['end_s']:.3f} s "
        f"({info['duration_s']:.3f} s), {info['message_count']:,} messages, "
        f"{info['chunk_count']} chunks"
    )
    lines.append("topics:")
    width = max((len(t) for t in info["topics"]), default=10)
    for topic, t in info["topics"].items():
        rate = f"{t['rate_hz']:9.1f} Hz" if t["rate_hz"] is not None else "        - Hz"
        lines.append(f"  {topic:<{width}} {t['count']:>9,} {rate}  {t['schema']} ({t['encoding']})")
    if info["faults"]:
        lines.append("faults:")
        for f in info["faults"]:
            detail = ", ".join(f"{k} {v}" for k, v in f.items() if k != "t_s")
            lines.append(f"  {f['t_s']:9.3f} s  {detail}")
    m = info["mission"]
    if m:
        events = ", ".join(f"{k} {v}" for k, v in m["events"].items()) or "none"
        lines.append(f"mission: {m['item_count']} items ({m['uploads']} loads); events: {events}")
    tr = info["tracking"]
    if tr:
        lines.append(
            f"tracking on the legs (as fly): RMSE {tr['tracking_rmse_m']:.3f} m horizontal, "
            f"{tr['tracking_rmse_3d_m']:.3f} m 3-D; max {tr['max_tracking_error_m']:.3f} m / "
            f"{tr['max_tracking_error_3d_m']:.3f} m; whole flight max "
            f"{tr['max_path_deviation_m']:.3f} m / {tr['max_path_deviation_3d_m']:.3f} m over "
            f"{tr['tracking_samples']:,} samples on the legs"
        )
    se = info["setpoint_error"]
    if se:
        lines.append(
            f"setpoint error (true minus moving setpoint, whole log): rmse {se['rmse_m']:.3f} m "
            f"(xy {se['rmse_xy_m']:.3f} m, z {se['rmse_z_m']:.3f} m), max "
            f"{se['max_error_m']:.3f} m, final {se['final_error_m']:.3f} m over "
            f"{se['samples']:,} samples"
        )
    yr = info["yaw_rate"]
    if yr:
        parts = []
        if "r_meas_mean_rad_s" in yr:
            parts.append(
                f"measured mean r {yr['r_meas_mean_rad_s']:.4f} rad/s over "
                f"{yr['fault_active_s']:.1f} s of fault"
            )
        if "r_star_rad_s" in yr:
            parts.append(f"predicted r* {yr['r_star_rad_s']:.4f} rad/s")
        lines.append("yaw rate: " + "; ".join(parts))
    for a in info["attachments"]:
        lines.append(f"attachment: {a['name']} ({a['media_type']}, {a['size_bytes']:,} bytes)")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Export, plot
# --------------------------------------------------------------------------------------------


def _csv_name(topic: str) -> str:
    name = topic.strip("/").replace("/", "_") or "root"
    return "".join(c if c.isalnum() or c in "_-." else "_" for c in name) + ".csv"


_MAX_EXPORT_CHANNELS = 512  # CSV files open at once
_MAX_JSON_KEYS = 1000  # columns of one JSON topic's CSV


def export_csv(path: str | os.PathLike, out_dir: str | os.PathLike) -> list[Path]:
    """Write one CSV per topic into ``out_dir`` (created). Columns: ``now_us``, ``t_s``, then
    the flattened fields (CDR) or the top-level keys (JSON, nested values as JSON text).

    Two streaming passes (the JSON columns first, then the rows), so memory does not grow with
    the log's size. LogError for a log with more than 512 channels or a JSON topic with more
    than 1000 keys (a crafted file).
    """
    first = LogStream(path, attachment_data=False)
    decoders: dict[int, Any] = {}
    keys: dict[int, dict[str, None]] = {}
    for batch in first:
        if len(decoders) != len(first.scan.channels):
            decoders = _decoders(first.scan)
        for cid, _t, data in batch:
            if decoders.get(cid) != "json":
                continue
            value = _json_value(decoders, cid, data)
            if isinstance(value, dict):
                known = keys.setdefault(cid, {})
                known.update(dict.fromkeys(value))
                if len(known) > _MAX_JSON_KEYS:
                    raise LogError(f"{path}: topic {first.scan.channels[cid].topic} has more "
                                   f"than {_MAX_JSON_KEYS} different keys; not exported")
    channels = first.scan.channels
    if len(channels) > _MAX_EXPORT_CHANNELS:
        raise LogError(f"{path} has {len(channels)} channels, more than the "
                       f"{_MAX_EXPORT_CHANNELS} exported at once")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"cannot create {out}: {exc.strerror or exc}") from None
    names: dict[int, Path] = {}
    for cid, ch in channels.items():
        target = out / _csv_name(ch.topic)
        while target in names.values():  # two channels of the same topic name
            target = target.with_name(target.stem + f"_{cid}.csv")
        names[cid] = target
    files: dict[int, Any] = {}
    writers: dict[int, Any] = {}
    try:
        for cid, target in names.items():
            try:
                files[cid] = target.open("w", newline="")
            except OSError as exc:
                raise LogError(f"cannot write {target}: {exc.strerror or exc}") from None
            writers[cid] = csv.writer(files[cid])
            dec = decoders.get(cid)
            if isinstance(dec, _CdrDecoder):
                writers[cid].writerow(["now_us", "t_s", *_cdr_header(dec)])
            else:
                ks = keys.get(cid)
                writers[cid].writerow(["now_us", "t_s", *ks] if ks else ["now_us", "t_s", "data"])
        second = LogStream(path, attachment_data=False)
        for batch in second:
            rows: dict[int, list[tuple[int, bytes]]] = {}
            for cid, t, data in batch:
                rows.setdefault(cid, []).append((t, data))
            for cid, chunk_rows in rows.items():
                w = writers.get(cid)
                if w is None:
                    continue
                dec = decoders.get(cid)
                if isinstance(dec, _CdrDecoder):
                    _write_cdr_rows(w, _Columns(decoders, cid)(chunk_rows))
                else:
                    _write_json_rows(w, decoders, cid, chunk_rows, keys.get(cid),
                                     mavlink=channels[cid].topic in _MAVLINK_TOPICS)
    except OSError as exc:
        raise LogError(f"cannot write into {out}: {exc.strerror or exc}") from None
    finally:
        for f in files.values():
            f.close()
    return list(names.values())


def _cdr_header(dec: _CdrDecoder) -> list[str]:
    header = []
    for f in dec.fields:
        header.extend([f.name] if f.count == 1 else [f"{f.name}[{i}]" for i in range(f.count)])
    return header


def _write_cdr_rows(w: Any, arrays: dict[str, np.ndarray] | None) -> None:
    if arrays is None:
        return
    names = [k for k in arrays if k != "now_us"]
    cols = [arrays["now_us"], arrays["now_us"] * 1e-6]
    for name in names:
        a = arrays[name]
        if a.ndim == 1:
            cols.append(a)
        else:
            cols.extend(a[:, i] for i in range(a.shape[1]))
    for row in zip(*cols, strict=True):
        w.writerow([_cell(v) for v in row])


def _write_json_rows(w: Any, decoders: dict, cid: int, rows: list[tuple[int, bytes]],
                     keys: dict[str, None] | None, mavlink: bool = False) -> None:
    for t, d in rows:
        now_us = t // 1000
        v = _json_value(decoders, cid, d) if decoders.get(cid) == "json" else d
        if mavlink:  # fields recorded as bytes only: decoded here (issue 14)
            v = decode_mavlink_fields(v)
        if keys and isinstance(v, dict):
            cells = [_json_cell(v.get(k, "")) for k in keys]
        else:
            cells = [_json_cell(v)]
        w.writerow([now_us, repr(now_us * 1e-6), *cells])


def _cell(v: Any) -> Any:
    if isinstance(v, np.bool_):
        return int(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return repr(float(v))
    return v


def _json_cell(v: Any) -> Any:
    if isinstance(v, (dict, list)):
        return json.dumps(v, separators=(",", ":"))
    if isinstance(v, bytes):
        return v.hex()
    return v


_PLOT_TOPICS = ("/plant/state", "/setpoint", "/controller/output", "/analysis/r_star")
MAX_PLOT_POINTS = 20_000  # samples kept per topic for a plot (a 1 kHz state: 20 s undecimated)


def plot_series(path: str | os.PathLike, max_points: int = MAX_PLOT_POINTS):
    """(columns per plotted topic, at most ``max_points`` evenly strided samples each; the
    /fault messages (at most 1000); whether the file is complete). Two streaming passes: the
    counts, then every k-th sample, so memory does not grow with the log's size."""
    counts = LogStream(path, [], attachment_data=False).run()
    stride = {}
    for cid, ch in counts.channels.items():
        if ch.topic in _PLOT_TOPICS:
            stride[ch.topic] = max(1, -(-counts.counts.get(cid, 0) // max_points))
    stream = LogStream(path, [*_PLOT_TOPICS, "/fault"], attachment_data=False)
    kept: dict[str, list[tuple[int, bytes]]] = {t: [] for t in _PLOT_TOPICS}
    seen: dict[str, int] = dict.fromkeys(_PLOT_TOPICS, 0)
    faults: list[tuple[int, Any]] = []
    decoders: dict[int, Any] = {}
    for batch in stream:
        if len(decoders) != len(stream.scan.channels):
            decoders = _decoders(stream.scan)
        names = {cid: ch.topic for cid, ch in stream.scan.channels.items()}
        for cid, t, data in batch:
            topic = names.get(cid)
            if topic == "/fault":
                if len(faults) < _MAX_FAULTS_LISTED:
                    faults.append((t // 1000, _json_value(decoders, cid, data)))
                continue
            if topic in kept:
                if seen[topic] % stride.get(topic, 1) == 0:
                    kept[topic].append((t, data))
                seen[topic] += 1
    cids = {ch.topic: cid for cid, ch in stream.scan.channels.items()}
    series = {}
    for topic, rows in kept.items():
        cols = _Columns(decoders, cids.get(topic))(rows)
        if cols is not None:
            series[topic] = cols
    return series, faults, stream.scan.complete


def plot_log(path: str | os.PathLike, out_png: str | os.PathLike) -> Path:
    """Draw tracking, attitude, yaw rate vs r*, pitch commands vs actual and omega0 into one
    PNG (matplotlib Agg), from at most :data:`MAX_PLOT_POINTS` samples per topic (a long log is
    strided evenly). Panels without data say so."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series, faults, complete = plot_series(path)
    st, sp = series.get("/plant/state"), series.get("/setpoint")
    co, rs = series.get("/controller/output"), series.get("/analysis/r_star")
    fig, axes = plt.subplots(3, 2, figsize=(13, 11), constrained_layout=True)
    fig.suptitle(f"{Path(path).name}" + ("" if complete else " (incomplete file)"))

    def t(a: dict[str, np.ndarray]) -> np.ndarray:
        return a["now_us"] * 1e-6

    def none(ax: Any, what: str) -> None:
        ax.text(
            0.5, 0.5, f"no {what} in this log", ha="center", va="center", transform=ax.transAxes
        )

    def mark_faults(ax: Any) -> None:
        for now_us, _fault in faults:
            ax.axvline(now_us * 1e-6, color="red", lw=0.8, ls=":")

    ax = axes[0, 0]
    ax.set_title("position tracking, world ENU")
    if st:
        for i, (name, color) in enumerate((("x east", "C0"), ("y north", "C1"), ("z up", "C2"))):
            ax.plot(t(st), st["pos_enu_m"][:, i], color=color, label=name)
            if sp:
                ax.step(
                    t(sp),
                    sp["pos_enu_m"][:, i],
                    where="post",
                    color=color,
                    ls="--",
                    lw=0.9,
                    label=f"{name} setpoint",
                )
        mark_faults(ax)
        ax.set_xlabel("simulated time [s]")
        ax.set_ylabel("[m]")
        ax.legend(fontsize=7, ncol=2)
    else:
        none(ax, "/plant/state")

    ax = axes[0, 1]
    ax.set_title("ground track (top view)")
    if st:
        ax.plot(st["pos_enu_m"][:, 0], st["pos_enu_m"][:, 1], label="vehicle")
        if sp:
            ax.plot(sp["pos_enu_m"][:, 0], sp["pos_enu_m"][:, 1], "--", label="setpoint")
        ax.set_xlabel("x east [m]")
        ax.set_ylabel("y north [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7)
    else:
        none(ax, "/plant/state")

    ax = axes[1, 0]
    ax.set_title("attitude")
    if st:
        for i, name in enumerate(("roll phi", "pitch theta")):
            ax.plot(t(st), st["euler_rad"][:, i], label=name)
        ax.plot(t(st), np.unwrap(st["euler_rad"][:, 2]), label="yaw psi (unwrapped)")
        mark_faults(ax)
        ax.set_xlabel("simulated time [s]")
        ax.set_ylabel("[rad]")
        ax.legend(fontsize=7)
    else:
        none(ax, "/plant/state")

    ax = axes[1, 1]
    ax.set_title("yaw rate r against predicted r*")
    if st:
        ax.plot(t(st), st["rates_body_rad_s"][:, 2], label="r measured")
        if rs:
            ax.plot(t(rs), rs["r_star_rad_s"], "--", label="r* predicted (eq. 14)")
        mark_faults(ax)
        ax.set_xlabel("simulated time [s]")
        ax.set_ylabel("[rad/s]")
        ax.legend(fontsize=7)
    else:
        none(ax, "/plant/state")

    ax = axes[2, 0]
    ax.set_title("blade pitch: command (dashed) against actual")
    if st or co:
        for i in range(4):
            if st:
                ax.plot(t(st), st["pitch_rad"][:, i], color=f"C{i}", label=f"prop {i + 1}")
            if co:
                ax.plot(t(co), co["pitch_cmd_rad"][:, i], color=f"C{i}", ls="--", lw=0.8)
        mark_faults(ax)
        ax.set_xlabel("simulated time [s]")
        ax.set_ylabel("[rad]")
        ax.legend(fontsize=7, ncol=4)
    else:
        none(ax, "/plant/state or /controller/output")

    ax = axes[2, 1]
    ax.set_title("common spin rate omega0")
    if st or co:
        if st:
            ax.plot(t(st), st["omega0_rad_s"], label="actual")
        if co:
            ax.plot(t(co), co["omega0_cmd_rad_s"], "--", label="command")
        mark_faults(ax)
        ax.set_xlabel("simulated time [s]")
        ax.set_ylabel("[rad/s]")
        ax.legend(fontsize=7)
    else:
        none(ax, "/plant/state or /controller/output")

    out = Path(out_png)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=110)
    except OSError as exc:
        raise LogError(f"cannot write {out}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return out


# --------------------------------------------------------------------------------------------
# Recovery
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RecoverResult:
    """Outcome of :func:`recover`. ``written`` is False when the input was already complete."""

    out_path: Path | None
    written: bool
    message_count: int
    end_us: int
    dropped_bytes: int
    problem: str | None


def default_recovered_path(path: str | os.PathLike) -> Path:
    p = Path(path)
    return p.with_name(p.stem + ".recovered" + (p.suffix or ".mcap"))


def recover(
    path: str | os.PathLike,
    out_path: str | os.PathLike | None = None,
    chunk_interval_us: int = 100_000,
) -> RecoverResult:
    """Rewrite everything readable in ``path`` into a complete, indexed MCAP file.

    Schemas, channels (same ids), messages, attachments and metadata are copied in file order;
    a metadata record ``cvpp_sitl_recovery`` says what was dropped. A complete input is left
    alone (``written=False``). Two streaming passes (is it complete? then the copy), so memory
    does not grow with the log's size. Raises :class:`LogError` for unreadable input, an
    existing output (never overwritten) or an unwritable one.
    """
    s = LogStream(path, [], attachment_data=False).run()
    if s.complete:
        return RecoverResult(None, False, sum(s.counts.values()), _end_us(s), 0, None)
    out = Path(out_path) if out_path is not None else default_recovered_path(path)
    if out.resolve() == Path(path).resolve():
        raise LogError("recover writes a new file: choose an --out other than the input")
    if out.exists():
        raise LogError(f"{out} exists: recover never overwrites a file; choose another --out")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        f = rec.McapFile(out, compression="zstd")  # offline: the smaller file wins
    except OSError as exc:
        raise LogError(f"cannot write {out}: {exc.strerror or exc}") from None
    try:
        copied, source = _copy(path, f, chunk_interval_us)
        f.finish()
    except OSError as exc:
        f.close_fd()
        raise LogError(f"cannot write {out}: {exc.strerror or exc}") from None
    return RecoverResult(out, True, copied, _end_us(source), source.size - source.good_end,
                         source.problem)


def _end_us(s: Scan) -> int:
    ends = [hi for _, hi in s.time_range_ns.values()]
    return max(ends) // 1000 if ends else 0


def _copy(path: str | os.PathLike, f: rec.McapFile, chunk_interval_us: int) -> tuple[int, Scan]:
    """Stream every readable record of ``path`` into ``f``; (messages copied, the scan)."""

    def on_record(opcode: int, body: memoryview) -> None:
        b = _Body(body)
        if opcode == rec.OP_SCHEMA:
            sid = b.u("<H")
            name, encoding = b.s(), b.s()
            f.add_schema(sid, name, encoding, b.blob("<I"))
        elif opcode == rec.OP_CHANNEL:
            cid, sid = b.u("<H"), b.u("<H")
            topic, encoding = b.s(), b.s()
            f.add_channel(cid, sid, topic, encoding, b.map_ss())
        elif opcode == rec.OP_METADATA:
            name = b.s()
            f.add_metadata(name, b.map_ss())
        elif opcode == rec.OP_ATTACHMENT:
            log_time, create_time = b.u("<Q"), b.u("<Q")
            name, media_type = b.s(), b.s()
            data = b.blob("<Q")
            crc = b.u("<I")
            if crc and zlib.crc32(body[: b.pos - 4]) != crc:
                return  # the reader stops at it (attachment CRC mismatch): not copied
            f.add_attachment(name, media_type, data, log_time, create_time)

    stream = LogStream(path, attachment_data=False, on_record=on_record)
    copied = 0
    next_flush_ns = -math.inf
    interval_ns = chunk_interval_us * 1000
    for batch in stream:
        for cid, t, data in batch:
            if cid not in f.entries:  # a message whose channel record was lost
                continue
            f.add_message(cid, t, data)
            copied += 1
            if t >= next_flush_ns:
                f.flush_chunk()
                next_flush_ns = t + interval_ns
    s = stream.scan
    f.add_metadata(
        "cvpp_sitl_recovery",
        {
            "source": str(s.path),
            "source_bytes": str(s.size),
            "dropped_bytes": str(s.size - s.good_end),
            "reason": s.problem or "",
        },
    )
    return copied, s
