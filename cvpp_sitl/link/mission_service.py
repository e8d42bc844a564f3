"""The MAVLink mission protocol: upload, download, clear, set current, guided goto items.

Numbering follows ArduPilot: wire seq 0 is home, the mission proper is seq 1..n. An upload's row
0 is stored for the round trip but never executed; on download seq 0 is the current home.

Upload (GCS -> vehicle): MISSION_COUNT, then the vehicle asks for each item in turn with
MISSION_REQUEST_INT (MISSION_REQUEST once the sender has answered with the deprecated float
MISSION_ITEM) and checks it on arrival. A missing item is asked for again every ``retry_us`` of
simulated time; after ``max_retries`` unanswered requests the upload is dropped with MISSION_ACK
OPERATION_CANCELLED. The upload is atomic: the stored mission changes only when the last item has
arrived and every item was valid; then MISSION_ACK ACCEPTED goes out and the vehicle gets one
:class:`~cvpp_sitl.autopilot.commands.MissionUploaded`. Anything else (a bad item, a timeout, a
cancel) leaves the previous mission in place.

- Duplicates of items already received are ignored (the retry timer covers losses); an item from
  beyond the expected seq is answered with MISSION_ACK INVALID_SEQUENCE and the upload goes on.
- Item checks, with the MISSION_ACK result sent on failure: unsupported command -> UNSUPPORTED;
  frame not GLOBAL/GLOBAL_RELATIVE_ALT(_INT) (or MISSION for commands without a position) ->
  UNSUPPORTED_FRAME; infinite param1..4 -> INVALID_PARAM1..4 (NaN is MAVLink's "default" and is
  kept); non-finite x/y/z -> INVALID_PARAM5_X / INVALID_PARAM6_Y / INVALID_PARAM7. Values must
  be physical, not only finite: a position farther than ``MAX_LOCAL_DISTANCE_M`` (100 km) from
  home -> INVALID_PARAM5_X, an altitude beyond +-``MAX_LOCAL_ALTITUDE_M`` (10 km) of home ->
  INVALID_PARAM7, and the ranges :class:`cvpp_sitl.autopilot.mission.MissionItem` enforces
  (hold time, acceptance radius, yaw within +-360 deg, DO_CHANGE_SPEED 0.1..50 m/s) ->
  INVALID_PARAM1..4 of the value concerned; anything else it refuses -> INVALID. A STATUSTEXT
  gives the reason. Home is the vehicle's (its latest snapshot).
- ``count`` above ``capacity`` (home included) -> NO_SPACE. ``count`` 0 clears the mission.
- Fence (mission_type 1) and rally points (mission_type 2) go through the same state machine,
  with ArduPilot's numbering for them (items from seq 0, no home row): fence items are
  MAV_CMD_NAV_FENCE_* (polygon vertices, circles, return point), rally items
  MAV_CMD_NAV_RALLY_POINT. The whole fence is checked when its last item arrives (every polygon
  complete, :func:`cvpp_sitl.autopilot.fence.zones_from_items`: MISSION_ACK INVALID otherwise,
  the previous fence kept); then the vehicle gets one
  :class:`~cvpp_sitl.autopilot.commands.FenceUploaded` (or ``RallyUploaded``), also for a clear
  or an upload of count 0 (with no items).
- NaN is MAVLink's "unused" in param1..4 of every item, and in x, y, z of items without a
  position (DO_CHANGE_SPEED, RETURN_TO_LAUNCH: MAVSDK's mission plugin sends NaN there); it is
  kept and sent back on download.
- A second uploader while an upload runs gets MISSION_ACK DENIED; the same sender restarting
  (a new MISSION_COUNT) restarts the upload.

Download (vehicle -> GCS) is stateless: MISSION_REQUEST_LIST -> MISSION_COUNT, each
MISSION_REQUEST(_INT) -> MISSION_ITEM(_INT); the final MISSION_ACK is optional (MAVProxy sends
none).

Guided goto: a MISSION_ITEM(_INT) with ``current = 2`` outside an upload is ArduPilot's "fly to
this point in GUIDED" (QGroundControl's and MAVProxy's ``guided`` command): it becomes a
:class:`~cvpp_sitl.autopilot.commands.Reposition` whose MISSION_ACK follows the vehicle's decision.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

from cvpp_sitl.autopilot.commands import (
    Command,
    FenceUploaded,
    MissionCleared,
    MissionSetCurrent,
    MissionUploaded,
    Origin,
    RallyUploaded,
    ReplyKind,
    Reposition,
)
from cvpp_sitl.autopilot.fence import FENCE_COMMANDS, FenceItem, zones_from_items
from cvpp_sitl.autopilot.mission import (
    POSITION_COMMANDS,
    SUPPORTED_COMMANDS,
    ItemFieldError,
    MissionItem,
)
from cvpp_sitl.autopilot.rtl import RALLY_COMMAND, RallyItem
from cvpp_sitl.autopilot.snapshot import VehicleSnapshot
from cvpp_sitl.autopilot.vocabulary import Severity
from cvpp_sitl.model import frames

from .dialect import MissionResult
from .dialect import mavlink as mav
from .setpoints import SetpointError, geodetic_target

__all__ = ["MissionService", "RawItem", "MissionTimeouts", "to_mission_item", "to_fence_item",
           "to_rally_item"]

SendFn = Callable[[int | None, mav.MAVLink_message], None]
TextFn = Callable[[int | None, Severity, str], None]

_GLOBAL_FRAMES = frozenset(
    {
        mav.MAV_FRAME_GLOBAL,
        mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        mav.MAV_FRAME_GLOBAL_INT,
        mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        mav.MAV_FRAME_GLOBAL_TERRAIN_ALT,
        mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    }
)
_RELATIVE_FRAMES = frozenset(
    {mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
)
_EXECUTABLE_FRAMES = frozenset(
    {
        mav.MAV_FRAME_GLOBAL,
        mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        mav.MAV_FRAME_GLOBAL_INT,
        mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        mav.MAV_FRAME_MISSION,
    }
)
# MISSION_ITEM_INT x/y of local frames are metres * 1e4 (MAVLink spec).
_LOCAL_FRAMES = frozenset(
    {
        mav.MAV_FRAME_LOCAL_NED,
        mav.MAV_FRAME_LOCAL_ENU,
        mav.MAV_FRAME_LOCAL_OFFSET_NED,
        mav.MAV_FRAME_BODY_NED,
        mav.MAV_FRAME_BODY_OFFSET_NED,
        mav.MAV_FRAME_BODY_FRD,
        mav.MAV_FRAME_LOCAL_FRD,
        mav.MAV_FRAME_LOCAL_FLU,
    }
)
_INVALID_PARAM = (
    MissionResult.INVALID_PARAM1,
    MissionResult.INVALID_PARAM2,
    MissionResult.INVALID_PARAM3,
    MissionResult.INVALID_PARAM4,
    MissionResult.INVALID_PARAM5_X,
    MissionResult.INVALID_PARAM6_Y,
    MissionResult.INVALID_PARAM7,
)
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
_GUIDED_GOTO = 2  # MISSION_ITEM.current = 2: ArduPilot's guided-mode target


def _xy_scale(frame: int) -> float:
    """Factor from the float wire value to the int wire value of x/y in this frame."""
    if frame in _GLOBAL_FRAMES:
        return 1e7
    if frame in _LOCAL_FRAMES:
        return 1e4
    return 1.0


@dataclass(frozen=True)
class RawItem:
    """One item as received, for the exact round trip. ``x``/``y`` hold the wire numbers: int32
    (degrees * 1e7, metres * 1e4, or a plain param) if ``is_int``, else MISSION_ITEM floats."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: float
    y: float
    z: float
    is_int: bool

    @classmethod
    def from_msg(cls, msg) -> RawItem:
        return cls(
            seq=msg.seq,
            frame=msg.frame,
            command=msg.command,
            current=msg.current,
            autocontinue=msg.autocontinue,
            param1=msg.param1,
            param2=msg.param2,
            param3=msg.param3,
            param4=msg.param4,
            x=msg.x,
            y=msg.y,
            z=msg.z,
            is_int=msg.get_type() == "MISSION_ITEM_INT",
        )

    def x_float(self) -> float:
        return self.x / _xy_scale(self.frame) if self.is_int else float(self.x)

    def y_float(self) -> float:
        return self.y / _xy_scale(self.frame) if self.is_int else float(self.y)

    def _as_int(self, value: float) -> int:
        if self.is_int:
            return int(value)
        scaled = value * _xy_scale(self.frame)
        if not math.isfinite(scaled):
            return 0
        return int(min(max(round(scaled), _INT32_MIN), _INT32_MAX))

    def to_msg(self, int_form: bool, target: tuple[int, int],
               mission_type: int = mav.MAV_MISSION_TYPE_MISSION) -> mav.MAVLink_message:
        """MISSION_ITEM_INT (``int_form``) or MISSION_ITEM addressed to ``target``."""
        common = dict(
            target_system=target[0],
            target_component=target[1],
            seq=self.seq,
            frame=self.frame,
            command=self.command,
            current=self.current,
            autocontinue=self.autocontinue,
            param1=self.param1,
            param2=self.param2,
            param3=self.param3,
            param4=self.param4,
            z=self.z,
            mission_type=mission_type,
        )
        if int_form:
            return mav.MAVLink_mission_item_int_message(
                x=self._as_int(self.x), y=self._as_int(self.y), **common
            )
        return mav.MAVLink_mission_item_message(x=self.x_float(), y=self.y_float(), **common)


