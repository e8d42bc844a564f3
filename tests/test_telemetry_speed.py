"""Issue 14, telemetry's cost per message: it converts one vector at a time in plain floats
(link/telemetry.py's ``_ned``, ``_frd``, ``_quat_ned``, ``_yaw_ned``), each bit for bit what
model/frames.py's numpy function gives, NaN, infinities and signed zeros included (the
quaternion, which telemetry makes finite first, on finite values); MAVLink's frame CRC is
fastcrc's, the same checksum as pymavlink's Python loop."""

from __future__ import annotations

import math
import struct

import numpy as np

from cvpp_sitl.link import _mavlink_cvpp as dialect
from cvpp_sitl.link import telemetry as tm
from cvpp_sitl.model import frames

SPECIAL = [0.0, -0.0, math.nan, -math.nan, math.inf, -math.inf, 1e-300, -5e-324, 3.4e38]


def bits(values) -> list[bytes]:
    return [struct.pack("<d", float(v)) for v in values]


def vectors(n: int, size: int, special=SPECIAL):
    rng = np.random.default_rng(3)
    for k in range(n):
        v = rng.normal(scale=10.0 ** rng.integers(-3, 4), size=size)
        if k % 3 == 0:  # some special values in some places
            for i in range(size):
                if rng.random() < 0.4:
                    v[i] = special[int(rng.integers(len(special)))]
        yield v.tolist()


def test_vector_conversions_match_frames_bit_for_bit():
    for v in vectors(3000, 3):
        assert bits(tm._ned(v)) == bits(frames.enu_to_ned(v))
        assert bits(tm._frd(v)) == bits(frames.body_rates_flu_to_frd(v))
    # the attitude quaternion is made finite before it is converted (telemetry's _fin): a NaN
    # the product makes of an infinity may differ in its sign bit
    for q in vectors(3000, 4, [v for v in SPECIAL if math.isfinite(v)]):
        assert bits(tm._quat_ned(q)) == bits(frames.quat_paper_to_mavlink(q))


def test_yaw_matches_frames_bit_for_bit():
    rng = np.random.default_rng(4)
    angles = [*rng.uniform(-20.0, 20.0, 5000), *(k * math.pi / 4 for k in range(-16, 17)),
              0.0, -0.0, math.pi / 2, -math.pi / 2, 5 * math.pi / 2, 1e-17, -1e-17]
    for psi in angles:
        assert bits([tm._yaw_ned(psi)]) == bits([frames.psi_to_yaw_ned(psi)])
        assert bits(tm._attitude_ned_angles(0.1, -0.2, psi)) == bits(
            frames.euler_paper_to_mavlink(0.1, -0.2, psi))


def test_frame_crc_is_compiled_and_the_same_checksum():
    assert dialect.x25crc is dialect._x25crc_fast  # fastcrc is installed (pyproject.toml)
    rng = np.random.default_rng(5)
    for n in range(600):
        buf = rng.integers(0, 256, size=n % 290, dtype=np.uint8).tobytes()
        fast, slow = dialect._x25crc_fast(buf), dialect._x25crc_slow(buf)
        assert fast.crc == slow.crc
        fast.accumulate(bytes([n % 256]))
        slow.accumulate(bytes([n % 256]))
        assert fast.crc == slow.crc
