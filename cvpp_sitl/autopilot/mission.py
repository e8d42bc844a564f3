"""Mission items, QGC .plan / WPL 110 files, and the mission executor (a pure state machine).

Three parts:

1. :class:`MissionItem` mirrors MAVLink's MISSION_ITEM_INT, validated on construction, with one
   difference: ``x`` and ``y`` are latitude and longitude in **degrees** as floats (not 1e7
   integers), ``z`` is an altitude in metres (AMSL for ``MAV_FRAME_GLOBAL(_INT)``, above home for
   ``MAV_FRAME_GLOBAL_RELATIVE_ALT(_INT)``). A :class:`Mission` is the items plus an optional home,
   numbered as ArduPilot does on the wire: seq 0 is home, the items are seq 1..n.
2. Files: QGroundControl ``.plan`` JSON and ``QGC WPL 110`` text (row 0 = home, as ArduPilot and
   MAVProxy write it). :func:`load_mission`, :func:`save_plan`, :func:`save_wpl`.
3. :class:`MissionExecutor` turns the items into a position/velocity reference for the controller,
   given the simulated time and a small view of the vehicle. No MAVLink bytes, no clock, no
   sockets: the link layer turns its events into MISSION_ITEM_REACHED / MISSION_CURRENT.

The reference ("carrot") moves along straight legs between targets with a trapezoidal speed
profile: it accelerates at ``accel_m_s2`` from rest, cruises, and brakes to rest at the target, so
it stops at every waypoint (no corner cutting). On each leg the horizontal speed is limited by the
cruise speed and the vertical speed by the climb or descent speed. A NAV item is *reached* when the
reference has arrived and the vehicle is within the acceptance radius of the target; then it holds
for the item's hold time and the next item starts. Frames: local ENU around home (z up), metres.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from cvpp_sitl.model.frames import Home, geodetic_to_enu

from .rtl import ReturnPlan
from .vocabulary import MavNumbers as mav
from .vocabulary import mav_enum_name
from .yaw import condition_yaw_args

__all__ = [
    "MissionItem",
    "ItemFieldError",
    "MIN_SPEED_M_S",
    "Mission",
    "SUPPORTED_COMMANDS",
    "POSITION_COMMANDS",
    "parse_plan",
    "parse_wpl",
    "format_plan",
    "format_wpl",
    "load_mission",
    "save_plan",
    "save_wpl",
    "ExecutorConfig",
    "VehicleView",
    "Setpoint",
    "Phase",
    "EventKind",
    "MissionEvent",
    "DoRequest",
    "MissionExecutor",
    "planned_path_enu_m",
    "path_distance_m",
]

# ----------------------------------------------------------------------------------------------
# Mission items
# ----------------------------------------------------------------------------------------------

# Commands with a position in x, y, z.
_POSITION_COMMANDS = frozenset(
    {
        mav.MAV_CMD_NAV_WAYPOINT,
        mav.MAV_CMD_NAV_LOITER_UNLIM,
        mav.MAV_CMD_NAV_LOITER_TIME,
        mav.MAV_CMD_NAV_LAND,
        mav.MAV_CMD_NAV_TAKEOFF,
    }
)
_NAV_COMMANDS = _POSITION_COMMANDS | {mav.MAV_CMD_NAV_RETURN_TO_LAUNCH}
# DO items the executor hands to the commander (heading and home: issue 12); the ROI and home
# ones carry a location in x, y, z (lat = lon = 0: none / the current position).
_HANDED_OVER = frozenset(
    {
        mav.MAV_CMD_CONDITION_YAW,
        mav.MAV_CMD_DO_SET_ROI,
        mav.MAV_CMD_DO_SET_ROI_LOCATION,
        mav.MAV_CMD_DO_SET_ROI_NONE,
        mav.MAV_CMD_DO_SET_HOME,
    }
)
_LOCATION_DO_COMMANDS = frozenset(
    {mav.MAV_CMD_DO_SET_ROI, mav.MAV_CMD_DO_SET_ROI_LOCATION, mav.MAV_CMD_DO_SET_HOME}
)
POSITION_COMMANDS = _POSITION_COMMANDS  # x, y, z are a position (finite); others may be NaN
SUPPORTED_COMMANDS = _NAV_COMMANDS | {mav.MAV_CMD_DO_CHANGE_SPEED} | _HANDED_OVER

_GLOBAL_FRAMES = frozenset(
    {
        mav.MAV_FRAME_GLOBAL,
        mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        mav.MAV_FRAME_GLOBAL_INT,
        mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    }
)
_RELATIVE_ALT_FRAMES = frozenset(
    {mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
)
# Commands without a position (RTL, DO_*) also accept MAV_FRAME_MISSION, as QGC writes them.
_NO_POSITION_FRAMES = _GLOBAL_FRAMES | {mav.MAV_FRAME_MISSION}
# |z| of a positional item [m]: AMSL in the GLOBAL frames, so home's altitude range (10 km)
# plus the local frame's altitude range (MAX_LOCAL_ALTITUDE_M); the link checks the altitude
# above the actual home.
MAX_ITEM_ALTITUDE_M = 20_000.0

# DO_CHANGE_SPEED param1 (SPEED_TYPE) and the special values of param2.
_SPEED_TYPE_AIRSPEED = 0
_SPEED_TYPE_GROUNDSPEED = 1
_SPEED_TYPE_CLIMB = 2
_SPEED_TYPE_DESCENT = 3
_SPEED_NO_CHANGE = -1.0
_SPEED_DEFAULT = -2.0
_MAX_SPEED_M_S = 50.0
#: The slowest speed a DO_CHANGE_SPEED may set [m/s] (ArduCopter's WPNAV_SPEED_UP/DN minimum,
#: 10 cm/s): 1e-30 m/s would stop the vehicle forever, silently.
MIN_SPEED_M_S = 0.1
#: The longest hold a waypoint or LOITER_TIME may ask for [s] (ArduPilot keeps it in 16 bits).
MAX_HOLD_S = 65535.0
#: The largest acceptance radius of a waypoint [m].
MAX_ACCEPTANCE_RADIUS_M = 1000.0
#: |yaw| of an item's param4 [deg]: a heading, so within one turn either way.
MAX_YAW_DEG = 360.0


# The seven numbers of an item, in the order of MISSION_ITEM_INT, .plan params and WPL columns.
_NUMBER_FIELDS = ("param1", "param2", "param3", "param4", "x", "y", "z")


def _enum_name(enum: str, value: int) -> str:
    return mav_enum_name(enum, value)


def _finite_or_nan(name: str, value: object) -> float:
    """A param: a finite number, or NaN ("use the default", as MAVLink allows). Not infinity."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if math.isnan(value):
        return math.nan  # one NaN object, so that equal items compare equal
    if math.isinf(value):
        raise ValueError(f"{name} must be finite or NaN, got {value!r}")
    return value


