"""Tests of cvpp_sitl.model.frames: each conversion both ways, against rotation matrices,
physically."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from cvpp_sitl.model import frames
from cvpp_sitl.model.frames import ENU_TO_NED, FRD_TO_FLU, PX4_DEFAULT_HOME, Home

angle = st.floats(-math.pi, math.pi, allow_nan=False)
# Keep away from gimbal lock (pitch = +-pi/2), where Euler angles are not unique.
pitch = st.floats(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3, allow_nan=False)
coord = st.floats(-1e4, 1e4, allow_nan=False)
vec3 = st.tuples(coord, coord, coord).map(np.array)
local = st.floats(-2000.0, 2000.0, allow_nan=False)
quat = (
    st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4)
    .map(np.array)
    .filter(lambda q: np.linalg.norm(q) > 1e-3)
    .map(lambda q: q / np.linalg.norm(q))
)


def rot_x(a: float) -> np.ndarray:
    return frames.euler_to_matrix(a, 0.0, 0.0)


# ----------------------------------------------------------------------------------------------
# Matrices and Euler angles
# ----------------------------------------------------------------------------------------------


def test_euler_to_matrix_is_rz_ry_rx():
    # Hand-built elementary rotations, eq. (1): R = Rz(psi) Ry(theta) Rx(phi).
    phi, theta, psi = 0.3, -0.4, 2.0

    def rz(a):
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

    def ry(a):
        return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])

    def rx(a):
        return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])

    assert_allclose(frames.euler_to_matrix(phi, theta, psi), rz(psi) @ ry(theta) @ rx(phi))


def test_permutation_times_flip_is_rz_90():
    assert_allclose(
        ENU_TO_NED @ FRD_TO_FLU, frames.euler_to_matrix(0.0, 0.0, math.pi / 2), atol=1e-15
    )


@given(angle, pitch, angle)
def test_matrix_to_euler_round_trip(roll, pitch_, yaw):
    r, p, y = frames.matrix_to_euler(frames.euler_to_matrix(roll, pitch_, yaw))
    assert_allclose(
        frames.euler_to_matrix(r, p, y), frames.euler_to_matrix(roll, pitch_, yaw), atol=1e-12
    )
    assert abs(p - pitch_) < 1e-9


@given(angle, pitch, angle)
def test_euler_paper_to_mavlink_matches_rotation_matrices(phi, theta, psi):
    r_enu_flu = frames.euler_to_matrix(phi, theta, psi)
    r_ned_frd = ENU_TO_NED @ r_enu_flu @ FRD_TO_FLU
    roll, pitch_, yaw = frames.euler_paper_to_mavlink(phi, theta, psi)
    assert_allclose(frames.euler_to_matrix(roll, pitch_, yaw), r_ned_frd, atol=1e-12)
    # ...and the angles a MAVLink reader would extract from that matrix are the same ones.
    assert_allclose(frames.matrix_to_euler(r_ned_frd)[1], pitch_, atol=1e-9)
    assert -math.pi < yaw <= math.pi


@given(angle, pitch, angle)
def test_euler_round_trip(phi, theta, psi):
    back = frames.euler_mavlink_to_paper(*frames.euler_paper_to_mavlink(phi, theta, psi))
    assert back[0] == phi
    assert back[1] == theta
    assert abs(frames.wrap_pi(back[2] - psi)) < 1e-12


def test_euler_conversion_accepts_arrays():
    psi = np.array([0.0, math.pi / 2, math.pi])
    _, _, yaw = frames.euler_paper_to_mavlink(np.zeros(3), np.zeros(3), psi)
    assert_allclose(yaw, [math.pi / 2, 0.0, -math.pi / 2], atol=1e-15)


@given(st.floats(-100.0, 100.0, allow_nan=False))
def test_wrap_pi_interval_and_equivalence(a):
    w = frames.wrap_pi(a)
    assert -math.pi < w <= math.pi
    assert abs(math.sin(w) - math.sin(a)) < 1e-9 and abs(math.cos(w) - math.cos(a)) < 1e-9


def test_wrap_pi_edges():
    assert frames.wrap_pi(math.pi) == math.pi
    assert frames.wrap_pi(-math.pi) == math.pi
    assert frames.wrap_pi(0.0) == 0.0


# ----------------------------------------------------------------------------------------------
# Physical meaning of the attitude conversion
# ----------------------------------------------------------------------------------------------


def test_psi_zero_nose_east_is_mavlink_yaw_plus_half_pi():
    _, _, yaw = frames.euler_paper_to_mavlink(0.0, 0.0, 0.0)
    assert yaw == pytest.approx(math.pi / 2)
    # Nose North (psi = pi/2) is MAVLink yaw 0, nose West -pi/2, nose South +pi.
    assert frames.euler_paper_to_mavlink(0.0, 0.0, math.pi / 2)[2] == pytest.approx(0.0)
    assert frames.euler_paper_to_mavlink(0.0, 0.0, math.pi)[2] == pytest.approx(-math.pi / 2)
    assert frames.euler_paper_to_mavlink(0.0, 0.0, -math.pi / 2)[2] == pytest.approx(math.pi)


def test_positive_paper_pitch_is_nose_down_and_negative_mavlink_pitch():
    theta = 0.2
    r = frames.euler_to_matrix(0.0, theta, 0.0)
    nose_enu = r @ np.array([1.0, 0.0, 0.0])
    assert nose_enu[2] < 0.0  # rotation about +y (left) tips the nose down
    _, pitch_, _ = frames.euler_paper_to_mavlink(0.0, theta, 0.0)
    assert pitch_ == pytest.approx(-theta)
    # MAVLink agrees: negative pitch is nose down in NED (nose has positive down component).
    nose_ned = frames.euler_to_matrix(0.0, pitch_, math.pi / 2) @ np.array([1.0, 0.0, 0.0])
    assert nose_ned[2] > 0.0
    assert_allclose(nose_ned, frames.enu_to_ned(nose_enu), atol=1e-12)


def test_positive_paper_roll_is_right_wing_down_in_both_frames():
    phi = 0.3
    left_wing_enu = frames.euler_to_matrix(phi, 0.0, 0.0) @ np.array([0.0, 1.0, 0.0])
    assert left_wing_enu[2] > 0.0  # rotation about +x (forward): left wing up, right wing down
    roll, _, yaw = frames.euler_paper_to_mavlink(phi, 0.0, 0.0)
    right_wing_ned = frames.euler_to_matrix(roll, 0.0, yaw) @ np.array([0.0, 1.0, 0.0])
    assert right_wing_ned[2] > 0.0  # positive MAVLink roll: right wing down
    assert roll > 0.0


# ----------------------------------------------------------------------------------------------
# Vectors and rates
# ----------------------------------------------------------------------------------------------


@given(vec3)
def test_enu_ned_round_trip_and_matrix(v):
    assert_allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    assert_allclose(frames.enu_to_ned(v), ENU_TO_NED @ v)


@given(vec3)
def test_flu_frd_round_trip_and_matrix(v):
    assert_allclose(frames.frd_to_flu(frames.flu_to_frd(v)), v)
    assert_allclose(frames.flu_to_frd(v), FRD_TO_FLU @ v)
    assert_allclose(frames.body_rates_frd_to_flu(frames.body_rates_flu_to_frd(v)), v)


def test_vectors_accept_n_by_3():
    v = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    assert_allclose(frames.enu_to_ned(v), [[2.0, 1.0, -3.0], [5.0, 4.0, -6.0]])
    assert_allclose(frames.flu_to_frd(v), [[1.0, -2.0, -3.0], [4.0, -5.0, -6.0]])
    with pytest.raises(ValueError, match="shape"):
        frames.enu_to_ned(np.zeros(4))


def test_climbing_vehicle_has_negative_ned_vz():
    vel_enu = np.array([1.0, 2.0, 3.0])  # East 1, North 2, climbing 3 m/s
    assert_allclose(frames.enu_to_ned(vel_enu), [2.0, 1.0, -3.0])


@given(angle, pitch, angle, vec3)
def test_body_rates_consistent_with_rotation(phi, theta, psi, rates_flu):
    # The world-frame angular velocity must be the same physical vector in both conventions:
    # R_ned_frd w_frd == P (R_enu_flu w_flu).
    r_enu_flu = frames.euler_to_matrix(phi, theta, psi)
    r_ned_frd = frames.euler_to_matrix(*frames.euler_paper_to_mavlink(phi, theta, psi))
    w_world_enu = r_enu_flu @ rates_flu
    w_world_ned = r_ned_frd @ frames.body_rates_flu_to_frd(rates_flu)
    assert_allclose(
        w_world_ned, frames.enu_to_ned(w_world_enu), atol=1e-9 * (1 + abs(rates_flu).max())
    )


def test_yaw_rate_world_sign():
    # Counter-clockwise turn seen from above: psi grows, compass heading (NED yaw) falls.
    assert frames.psi_rate_to_yaw_rate_ned(0.5) == -0.5
    assert frames.yaw_rate_ned_to_psi_rate(frames.psi_rate_to_yaw_rate_ned(0.5)) == 0.5
    # ...and the body z rate of a level vehicle says the same thing.
    assert frames.body_rates_flu_to_frd(np.array([0.0, 0.0, 0.5]))[2] == -0.5


# ----------------------------------------------------------------------------------------------
# Quaternions
# ----------------------------------------------------------------------------------------------


@given(angle, pitch, angle)
def test_quaternion_matches_matrix_conversion(phi, theta, psi):
    r_enu_flu = frames.euler_to_matrix(phi, theta, psi)
    q_enu_flu = frames.matrix_to_quat(r_enu_flu)
    assert_allclose(frames.quat_to_matrix(q_enu_flu), r_enu_flu, atol=1e-12)
    q_ned_frd = frames.quat_paper_to_mavlink(q_enu_flu)
    assert_allclose(
        frames.quat_to_matrix(q_ned_frd), ENU_TO_NED @ r_enu_flu @ FRD_TO_FLU, atol=1e-12
    )
    # MAVLink's own Euler angles of that quaternion are the converted Euler angles.
    r_from_euler = frames.euler_to_matrix(*frames.euler_paper_to_mavlink(phi, theta, psi))
    assert_allclose(frames.quat_to_matrix(q_ned_frd), r_from_euler, atol=1e-12)


@given(quat)
def test_quaternion_round_trip_and_norm(q):
    q_ned = frames.quat_paper_to_mavlink(q)
    assert np.linalg.norm(q_ned) == pytest.approx(1.0, abs=1e-12)
    assert_allclose(frames.quat_mavlink_to_paper(q_ned), q, atol=1e-12)


def test_quaternion_identity_and_batch():
    # Level, nose East: MAVLink sees level, nose East = yaw +90 deg about down.
    q_ned = frames.quat_paper_to_mavlink(np.array([1.0, 0.0, 0.0, 0.0]))
    assert_allclose(q_ned, [math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)])
    batch = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    out = frames.quat_paper_to_mavlink(batch)
    assert out.shape == (2, 4)
    assert_allclose(out[1], frames.quat_paper_to_mavlink(batch[1]))


def test_quat_multiply_composes_rotations():
    a = frames.matrix_to_quat(frames.euler_to_matrix(0.1, 0.2, 0.3))
    b = frames.matrix_to_quat(frames.euler_to_matrix(-0.5, 0.4, 2.0))
    assert_allclose(
        frames.quat_to_matrix(frames.quat_multiply(a, b)),
        frames.quat_to_matrix(a) @ frames.quat_to_matrix(b),
        atol=1e-12,
    )


def test_matrix_to_quat_all_branches():
    # Rotations by pi about each axis exercise the non-trace branches of Shepperd's method.
    for r in (
        rot_x(math.pi),
        frames.euler_to_matrix(0, math.pi / 2, 0) @ rot_x(math.pi),
        frames.euler_to_matrix(0, 0, math.pi),
        np.eye(3),
    ):
        assert_allclose(frames.quat_to_matrix(frames.matrix_to_quat(r)), r, atol=1e-12)


def test_quat_to_matrix_rejects_zero():
    with pytest.raises(ValueError, match="non-zero"):
        frames.quat_to_matrix(np.zeros(4))


# ----------------------------------------------------------------------------------------------
# Geodesy
# ----------------------------------------------------------------------------------------------


@given(local, local, st.floats(-100.0, 1000.0, allow_nan=False))
@settings(max_examples=50)
def test_geodetic_round_trip(e, n, u):
    pos = np.array([e, n, u])
    lat, lon, alt = frames.enu_to_geodetic(PX4_DEFAULT_HOME, pos)
    assert_allclose(frames.geodetic_to_enu(PX4_DEFAULT_HOME, lat, lon, alt), pos, atol=1e-6)


def test_home_maps_to_origin():
    h = Home(-33.9, 151.2, 12.0)
    assert_allclose(frames.geodetic_to_enu(h, h.lat_deg, h.lon_deg, h.alt_amsl_m), 0.0, atol=1e-9)
    assert frames.enu_to_geodetic(h, np.zeros(3)) == pytest.approx((-33.9, 151.2, 12.0))


def test_north_east_up_physically():
    home = PX4_DEFAULT_HOME
    lat_n, lon_n, _ = frames.enu_to_geodetic(home, np.array([0.0, 10.0, 0.0]))
    assert lat_n > home.lat_deg
    assert lon_n == pytest.approx(home.lon_deg, abs=1e-12)
    # 10 m is about 10 / 111_200 deg of latitude at 47 deg N (WGS-84 meridian arc ~111.2 km/deg).
    assert (lat_n - home.lat_deg) * 111_200.0 == pytest.approx(10.0, rel=2e-3)
    lat_e, lon_e, _ = frames.enu_to_geodetic(home, np.array([10.0, 0.0, 0.0]))
    assert lon_e > home.lon_deg
    _, _, alt_up = frames.enu_to_geodetic(home, np.array([0.0, 0.0, 5.0]))
    assert alt_up == pytest.approx(home.alt_amsl_m + 5.0, abs=1e-6)


def test_geodetic_batch_shapes():
    pts = np.array([[0.0, 10.0, 0.0], [10.0, 0.0, 5.0], [0.0, 0.0, 0.0]])
    lat, lon, alt = frames.enu_to_geodetic(PX4_DEFAULT_HOME, pts)
    assert lat.shape == (3,)
    assert_allclose(frames.geodetic_to_enu(PX4_DEFAULT_HOME, lat, lon, alt), pts, atol=1e-6)


def test_home_validation_and_parse():
    assert frames.parse_home("47.397742, 8.545594,488") == PX4_DEFAULT_HOME
    for bad in ("47,8", "a,b,c", "91,0,0", "0,181,0", "0,0,nan"):
        with pytest.raises(ValueError, match="home"):
            frames.parse_home(bad)
    with pytest.raises(ValueError, match="lat_deg"):
        Home(float("inf"), 0.0, 0.0)


# ----------------------------------------------------------------------------------------------
# MAVLink integer encodings and headings
# ----------------------------------------------------------------------------------------------


@given(st.floats(-180.0, 180.0, allow_nan=False))
def test_e7_round_trip(deg):
    e7 = frames.deg_to_e7(deg)
    assert isinstance(e7, int)
    assert abs(frames.e7_to_deg(e7) - deg) <= 0.5e-7 + 1e-12


def test_e7_and_mm_edges():
    assert frames.deg_to_e7(47.397742) == 473977420
    assert frames.m_to_mm(488.0005) == 488000 or frames.m_to_mm(488.0005) == 488001
    assert frames.mm_to_m(frames.m_to_mm(-12.345)) == pytest.approx(-12.345)
    for bad in (float("nan"), 1e9):
        with pytest.raises(ValueError):
            frames.deg_to_e7(bad)
    with pytest.raises(ValueError):
        frames.m_to_mm(float("inf"))


def test_headings():
    assert frames.heading_deg(0.0) == pytest.approx(90.0)  # nose East
    assert frames.heading_deg(math.pi / 2) == pytest.approx(0.0)  # nose North
    assert frames.heading_deg(-math.pi / 2) == pytest.approx(180.0)  # nose South
    assert frames.heading_cdeg(math.pi) == 27000  # nose West
    assert frames.vfr_hud_heading_deg(math.pi) == 270
    # Just counter-clockwise of North wraps to just below 360, never to 36000.
    assert frames.heading_cdeg(math.pi / 2 + 1e-9) in (35999, 0)
    assert frames.vfr_hud_heading_deg(math.pi / 2 + 1e-4) == 0


@given(st.floats(-50.0, 50.0, allow_nan=False))
def test_heading_ranges_and_inverse(psi):
    assert 0 <= frames.heading_cdeg(psi) <= 35999
    assert 0 <= frames.vfr_hud_heading_deg(psi) <= 359
    assert 0.0 <= frames.heading_deg(psi) < 360.0
    back = frames.heading_deg_to_psi(frames.heading_deg(psi))
    assert abs(frames.wrap_pi(back - psi)) < 1e-9
    # The compass heading is the NED yaw in degrees.
    assert (
        abs(frames.wrap_pi(math.radians(frames.heading_deg(psi)) - frames.psi_to_yaw_ned(psi)))
        < 1e-9
    )
