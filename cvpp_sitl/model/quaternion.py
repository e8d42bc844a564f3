"""Unit-quaternion helpers for compiled kernels: product, exponential map and its inverse.

Quaternions are (w, x, y, z) scalars passed one by one (numba returns them as tuples without
allocating); rotation vectors are in radians.
"""

from __future__ import annotations

import math

from cvpp_sitl._kernels import njit


@njit(cache=True)
def qmul(a0, a1, a2, a3, b0, b1, b2, b3):
    """The Hamilton product a ⊗ b."""
    return (a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
            a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
            a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0)


@njit(cache=True)
def qexp(r0, r1, r2):
    """exp(½ ρ): the unit quaternion of rotation vector ρ."""
    ang = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    if ang < 1e-12:
        return 1.0, 0.5 * r0, 0.5 * r1, 0.5 * r2
    s = math.sin(0.5 * ang) / ang
    return math.cos(0.5 * ang), s * r0, s * r1, s * r2


@njit(cache=True)
def qlog(q0, q1, q2, q3):
    """Rotation vector of a unit quaternion (the shortest rotation)."""
    if q0 < 0.0:
        q0, q1, q2, q3 = -q0, -q1, -q2, -q3
    vn = math.sqrt(q1 * q1 + q2 * q2 + q3 * q3)
    if vn < 1e-12:
        return 2.0 * q1, 2.0 * q2, 2.0 * q3
    k = 2.0 * math.atan2(vn, q0) / vn
    return k * q1, k * q2, k * q3
