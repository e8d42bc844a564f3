"""The mission protocol of the MavlinkEndpoint: round trips, atomicity, retries, refusals."""

from __future__ import annotations

import math
import random
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cvpp_sitl.autopilot.commands import (
    MissionCleared,
    MissionSetCurrent,
    MissionUploaded,
    ReplyKind,
    Reposition,
)
from cvpp_sitl.autopilot.paramstore import ParamStore
from cvpp_sitl.autopilot.snapshot import VehicleSnapshot
from cvpp_sitl.link import MavlinkEndpoint, MissionTimeouts
from cvpp_sitl.link.dialect import MavResult, MissionResult
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.model import frames
from cvpp_sitl.testing.fake_gcs import FakeGcs

HOME = frames.PX4_DEFAULT_HOME
SECOND = 1_000_000
WP, TAKEOFF, LAND, RTL = (
    mav.MAV_CMD_NAV_WAYPOINT,
    mav.MAV_CMD_NAV_TAKEOFF,
    mav.MAV_CMD_NAV_LAND,
    mav.MAV_CMD_NAV_RETURN_TO_LAUNCH,
)
REL = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


def make(**kw):
    ep = MavlinkEndpoint(ParamStore(), **kw)
    gcs = FakeGcs(ep)
    gcs.poll()
    gcs.clear()
    return ep, gcs


def make_dropping(drop_to_vehicle=None, drop_to_gcs=None, **kw):
    ep = MavlinkEndpoint(ParamStore(), **kw)
    gcs = FakeGcs(ep, drop_to_vehicle=drop_to_vehicle, drop_to_gcs=drop_to_gcs)
    gcs.poll()
    gcs.clear()
    return ep, gcs


def item_int(
    seq,
    command=WP,
    frame=REL,
    lat=HOME.lat_deg,
    lon=HOME.lon_deg,
    alt=10.0,
    p=(0.0, 0.0, 0.0, 0.0),
    current=0,
):
    return mav.MAVLink_mission_item_int_message(
        1,
        1,
        seq,
        frame,
        command,
        current,
        1,
        *p,
        frames.deg_to_e7(lat),
        frames.deg_to_e7(lon),
        alt,
        mav.MAV_MISSION_TYPE_MISSION,
    )


def square(n_side: int = 4, alt: float = 10.0) -> list:
    """Home row, takeoff, a square of waypoints 10 m apart, RTL (like missions/square)."""
    d = 10.0 / 111_320.0
    items = [item_int(0, frame=mav.MAV_FRAME_GLOBAL, alt=HOME.alt_amsl_m)]
    items.append(item_int(1, TAKEOFF, alt=alt))
    corners = [(0, 0), (d, 0), (d, d), (0, d)][:n_side]
    for i, (dn, de) in enumerate(corners):
        items.append(
            item_int(
                2 + i,
                lat=HOME.lat_deg + dn,
                lon=HOME.lon_deg + de,
                alt=alt,
                p=(1.0, 0.5, 0.0, math.nan),
            )
        )
    items.append(item_int(len(items), RTL, frame=mav.MAV_FRAME_MISSION, lat=0, lon=0, alt=0))
    return items


def _fields(m) -> tuple:
    return (m.seq, m.frame, m.command, m.autocontinue, m.x, m.y, m.z) + tuple(
        "nan" if math.isnan(v) else v for v in (m.param1, m.param2, m.param3, m.param4)
    )


def test_upload_download_round_trip_int():
    ep, gcs = make()
    items = square()
    ack = gcs.upload(items)
    assert ack.type == MissionResult.ACCEPTED
    assert (ack.target_system, ack.target_component) == (255, 190)
    (uploaded,) = [c for c in gcs.commands if isinstance(c, MissionUploaded)]
    assert [i.seq for i in uploaded.items] == list(range(1, len(items)))  # home not executed
    assert uploaded.items[0].command == TAKEOFF and uploaded.items[-1].command == RTL
    assert uploaded.items[1].x == pytest.approx(HOME.lat_deg) and uploaded.items[1].z == 10.0
    assert math.isnan(uploaded.items[1].param4)  # NaN yaw is MAVLink's "unchanged"
    down = gcs.download()
    assert len(down) == len(items)
    assert [_fields(m) for m in down[1:]] == [_fields(m) for m in items[1:]]
    home = down[0]
    assert (home.x, home.y) == (frames.deg_to_e7(HOME.lat_deg), frames.deg_to_e7(HOME.lon_deg))
    assert ep.mission.total == len(items) - 1


