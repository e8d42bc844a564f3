"""Flight recorder: writes one MCAP file per run (topic catalogue, schemas, flush policy).

Log time is simulated time: a message written at ``now_us`` gets ``log_time = now_us * 1000`` ns.
The wall-clock start time, package version and the caller's metadata (seed, parameters, command
line) go into an MCAP Metadata record named ``cvpp_sitl``; the mission file goes in as an
attachment. The reader side (info, export, plot, recover) lives in :mod:`cvpp_sitl.logs.logtools`.

Design, and why
---------------
* **Encodings.** High-rate topics (plant state at the physics rate, controller, estimator,
  setpoint, timing, r*) use schema encoding ``ros2msg`` and message encoding ``cdr``: a flat
  struct of fixed-size primitives is a 4-byte CDR header plus one precompiled
  :class:`struct.Struct` call, and Foxglove decodes both natively. The schema text is generated
  from the field table below, so the file describes itself. Low-rate topics (mission, faults,
  parameters, MAVLink traffic, text log, Foxglove poses) use ``json`` with a JSON Schema; the
  poses use Foxglove's well-known JSON schema names (``foxglove.FrameTransform``,
  ``foxglove.PoseInFrame``, ``foxglove.LocationFix``, ``foxglove.Log``) so the 3D, Map and Log
  panels work without plug-ins.
* **Own MCAP encoder.** The ``mcap`` package's ``Writer.add_message`` costs about 5 us per
  message on this machine (a dataclass, a BytesIO record builder, a seek per record), half the
  whole budget. This module writes the same records (MCAP spec, records and opcodes as in
  ``mcap.records``) straight into a ``bytearray``: one ``struct.pack`` that emits the message
  record header, the CDR header and the payload together, plus one list append for the message
  index. The tests read every file back with ``mcap.reader.make_reader`` and check CRCs with
  ``mcap.stream_reader.StreamReader``.
* **Flush policy.** Messages accumulate in the current chunk. The first write at or after
  ``next_flush_us`` closes the chunk (lz4-compressed by default, with message indexes) and hands
  it to the OS with one ``os.write`` on an unbuffered descriptor; ``next_flush_us`` then moves to
  ``now_us + flush_interval_us``. So the file on disk always ends at a record boundary that
  covers everything logged up to less than ``flush_interval_us`` (100 ms) of simulated time ago,
  and a SIGKILL loses at most that (the kernel keeps what ``write`` accepted). A clean
  :meth:`Recorder.close` adds the summary section (schemas, channels, statistics, chunk,
  attachment and metadata indexes) and the footer: a complete, indexed file.
* **No writer thread.** A chunk is roughly 30-60 KB per 100 ms of simulated time; ``os.write``
  of that into the page cache costs some tens of microseconds, amortised well below 1 us per
  message. A background thread does not help under the GIL: while the loop is busy the thread
  gets the interpreter only at the 5 ms switch interval. Measured here: a busy loop handing a
  40 KB chunk every 2 ms of wall time (100 ms of simulated time at 50x) to a writer thread saw
  the queue grow, with a median 0.6 s of wall time (30 s simulated) between hand-off and write,
  which breaks the 100 ms crash guarantee. The loop therefore never waits on the disk itself,
  only on the kernel's page cache.
* **Failure.** Any ``OSError`` (unwritable path, full disk, I/O error) logs one warning on the
  ``cvpp_sitl.recorder`` logger, sets :attr:`Recorder.error`, and turns every later call into a
  no-op: the vehicle keeps flying, recording just stops. Programming errors (a value tuple of the
  wrong length, an unknown topic) raise ``ValueError`` with a sentence.

The recorder is single-threaded: call it from the loop thread only.
"""

from __future__ import annotations

import base64
import datetime as _dt
import errno
import functools
import itertools
import json
import logging
import math
import os
import struct
import tempfile
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cvpp_sitl import __version__

from .tlog import TlogWriter, tlog_path_for

_log = logging.getLogger("cvpp_sitl.recorder")

# --------------------------------------------------------------------------------------------
# Topic catalogue
# --------------------------------------------------------------------------------------------

#: ros2msg primitive -> (struct code, size in bytes). CDR aligns each primitive to its size.
PRIMITIVES: dict[str, tuple[str, int]] = {
    "bool": ("?", 1),
    "int8": ("b", 1),
    "uint8": ("B", 1),
    "int16": ("h", 2),
    "uint16": ("H", 2),
    "int32": ("i", 4),
    "uint32": ("I", 4),
    "int64": ("q", 8),
    "uint64": ("Q", 8),
    "float32": ("f", 4),
    "float64": ("d", 8),
}
_INTEGER_TYPES = frozenset(k for k in PRIMITIVES if "int" in k)


@dataclass(frozen=True)
class Field:
    """One field of a flat CDR topic: a primitive or a fixed-size array of ``count`` primitives.

    ``count == 1`` is a scalar. ``doc`` (units, frame) becomes a comment in the schema text.
    """

    name: str
    type: str
    count: int = 1
    doc: str = ""

    def __post_init__(self) -> None:
        if self.type not in PRIMITIVES:
            raise ValueError(f"field {self.name!r}: unknown type {self.type!r}")
        if self.count < 1:
            raise ValueError(f"field {self.name!r}: count must be >= 1, got {self.count}")


@dataclass(frozen=True)
class TopicSpec:
    """A topic: its name, schema name, encoding and either CDR fields or a JSON Schema."""

    name: str
    schema_name: str
    encoding: str  # "cdr" or "json"
    doc: str
    fields: tuple[Field, ...] = ()
    json_schema: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        if self.encoding == "cdr":
            if not self.fields or self.json_schema is not None:
                raise ValueError(f"topic {self.name}: a cdr topic needs fields and no JSON schema")
        elif self.encoding == "json":
            if self.fields or self.json_schema is None:
                raise ValueError(f"topic {self.name}: a json topic needs a JSON schema, no fields")
        else:
            raise ValueError(f"topic {self.name}: encoding must be 'cdr' or 'json'")

    @functools.cached_property
    def flat_names(self) -> tuple[str, ...]:
        """Names of the scalars a CDR value tuple holds, in order (``pos_enu_m[0]``, ...)."""
        out: list[str] = []
        for f in self.fields:
            out.extend([f.name] if f.count == 1 else [f"{f.name}[{i}]" for i in range(f.count)])
        return tuple(out)

    @functools.cached_property
    def int_positions(self) -> tuple[int, ...]:
        """Indices of the integer-typed scalars in a CDR value tuple."""
        out, i = [], 0
        for f in self.fields:
            if f.type in _INTEGER_TYPES:
                out.extend(range(i, i + f.count))
            i += f.count
        return tuple(out)

    @functools.cached_property
    def layout(self) -> CdrLayout:
        """CDR layout of the payload (after the 4-byte encapsulation header)."""
        return cdr_layout(self.fields)

    def schema_bytes(self) -> bytes:
        """The schema record's data: ros2msg text for CDR topics, JSON Schema for JSON ones."""
        if self.encoding == "json":
            return json.dumps(self.json_schema, separators=(",", ":")).encode()
        lines = [f"# {self.name}: {self.doc}", ""]
        for f in self.fields:
            if f.doc:
                lines.append(f"# {f.doc}")
            lines.append(f"{f.type}{'' if f.count == 1 else f'[{f.count}]'} {f.name}")
        return ("\n".join(lines) + "\n").encode()

    @property
    def schema_encoding(self) -> str:
        return "ros2msg" if self.encoding == "cdr" else "jsonschema"


@dataclass(frozen=True)
class CdrLayout:
    """Byte layout of a flat CDR struct: struct format (no header), size, per-field offsets."""

    fmt: str  # little-endian struct format, explicit 'x' padding
    size: int
    offsets: tuple[int, ...]


def cdr_layout(fields: Sequence[Field]) -> CdrLayout:
    """Lay out ``fields`` as CDR (little endian, each primitive aligned to its own size,
    alignment counted from the end of the 4-byte encapsulation header)."""
    fmt, offset, offsets = "", 0, []
    for f in fields:
        code, size = PRIMITIVES[f.type]
        pad = -offset % size
        if pad:
            fmt += f"{pad}x"
        offset += pad
        offsets.append(offset)
        fmt += f"{f.count}{code}"
        offset += size * f.count
    return CdrLayout(fmt="<" + fmt, size=offset, offsets=tuple(offsets))