def _param_or(value: float, default: float) -> float:
    """The param, or ``default`` when it is NaN."""
    return default if math.isnan(value) else value


class ItemFieldError(ValueError):
    """A mission item value out of its physical range; ``field`` names it (``param1`` ..
    ``param4``, ``x``, ``y``, ``z``), so the link can answer the matching MISSION_ACK."""

    def __init__(self, field: str, text: str) -> None:
        super().__init__(text)
        self.field = field


@dataclass(frozen=True, kw_only=True)
class MissionItem:
    """One mission item with MISSION_ITEM_INT semantics (fields in the same order).

    ``x`` = latitude [deg], ``y`` = longitude [deg] as floats (not 1e7 ints); ``z`` = altitude [m]
    (AMSL in the GLOBAL frames, above home in the GLOBAL_RELATIVE_ALT frames). ``param1..param4``
    may be NaN ("default"), and so may ``x``, ``y``, ``z`` of the commands without a position
    (RETURN_TO_LAUNCH, DO_CHANGE_SPEED: MAVLink's "unused"); everything else must be finite.
    Supported commands: NAV_WAYPOINT (16:
    param1 hold [s], param2 acceptance radius [m], 0 = default), NAV_LOITER_UNLIM (17),
    NAV_LOITER_TIME (19: param1 [s]), NAV_RETURN_TO_LAUNCH (20), NAV_LAND (21: lat = lon = 0 lands
    where the vehicle is), NAV_TAKEOFF (22: z = altitude), DO_CHANGE_SPEED (178: param1 speed
    type, param2 speed [m/s], -1 no change, -2 default), and the heading and home items the
    commander applies: CONDITION_YAW (115: param1..4 as the command), DO_SET_ROI (201) and
    DO_SET_ROI_LOCATION (195: x, y, z the point; lat = lon = 0 stops), DO_SET_ROI_NONE (197),
    DO_SET_HOME (179: param1 1 = here, else x, y, z). Unsupported commands (DO_JUMP included)
    raise ``ValueError`` naming the command.
    """

    seq: int
    frame: int = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT
    command: int
    current: bool = False
    autocontinue: bool = True
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: float = 0.0  # latitude [deg]
    y: float = 0.0  # longitude [deg]
    z: float = 0.0  # altitude [m], reference given by frame

    def __post_init__(self) -> None:
        for name in ("seq", "frame", "command"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{name} must be an integer, got {value!r}")
        if not 0 <= self.seq <= 65534:
            raise ValueError(f"seq must be in 0..65534, got {self.seq}")
        for name in ("current", "autocontinue"):
            value = getattr(self, name)
            if value not in (0, 1):  # True/False or 0/1
                raise ValueError(f"{name} must be 0 or 1, got {value!r}")
            object.__setattr__(self, name, bool(value))
        for name in ("param1", "param2", "param3", "param4"):
            object.__setattr__(self, name, _finite_or_nan(name, getattr(self, name)))
        for name in ("x", "y", "z"):
            value = _finite_or_nan(name, getattr(self, name))
            if math.isnan(value) and self.command in _POSITION_COMMANDS:
                raise ValueError(f"{name} must be finite for a position, got nan")
            object.__setattr__(self, name, value)
        self._check_command()

    def _check_command(self) -> None:
        cmd = self.command
        if cmd not in SUPPORTED_COMMANDS:
            names = ", ".join(sorted(_enum_name("MAV_CMD", c) for c in SUPPORTED_COMMANDS))
            raise ValueError(
                f"command {cmd} ({_enum_name('MAV_CMD', cmd)}) is not supported; "
                f"supported commands are {names}"
            )
        allowed = _GLOBAL_FRAMES if cmd in _POSITION_COMMANDS else _NO_POSITION_FRAMES
        if self.frame not in allowed:
            raise ValueError(
                f"frame {self.frame} ({_enum_name('MAV_FRAME', self.frame)}) is not supported "
                f"for {_enum_name('MAV_CMD', cmd)}; use one of "
                + ", ".join(_enum_name("MAV_FRAME", f) for f in sorted(allowed))
            )
        if cmd in _POSITION_COMMANDS:
            if not -90.0 <= self.x <= 90.0:
                raise ItemFieldError("x", f"latitude x must be in [-90, 90] deg, got {self.x!r}")
            if not -180.0 <= self.y <= 180.0:
                raise ItemFieldError("y",
                                     f"longitude y must be in [-180, 180] deg, got {self.y!r}")
        if cmd in (mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_CMD_NAV_LOITER_TIME):
            if not 0.0 <= _param_or(self.param1, 0.0) <= MAX_HOLD_S:
                raise ItemFieldError("param1", f"hold time param1 must be in [0, {MAX_HOLD_S:g}]"
                                               f" s, got {self.param1!r}")
        if cmd == mav.MAV_CMD_NAV_WAYPOINT and not (
                0.0 <= _param_or(self.param2, 0.0) <= MAX_ACCEPTANCE_RADIUS_M):
            raise ItemFieldError("param2", f"acceptance radius param2 must be in [0, "
                                           f"{MAX_ACCEPTANCE_RADIUS_M:g}] m, got {self.param2!r}")
        if cmd in _NAV_COMMANDS and abs(_param_or(self.param4, 0.0)) > MAX_YAW_DEG:
            raise ItemFieldError("param4", f"yaw param4 must be within +-{MAX_YAW_DEG:g} deg, "
                                           f"got {self.param4!r}")
        if cmd in _POSITION_COMMANDS and abs(self.z) > MAX_ITEM_ALTITUDE_M:
            raise ItemFieldError("z", f"altitude z must be within +-{MAX_ITEM_ALTITUDE_M:g} m, "
                                      f"got {self.z!r}")
        if cmd == mav.MAV_CMD_DO_CHANGE_SPEED:
            try:
                _check_speed_change(_param_or(self.param1, _SPEED_TYPE_GROUNDSPEED), self.param2)
            except ValueError as err:
                raise ItemFieldError("param2" if "param2" in str(err) else "param1",
                                     str(err)) from None
        if cmd == mav.MAV_CMD_CONDITION_YAW:
            condition_yaw_args(self.param1, self.param2, self.param3, self.param4)
        if cmd in _LOCATION_DO_COMMANDS and self.has_location:
            if self.frame not in _GLOBAL_FRAMES:
                raise ValueError(f"{self.command_name} with a location needs a global frame, "
                                 f"got {self.frame} ({_enum_name('MAV_FRAME', self.frame)})")
            if not (-90.0 <= self.x <= 90.0 and -180.0 <= self.y <= 180.0):
                raise ValueError(f"latitude/longitude {self.x!r}, {self.y!r} out of range")

    @property
    def numbers(self) -> tuple[float, ...]:
        """(param1, param2, param3, param4, x, y, z): the seven numbers of the item."""
        return tuple(getattr(self, name) for name in _NUMBER_FIELDS)

    @property
    def has_location(self) -> bool:
        """A DO item's x, y give a location (lat = lon = 0 means none, as in ArduPilot)."""
        return not (self.x == 0.0 and self.y == 0.0)

    @property
    def is_nav(self) -> bool:
        """True for NAV_* commands (they move the vehicle); False for DO_* commands."""
        return self.command in _NAV_COMMANDS

    @property
    def command_name(self) -> str:
        return _enum_name("MAV_CMD", self.command)


def _check_speed_change(speed_type: float, speed_m_s: float) -> None:
    if speed_type not in (0, 1, 2, 3):
        raise ValueError(
            f"DO_CHANGE_SPEED speed type param1 must be 0 (air), 1 (ground), 2 (climb) or "
            f"3 (descent), got {speed_type!r}"
        )
    if math.isnan(speed_m_s) or speed_m_s in (_SPEED_NO_CHANGE, _SPEED_DEFAULT):
        return
    if not MIN_SPEED_M_S <= speed_m_s <= _MAX_SPEED_M_S:
        raise ValueError(
            f"DO_CHANGE_SPEED speed param2 must be in [{MIN_SPEED_M_S:g}, {_MAX_SPEED_M_S:g}] "
            f"m/s, or -1 (no change) or -2 (default), got {speed_m_s!r}"
        )


@dataclass(frozen=True)
class Mission:
    """Mission items numbered seq 1..n (ArduPilot's wire numbering) and the planned home.

    ``home`` is None when the file gives none (or gives lat = lon = 0, ArduPilot's "not set").
    """

    items: tuple[MissionItem, ...]
    home: Home | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "items", tuple(self.items))
        for index, item in enumerate(self.items):
            if not isinstance(item, MissionItem):
                raise ValueError(f"mission item {index + 1} is not a MissionItem: {item!r}")
            if item.seq != index + 1:
                raise ValueError(
                    f"mission items must be numbered 1..n in order; item {index + 1} has "
                    f"seq {item.seq}"
                )

    def to_wire_items(self) -> list[MissionItem]:
        """Items as ArduPilot sends them: seq 0 = home (NAV_WAYPOINT, frame GLOBAL, AMSL)."""
        home = self.home or Home(0.0, 0.0, 0.0)
        home_item = MissionItem(
            seq=0,
            frame=mav.MAV_FRAME_GLOBAL,
            command=mav.MAV_CMD_NAV_WAYPOINT,
            current=False,
            x=home.lat_deg,
            y=home.lon_deg,
            z=home.alt_amsl_m,
        )
        return [home_item, *self.items]

    @classmethod
    def from_wire_items(cls, items: Sequence[MissionItem]) -> Mission:
        """Inverse of :meth:`to_wire_items`: item seq 0 is home, the rest are the mission."""
        if not items:
            return cls(items=())
        if items[0].seq != 0:
            raise ValueError(f"the first wire item must be seq 0 (home), got seq {items[0].seq}")
        return cls(
            items=tuple(items[1:]), home=_home_from_lat_lon_alt(items[0].x, items[0].y, items[0].z)
        )