def test_upload_with_float_mission_items_and_download_both_ways():
    ep, gcs = make()
    lat = HOME.lat_deg + 1e-4
    items = [
        mav.MAVLink_mission_item_message(
            1,
            1,
            seq,
            mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            WP,
            0,
            1,
            0,
            0,
            0,
            0,
            lat,
            HOME.lon_deg,
            5.0 + seq,
        )
        for seq in range(3)
    ]
    ack = gcs.upload(items)
    assert ack.type == MissionResult.ACCEPTED
    # after a float item the vehicle asks with the deprecated MISSION_REQUEST
    assert gcs.take("MISSION_REQUEST_INT") == []
    down_int = gcs.download(int_form=True)
    lat32 = struct.unpack("<f", struct.pack("<f", lat))[0]  # MISSION_ITEM carries float32
    assert down_int[2].x == frames.deg_to_e7(lat32) and down_int[2].z == 7.0
    down_float = gcs.download(int_form=False)
    assert down_float[2].x == pytest.approx(lat, abs=1e-6)


def test_requests_are_addressed_to_the_uploader():
    ep, gcs = make()
    gcs.send(mav.MAVLink_mission_count_message(1, 1, 3, 0))
    (req,) = gcs.take("MISSION_REQUEST_INT")
    assert (req.target_system, req.target_component, req.seq) == (255, 190, 0)


def test_half_upload_times_out_and_the_old_mission_stays():
    ep, gcs = make(mission_timeouts=MissionTimeouts(retry_us=500_000, max_retries=3))
    assert gcs.upload(square()).type == MissionResult.ACCEPTED
    before = ep.mission.raw_items
    gcs.commands.clear()
    new = square(n_side=2, alt=20.0)
    gcs.send(mav.MAVLink_mission_count_message(1, 1, len(new), 0))
    for _ in range(3):  # answer three requests, then go silent
        (req,) = gcs.take("MISSION_REQUEST_INT")
        gcs.send(new[req.seq])
    gcs.advance(10 * SECOND, 10_000)
    retries = gcs.take("MISSION_REQUEST_INT")
    assert [r.seq for r in retries] == [3, 3, 3, 3]  # the request, then max_retries more
    (ack,) = gcs.take("MISSION_ACK")
    assert ack.type == MissionResult.OPERATION_CANCELLED
    assert "previous mission kept" in gcs.texts()[0]
    assert ep.mission.raw_items == before and not ep.mission.uploading
    assert not any(isinstance(c, MissionUploaded) for c in gcs.commands)
    assert [_fields(m) for m in gcs.download()[1:]] == [_fields(m) for m in square()[1:]]


def test_a_dropped_request_is_retried_on_sim_time():
    dropped = []

    def drop_first_request_of_seq2(msg):
        if msg.get_type() == "MISSION_REQUEST_INT" and msg.seq == 2 and not dropped:
            dropped.append(msg)
            return True
        return False

    ep, gcs = make_dropping(drop_to_gcs=drop_first_request_of_seq2)
    t0 = gcs.now_us
    ack = gcs.upload(square())
    assert ack.type == MissionResult.ACCEPTED and len(dropped) == 1
    times = [t for t, seq in ep.mission.requests_sent if seq == 2]
    assert len(times) == 2 and times[1] - times[0] >= ep.mission.timeouts.retry_us
    assert gcs.now_us - t0 >= SECOND  # the retry waited for the sim-time timeout


def test_duplicate_items_are_ignored_and_a_lost_final_ack_is_repeated():
    ep, gcs = make()
    items = square(n_side=1)
    gcs.send(mav.MAVLink_mission_count_message(1, 1, len(items), 0))
    for seq in range(len(items)):
        gcs.take("MISSION_REQUEST_INT")
        gcs.send(items[seq])
        if seq < len(items) - 1:
            gcs.send(items[seq])  # a duplicate of every item but the last
    (ack,) = gcs.take("MISSION_ACK")
    assert ack.type == MissionResult.ACCEPTED
    assert len([c for c in gcs.commands if isinstance(c, MissionUploaded)]) == 1
    gcs.send(items[-1])  # the GCS did not see our ACK and sends the last item again
    assert gcs.take("MISSION_ACK")[0].type == MissionResult.ACCEPTED
    assert len([c for c in gcs.commands if isinstance(c, MissionUploaded)]) == 1


def test_item_out_of_sequence_is_flagged_without_ending_the_upload():
    ep, gcs = make()
    items = square(n_side=1)
    gcs.send(mav.MAVLink_mission_count_message(1, 1, len(items), 0))
    gcs.send(items[2])
    assert gcs.take("MISSION_ACK")[0].type == MissionResult.INVALID_SEQUENCE
    assert ep.mission.uploading
    gcs.clear()
    assert gcs.upload(items).type == MissionResult.ACCEPTED