def _cdr(name: str, schema: str, doc: str, *fields: tuple) -> TopicSpec:
    return TopicSpec(name, f"cvpp_sitl/msg/{schema}", "cdr", doc, tuple(Field(*f) for f in fields))


def _obj(props: dict[str, Any], required: Sequence[str] = (), extra: bool = False) -> dict:
    return {
        "type": "object",
        "properties": props,
        "required": list(required),
        "additionalProperties": extra,
    }


_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_TIME = _obj({"sec": _INT, "nsec": _INT}, ["sec", "nsec"])
_VEC3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM}, ["x", "y", "z"])
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}, ["x", "y", "z", "w"])
_MAVLINK = _obj(
    {
        "link": {**_STR, "description": "link name (the URL it came from or went to)"},
        "msg_id": {**_INT, "description": "MAVLink message id, -1 if the bytes do not parse"},
        "name": {**_STR, "description": "message name, empty if undecoded"},
        "sysid": _INT,
        "compid": _INT,
        "seq": _INT,
        "len": {**_INT, "description": "length of raw in bytes"},
        "raw": {**_STR, "contentEncoding": "base64", "description": "the bytes on the wire"},
        "fields": {"type": "object", "description": "decoded fields (pymavlink to_dict)"},
    },
    ["link", "msg_id", "name", "len", "raw", "fields"],
)


def _json(name: str, schema_name: str, doc: str, schema: dict) -> TopicSpec:
    schema = {"title": schema_name, "description": doc, **schema}
    return TopicSpec(name, schema_name, "json", doc, json_schema=schema)


#: Every topic the recorder knows, in one table. Add a field or a topic here; nothing else in
#: this module needs to change (the reader decodes CDR topics from the schema text in the file).
CATALOGUE: dict[str, TopicSpec] = {
    t.name: t
    for t in (
        _cdr(
            "/plant/state",
            "PlantState",
            "plant and actuator state every physics step; world ENU (x East, y North, z Up, the "
            "paper's frame), body FLU",
            ("pos_enu_m", "float64", 3, "position, world ENU [m]"),
            ("vel_enu_m_s", "float64", 3, "velocity, world ENU [m/s]"),
            ("quat_wxyz", "float64", 4, "attitude quaternion body FLU -> world ENU, w x y z"),
            ("euler_rad", "float64", 3, "roll phi, pitch theta, yaw psi, R = Rz Ry Rx [rad]"),
            ("rates_body_rad_s", "float64", 3, "body rates p q r, FLU [rad/s]"),
            ("pitch_rad", "float64", 4, "actual blade pitch of propellers 1..4 [rad]"),
            ("omega0_rad_s", "float64", 1, "actual common (central motor) spin rate [rad/s]"),
            ("stuck_angle_rad", "float64", 1, "pitch the stuck propeller is held at [rad]"),
            ("on_ground", "bool", 1, "resting on the ground"),
            ("stuck_prop", "uint8", 1, "stuck propeller 1..4, 0 = healthy"),
        ),
        _cdr(
            "/controller/output",
            "ControllerOutput",
            "onboard controller output every control step",
            ("pitch_cmd_rad", "float64", 4, "commanded blade pitch of propellers 1..4 [rad]"),
            ("omega0_cmd_rad_s", "float64", 1, "commanded common spin rate [rad/s]"),
            ("u_cmd", "float64", 4, "virtual inputs u1 thrust [N], u2 u3 u4 torques [N m]"),
            ("tracking_error_enu_m", "float64", 3, "setpoint minus estimated position [m]"),
            ("law", "uint8", 1, "active law: 0 healthy, 1 stuck-propeller fault"),
        ),
        _cdr(
            "/estimator/state",
            "EstimatorState",
            "state estimate the controller uses, every control step",
            ("pos_enu_m", "float64", 3, "position, world ENU [m]"),
            ("vel_enu_m_s", "float64", 3, "velocity, world ENU [m/s]"),
            ("euler_rad", "float64", 3, "roll, pitch, yaw [rad]"),
            ("rates_body_rad_s", "float64", 3, "body rates p q r, FLU [rad/s]"),
        ),
        _cdr(
            "/setpoint",
            "Setpoint",
            "position setpoint the controller tracks, every control step",
            ("pos_enu_m", "float64", 3, "position setpoint, world ENU [m]"),
            ("vel_ff_enu_m_s", "float64", 3, "velocity feed-forward, world ENU [m/s]"),
            ("yaw_rad", "float64", 1, "yaw setpoint (ignored while a propeller is stuck) [rad]"),
            ("phase", "uint8", 1, "executor phase (autopilot.tracking.PHASE_CODES), 255 none"),
            ("seq", "int32", 1, "mission item the setpoint belongs to, -1 none"),
        ),
        _cdr(  # pilot input and the stick modes' references (issue 12)
            "/pilot",
            "PilotReference",
            "flight mode, the pilot's sticks and what the stick modes fly instead of a position, "
            "every reference step",
            ("custom_mode", "uint8", 1, "ArduCopter flight-mode number"),
            ("ref_mode", "uint8", 1, "controller reference flags: 1 lean, 2 collective"),
            ("lean_enu_rad", "float64", 2, "lean of the thrust axis toward East, North [rad]"),
            ("thrust_to_weight", "float64", 1, "collective / weight (nan: altitude control)"),
            ("sticks", "float64", 4, "right, forward, yaw right (-1..1), throttle (0..1); nan "
                                     "without pilot input"),
            ("rc_present", "bool", 1, "pilot input present"),
            ("radio_failsafe", "bool", 1, "radio failsafe active"),
        ),
        _cdr(
            "/loop/timing",
            "LoopTiming",
            "loop-timing diagnostics (wall clock), at a low rate",
            ("step_wall_us", "float64", 1, "wall time of the last loop iteration [us]"),
            ("lag_us", "float64", 1, "how far the paced loop is behind its deadline [us]"),
            ("realtime_factor", "float64", 1, "simulated over wall time, recent window"),
            ("overruns", "uint32", 1, "missed pacing deadlines so far"),
        ),
        # issue 13: the battery pack (world side, model/battery.py), 10 Hz
        _cdr(
            "/battery",
            "Battery",
            "the simulated pack and its load (true values; telemetry reports the onboard "
            "monitor's readings)",
            ("voltage_v", "float64", 1, "terminal voltage under load [V]"),
            ("current_a", "float64", 1, "current drawn [A]"),
            ("soc_pct", "float64", 1, "true state of charge [%]"),
            ("shaft_power_w", "float64", 1, "central motor shaft power, omega0 times the "
             "rotor drag torques (eq. (4)) [W]"),
            ("electrical_power_w", "float64", 1, "power drawn from the pack [W]"),
            ("depleted", "bool", 1, "the pack is empty: the motor stopped"),
        ),
        _cdr(
            "/analysis/r_star",
            "RStar",
            "predicted self-spin rate r* (eq. (14)) against the measured yaw rate",
            ("r_star_rad_s", "float64", 1, "predicted equilibrium yaw rate r* [rad/s]"),
            ("r_meas_rad_s", "float64", 1, "measured yaw rate r [rad/s]"),
            ("c_rad", "float64", 1, "stuck pitch c [rad]"),
            ("omega0_rad_s", "float64", 1, "common spin rate used for r* [rad/s]"),
        ),
        # --- onboard fault detection (issue 9, control/fdi.py) ---------------------------------
        _cdr(
            "/fdi/residual",
            "FdiResidual",
            "onboard fault detector every control step: belief, residuals, likelihood ratios",
            ("status", "uint8", 1, "0 healthy, 1 suspected, 2 isolated"),
            ("prop", "uint8", 1, "isolated propeller 1..4, 0 = none"),
            ("c_hat_rad", "float64", 1, "estimated stuck angle (nan until isolated) [rad]"),
            ("residual_rad_s2", "float64", 3,
             "unexplained angular acceleration p q r, body FLU [rad/s^2]"),
            ("residual_sigma_rad_s2", "float64", 2,
             "std of the residual p q now: sensor noise + the model error of the manoeuvre"),
            ("llr", "float64", 4, "evidence that propeller 1..4 does not follow its command"),
            ("onset_llr", "float64", 4, "onset regression: propeller 1..4 stuck vs healthy"),
            ("onset_llr_torque", "float64", 2, "onset regression: a torque on p, q instead"),
            ("load_residual_n_m", "float64", 1, "motor load reading minus model, eq. (4) [N m]"),
            ("c_est_rad", "float64", 4, "stuck angle each hypothesis implies [rad]"),
            ("servo_residual", "float64", 4, "servo reading minus model, windowed RMS [sigma]"),
            ("probe_rad", "float64", 1, "pure-yaw probe amplitude applied [rad]"),
        ),
        _json(
            "/fdi/event",
            "cvpp_sitl.FdiEvent",
            "onboard fault detector events: detected, isolated, cleared, recovered, pre-flight",
            _obj({"event": {"enum": ["detected", "isolated", "cleared", "recovered",
                                     "preflight_pass", "preflight_fail"]},
                  "prop": _INT, "angle_rad": _NUM, "t_first_us": _INT, "since_first_s": _NUM,
                  "residual_rad_s2": _NUM, "text": _STR}, ["event"], extra=True),
        ),
        _json(
            "/mission/items",
            "cvpp_sitl.MissionItems",
            "the mission as loaded or uploaded (seq 0 = home, ArduPilot style)",
            _obj(
                {
                    "source": {**_STR, "description": "file path, 'fly' or 'mavlink'"},
                    "link": {**_INT, "description": "the link an upload came on"},
                    "items": {
                        "type": "array",
                        "items": _obj(
                            {"seq": _INT, "command": _INT}, ["seq", "command"], extra=True
                        ),
                    },
                },
                ["items"],
                extra=True,
            ),
        ),
        _json(
            "/montecarlo/trial",
            "cvpp_sitl.MonteCarloTrial",
            "experiment 2: one trial's initial attitude and outcome (cvpp-sitl montecarlo --log)",
            _obj(
                {
                    "trial": _INT,
                    "roll0_rad": _NUM,
                    "pitch0_rad": _NUM,
                    "success": {"type": "boolean"},
                    "final_tilt_rad": _NUM,
                    "final_rate_rad_s": _NUM,
                    "final_distance_m": _NUM,
                },
                ["trial", "roll0_rad", "pitch0_rad", "success"],
            ),
        ),
        _json(
            "/mission/event",
            "cvpp_sitl.MissionEvent",
            "mission executor events (started, item reached, landed, mode change, ...)",
            _obj({"event": _STR, "seq": _INT, "text": _STR}, ["event"], extra=True),
        ),
        _json(
            "/fault",
            "cvpp_sitl.Fault",
            "fault injection and clearing",
            _obj(
                {
                    "event": {"enum": ["inject", "clear"]},
                    "prop": {**_INT, "minimum": 0, "maximum": 4},
                    "angle_rad": _NUM,
                    "source": _STR,
                },
                ["event", "prop"],
                extra=True,
            ),
        ),
        _json(
            "/params",
            "cvpp_sitl.ParamChange",
            "parameters: all values at start ({event: initial, values}), then each change "
            "({event: change|set, name, value}; 'set' names the link of a PARAM_SET)",
            _obj({"event": {"enum": ["initial", "change", "set"]}, "values": {"type": "object"},
                  "name": _STR, "value": _NUM, "link": _INT, "source": _STR}, ["event"],
                 extra=True),
        ),
        _json(
            "/mavlink/in", "cvpp_sitl.MavlinkMessage", "every MAVLink message received", _MAVLINK
        ),
        _json("/mavlink/out", "cvpp_sitl.MavlinkMessage", "every MAVLink message sent", _MAVLINK),
        _json(
            "/log",
            "foxglove.Log",
            "human-readable events for Foxglove's Log panel",
            _obj(
                {
                    "timestamp": _TIME,
                    "level": {"enum": [0, 1, 2, 3, 4, 5]},
                    "message": _STR,
                    "name": _STR,
                    "file": _STR,
                    "line": _INT,
                },
                ["timestamp", "level", "message", "name", "file", "line"],
            ),
        ),
        _json(
            "/tf",
            "foxglove.FrameTransform",
            "vehicle pose as the transform world (ENU) -> base_link (FLU)",
            _obj(
                {
                    "timestamp": _TIME,
                    "parent_frame_id": _STR,
                    "child_frame_id": _STR,
                    "translation": _VEC3,
                    "rotation": _QUAT,
                },
                ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
            ),
        ),
        _json(
            "/pose",
            "foxglove.PoseInFrame",
            "vehicle pose in the world frame (ENU)",
            _obj(
                {
                    "timestamp": _TIME,
                    "frame_id": _STR,
                    "pose": _obj(
                        {"position": _VEC3, "orientation": _QUAT}, ["position", "orientation"]
                    ),
                },
                ["timestamp", "frame_id", "pose"],
            ),
        ),
        _json(
            "/gps",
            "foxglove.LocationFix",
            "vehicle position as WGS-84 latitude, longitude and altitude",
            _obj(
                {
                    "timestamp": _TIME,
                    "frame_id": _STR,
                    "latitude": _NUM,
                    "longitude": _NUM,
                    "altitude": _NUM,
                    "position_covariance": {
                        "type": "array",
                        "items": _NUM,
                        "minItems": 9,
                        "maxItems": 9,
                    },
                    "position_covariance_type": {"enum": [0, 1, 2, 3]},
                },
                [
                    "timestamp",
                    "frame_id",
                    "latitude",
                    "longitude",
                    "altitude",
                    "position_covariance",
                    "position_covariance_type",
                ],
            ),
        ),
    )
}

