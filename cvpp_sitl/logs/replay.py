"""Replay of a flight log: re-send its telemetry to ground stations, or re-run its simulation.

Two jobs, both behind ``cvpp-sitl replay LOG.mcap``:

1. **Telemetry replay** (:class:`TelemetryReplay`): the messages the vehicle sent
   (``/mavlink/out``, the raw bytes) go out again over MAVLink links
   (:class:`cvpp_sitl.sim.transport.Transport`, the same URLs as ``run``), paced by
   :class:`cvpp_sitl.sim.pacing.Pacer` at ``speedup`` times the recorded simulated time, so a ground
   station can watch a past flight. By default only what went to every link (telemetry streams,
   heartbeats, STATUSTEXT) is replayed, not the replies that went to one client (PARAM_VALUE,
   COMMAND_ACK, mission items: a watcher asked for none of them). The recorded HEARTBEAT comes
   once per simulated second; when that is rarer than once per wall second (speedup below 1)
   the latest recorded HEARTBEAT is sent again each wall second, because clients drop a silent
   vehicle. Every frame gets a fresh, contiguous sequence number (and its CRC recomputed), so a
   client's link-loss counter sees neither the skipped replies nor the repeated heartbeats;
   ``resequence=False`` sends the recorded bytes untouched. What clients send is read and
   ignored.

2. **Resimulation** (:func:`resimulate`): the run is rebuilt from the log, the
   :class:`~cvpp_sitl.sim.runtime.RunConfig` from the ``run_config`` metadata and the parameters
   from the first ``/params`` message (``{"event": "initial", ...}``), and a
   :class:`~cvpp_sitl.sim.runtime.Runtime` without sockets is stepped control period by control
   period. Every recorded ``/mavlink/in`` message (raw bytes, link id) is fed at its recorded
   simulated time, before the control period that starts then, which is where the real loop
   feeds datagrams. The new run is recorded to a temporary MCAP file and its ``/plant/state``
   stream (or other topics) is compared with the original byte for byte
   (:func:`compare_logs`): identical, or the first divergence (simulated time, field, both
   values).

Limits of the resimulation, by construction: it reproduces what depends on simulated time and
the inputs on ``/mavlink/in``, i.e. everything the vehicle computes; it cannot reproduce what
depends on the wall clock (``/loop/timing``; the extra wall-clock heartbeats and hence the
sequence numbers on ``/mavlink/out``). The log holds messages, not datagrams: a datagram that
carried several messages is fed as one datagram per message (pymavlink, MAVProxy, QGC and
MAVSDK send one per datagram). A parameter file (``--params``) is replaced by a temporary file
holding the initial parameters, so MAV_CMD_PREFLIGHT_STORAGE neither reads nor overwrites the
user's file.
"""

from __future__ import annotations

import base64
import itertools
import json
import math
import select
import signal
import struct
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.generator.mavcrc import x25crc

from cvpp_sitl import __version__
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.sim.pacing import STOP_SIGNALS, Pacer
from cvpp_sitl.sim.transport import Transport

from . import logtools as lt

__all__ = [
    "ReplayMessage",
    "iter_outbound",
    "outbound_summary",
    "outbound_messages",
    "with_sequence",
    "ReplayStats",
    "TelemetryReplay",
    "Divergence",
    "TopicComparison",
    "compare_logs",
    "ResimResult",
    "run_config_from_metadata",
    "resimulate",
    "format_json",
    "STATE_TOPICS",
    "log_kind",
    "meta_record",
    "end_of_topic",
]

#: Topics computed from simulated time and the recorded inputs only (no wall clock): what a
#: resimulation reproduces, and what two runs with the same inputs have byte for byte.
#: (/mission/items is deterministic too, but names the mission file, which a resimulation
#: replaces by a temporary copy.)
STATE_TOPICS = (
    "/plant/state",
    "/controller/output",
    "/estimator/state",
    "/setpoint",
    "/analysis/r_star",
    "/mission/event",
    "/fault",
    "/tf",
    "/pose",
    "/gps",
)

_HEARTBEAT_ID = 0


