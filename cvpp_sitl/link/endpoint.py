"""The sans-I/O MAVLink endpoint of the vehicle: datagrams in -> commands out, state -> datagrams.

No sockets, no clock: the runtime passes every received datagram with the link it came on and
the simulated time, and polls for what is due with a :class:`VehicleSnapshot`::

    ep = MavlinkEndpoint(params, sysid=1, compid=1)
    for cmd in ep.receive(datagram, link_id, now_us):   # typed commands, all values finite
        ...                                             # the vehicle decides, then, if
        ep.complete(cmd, MavResult.ACCEPTED)            # cmd.needs_completion: one ACK goes out
    for link_id, data in ep.poll(snapshot, now_us):     # replies, telemetry, retries
        transport.send(link_id, data)                   # link_id None = every link

What the endpoint answers by itself (no completion needed): HEARTBEAT stream, telemetry streams
and their rates (SET_MESSAGE_INTERVAL 511, GET_MESSAGE_INTERVAL 510, REQUEST_DATA_STREAM),
REQUEST_MESSAGE 512 and REQUEST_AUTOPILOT_CAPABILITIES 520 (AUTOPILOT_VERSION), GET_HOME_POSITION
410, DO_SET_MISSION_CURRENT 224, DO_CHANGE_SPEED with "no change", DO_FLIGHTTERMINATION with
param1 0, the parameter protocol
(:mod:`.param_service`), the mission protocol (:mod:`.mission_service`: mission, fence, rally),
TIMESYNC, MAVLink FTP read-only (:mod:`.ftp_service`: the parameter metadata named by
COMPONENT_METADATA, :mod:`.param_metadata`; ``@PARAM/param.pck`` is NAKed at once, so
QGroundControl and MAVProxy fall back to PARAM_REQUEST_LIST), and REQUEST_MESSAGE of a message
the vehicle does not have with UNSUPPORTED alone (no STATUSTEXT: QGroundControl asks for several
at connect). Every COMMAND_LONG / COMMAND_INT gets
exactly one COMMAND_ACK, addressed to its sender on its link: UNSUPPORTED for unknown commands,
DENIED with a STATUSTEXT for bad arguments (NaN, infinity, out of range), or the vehicle's result
through :meth:`MavlinkEndpoint.complete`. A retransmission (``confirmation`` > 0) of a command
that is still waiting for the vehicle is not executed again (the coming ACK answers it); one of
a command answered within ``command_retry_window_us`` gets the same ACK again.

Messages addressed to another system (``target_system`` not ours and not 0), or to another
component of ours (except mission messages, which old GCSs address to component 190), are
ignored, as are our own messages looped back. Pilot input (RC_CHANNELS_OVERRIDE, MANUAL_CONTROL),
attitude targets, CONDITION_YAW, DO_SET_ROI* and DO_SET_HOME are decoded by
:mod:`.pilot_decode`. Each datagram is parsed with a fresh parser
(:func:`cvpp_sitl.link.dialect.parse_datagram`): a bad datagram costs only itself. A handler that
raises (a bug) is counted in ``stats.handler_errors`` and logged, never propagated.

Outgoing messages share one sequence counter (not one per link); HEARTBEAT from compid 1 type
QUADROTOR autopilot ARDUPILOTMEGA with ArduCopter's base_mode (:mod:`.telemetry`). The runtime
must also call :meth:`MavlinkEndpoint.heartbeat` on a wall-clock timer (>= 1 Hz wall) when the
simulation runs slower than real time: the streamed HEARTBEAT is 1 Hz of simulated time.
"""

from __future__ import annotations

import itertools
import logging
import math
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, fields

from cvpp_sitl import __version__
from cvpp_sitl.autopilot.commands import (
    Arm,
    ChangeSpeed,
    ClearFault,
    Command,
    Disarm,
    FenceEnable,
    FenceEnableAction,
    InjectFault,
    Land,
    MissionSetCurrent,
    MissionStart,
    MissionUploaded,
    Origin,
    ParamStorage,
    PositionTarget,
    Reboot,
    ReplyKind,
    Reposition,
    ReturnToLaunch,
    SetMode,
    StorageAction,
    Takeoff,
)
from cvpp_sitl.autopilot.paramstore import ParamStore
from cvpp_sitl.autopilot.snapshot import VehicleSnapshot
from cvpp_sitl.autopilot.vocabulary import CopterMode, Severity
from cvpp_sitl.model import frames

from . import telemetry
from .command_decode import (
    FORCE_ARM_MAGIC,
    FORCE_DISARM_MAGIC,
    MAX_SPEED_M_S,
    MAX_TAKEOFF_ALT_M,
    MAX_YAW_DEG,
    MIN_SPEED_M_S,
    CommandArgs,
    Refused,
    decode_do_set_mode,
    decode_fault,
    decode_set_mode_message,
    decode_speed,
    finite,
    integer,
)
from .dialect import MavResult, MissionResult, Packer, parse_datagram
from .dialect import mavlink as mav
from .ftp_service import FtpService
from .mission_service import MissionService, MissionTimeouts
from .param_metadata import GENERAL_PATH, metadata_files
from .param_service import ParamService
from .pilot_decode import (
    decode_attitude_target,
    decode_condition_yaw,
    decode_manual_control,
    decode_rc_override,
    decode_set_home,
    decode_set_roi,
)
from .ratelimit import RateLimiter
from .setpoints import SetpointError, decode_global_int, decode_local_ned, geodetic_target
from .signing import Signing, Verdict, log_safe

__all__ = ["MavlinkEndpoint", "EndpointStats", "CAPABILITIES", "FLIGHT_SW_VERSION"]

log = logging.getLogger(__name__)

MessageHook = Callable[[str, "int | None", int, bytes, "mav.MAVLink_message"], None]
TextHook = Callable[["int | None", Severity, str], None]

CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE  # geofence upload/download (mission_type 1)
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY  # rally points (mission_type 2)
    | mav.MAV_PROTOCOL_CAPABILITY_FTP  # MAVLink FTP, read-only: the component metadata
)


def _sw_version(major: int, minor: int, patch: int,
                kind: int = mav.FIRMWARE_VERSION_TYPE_OFFICIAL) -> int:
    return (major << 24) | (minor << 16) | (patch << 8) | kind


# The ArduCopter protocol level we emulate (clients gate features on it: QGroundControl picks
# ArduCopter 4.5's parameter names, RTL_ALT not RTL_ALT_M); our own version goes in
# middleware_sw_version. The type is DEV: for an OFFICIAL version older than ArduPilot's latest
# stable release QGroundControl shows "Vehicle is not running latest stable firmware!" at
# connect (FirmwarePlugin::checkIfIsLatestStable), a warning that means nothing here.
FLIGHT_SW_VERSION = _sw_version(4, 5, 0, mav.FIRMWARE_VERSION_TYPE_DEV)
_OWN_VERSION = _sw_version(*(int(p) for p in __version__.split(".")[:3]))

_MISSION_MESSAGES = frozenset(
    {
        "MISSION_COUNT",
        "MISSION_ITEM",
        "MISSION_ITEM_INT",
        "MISSION_REQUEST",
        "MISSION_REQUEST_INT",
        "MISSION_REQUEST_LIST",
        "MISSION_ACK",
        "MISSION_CLEAR_ALL",
        "MISSION_SET_CURRENT",
    }
)
_STATUSTEXT_LEN = 50
_INT32_MAX = 2**31 - 1



@dataclass
class EndpointStats:
    """Counters for logs and tests."""

    rx_datagrams: int = 0
    rx_messages: int = 0
    rx_errors: int = 0  # bad frames, CRC errors, junk
    rx_ignored: int = 0  # not addressed to us, or our own
    handler_errors: int = 0  # exceptions inside a handler (bugs), logged
    nonfinite_dropped: int = 0  # commands dropped by the last-line finite check (bugs)
    texts_suppressed: int = 0  # refusal STATUSTEXTs not sent (rate limit per peer and kind)
    rx_unauthenticated: int = 0  # refused by signing (unsigned, bad signature, old timestamp)
    hook_errors: int = 0  # exceptions raised by the on_message hook
    tx_messages: int = 0
    commands_out: int = 0


def _all_finite(cmd: Command) -> bool:
    """True if every float in the command's fields is finite (MissionUploaded: see commands)."""
    if isinstance(cmd, MissionUploaded):
        return True  # MissionItem refuses infinities itself; NaN params mean "default"
    for f in fields(cmd):
        value = getattr(cmd, f.name)
        values = value if isinstance(value, tuple) else (value,)
        for v in values:
            if isinstance(v, float) and not math.isfinite(v):
                return False
    return True