def _home_from_lat_lon_alt(lat_deg: float, lon_deg: float, alt_amsl_m: float) -> Home | None:
    if lat_deg == 0.0 and lon_deg == 0.0:
        return None  # ArduPilot's "home not set"
    return Home(lat_deg, lon_deg, alt_amsl_m)


# ----------------------------------------------------------------------------------------------
# Files: QGC .plan (JSON) and QGC WPL 110 (text)
# ----------------------------------------------------------------------------------------------

_WPL_HEADER = "QGC WPL 110"
_PLAN_HOVER_SPEED_M_S = 2.0  # informative only (QGC's time estimate); flying uses the executor


def parse_plan(text: str, source: str = "<plan>") -> Mission:
    """Parse a QGroundControl ``.plan`` file (JSON). ``source`` names the file in errors."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{source}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise ValueError(f'{source}: not a QGC plan file (fileType must be "Plan")')
    mission = doc.get("mission")
    if not isinstance(mission, dict) or not isinstance(mission.get("items"), list):
        raise ValueError(f"{source}: the plan has no mission.items list")
    home = None
    if "plannedHomePosition" in mission:
        hp = mission["plannedHomePosition"]
        if not (isinstance(hp, list) and len(hp) == 3):
            raise ValueError(f"{source}: plannedHomePosition must be [lat, lon, alt_amsl_m]")
        try:
            home = _home_from_lat_lon_alt(*hp)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{source}: plannedHomePosition: {exc}") from None
    items = []
    for index, raw in enumerate(mission["items"]):
        seq = index + 1
        where = f"{source}: mission item {seq}"
        if not isinstance(raw, dict):
            raise ValueError(f"{where}: must be a JSON object")
        if raw.get("type") != "SimpleItem":
            raise ValueError(
                f"{where}: type {raw.get('type')!r} is not supported (SimpleItem only)"
            )
        for key in ("command", "frame", "params", "autoContinue"):
            if key not in raw:
                raise ValueError(f"{where}: missing key {key!r}")
        params = raw["params"]
        if not isinstance(params, list) or len(params) != 7:
            raise ValueError(f"{where}: params must be a list of 7 numbers")
        # QGC writes NaN ("unchanged") as null.
        values = [math.nan if v is None else v for v in params]
        numbers = dict(zip(_NUMBER_FIELDS, values, strict=True))
        try:
            items.append(
                MissionItem(
                    seq=seq,
                    frame=raw["frame"],
                    command=raw["command"],
                    autocontinue=raw["autoContinue"],
                    **numbers,
                )
            )
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
    return Mission(items=tuple(items), home=home)


def _json_number(value: float) -> float | None:
    return None if math.isnan(value) else value


def format_plan(mission: Mission) -> str:
    """The mission as QGroundControl ``.plan`` JSON text (version 1, mission version 2)."""
    home = mission.home or Home(0.0, 0.0, 0.0)
    items = [
        {
            "autoContinue": item.autocontinue,
            "command": item.command,
            "doJumpId": item.seq,
            "frame": item.frame,
            "params": [_json_number(v) for v in item.numbers],
            "type": "SimpleItem",
        }
        for item in mission.items
    ]
    doc = {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": "cvpp-sitl",
        "mission": {
            "cruiseSpeed": _PLAN_HOVER_SPEED_M_S,
            "firmwareType": mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
            "hoverSpeed": _PLAN_HOVER_SPEED_M_S,
            "items": items,
            "plannedHomePosition": [home.lat_deg, home.lon_deg, home.alt_amsl_m],
            "vehicleType": mav.MAV_TYPE_QUADROTOR,
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }
    return json.dumps(doc, indent=4, allow_nan=False) + "\n"


def parse_wpl(text: str, source: str = "<wpl>") -> Mission:
    """Parse ``QGC WPL 110`` text: tab- (or space-) separated, row 0 = home (ArduPilot style).

    Columns: seq, current, frame, command, param1..4, x (lat deg), y (lon deg), z (alt m),
    autocontinue. Blank lines are skipped.
    """
    lines = text.splitlines()
    if not lines or lines[0].strip() != _WPL_HEADER:
        raise ValueError(f"{source}: line 1: expected the header {_WPL_HEADER!r}")
    home = None
    items = []
    expected_seq = 0
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        where = f"{source}: line {lineno}"
        cols = line.split()
        if len(cols) != 12:
            raise ValueError(f"{where}: expected 12 columns, got {len(cols)}")
        try:
            seq, current, frame, command = (int(c) for c in cols[:4])
            numbers = dict(zip(_NUMBER_FIELDS, (float(c) for c in cols[4:11]), strict=True))
            autocontinue = int(cols[11])
        except ValueError:
            raise ValueError(
                f"{where}: columns must be numbers (4 ints, 7 floats, 1 int)"
            ) from None
        if seq != expected_seq:
            raise ValueError(f"{where}: expected seq {expected_seq}, got {seq}")
        expected_seq += 1
        try:
            if seq == 0:
                home = _home_from_lat_lon_alt(numbers["x"], numbers["y"], numbers["z"])
                continue
            items.append(
                MissionItem(
                    seq=seq,
                    frame=frame,
                    command=command,
                    current=current,
                    autocontinue=autocontinue,
                    **numbers,
                )
            )
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
    return Mission(items=tuple(items), home=home)


def _wpl_number(value: float) -> str:
    """Shortest text that reads back to the same float ('5.0', '47.397742', 'nan')."""
    return repr(float(value))


def format_wpl(mission: Mission) -> str:
    """The mission as ``QGC WPL 110`` text, row 0 = home (zeros when home is unknown)."""
    rows = [_WPL_HEADER]
    for item in mission.to_wire_items():
        current = 1 if item.seq == 0 else int(item.current)
        cols = [str(item.seq), str(current), str(item.frame), str(item.command)]
        cols += [_wpl_number(v) for v in item.numbers] + [str(int(item.autocontinue))]
        rows.append("\t".join(cols))
    return "\n".join(rows) + "\n"


def load_mission(path: str | Path) -> Mission:
    """Read a ``.plan`` (JSON) or ``QGC WPL 110`` file, recognised by its content."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the mission file ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None
    if text.lstrip().startswith("{"):
        return parse_plan(text, str(path))
    if text.lstrip().startswith("QGC WPL"):
        return parse_wpl(text.lstrip(), str(path))
    raise ValueError(f"{path}: neither a QGC .plan (JSON) nor a 'QGC WPL 110' mission file")