#: Foxglove Log levels.
LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


def check_message(spec: TopicSpec, value: Any) -> list[str]:
    """Problems with ``value`` as a message of ``spec`` (empty list: fine).

    CDR topics: a flat sequence of ``len(spec.flat_names)`` numbers. JSON topics: checked against
    the topic's JSON Schema (the subset the catalogue uses: type, properties, required,
    additionalProperties, items, enum, minimum, maximum, minItems, maxItems).
    """
    if spec.encoding == "cdr":
        n = len(spec.flat_names)
        try:
            got = len(value)
        except TypeError:
            return [f"{spec.name}: expected a sequence of {n} numbers, got {type(value).__name__}"]
        if got != n:
            return [f"{spec.name}: expected {n} values ({', '.join(spec.flat_names)}), got {got}"]
        return []
    errors: list[str] = []
    _check_json(value, spec.json_schema, spec.name, errors)
    return errors


_JSON_TYPES: dict[str, tuple[type, ...]] = {
    "object": (dict,),
    "array": (list, tuple),
    "string": (str,),
    "integer": (int,),
    "number": (int, float),
    "boolean": (bool,),
    "null": (type(None),),
}


def _check_json(value: Any, schema: Mapping[str, Any], where: str, errors: list[str]) -> None:
    kind = schema.get("type")
    if kind is not None:
        ok = isinstance(value, _JSON_TYPES[kind]) and not (
            kind in ("integer", "number") and isinstance(value, bool)
        )
        if kind == "number" and ok and not math.isfinite(value):
            ok = False
        if not ok:
            errors.append(f"{where}: expected {kind}, got {value!r}")
            return
    if "enum" in schema and value not in schema["enum"]:
        errors.append(f"{where}: {value!r} is not one of {schema['enum']}")
    if "minimum" in schema and value < schema["minimum"]:
        errors.append(f"{where}: {value!r} < minimum {schema['minimum']}")
    if "maximum" in schema and value > schema["maximum"]:
        errors.append(f"{where}: {value!r} > maximum {schema['maximum']}")
    if kind == "object":
        props = schema.get("properties", {})
        for key in schema.get("required", ()):
            if key not in value:
                errors.append(f"{where}: missing required {key!r}")
        for key, item in value.items():
            if key in props:
                _check_json(item, props[key], f"{where}.{key}", errors)
            elif schema.get("additionalProperties", True) is False:
                errors.append(f"{where}: unexpected property {key!r}")
    if kind == "array":
        if len(value) < schema.get("minItems", 0) or len(value) > schema.get("maxItems", 1 << 62):
            errors.append(f"{where}: {len(value)} items outside the allowed count")
        if "items" in schema:
            for i, item in enumerate(value):
                _check_json(item, schema["items"], f"{where}[{i}]", errors)