class MavlinkEndpoint:
    """The vehicle's MAVLink endpoint. See the module docstring for the protocol behaviour.

    ``params`` is shared with the runtime (the endpoint reads SYS_FAILURE_EN and VEH_PITCH_LIM and
    serves the parameter protocol from it). ``on_message(direction, link_id, now_us, raw, msg)``
    is called for every message received (``"in"``) and sent (``"out"``; ``link_id`` None =
    every link); an exception in it is counted in ``stats.hook_errors`` and logged once.
    Timers: ``mission_timeouts`` (upload retries), ``command_retry_window_us`` (how long an
    answered command is remembered for confirmation retransmissions).
    """

    def __init__(
        self,
        params: ParamStore,
        sysid: int = 1,
        compid: int = 1,
        *,
        mission_capacity: int = 500,
        mission_timeouts: MissionTimeouts | None = None,
        param_burst: int = 5,
        command_retry_window_us: int = 5_000_000,
        on_message: MessageHook | None = None,
        signing: Signing | None = None,
    ) -> None:
        if not 1 <= sysid <= 255 or not 1 <= compid <= 255:
            raise ValueError(f"sysid and compid must be in 1..255, got {sysid}, {compid}")
        self.params = params
        #: MAVLink 2 signing (:mod:`.signing`): off unless given a key
        self.signing = signing if signing is not None else Signing()
        self.sysid = sysid
        self.compid = compid
        self.on_message = on_message
        #: called as on_text(link_id, severity, text) for every STATUSTEXT queued, whole (before
        #: it is cut into 50-character chunks): the runtime's /log topic and terminal
        self.on_text: TextHook | None = None
        self.stats = EndpointStats()
        self.streams = telemetry.StreamScheduler()
        self.command_retry_window_us = command_retry_window_us
        self._packer = Packer(sysid, compid)
        self._outbox: list[tuple[int | None, bytes]] = []
        self._now_us = 0
        self._snap: VehicleSnapshot | None = None
        # where poll() was given a source: the vehicle's snapshot on demand (see _snapshot)
        self._snap_source: Callable[[], VehicleSnapshot] | None = None
        self._snap_stale = False  # the vehicle changed since the source's last snapshot
        self._tokens = itertools.count(1)
        self._pending: dict[int, tuple[int, int, int, int]] = {}  # token -> command key
        self._recent: dict[tuple[int, int, int, int], tuple[MavResult, int]] = {}
        self._one_shots: dict[int, None] = {}  # msg ids to send at the next poll (ordered)
        #: refusal STATUSTEXTs per (peer, kind): one a second per kind, five per peer
        self.refusal_limits = RateLimiter()
        self._statustext_id = 0
        self.last_gcs_heartbeat_us: int | None = None
        #: True when the last datagram given to receive() held a frame valid for this vehicle
        #: (decoded, not our own echo; signed if signing is on): the transport then confirms
        #: its sender as a peer that gets telemetry
        self.last_datagram_valid = False
        self.gcs_heartbeats: dict[tuple[int, int, int], int] = {}  # (link, sys, comp) -> now_us
        self.param_service = ParamService(params, self._send, self._limited_text("PARAM"),
                                          burst=param_burst)
        self.mission = MissionService(self._send, self._limited_text("MISSION"),
                                      mission_capacity, mission_timeouts)
        # MAVLink FTP, read-only: the component metadata (parameter units, ranges, labels)
        self.ftp = FtpService(self._send, metadata_files(params.definitions))
        self._general_metadata_crc = zlib.crc32(self.ftp.files[GENERAL_PATH])
        self._handlers: dict[str, Callable] = {
            "HEARTBEAT": self._on_heartbeat,
            "SETUP_SIGNING": self._on_setup_signing,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_MODE": self._on_set_mode,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "MISSION_COUNT": self._on_mission_count,
            "MISSION_ITEM": self._on_mission_item,
            "MISSION_ITEM_INT": self._on_mission_item,
            "MISSION_REQUEST": self._on_mission_request,
            "MISSION_REQUEST_INT": self._on_mission_request,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_ACK": self._on_mission_ack,
            "MISSION_CLEAR_ALL": self._on_mission_clear_all,
            "MISSION_SET_CURRENT": self._on_mission_set_current,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_position_target,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "TIMESYNC": self._on_timesync,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
            # pilot input (issue 12)
            "RC_CHANNELS_OVERRIDE": self._on_rc_override,
            "MANUAL_CONTROL": self._on_manual_control,
            "SET_ATTITUDE_TARGET": self._on_attitude_target,
        }
        self._commands: dict[int, Callable[[CommandArgs, Origin], object]] = {
            mav.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mav.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mav.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mav.MAV_CMD_NAV_LAND: lambda a, o: Land(origin=o),
            mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda a, o: ReturnToLaunch(origin=o),
            mav.MAV_CMD_MISSION_START: self._cmd_mission_start,
            mav.MAV_CMD_DO_CHANGE_SPEED: self._cmd_change_speed,
            mav.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
            mav.MAV_CMD_INJECT_FAILURE: self._cmd_inject_failure,
            mav.MAV_CMD_DO_SET_MISSION_CURRENT: self._cmd_set_mission_current,
            mav.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_capabilities,
            mav.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mav.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mav.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home_position,
            mav.MAV_CMD_PREFLIGHT_STORAGE: self._cmd_preflight_storage,
            mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: self._cmd_reboot,
            mav.MAV_CMD_DO_FENCE_ENABLE: self._cmd_fence_enable,
            # heading and home (issue 12)
            mav.MAV_CMD_CONDITION_YAW: lambda a, o: decode_condition_yaw(a, o),
            mav.MAV_CMD_DO_SET_ROI: lambda a, o: decode_set_roi(a, self._snapshot(), o),
            mav.MAV_CMD_DO_SET_ROI_LOCATION: lambda a, o: decode_set_roi(a, self._snapshot(), o),
            mav.MAV_CMD_DO_SET_ROI_NONE: lambda a, o: decode_set_roi(a, self._snapshot(), o),
            mav.MAV_CMD_DO_SET_HOME: lambda a, o: decode_set_home(a, self._snapshot(), o),
            mav.MAV_CMD_NAV_LOITER_UNLIM: lambda a, o: SetMode(custom_mode=CopterMode.LOITER,
                                                               origin=o),  # ArduCopter's
            mav.MAV_CMD_DO_FLIGHTTERMINATION: self._cmd_flight_termination,
        }

    # ======================================================================================
    # public API
    # ======================================================================================
    @property
    def now_us(self) -> int:
        """Latest simulated time seen by receive() or poll()."""
        return self._now_us

    @property
    def last_snapshot(self) -> VehicleSnapshot | None:
        """The vehicle's state the endpoint works from now (None: none yet)."""
        return self._snapshot()

    def observe(self, snapshot: VehicleSnapshot) -> None:
        """Remember the vehicle's state (home, position) without polling: for the checks of
        requests that come before the first :meth:`poll` (a mission preloaded at start)."""
        self._snap_source = None
        self._snap = snapshot

    @property
    def pending_count(self) -> int:
        """Commands handed out that still wait for complete()."""
        return len(self._pending)

    def receive(self, datagram: bytes, link_id: int, now_us: int) -> list[Command]:
        """Parse one datagram from ``link_id`` at simulated ``now_us``; return the commands.

        Replies (ACKs, PARAM_VALUE, mission requests...) are queued for :meth:`flush` /
        :meth:`poll`. Never raises for any datagram content.
        """
        self._now_us = max(self._now_us, now_us)
        self.stats.rx_datagrams += 1
        self.last_datagram_valid = False
        messages, errors = parse_datagram(bytes(datagram))
        self.stats.rx_errors += errors
        out: list[Command] = []
        for msg in messages:
            self.stats.rx_messages += 1
            # link_id < 0: the runtime itself (a --mission preloaded at start), no peer
            verdict = self.signing.check(msg) if link_id >= 0 else Verdict.ACCEPTED
            if verdict not in (Verdict.ACCEPTED, Verdict.UNSIGNED_ALLOWED):
                # never reaches the vehicle, nor the log's /mavlink/in (what the vehicle heard)
                self.stats.rx_unauthenticated += 1
                self.refusal(link_id, "SIGNING", f"{msg.get_type()} refused: {verdict.value} "
                                                 "(signing is on)")
                continue
            if self.on_message is not None:
                self._hook("in", link_id, now_us, log_safe(bytes(msg.get_msgbuf())),
                           _redacted(msg))
            if not self._is_own(msg):
                self.last_datagram_valid = True
            if not self._accepts(msg):
                self.stats.rx_ignored += 1
                continue
            handler = self._handlers.get(msg.get_type())
            if handler is None:
                continue
            try:
                produced = handler(msg, link_id, now_us) or []
            except Exception:  # noqa: BLE001 - a bug must not take the vehicle down
                self.stats.handler_errors += 1
                log.exception("MAVLink handler for %s failed", msg.get_type())
                continue
            out.extend(self._release(produced))
        return out

    def complete(self, cmd: Command, result: int, text: str | None = None) -> bool:
        """Report the vehicle's decision on ``cmd``: exactly one ACK goes to its sender.

        ``result`` is a MAV_RESULT (:class:`~cvpp_sitl.link.dialect.MavResult`); ``text`` goes out
        as a STATUSTEXT (INFO if accepted, else WARNING). Returns False if ``cmd`` was already
        completed. ValueError if ``cmd`` is a notification (``needs_completion`` False).
        """
        if not cmd.needs_completion:
            raise ValueError(f"{type(cmd).__name__} is a notification; it needs no complete()")
        result = MavResult(result)
        key = self._pending.pop(cmd.origin.token, None)
        if key is None:
            return False
        origin = cmd.origin
        if origin.reply == ReplyKind.COMMAND_ACK:
            self._command_ack(origin, result)
            self._remember(key, result)
        elif origin.reply == ReplyKind.MISSION_ACK:
            self._send(
                origin.link_id,
                mav.MAVLink_mission_ack_message(
                    target_system=origin.sysid,
                    target_component=origin.compid,
                    type=int(_mission_result(result)),
                    mission_type=mav.MAV_MISSION_TYPE_MISSION,
                ),
            )
        if text:
            if result == MavResult.ACCEPTED:
                self._text(None, Severity.INFO, text)
            else:  # to everyone, as ArduPilot's PreArm texts, but limited per requester
                self.refusal(origin.link_id, ("COMMAND", origin.command), text, to_all=True)
        return True

    def poll(
        self, snapshot: VehicleSnapshot | Callable[[], VehicleSnapshot],
        now_us: int | None = None,
    ) -> list[tuple[int | None, bytes]]:
        """Everything due at ``now_us`` (default ``snapshot.now_us``): queued replies, one-shot
        requests, telemetry streams, parameter lists, mission retries. Clears the queue.

        ``snapshot``: the vehicle now, or a function that gives it (then ``now_us`` is
        needed). A function is called only when something needs the vehicle's state (a stream
        due, a request's check), at most once per simulated time or :meth:`invalidate_snapshot`:
        most polls send nothing and building a snapshot is a sixth of a period's work (issue
        14), and a command arriving between polls is checked against the vehicle as its last
        change left it, not as it was at the last stream."""
        if callable(snapshot):
            if now_us is None:
                raise TypeError("poll(source) needs now_us")
            self._snap_source = snapshot
            now = now_us
        else:
            self._snap_source = None
            self._snap = snapshot
            now = snapshot.now_us if now_us is None else now_us
        self._now_us = max(self._now_us, now)
        self.mission.poll(now)
        self.param_service.poll()
        for msg_id in list(self._one_shots):
            msg = self._encode_one_shot(msg_id, self._snapshot())
            if msg is not None:
                self._send(None, msg)
        self._one_shots.clear()
        due = self.streams.due(now)
        if due:
            snap = self._snapshot()
            for msg_id in due:
                msg = telemetry.encode(msg_id, snap)
                if msg is not None:
                    self._send(None, msg)
        return self.flush()

    def flush(self) -> list[tuple[int | None, bytes]]:
        """The queued datagrams (link_id or None = every link, bytes), and clear the queue."""
        out, self._outbox = self._outbox, []
        return out

    def heartbeat(self) -> None:
        """Queue a HEARTBEAT now (for the runtime's wall-clock timer)."""
        self._send(None, telemetry.heartbeat(self._snapshot_or_default()))

    def statustext(self, severity: int, text: str, link_id: int | None = None) -> None:
        """Queue a STATUSTEXT (split into 50-character chunks if longer) to one or every link."""
        self._text(link_id, Severity(severity), text)

    def mission_item_reached(self, seq: int) -> None:
        """Queue MISSION_ITEM_REACHED(seq) to every link (wire seq, 1..n)."""
        self._send(None, mav.MAVLink_mission_item_reached_message(seq=int(seq) & 0xFFFF))

    def set_mission_current(self, seq: int) -> None:
        """Queue MISSION_CURRENT(seq) now (the executor moved on), besides the stream."""
        self._send(None, telemetry.mission_current(self._snapshot_or_default(), seq=seq))

    def send_home_position(self) -> None:
        """Queue HOME_POSITION for the next poll (home moved: clients learn it at once)."""
        self._one_shots[mav.MAVLINK_MSG_ID_HOME_POSITION] = None

    def announce_param(self, name: str) -> None:
        """Queue PARAM_VALUE of ``name`` to every link (after the runtime changed it)."""
        self.param_service.announce(name)

    # ======================================================================================
    # plumbing
    # ======================================================================================
    def invalidate_snapshot(self) -> None:
        """The vehicle changed (a command decided, a control period run): the next need of its
        state asks the source :meth:`poll` was given again."""
        self._snap_stale = True

    def _snapshot(self) -> VehicleSnapshot | None:
        """The vehicle now: from the source :meth:`poll` was given, built when first needed
        after a change (:meth:`invalidate_snapshot`) or a later simulated time; else the last
        snapshot given (None: none yet)."""
        src = self._snap_source
        if src is not None and (self._snap_stale or self._snap is None
                                or self._snap.now_us < self._now_us):
            self._snap = src()
            self._snap_stale = False
        return self._snap

    def _snapshot_or_default(self) -> VehicleSnapshot:
        snap = self._snapshot()
        return snap if snap is not None else VehicleSnapshot(now_us=self._now_us)

    def _send(self, link_id: int | None, msg: mav.MAVLink_message) -> None:
        data = self._packer.pack(msg)
        self._outbox.append((link_id, self.signing.sign(data)))
        self.stats.tx_messages += 1
        if self.on_message is not None:  # logged without the signature (signing.log_safe)
            self._hook("out", link_id, self._now_us, data, msg)

    def _hook(self, direction: str, link_id: int | None, now_us: int, raw: bytes, msg) -> None:
        try:
            self.on_message(direction, link_id, now_us, raw, msg)
        except Exception:  # noqa: BLE001 - a failing recorder must not take the link down
            self.stats.hook_errors += 1
            if self.stats.hook_errors == 1:
                log.exception("on_message hook failed (further failures are only counted)")

    def _text(self, link_id: int | None, severity: Severity, text: str) -> None:
        if self.on_text is not None:
            try:
                self.on_text(link_id, severity, text)
            except Exception:  # noqa: BLE001 - a failing listener must not take the link down
                self.stats.hook_errors += 1
                log.exception("on_text hook failed")
        raw = text.encode("ascii", "replace")
        if len(raw) <= _STATUSTEXT_LEN:
            self._send(link_id, mav.MAVLink_statustext_message(severity=int(severity), text=raw))
            return
        self._statustext_id = self._statustext_id % 65535 + 1
        chunks = [raw[i : i + _STATUSTEXT_LEN] for i in range(0, len(raw), _STATUSTEXT_LEN)]
        for n, chunk in enumerate(chunks):
            self._send(
                link_id,
                mav.MAVLink_statustext_message(
                    severity=int(severity), text=chunk, id=self._statustext_id, chunk_seq=n
                ),
            )

    def refusal(self, link_id: int | None, kind, text: str, to_all: bool = False,
                severity: Severity = Severity.WARNING) -> bool:
        """A STATUSTEXT explaining a refusal to ``link_id`` (or to every link), unless that
        peer had one of this ``kind`` within the last second, or five of any kind
        (:class:`~.ratelimit.RateLimiter`). True if it was sent."""
        if not self.refusal_limits.allow(link_id, kind, self._now_us):
            self.stats.texts_suppressed += 1
            return False
        self._text(None if to_all else link_id, severity, text)
        return True

    def _limited_text(self, kind: str):
        """A service's text function whose texts to one link are limited as refusals."""

        def text(link_id: int | None, severity: Severity, message: str) -> None:
            if link_id is None:
                self._text(None, severity, message)
            else:
                self.refusal(link_id, kind, message, severity=severity)

        return text

    def _is_own(self, msg) -> bool:
        return msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == self.compid

    def _accepts(self, msg) -> bool:
        if self._is_own(msg):
            return False  # our own message looped back
        target_system = getattr(msg, "target_system", None)
        if target_system is not None and target_system not in (0, self.sysid):
            return False
        target_component = getattr(msg, "target_component", None)
        if (
            target_component is not None
            and target_component not in (0, self.compid)
            and msg.get_type() not in _MISSION_MESSAGES
        ):
            return False
        return True

    def _origin(
        self, msg, link_id: int, now_us: int, reply: ReplyKind = ReplyKind.NONE, command: int = 0
    ) -> Origin:
        return Origin(
            link_id=link_id,
            sysid=msg.get_srcSystem(),
            compid=msg.get_srcComponent(),
            reply=reply,
            command=command,
            token=next(self._tokens),
            now_us=now_us,
        )

    def _release(self, produced: Iterable[Command]) -> list[Command]:
        """Last-line finite check, then register the commands that wait for complete()."""
        out = []
        for cmd in produced:
            if not _all_finite(cmd):
                self.stats.nonfinite_dropped += 1
                log.error("dropped a command with a non-finite value: %r", cmd)
                continue
            if cmd.needs_completion:
                o = cmd.origin
                self._pending[o.token] = (o.link_id, o.sysid, o.compid, o.command)
            out.append(cmd)
        self.stats.commands_out += len(out)
        return out

    def _command_ack(self, origin: Origin, result: MavResult) -> None:
        self._send(
            origin.link_id,
            mav.MAVLink_command_ack_message(
                command=origin.command,
                result=int(result),
                progress=0,
                result_param2=0,
                target_system=origin.sysid,
                target_component=origin.compid,
            ),
        )

    def _remember(self, key: tuple[int, int, int, int], result: MavResult) -> None:
        self._recent[key] = (result, self._now_us)
        if len(self._recent) > 1024:  # forget what no retransmission can still refer to
            cutoff = self._now_us - self.command_retry_window_us
            self._recent = {k: v for k, v in self._recent.items() if v[1] >= cutoff}

    # ======================================================================================
    # message handlers: (msg, link_id, now_us) -> list[Command] | None
    # ======================================================================================
    def _on_heartbeat(self, msg, link_id: int, now_us: int):
        if msg.type == mav.MAV_TYPE_GCS:
            self.last_gcs_heartbeat_us = now_us
            self.gcs_heartbeats[(link_id, msg.get_srcSystem(), msg.get_srcComponent())] = now_us

    def _on_setup_signing(self, msg, link_id: int, now_us: int):
        """SETUP_SIGNING: accepted only while signing is on (the message then passed the
        signature check: a holder of the key changes it, or an all-zero key and timestamp turn
        signing off); with signing off it is refused, since anyone could send it (the key comes
        from ``--signing-key``). Addressed to this system only, never broadcast."""
        if msg.target_system != self.sysid:
            return
        if not self.signing.enabled:
            self.refusal(link_id, "SETUP_SIGNING", "SETUP_SIGNING refused: signing is off; "
                                                   "start the vehicle with --signing-key")
            return
        key = bytes(msg.secret_key)
        if not any(key) and msg.initial_timestamp == 0:
            self.signing.set_key(None)
            self._text(link_id, Severity.NOTICE, "Signing disabled")
            return
        self.signing.set_key(key, msg.initial_timestamp)
        self._text(link_id, Severity.NOTICE, "Signing key changed")

    def _on_command(self, msg, link_id: int, now_us: int):
        args = CommandArgs.from_msg(msg)
        origin = self._origin(msg, link_id, now_us, ReplyKind.COMMAND_ACK, args.command)
        key = (link_id, origin.sysid, origin.compid, args.command)
        if args.confirmation > 0:
            if key in self._pending.values():
                return []  # still being decided: the coming ACK answers this one too
            recent = self._recent.get(key)
            if recent is not None and now_us - recent[1] <= self.command_retry_window_us:
                self._command_ack(origin, recent[0])
                return []
        handler = self._commands.get(args.command)
        if handler is None:
            self._command_ack(origin, MavResult.UNSUPPORTED)
            self._remember(key, MavResult.UNSUPPORTED)
            return []
        try:
            reply = handler(args, origin)
        except Refused as refusal:
            self._command_ack(origin, refusal.result)
            self._remember(key, refusal.result)
            if refusal.quiet:
                return []
            self.refusal(link_id, ("COMMAND", args.command),
                         f"Command {args.command} refused: {refusal}")
            return []
        if isinstance(reply, Command):
            return [reply]
        if reply is _ALREADY_ACKED:
            self._remember(key, MavResult.ACCEPTED)
            return []
        result, notes = reply if isinstance(reply, tuple) else (reply, [])
        self._command_ack(origin, result)
        self._remember(key, result)
        return notes

    def _on_set_mode(self, msg, link_id: int, now_us: int):
        origin = self._origin(
            msg, link_id, now_us, ReplyKind.COMMAND_ACK, mav.MAVLINK_MSG_ID_SET_MODE
        )
        try:
            mode = decode_set_mode_message(msg.base_mode, msg.custom_mode)
        except Refused as refusal:
            self._command_ack(origin, refusal.result)
            self.refusal(link_id, "SET_MODE", f"SET_MODE refused: {refusal}")
            return []
        return [SetMode(custom_mode=mode, origin=origin)]

    def _on_param_request_list(self, msg, link_id: int, now_us: int):
        self.param_service.request_list(link_id, now_us)

    def _on_param_request_read(self, msg, link_id: int, now_us: int):
        self.param_service.request_read(msg, link_id)

    def _on_param_set(self, msg, link_id: int, now_us: int):
        changed = self.param_service.param_set(msg, link_id, self._origin(msg, link_id, now_us))
        return [changed] if changed is not None else []

    def _on_mission_count(self, msg, link_id: int, now_us: int):
        return self.mission.on_count(msg, self._origin(msg, link_id, now_us), now_us,
                                     self._snapshot())

    def _on_mission_item(self, msg, link_id: int, now_us: int):
        return self.mission.on_item(msg, self._origin(msg, link_id, now_us), now_us,
                                    self._snapshot())

    def _on_mission_request(self, msg, link_id: int, now_us: int):
        self.mission.on_request(msg, self._origin(msg, link_id, now_us), self._snapshot())

    def _on_mission_request_list(self, msg, link_id: int, now_us: int):
        self.mission.on_request_list(msg, self._origin(msg, link_id, now_us))

    def _on_mission_ack(self, msg, link_id: int, now_us: int):
        self.mission.on_ack(msg, self._origin(msg, link_id, now_us))

    def _on_mission_clear_all(self, msg, link_id: int, now_us: int):
        return self.mission.on_clear_all(msg, self._origin(msg, link_id, now_us), self._snapshot())

    def _on_mission_set_current(self, msg, link_id: int, now_us: int):
        cmds = self.mission.on_set_current(msg, self._origin(msg, link_id, now_us))
        if cmds:
            self.set_mission_current(msg.seq)
        return cmds

    def _on_position_target(self, msg, link_id: int, now_us: int):
        snap = self._snapshot()
        kind = msg.get_type()
        if snap is None:
            self.refusal(link_id, kind, "Setpoint refused: no vehicle state yet")
            return []
        try:
            decode = (
                decode_local_ned if kind == "SET_POSITION_TARGET_LOCAL_NED" else decode_global_int
            )
            sp = decode(msg, snap)
        except SetpointError as err:
            self.refusal(link_id, kind, f"Setpoint refused: {err}")
            return []
        return [
            PositionTarget(
                pos_enu_m=sp.pos_enu_m,
                vel_enu_m_s=sp.vel_enu_m_s,
                yaw_rad=sp.yaw_rad,
                yaw_rate_rad_s=sp.yaw_rate_rad_s,
                origin=self._origin(msg, link_id, now_us),
            )
        ]

    def _on_rc_override(self, msg, link_id: int, now_us: int):
        return [decode_rc_override(msg, self._origin(msg, link_id, now_us))]

    def _on_manual_control(self, msg, link_id: int, now_us: int):
        cmd = decode_manual_control(msg, self.sysid, self._origin(msg, link_id, now_us))
        if cmd is None:
            return []
        # ArduPilot counts MANUAL_CONTROL as the ground station's heartbeat (GCS failsafe).
        self.last_gcs_heartbeat_us = now_us
        return [cmd]

    def _on_attitude_target(self, msg, link_id: int, now_us: int):
        def param(name: str, default: float) -> float:
            return float(self.params.get(name)) if name in self.params else default

        try:
            cmd = decode_attitude_target(
                msg, int(param("GUID_OPTIONS", 0)), param("WPNAV_SPEED_UP", 250.0) / 100.0,
                param("WPNAV_SPEED_DN", 150.0) / 100.0, self._origin(msg, link_id, now_us))
        except Refused as refusal:
            self.refusal(link_id, "SET_ATTITUDE_TARGET", f"Attitude target refused: {refusal}")
            return []
        return [cmd]

    def _on_request_data_stream(self, msg, link_id: int, now_us: int):
        rate = msg.req_message_rate if msg.start_stop else 0
        self.streams.set_group_rate(msg.req_stream_id, rate)

    def _on_timesync(self, msg, link_id: int, now_us: int):
        if msg.tc1 == 0:  # a request: answer with our (simulated) time in ns
            self._send(link_id, mav.MAVLink_timesync_message(tc1=now_us * 1000, ts1=msg.ts1))

    def _on_ftp(self, msg, link_id: int, now_us: int):
        self.ftp.handle(msg, link_id)

    # ======================================================================================
    # commands: (CommandArgs, Origin) -> Command | MavResult | (MavResult, [Command])
    # ======================================================================================
    def _cmd_arm_disarm(self, a: CommandArgs, o: Origin):
        p1 = finite("param1", a.p[0])
        force_code = a.p[1] if math.isfinite(a.p[1]) else 0.0
        if p1 == 1.0:
            return Arm(force=force_code == FORCE_ARM_MAGIC, origin=o)
        if p1 == 0.0:
            return Disarm(force=force_code == FORCE_DISARM_MAGIC, origin=o)
        raise Refused(MavResult.DENIED, f"param1 must be 1 (arm) or 0 (disarm), got {p1:g}")

    def _cmd_flight_termination(self, a: CommandArgs, o: Origin):
        """ArduCopter without advanced failsafe: param1 > 0.5 disarms at once, even flying."""
        if finite("terminate param1", a.p[0]) > 0.5:
            return Disarm(force=True, origin=o)
        return MavResult.ACCEPTED

    def _cmd_set_mode(self, a: CommandArgs, o: Origin):
        return SetMode(custom_mode=decode_do_set_mode(a.p[0], a.p[1], a.p[2]), origin=o)

    def _need_snapshot(self) -> VehicleSnapshot:
        snap = self._snapshot()
        if snap is None:
            raise Refused(MavResult.TEMPORARILY_REJECTED, "no vehicle state yet")
        return snap

    def _relative_alt(self, a: CommandArgs, alt: float) -> float:
        """An altitude of a command as metres above home, by COMMAND_INT frame."""
        if a.frame is None or a.frame in (
            mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            mav.MAV_FRAME_MISSION,
        ):
            return alt
        if a.frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
            return alt - self._need_snapshot().home.alt_amsl_m
        raise Refused(MavResult.DENIED, f"frame {a.frame} is not supported for this command")

    def _cmd_takeoff(self, a: CommandArgs, o: Origin):
        alt = self._relative_alt(a, finite("altitude param7", a.p[6]))
        if not 0.0 < alt <= MAX_TAKEOFF_ALT_M:
            raise Refused(
                MavResult.DENIED,
                f"takeoff altitude must be in (0, {MAX_TAKEOFF_ALT_M:g}] m above home, got {alt:g}",
            )
        return Takeoff(alt_m=float(alt), origin=o)

    def _cmd_mission_start(self, a: CommandArgs, o: Origin):
        first = 0 if math.isnan(a.p[0]) else integer("first item param1", a.p[0], 0, 65535)
        last = 0 if math.isnan(a.p[1]) else integer("last item param2", a.p[1], 0, 65535)
        return MissionStart(first=first, last=last, origin=o)

    def _cmd_change_speed(self, a: CommandArgs, o: Origin):
        decoded = decode_speed(a.p[0], a.p[1])
        if decoded is None:
            return MavResult.ACCEPTED  # "no change"
        return ChangeSpeed(speed_type=decoded[0], speed_m_s=decoded[1], origin=o)

    def _cmd_reposition(self, a: CommandArgs, o: Origin):
        snap = self._need_snapshot()
        p = a.p
        speed = None if math.isnan(p[0]) or p[0] <= 0 else p[0]  # <= 0: default (ArduPilot)
        if speed is not None and not MIN_SPEED_M_S <= speed <= MAX_SPEED_M_S:
            raise Refused(MavResult.DENIED, f"speed {speed:g} m/s is outside "
                                            f"[{MIN_SPEED_M_S:g}, {MAX_SPEED_M_S:g}]")
        flags = 0 if math.isnan(p[1]) else integer("flags param2", p[1], 0, 255)
        yaw = None
        if not math.isnan(p[3]):
            heading = finite("yaw param4", p[3])
            if abs(heading) > MAX_YAW_DEG:
                raise Refused(MavResult.DENIED,
                              f"yaw param4 must be within +-{MAX_YAW_DEG:g} deg, got {heading:g}")
            if flags & mav.MAV_DO_REPOSITION_FLAGS_RELATIVE_YAW:
                if not math.isfinite(snap.yaw_rad):
                    raise Refused(MavResult.TEMPORARILY_REJECTED, "vehicle yaw is not valid")
                heading += frames.heading_deg(snap.yaw_rad)
            yaw = frames.heading_deg_to_psi(heading)
        if a.is_int:
            if a.frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
                relative = False
            elif a.frame in (
                mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            ):
                relative = True
            else:
                raise Refused(MavResult.DENIED, f"DO_REPOSITION frame {a.frame} not supported")
            lat = snap.lat_deg if a.x_int == _INT32_MAX else frames.e7_to_deg(a.x_int)
            lon = snap.lon_deg if a.y_int == _INT32_MAX else frames.e7_to_deg(a.y_int)
        else:
            relative = False  # COMMAND_LONG: altitude AMSL (MAV_FRAME_GLOBAL)
            lat = snap.lat_deg if math.isnan(p[4]) else p[4]
            lon = snap.lon_deg if math.isnan(p[5]) else p[5]
        alt = p[6]
        if math.isnan(alt):
            alt, relative = snap.alt_rel_m, True
        try:
            pos, alt_rel = geodetic_target(snap.frame_origin, lat, lon, alt, relative,
                                           snap.home.alt_amsl_m)
        except SetpointError as err:
            raise Refused(MavResult.DENIED, str(err)) from None
        return Reposition(
            lat_deg=float(lat),
            lon_deg=float(lon),
            alt_m=float(alt_rel),
            pos_enu_m=pos,
            speed_m_s=speed,
            yaw_rad=yaw,
            change_mode=bool(flags & mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE),
            origin=o,
        )

    def _cmd_inject_failure(self, a: CommandArgs, o: Origin):
        if "SYS_FAILURE_EN" not in self.params or self.params.get("SYS_FAILURE_EN") != 1:
            raise Refused(MavResult.DENIED, "failure injection is off: set SYS_FAILURE_EN to 1")
        limit = (
            float(self.params.get("VEH_PITCH_LIM")) if "VEH_PITCH_LIM" in self.params else 0.3142
        )
        req = decode_fault(a.p, limit)
        if req.stuck:
            return InjectFault(prop=req.prop, angle_rad=req.angle_rad, kind=req.kind, origin=o)
        return ClearFault(prop=req.prop, origin=o)

    def _cmd_set_mission_current(self, a: CommandArgs, o: Origin):
        seq = integer("item param1", a.p[0], 0, 65535)
        reason = self.mission.check_set_current(seq)
        if reason is not None:
            raise Refused(MavResult.DENIED, reason)
        self.set_mission_current(seq)
        return MavResult.ACCEPTED, [MissionSetCurrent(seq=seq, origin=o)]

    def _autopilot_version(self) -> mav.MAVLink_message:
        return mav.MAVLink_autopilot_version_message(
            capabilities=CAPABILITIES,
            flight_sw_version=FLIGHT_SW_VERSION,
            middleware_sw_version=_OWN_VERSION,
            os_sw_version=0,
            board_version=0,
            flight_custom_version=list(b"cvppsitl"),
            middleware_custom_version=[0] * 8,
            os_custom_version=[0] * 8,
            vendor_id=0,
            product_id=0,
            uid=self.sysid,
        )

    def _cmd_capabilities(self, a: CommandArgs, o: Origin):
        self._command_ack(o, MavResult.ACCEPTED)  # ACK first, then the message
        self._send(o.link_id, self._autopilot_version())
        return _ALREADY_ACKED

    def _cmd_request_message(self, a: CommandArgs, o: Origin):
        msg_id = integer("message id param1", a.p[0], 0, 2**24 - 1)
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._cmd_capabilities(a, o)
        if msg_id == mav.MAVLINK_MSG_ID_HOME_POSITION:
            return self._cmd_get_home_position(a, o)
        if msg_id == mav.MAVLINK_MSG_ID_COMPONENT_METADATA:
            self._command_ack(o, MavResult.ACCEPTED)  # ACK first, then the message
            self._send(o.link_id, mav.MAVLink_component_metadata_message(
                time_boot_ms=(self._now_us // 1000) % 2**32,
                file_crc=self._general_metadata_crc, uri=f"mftp://{GENERAL_PATH}".encode()))
            return _ALREADY_ACKED
        if not self.streams.knows(msg_id):  # QGroundControl asks for several at connect
            raise Refused(MavResult.UNSUPPORTED, f"message {msg_id} cannot be requested",
                          quiet=True)
        self._one_shots[msg_id] = None
        return MavResult.ACCEPTED

    def _cmd_get_home_position(self, a: CommandArgs, o: Origin):
        snap = self._snapshot()
        if snap is not None and not snap.home_set:
            return MavResult.TEMPORARILY_REJECTED
        self._one_shots[mav.MAVLINK_MSG_ID_HOME_POSITION] = None
        return MavResult.ACCEPTED

    def _cmd_set_message_interval(self, a: CommandArgs, o: Origin):
        msg_id = integer("message id param1", a.p[0], 0, 2**24 - 1)
        interval = integer("interval param2", a.p[1], -1, 2**31 - 1)
        if not self.streams.set_interval(msg_id, interval):
            raise Refused(MavResult.UNSUPPORTED, f"message {msg_id} cannot be streamed",
                          quiet=True)
        return MavResult.ACCEPTED

    def _cmd_get_message_interval(self, a: CommandArgs, o: Origin):
        msg_id = integer("message id param1", a.p[0], 0, 2**24 - 1)
        interval = self.streams.interval_us(msg_id) if self.streams.knows(msg_id) else 0
        self._command_ack(o, MavResult.ACCEPTED)
        self._send(
            o.link_id,
            mav.MAVLink_message_interval_message(message_id=msg_id & 0xFFFF, interval_us=interval),
        )
        return _ALREADY_ACKED

    def _cmd_preflight_storage(self, a: CommandArgs, o: Origin):
        action = integer("parameter storage param1", a.p[0], 0, 2)
        return ParamStorage(action=StorageAction(action), origin=o)

    def _cmd_reboot(self, a: CommandArgs, o: Origin):
        what = 0 if math.isnan(a.p[0]) else integer("autopilot action param1", a.p[0], 0, 3)
        if what == 0:
            return MavResult.ACCEPTED  # "do nothing for the autopilot"
        if what != 1:
            raise Refused(MavResult.UNSUPPORTED, "only reboot (param1 = 1) is supported")
        return Reboot(origin=o)

    def _cmd_fence_enable(self, a: CommandArgs, o: Origin):
        action = integer("fence enable param1", a.p[0], 0, 2)
        return FenceEnable(action=FenceEnableAction(action), origin=o)

    def _encode_one_shot(self, msg_id: int, snap: VehicleSnapshot):
        return telemetry.encode(msg_id, snap)


def _redacted(msg):
    """``msg`` as a log may keep it: a SETUP_SIGNING's key blanked to 32 x 0xFF."""
    if msg.get_type() != "SETUP_SIGNING":
        return msg
    return mav.MAVLink_setup_signing_message(msg.target_system, msg.target_component,
                                             [0xFF] * 32, msg.initial_timestamp)


class _AlreadyAcked:
    """Marker: the command handler sent its ACK itself (before a follow-up message)."""


_ALREADY_ACKED = _AlreadyAcked()


def _mission_result(result: MavResult) -> MissionResult:
    if result == MavResult.ACCEPTED:
        return MissionResult.ACCEPTED
    if result in (MavResult.DENIED, MavResult.TEMPORARILY_REJECTED):
        return MissionResult.DENIED
    if result == MavResult.UNSUPPORTED:
        return MissionResult.UNSUPPORTED
    return MissionResult.ERROR
