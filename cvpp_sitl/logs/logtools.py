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
    data: bytes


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


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _open_bytes(path: str | os.PathLike) -> bytes:
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such file")
    if p.is_dir():
        raise LogError(f"{p} is a directory, not an MCAP file")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise LogError(f"cannot read {p}: {exc.strerror or exc}") from None
    if not data:
        raise LogError(f"{p} is empty (the recorder wrote nothing)")
    if len(data) < len(rec.MAGIC) and rec.MAGIC.startswith(data):
        raise LogError(f"{p} is too short to hold any MCAP record ({len(data)} bytes)")
    if not data.startswith(rec.MAGIC):
        raise LogError(f"{p} is not an MCAP file (no MCAP magic at the start)")
    return data


def scan(path: str | os.PathLike, topics: Iterable[str] | None = None) -> Scan:
    """Read ``path`` record by record. Keep message data of ``topics`` (all if None).

    Raises :class:`LogError` for a missing, empty or non-MCAP file. A truncated or corrupt tail
    is not an error: the scan stops there and says so in ``problem``.
    """
    data = _open_bytes(path)
    want = None if topics is None else set(topics)
    out = Scan(path=Path(path), size=len(data), good_end=8)
    view = memoryview(data)
    keep: dict[int, bool] = {}
    pos, size = 8, len(data)
    in_summary = False
    while True:
        if pos + 9 > size:
            out.problem = (
                f"no footer: the file ends at byte {size} "
                "(the writer was killed or did not close the file)"
                if pos == size
                else f"truncated record header at byte {pos}"
            )
            break
        opcode, length = struct.unpack_from("<BQ", view, pos)
        body_start, end = pos + 9, pos + 9 + length
        if end > size:
            out.problem = f"truncated record (opcode {opcode}) at byte {pos}"
            break
        body = view[body_start:end]
        try:
            if opcode == rec.OP_FOOTER:
                if bytes(view[end:]) == rec.MAGIC:
                    out.complete = True
                else:
                    out.problem = f"footer at byte {pos} is not followed by the closing magic"
                break
            if opcode == rec.OP_CHUNK:
                inner = _chunk_records(body)
                out.chunk_count += 1
                for op, sub in inner:
                    _handle(out, op, sub, want, keep, in_chunk=True)
            else:
                if opcode == rec.OP_DATA_END:
                    in_summary = True
                    out.has_summary = True
                if not in_summary:
                    _handle(out, opcode, body, want, keep, in_chunk=False)
        except Exception as exc:  # struct.error, CRC mismatch, a decompressor's own error types
            out.problem = f"corrupt record (opcode {opcode}) at byte {pos}: {exc}"
            break
        pos = end
        if not in_summary:
            out.good_end = pos
    return out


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


def _handle(
    out: Scan,
    opcode: int,
    body: memoryview,
    want: set[str] | None,
    keep: dict[int, bool],
    in_chunk: bool,
) -> None:
    if opcode == rec.OP_MESSAGE:
        channel_id, _seq, log_time = struct.unpack_from("<HIQ", body, 0)
        out.counts[channel_id] = out.counts.get(channel_id, 0) + 1
        lo, hi = out.time_range_ns.get(channel_id, (log_time, log_time))
        out.time_range_ns[channel_id] = (min(lo, log_time), max(hi, log_time))
        if keep.get(channel_id, want is None):
            out.messages.append((channel_id, log_time, bytes(body[22:])))
        return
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
        keep[cid] = want is None or topic in want
    elif opcode == rec.OP_ATTACHMENT:
        log_time, create_time = b.u("<Q"), b.u("<Q")
        name, media_type = b.s(), b.s()
        data = b.blob("<Q")
        crc = b.u("<I")
        if crc and zlib.crc32(body[: b.pos - 4]) != crc:
            raise ValueError("attachment CRC mismatch")
        out.attachments.append(AttachmentInfo(name, media_type, log_time, create_time, data))
    elif opcode == rec.OP_METADATA:
        name = b.s()
        out.metadata.append((name, b.map_ss()))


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


def summarize(path: str | os.PathLike) -> dict[str, Any]:
    """What ``log info`` prints, as a dict with unit-suffixed keys."""
    log = open_log(path, _INFO_TOPICS)
    s = log.scan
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
            {"name": a.name, "media_type": a.media_type, "size_bytes": len(a.data)}
            for a in s.attachments
        ],
        "faults": [{"t_s": t * 1e-6, **v} for t, v in log.json_messages("/fault")],
        "mission": _mission_summary(log),
        "tracking": _tracking(log),
        "setpoint_error": _setpoint_error(log),
        "yaw_rate": _yaw_rate(log),
    }
    return out


