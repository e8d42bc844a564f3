"""Seeded fuzz of the MavlinkEndpoint: garbage, truncated and corrupted frames, and valid messages
with random field values (NaN, infinities, extremes). The endpoint must never raise, never let a
non-finite value into a Command, and only ever send well-formed frames.
"""

from __future__ import annotations

import math
import random
import struct
from dataclasses import fields

import pytest

from cvpp_sitl.autopilot.commands import MissionUploaded
from cvpp_sitl.autopilot.paramstore import ParamStore
from cvpp_sitl.autopilot.snapshot import VehicleSnapshot
from cvpp_sitl.autopilot.vocabulary import CopterMode, LandedState
from cvpp_sitl.link import MavlinkEndpoint, MissionTimeouts
from cvpp_sitl.link.dialect import MavResult, Packer, parse_datagram
from cvpp_sitl.link.dialect import mavlink as mav

HANDLED = [
    mav.MAVLink_heartbeat_message,
    mav.MAVLink_command_long_message,
    mav.MAVLink_command_int_message,
    mav.MAVLink_set_mode_message,
    mav.MAVLink_param_request_list_message,
    mav.MAVLink_param_request_read_message,
    mav.MAVLink_param_set_message,
    mav.MAVLink_mission_count_message,
    mav.MAVLink_mission_item_message,
    mav.MAVLink_mission_item_int_message,
    mav.MAVLink_mission_request_message,
    mav.MAVLink_mission_request_int_message,
    mav.MAVLink_mission_request_list_message,
    mav.MAVLink_mission_ack_message,
    mav.MAVLink_mission_clear_all_message,
    mav.MAVLink_mission_set_current_message,
    mav.MAVLink_set_position_target_local_ned_message,
    mav.MAVLink_set_position_target_global_int_message,
    mav.MAVLink_request_data_stream_message,
    mav.MAVLink_timesync_message,
    mav.MAVLink_file_transfer_protocol_message,
]
ALL = list(mav.mavlink_map.values())
KNOWN_COMMANDS = [
    400,
    176,
    22,
    21,
    20,
    300,
    178,
    192,
    420,
    224,
    512,
    520,
    511,
    510,
    410,
    245,
    246,
    115,
    179,
    31999,
]
PARAM_NAMES = [name.encode() for name in ParamStore()] + [b"", b"\xff\xfe", b"X" * 16]
INT_RANGES = {
    "uint8_t": (0, 255),
    "int8_t": (-128, 127),
    "uint16_t": (0, 65535),
    "int16_t": (-32768, 32767),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "char": (0, 255),
}
NASTY_FLOATS = [
    math.nan,
    math.inf,
    -math.inf,
    0.0,
    -0.0,
    1e38,
    -1e38,
    3.4e38,
    1e-45,
    1.0,
    -1.0,
    0.5,
    2989.0,
    21196.0,
    102.0,
    2.0,
    1e7,
    -1.0e7,
]


def _float(rng: random.Random) -> float:
    r = rng.random()
    if r < 0.35:
        return rng.choice(NASTY_FLOATS)
    if r < 0.7:
        return rng.uniform(-10, 10)
    return struct.unpack("<f", struct.pack("<I", rng.getrandbits(32)))[0]


def _int(rng: random.Random, lo: int, hi: int) -> int:
    r = rng.random()
    if r < 0.3:
        return rng.choice([lo, hi, 0, 1, min(hi, 2), min(hi, 4)])
    if r < 0.6:
        return rng.randint(max(lo, 0), min(hi, 600))
    return rng.randint(lo, hi)