def save_plan(mission: Mission, path: str | Path) -> None:
    """Write the mission as a QGroundControl ``.plan`` file."""
    Path(path).write_text(format_plan(mission), encoding="utf-8")


def save_wpl(mission: Mission, path: str | Path) -> None:
    """Write the mission as a ``QGC WPL 110`` file (row 0 = home)."""
    Path(path).write_text(format_wpl(mission), encoding="utf-8")


# ----------------------------------------------------------------------------------------------
# Executor: types
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExecutorConfig:
    """Speeds and thresholds of the executor (defaults chosen for the paper's 10 m square)."""

    cruise_speed_m_s: float = 2.0  # horizontal reference speed on legs (DO_CHANGE_SPEED type 0/1)
    climb_speed_m_s: float = 1.0  # vertical speed up: takeoff, climbing legs, RTL climb (type 2)
    descent_speed_m_s: float = 1.0  # vertical speed down on legs, not landing (type 3)
    land_speed_m_s: float = 0.5  # final descent of LAND and RTL (ArduCopter LAND_SPEED 50 cm/s)
    accel_m_s2: float = 1.0  # |acceleration| of the reference at the start and end of a leg
    acceptance_radius_m: float = 0.5  # 3-D reach radius when an item gives 0 (WAYPOINT param2)
    rtl_altitude_m: float = 15.0  # RTL climbs to at least this height above home (RTL_ALT)
    landed_confirm_s: float = 1.0  # on the ground this long while landing = landed
    land_lead_m: float = 1.0  # the landing reference stays at most this far below the vehicle

    def __post_init__(self) -> None:
        for f in (
            "cruise_speed_m_s",
            "climb_speed_m_s",
            "descent_speed_m_s",
            "land_speed_m_s",
            "accel_m_s2",
            "acceptance_radius_m",
            "land_lead_m",
        ):
            value = getattr(self, f)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{f} must be a finite number > 0, got {value!r}")
        for f in ("rtl_altitude_m", "landed_confirm_s"):
            value = getattr(self, f)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{f} must be a finite number >= 0, got {value!r}")


def _vec3(name: str, value) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return arr


@dataclass(frozen=True)
class VehicleView:
    """What the executor needs to know of the vehicle: ENU position [m], velocity [m/s], ground."""

    pos_enu_m: np.ndarray  # (3,)
    vel_enu_m_s: np.ndarray  # (3,)
    on_ground: bool

    def __post_init__(self) -> None:
        object.__setattr__(self, "pos_enu_m", _vec3("pos_enu_m", self.pos_enu_m))
        object.__setattr__(self, "vel_enu_m_s", _vec3("vel_enu_m_s", self.vel_enu_m_s))
        object.__setattr__(self, "on_ground", bool(self.on_ground))


class Phase(StrEnum):
    """What the reference is doing."""

    TAKEOFF = "takeoff"
    WAYPOINT = "waypoint"
    LOITER = "loiter"
    LAND = "land"
    RTL = "rtl"
    IDLE = "idle"
    PILOT = "pilot"  # a stick mode: the pilot flies it
    CIRCLE = "circle"


@dataclass(frozen=True)
class Setpoint:
    """Reference for the controller, local ENU around the frame's origin (home at boot).

    ``yaw_rad`` None holds the heading (the executor leaves it to the commander's auto-yaw; a
    vehicle with a stuck propeller cannot hold one anyway). ``landed_request_disarm`` is True
    once a LAND or RTL has ended on the ground.

    The stick modes fly an axis by something other than position: ``lean_enu_rad`` (2,) [rad]
    replaces the horizontal position by the lean of the thrust axis toward East and North,
    ``thrust_to_weight`` replaces the altitude by the collective as a multiple of the weight
    (controller REF_LEAN / REF_THRUST). ``motors_stopped``: armed, but the motor must not turn
    (THROW before the throw).
    """

    pos_enu_m: np.ndarray  # (3,) [m]
    vel_enu_m_s: np.ndarray  # (3,) [m/s], feed-forward
    yaw_rad: float | None
    phase: Phase
    seq: int | None  # the item being flown, None when the mission is complete
    landed_request_disarm: bool = False
    lean_enu_rad: np.ndarray | None = None
    thrust_to_weight: float | None = None
    motors_stopped: bool = False