# --------------------------------------------------------------------------------------------
# MCAP records (spec: https://mcap.dev/spec; opcodes as in mcap.opcode)
# --------------------------------------------------------------------------------------------

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX = 7, 8, 9, 10
OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 11, 12, 13, 14, 15

_MSG_HEADER = struct.Struct("<BQHIQQ")  # opcode, length, channel_id, sequence, log, publish time
_MSG_FIXED = 2 + 4 + 8 + 8
_CDR_LE = 0x00000100  # encapsulation header bytes 00 01 00 00 (CDR, little endian) as "<I"
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _s(text: str) -> bytes:
    raw = text.encode()
    return _U32.pack(len(raw)) + raw


def _map_ss(data: Mapping[str, str]) -> bytes:
    body = b"".join(_s(k) + _s(v) for k, v in data.items())
    return _U32.pack(len(body)) + body


def _compressor(compression: str) -> Callable[[bytes], bytes] | None:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdCompressor(level=1).compress
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.compress
    return None


_COMPRESSION_NAMES = {"zstd": "zstd", "lz4": "lz4", "none": ""}


@dataclass
class _ChunkIndex:
    start_ns: int
    end_ns: int
    offset: int
    length: int
    index_offsets: dict[int, int]
    index_length: int
    compression: str
    compressed_size: int
    uncompressed_size: int

    def record(self) -> bytes:
        offsets = b"".join(struct.pack("<HQ", k, v) for k, v in self.index_offsets.items())
        return _record(
            OP_CHUNK_INDEX,
            struct.pack("<QQQQ", self.start_ns, self.end_ns, self.offset, self.length)
            + _U32.pack(len(offsets))
            + offsets
            + _U64.pack(self.index_length)
            + _s(self.compression)
            + struct.pack("<QQ", self.compressed_size, self.uncompressed_size),
        )


class McapFile:
    """Low-level MCAP writer over an unbuffered file descriptor (used by the recorder and by
    ``log recover``). Raises ``OSError``; the :class:`Recorder` turns those into one warning.

    Messages are appended to :attr:`buf` (the current chunk's records), and each message's
    ``(log_time_ns, offset)`` to its channel's list in :attr:`entries`; :meth:`flush_chunk`
    writes the chunk and clears both *in place* (so callers may keep references to them).

    The file is created, never truncated: an existing regular file at ``path`` is a
    ``FileExistsError`` (an OSError), so a flight log is never overwritten (a device or a pipe
    such as ``/dev/null`` is written to). Memory stays flat however long the run:
    the chunk index records, which the summary needs at the end (one per 100 ms of simulated
    time, 0.6 MB per simulated minute once kept in memory), go to an anonymous temporary file
    beside the log as they are made, and :meth:`finish` streams them into the summary.
    """

    def __init__(self, path: str | os.PathLike, compression: str = "lz4") -> None:
        if compression not in _COMPRESSION_NAMES:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION_NAMES)}")
        self.compression = compression
        self.buf = bytearray()
        self.entries: dict[int, list[tuple[int, int]]] = {}
        self._compressor = _compressor(compression)
        self._pending = bytearray()  # data-section records outside chunks, written at next flush
        self._pos = 0
        self._crc = 0
        self._schemas: dict[int, bytes] = {}
        self._channels: dict[int, bytes] = {}
        self._chunk_count = 0
        self._chunk_index_spill = None  # anonymous temporary file of chunk index records
        self._attachment_index: list[bytes] = []
        self._metadata_index: list[bytes] = []
        self._counts: dict[int, int] = {}
        self._start_ns: int | None = None
        self._end_ns = 0
        self._n_attachments = self._n_metadata = 0
        self._dir = os.path.dirname(os.path.abspath(os.fspath(path)))
        # never truncate an existing file; a device or a pipe (/dev/null, a FIFO) is written
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL
        if os.path.exists(path) and not os.path.isfile(path):
            flags = os.O_WRONLY
            self._dir = tempfile.gettempdir()
        self._fd: int | None = os.open(os.fspath(path), flags, 0o644)
        self._pending += MAGIC
        self._pending += _record(OP_HEADER, _s("") + _s(f"cvpp-sitl/{__version__}"))

    # -- records -------------------------------------------------------------------------------
    def add_schema(self, schema_id: int, name: str, encoding: str, data: bytes) -> None:
        rec = _record(
            OP_SCHEMA, _U16.pack(schema_id) + _s(name) + _s(encoding) + _U32.pack(len(data)) + data
        )
        self._schemas[schema_id] = rec
        self._pending += rec

    def add_channel(
        self,
        channel_id: int,
        schema_id: int,
        topic: str,
        encoding: str,
        metadata: Mapping[str, str] | None = None,
    ) -> None:
        rec = _record(
            OP_CHANNEL,
            struct.pack("<HH", channel_id, schema_id)
            + _s(topic)
            + _s(encoding)
            + _map_ss(metadata or {}),
        )
        self._channels[channel_id] = rec
        self._counts.setdefault(channel_id, 0)
        self.entries.setdefault(channel_id, [])
        self._pending += rec

    def add_message(self, channel_id: int, log_time_ns: int, data: bytes) -> None:
        """Slow-path append of one message to the current chunk."""
        self.entries[channel_id].append((log_time_ns, len(self.buf)))
        self.buf += _MSG_HEADER.pack(
            OP_MESSAGE, _MSG_FIXED + len(data), channel_id, 0, log_time_ns, log_time_ns
        )
        self.buf += data

    def add_attachment(
        self, name: str, media_type: str, data: bytes, log_time_ns: int, create_time_ns: int
    ) -> None:
        self.flush_chunk()
        body = (
            struct.pack("<QQ", log_time_ns, create_time_ns)
            + _s(name)
            + _s(media_type)
            + _U64.pack(len(data))
            + data
        )
        rec = _record(OP_ATTACHMENT, body + _U32.pack(zlib.crc32(body)))
        offset = self._pos + len(self._pending)
        self._attachment_index.append(
            _record(
                OP_ATTACHMENT_INDEX,
                struct.pack("<QQQQQ", offset, len(rec), log_time_ns, create_time_ns, len(data))
                + _s(name)
                + _s(media_type),
            )
        )
        self._n_attachments += 1
        self._pending += rec
        self.flush_chunk()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        self.flush_chunk()
        rec = _record(OP_METADATA, _s(name) + _map_ss(data))
        offset = self._pos + len(self._pending)
        self._metadata_index.append(
            _record(OP_METADATA_INDEX, struct.pack("<QQ", offset, len(rec)) + _s(name))
        )
        self._n_metadata += 1
        self._pending += rec
        self.flush_chunk()

    # -- output --------------------------------------------------------------------------------
    def _write(self, data: bytes | bytearray) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)  # type: ignore[arg-type]
            if n <= 0:
                raise OSError(errno.ENOSPC, "the file accepts no more data")
            view = view[n:]
        self._crc = zlib.crc32(data, self._crc)
        self._pos += len(data)

    def flush_chunk(self) -> None:
        """Close the current chunk (if it has messages) and write it, with its message indexes
        and any pending records, to the file in one ``write``."""
        out = self._pending
        if self.buf:
            out += self._chunk_records()
        if out:
            self._pending = bytearray()
            self._write(out)

    def _chunk_records(self) -> bytes:
        data = bytes(self.buf)
        self.buf.clear()
        per_channel = [(ch, entries) for ch, entries in self.entries.items() if entries]
        for _, entries in per_channel:
            entries.sort()  # linear on the usual, already sorted, list
        start_ns = min(entries[0][0] for _, entries in per_channel)
        end_ns = max(entries[-1][0] for _, entries in per_channel)
        name = _COMPRESSION_NAMES[self.compression]
        packed = self._compressor(data) if self._compressor else data
        chunk = _record(
            OP_CHUNK,
            struct.pack("<QQQI", start_ns, end_ns, len(data), zlib.crc32(data))
            + _s(name)
            + _U64.pack(len(packed))
            + packed,
        )
        chunk_offset = self._pos + len(self._pending)
        index_offsets, parts, rel = {}, [chunk], len(chunk)
        for ch, entries in per_channel:
            n = len(entries)
            rec = _record(
                OP_MESSAGE_INDEX,
                struct.pack(f"<HI{2 * n}Q", ch, 16 * n, *itertools.chain.from_iterable(entries)),
            )
            index_offsets[ch] = chunk_offset + rel
            rel += len(rec)
            parts.append(rec)
            self._counts[ch] += n
            entries.clear()
        self._spill_chunk_index(
            _ChunkIndex(
                start_ns,
                end_ns,
                chunk_offset,
                len(chunk),
                index_offsets,
                rel - len(chunk),
                name,
                len(packed),
                len(data),
            ).record()
        )
        self._start_ns = start_ns if self._start_ns is None else min(self._start_ns, start_ns)
        self._end_ns = max(self._end_ns, end_ns)
        return b"".join(parts)

    def _spill_chunk_index(self, record: bytes) -> None:
        if self._chunk_index_spill is None:
            self._chunk_index_spill = tempfile.TemporaryFile(dir=self._dir,
                                                             prefix=".mcap-chunk-index-")
        self._chunk_index_spill.write(record)
        self._chunk_count += 1

    def _chunk_index_blocks(self, size: int = 1 << 20):
        """The spilled chunk index records, in blocks of at most ``size`` bytes."""
        f = self._chunk_index_spill
        if f is None:
            return
        f.flush()
        f.seek(0)
        while block := f.read(size):
            yield block

    def finish(self) -> None:
        """Write the last chunk, the summary section and the footer; close the file. The
        summary is streamed (memory independent of the number of chunks)."""
        self.flush_chunk()
        self._write(_record(OP_DATA_END, _U32.pack(self._crc)))
        summary_start = self._pos
        summary_crc = 0
        groups = [
            (OP_SCHEMA, list(self._schemas.values())),
            (OP_CHANNEL, list(self._channels.values())),
            (OP_STATISTICS, [self._statistics()]),
            (OP_CHUNK_INDEX, self._chunk_index_blocks()),
            (OP_ATTACHMENT_INDEX, self._attachment_index),
            (OP_METADATA_INDEX, self._metadata_index),
        ]
        offsets = bytearray()
        for opcode, blocks in groups:
            start = self._pos
            for block in blocks:
                self._write(block)
                summary_crc = zlib.crc32(block, summary_crc)
            if self._pos > start:
                offsets += _record(OP_SUMMARY_OFFSET,
                                   struct.pack("<BQQ", opcode, start, self._pos - start))
        offsets_start = self._pos
        footer_head = struct.pack("<BQQQ", OP_FOOTER, 20, summary_start, offsets_start)
        summary_crc = zlib.crc32(footer_head, zlib.crc32(offsets, summary_crc))
        self._write(bytes(offsets) + footer_head + _U32.pack(summary_crc) + MAGIC)
        self.close_fd()

    def _statistics(self) -> bytes:
        counts = b"".join(struct.pack("<HQ", k, v) for k, v in sorted(self._counts.items()))
        return _record(
            OP_STATISTICS,
            struct.pack(
                "<QHIIIIQQ",
                sum(self._counts.values()),
                len(self._schemas),
                len(self._channels),
                self._n_attachments,
                self._n_metadata,
                self._chunk_count,
                self._start_ns or 0,
                self._end_ns,
            )
            + _U32.pack(len(counts))
            + counts,
        )

    def close_fd(self) -> None:
        if self._chunk_index_spill is not None:
            spill, self._chunk_index_spill = self._chunk_index_spill, None
            try:
                spill.close()
            except OSError:
                pass
        if self._fd is not None:
            fd, self._fd = self._fd, None
            try:
                os.close(fd)
            except OSError:
                pass