def _mission_summary(log: Log) -> dict[str, Any] | None:
    items = log.json_messages("/mission/items")
    events = log.json_messages("/mission/event")
    if not items and not events:
        return None
    counts: dict[str, int] = {}
    for _, e in events:
        name = str(e.get("event", "?")) if isinstance(e, dict) else "?"
        counts[name] = counts.get(name, 0) + 1
    last_items = items[-1][1].get("items", []) if items and isinstance(items[-1][1], dict) else []
    return {
        "item_count": len(last_items),
        "uploads": len(items),
        "events": counts,
        "last_event": (
            {"t_s": events[-1][0] * 1e-6, **events[-1][1]}
            if events and isinstance(events[-1][1], dict)
            else None
        ),
    }


def _hold(t_query: np.ndarray, t_src: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, Any]:
    """Zero-order hold of ``values`` (sampled at t_src) at t_query; mask of valid samples."""
    idx = np.searchsorted(t_src, t_query, side="right") - 1
    valid = idx >= 0
    return values[np.clip(idx, 0, None)], valid


def _setpoint_error(log: Log) -> dict[str, Any] | None:
    """True position minus the (held) moving setpoint, every /plant/state sample: the lag of the
    reference included, take-off and landing too. Not the tracking figure of ``fly``."""
    state, sp = log.arrays("/plant/state"), log.arrays("/setpoint")
    if not state or not sp or len(sp["now_us"]) == 0 or "pos_enu_m" not in state:
        return None
    if "pos_enu_m" not in sp:
        return None
    ref, valid = _hold(state["now_us"], sp["now_us"], sp["pos_enu_m"])
    if not valid.any():
        return None
    err = (state["pos_enu_m"] - ref)[valid]
    norm = np.linalg.norm(err, axis=1)
    return {
        "samples": int(valid.sum()),
        "rmse_m": float(np.sqrt(np.mean(norm**2))),
        "rmse_xy_m": float(np.sqrt(np.mean(np.sum(err[:, :2] ** 2, axis=1)))),
        "rmse_z_m": float(np.sqrt(np.mean(err[:, 2] ** 2))),
        "max_error_m": float(norm.max()),
        "final_error_m": float(norm[-1]),
    }


def _tracking(log: Log) -> dict[str, Any] | None:
    """``fly``'s tracking figures (:func:`cvpp_sitl.autopilot.tracking.tracking_figures`): the
    true position at each /setpoint time against the planned path of the last /mission/items.

    None for a log without a planned path or without the setpoint's phase (older logs)."""
    from cvpp_sitl.autopilot.tracking import tracking_figures

    items = log.json_messages("/mission/items")
    path = items[-1][1].get("path_enu_m") if items and isinstance(items[-1][1], dict) else None
    state, sp = log.arrays("/plant/state"), log.arrays("/setpoint")
    if not path or not state or not sp or "phase" not in sp or "pos_enu_m" not in state:
        return None
    idx = np.searchsorted(state["now_us"], sp["now_us"])
    idx_c = np.clip(idx, 0, len(state["now_us"]) - 1)
    exact = state["now_us"][idx_c] == sp["now_us"]  # the state at the start of the period
    if not exact.any():
        return None
    return tracking_figures(state["pos_enu_m"][idx_c[exact]], sp["phase"][exact],
                            np.asarray(path, dtype=float))


def _yaw_rate(log: Log) -> dict[str, Any] | None:
    state = log.arrays("/plant/state")
    rstar = log.arrays("/analysis/r_star")
    out: dict[str, Any] = {}
    if state and "stuck_prop" in state and "rates_body_rad_s" in state:
        stuck = state["stuck_prop"] > 0
        if stuck.any():
            t = state["now_us"][stuck]
            settled = t >= t[0] + 2_000_000  # ignore the first 2 s after the fault
            r = state["rates_body_rad_s"][stuck][:, 2]
            window = r[settled] if settled.any() else r
            out["fault_active_s"] = float((t[-1] - t[0]) * 1e-6)
            out["r_meas_mean_rad_s"] = float(np.mean(window))
    if rstar and len(rstar["now_us"]):
        out["r_star_rad_s"] = float(np.median(rstar["r_star_rad_s"]))
        out["r_meas_median_rad_s"] = float(np.median(rstar["r_meas_rad_s"]))
    return out or None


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


def export_csv(path: str | os.PathLike, out_dir: str | os.PathLike) -> list[Path]:
    """Write one CSV per topic into ``out_dir`` (created). Columns: ``now_us``, ``t_s``, then
    the flattened fields (CDR) or the top-level keys (JSON, nested values as JSON text)."""
    log = open_log(path)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"cannot create {out}: {exc.strerror or exc}") from None
    written = []
    for cid, ch in log.scan.channels.items():
        rows = log.rows(cid)
        target = out / _csv_name(ch.topic)
        arrays = log.arrays(ch.topic)
        try:
            with target.open("w", newline="") as f:
                w = csv.writer(f)
                if arrays is not None:
                    _write_cdr_csv(w, arrays)
                else:
                    _write_json_csv(w, log, cid, rows)
        except OSError as exc:
            raise LogError(f"cannot write {target}: {exc.strerror or exc}") from None
        written.append(target)
    return written