@dataclass(frozen=True)
class DoRequest:
    """A DO item for the commander (CONDITION_YAW, DO_SET_ROI*, DO_SET_HOME) and its location
    in ENU [m] (None: no location given)."""

    item: MissionItem
    pos_enu_m: np.ndarray | None


class EventKind(StrEnum):
    ITEM_REACHED = "item_reached"  # -> MISSION_ITEM_REACHED(seq)
    CURRENT_CHANGED = "current_changed"  # -> MISSION_CURRENT(seq)
    MISSION_COMPLETE = "mission_complete"
    LANDED = "landed"


@dataclass(frozen=True)
class MissionEvent:
    kind: EventKind
    seq: int | None  # None for MISSION_COMPLETE
    now_us: int


# ----------------------------------------------------------------------------------------------
# Executor: the moving reference
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _SpeedProfile:
    """1-D trapezoidal motion from speed ``v0`` at s = 0 to rest at s = ``length_m``.

    Phase 1 changes the speed from v0 to v_peak at +-accel, phase 2 cruises at v_peak, phase 3
    brakes to rest at accel. If v0 is too high to stop within the length at ``accel`` (only after
    a replan mid-leg), it brakes at the constant deceleration that stops exactly at the end.
    """

    length_m: float
    v0: float
    v_peak: float
    a1: float  # signed acceleration of phase 1
    a3: float  # deceleration of phase 3 (> 0)
    t1: float
    t2: float
    t3: float

    @classmethod
    def plan(cls, length_m: float, v0: float, v_max: float, accel: float) -> _SpeedProfile:
        if length_m <= 1e-9:
            return cls(length_m, v0, 0.0, 0.0, accel, 0.0, 0.0, 0.0)
        if v0 * v0 >= 2.0 * accel * length_m:
            a3 = v0 * v0 / (2.0 * length_m)
            return cls(length_m, v0, v0, 0.0, a3, 0.0, 0.0, v0 / a3)
        if v0 <= v_max:
            # Peak speed where accelerating from v0 and braking to 0 just fill the length.
            v_peak = min(v_max, math.sqrt(accel * length_m + 0.5 * v0 * v0))
        else:
            v_peak = v_max
        a1 = accel if v_peak >= v0 else -accel
        t1 = abs(v_peak - v0) / accel
        d1 = (v_peak * v_peak - v0 * v0) / (2.0 * a1)
        d3 = v_peak * v_peak / (2.0 * accel)
        t2 = max(0.0, length_m - d1 - d3) / v_peak
        return cls(length_m, v0, v_peak, a1, accel, t1, t2, v_peak / accel)

    @property
    def duration_s(self) -> float:
        return self.t1 + self.t2 + self.t3

    def sample(self, t_s: float) -> tuple[float, float]:
        """Distance along [m] and speed [m/s] at time ``t_s`` after the start."""
        if t_s <= 0.0:
            return 0.0, self.v0
        if t_s < self.t1:
            return self.v0 * t_s + 0.5 * self.a1 * t_s * t_s, self.v0 + self.a1 * t_s
        s1 = self.v0 * self.t1 + 0.5 * self.a1 * self.t1 * self.t1
        if t_s < self.t1 + self.t2:
            return s1 + self.v_peak * (t_s - self.t1), self.v_peak
        tb = t_s - self.t1 - self.t2  # time since braking began
        if tb < self.t3:
            s2 = s1 + self.v_peak * self.t2
            s = s2 + self.v_peak * tb - 0.5 * self.a3 * tb * tb
            return min(self.length_m, s), self.v_peak - self.a3 * tb
        return self.length_m, 0.0


def _leg_speed_limit(direction: np.ndarray, cfg_speeds: dict[str, float]) -> float:
    """Largest speed along a unit direction whose horizontal part <= cruise and vertical part <=
    climb (up) or descent (down)."""
    horizontal = math.hypot(direction[0], direction[1])
    vertical = direction[2]
    limit = math.inf
    if horizontal > 1e-9:
        limit = cfg_speeds["cruise"] / horizontal
    if vertical > 1e-9:
        limit = min(limit, cfg_speeds["climb"] / vertical)
    elif vertical < -1e-9:
        limit = min(limit, cfg_speeds["descent"] / -vertical)
    return limit


@dataclass
class _Move:
    """Move the reference in a straight line to ``target``; done when it has arrived and the
    vehicle is within ``radius_m`` (vertical distance only when ``vertical_check``)."""

    target_enu_m: np.ndarray
    phase: Phase
    radius_m: float
    vertical_check: bool = False
    speed_m_s: float | None = None  # horizontal speed of this leg (None: the cruise speed)
    # Set by begin(): a leg is (start, unit direction, profile, start time).
    start_enu_m: np.ndarray | None = None
    direction: np.ndarray | None = None
    profile: _SpeedProfile | None = None
    t0_us: int = 0

    def begin(self, ex: MissionExecutor, now_us: int) -> None:
        self.start_enu_m = ex._ref_pos.copy()
        delta = self.target_enu_m - self.start_enu_m
        length = float(np.linalg.norm(delta))
        self.direction = delta / length if length > 1e-9 else np.zeros(3)
        v0 = max(0.0, float(ex._ref_vel @ self.direction))
        speeds = ex._speeds if self.speed_m_s is None else {**ex._speeds,
                                                             "cruise": self.speed_m_s}
        v_max = _leg_speed_limit(self.direction, speeds) if length > 1e-9 else 1.0
        self.profile = _SpeedProfile.plan(length, v0, v_max, ex.config.accel_m_s2)
        self.t0_us = now_us

    @property
    def started(self) -> bool:
        return self.profile is not None

    def restart(self) -> None:
        self.profile = None

    def step(self, ex: MissionExecutor, now_us: int, view: VehicleView):
        t_s = (now_us - self.t0_us) * 1e-6
        s, v = self.profile.sample(t_s)
        pos = self.start_enu_m + s * self.direction
        vel = v * self.direction
        arrived = t_s >= self.profile.duration_s
        if arrived:
            pos = self.target_enu_m.copy()
        error = view.pos_enu_m - self.target_enu_m
        distance = abs(error[2]) if self.vertical_check else float(np.linalg.norm(error))
        return pos, vel, self.phase, arrived and distance <= self.radius_m


@dataclass
class _Hold:
    """Hold the reference where it is for ``duration_us`` (None = until told otherwise)."""

    duration_us: int | None
    phase: Phase
    pos_enu_m: np.ndarray | None = None
    t0_us: int = 0

    def begin(self, ex: MissionExecutor, now_us: int) -> None:
        self.pos_enu_m = ex._ref_pos.copy()
        self.t0_us = now_us

    @property
    def started(self) -> bool:
        return self.pos_enu_m is not None

    def restart(self) -> None:
        pass  # a hold keeps its timer over a speed change

    def step(self, ex: MissionExecutor, now_us: int, view: VehicleView):
        done = self.duration_us is not None and now_us - self.t0_us >= self.duration_us
        return self.pos_enu_m.copy(), np.zeros(3), self.phase, done