# --------------------------------------------------------------------------------------------
# Recorder
# --------------------------------------------------------------------------------------------


def default_log_path(directory: str | os.PathLike = "logs", prefix: str = "cvpp-sitl") -> Path:
    """``DIRECTORY/PREFIX-YYYYmmdd-HHMMSS.mcap`` from the UTC wall clock; ``-2``, ``-3``, ...
    appended if that file exists already."""
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")
    base = Path(directory) / f"{prefix}-{stamp}"
    path, n = base.with_suffix(".mcap"), 1
    while path.exists() or path.with_suffix(".tlog").exists():  # the .tlog beside it too
        n += 1
        path = base.with_name(f"{base.name}-{n}.mcap")
    return path


class Topic:
    """Handle of a registered topic, returned by :meth:`Recorder.topic`; pass it to ``write``."""

    __slots__ = ("name", "spec", "channel_id", "_pack", "_entries", "_packs_of_n")

    def __init__(self, spec: TopicSpec, channel_id: int) -> None:
        self.name = spec.name
        self.spec = spec
        self.channel_id = channel_id
        self._pack: Callable[..., bytes] | None = None
        self._entries: list[tuple[int, int]] = []  # the file's message index of this channel
        self._packs_of_n: dict[int, tuple[struct.Struct, int, int]] = {}  # write_rows
        if spec.encoding == "cdr":
            layout = spec.layout
            st = struct.Struct(_MSG_HEADER.format + "I" + layout.fmt[1:])
            # one pack emits: record opcode and length, channel, sequence, log and publish
            # time, the CDR header, the payload (with CDR padding)
            self._pack = functools.partial(
                st.pack, OP_MESSAGE, _MSG_FIXED + 4 + layout.size, channel_id, 0
            )

    def pack_of_n(self, n: int) -> tuple[struct.Struct, int, int]:
        """(struct of ``n`` whole message records back to back, one record's size, its length
        field) of this CDR topic: :meth:`Recorder.write_rows` packs a period's rows at once."""
        got = self._packs_of_n.get(n)
        if got is None:
            layout = self.spec.layout
            one = struct.Struct(_MSG_HEADER.format + "I" + layout.fmt[1:])
            got = (struct.Struct("<" + one.format[1:] * n), one.size,
                   _MSG_FIXED + 4 + layout.size)
            self._packs_of_n[n] = got
        return got

    @property
    def field_names(self) -> tuple[str, ...]:
        return self.spec.flat_names

    def __repr__(self) -> str:
        return f"Topic({self.name!r}, channel_id={self.channel_id})"


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(obj)).decode()
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return obj.tolist()
    return str(obj)