class ItemError(Exception):
    """An item refused: the MISSION_ACK result and a sentence for the STATUSTEXT."""

    def __init__(self, result: MissionResult, text: str) -> None:
        super().__init__(text)
        self.result = result


_FIELD_RESULT = dict(zip(("param1", "param2", "param3", "param4", "x", "y", "z"), _INVALID_PARAM,
                         strict=True))


def check_reach(item: MissionItem, home: frames.Home | None) -> None:
    """ItemError if a positional item lies beyond the local frame's reach around ``home``:
    farther than MAX_LOCAL_DISTANCE_M (INVALID_PARAM5_X) or beyond +-MAX_LOCAL_ALTITUDE_M of
    home's altitude (INVALID_PARAM7). lat = lon = 0 means "where the vehicle is"."""
    if home is None or not item.is_nav or item.command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        return
    rel = item.frame in _RELATIVE_FRAMES
    alt_rel = item.z if rel else item.z - home.alt_amsl_m
    if not (item.x == 0.0 and item.y == 0.0):
        e, n, _ = frames.geodetic_to_enu(home, item.x, item.y, home.alt_amsl_m)
        if math.hypot(e, n) > frames.MAX_LOCAL_DISTANCE_M:
            raise ItemError(MissionResult.INVALID_PARAM5_X,
                            f"item {item.seq}: {math.hypot(e, n) / 1000:.0f} km from home, more "
                            f"than {frames.MAX_LOCAL_DISTANCE_M / 1000:g} km")
    if abs(alt_rel) > frames.MAX_LOCAL_ALTITUDE_M and not (item.z == 0.0 and rel):
        raise ItemError(MissionResult.INVALID_PARAM7,
                        f"item {item.seq}: altitude {alt_rel:g} m from home's, beyond "
                        f"+-{frames.MAX_LOCAL_ALTITUDE_M:g} m")