@dataclass
class _Descend:
    """Descend at the land speed at fixed xy until the vehicle has been on the ground for
    ``landed_confirm_s``. The reference keeps at most ``land_lead_m`` below the vehicle, so it does
    not run away underground if touchdown is slow to be detected."""

    start_enu_m: np.ndarray | None = None
    t0_us: int = 0
    ground_since_us: int | None = None

    phase = Phase.LAND

    def begin(self, ex: MissionExecutor, now_us: int) -> None:
        self.start_enu_m = ex._ref_pos.copy()
        self.t0_us = now_us
        self.ground_since_us = None

    @property
    def started(self) -> bool:
        return self.start_enu_m is not None

    def restart(self) -> None:
        pass  # the land speed is not changed by DO_CHANGE_SPEED

    def step(self, ex: MissionExecutor, now_us: int, view: VehicleView):
        cfg = ex.config
        t_s = (now_us - self.t0_us) * 1e-6
        v_land, accel = cfg.land_speed_m_s, cfg.accel_m_s2
        t_acc = v_land / accel  # accelerate to the land speed, then keep it
        if t_s < t_acc:
            s, v = 0.5 * accel * t_s * t_s, accel * t_s
        else:
            s, v = 0.5 * v_land * t_acc + v_land * (t_s - t_acc), v_land
        z = max(self.start_enu_m[2] - s, view.pos_enu_m[2] - cfg.land_lead_m)
        pos = np.array([self.start_enu_m[0], self.start_enu_m[1], z])
        vel = np.array([0.0, 0.0, -v])
        if not view.on_ground:
            self.ground_since_us = None
            return pos, vel, self.phase, False
        if self.ground_since_us is None:
            self.ground_since_us = now_us
        if now_us - self.ground_since_us < round(cfg.landed_confirm_s * 1e6):
            return pos, vel, self.phase, False
        # Landed: the reference settles where the vehicle stands.
        ground = np.array([self.start_enu_m[0], self.start_enu_m[1], view.pos_enu_m[2]])
        return ground, np.zeros(3), self.phase, True


# ----------------------------------------------------------------------------------------------
# Executor: the state machine
# ----------------------------------------------------------------------------------------------