# ============================================================================================
# Telemetry replay
# ============================================================================================


@dataclass(frozen=True)
class ReplayMessage:
    """One recorded outbound frame: simulated time [us], link name ("all" or a link id), bytes."""

    now_us: int
    link: str
    msg_id: int
    raw: bytes


def iter_outbound(path: str | Path, include_replies: bool = False) -> Iterator[ReplayMessage]:
    """The ``/mavlink/out`` frames of a log, in order, read as they are needed (streaming:
    memory independent of the log's size).

    ``include_replies`` False keeps the frames sent to every link (``link == "all"``); True keeps
    the replies to single clients too. Unreadable entries of a damaged log are skipped. Raises
    :class:`cvpp_sitl.logs.logtools.LogError` if the file is not an MCAP file.
    """
    stream = lt.LogStream(path, ["/mavlink/out"], attachment_data=False)
    for _cid, t, data in stream.messages():
        try:
            value = json.loads(data)
        except (ValueError, RecursionError):
            continue
        if not isinstance(value, dict) or "raw" not in value:
            continue
        link = str(value.get("link", "all"))
        if not include_replies and link != "all":
            continue
        try:
            raw = base64.b64decode(value["raw"], validate=True)
            msg_id = int(value.get("msg_id", -1))
        except (ValueError, TypeError):
            continue
        yield ReplayMessage(t // 1000, link, msg_id, raw)


def outbound_summary(path: str | Path, include_replies: bool = False) -> tuple[int, int, int]:
    """(frames, first and last simulated time [us]) of :func:`iter_outbound`, in one streaming
    pass; LogError if there is nothing to replay."""
    n, first, last = 0, 0, 0
    for m in iter_outbound(path, include_replies):
        if n == 0:
            first = m.now_us
        last = m.now_us
        n += 1
    if not n:
        raise lt.LogError(f"{path} holds no outbound MAVLink (/mavlink/out) to replay")
    return n, first, last


def outbound_messages(path: str | Path, include_replies: bool = False) -> list[ReplayMessage]:
    """:func:`iter_outbound` as a list (in memory); LogError if it is empty."""
    out = list(iter_outbound(path, include_replies))
    if not out:
        raise lt.LogError(f"{path} holds no outbound MAVLink (/mavlink/out) to replay")
    return out


def _crc_extra(msg_id: int) -> int | None:
    cls = mav.mavlink_map.get(msg_id)
    return None if cls is None else cls.crc_extra


def with_sequence(raw: bytes, seq: int) -> bytes:
    """``raw`` (one MAVLink 1 or 2 frame) with sequence number ``seq`` and its CRC recomputed.

    Frames that cannot be rewritten (unknown message id, signed, not a whole frame) come back
    unchanged.
    """
    if len(raw) >= 12 and raw[0] == 0xFD:  # MAVLink 2: magic len incompat compat seq sys comp id3
        header, seq_at, msg_id = 10, 4, raw[7] | raw[8] << 8 | raw[9] << 16
        if raw[2] & 0x01:  # signed: the signature covers the sequence number
            return raw
    elif len(raw) >= 8 and raw[0] == 0xFE:  # MAVLink 1: magic len seq sys comp id
        header, seq_at, msg_id = 6, 2, raw[5]
    else:
        return raw
    end = header + raw[1]
    extra = _crc_extra(msg_id)
    if extra is None or len(raw) < end + 2:
        return raw
    frame = bytearray(raw)
    frame[seq_at] = seq & 0xFF
    crc = x25crc(bytes(frame[1:end]))
    crc.accumulate(bytes([extra]))
    frame[end : end + 2] = struct.pack("<H", crc.crc)
    return bytes(frame)


@dataclass
class ReplayStats:
    """What a telemetry replay did. Times are simulated [s] (of the log)."""

    messages: int = 0  # frames in the replay
    sent: int = 0  # frames sent (to every link)
    heartbeats_added: int = 0  # repeated HEARTBEATs, for clients at slow speedups
    datagrams_ignored: int = 0  # what clients sent
    start_s: float = 0.0
    end_s: float = 0.0  # simulated time of the last frame sent
    stopped: bool = False  # ended by a signal or request_stop(), not by the end of the log
    overruns: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "messages": self.messages,
            "sent": self.sent,
            "heartbeats_added": self.heartbeats_added,
            "datagrams_ignored": self.datagrams_ignored,
            "start_s": self.start_s,
            "end_s": self.end_s,
            "stopped": self.stopped,
            "pacing_overruns": self.overruns,
        }


