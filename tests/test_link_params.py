"""The parameter protocol of the MavlinkEndpoint: list, read, set, refusals, C-cast INT32."""

from __future__ import annotations

import math

from cvpp_sitl.autopilot.commands import ParamChanged
from cvpp_sitl.autopilot.paramstore import ParamStore
from cvpp_sitl.link import MavlinkEndpoint
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.testing.fake_gcs import FakeGcs


def make(burst: int = 5):
    ep = MavlinkEndpoint(ParamStore(), param_burst=burst)
    gcs = FakeGcs(ep)
    gcs.poll()
    gcs.clear()
    return ep, gcs


def test_request_list_streams_every_parameter_in_index_order_a_few_per_poll():
    ep, gcs = make(burst=4)
    n = len(ep.params)
    gcs.send(mav.MAVLink_param_request_list_message(1, 1))
    assert gcs.count("PARAM_VALUE") == 0  # nothing until the runtime polls
    per_poll = []
    for _ in range(100):
        gcs.advance(1000, 1000)
        per_poll.append(len(gcs.take("PARAM_VALUE")))
        if sum(per_poll) == n:
            break
    assert sum(per_poll) == n and max(per_poll) == 4
    assert not ep.param_service.busy


def test_request_list_content():
    ep, gcs = make()
    gcs.send(mav.MAVLink_param_request_list_message(1, 1))
    gcs.advance(100_000, 1000)
    values = gcs.take("PARAM_VALUE")
    assert [v.param_index for v in values] == list(range(len(ep.params)))
    assert {v.param_count for v in values} == {len(ep.params)}
    by_name = {v.param_id: v for v in values}
    assert by_name["ARMING_CHECK"].param_value == 1.0
    assert by_name["ARMING_CHECK"].param_type == mav.MAV_PARAM_TYPE_INT32
    assert by_name["SIM_STUCK_ANGLE"].param_type == mav.MAV_PARAM_TYPE_REAL32


def test_request_list_goes_only_to_the_requesting_link():
    ep = MavlinkEndpoint(ParamStore())
    peers: list[FakeGcs] = []
    a = FakeGcs(ep, link_id=0, peers=peers)
    b = FakeGcs(ep, link_id=1, peers=peers)
    b.send(mav.MAVLink_param_request_list_message(1, 1))
    a.advance(100_000, 1000)
    assert a.count("PARAM_VALUE") == 0 and b.count("PARAM_VALUE") == len(ep.params)


def test_request_read_by_name_and_by_index():
    ep, gcs = make()
    gcs.send(mav.MAVLink_param_request_read_message(1, 1, b"WPNAV_SPEED", -1))
    (v,) = gcs.take("PARAM_VALUE")
    assert v.param_id == "WPNAV_SPEED" and v.param_value == 200.0
    assert v.param_index == ep.params.index_of("WPNAV_SPEED")
    gcs.send(mav.MAVLink_param_request_read_message(1, 1, b"", 0))
    (v,) = gcs.take("PARAM_VALUE")
    assert v.param_id == "SYSID_THISMAV" and v.param_index == 0
    gcs.send(mav.MAVLink_param_request_read_message(1, 1, b"NOPE", -1))
    gcs.send(mav.MAVLink_param_request_read_message(1, 1, b"", 10_000))
    assert gcs.inbox == []


def test_param_set_accepted_is_echoed_to_every_link_and_reported():
    ep = MavlinkEndpoint(ParamStore())
    peers: list[FakeGcs] = []
    a = FakeGcs(ep, link_id=0, peers=peers)
    b = FakeGcs(ep, link_id=1, peers=peers)
    (cmd,) = a.send(
        mav.MAVLink_param_set_message(1, 1, b"SIM_STUCK_PROP", 3.0, mav.MAV_PARAM_TYPE_INT32)
    )
    assert isinstance(cmd, ParamChanged) and cmd.name == "SIM_STUCK_PROP" and cmd.value == 3
    assert ep.params.get("SIM_STUCK_PROP") == 3
    assert ep.params.drain_changes() == [("SIM_STUCK_PROP", 3)]
    for gcs in (a, b):
        (v,) = gcs.take("PARAM_VALUE")
        assert v.param_id == "SIM_STUCK_PROP" and v.param_value == 3.0


def test_param_set_refused_echoes_the_old_value_and_says_why():
    ep, gcs = make()
    for i, value in enumerate((9.0, 1.5, math.nan, math.inf)):
        # one second apart: refusal texts are limited to one per second per peer and kind
        assert gcs.send(mav.MAVLink_param_set_message(1, 1, b"SIM_STUCK_PROP", value, 6),
                        now_us=i * 1_000_000) == []
        (v,) = gcs.take("PARAM_VALUE")
        assert v.param_value == 0.0
        (text,) = gcs.texts()
        assert "SIM_STUCK_PROP" in text
    assert ep.params.get("SIM_STUCK_PROP") == 0 and ep.params.drain_changes() == []


def test_param_set_unknown_or_for_another_system_is_ignored():
    ep, gcs = make()
    assert gcs.send(mav.MAVLink_param_set_message(1, 1, b"TYPO", 1.0, 9)) == []
    assert gcs.send(mav.MAVLink_param_set_message(2, 1, b"SIM_STUCK_PROP", 2.0, 6)) == []
    assert gcs.inbox == [] and ep.params.get("SIM_STUCK_PROP") == 0


def test_param_set_type_field_is_not_trusted():
    ep, gcs = make()
    # an INT32 parameter written with the REAL32 type (or a byte-wise encoding) still must be
    # an integral float
    (cmd,) = gcs.send(mav.MAVLink_param_set_message(1, 1, b"SYS_FAILURE_EN", 1.0, 9))
    assert ep.params.get("SYS_FAILURE_EN") == 1
    (v,) = gcs.take("PARAM_VALUE")
    assert v.param_type == mav.MAV_PARAM_TYPE_INT32


def test_runtime_changes_can_be_announced():
    ep, gcs = make()
    ep.params.set("SIM_OMEGA0", 650.0)
    ep.announce_param("SIM_OMEGA0")
    gcs._deliver(ep.flush())
    (v,) = gcs.take("PARAM_VALUE")
    assert v.param_id == "SIM_OMEGA0" and v.param_value == 650.0