def _finite(obj: Any) -> Any:
    """Replace NaN and infinities (not valid JSON) by None, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if hasattr(obj, "tolist"):
        return _finite(obj.tolist())
    return obj


def encode_json(value: Any) -> bytes:
    """Compact JSON (UTF-8) of ``value``; NaN/inf become null, bytes become base64 strings."""
    try:
        text = json.dumps(value, separators=(",", ":"), allow_nan=False, default=_json_default)
    except ValueError:
        text = json.dumps(
            _finite(value), separators=(",", ":"), allow_nan=False, default=_json_default
        )
    return text.encode()


def _mavlink_header(raw: bytes) -> tuple[int, int, int, int]:
    """(msg_id, sysid, compid, seq) from a MAVLink 1 or 2 frame; -1s if it is not one."""
    if len(raw) >= 10 and raw[0] == 0xFD:
        return raw[7] | raw[8] << 8 | raw[9] << 16, raw[5], raw[6], raw[4]
    if len(raw) >= 6 and raw[0] == 0xFE:
        return raw[5], raw[3], raw[4], raw[2]
    return -1, -1, -1, -1


def _stamp(now_us: int) -> str:
    return f'{{"sec":{now_us // 1_000_000},"nsec":{now_us % 1_000_000 * 1000}}}'


_TF = (
    '{"timestamp":%s,"parent_frame_id":"world","child_frame_id":"base_link",'
    '"translation":{"x":%r,"y":%r,"z":%r},"rotation":{"x":%r,"y":%r,"z":%r,"w":%r}}'
)
_POSE = (
    '{"timestamp":%s,"frame_id":"world","pose":{"position":{"x":%r,"y":%r,"z":%r},'
    '"orientation":{"x":%r,"y":%r,"z":%r,"w":%r}}}'
)
#: _TF and _POSE taking each float's repr as a string (the same text)
_TF_S = _TF.replace("%r", "%s")
_POSE_S = _POSE.replace("%r", "%s")
#: /mavlink/* of a message recorded as its bytes (write_raw_mavlink with ``name``): link (JSON),
#: msg_id, name (JSON), sysid, compid, seq, len, raw (base64); the same keys as the dict form
_RAW_MAVLINK = ('{"link":%s,"msg_id":%d,"name":%s,"sysid":%d,"compid":%d,"seq":%d,"len":%d,'
                '"raw":"%s","fields":{}}')

_GPS = (
    '{"timestamp":%s,"frame_id":"base_link","latitude":%r,"longitude":%r,"altitude":%r,'
    '"position_covariance":[0,0,0,0,0,0,0,0,0],"position_covariance_type":0}'
)


class Recorder:
    """Writes one MCAP flight log. Lifecycle: construct (opens the file, writes header and
    metadata) -> :meth:`topic` -> :meth:`write` ... -> :meth:`close` (idempotent).

    Args:
        path: output file; parent folders are created.
        metadata: run description (seed, parameters, command line, ...). Values that are not
            strings are stored as JSON. ``cvpp_sitl_version``, ``wall_clock_start_utc`` and
            ``time_base`` are added.
        flush_interval_us: simulated time between chunk flushes [us] (crash loss bound).
        compression: chunk compression, ``"lz4"`` (default), ``"zstd"`` or ``"none"``. On
            plant-state data lz4 saves about 25 % of the file for 0.15 us per message, zstd
            about 35 % for 0.45 us; the loop's budget at 50x real time favours lz4.
        tlog: also write every MAVLink frame of :meth:`write_raw_mavlink` to a MAVProxy-style
            telemetry log beside the file (``.tlog``, :mod:`cvpp_sitl.logs.tlog`), created with
            the first frame.

    Typical use in the loop (``now_us`` is the loop's simulated clock and never decreases)::

        rec = Recorder(default_log_path(), {"seed": seed, "params": params_dict,
                                            "command_line": " ".join(sys.argv)})
        rec.attach("mission.plan", plan_bytes, "application/json")
        state = rec.topic("/plant/state")        # once; keep the handle
        ...
        rec.write(state, now_us, (*pos, *vel, *quat, *euler, *rates, *pitch, omega0,
                                  stuck_angle, on_ground, stuck_prop))   # every physics step
        rec.write_pose(now_us, pos, quat, lat, lon, alt)               # ~50 Hz, for Foxglove
        rec.write_raw_mavlink("out", link.url, now_us, frame, msg.to_dict())
        ...
        rec.close()

    Costs on this 2-core VM (``bench_recorder``): about 1 us per message for a tuple of Python
    numbers, about 4 us for a numpy array whose integer fields are floats, 4-5 us for a JSON
    message.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        metadata: Mapping[str, Any] | None = None,
        flush_interval_us: int = 100_000,
        compression: str = "lz4",
        tlog: bool = False,
    ) -> None:
        if not isinstance(flush_interval_us, int) or flush_interval_us <= 0:
            raise ValueError(
                f"flush_interval_us must be a positive integer, got {flush_interval_us!r}"
            )
        if compression not in _COMPRESSION_NAMES:
            raise ValueError(
                f"compression must be one of {sorted(_COMPRESSION_NAMES)}, got {compression!r}"
            )
        self.path = Path(path)
        self.flush_interval_us = flush_interval_us
        self.error: str | None = None
        self._closed = False
        self._file: McapFile | None = None
        self._topics: dict[str, Topic] = {}
        self._next_flush_us = -(1 << 62)
        self._buf = bytearray()
        self._tlog_wanted = tlog
        self._link_json: dict[str, str] = {}  # link name -> its JSON string (raw MAVLink)
        self.tlog: TlogWriter | None = None  # created with the first MAVLink frame
        self._start_unix_us = time.time_ns() // 1000
        meta = {
            "cvpp_sitl_version": __version__,
            "wall_clock_start_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds"),
            "time_base": "simulated time: log_time [ns] = now_us * 1000",
            "flush_interval_us": str(flush_interval_us),
        }
        for key, value in (metadata or {}).items():
            meta[str(key)] = value if isinstance(value, str) else encode_json(value).decode()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = McapFile(self.path, compression)
            self._buf = self._file.buf
            self._file.add_metadata("cvpp_sitl", meta)
        except OSError as exc:
            self._fail(exc)

    # -- state -----------------------------------------------------------------------------------
    @property
    def ok(self) -> bool:
        """True while the recorder is writing (not closed, no I/O error)."""
        return not self._closed

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the OS so far (the file's size once flushed)."""
        return self._file._pos if self._file is not None else 0

    def _fail(self, exc: OSError) -> None:
        reason = exc.strerror or str(exc)
        if exc.filename and Path(exc.filename) != self.path:
            reason += f": {exc.filename}"
        self.error = f"cannot write {self.path}: {reason}"
        _log.warning(
            "flight recorder stopped: %s; the vehicle keeps running without a log", self.error
        )
        self._closed = True
        if self._file is not None:
            self._file.close_fd()

    # -- topics ----------------------------------------------------------------------------------
    def topic(self, name: str) -> Topic:
        """Handle of catalogue topic ``name`` (registered in the file on first use)."""
        topic = self._topics.get(name)
        if topic is not None:
            return topic
        spec = CATALOGUE.get(name)
        if spec is None:
            raise ValueError(
                f"unknown topic {name!r}; known topics: {', '.join(CATALOGUE)} "
                "(or register a TopicSpec with Recorder.register)"
            )
        return self.register(spec)

    def register(self, spec: TopicSpec) -> Topic:
        """Register a topic that is not in :data:`CATALOGUE` (or return the existing handle)."""
        existing = self._topics.get(spec.name)
        if existing is not None:
            if existing.spec != spec:
                raise ValueError(f"topic {spec.name} is already registered with another schema")
            return existing
        channel_id = len(self._topics) + 1
        topic = Topic(spec, channel_id)
        self._topics[spec.name] = topic
        if self._file is not None and not self._closed:
            self._file.add_schema(
                channel_id, spec.schema_name, spec.schema_encoding, spec.schema_bytes()
            )
            self._file.add_channel(channel_id, channel_id, spec.name, spec.encoding)
            topic._entries = self._file.entries[channel_id]
        return topic

    # -- hot path --------------------------------------------------------------------------------
    def write(self, topic: Topic, now_us: int, values: Any) -> None:
        """Log one message at simulated time ``now_us``.

        CDR topics take a flat sequence of numbers in ``topic.field_names`` order (a tuple of
        Python floats is fastest; a dict keyed by field name also works, more slowly). JSON
        topics take a dict matching the topic's JSON Schema.
        """
        if self._closed:
            return
        t = now_us * 1000
        buf = self._buf
        offset = len(buf)
        pack = topic._pack
        if pack is not None:
            try:
                buf += pack(t, t, _CDR_LE, *values)
            except (struct.error, TypeError):
                # slower path (a numpy array with integer fields as floats, a dict, ...)
                coerced = self._coerce(topic, values)  # raises ValueError if wrong
                try:
                    buf += pack(t, t, _CDR_LE, *coerced)
                except (struct.error, TypeError) as exc:
                    raise ValueError(f"{topic.name}: values do not fit the schema: {exc}") from None
        else:
            data = encode_json(values)
            buf += _MSG_HEADER.pack(OP_MESSAGE, _MSG_FIXED + len(data), topic.channel_id, 0, t, t)
            buf += data
        topic._entries.append((t, offset))
        if now_us >= self._next_flush_us:
            self._flush(now_us)

    def write_rows(self, topic: Topic, times_us: list[int], rows: list[list]) -> None:
        """:meth:`write` of each row at its time, in order (a CDR topic; rows of plain numbers
        in ``topic.field_names`` order), the same bytes, index and chunk boundaries, with one
        ``struct`` call for them all (issue 14: the four /plant/state rows of a control period).
        """
        n = len(rows)
        if (self._closed or topic._pack is None or n < 2
                or times_us[-2] >= self._next_flush_us):  # a chunk would end inside: one by one
            for t_us, vals in zip(times_us, rows, strict=True):
                self.write(topic, t_us, vals)
            return
        st, size, length = topic.pack_of_n(n)
        args = []
        channel = topic.channel_id
        for t_us, vals in zip(times_us, rows, strict=True):
            t = t_us * 1000
            args += (OP_MESSAGE, length, channel, 0, t, t, _CDR_LE)
            args += vals
        try:
            data = st.pack(*args)
        except (struct.error, TypeError):  # values write() would coerce or refuse
            for t_us, vals in zip(times_us, rows, strict=True):
                self.write(topic, t_us, vals)
            return
        buf = self._buf
        offset = len(buf)
        buf += data
        entries = topic._entries
        for k, t_us in enumerate(times_us):
            entries.append((t_us * 1000, offset + k * size))
        if times_us[-1] >= self._next_flush_us:
            self._flush(times_us[-1])

    def write_records(self, topic: Topic, t0_us: int, dt_us: int, data, size: int) -> None:
        """:meth:`write` of ``len(data) // size`` messages of a CDR topic given as their
        MCAP message records already packed (``data``, bytes-like: each ``size`` bytes, what
        ``write`` packs, with the log and publish times of record k (from 0) at
        ``t0_us + (k + 1) * dt_us``): the same bytes, index and chunk boundaries (issue 14: the
        /plant/state rows of a control period come packed from the physics kernel). The
        records are not checked."""
        if self._closed:
            return
        n = len(data) // size
        buf, entries = self._buf, topic._entries
        k = 0
        while k < n:
            nf, j, flush = self._next_flush_us, k, False
            while j < n:
                j += 1
                if t0_us + j * dt_us >= nf:  # write() flushes after this record
                    flush = True
                    break
            offset = len(buf)
            buf += data[k * size:j * size]
            for m in range(k, j):
                entries.append(((t0_us + (m + 1) * dt_us) * 1000, offset + (m - k) * size))
            if flush:
                self._flush(t0_us + j * dt_us)
                if self._closed:
                    return
            k = j

    def write_packed(self, topics: Sequence[Topic], now_us: int, data, sizes: Sequence[int]
                     ) -> None:
        """:meth:`write` of one message of each CDR topic of ``topics`` at ``now_us``, in order,
        given as their MCAP message records already packed back to back in ``data`` (each
        ``sizes[k]`` bytes, what ``write`` packs; issue 14: the control-rate records packed by
        the vehicle's kernel): the same bytes, index and chunk boundaries. Not checked."""
        if self._closed:
            return
        buf, t, at = self._buf, now_us * 1000, 0
        for topic, size in zip(topics, sizes, strict=True):
            topic._entries.append((t, len(buf)))
            buf += data[at:at + size]
            at += size
            if now_us >= self._next_flush_us:
                self._flush(now_us)
                if self._closed:
                    return

    def _coerce(self, topic: Topic, values: Any) -> list:
        """Values as ``pack`` wants them: integer fields given as floats (a numpy array) become
        ints (a couple of microseconds); dicts by field name are flattened (slow)."""
        spec = topic.spec
        if not isinstance(values, Mapping):
            quick = values.tolist() if hasattr(values, "tolist") else list(values)
            if len(quick) == len(spec.flat_names):
                try:
                    for i in spec.int_positions:
                        v = quick[i]
                        if int(v) != v:
                            break
                        quick[i] = int(v)
                    else:
                        return quick
                except (TypeError, ValueError, OverflowError):
                    pass
        if isinstance(values, Mapping):
            flat: list = []
            missing = [f.name for f in spec.fields if f.name not in values]
            unknown = sorted(set(values) - {f.name for f in spec.fields})
            if missing or unknown:
                raise ValueError(f"{spec.name}: missing fields {missing}, unknown {unknown}")
            for f in spec.fields:
                v = values[f.name]
                flat.extend([v] if f.count == 1 else list(v))
            values = flat
        else:
            values = list(values)
        problems = check_message(spec, values)
        if problems:
            raise ValueError(problems[0])
        out, i = [], 0
        for f in spec.fields:
            for _ in range(f.count):
                v = values[i]
                if f.type in _INTEGER_TYPES:
                    if not (isinstance(v, int) or float(v).is_integer()):
                        raise ValueError(f"{spec.name}: field {f.name} needs an integer, got {v!r}")
                    v = int(v)
                elif f.type == "bool":
                    v = bool(v)
                else:
                    v = float(v)
                out.append(v)
                i += 1
        return out

    def _flush(self, now_us: int) -> None:
        assert self._file is not None
        try:
            self._file.flush_chunk()
        except OSError as exc:
            self._fail(exc)
            return
        self._next_flush_us = now_us + self.flush_interval_us

    # -- conveniences ----------------------------------------------------------------------------
    def write_raw_mavlink(
        self,
        direction: str,
        link_name: str,
        now_us: int,
        raw_bytes: bytes,
        decoded: Mapping[str, Any] | None = None,
        name: str | None = None,
    ) -> None:
        """Log one MAVLink message (or an undecodable datagram) on /mavlink/in or /mavlink/out.

        ``decoded`` is pymavlink's ``msg.to_dict()`` (its ``mavpackettype`` gives the name) or
        None. Header fields (id, sysid, compid, seq) are read from ``raw_bytes``.

        ``name`` without ``decoded`` (issue 14: what the vehicle sends, 5-30 µs a message less):
        only the raw bytes and the name are written, ``fields`` stays empty, and the log tools
        (:mod:`cvpp_sitl.logs.logtools`) decode the fields from the bytes when they read them.
        """
        if self._closed:
            return
        if direction not in ("in", "out"):
            raise ValueError(f"direction must be 'in' or 'out', got {direction!r}")
        if self._tlog_wanted:
            if self.tlog is None:
                self.tlog = TlogWriter(tlog_path_for(self.path), self._start_unix_us)
            self.tlog.write(now_us, raw_bytes)
        if decoded is None and name is not None:
            raw = bytes(raw_bytes)
            link = self._link_json.get(link_name)
            if link is None:
                link = self._link_json[link_name] = json.dumps(str(link_name))
            msg_id, sysid, compid, seq = _mavlink_header(raw)
            self._write_json_text(self.topic("/mavlink/" + direction), now_us, _RAW_MAVLINK % (
                link, msg_id, json.dumps(str(name)), sysid, compid, seq, len(raw),
                base64.b64encode(raw).decode()))
            return
        fields = dict(decoded) if decoded else {}
        name = str(fields.pop("mavpackettype", ""))
        raw = bytes(raw_bytes)
        msg_id, sysid, compid, seq = _mavlink_header(raw)
        self.write(
            self.topic("/mavlink/" + direction),
            now_us,
            {
                "link": link_name,
                "msg_id": msg_id,
                "name": name,
                "sysid": sysid,
                "compid": compid,
                "seq": seq,
                "len": len(raw),
                "raw": base64.b64encode(raw).decode(),
                "fields": fields,
            },
        )

    def write_pose(
        self,
        now_us: int,
        pos_enu_m: Sequence[float],
        quat_wxyz: Sequence[float],
        lat_deg: float | None = None,
        lon_deg: float | None = None,
        alt_m: float | None = None,
    ) -> None:
        """Log the vehicle pose for Foxglove: /tf (world -> base_link), /pose and, if a geodetic
        position is given, /gps. Non-finite values are skipped (not valid JSON). A rate of
        about 50 Hz is plenty for the 3D and Map panels."""
        if self._closed:
            return
        x, y, z = (float(v) for v in pos_enu_m)
        qw, qx, qy, qz = (float(v) for v in quat_wxyz)
        stamp = _stamp(now_us)
        if all(map(math.isfinite, (x, y, z, qw, qx, qy, qz))):
            # each float's repr once for both texts (issue 14: a repr is ~7,000 instructions)
            r = (stamp, *map(repr, (x, y, z, qx, qy, qz, qw)))
            self._write_json_text(self.topic("/tf"), now_us, _TF_S % r)
            self._write_json_text(self.topic("/pose"), now_us, _POSE_S % r)
        if lat_deg is not None and lon_deg is not None and alt_m is not None:
            geo = (float(lat_deg), float(lon_deg), float(alt_m))
            if all(map(math.isfinite, geo)):
                self._write_json_text(self.topic("/gps"), now_us, _GPS % (stamp, *geo))

    def _write_json_text(self, topic: Topic, now_us: int, text: str) -> None:
        if self._closed:
            return
        data, t, buf = text.encode(), now_us * 1000, self._buf
        topic._entries.append((t, len(buf)))
        buf += _MSG_HEADER.pack(OP_MESSAGE, _MSG_FIXED + len(data), topic.channel_id, 0, t, t)
        buf += data
        if now_us >= self._next_flush_us:
            self._flush(now_us)

    def log_text(
        self, now_us: int, message: str, level: str = "info", name: str = "cvpp_sitl"
    ) -> None:
        """Log a human-readable line on /log (Foxglove Log panel). ``level``: debug, info,
        warning, error or fatal."""
        if level not in LOG_LEVELS:
            raise ValueError(f"level must be one of {', '.join(LOG_LEVELS)}, got {level!r}")
        self.write(
            self.topic("/log"),
            now_us,
            {
                "timestamp": {"sec": now_us // 1_000_000, "nsec": now_us % 1_000_000 * 1000},
                "level": LOG_LEVELS[level],
                "message": message,
                "name": name,
                "file": "",
                "line": 0,
            },
        )

    def attach(
        self, name: str, data: bytes, media_type: str = "application/octet-stream", now_us: int = 0
    ) -> None:
        """Store a file (e.g. the mission) as an MCAP attachment; written immediately."""
        if self._closed or self._file is None:
            return
        try:
            self._file.add_attachment(name, media_type, bytes(data), now_us * 1000, time.time_ns())
        except OSError as exc:
            self._fail(exc)
            return

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Add another metadata record (e.g. results at the end of a run); written at once."""
        if self._closed or self._file is None:
            return
        meta = {
            str(k): v if isinstance(v, str) else encode_json(v).decode() for k, v in data.items()
        }
        try:
            self._file.add_metadata(name, meta)
        except OSError as exc:
            self._fail(exc)
            return

    def flush(self) -> None:
        """Write the current chunk now (normally done every ``flush_interval_us``)."""
        if self._closed or self._file is None:
            return
        try:
            self._file.flush_chunk()
        except OSError as exc:
            self._fail(exc)
            return

    def close(self) -> None:
        """Write the summary and footer and close the file. Idempotent; never raises OSError."""
        if self.tlog is not None:
            self.tlog.close()
        if self._closed:
            return
        assert self._file is not None
        try:
            self._file.finish()
        except OSError as exc:
            self._fail(exc)
            return
        self._closed = True

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class NullRecorder:
    """Same API as :class:`Recorder`; records nothing (runs without ``--log``)."""

    path = None
    error: str | None = None
    ok = False
    bytes_written = 0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._topics: dict[str, Topic] = {}

    def topic(self, name: str) -> Topic:
        spec = CATALOGUE.get(name)
        if spec is None:
            raise ValueError(f"unknown topic {name!r}; known topics: {', '.join(CATALOGUE)}")
        return self.register(spec)

    def register(self, spec: TopicSpec) -> Topic:
        return self._topics.setdefault(spec.name, Topic(spec, 0))

    def write(self, topic: Topic, now_us: int, values: Any) -> None:
        pass

    def write_rows(self, topic: Topic, times_us: list[int], rows: list[list]) -> None:
        pass

    def write_records(self, topic: Topic, t0_us: int, dt_us: int, data, size: int) -> None:
        pass

    def write_packed(self, topics: Sequence[Topic], now_us: int, data, sizes: Sequence[int]
                     ) -> None:
        pass

    def write_raw_mavlink(
        self,
        direction: str,
        link_name: str,
        now_us: int,
        raw_bytes: bytes,
        decoded: Mapping[str, Any] | None = None,
    ) -> None:
        pass

    def write_pose(
        self,
        now_us: int,
        pos_enu_m: Sequence[float],
        quat_wxyz: Sequence[float],
        lat_deg: float | None = None,
        lon_deg: float | None = None,
        alt_m: float | None = None,
    ) -> None:
        pass

    def log_text(
        self, now_us: int, message: str, level: str = "info", name: str = "cvpp_sitl"
    ) -> None:
        pass

    def attach(
        self, name: str, data: bytes, media_type: str = "application/octet-stream", now_us: int = 0
    ) -> None:
        pass

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        pass

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self) -> NullRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        pass


# --------------------------------------------------------------------------------------------
# Benchmark
# --------------------------------------------------------------------------------------------


#: Messages per 1 kHz physics step in :func:`bench_recorder`: topic -> step divider.
_BENCH_DIVIDERS = {
    "/plant/state": 1,
    "/controller/output": 2,
    "/estimator/state": 2,
    "/setpoint": 2,
    "pose": 20,
    "/mavlink/out": 10,
    "/mavlink/in": 100,
    "/analysis/r_star": 100,
    "/loop/timing": 100,
}


def bench_recorder(n: int = 50_000, mix: bool = True) -> float:
    """Wall-clock cost of the recorder per message [us], file open and close included.

    Writes about ``n`` messages to a temporary file; the value tuples are built before the
    clock starts, so only the recorder is timed. ``mix=True`` uses a realistic topic mix per
    1 kHz physics step (state every step; controller, estimator, setpoint at 500 Hz; pose on
    /tf, /pose, /gps at 50 Hz; MAVLink out 100 Hz and in 10 Hz as JSON; r* and timing at
    10 Hz); ``mix=False`` writes only /plant/state.
    """
    heartbeat = bytes.fromhex("fd0900000a010100000000000000020351040377b6")
    decoded = {
        "mavpackettype": "HEARTBEAT",
        "type": 2,
        "autopilot": 3,
        "base_mode": 81,
        "custom_mode": 4,
        "system_status": 4,
        "mavlink_version": 3,
    }
    dividers = _BENCH_DIVIDERS if mix else {"/plant/state": 1}
    calls: list[tuple[str, int, Any]] = []
    step = 0
    while len(calls) < n:
        now_us, x = step * 1000, step * 1e-3
        for name, div in dividers.items():
            if step % div:
                continue
            if name == "pose":
                calls.append((name, now_us, ((x, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0))))
            elif name.startswith("/mavlink"):
                calls.append((name, now_us, name[9:]))
            else:
                size = len(CATALOGUE[name].flat_names)
                vals = [x * (i + 1) + math.sin(x + i) for i in range(size)]
                if name == "/plant/state":
                    vals[-2:] = [False, 0]
                elif name in ("/controller/output", "/loop/timing"):
                    vals[-1] = 1
                elif name == "/setpoint":
                    vals[-2:] = [1, 2]  # phase, seq
                calls.append((name, now_us, tuple(vals)))
        step += 1
    count = sum(3 if name == "pose" else 1 for name, _, _ in calls)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        rec = Recorder(Path(tmp) / "bench.mcap", {"bench": True})
        topics = {k: rec.topic(k) for k in dividers if k.startswith("/")}
        write, write_pose, write_mav = rec.write, rec.write_pose, rec.write_raw_mavlink
        for name, now_us, arg in calls:
            if name == "pose":
                write_pose(now_us, arg[0], arg[1], 47.4, 8.5, 500.0)
            elif name.startswith("/mavlink"):
                write_mav(arg, "udpout:127.0.0.1:14550", now_us, heartbeat, decoded)
            else:
                write(topics[name], now_us, arg)
        rec.close()
        elapsed = time.perf_counter() - t0
    return elapsed / count * 1e6
