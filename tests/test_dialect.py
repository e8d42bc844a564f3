"""The cvpp MAVLink dialect: generated module up to date, CVPP_STATUS, datagram parsing."""

from __future__ import annotations

import importlib.util
import math
import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cvpp_sitl.autopilot.vocabulary import CopterMode, LandedState, Result, Severity
from cvpp_sitl.link import _mavlink_cvpp
from cvpp_sitl.link.dialect import (
    CVPP_STATUS_ID,
    CvppStatusFlags,
    MavResult,
    MissionResult,
    Packer,
    mavlink,
    parse_datagram,
)

ROOT = Path(__file__).resolve().parent.parent


def _gen_script():
    path = ROOT / "scripts" / "gen_dialect.py"
    spec = importlib.util.spec_from_file_location("gen_dialect", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_generated_module_is_up_to_date(tmp_path):
    gen = _gen_script()
    fresh = tmp_path / "_mavlink_cvpp.py"
    gen.generate(fresh)
    committed = Path(_mavlink_cvpp.__file__).read_bytes()
    assert fresh.read_bytes() == committed, (
        "cvpp_sitl/_mavlink_cvpp.py is stale: run `python scripts/gen_dialect.py` "
        "(mavlink/cvpp.xml or the installed pymavlink's common.xml changed)"
    )


def test_cvpp_status_id_is_free_in_pymavlink_all_dialect():
    from pymavlink.dialects.v20 import all as all_dialect

    assert CVPP_STATUS_ID == 52900
    assert CVPP_STATUS_ID not in all_dialect.mavlink_map
    # and our dialect keeps all of common
    from pymavlink.dialects.v20 import common

    assert set(common.mavlink_map) < set(mavlink.mavlink_map)
    for msg_id, cls in common.mavlink_map.items():
        assert mavlink.mavlink_map[msg_id].crc_extra == cls.crc_extra



def test_ardupilot_messages_are_ardupilotmegas_own():
    # The ArduPilot-only messages we define (mavlink/cvpp.xml) must be wire-identical to
    # ardupilotmega.xml's, so that MAVProxy and QGroundControl decode them as ArduPilot's.
    from pymavlink.dialects.v20 import ardupilotmega, common

    ours = (set(mavlink.mavlink_map) - set(common.mavlink_map)
            - {CVPP_STATUS_ID, mavlink.MAVLINK_MSG_ID_COMPONENT_METADATA})
    assert ours, "no ArduPilot messages in the dialect"
    for msg_id in ours:
        mine, theirs = mavlink.mavlink_map[msg_id], ardupilotmega.mavlink_map[msg_id]
        assert (mine.msgname, mine.crc_extra, mine.fieldnames, mine.fieldtypes) == (
            theirs.msgname, theirs.crc_extra, theirs.fieldnames, theirs.fieldtypes), mine.msgname
    for name in ("EKF_STATUS_FLAGS",):
        assert {k: e.name for k, e in mavlink.enums[name].items()} == {
            k: e.name for k, e in ardupilotmega.enums[name].items()}

def test_component_metadata_is_mavlink_commons_own():
    # COMPONENT_METADATA (397) is in MAVLink's common.xml, newer than pymavlink's copy (issue 13):
    # the C headers generated from it give MAVLINK_MSG_ID_COMPONENT_METADATA_CRC 182 and a
    # 108-byte payload, which QGroundControl and MAVSDK use.
    cls = mavlink.MAVLink_component_metadata_message
    assert (cls.id, cls.crc_extra, cls.fieldnames) == (397, 182, ["time_boot_ms", "file_crc",
                                                                  "uri"])
    assert cls.unpacker.size == 108


def test_flags_enum_mirrors_xml():
    xml = mavlink.enums["CVPP_STATUS_FLAGS"]
    entries = {
        e.name.removeprefix("CVPP_STATUS_FLAGS_"): v
        for v, e in xml.items()
        if not e.name.endswith("ENUM_END")
    }
    assert entries == {f.name: f.value for f in CvppStatusFlags}


def test_mode_and_result_numbers_are_ardupilot_and_mavlink_ones():
    # every ArduCopter mode, numbered as ardupilotmega.xml's COPTER_MODE
    from pymavlink.dialects.v20 import ardupilotmega

    assert {m.name: m.value for m in CopterMode} == {
        e.name.removeprefix("COPTER_MODE_"): v
        for v, e in ardupilotmega.enums["COPTER_MODE"].items()
        if not e.name.endswith("ENUM_END")
    }
    assert CopterMode.STABILIZE == 0 and CopterMode.BRAKE == 17 and CopterMode.SMART_RTL == 21
    assert MavResult.UNSUPPORTED == 3 and MavResult.DENIED == 2
    assert MissionResult.INVALID_SEQUENCE == 13 and MissionResult.NO_SPACE == 4


@pytest.mark.parametrize("enum, prefix", [
    (LandedState, "MAV_LANDED_STATE_"), (Result, "MAV_RESULT_"), (Severity, "MAV_SEVERITY_")])
def test_autopilot_vocabulary_maps_onto_mavlink_numbers(enum, prefix):
    # The autopilot owns these enums; the link sends their values as MAVLink's numbers.
    for member in enum:
        assert getattr(mavlink, prefix + member.name) == member.value, member


def test_the_autopilots_mavlink_numbers_are_common_xmls():
    # Issue 14: the autopilot holds its own MAV_CMD / MAV_FRAME numbers instead of importing
    # pymavlink's common dialect; each is common.xml's, under its name.
    from pymavlink.dialects.v20 import common

    from cvpp_sitl.autopilot.vocabulary import MavNumbers, mav_enum_name

    names = [n for n in vars(MavNumbers) if n.startswith("MAV_")]
    assert len(names) >= 25
    for name in names:
        assert getattr(MavNumbers, name) == getattr(common, name), name
    for enum in ("MAV_CMD", "MAV_FRAME"):
        for value, entry in common.enums[enum].items():
            assert mav_enum_name(enum, value) == entry.name, (enum, value)
    assert mav_enum_name("MAV_CMD", 65000) == "unknown"


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


finite32 = st.floats(allow_nan=False, allow_infinity=False, width=32)


@settings(max_examples=200, deadline=None)
@given(
    t=st.integers(0, 2**32 - 1),
    floats=st.lists(finite32, min_size=6, max_size=6),
    flags=st.integers(0, 31),
    prop=st.integers(0, 4),
)
def test_cvpp_status_round_trip(t, floats, flags, prop):
    msg = mavlink.MAVLink_cvpp_status_message(t, *floats, flags, prop)
    data = Packer(1, 1).pack(msg)
    assert data[0] == 0xFD  # MAVLink 2 (id > 255 needs it)
    got, errors = parse_datagram(data)
    assert errors == 0 and len(got) == 1
    back = got[0]
    assert back.get_msgId() == CVPP_STATUS_ID
    assert back.time_boot_ms == t and back.flags == flags and back.stuck_prop == prop
    names = [
        "stuck_angle_rad",
        "omega0_rad_s",
        "omega0_target_rad_s",
        "r_star_rad_s",
        "r_rad_s",
        "c_dagger_rad",
    ]
    assert [getattr(back, n) for n in names] == [_f32(v) for v in floats]


def _frame(seq: int = 0) -> bytes:
    packer = Packer(255, 190)
    for _ in range(seq):
        packer.pack(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    return packer.pack(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))


def test_packer_sequence_increments_and_wraps():
    packer = Packer(1, 1)
    seqs = [packer.pack(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3))[4] for _ in range(258)]
    assert seqs[:3] == [0, 1, 2] and seqs[255] == 255 and seqs[256] == 0