@pytest.mark.parametrize(
    ("bad", "result"),
    [
        (item_int(2, command=mav.MAV_CMD_DO_JUMP), MissionResult.UNSUPPORTED),
        (item_int(2, frame=mav.MAV_FRAME_LOCAL_NED), MissionResult.UNSUPPORTED_FRAME),
        (item_int(2, frame=mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT), MissionResult.UNSUPPORTED_FRAME),
        (item_int(2, alt=math.nan), MissionResult.INVALID_PARAM7),
        (item_int(2, alt=math.inf), MissionResult.INVALID_PARAM7),
        (item_int(2, p=(math.inf, 0, 0, 0)), MissionResult.INVALID_PARAM1),
        (item_int(2, p=(0, 0, 0, -math.inf)), MissionResult.INVALID_PARAM4),
        (item_int(2, p=(-5.0, 0, 0, 0)), MissionResult.INVALID_PARAM1),  # negative hold time
        (item_int(2, lat=95.0), MissionResult.INVALID_PARAM5_X),
    ],
)
def test_bad_items_end_the_upload_with_the_right_code_and_keep_the_old_mission(bad, result):
    ep, gcs = make()
    assert gcs.upload(square()).type == MissionResult.ACCEPTED
    before = ep.mission.raw_items
    items = square()
    items[2] = bad
    ack = gcs.upload(items)
    assert ack.type == result
    assert ep.mission.raw_items == before and not ep.mission.uploading
    assert gcs.texts()


def test_nan_lat_in_a_float_item_is_invalid_param5():
    ep, gcs = make()
    items = [
        mav.MAVLink_mission_item_message(
            1,
            1,
            s,
            3,
            WP,
            0,
            1,
            0,
            0,
            0,
            0,
            math.nan if s == 1 else HOME.lat_deg,
            HOME.lon_deg,
            5.0,
        )
        for s in range(2)
    ]
    assert gcs.upload(items).type == MissionResult.INVALID_PARAM5_X


def test_capacity_and_empty_uploads():
    ep, gcs = make(mission_capacity=5)
    gcs.send(mav.MAVLink_mission_count_message(1, 1, 6, 0))
    assert gcs.take("MISSION_ACK")[0].type == MissionResult.NO_SPACE
    assert gcs.upload(square(n_side=2)).type == MissionResult.ACCEPTED  # 5 items
    cmds = gcs.send(mav.MAVLink_mission_count_message(1, 1, 0, 0))
    assert gcs.take("MISSION_ACK")[0].type == MissionResult.ACCEPTED
    assert isinstance(cmds[0], MissionCleared) and ep.mission.total == 0
    assert len(gcs.download()) == 1  # home only


def test_clear_all_and_set_current():
    ep, gcs = make()
    gcs.upload(square())
    gcs.commands.clear()
    gcs.send(mav.MAVLink_mission_set_current_message(1, 1, 3))
    (cmd,) = gcs.commands
    assert isinstance(cmd, MissionSetCurrent) and cmd.seq == 3
    assert gcs.take("MISSION_CURRENT")[0].seq == 3
    gcs.send(mav.MAVLink_mission_set_current_message(1, 1, 99))
    assert len(gcs.commands) == 1 and gcs.texts()
    gcs.command_long(mav.MAV_CMD_DO_SET_MISSION_CURRENT, 2)
    assert gcs.acks()[0].result == MavResult.ACCEPTED
    assert gcs.commands[-1].seq == 2
    gcs.command_long(mav.MAV_CMD_DO_SET_MISSION_CURRENT, 0)
    assert gcs.acks()[0].result == MavResult.DENIED
    cmds = gcs.send(mav.MAVLink_mission_clear_all_message(1, 1, mav.MAV_MISSION_TYPE_MISSION))
    assert isinstance(cmds[0], MissionCleared)
    assert gcs.take("MISSION_ACK")[0].type == MissionResult.ACCEPTED
    assert ep.mission.total == 0


def test_a_second_uploader_is_denied_while_an_upload_runs():
    ep = MavlinkEndpoint(ParamStore())
    peers: list[FakeGcs] = []
    a = FakeGcs(ep, link_id=0, peers=peers)
    b = FakeGcs(ep, link_id=1, sysid=254, peers=peers)
    a.send(mav.MAVLink_mission_count_message(1, 1, 3, 0))
    b.send(mav.MAVLink_mission_count_message(1, 1, 3, 0))
    assert b.take("MISSION_ACK")[0].type == MissionResult.DENIED
    assert a.take("MISSION_ACK") == [] and ep.mission.uploading