def to_mission_item(raw: RawItem) -> MissionItem:
    """Check a received item and convert it for the executor (x, y in degrees); ItemError."""
    if raw.command not in SUPPORTED_COMMANDS:
        raise ItemError(
            MissionResult.UNSUPPORTED, f"item {raw.seq}: command {raw.command} is not supported"
        )
    if raw.frame not in _EXECUTABLE_FRAMES:
        raise ItemError(
            MissionResult.UNSUPPORTED_FRAME, f"item {raw.seq}: frame {raw.frame} is not supported"
        )
    numbers = (
        raw.param1,
        raw.param2,
        raw.param3,
        raw.param4,
        raw.x_float(),
        raw.y_float(),
        float(raw.z),
    )
    positional = raw.command in POSITION_COMMANDS
    for i, value in enumerate(numbers):
        bad = math.isinf(value) if i < 4 or not positional else not math.isfinite(value)
        if bad:
            raise ItemError(_INVALID_PARAM[i], f"item {raw.seq}: param{i + 1} is {value!r}")
    try:
        return MissionItem(
            seq=raw.seq,
            frame=raw.frame,
            command=raw.command,
            current=raw.current == 1,
            autocontinue=raw.autocontinue != 0,
            param1=numbers[0],
            param2=numbers[1],
            param3=numbers[2],
            param4=numbers[3],
            x=numbers[4],
            y=numbers[5],
            z=numbers[6],
        )
    except ItemFieldError as err:
        raise ItemError(_FIELD_RESULT[err.field], f"item {raw.seq}: {err}") from None
    except ValueError as err:
        raise ItemError(MissionResult.INVALID, f"item {raw.seq}: {err}") from None