class MissionExecutor:
    """Fly mission items: a pure state machine, time and vehicle state come in as arguments.

    ``items`` are the mission without home (``Mission.items``: consecutive seq, from 1), ``home``
    is the origin of the local ENU frame and the RTL destination.

    Call :meth:`update` at the control rate with the simulated time; it returns the
    :class:`Setpoint` and queues :class:`MissionEvent` s, read them with :meth:`pop_events`.
    The first update starts the mission from the vehicle's position. Every item, NAV or DO, gets
    one ``current_changed`` when it becomes current (except the first, which is current from the
    start) and one ``item_reached`` when reached (a NAV item on arrival, before its hold time; a
    DO item when applied), in seq order. After the last item: ``mission_complete``, and the
    setpoint holds still with phase ``idle``.

    Items with lat = lon = 0 use the previous target's xy (LAND lands where it is), and a WAYPOINT
    or LOITER altitude of 0 keeps the previous altitude, as ArduCopter does. TAKEOFF climbs
    vertically to its altitude above home and completes at once if the vehicle is already there.
    RTL climbs to ``rtl_altitude_m`` if lower, flies home and lands. An item with autocontinue = 0
    holds at its position once done until :meth:`set_current` is called.
    """

    def __init__(
        self,
        items: Sequence[MissionItem],
        home: Home,
        config: ExecutorConfig | None = None,
        *,
        start_seq: int | None = None,
        home_enu_m=None,
        return_planner: Callable[[np.ndarray, float], ReturnPlan] | None = None,
    ) -> None:
        self.items: tuple[MissionItem, ...] = tuple(items)
        if self.items and self.items[0].seq == 0:
            raise ValueError(
                "mission item seq 0 is home in ArduPilot's numbering; pass the items without it "
                "(Mission.from_wire_items(items).items)"
            )
        for a, b in zip(self.items, self.items[1:], strict=False):
            if b.seq != a.seq + 1:
                raise ValueError(
                    f"mission items must have consecutive seq, got {a.seq} then {b.seq}"
                )
        self.home = home
        #: Home in the frame around ``home`` (DO_SET_HOME moves it away from the origin): the
        #: reference of relative altitudes and of the default RTL.
        self.home_enu_m = np.zeros(3) if home_enu_m is None else _vec3("home_enu_m", home_enu_m)
        self.config = config or ExecutorConfig()
        # (reference position, RTL_ALT [m]) -> where an RTL goes; default home (rally points
        # and ArduCopter's return altitude: autopilot/rtl.py through the commander)
        self._return_planner = return_planner or (
            lambda pos, rtl_alt: ReturnPlan.home(pos, rtl_alt, self.home_enu_m))
        self._speeds = {
            "cruise": self.config.cruise_speed_m_s,
            "climb": self.config.climb_speed_m_s,
            "descent": self.config.descent_speed_m_s,
        }
        self._index = 0
        self._stages: list | None = None  # stages of the current item, planned when it starts
        self._stage_index = 0
        self._reach_at = 0  # the item is reached when this many stages are done
        self._ref_pos = np.zeros(3)
        self._ref_vel = np.zeros(3)
        self._started = False
        self._complete = not self.items
        self._landed = False
        self._last_now_us: int | None = None
        self._events: list[MissionEvent] = []
        self._handed: list[DoRequest] = []
        if start_seq is not None:
            self._index = self._index_of(start_seq)

    # -- public state -------------------------------------------------------------------------

    @property
    def current_seq(self) -> int | None:
        """Seq of the item being flown; None when the mission is complete (or empty)."""
        return None if self._complete else self.items[self._index].seq

    @property
    def finished(self) -> bool:
        return self._complete

    @property
    def target_enu_m(self) -> np.ndarray | None:
        """Where the leg being flown ends (None while holding, descending or done): what
        auto-yaw's "face the next waypoint" faces."""
        if self._complete or self._stages is None or self._stage_index >= len(self._stages):
            return None
        stage = self._stages[self._stage_index]
        return stage.target_enu_m.copy() if isinstance(stage, _Move) else None

    @property
    def descending(self) -> bool:
        """A landing's descent is being flown (not the leg to its point, which flies in the
        LAND phase too): ArduCopter's is_landing()."""
        if self._complete or self._stages is None or self._stage_index >= len(self._stages):
            return False
        return isinstance(self._stages[self._stage_index], _Descend)

    @property
    def current_command(self) -> int | None:
        """MAV_CMD of the item being flown (None when complete)."""
        return None if self._complete else self.items[self._index].command

    @property
    def cruise_speed_m_s(self) -> float:
        return self._speeds["cruise"]

    def pop_events(self) -> list[MissionEvent]:
        """Events since the last call, oldest first."""
        events, self._events = self._events, []
        return events

    def pop_do_requests(self) -> list[DoRequest]:
        """The heading and home DO items reached since the last call, for the commander."""
        handed, self._handed = self._handed, []
        return handed

    def planned_path_enu_m(self, start_enu_m=(0.0, 0.0, 0.0)) -> np.ndarray:
        """The planned path as a polyline (M, 3) in ENU [m]; see :func:`planned_path_enu_m`."""
        return planned_path_enu_m(self.items, self.home, start_enu_m, self.config.rtl_altitude_m)

    # -- commands -----------------------------------------------------------------------------

    def set_current(self, seq: int, now_us: int | None = None) -> None:
        """Make item ``seq`` current (MISSION_SET_CURRENT): it starts afresh at the next update,
        from where the reference is. Also resumes a completed mission. ValueError if unknown."""
        self._index = self._index_of(seq)
        self._stages = None
        self._complete = False
        self._emit(EventKind.CURRENT_CHANGED, seq, self._last_now_us if now_us is None else now_us)

    def change_speed(self, speed_type: int, speed_m_s: float) -> None:
        """DO_CHANGE_SPEED: type 0/1 horizontal cruise, 2 climb, 3 descent; speed [m/s], -1 =
        no change, -2 = back to the configured default. A leg in progress is replanned from
        where the reference is. ValueError on bad values."""
        _check_speed_change(speed_type, speed_m_s)
        if math.isnan(speed_m_s) or speed_m_s == _SPEED_NO_CHANGE:
            return
        key, default = {
            _SPEED_TYPE_AIRSPEED: ("cruise", self.config.cruise_speed_m_s),
            _SPEED_TYPE_GROUNDSPEED: ("cruise", self.config.cruise_speed_m_s),
            _SPEED_TYPE_CLIMB: ("climb", self.config.climb_speed_m_s),
            _SPEED_TYPE_DESCENT: ("descent", self.config.descent_speed_m_s),
        }[int(speed_type)]
        self._speeds[key] = default if speed_m_s == _SPEED_DEFAULT else float(speed_m_s)
        if self._stages is not None and self._stage_index < len(self._stages):
            self._stages[self._stage_index].restart()

    # -- the loop -----------------------------------------------------------------------------

    def update(self, now_us: int, view: VehicleView) -> Setpoint:
        """Advance to ``now_us`` (simulated time [us], never decreasing) and return the setpoint."""
        if self._last_now_us is not None and now_us < self._last_now_us:
            raise ValueError(f"now_us went backwards: {now_us} after {self._last_now_us}")
        self._last_now_us = now_us
        if not self._started:
            self._ref_pos = view.pos_enu_m.copy()
            self._ref_vel = np.zeros(3)
            self._started = True
        # Stages that finish at once (DO items, a TAKEOFF already at altitude, zero holds) chain
        # within this call; the bound only guards against a bug looping for ever.
        for _ in range(4 * len(self.items) + 16):
            if self._complete:
                return self._idle_setpoint()
            if self._stages is None:
                self._start_item(now_us, view)
            if self._stage_index >= len(self._stages):
                self._finish_item(now_us)
                continue
            stage = self._stages[self._stage_index]
            if not stage.started:
                stage.begin(self, now_us)
                if isinstance(stage, _Move):
                    self._landed = False  # moving again: no longer a landed vehicle
            pos, vel, phase, done = stage.step(self, now_us, view)
            self._ref_pos, self._ref_vel = pos, vel
            if not done:
                return Setpoint(pos.copy(), vel.copy(), None, phase, self.current_seq, self._landed)
            self._ref_vel = np.zeros(3)
            if isinstance(stage, _Descend):
                self._landed = True
                self._emit(EventKind.LANDED, self.current_seq, now_us)
            self._stage_index += 1
            if self._stage_index == self._reach_at:
                self._emit(EventKind.ITEM_REACHED, self.current_seq, now_us)
        raise RuntimeError("mission executor did not settle (a bug)")

    # -- internals ----------------------------------------------------------------------------

    def _index_of(self, seq: int) -> int:
        for index, item in enumerate(self.items):
            if item.seq == seq:
                return index
        raise ValueError(f"no mission item with seq {seq} (items are {self._seq_range()})")

    def _seq_range(self) -> str:
        return f"{self.items[0].seq}..{self.items[-1].seq}" if self.items else "none"

    def _emit(self, kind: EventKind, seq: int | None, now_us: int | None) -> None:
        self._events.append(MissionEvent(kind, seq, 0 if now_us is None else now_us))

    def _idle_setpoint(self) -> Setpoint:
        self._ref_vel = np.zeros(3)
        return Setpoint(self._ref_pos.copy(), np.zeros(3), None, Phase.IDLE, None, self._landed)

    def _finish_item(self, now_us: int) -> None:
        self._stages = None
        if self._index + 1 < len(self.items):
            self._index += 1
            self._emit(EventKind.CURRENT_CHANGED, self.items[self._index].seq, now_us)
        else:
            self._complete = True
            self._emit(EventKind.MISSION_COMPLETE, None, now_us)

    def _start_item(self, now_us: int, view: VehicleView) -> None:
        """Plan the stages of the current item from where the reference is now."""
        item = self.items[self._index]
        approach, after = self._plan(item, view)
        if not item.autocontinue:
            after.append(_Hold(None, Phase.LOITER))
        self._stages = approach + after
        self._stage_index = 0
        self._reach_at = len(approach)
        if self._reach_at == 0:
            self._emit(EventKind.ITEM_REACHED, item.seq, now_us)

    def _plan(self, item: MissionItem, view: VehicleView) -> tuple[list, list]:
        """(stages until the item counts as reached, stages after it) for one item."""
        cfg = self.config
        ref = self._ref_pos
        radius = cfg.acceptance_radius_m
        if item.command == mav.MAV_CMD_NAV_WAYPOINT and _param_or(item.param2, 0.0) > 0.0:
            radius = item.param2
        hold_us = round(max(0.0, _param_or(item.param1, 0.0)) * 1e6)
        hz = float(self.home_enu_m[2])
        cmd = item.command
        if cmd == mav.MAV_CMD_DO_CHANGE_SPEED:
            self.change_speed(int(_param_or(item.param1, _SPEED_TYPE_GROUNDSPEED)), item.param2)
            return [], []
        if cmd in _HANDED_OVER:  # the commander applies it (heading, home)
            pos = None
            if cmd in _LOCATION_DO_COMMANDS and item.has_location:
                pos = _item_position_enu(item, self.home, ref, hz)
            self._handed.append(DoRequest(item, pos))
            return [], []
        if cmd == mav.MAV_CMD_NAV_TAKEOFF:
            target = np.array([ref[0], ref[1], _altitude_above_home(item, self.home, hz)])
            if view.pos_enu_m[2] >= target[2] - radius:
                return [], []  # already there: completes at once, as in ArduCopter
            return [_Move(target, Phase.TAKEOFF, radius, vertical_check=True)], []
        if cmd == mav.MAV_CMD_NAV_WAYPOINT:
            target = _item_position_enu(item, self.home, ref, hz)
            return [_Move(target, Phase.WAYPOINT, radius)], [_Hold(hold_us, Phase.WAYPOINT)]
        if cmd == mav.MAV_CMD_NAV_LOITER_TIME:
            target = _item_position_enu(item, self.home, ref, hz)
            return [_Move(target, Phase.LOITER, radius)], [_Hold(hold_us, Phase.LOITER)]
        if cmd == mav.MAV_CMD_NAV_LOITER_UNLIM:
            target = _item_position_enu(item, self.home, ref, hz)
            return [_Move(target, Phase.LOITER, radius)], [_Hold(None, Phase.LOITER)]
        if cmd == mav.MAV_CMD_NAV_LAND:
            stages = []
            if item.x != 0.0 or item.y != 0.0:
                xy = _item_position_enu(item, self.home, ref, hz)[:2]
                if math.hypot(*(xy - ref[:2])) > 1e-6:
                    stages.append(_Move(np.array([xy[0], xy[1], ref[2]]), Phase.LAND, radius))
            return [*stages, _Descend()], []
        if cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            plan = self._return_planner(ref.copy(), cfg.rtl_altitude_m)
            z = plan.alt_m
            tx, ty = plan.target_en_m
            stages: list = []
            if z > ref[2] + 1e-6:
                stages.append(_Move(np.array([ref[0], ref[1], z]), Phase.RTL, radius))
            stages.append(_Move(np.array([tx, ty, z]), Phase.RTL, radius, speed_m_s=plan.speed_m_s))
            if plan.loiter_s > 0.0:
                stages.append(_Hold(round(plan.loiter_s * 1e6), Phase.RTL))
            if plan.final_alt_m > 0.0:  # RTL_ALT_FINAL: hold there instead of landing
                if plan.final_alt_m < z - 1e-6:
                    stages.append(_Move(np.array([tx, ty, plan.final_alt_m]), Phase.RTL, radius))
                return [*stages, _Hold(None, Phase.LOITER)], []
            return [*stages, _Descend()], []
        raise ValueError(f"{item.command_name} cannot be executed")  # unreachable: validated