def _value(rng, ftype: str, length: int, name: str):
    base = ftype.split("[")[0]
    if base == "char":
        if name == "param_id":
            return rng.choice(PARAM_NAMES)
        return bytes(rng.getrandbits(8) for _ in range(rng.randint(0, length)))
    if length > 1:
        return [_value(rng, base, 1, name) for _ in range(length)]
    if base in ("float", "double"):
        return _float(rng)
    lo, hi = INT_RANGES[base]
    if name == "target_system":
        return rng.choice([1, 1, 1, 0, rng.randint(0, 255)])
    if name == "target_component":
        return rng.choice([1, 1, 0, rng.randint(0, 255)])
    if name == "command":
        return rng.choice(KNOWN_COMMANDS + [rng.randint(0, 65535)])
    if name == "mission_type":
        return rng.choice([0, 0, 0, 1, 2, 255, rng.randint(0, 255)])
    if name == "current":
        return rng.choice([0, 1, 2, 3])
    if name in ("seq", "count"):
        return rng.choice([0, 1, 2, 3, rng.randint(0, 65535)])
    if name == "type_mask":
        return rng.choice(TYPE_MASKS + [rng.randint(0, 65535)])
    if name in ("coordinate_frame", "frame"):
        return rng.choice([0, 1, 2, 3, 5, 6, 7, 8, 9, 11, 12, rng.randint(0, 255)])
    if name in ("lat_int", "x") and rng.random() < 0.5:
        return 473977420 + rng.randint(-10_000, 10_000)
    if name in ("lon_int", "y") and rng.random() < 0.5:
        return 85455940 + rng.randint(-10_000, 10_000)
    return _int(rng, lo, hi)


TYPE_MASKS = [0x09F8, 0x0DF8, 0x09C7, 0x0DC7, 0x05C7, 0x0DC0, 0x0000, 0x0FFF, 0x0E3F]
HOME_E7 = (473977420, 85455940)


def _command(rng: random.Random, as_int: bool):
    """A command with plausible parameters (mostly), sometimes poisoned with nasty floats."""
    cmd = rng.choice(KNOWN_COMMANDS)
    p = [rng.choice([0.0, 1.0, 2.0, 4.0, 5.0, -1.0]) for _ in range(7)]
    if cmd == 420:
        p[:4] = [102.0, rng.choice([0.0, 2.0]), float(rng.randint(0, 4)), rng.uniform(-0.3, 0.3)]
    elif cmd == 192:
        p[4:7] = [47.3977 + rng.uniform(-1e-3, 1e-3), 8.5456 + rng.uniform(-1e-3, 1e-3), 500.0]
    elif cmd == 178:
        p[:2] = [1.0, rng.uniform(-2, 20)]
    elif cmd == 511:
        p[:2] = [float(rng.choice([30, 33, 0, 52900, 9999])), float(rng.choice([-1, 0, 20000]))]
    for _ in range(rng.choice([0, 0, 1, 2])):
        p[rng.randrange(7)] = rng.choice(NASTY_FLOATS)
    ts = rng.choice([1, 1, 0])
    if as_int:
        frame = rng.choice([0, 3, 5, 6, 11])
        x, y = (int(HOME_E7[0] + rng.randint(-9999, 9999)), int(HOME_E7[1]))
        return mav.MAVLink_command_int_message(ts, 1, frame, cmd, 0, 0, *p[:4], x, y, p[6])
    return mav.MAVLink_command_long_message(ts, 1, cmd, rng.choice([0, 0, 1, 2]), *p)


def _param_set(rng: random.Random):
    name = rng.choice(PARAM_NAMES)
    value = rng.choice([0.0, 1.0, 2.0, 3.0, 200.0, 0.1, rng.uniform(-1e3, 1e3)] + NASTY_FLOATS)
    return mav.MAVLink_param_set_message(1, 1, name, value, rng.choice([6, 9]))


def _upload(rng: random.Random) -> list:
    """A whole (mostly valid) mission upload: COUNT then items 0..n-1, some poisoned."""
    n = rng.randint(1, 6)
    msgs = [mav.MAVLink_mission_count_message(1, 1, n, 0)]
    for seq in range(n):
        p = [0.0, 0.0, 0.0, rng.choice([0.0, math.nan])]
        z = 10.0
        if rng.random() < 0.15:
            p[rng.randrange(4)] = rng.choice(NASTY_FLOATS)
        if rng.random() < 0.05:
            z = rng.choice(NASTY_FLOATS)
        msgs.append(
            mav.MAVLink_mission_item_int_message(
                1,
                1,
                seq,
                6,
                rng.choice([16, 16, 22, 21, 20, 178, 177]),
                0,
                1,
                *p,
                HOME_E7[0] + seq * 100,
                HOME_E7[1],
                z,
                0,
            )
        )
    return msgs


def random_message(rng: random.Random):
    r = rng.random()
    if r < 0.15:
        return _command(rng, as_int=rng.random() < 0.4)
    if r < 0.2:
        return _param_set(rng)
    cls = rng.choice(HANDLED) if rng.random() < 0.85 else rng.choice(ALL)
    values = [
        _value(rng, t, n, name)
        for name, t, n in zip(cls.fieldnames, cls.fieldtypes, cls.array_lengths, strict=True)
    ]
    return cls(*values)