_FENCE_FRAMES = _EXECUTABLE_FRAMES - {mav.MAV_FRAME_MISSION}


def _check_numbers(raw: RawItem, which: tuple[int, ...]) -> tuple[float, ...]:
    """param1..4, x, y, z as floats; ItemError for a non-finite one among ``which``."""
    numbers = (raw.param1, raw.param2, raw.param3, raw.param4, raw.x_float(), raw.y_float(),
               float(raw.z))
    for i in which:
        if not math.isfinite(numbers[i]):
            raise ItemError(_INVALID_PARAM[i], f"item {raw.seq}: param{i + 1} is {numbers[i]!r}")
    return numbers


def to_fence_item(raw: RawItem) -> FenceItem:
    """Check a received fence item (mission_type 1); ItemError with the MISSION_ACK result."""
    if raw.command not in FENCE_COMMANDS:
        raise ItemError(MissionResult.UNSUPPORTED,
                        f"fence item {raw.seq}: command {raw.command} is not a fence command")
    if raw.frame not in _FENCE_FRAMES:
        raise ItemError(MissionResult.UNSUPPORTED_FRAME,
                        f"fence item {raw.seq}: frame {raw.frame} is not supported")
    numbers = _check_numbers(raw, (0, 4, 5))
    try:
        return FenceItem(raw.seq, raw.command, numbers[0], numbers[4], numbers[5])
    except ValueError as err:
        raise ItemError(MissionResult.INVALID, str(err)) from None


def to_rally_item(raw: RawItem, home: frames.Home) -> RallyItem:
    """Check a received rally point (mission_type 2); altitude made relative to ``home``."""
    if raw.command != RALLY_COMMAND:
        raise ItemError(MissionResult.UNSUPPORTED,
                        f"rally item {raw.seq}: command {raw.command} is not RALLY_POINT (5100)")
    if raw.frame not in _FENCE_FRAMES:
        raise ItemError(MissionResult.UNSUPPORTED_FRAME,
                        f"rally item {raw.seq}: frame {raw.frame} is not supported")
    numbers = _check_numbers(raw, (4, 5, 6))
    alt = numbers[6] if raw.frame in _RELATIVE_FRAMES else numbers[6] - home.alt_amsl_m
    try:
        return RallyItem(raw.seq, numbers[4], numbers[5], alt)
    except ValueError as err:
        raise ItemError(MissionResult.INVALID, str(err)) from None