class TelemetryReplay:
    """Send recorded frames over MAVLink links at ``speedup`` x the recorded simulated time.

    Lifecycle: construct -> :meth:`open` (binds the sockets; :meth:`bound_links` then gives the
    ports) -> :meth:`run` (until the end of the log, a stop signal or :meth:`request_stop`;
    closes the sockets). ``speedup`` 0 sends as fast as possible. ``heartbeat_period_s`` is the
    wall-clock period of the repeated HEARTBEAT.
    """

    def __init__(
        self,
        messages: Iterable[ReplayMessage],
        links: Sequence[str],
        speedup: float = 1.0,
        *,
        resequence: bool = True,
        heartbeat_period_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not links:
            raise ValueError("at least one --link is needed")
        it = iter(messages)
        first = next(it, None)
        if first is None:
            raise ValueError("nothing to replay: no messages")
        self._first = first
        self._rest = it  # consumed by run(): a log's frames are read as they are sent
        self.links = tuple(links)
        self.pacer = Pacer(speedup, clock=clock)  # ValueError for a bad speedup
        self.resequence = resequence
        self.heartbeat_period_s = heartbeat_period_s
        self.clock = clock
        self.transport: Transport | None = None
        self.stop_requested = False
        self.stats = ReplayStats()
        self._seq = 0
        self._last_heartbeat: bytes | None = None
        self._last_heartbeat_wall = -math.inf
        self._next_poll = -math.inf

    def open(self) -> None:
        """Open the sockets (OSError naming the URL if one cannot be opened)."""
        self.transport = Transport(self.links)

    def bound_links(self) -> list[str]:
        """The link URLs with the ports actually bound (after :meth:`open`)."""
        return list(self.links) if self.transport is None else self.transport.bound_urls()

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None

    def request_stop(self, *_args: object) -> None:
        self.stop_requested = True

    def run(self, install_signals: bool = True) -> ReplayStats:
        """Replay everything (or until stopped); returns the statistics."""
        if self.transport is None:
            self.open()
        old = {}
        if install_signals:
            for sig in STOP_SIGNALS:
                old[sig] = signal.signal(sig, self.request_stop)
        st = self.stats
        try:
            st.start_s = self._first.now_us * 1e-6
            self.pacer.start(self._first.now_us)
            for m in itertools.chain((self._first,), self._rest):
                st.messages += 1
                if self.stop_requested:
                    break
                self.pacer.wait(m.now_us, self._wait)
                if self.stop_requested:
                    break
                self._send(m.raw)
                st.end_s = m.now_us * 1e-6
                if self.clock() >= self._next_poll:  # a busy replay never waits: still accept
                    self._poll_clients()  # TCP clients and learn udpin peers
                if m.msg_id == _HEARTBEAT_ID:
                    self._last_heartbeat = m.raw
                    self._last_heartbeat_wall = self.clock()
            st.stopped = self.stop_requested
        finally:
            st.overruns = self.pacer.stats.overruns
            try:
                self.close()  # a stop asked for again meanwhile is the same stop
            finally:
                for sig, handler in old.items():
                    signal.signal(sig, handler)
        return st

    def _send(self, raw: bytes) -> None:
        if self.resequence:
            raw = with_sequence(raw, self._seq)
            self._seq = (self._seq + 1) % 256
        self.transport.send(None, raw)
        self.stats.sent += 1

    def _poll_clients(self) -> None:
        """Read (and ignore) what clients sent; accepts TCP clients, learns udpin peers."""
        self.stats.datagrams_ignored += len(self.transport.recv_all())
        self._next_poll = self.clock() + 0.05

    def _wait(self, timeout_s: float) -> None:
        """Spend up to ``timeout_s`` waiting: drop what clients send, keep heartbeats going."""
        now = self.clock()
        due_hb = self._last_heartbeat_wall + self.heartbeat_period_s
        timeout_s = max(0.0, min(timeout_s, 0.2, due_hb - now))  # 0.2 s: notice signals soon
        try:
            readable, _, _ = select.select(self.transport.fileno_list(), [], [], timeout_s)
        except InterruptedError:
            readable = []
        if readable:
            self._poll_clients()
        now = self.clock()
        if self._last_heartbeat is not None and now >= due_hb:
            self._send(self._last_heartbeat)
            self.stats.heartbeats_added += 1
            self._last_heartbeat_wall = now


# ============================================================================================
# Comparison of two logs
# ============================================================================================


@dataclass(frozen=True)
class Divergence:
    """Where two message streams first differ.

    ``index`` is the 0-based message index within the topic, ``now_us`` its simulated time,
    ``field`` the first differing field (``pos_enu_m[2]``), ``"log_time"`` (the message times
    differ) or ``"message count"`` (one stream is a prefix of the other; the values are then
    the counts).
    """

    index: int
    now_us: int
    field: str
    original: Any
    other: Any

    def to_dict(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "t_s": self.now_us * 1e-6,
            "now_us": self.now_us,
            "field": self.field,
            "original": _jsonable(self.original),
            "other": _jsonable(self.other),
        }


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)
    if isinstance(v, bytes):
        return v.hex()
    if isinstance(v, tuple):
        return [_jsonable(x) for x in v]
    return v