def datagrams(seed: int, n: int):
    """``n`` fuzz datagrams from a seed (deterministic)."""
    rng = random.Random(seed)
    packers = [Packer(255, 190), Packer(254, 1), Packer(1, 1), Packer(200, 0)]
    produced = 0
    while produced < n:
        kind = rng.random()
        if kind < 0.01:
            packer = rng.choice(packers)
            for msg in _upload(rng):
                if produced < n:
                    produced += 1
                    yield packer.pack(msg)
            continue
        if kind < 0.1:
            data = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 300)))
        else:
            try:
                frame = rng.choice(packers).pack(random_message(rng))
            except (struct.error, TypeError, ValueError, OverflowError):
                continue
            if kind < 0.18:
                data = frame[: rng.randint(0, len(frame) - 1)]
            elif kind < 0.26:
                b = bytearray(frame)
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
                data = bytes(b)
            elif kind < 0.32:
                data = frame + bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 20)))
            else:
                data = frame
        produced += 1
        yield data


def _finite_everywhere(cmd) -> bool:
    if isinstance(cmd, MissionUploaded):
        # MissionItem: param1..4 may be NaN ("default"); never infinite; x, y, z finite
        return all(
            not any(math.isinf(v) for v in (i.param1, i.param2, i.param3, i.param4))
            and all(math.isfinite(v) for v in (i.x, i.y, i.z))
            for i in cmd.items
        )
    for f in fields(cmd):
        value = getattr(cmd, f.name)
        for v in value if isinstance(value, tuple) else (value,):
            if isinstance(v, float) and not math.isfinite(v):
                return False
    return True


def _snapshot(rng: random.Random, now_us: int) -> VehicleSnapshot:
    def f():
        return _float(rng) if rng.random() < 0.2 else rng.uniform(-50, 50)

    return VehicleSnapshot(
        now_us=now_us,
        armed=rng.random() < 0.5,
        custom_mode=rng.choice(list(CopterMode)),
        landed_state=rng.choice(list(LandedState)),
        pos_enu_m=(f(), f(), f()),
        vel_enu_m_s=(f(), f(), f()),
        euler_rad=(f(), f(), f()),
        body_rates_flu_rad_s=(f(), f(), f()),
        home_set=rng.random() < 0.9,
        pitch_cmd_rad=(f(), f(), f(), f()),
        stuck_prop=rng.randint(0, 4),
        mission_total=rng.randint(0, 10),
        mission_seq=rng.randint(0, 10),
    )


def run_fuzz(seed: int, n: int) -> MavlinkEndpoint:
    rng = random.Random(seed ^ 0x5EED)
    params = ParamStore(overrides={"SYS_FAILURE_EN": 1})
    ep = MavlinkEndpoint(params, mission_timeouts=MissionTimeouts(retry_us=100_000, max_retries=2))
    now = 0
    pending = []
    commands = 0
    for i, data in enumerate(datagrams(seed, n)):
        now += rng.randint(0, 20_000)
        link = rng.randint(0, 2)
        for cmd in ep.receive(data, link, now):
            commands += 1
            assert _finite_everywhere(cmd), cmd
            if cmd.needs_completion:
                pending.append(cmd)
        if pending and rng.random() < 0.3:
            cmd = pending.pop(rng.randrange(len(pending)))
            assert ep.complete(cmd, rng.choice(list(MavResult)), rng.choice([None, "x" * 70]))
        if i % 25 == 0:
            out = ep.poll(_snapshot(rng, now), now)
        else:
            out = ep.flush()
        for link_id, frame in out:
            assert link_id is None or 0 <= link_id <= 2
            msgs, errors = parse_datagram(frame)
            assert errors == 0 and len(msgs) == 1
    assert ep.stats.handler_errors == 0
    assert ep.stats.nonfinite_dropped == 0
    assert commands > n // 200  # the fuzz reaches the command paths, not only the parser
    return ep


def test_fuzz_20000_datagrams():
    ep = run_fuzz(seed=20240601, n=20_000)
    assert ep.stats.rx_datagrams == 20_000
    assert ep.stats.rx_errors > 1000 and ep.stats.rx_messages > 10_000


@pytest.mark.slow
@pytest.mark.parametrize("seed", [3])
def test_fuzz_long(seed):
    run_fuzz(seed=seed, n=100_000)