@dataclass(frozen=True)
class MissionTimeouts:
    """Simulated-time timers of the upload: re-request interval and retries before giving up."""

    retry_us: int = 1_000_000
    max_retries: int = 5

    def __post_init__(self) -> None:
        if self.retry_us <= 0 or self.max_retries < 0:
            raise ValueError(f"bad mission timeouts {self}")


@dataclass
class _Upload:
    mission_type: int
    link_id: int
    sysid: int
    compid: int
    count: int
    items: list[RawItem]
    started_us: int
    last_request_us: int
    retries: int = 0
    use_int: bool = True

    @property
    def next_seq(self) -> int:
        return len(self.items)

    def sender(self) -> tuple[int, int, int]:
        return (self.link_id, self.sysid, self.compid)


_MISSION = mav.MAV_MISSION_TYPE_MISSION
_FENCE = mav.MAV_MISSION_TYPE_FENCE
_RALLY = mav.MAV_MISSION_TYPE_RALLY
_TYPES = (_MISSION, _FENCE, _RALLY)
_TYPE_NAMES = {_MISSION: "Mission", _FENCE: "Fence", _RALLY: "Rally"}


class MissionService:
    """Stored mission (wire items 0..n), fence and rally items, and their upload state machines.

    One upload may run per mission type; ``capacity`` bounds the mission (home included),
    ``fence_capacity`` and ``rally_capacity`` the other two. The properties ``count``, ``total``,
    ``raw_items`` and ``uploading`` describe the mission (type 0).
    """

    def __init__(
        self,
        send: SendFn,
        text: TextFn,
        capacity: int = 500,
        timeouts: MissionTimeouts | None = None,
        fence_capacity: int = 200,
        rally_capacity: int = 20,
    ) -> None:
        if min(capacity, fence_capacity, rally_capacity) < 1:
            raise ValueError(f"mission capacities must be >= 1, got {capacity}, "
                             f"{fence_capacity}, {rally_capacity}")
        self._send = send
        self._text = text
        self.capacity = capacity
        self.capacities = {_MISSION: capacity, _FENCE: fence_capacity, _RALLY: rally_capacity}
        self.timeouts = timeouts or MissionTimeouts()
        # wire items per type; the mission's seq 0 is the home row (empty = no mission)
        self._stores: dict[int, list[RawItem]] = {t: [] for t in _TYPES}
        self._uploads: dict[int, _Upload | None] = {t: None for t in _TYPES}
        self._last_done: dict[int, tuple[tuple[int, int, int], int] | None] = {
            t: None for t in _TYPES}  # (sender, count) of the last completed upload
        self.requests_sent: list[tuple[int, int]] = []  # (now_us, seq) of the current upload

    # --- state ----------------------------------------------------------------------------
    @property
    def count(self) -> int:
        """Wire count as a download reports it: home plus the items (1 = home only)."""
        return max(1, len(self._stores[_MISSION]))

    @property
    def total(self) -> int:
        """Mission items excluding home (MISSION_CURRENT.total)."""
        return max(0, len(self._stores[_MISSION]) - 1)

    @property
    def raw_items(self) -> tuple[RawItem, ...]:
        return tuple(self._stores[_MISSION])

    @property
    def uploading(self) -> bool:
        return self._uploads[_MISSION] is not None

    def stored(self, mission_type: int) -> tuple[RawItem, ...]:
        """The items of one mission type as received (mission: home row first)."""
        return tuple(self._stores[mission_type])

    def count_of(self, mission_type: int) -> int:
        """How many items a download of ``mission_type`` reports."""
        return self.count if mission_type == _MISSION else len(self._stores[mission_type])

    # --- helpers --------------------------------------------------------------------------
    def _ack(
        self,
        link_id: int,
        sysid: int,
        compid: int,
        result: MissionResult,
        mission_type: int = _MISSION,
    ) -> None:
        self._send(
            link_id,
            mav.MAVLink_mission_ack_message(
                target_system=sysid,
                target_component=compid,
                type=int(result),
                mission_type=mission_type,
            ),
        )

    def _request(self, up: _Upload, now_us: int) -> None:
        cls = (
            mav.MAVLink_mission_request_int_message
            if up.use_int
            else mav.MAVLink_mission_request_message
        )
        self._send(
            up.link_id,
            cls(
                target_system=up.sysid,
                target_component=up.compid,
                seq=up.next_seq,
                mission_type=up.mission_type,
            ),
        )
        up.last_request_us = now_us
        if up.mission_type == _MISSION:
            self.requests_sent.append((now_us, up.next_seq))

    def _abort(self, mission_type: int, result: MissionResult | None, reason: str) -> None:
        up = self._uploads[mission_type]
        self._uploads[mission_type] = None
        if up is None:
            return
        if result is not None:
            self._ack(up.link_id, up.sysid, up.compid, result, mission_type)
        what = _TYPE_NAMES[mission_type]
        self._text(
            up.link_id, Severity.WARNING,
            f"{what} upload failed: {reason}; previous {what.lower()} kept",
        )

    def _stored_command(self, mission_type: int, items: list[RawItem], origin: Origin,
                        snap: VehicleSnapshot | None) -> Command:
        """The vehicle's notification for a stored list (checks the whole list: ItemError)."""
        if mission_type == _MISSION:
            if not items:
                return MissionCleared(origin=origin)
            return MissionUploaded(items=tuple(to_mission_item(r) for r in items[1:]),
                                   origin=origin)
        home = snap.home if snap is not None else frames.PX4_DEFAULT_HOME
        if mission_type == _FENCE:
            fence_items = tuple(to_fence_item(r) for r in items)
            try:
                zones_from_items(fence_items, home)
            except ValueError as err:
                raise ItemError(MissionResult.INVALID, str(err)) from None
            return FenceUploaded(items=fence_items, origin=origin)
        return RallyUploaded(items=tuple(to_rally_item(r, home) for r in items), origin=origin)

    # --- handlers -------------------------------------------------------------------------
    def on_count(self, msg, origin: Origin, now_us: int,
                 snap: VehicleSnapshot | None = None) -> list[Command]:
        link, sysid, compid = origin.link_id, origin.sysid, origin.compid
        mtype = msg.mission_type
        if mtype not in _TYPES:
            self._ack(link, sysid, compid, MissionResult.UNSUPPORTED, mtype)
            return []
        up = self._uploads[mtype]
        if up is not None and up.sender() != (link, sysid, compid):
            self._ack(link, sysid, compid, MissionResult.DENIED, mtype)
            return []
        self._uploads[mtype] = None
        if msg.count == 0:
            self._stores[mtype] = []
            self._ack(link, sysid, compid, MissionResult.ACCEPTED, mtype)
            return [self._stored_command(mtype, [], origin, snap)]
        capacity = self.capacities[mtype]
        if msg.count > capacity:
            self._ack(link, sysid, compid, MissionResult.NO_SPACE, mtype)
            self._text(
                link,
                Severity.WARNING,
                f"{_TYPE_NAMES[mtype]} of {msg.count} items exceeds capacity {capacity}",
            )
            return []
        if mtype == _MISSION:
            self.requests_sent = []
        up = _Upload(mtype, link, sysid, compid, msg.count, [], now_us, now_us)
        self._uploads[mtype] = up
        self._request(up, now_us)
        return []

    def on_item(
        self, msg, origin: Origin, now_us: int, snap: VehicleSnapshot | None
    ) -> list[Command]:
        link, sysid, compid = origin.link_id, origin.sysid, origin.compid
        mtype = msg.mission_type
        if mtype not in _TYPES:
            self._ack(link, sysid, compid, MissionResult.UNSUPPORTED, mtype)
            return []
        up = self._uploads[mtype]
        if up is None or up.sender() != (link, sysid, compid):
            if mtype == _MISSION and msg.current == _GUIDED_GOTO:
                return self._guided_goto(msg, origin, snap)
            if self._last_done[mtype] == ((link, sysid, compid), msg.seq + 1):
                self._ack(link, sysid, compid, MissionResult.ACCEPTED, mtype)  # our ACK was lost
            return []
        if msg.seq < up.next_seq:
            return []  # duplicate: already stored
        if msg.seq > up.next_seq:
            self._ack(link, sysid, compid, MissionResult.INVALID_SEQUENCE, mtype)
            return []
        raw = RawItem.from_msg(msg)
        up.use_int = raw.is_int
        check = {_MISSION: to_mission_item, _FENCE: to_fence_item,
                 _RALLY: lambda r: to_rally_item(r, frames.PX4_DEFAULT_HOME)}[mtype]
        if mtype != _MISSION or raw.seq > 0:
            try:
                checked = check(raw)
                if mtype == _MISSION:
                    check_reach(checked, snap.home if snap is not None else None)
            except ItemError as err:
                self._abort(mtype, err.result, str(err))
                return []
        up.items.append(raw)
        up.retries = 0
        if up.next_seq < up.count:
            self._request(up, now_us)
            return []
        # complete: check the whole list, then swap atomically
        try:
            stored = self._stored_command(mtype, up.items, origin, snap)
        except ItemError as err:
            self._abort(mtype, err.result, str(err))
            return []
        self._uploads[mtype] = None
        self._stores[mtype] = up.items
        self._last_done[mtype] = (up.sender(), up.count)
        self._ack(link, sysid, compid, MissionResult.ACCEPTED, mtype)
        return [stored]

    def on_ack(self, msg, origin: Origin) -> None:
        """A MISSION_ACK from the GCS: end of a download, or the uploader giving up."""
        mtype = msg.mission_type
        up = self._uploads.get(mtype)
        if up is not None and up.sender() == (origin.link_id, origin.sysid, origin.compid):
            if msg.type != MissionResult.ACCEPTED:
                self._abort(mtype, None, "cancelled by the ground station")

    def on_request_list(self, msg, origin: Origin) -> None:
        mtype = msg.mission_type
        if mtype not in _TYPES:
            self._ack(origin.link_id, origin.sysid, origin.compid, MissionResult.UNSUPPORTED,
                      mtype)
            return
        self._send(
            origin.link_id,
            mav.MAVLink_mission_count_message(
                target_system=origin.sysid,
                target_component=origin.compid,
                count=self.count_of(mtype),
                mission_type=mtype,
            ),
        )

    def home_item(self, snap: VehicleSnapshot | None) -> RawItem:
        """Wire item 0: the current home (or the uploaded row 0 while home is not set)."""
        if snap is not None and snap.home_set:
            home = snap.home
            return RawItem(
                0,
                mav.MAV_FRAME_GLOBAL,
                mav.MAV_CMD_NAV_WAYPOINT,
                0,
                1,
                0.0,
                0.0,
                0.0,
                0.0,
                frames.deg_to_e7(home.lat_deg),
                frames.deg_to_e7(home.lon_deg),
                home.alt_amsl_m,
                True,
            )
        if self._stores[_MISSION]:
            return self._stores[_MISSION][0]
        return RawItem(
            0,
            mav.MAV_FRAME_GLOBAL,
            mav.MAV_CMD_NAV_WAYPOINT,
            0,
            1,
            0.0,
            0.0,
            0.0,
            0.0,
            0,
            0,
            0.0,
            True,
        )

    def on_request(self, msg, origin: Origin, snap: VehicleSnapshot | None) -> None:
        """MISSION_REQUEST_INT / MISSION_REQUEST: send the item (int form for _INT)."""
        mtype = msg.mission_type
        if mtype not in _TYPES or msg.seq >= self.count_of(mtype):
            self._ack(
                origin.link_id,
                origin.sysid,
                origin.compid,
                MissionResult.INVALID_SEQUENCE if mtype in _TYPES else MissionResult.UNSUPPORTED,
                mtype,
            )
            return
        if mtype == _MISSION and msg.seq == 0:
            raw = self.home_item(snap)
        else:
            raw = self._stores[mtype][msg.seq]
        raw = replace(raw, current=0)
        int_form = msg.get_type() == "MISSION_REQUEST_INT"
        self._send(origin.link_id, raw.to_msg(int_form, (origin.sysid, origin.compid), mtype))

    def on_clear_all(self, msg, origin: Origin, snap: VehicleSnapshot | None = None
                     ) -> list[Command]:
        mtype = msg.mission_type
        if mtype == mav.MAV_MISSION_TYPE_ALL:
            cleared = list(_TYPES)
        elif mtype in _TYPES:
            cleared = [mtype]
        else:
            self._ack(origin.link_id, origin.sysid, origin.compid, MissionResult.UNSUPPORTED,
                      mtype)
            return []
        out: list[Command] = []
        for t in cleared:
            if self._uploads[t] is not None:
                self._abort(t, MissionResult.OPERATION_CANCELLED, f"{_TYPE_NAMES[t]} cleared")
            self._stores[t] = []
            out.append(self._stored_command(t, [], origin, snap))
        self._ack(origin.link_id, origin.sysid, origin.compid, MissionResult.ACCEPTED, mtype)
        return out

    def check_set_current(self, seq: int) -> str | None:
        """None if ``seq`` can become the current item, else the reason."""
        if self.total == 0:
            return "no mission on the vehicle"
        if not 1 <= seq <= self.total:
            return f"item {seq} does not exist (mission has items 1..{self.total})"
        return None

    def on_set_current(self, msg, origin: Origin) -> list[Command]:
        reason = self.check_set_current(msg.seq)
        if reason is not None:
            self._text(origin.link_id, Severity.WARNING, f"MISSION_SET_CURRENT refused: {reason}")
            return []
        return [MissionSetCurrent(seq=msg.seq, origin=origin)]

    def _guided_goto(self, msg, origin: Origin, snap: VehicleSnapshot | None) -> list[Command]:
        raw = RawItem.from_msg(msg)
        link, sysid, compid = origin.link_id, origin.sysid, origin.compid
        if snap is None:
            self._ack(link, sysid, compid, MissionResult.ERROR)
            return []
        if raw.frame not in (
            mav.MAV_FRAME_GLOBAL,
            mav.MAV_FRAME_GLOBAL_INT,
            mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        ):
            self._ack(link, sysid, compid, MissionResult.UNSUPPORTED_FRAME)
            return []
        lat, lon, alt = raw.x_float(), raw.y_float(), float(raw.z)
        try:
            pos, alt_rel = geodetic_target(snap.frame_origin, lat, lon, alt,
                                           raw.frame in _RELATIVE_FRAMES, snap.home.alt_amsl_m)
        except SetpointError as err:
            self._ack(link, sysid, compid, MissionResult.INVALID)
            self._text(link, Severity.WARNING, f"Guided target refused: {err}")
            return []
        goto_origin = replace(origin, reply=ReplyKind.MISSION_ACK)
        return [
            Reposition(
                lat_deg=lat,
                lon_deg=lon,
                alt_m=alt_rel,
                pos_enu_m=pos,
                change_mode=True,
                origin=goto_origin,
            )
        ]

    # --- timers ---------------------------------------------------------------------------
    def poll(self, now_us: int) -> None:
        """Re-request a missing item after ``retry_us``; give up after ``max_retries``."""
        for mtype, up in self._uploads.items():
            if up is None or now_us - up.last_request_us < self.timeouts.retry_us:
                continue
            if up.retries >= self.timeouts.max_retries:
                self._abort(
                    mtype,
                    MissionResult.OPERATION_CANCELLED,
                    f"no item {up.next_seq} after {up.retries + 1} requests",
                )
                continue
            up.retries += 1
            self._request(up, now_us)