@dataclass(frozen=True)
class TopicComparison:
    """One topic of two logs, compared message by message (log time and data bytes)."""

    topic: str
    original_count: int
    other_count: int
    divergence: Divergence | None

    @property
    def identical(self) -> bool:
        return self.divergence is None

    def to_dict(self) -> dict[str, Any]:
        return {
            "topic": self.topic,
            "identical": self.identical,
            "original_messages": self.original_count,
            "other_messages": self.other_count,
            "divergence": None if self.divergence is None else self.divergence.to_dict(),
        }

    def describe(self, names: tuple[str, str] = ("original", "resimulated")) -> str:
        if self.divergence is None:
            return f"{self.topic}: identical ({self.original_count} messages)"
        d = self.divergence
        if d.field == "message count":
            return (
                f"{self.topic}: the first {d.index} messages are identical, then the "
                f"{names[0]} has {d.original} messages and the {names[1]} {d.other} "
                f"(at t = {d.now_us * 1e-6:.6f} s)"
            )
        return (
            f"{self.topic}: diverges at message {d.index}, t = {d.now_us * 1e-6:.6f} s: "
            f"{d.field} = {_short(d.original)} ({names[0]}) vs {_short(d.other)} ({names[1]})"
        )


def _short(v: Any, limit: int = 160) -> str:
    text = repr(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _flat(decoded: dict[str, Any]) -> list[tuple[str, Any]]:
    out = []
    for name, value in decoded.items():
        if isinstance(value, tuple | list):
            out.extend((f"{name}[{i}]", v) for i, v in enumerate(value))
        else:
            out.append((name, value))
    return out


def _first_field(log_a: lt.Log, cid_a: int, a: bytes, log_b: lt.Log, cid_b: int, b: bytes):
    """(field, value in a, value in b) of the first difference between two message payloads."""
    da, db = log_a.decode(cid_a, a), log_b.decode(cid_b, b)
    if isinstance(da, dict) and isinstance(db, dict):
        fa = _flat(da) if not _is_json(log_a, cid_a) else list(da.items())
        fb = dict(_flat(db) if not _is_json(log_b, cid_b) else list(db.items()))
        for name, va in fa:
            if name not in fb:
                return name, va, None
            if repr(va) != repr(fb[name]):  # repr: tells -0.0 from 0.0, equal for NaN
                return name, va, fb[name]
        for name in fb:
            if name not in da:
                return name, None, fb[name]
    for i, (x, y) in enumerate(zip(a, b, strict=False)):
        if x != y:
            return f"byte {i}", x, y
    return "length", len(a), len(b)


def _is_json(log: lt.Log, cid: int) -> bool:
    return log.scan.channels[cid].message_encoding == "json"


class _TopicRows:
    """One topic's ``(log_time_ns, data)`` of a log, in file order: from a :class:`~logtools.Log`
    in memory, or streamed from a path (then the counts are known once it is exhausted)."""

    def __init__(self, source: str | Path | lt.Log, topic: str) -> None:
        self.count = 0
        if isinstance(source, lt.Log):
            self.log = source
            cid = source.scan.topic_channels().get(topic)
            rows = source.rows(cid) if cid is not None else []
            self.cid = cid
            self._rows: Iterator = iter(rows)
        else:
            self._stream = lt.LogStream(source, [topic], attachment_data=False)
            self.log = lt.Log(self._stream.scan)  # decoders fill in as channels are read
            self.cid = None
            self._rows = ((t, d) for _cid, t, d in self._stream.messages())

    def __iter__(self):
        for row in self._rows:
            self.count += 1
            yield row

    def exhaust(self) -> None:
        for _ in self:
            pass

    def decode_ids(self, topic: str) -> int | None:
        if self.cid is None:
            self.log = lt.Log(self.log.scan)  # the channels read so far
            self.cid = self.log.scan.topic_channels().get(topic)
        return self.cid


def _compare_topic(a_src, b_src, topic: str) -> TopicComparison:
    a, b = _TopicRows(a_src, topic), _TopicRows(b_src, topic)
    ia, ib = iter(a), iter(b)
    i = 0
    while True:
        ra, rb = next(ia, None), next(ib, None)
        if ra is None or rb is None:
            if ra is None and rb is None:
                return TopicComparison(topic, a.count, b.count, None)
            longer_t = (ra or rb)[0]
            a.exhaust()
            b.exhaust()
            return TopicComparison(
                topic, a.count, b.count,
                Divergence(i, longer_t // 1000, "message count", a.count, b.count))
        (ta, da), (tb, db) = ra, rb
        if ta != tb or da != db:
            if ta != tb:
                div = Divergence(i, min(ta, tb) // 1000, "log_time", ta // 1000, tb // 1000)
            else:
                cid_a, cid_b = a.decode_ids(topic), b.decode_ids(topic)  # (re)build decoders
                name, va, vb = _first_field(a.log, cid_a, da, b.log, cid_b, db)
                div = Divergence(i, ta // 1000, name, va, vb)
            a.exhaust()
            b.exhaust()
            return TopicComparison(topic, a.count, b.count, div)
        i += 1


def compare_logs(
    original: str | Path | lt.Log,
    other: str | Path | lt.Log,
    topics: Iterable[str] = ("/plant/state",),
) -> list[TopicComparison]:
    """Compare ``topics`` of two logs message by message (log time and data bytes, in order).

    A topic missing from a log counts as an empty stream. Paths are streamed, one pass per
    topic (memory independent of the logs' size); :class:`~logtools.Log` objects are read from
    memory.
    """
    return [_compare_topic(original, other, t) for t in topics]


# ============================================================================================
# Resimulation
# ============================================================================================


@dataclass
class ResimResult:
    """Outcome of :func:`resimulate`. ``identical`` when every compared topic is identical."""

    path: Path
    comparisons: list[TopicComparison]
    inbound_messages: int = 0  # /mavlink/in messages fed
    late_inbound: int = 0  # fed later than their recorded time (not on a control period start)
    sim_time_s: float = 0.0  # simulated time the resimulation reached
    wall_s: float = 0.0
    original_complete: bool = True  # the original file was closed cleanly
    log_version: str = ""
    out_path: Path | None = None  # the resimulated log, when kept
    notes: list[str] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return all(c.identical for c in self.comparisons)

    def to_dict(self) -> dict[str, Any]:
        first = self.comparisons[0]
        return {
            "log": str(self.path),
            "identical": self.identical,
            "topic": first.topic,
            "messages": first.original_count,
            "divergence": None if first.divergence is None else first.divergence.to_dict(),
            "topics": {c.topic: c.to_dict() for c in self.comparisons},
            "inbound_messages": self.inbound_messages,
            "late_inbound_messages": self.late_inbound,
            "sim_time_s": self.sim_time_s,
            "wall_s": self.wall_s,
            "realtime_factor": self.sim_time_s / self.wall_s if self.wall_s > 0 else None,
            "original_complete": self.original_complete,
            "log_version": self.log_version,
            "version": __version__,
            "resimulated_log": None if self.out_path is None else str(self.out_path),
            "notes": list(self.notes),
        }

    def describe(self) -> str:
        lines = [c.describe() for c in self.comparisons]
        if len(self.comparisons) == 1 and self.identical:
            lines = [f"identical ({self.comparisons[0].original_count} messages)"]
        lines.append(
            f"resimulated {self.sim_time_s:.3f} s with {self.inbound_messages} inbound MAVLink "
            f"messages in {self.wall_s:.1f} s"
        )
        lines.extend(f"note: {n}" for n in self.notes)
        return "\n".join(lines)


def meta_record(scan: lt.Scan, name: str) -> dict[str, str] | None:
    """The last metadata record called ``name`` of a scanned log, or None."""
    found = [data for n, data in scan.metadata if n == name]
    return found[-1] if found else None


_meta = meta_record


def run_config_from_metadata(meta: dict[str, str]):
    """A :class:`~cvpp_sitl.sim.runtime.RunConfig` from the ``run_config`` metadata record.

    Keeps the recorded links (a resimulation opens no socket), the mission file path as
    recorded (the caller replaces it by the recorded text) and no parameter overrides (the
    caller sets the recorded initial values). ValueError naming the key if one is unreadable.
    """
    from cvpp_sitl.model.frames import Home
    from cvpp_sitl.model.params import FaultSpec, ModelMismatch
    from cvpp_sitl.sim.runtime import DEFAULT_LINKS, RunConfig

    def get(key: str, conv, default=None):
        text = meta.get(key, "")
        if text == "":
            return default
        try:
            return conv(text)
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"run_config metadata: {key} = {text!r} is unreadable ({err})"
            ) from None

    def home(text: str) -> Home:
        lat, lon, alt = (float(v) for v in text.split(","))
        return Home(lat, lon, alt)

    def omega0(text: str) -> float | str:
        return "auto" if text == "auto" else float(text)

    def mismatch(text: str) -> ModelMismatch:
        return ModelMismatch(**{k: float(v) for k, v in
                                (item.split("=") for item in text.split(","))})

    prop = get("stuck_prop", int)
    fault = None if prop is None else FaultSpec(prop, get("stuck_angle_rad", float),
                                                 meta.get("fault_kind") or None)  # issue 9
    links = tuple(u for u in meta.get("links", "").split(",") if u) or DEFAULT_LINKS
    return RunConfig(
        links=links,
        speedup=get("speedup", float, 1.0),
        seed=get("seed", int, 0),
        home=get("home", home) or RunConfig().home,
        fault=fault,
        omega0=get("omega0", omega0),
        duration_s=get("duration_s", float),
        params_file=meta.get("params_file") or None,
        sysid=get("sysid", int, 1),
        telemetry_hz=get("telemetry_hz", int, 50),
        command_line=tuple(meta.get("command_line", "").split()),
        mission=meta.get("mission") or None,
        auto_start_s=get("auto_start_s", float),
        fault_knowledge=meta.get("fault_knowledge") or None,  # issue 9
        mismatch=get("mismatch", mismatch, ModelMismatch()),
    )


def _first_pass(path: Path) -> tuple[lt.Scan, dict | None]:
    """(the scan of ``path``: metadata, counts, time ranges; the initial parameters), in one
    streaming pass that keeps nothing but /params."""
    stream = lt.LogStream(path, ["/params"], attachment_data=False)
    initial = None
    for _cid, _t, data in stream.messages():
        if initial is not None:
            continue
        try:
            v = json.loads(data)
        except (ValueError, RecursionError):
            continue
        if isinstance(v, dict) and v.get("event") == "initial" and isinstance(
                v.get("values"), dict):
            initial = v["values"]
    return stream.scan, initial


#: A resimulation steps at most this many physics steps per recorded /plant/state message, and
#: this many besides: a log whose last state time does not fit its number of states (a state at
#: t = 1e18 ns once made `replay --resimulate` run for ever) is refused, not run.
_STEPS_PER_STATE, _STEPS_SLACK = 1.01, 1000


def end_of_topic(scan: lt.Scan, topic: str, path: Path, steps_per_state: int = 1) -> int:
    """The simulated time [us] of the last ``topic`` message, checked against the number of
    /plant/state messages (one per 1 ms physics step, or per ``steps_per_state`` steps in a
    decimated log, LOG_FILE_RATEMAX): bounded work for any log."""
    channels = scan.topic_channels()
    cid = channels.get(topic)
    if cid is None or not scan.counts.get(cid):
        raise lt.LogError(f"{path} has no {topic} messages to compare")
    end_us = scan.time_range_ns[cid][1] // 1000
    state = channels.get("/plant/state")
    n_state = scan.counts.get(state, 0) if state is not None else 0
    bound_us = (n_state * steps_per_state * _STEPS_PER_STATE + _STEPS_SLACK) * 1000
    if end_us > bound_us:
        raise lt.LogError(
            f"{path}: its last {topic} message is at {end_us * 1e-6:.6g} s but it holds "
            f"{n_state} /plant/state messages (one per millisecond): a damaged or crafted log, "
            "not resimulated")
    return end_us


def log_steps_per_state(params: dict) -> int:
    """Physics steps per recorded /plant/state message under the parameters' LOG_FILE_RATEMAX
    (issue 14's decimated log; at most 1000, the 1 Hz floor of SimVehicle.set_log_rate)."""
    try:
        hz = float(params.get("LOG_FILE_RATEMAX", 0.0) or 0.0)
    except (TypeError, ValueError):
        return 1
    if not (math.isfinite(hz) and hz > 0.0):
        return 1
    return max(1, min(1000, math.ceil(1000.0 / max(hz, 1.0))))


class _Inbound:
    """The recorded /mavlink/in messages up to ``end_us``, streamed: (now_us, raw, link)."""

    def __init__(self, path: Path, end_us: int) -> None:
        self.path, self.end_us = path, end_us
        self.beyond = 0

    def __iter__(self):
        for _cid, t, data in lt.LogStream(self.path, ["/mavlink/in"],
                                          attachment_data=False).messages():
            now_us = t // 1000
            try:
                v = json.loads(data)
                raw = base64.b64decode(v["raw"], validate=True)
                link = int(v["link"])
            except (KeyError, TypeError, ValueError, RecursionError):
                raise lt.LogError(
                    f"{self.path}: unreadable /mavlink/in message at {now_us * 1e-6:.6f} s"
                ) from None
            if now_us > self.end_us:
                self.beyond += 1
                continue
            yield now_us, raw, link


def _inbound(path: Path, end_us: int) -> _Inbound:
    return _Inbound(path, end_us)


def resimulate(
    path: str | Path,
    *,
    topics: Sequence[str] = ("/plant/state",),
    out_path: str | Path | None = None,
) -> ResimResult:
    """Re-run the simulation of ``path`` from its recorded inputs and compare ``topics``.

    See the module docstring. ``out_path`` keeps the resimulated log there (default: a
    temporary file, deleted). Raises :class:`cvpp_sitl.logs.logtools.LogError` (a ValueError) for a
    file that is not a ``cvpp-sitl run`` log with what a resimulation needs.
    """
    from dataclasses import replace

    from cvpp_sitl.autopilot.paramstore import ParamStore
    from cvpp_sitl.sim.runtime import Runtime

    from .recorder import Recorder

    path = Path(path)
    topics = list(topics)
    if not topics:
        raise ValueError("compare at least one topic")
    if out_path is not None and Path(out_path).exists():
        raise lt.LogError(f"{out_path} exists: logs are never overwritten; choose a new --out")
    scan, initial = _first_pass(path)
    meta = _meta(scan, "run_config")
    if meta is None:
        raise lt.LogError(
            f"{path} has no run_config metadata: only logs of `cvpp-sitl run` can be resimulated"
            " here (a `cvpp-sitl fly` log is resimulated by `cvpp-sitl replay --resimulate`)"
        )
    if initial is None:
        raise lt.LogError(f"{path} has no initial parameters (first /params message)")
    end_us = end_of_topic(scan, topics[0], path, log_steps_per_state(initial))
    inbound = _inbound(path, end_us)

    result = ResimResult(path=path, comparisons=[], original_complete=scan.complete)
    result.log_version = (_meta(scan, "cvpp_sitl") or {}).get("cvpp_sitl_version", "")
    if result.log_version and result.log_version != __version__:
        result.notes.append(
            f"log written by cvpp-sitl {result.log_version}, resimulated with {__version__}"
        )
    if not scan.complete:
        result.notes.append(
            f"the original log is incomplete ({scan.problem}); compared up to its last message"
        )
    config = run_config_from_metadata(meta)
    wall0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cvpp-resim-") as tmp:
        changes: dict[str, Any] = {"speedup": 0.0, "duration_s": None, "params": dict(initial)}
        if config.mission is not None:
            mission_file = Path(tmp) / (Path(config.mission).name or "mission.plan")
            mission_file.write_text(meta.get("mission_text", ""), encoding="utf-8")
            changes["mission"] = str(mission_file)
        if config.params_file is not None:
            params_file = Path(tmp) / "params.parm"
            store = ParamStore()
            for name, value in initial.items():
                store.set(name, value)
            store.save(params_file)
            changes["params_file"] = str(params_file)
            result.notes.append(
                "the parameter file was replaced by a temporary copy of the initial parameters"
            )
        config = replace(config, **changes)
        out = Path(out_path) if out_path is not None else Path(tmp) / "resim.mcap"
        recorder = Recorder(out, metadata={"command": "replay --resimulate", "source": str(path)})
        try:
            runtime = Runtime(config, recorder=recorder, clock=lambda: 0.0)
        except ValueError as err:
            recorder.close()
            raise lt.LogError(f"{path}: cannot rebuild the run: {err}") from None
        try:
            restored = runtime.params.as_dict()
            off = [n for n, v in initial.items() if n in restored and restored[n] != v]
            if off:
                result.notes.append("parameters not restored exactly: " + ", ".join(off[:10]))
            # as Runtime.run() does before its loop
            runtime.endpoint.heartbeat()
            runtime.endpoint.flush()
            for now_us, raw, link in inbound:
                while runtime.vehicle.now_us < now_us:
                    runtime.step()
                if runtime.vehicle.now_us != now_us:
                    result.late_inbound += 1
                runtime.feed(raw, link)
                result.inbound_messages += 1
            while runtime.vehicle.now_us < end_us:
                runtime.step()
            if inbound.beyond:
                result.notes.append(f"{inbound.beyond} inbound messages after the last "
                                    f"{topics[0]} message were not fed")
            result.sim_time_s = runtime.vehicle.now_us * 1e-6
        finally:
            runtime.close()
        result.wall_s = time.perf_counter() - wall0
        if recorder.error:
            raise lt.LogError(f"resimulation log: {recorder.error}")
        if result.late_inbound:
            result.notes.append(
                f"{result.late_inbound} inbound messages have times that are no "
                "control period start; fed at the next one"
            )
        result.comparisons = compare_logs(path, out, topics)
        if out_path is not None:
            result.out_path = out
    return result


def log_kind(path: str | Path) -> str | None:
    """"run" for a `cvpp-sitl run` log (run_config metadata), "fly" for a `cvpp-sitl fly` log,
    else None. LogError if the file is not an MCAP file."""
    scan = lt.LogStream(path, [], attachment_data=False).run()
    if meta_record(scan, "run_config") is not None:
        return "run"
    if meta_record(scan, "fly_config") is not None or (
            meta_record(scan, "cvpp_sitl") or {}).get("command") == "fly":
        return "fly"
    return None


def format_json(obj: Any) -> str:
    """One JSON line (``--json``)."""
    return json.dumps(obj, separators=(", ", ": "), allow_nan=False, default=str)
