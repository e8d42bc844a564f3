"""A scriptable ground station for tests: talks to a MavlinkEndpoint in memory, in simulated time.

Built on the generated codec (no mavutil, no sockets). Every :class:`FakeGcs` sits on one link;
several can share an endpoint through a common ``peers`` list, and every datagram the endpoint
emits is delivered to the GCS of its link (``None`` = every GCS). Optional drop predicates let a
test lose datagrams in either direction.

    ep = MavlinkEndpoint(ParamStore())
    gcs = FakeGcs(ep)
    gcs.poll(VehicleSnapshot(now_us=0))
    hb = gcs.take("HEARTBEAT")
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from cvpp_sitl.autopilot.commands import Command
from cvpp_sitl.autopilot.snapshot import VehicleSnapshot
from cvpp_sitl.link.dialect import Packer, parse_datagram
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.link.endpoint import MavlinkEndpoint

__all__ = ["FakeGcs"]

DropFn = Callable[[mav.MAVLink_message], bool]


class FakeGcs:
    """One ground station on ``link_id`` with MAVLink address ``sysid``/``compid``."""

    def __init__(
        self,
        ep: MavlinkEndpoint,
        link_id: int = 0,
        sysid: int = 255,
        compid: int = 190,
        peers: list[FakeGcs] | None = None,
        drop_to_vehicle: DropFn | None = None,
        drop_to_gcs: DropFn | None = None,
    ) -> None:
        self.ep = ep
        self.link_id = link_id
        self.packer = Packer(sysid, compid)
        self.sysid, self.compid = sysid, compid
        self.inbox: list[mav.MAVLink_message] = []
        self.commands: list[Command] = []  # every command the endpoint produced for our sends
        self.now_us = 0
        self.drop_to_vehicle = drop_to_vehicle
        self.drop_to_gcs = drop_to_gcs
        self.peers = peers if peers is not None else []
        self.peers.append(self)

    # --- delivery -------------------------------------------------------------------------
    def _deliver(self, out: Sequence[tuple[int | None, bytes]]) -> None:
        for link, data in out:
            for peer in self.peers:
                if link is None or link == peer.link_id:
                    peer._accept(data)

    def _accept(self, data: bytes) -> None:
        messages, errors = parse_datagram(data)
        assert errors == 0, f"the vehicle sent a bad frame: {data!r}"
        for msg in messages:
            if self.drop_to_gcs is not None and self.drop_to_gcs(msg):
                continue
            self.inbox.append(msg)

    def send(self, msg: mav.MAVLink_message, now_us: int | None = None) -> list[Command]:
        """Send one message (at ``now_us``, default the GCS clock); returns the commands."""
        if now_us is not None:
            self.now_us = now_us
        data = self.packer.pack(msg)
        if self.drop_to_vehicle is not None and self.drop_to_vehicle(msg):
            return []
        return self.send_raw(data)

    def send_raw(self, data: bytes) -> list[Command]:
        cmds = self.ep.receive(data, self.link_id, self.now_us)
        self.commands.extend(cmds)
        self._deliver(self.ep.flush())
        return cmds

    def poll(self, snap: VehicleSnapshot | None = None) -> None:
        """Poll the endpoint at the GCS clock with ``snap`` (default: a resting vehicle)."""
        snap = snap if snap is not None else VehicleSnapshot(now_us=self.now_us)
        self._deliver(self.ep.poll(snap, self.now_us))

    def advance(
        self,
        dt_us: int,
        step_us: int = 10_000,
        snap_at: Callable[[int], VehicleSnapshot] | None = None,
    ) -> None:
        """Move the clock by ``dt_us``, polling every ``step_us`` (snapshots from ``snap_at``)."""
        end = self.now_us + dt_us
        while self.now_us < end:
            self.now_us = min(end, self.now_us + step_us)
            for peer in self.peers:
                peer.now_us = self.now_us
            self.poll(snap_at(self.now_us) if snap_at else None)

    # --- inbox ----------------------------------------------------------------------------
    def take(self, msg_type: str) -> list[mav.MAVLink_message]:
        """Remove and return the received messages of one type, oldest first."""
        got = [m for m in self.inbox if m.get_type() == msg_type]
        self.inbox = [m for m in self.inbox if m.get_type() != msg_type]
        return got

    def count(self, msg_type: str) -> int:
        return sum(1 for m in self.inbox if m.get_type() == msg_type)

    def texts(self) -> list[str]:
        """Take the STATUSTEXTs, chunks (same non-zero id) joined, as strings."""
        out: list[str] = []
        open_ids: dict[int, int] = {}
        for m in self.take("STATUSTEXT"):
            if m.id and m.id in open_ids:
                out[open_ids[m.id]] += m.text
                continue
            if m.id:
                open_ids[m.id] = len(out)
            out.append(m.text)
        return out

    def clear(self) -> None:
        self.inbox.clear()

    # --- conveniences ---------------------------------------------------------------------
    @property
    def target(self) -> tuple[int, int]:
        return (self.ep.sysid, self.ep.compid)

    def command_long(
        self,
        command: int,
        *params: float,
        confirmation: int = 0,
        target: tuple[int, int] | None = None,
    ) -> list[Command]:
        p = list(params) + [0.0] * (7 - len(params))
        ts, tc = target or self.target
        return self.send(mav.MAVLink_command_long_message(ts, tc, command, confirmation, *p))

    def command_int(
        self,
        command: int,
        frame: int,
        p1: float = 0.0,
        p2: float = 0.0,
        p3: float = 0.0,
        p4: float = 0.0,
        x: int = 0,
        y: int = 0,
        z: float = 0.0,
        target: tuple[int, int] | None = None,
    ) -> list[Command]:
        ts, tc = target or self.target
        return self.send(
            mav.MAVLink_command_int_message(ts, tc, frame, command, 0, 0, p1, p2, p3, p4, x, y, z)
        )

    def acks(self, command: int | None = None) -> list[mav.MAVLink_message]:
        """Take the COMMAND_ACKs (all, or of one command)."""
        got = self.take("COMMAND_ACK")
        if command is None:
            return got
        keep = [m for m in got if m.command != command]
        self.inbox.extend(keep)
        return [m for m in got if m.command == command]

    def heartbeat(self) -> list[Command]:
        return self.send(
            mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3
            )
        )

    def upload(
        self,
        items: Sequence[mav.MAVLink_message],
        max_time_us: int = 60_000_000,
        step_us: int = 10_000,
        count: int | None = None,
        mission_type: int = mav.MAV_MISSION_TYPE_MISSION,
    ) -> mav.MAVLink_message | None:
        """Upload mission items (MISSION_ITEM_INT or MISSION_ITEM messages) answering requests.

        Returns the MISSION_ACK the vehicle sent (None if none came within ``max_time_us``).
        ``mission_type`` 1 uploads a fence, 2 rally points (the items carry the same type).
        """
        ts, tc = self.target
        n = len(items) if count is None else count
        count_msg = mav.MAVLink_mission_count_message(ts, tc, n, mission_type)
        self.send(count_msg)
        sent_count_us, asked = self.now_us, False
        end = self.now_us + max_time_us
        while True:
            for msg in self.take("MISSION_REQUEST_INT") + self.take("MISSION_REQUEST"):
                asked = True
                if msg.seq < len(items):
                    self.send(items[msg.seq])
            if not asked and self.now_us - sent_count_us >= 1_000_000:
                self.send(count_msg)  # as a GCS does when the vehicle stays silent
                sent_count_us = self.now_us
            acks = self.take("MISSION_ACK")
            if acks:
                return acks[-1]
            if self.now_us >= end:
                return None
            self.advance(step_us, step_us)

    def download(
        self, int_form: bool = True, max_time_us: int = 10_000_000,
        mission_type: int = mav.MAV_MISSION_TYPE_MISSION,
    ) -> list[mav.MAVLink_message] | None:
        """Download the mission (MISSION_REQUEST_LIST, then each item); None on a timeout.
        ``mission_type`` 1 downloads the fence, 2 the rally points."""
        ts, tc = self.target
        self.send(mav.MAVLink_mission_request_list_message(ts, tc, mission_type))
        counts = self.take("MISSION_COUNT")
        if not counts:
            return None
        items = []
        kind = "MISSION_ITEM_INT" if int_form else "MISSION_ITEM"
        req = (
            mav.MAVLink_mission_request_int_message
            if int_form
            else mav.MAVLink_mission_request_message
        )
        for seq in range(counts[-1].count):
            self.send(req(ts, tc, seq, mission_type))
            got = self.take(kind)
            if not got:
                return None
            items.append(got[-1])
        self.send(mav.MAVLink_mission_ack_message(ts, tc, mav.MAV_MISSION_ACCEPTED, mission_type))
        return items
