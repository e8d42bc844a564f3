"""Issue 11, item 7: small requests must not turn into large answers (amplification).

PARAM_REQUEST_LIST is limited per peer, stream intervals have minimums, and refusal
STATUSTEXTs are limited per peer and per kind. All in simulated time, in memory (FakeGcs).
"""

from __future__ import annotations

from cvpp_sitl.autopilot.paramstore import ParamStore
from cvpp_sitl.autopilot.snapshot import VehicleSnapshot
from cvpp_sitl.link import MavlinkEndpoint
from cvpp_sitl.link.dialect import Packer, parse_datagram
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.sim.runtime import RunConfig, Runtime
from cvpp_sitl.testing.fake_gcs import FakeGcs


def _gcs(link_id: int = 0) -> tuple[MavlinkEndpoint, FakeGcs]:
    ep = MavlinkEndpoint(ParamStore())
    gcs = FakeGcs(ep, link_id=link_id)
    gcs.poll()
    gcs.clear()
    return ep, gcs


def _wire_bytes(gcs: FakeGcs) -> int:
    return sum(len(m.get_msgbuf()) for m in gcs.inbox)


def test_param_request_list_is_limited_per_peer():
    # Found: a 14-byte PARAM_REQUEST_LIST returns ~2 KB (x140), as often as it is asked.
    ep, gcs = _gcs()
    n = len(ep.params)
    for _ in range(20):  # one request every 0.5 s of simulated time, for 10 s
        gcs.send(mav.MAVLink_param_request_list_message(1, 1))
        gcs.advance(500_000, step_us=20_000)
    values = gcs.take("PARAM_VALUE")
    lists = len(values) / n
    assert lists <= 6, lists  # one list per 2 s (list_interval_us) in 10 s; was 20
    assert ep.param_service.lists_refused >= 10
    # a read of one missing value is always answered
    gcs.send(mav.MAVLink_param_request_read_message(1, 1, b"WPNAV_SPEED", -1))
    assert len(gcs.take("PARAM_VALUE")) == 1


def test_param_request_lists_of_different_peers_are_independent():
    ep = MavlinkEndpoint(ParamStore())
    peers: list[FakeGcs] = []
    a, b = FakeGcs(ep, link_id=0, peers=peers), FakeGcs(ep, link_id=1, peers=peers)
    a.send(mav.MAVLink_param_request_list_message(1, 1))
    b.send(mav.MAVLink_param_request_list_message(1, 1))
    a.advance(2_000_000, step_us=20_000)
    assert a.count("PARAM_VALUE") == b.count("PARAM_VALUE") == len(ep.params)


def test_message_intervals_have_a_minimum():
    # Found: SET_MESSAGE_INTERVAL of 1 us on every stream gave 130 KB/s per peer.
    ep, gcs = _gcs()
    gcs.advance(10_000_000, step_us=20_000)  # the defaults, 10 s at the 50 Hz poll rate
    default_bytes = _wire_bytes(gcs)
    gcs.clear()
    for msg_id in list(ep.streams._interval):
        gcs.send(mav.MAVLink_command_long_message(
            1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1, 0, 0, 0, 0, 0))
    gcs.clear()
    gcs.advance(10_000_000, step_us=20_000)
    fast_bytes = _wire_bytes(gcs)
    assert fast_bytes <= 9 * default_bytes, fast_bytes / default_bytes
    # and the interval the vehicle reports is the one it uses
    gcs.send(mav.MAVLink_command_long_message(
        1, 1, mav.MAV_CMD_GET_MESSAGE_INTERVAL, 0, mav.MAVLINK_MSG_ID_ATTITUDE, 0, 0, 0, 0, 0, 0))
    (interval,) = gcs.take("MESSAGE_INTERVAL")
    assert interval.interval_us == 20_000


def test_request_data_stream_at_an_absurd_rate_is_capped_too():
    ep, gcs = _gcs()
    gcs.send(mav.MAVLink_request_data_stream_message(1, 1, mav.MAV_DATA_STREAM_ALL, 65535, 1))
    assert all(v >= 20_000 for v in ep.streams._interval.values() if v > 0)


def test_refused_commands_with_distinct_values_get_few_texts():
    # Found: warnings were rate-limited per text, so 100k refused commands with distinct
    # values returned 35k STATUSTEXTs. Every command still gets its COMMAND_ACK.
    ep, gcs = _gcs()
    n = 10_000
    for i in range(n):  # 10,000 in 10 s of simulated time
        gcs.send(mav.MAVLink_command_long_message(
            1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 2.0 + i, 0, 0, 0, 0, 0, 0),
            now_us=i * 1000)
    assert gcs.count("COMMAND_ACK") == n
    texts = gcs.texts()
    assert 1 <= len(texts) <= 11, len(texts)  # one a second for this kind
    assert ep.stats.texts_suppressed >= n - 11


def test_refusals_of_many_kinds_are_limited_per_peer_and_other_peers_still_hear():
    ep = MavlinkEndpoint(ParamStore())
    peers: list[FakeGcs] = []
    bad, good = FakeGcs(ep, link_id=0, peers=peers), FakeGcs(ep, link_id=1, peers=peers)
    ep.poll(VehicleSnapshot(now_us=0))
    for msg in [
        mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 7, 0, 0,
                                         0, 0, 0, 0),
        mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 0, 0, 0, 0, 0, 0, 0),
        mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0,
                                         -5),
        mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_CHANGE_SPEED, 0, 9, 1, 0, 0, 0,
                                         0, 0),
        mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 999999, 1,
                                         0, 0, 0, 0, 0),
        mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 999999, 0, 0, 0,
                                         0, 0, 0),
        mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_MISSION_START, 0, -1, 0, 0, 0, 0, 0,
                                         0),
        mav.MAVLink_set_mode_message(1, 0, 0),
        mav.MAVLink_param_set_message(1, 1, b"SIM_STUCK_PROP", 9.0, 6),
    ] * 3:
        bad.send(msg, now_us=100)
    assert len(bad.texts()) == 5  # five a second per peer, whatever the kinds
    good.send(mav.MAVLink_command_long_message(
        1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 7, 0, 0, 0, 0, 0, 0), now_us=100)
    assert len(good.texts()) == 1  # another peer's refusals are its own


def test_vehicle_refusals_sent_to_everyone_are_limited_per_requester():
    rt = Runtime(RunConfig(links=("udpin:127.0.0.1:0",), speedup=0.0))
    sent = []
    rt._send = lambda out: sent.extend(out)
    packer = Packer(255, 190)
    for _ in range(100):  # MISSION_START without a mission: DENIED by the commander, 100 times
        rt.feed(packer.pack(mav.MAVLink_command_long_message(
            1, 1, mav.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)), link_id=0)
    msgs = [m for _, d in sent for m in parse_datagram(d)[0]]
    assert sum(m.get_type() == "COMMAND_ACK" for m in msgs) == 100
    assert sum(m.get_type() == "STATUSTEXT" for m in msgs) == 1