def _altitude_above_home(item: MissionItem, home: Home, home_z_m: float = 0.0) -> float:
    """The item's altitude as the ENU z [m] of the frame whose origin is ``home``: above home
    (ENU ``home_z_m``, moved by DO_SET_HOME) in the relative frames, AMSL otherwise."""
    if item.frame in _RELATIVE_ALT_FRAMES:
        return home_z_m + item.z
    return item.z - home.alt_amsl_m


def _item_position_enu(item: MissionItem, home: Home, fallback_enu_m: np.ndarray,
                       home_z_m: float = 0.0) -> np.ndarray:
    """ENU position [m] of a positional item; lat = lon = 0 and alt = 0 take the fallback's."""
    if item.x == 0.0 and item.y == 0.0:
        pos = fallback_enu_m.copy()
        pos[2] = _altitude_above_home(item, home, home_z_m)
    else:
        alt_amsl = home.alt_amsl_m + _altitude_above_home(item, home, home_z_m)
        pos = geodetic_to_enu(home, item.x, item.y, alt_amsl)
    if item.z == 0.0 and item.command != mav.MAV_CMD_NAV_LAND:
        pos[2] = fallback_enu_m[2]
    return pos


# ----------------------------------------------------------------------------------------------
# Planned path and tracking error
# ----------------------------------------------------------------------------------------------


def planned_path_enu_m(
    items: Sequence[MissionItem],
    home: Home,
    start_enu_m=(0.0, 0.0, 0.0),
    rtl_altitude_m: float = ExecutorConfig.rtl_altitude_m,
) -> np.ndarray:
    """Polyline (M, 3) [m, ENU] through the targets of the NAV items, from ``start_enu_m``.

    The same rules as the executor (lat = lon = 0 keeps the previous xy, TAKEOFF goes straight
    up, LAND and RTL end on the ground at z = 0, RTL climbs to ``rtl_altitude_m``). Repeated
    points are dropped.
    """
    cur = np.array(start_enu_m, dtype=float)
    points = [cur.copy()]

    def visit(p: np.ndarray) -> None:
        nonlocal cur
        cur = np.array(p, dtype=float)
        if np.linalg.norm(cur - points[-1]) > 1e-9:
            points.append(cur.copy())

    for item in items:
        cmd = item.command
        if cmd == mav.MAV_CMD_NAV_TAKEOFF:
            visit([cur[0], cur[1], max(cur[2], _altitude_above_home(item, home))])
        elif cmd in (
            mav.MAV_CMD_NAV_WAYPOINT,
            mav.MAV_CMD_NAV_LOITER_TIME,
            mav.MAV_CMD_NAV_LOITER_UNLIM,
        ):
            visit(_item_position_enu(item, home, cur))
        elif cmd == mav.MAV_CMD_NAV_LAND:
            if item.x != 0.0 or item.y != 0.0:
                xy = _item_position_enu(item, home, cur)[:2]
                visit([xy[0], xy[1], cur[2]])
            visit([cur[0], cur[1], 0.0])
        elif cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            z = max(cur[2], rtl_altitude_m)
            visit([cur[0], cur[1], z])
            visit([0.0, 0.0, z])
            visit([0.0, 0.0, 0.0])
    return np.array(points)


def path_distance_m(points, polyline) -> np.ndarray:
    """Horizontal distance [m] of each point to the nearest segment of a polyline.

    ``points``: (N, 2) or (N, 3) ENU [m] (z ignored); ``polyline``: (M, 2) or (M, 3), M >= 1.
    Returns shape (N,). A one-point polyline gives the distance to that point.
    """
    p = np.atleast_2d(np.asarray(points, dtype=float))[:, :2]
    poly = np.atleast_2d(np.asarray(polyline, dtype=float))[:, :2]
    if poly.shape[0] == 0:
        raise ValueError("polyline must have at least one point")
    if poly.shape[0] == 1:
        return np.linalg.norm(p - poly[0], axis=1)
    a, d = poly[:-1], np.diff(poly, axis=0)  # segment starts and directions (S, 2)
    length2 = np.einsum("sk,sk->s", d, d)
    ap = p[:, None, :] - a[None, :, :]  # (N, S, 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(length2 > 0.0, np.einsum("nsk,sk->ns", ap, d) / length2, 0.0)
    t = np.clip(t, 0.0, 1.0)
    nearest = a[None, :, :] + t[:, :, None] * d[None, :, :]
    return np.min(np.linalg.norm(p[:, None, :] - nearest, axis=2), axis=1)