def _write_cdr_csv(w: Any, arrays: dict[str, np.ndarray]) -> None:
    names = [k for k in arrays if k != "now_us"]
    header = ["now_us", "t_s"]
    cols = [arrays["now_us"], arrays["now_us"] * 1e-6]
    for name in names:
        a = arrays[name]
        if a.ndim == 1:
            header.append(name)
            cols.append(a)
        else:
            for i in range(a.shape[1]):
                header.append(f"{name}[{i}]")
                cols.append(a[:, i])
    w.writerow(header)
    for row in zip(*cols, strict=True):
        w.writerow([_cell(v) for v in row])


def _cell(v: Any) -> Any:
    if isinstance(v, np.bool_):
        return int(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return repr(float(v))
    return v


def _write_json_csv(w: Any, log: Log, cid: int, rows: list[tuple[int, bytes]]) -> None:
    values = [(t // 1000, log.decode(cid, d)) for t, d in rows]
    if log.scan.channels[cid].topic in _MAVLINK_TOPICS:
        values = [(t, decode_mavlink_fields(v)) for t, v in values]
    keys: dict[str, None] = {}
    for _, v in values:
        if isinstance(v, dict):
            keys.update(dict.fromkeys(v))
    w.writerow(["now_us", "t_s", *keys] if keys else ["now_us", "t_s", "data"])
    for now_us, v in values:
        if keys and isinstance(v, dict):
            cells = [_json_cell(v.get(k, "")) for k in keys]
        else:
            cells = [_json_cell(v)]
        w.writerow([now_us, repr(now_us * 1e-6), *cells])


def _json_cell(v: Any) -> Any:
    if isinstance(v, (dict, list)):
        return json.dumps(v, separators=(",", ":"))
    if isinstance(v, bytes):
        return v.hex()
    return v


def plot_log(path: str | os.PathLike, out_png: str | os.PathLike) -> Path:
    """Draw tracking, attitude, yaw rate vs r*, pitch commands vs actual and omega0 into one
    PNG (matplotlib Agg). Panels without data say so."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = open_log(
        path, ["/plant/state", "/setpoint", "/controller/output", "/analysis/r_star", "/fault"]
    )
    st = log.arrays("/plant/state")
    sp = log.arrays("/setpoint")
    co = log.arrays("/controller/output")
    rs = log.arrays("/analysis/r_star")
    faults = log.json_messages("/fault")
    fig, axes = plt.subplots(3, 2, figsize=(13, 11), constrained_layout=True)
    fig.suptitle(f"{Path(path).name}" + ("" if log.scan.complete else " (incomplete file)"))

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

    Schemas, channels (same ids), messages, attachments and metadata are copied; a metadata
    record ``cvpp_sitl_recovery`` says what was dropped. A complete input is left alone
    (``written=False``). Raises :class:`LogError` for unreadable input or output.
    """
    s = scan(path)
    if s.complete:
        return RecoverResult(None, False, sum(s.counts.values()), _end_us(s), 0, None)
    out = Path(out_path) if out_path is not None else default_recovered_path(path)
    if out.resolve() == Path(path).resolve():
        raise LogError("recover writes a new file: choose an --out other than the input")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        f = rec.McapFile(out, compression="zstd")  # offline: the smaller file wins
        _copy(s, f, chunk_interval_us)
        f.finish()
    except OSError as exc:
        raise LogError(f"cannot write {out}: {exc.strerror or exc}") from None
    return RecoverResult(out, True, len(s.messages), _end_us(s), s.size - s.good_end, s.problem)


def _end_us(s: Scan) -> int:
    ends = [hi for _, hi in s.time_range_ns.values()]
    return max(ends) // 1000 if ends else 0


def _copy(s: Scan, f: rec.McapFile, chunk_interval_us: int) -> None:
    for sc in s.schemas.values():
        f.add_schema(sc.id, sc.name, sc.encoding, sc.data)
    for ch in s.channels.values():
        f.add_channel(ch.id, ch.schema_id, ch.topic, ch.message_encoding, ch.metadata)
    for name, data in s.metadata:
        f.add_metadata(name, data)
    for a in s.attachments:
        f.add_attachment(a.name, a.media_type, a.data, a.log_time_ns, a.create_time_ns)
    f.add_metadata(
        "cvpp_sitl_recovery",
        {
            "source": str(s.path),
            "source_bytes": str(s.size),
            "dropped_bytes": str(s.size - s.good_end),
            "reason": s.problem or "",
        },
    )
    next_flush_ns = -math.inf
    interval_ns = chunk_interval_us * 1000
    for cid, t, data in s.messages:
        if cid not in f.entries:  # a message whose channel record was lost: cannot describe it
            continue
        f.add_message(cid, t, data)
        if t >= next_flush_ns:
            f.flush_chunk()
            next_flush_ns = t + interval_ns