def test_guided_goto_item_becomes_a_reposition_with_mission_ack():
    ep, gcs = make()
    lat = HOME.lat_deg + 2e-4
    (cmd,) = gcs.send(item_int(0, lat=lat, alt=12.0, current=2))
    assert isinstance(cmd, Reposition) and cmd.change_mode
    assert cmd.origin.reply is ReplyKind.MISSION_ACK
    assert cmd.alt_m == pytest.approx(12.0) and cmd.pos_enu_m[1] == pytest.approx(22.2, abs=0.1)
    assert gcs.take("MISSION_ACK") == []
    ep.complete(cmd, MavResult.DENIED)
    gcs._deliver(ep.flush())
    assert gcs.take("MISSION_ACK")[0].type == MissionResult.DENIED
    assert ep.mission.total == 0  # not a mission change


def test_executor_events_reach_the_gcs_as_mission_messages():
    ep, gcs = make()
    gcs.upload(square())
    ep.mission_item_reached(2)
    ep.set_mission_current(3)
    gcs._deliver(ep.flush())
    assert gcs.take("MISSION_ITEM_REACHED")[0].seq == 2
    current = gcs.take("MISSION_CURRENT")[-1]
    assert current.seq == 3
    gcs.advance(
        SECOND,
        snap_at=lambda t: VehicleSnapshot(
            now_us=t, mission_seq=3, mission_total=6, mission_active=True
        ),
    )
    streamed = gcs.take("MISSION_CURRENT")[-1]
    assert (streamed.seq, streamed.total, streamed.mission_state) == (3, 6, 3)


# --------------------------------------------------------------------------------------------
# property: with random losses an upload never skips or repeats a seq
# --------------------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 12),
    loss_up=st.floats(0.0, 0.4),
    loss_down=st.floats(0.0, 0.4),
)
def test_upload_with_random_drops_never_skips_or_repeats(seed, n, loss_up, loss_down):
    rng = random.Random(seed)
    ep, gcs = make_dropping(
        drop_to_vehicle=lambda m: rng.random() < loss_up,
        drop_to_gcs=lambda m: m.get_type() != "MISSION_ACK" and rng.random() < loss_down,
        mission_timeouts=MissionTimeouts(retry_us=200_000, max_retries=50),
    )
    items = [item_int(0, frame=mav.MAV_FRAME_GLOBAL, alt=HOME.alt_amsl_m)] + [
        item_int(s, lat=HOME.lat_deg + s * 1e-5, alt=float(s)) for s in range(1, n + 1)
    ]
    ack = gcs.upload(items, max_time_us=200 * SECOND, step_us=50_000)
    assert ack is not None and ack.type == MissionResult.ACCEPTED
    # the vehicle asked for 0, 1, 2, ... in order: repeats of the same seq (retries) only
    asked = [seq for _, seq in ep.mission.requests_sent]
    distinct = [s for i, s in enumerate(asked) if i == 0 or s != asked[i - 1]]
    assert distinct == list(range(n + 1))
    (uploaded,) = [c for c in gcs.commands if isinstance(c, MissionUploaded)]
    assert [i.seq for i in uploaded.items] == list(range(1, n + 1))
    assert [i.z for i in uploaded.items] == [float(s) for s in range(1, n + 1)]


def test_nan_unused_params_of_items_without_a_position_are_accepted_and_kept():
    """Regression (issue 13): MAVSDK's mission plugin sends DO_CHANGE_SPEED with NaN in the
    unused x/y/z (MAVLink's "unused"); the upload was refused with INVALID_PARAM7."""
    ep, gcs = make()
    items = square()
    speed = mav.MAVLink_mission_item_message(
        1, 1, len(items), mav.MAV_FRAME_MISSION, mav.MAV_CMD_DO_CHANGE_SPEED, 0, 1,
        1.0, 3.0, -1.0, math.nan, math.nan, math.nan, math.nan, mav.MAV_MISSION_TYPE_MISSION)
    rtl = mav.MAVLink_mission_item_int_message(
        1, 1, len(items) + 1, mav.MAV_FRAME_MISSION, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 1,
        math.nan, math.nan, math.nan, math.nan, 0, 0, math.nan, mav.MAV_MISSION_TYPE_MISSION)
    assert gcs.upload(items + [speed, rtl]).type == MissionResult.ACCEPTED
    uploaded = [c for c in gcs.commands if isinstance(c, MissionUploaded)][-1]
    assert uploaded.items[-2].param2 == 3.0 and math.isnan(uploaded.items[-2].z)
    down = gcs.download(int_form=False)
    assert down[-2].command == mav.MAV_CMD_DO_CHANGE_SPEED and math.isnan(down[-2].z)
    # a position still needs finite numbers
    bad = item_int(len(items), lat=HOME.lat_deg, alt=math.nan)
    assert gcs.upload(items + [bad]).type == MissionResult.INVALID_PARAM7