def test_parse_datagram_good_bad_truncated_and_several():
    good = _frame()
    assert len(parse_datagram(good)[0]) == 1
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    assert parse_datagram(bytes(bad_crc)) == ([], 1)
    msgs, errors = parse_datagram(good[:-4])
    assert msgs == [] and errors == 1
    msgs, errors = parse_datagram(good + _frame(1))
    assert len(msgs) == 2 and errors == 0
    msgs, errors = parse_datagram(b"\x00junk" + good)
    assert len(msgs) == 1 and errors == 1  # junk counted, the frame after it still decodes
    assert parse_datagram(b"") == ([], 0)


def test_parse_datagram_state_does_not_leak_between_datagrams():
    good = _frame()
    # a datagram ending in a partial frame must not swallow the start of the next one
    parse_datagram(good[: len(good) // 2])
    msgs, errors = parse_datagram(good)
    assert len(msgs) == 1 and errors == 0


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_parse_datagram_never_raises(data):
    msgs, errors = parse_datagram(data)
    assert errors >= 0
    for m in msgs:
        assert m.get_type() not in ("BAD_DATA",)


def test_unknown_message_ids_are_dropped_quietly():
    packer = Packer(1, 1)
    data = bytearray(packer.pack(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3)))
    data[7:10] = (0xFFFFFF).to_bytes(3, "little")  # msgid no dialect has
    msgs, errors = parse_datagram(bytes(data))
    assert msgs == [] and errors == 0


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_floats_survive_the_codec(value):
    # the codec itself carries NaN/inf: it is the endpoint's job to refuse them
    msg = mavlink.MAVLink_command_long_message(1, 1, 400, 0, value, 0, 0, 0, 0, 0, 0)
    got, _ = parse_datagram(Packer(255, 190).pack(msg))
    assert math.isnan(got[0].param1) if math.isnan(value) else got[0].param1 == value


@settings(max_examples=100, deadline=None)
@given(
    n=st.integers(1, 8),
    cuts=st.lists(st.integers(1, 40), min_size=1, max_size=50),
    junk=st.lists(
        st.binary(max_size=6).filter(lambda b: 0xFD not in b and 0xFE not in b),
        min_size=9,
        max_size=9,
    ),
)
def test_stream_framer_recovers_frames_from_any_chunking(n, cuts, junk):
    from cvpp_sitl.link.dialect import StreamFramer

    packer = Packer(255, 190)
    frames = [
        packer.pack(mavlink.MAVLink_command_long_message(1, 1, i, 0, *[float(i)] * 7))
        for i in range(n)
    ]
    stream = b"".join(junk[i] + f for i, f in enumerate(frames)) + junk[n]
    framer = StreamFramer()
    out, pos, k = [], 0, 0
    while pos < len(stream):
        step = cuts[k % len(cuts)]
        out.extend(framer.feed(stream[pos : pos + step]))
        pos += step
        k += 1
    assert out == frames
