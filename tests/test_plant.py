"""Plant physics: equilibria, rigid-body mechanics, actuators, the fault, ground contact, batch."""

import math

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.disturbance import Kick, WindModel, kicks_at
from cvpp_sitl.model.params import FaultSpec, SimParams, VehicleParams, WindParams

V = VehicleParams()
FREE_AIR = SimParams(ground_enabled=False)
W0 = 707.7  # rad/s, the paper's experiment 1


def hovering_plant(omega0=W0, sim=FREE_AIR, altitude_m=10.0, vehicle=V):
    a = vehicle.hover_pitch_rad(omega0)
    s = pl.initial_state(vehicle, pos_m=(0, 0, altitude_m), pitch_rad=[a] * 4, omega0_rad_s=omega0)
    p = pl.Plant(vehicle, sim, s)
    p.command([a] * 4, omega0)
    return p


def run(p, seconds):
    for _ in range(round(seconds / p.dt_s)):
        p.step()
    return p.state


def test_healthy_hover_is_an_equilibrium():
    s = run(hovering_plant(), 5.0)
    assert_allclose(s[pl.POS], [0, 0, 10], atol=1e-9)
    assert_allclose(s[pl.VEL], 0, atol=1e-9)
    assert_allclose(s[pl.RATES], 0, atol=1e-12)


def test_rigid_body_gyroscopic_terms_have_the_right_sign():
    # paper-notes item 1: I ω̇ = −ω × (I ω) + τ. No thrust, no drag: torque-free motion.
    v = VehicleParams(drag_rotational_n_m_s2=0.0, drag_linear_n_s2_m2=0.0)
    p = pl.pack_params(v, FREE_AIR)
    w = np.array([0.3, -0.7, 1.1])
    x = np.zeros(13)
    x[6] = 1.0
    x[10:13] = w
    d = pl.rigid_derivative(x, np.zeros(4), 0.0, np.zeros(pl.NU), p)
    inertia = np.diag([v.inertia_x_kg_m2, v.inertia_y_kg_m2, v.inertia_z_kg_m2])
    expected = np.linalg.solve(inertia, -np.cross(w, inertia @ w))
    assert_allclose(d[10:13], expected, rtol=1e-12)
    # ṗ = (Iy − Iz) q r / Ix: with Iz > Iy, the paper's (Iz − Iy) would give the opposite sign.
    assert d[10] == pytest.approx((v.inertia_y_kg_m2 - v.inertia_z_kg_m2) * w[1] * w[2]
                                  / v.inertia_x_kg_m2)


def test_torque_free_tumble_conserves_energy_and_angular_momentum():
    v = VehicleParams(drag_rotational_n_m_s2=0.0, drag_linear_n_s2_m2=0.0)
    s = pl.initial_state(v, pos_m=(0, 0, 100), rates_rad_s=(0.5, 2.0, 0.3))
    p = pl.Plant(v, FREE_AIR, s)
    inertia = np.diag([v.inertia_x_kg_m2, v.inertia_y_kg_m2, v.inertia_z_kg_m2])

    def invariants(state):
        w = state[pl.RATES]
        r = pl.rotation_from_quat(state[pl.QUAT])
        return 0.5 * w @ inertia @ w, r @ (inertia @ w)  # energy, world angular momentum

    e0, h0 = invariants(p.state)
    run(p, 10.0)
    e1, h1 = invariants(p.state)
    assert e1 == pytest.approx(e0, rel=1e-9)
    assert_allclose(h1, h0, rtol=1e-8, atol=1e-10)


@settings(max_examples=30, deadline=None)
@given(
    rates=st.tuples(*[st.floats(-20, 20)] * 3),
    euler=st.tuples(st.floats(-3.1, 3.1), st.floats(-1.57, 1.57), st.floats(-3.1, 3.1)),
    cmd=st.tuples(*[st.floats(-0.5, 0.5)] * 4),
)
def test_quaternion_stays_unit_and_state_finite(rates, euler, cmd):
    s = pl.initial_state(V, pos_m=(0, 0, 50), euler_rad=euler, rates_rad_s=rates,
                         omega0_rad_s=900.0)
    p = pl.Plant(V, FREE_AIR, s)
    p.command(cmd, 1000.0)
    run(p, 0.5)
    assert np.all(np.isfinite(p.state))
    assert np.linalg.norm(p.state[pl.QUAT]) == pytest.approx(1.0, abs=1e-12)


def test_vertical_attitude_of_experiment_2_is_not_singular():
    # θ = ±90°: Euler kinematics divide by cos θ; the quaternion does not.
    for theta in (math.pi / 2, -math.pi / 2):
        s = pl.initial_state(V, pos_m=(0, 0, 50), euler_rad=(0.3, theta, 0.0),
                             rates_rad_s=(0.2, 0.1, 0.4), omega0_rad_s=996.9)
        p = pl.Plant(V, FREE_AIR, s)
        p.command([0.05] * 4, 996.9)
        run(p, 1.0)
        assert np.all(np.isfinite(p.state))


def test_quaternion_euler_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(200):
        e = rng.uniform([-3.1, -1.5, -3.1], [3.1, 1.5, 3.1])
        assert_allclose(pl.euler_from_quat(pl.quat_from_euler(*e)), e, atol=1e-10)


def test_thrust_direction_matches_eq_1():
    # eq. (1): ẍ m = (cψ sθ cφ + sψ sφ) u1, ÿ m = (sψ sθ cφ − cψ sφ) u1, z̈ m = cθ cφ u1 − m g
    phi, theta, psi = 0.2, -0.3, 1.1
    a = 0.2
    x = np.zeros(13)
    x[6:10] = pl.quat_from_euler(phi, theta, psi)
    p = pl.pack_params(V, FREE_AIR)
    d = pl.rigid_derivative(x, np.full(4, a), W0, np.zeros(pl.NU), p)
    u1 = 4 * V.b1(W0) * a
    cf, sf, ct, st_, cp, sp = (math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta),
                               math.cos(psi), math.sin(psi))
    assert_allclose(d[3:6], [(cp * st_ * cf + sp * sf) * u1, (sp * st_ * cf - cp * sf) * u1,
                             ct * cf * u1 - V.weight_n], rtol=1e-12)


def test_moments_follow_the_plus_layout_and_eq_3():
    p = pl.pack_params(V, FREE_AIR)
    x = np.zeros(13)
    x[6] = 1.0
    b1 = V.b1(W0)
    alpha = np.array([0.10, 0.12, 0.15, 0.19])
    d = pl.rigid_derivative(x, alpha, W0, np.zeros(pl.NU), p)
    f = b1 * alpha
    tau = V.b2(W0) + V.b3(W0) * alpha**2 + V.b4(W0) * alpha
    u2, u3, u4 = f[2] - f[0], f[3] - f[1], -tau[0] + tau[1] - tau[2] + tau[3]
    arm = V.arm_length_m
    assert_allclose(d[10:13], [arm * u3 / V.inertia_x_kg_m2, arm * u2 / V.inertia_y_kg_m2,
                               arm * u4 / V.inertia_z_kg_m2], rtol=1e-12)


def test_terminal_velocity_from_quadratic_drag():
    s = pl.initial_state(V, pos_m=(0, 0, 5000))
    p = pl.Plant(V, FREE_AIR, s)
    run(p, 30.0)
    assert p.state[5] == pytest.approx(-math.sqrt(V.weight_n / V.drag_linear_n_s2_m2), rel=1e-3)


def test_servo_lag_rate_limit_and_saturation():
    p = hovering_plant()
    a0 = p.state[13]
    # Small step: first-order lag with 10 Hz cut-off, time constant 1/(2π·10) s.
    p.command([a0 + 0.01] * 4, W0)
    tau_s = 1 / (2 * math.pi * V.servo_cutoff_hz)
    run(p, round(tau_s / p.dt_s) * p.dt_s)
    frac = (p.state[13] - a0) / 0.01
    assert frac == pytest.approx(1 - math.exp(-round(tau_s / p.dt_s) * p.dt_s / tau_s), abs=1e-9)
    # Full-range step: the lag would move 2π·10·0.6 ≈ 38 rad/s; the rate limit d_α holds it.
    p = hovering_plant()
    p.state[pl.PITCH] = -V.pitch_limit_rad
    p.command([1.0] * 4, W0)
    p.step()
    assert p.state[13] + V.pitch_limit_rad == pytest.approx(V.pitch_rate_limit_rad_s * p.dt_s)
    run(p, 1.0)
    assert p.state[13] == pytest.approx(V.pitch_limit_rad)


def test_motor_slew_and_speed_limit():
    p = pl.Plant(V, FREE_AIR, pl.initial_state(V, pos_m=(0, 0, 100)))
    p.command([0, 0, 0, 0], 5000.0)
    p.step()
    assert p.state[pl.OMEGA0] == pytest.approx(V.omega_rate_limit_rad_s2 * p.dt_s)
    run(p, 1.0)
    assert p.state[pl.OMEGA0] == pytest.approx(V.omega_max_rad_s)


def test_stuck_servo_ignores_commands_and_can_be_cleared():
    p = hovering_plant()
    p.set_fault(FaultSpec(prop=2, angle_rad=0.05))
    p.command([0.2, 0.2, 0.2, 0.2], W0)
    run(p, 0.5)
    assert p.state[14] == 0.05
    assert p.state[13] == pytest.approx(0.2)
    # frozen where it is
    p.set_fault(None)
    run(p, 0.5)
    assert p.state[14] == pytest.approx(0.2)
    p.set_fault(FaultSpec(prop=3))
    assert p.fault.angle_rad == pytest.approx(0.2)
    p.command([0.0] * 4, W0)
    run(p, 0.5)
    assert p.state[15] == pytest.approx(0.2)
    with pytest.raises(ValueError, match="within"):
        p.set_fault(FaultSpec(prop=1, angle_rad=0.5))
    with pytest.raises(ValueError, match="1, 2, 3 or 4"):
        FaultSpec(prop=5)


def test_open_loop_spin_settles_to_the_stuck_fault_yaw_rate():
    # eqs (10)-(14), propeller 1 stuck at c: α3 = c, α2 = α4 = mg/(2 b1) − c.
    c = 0.18
    b1, b3, b4 = V.b1(W0), V.b3(W0), V.b4(W0)
    a = V.weight_n / (2 * b1) - c
    u4 = 2 * b3 * (a * a - c * c) + 2 * b4 * (a - c)
    r_star = math.copysign(math.sqrt(abs(u4) * V.arm_length_m / V.drag_rotational_n_m_s2), u4)
    s = pl.initial_state(V, pos_m=(0, 0, 10), pitch_rad=[c, a, c, a], omega0_rad_s=W0)
    p = pl.Plant(V, FREE_AIR, s)
    p.set_fault(FaultSpec(1, c))
    p.command([c, a, c, a], W0)
    run(p, 100.0)
    assert p.state[12] == pytest.approx(r_star, rel=1e-3)
    assert_allclose(p.state[pl.POS], [0, 0, 10], atol=1e-6)


# --- ground contact ----------------------------------------------------------------------

def test_rests_on_the_ground_without_jitter():
    p = pl.Plant(V, SimParams())
    p.command([0.0] * 4, 0.0)
    heights = []
    for _ in range(5000):
        p.step()
        heights.append(p.state[2])
    assert max(heights) == 0.0 and min(heights) == 0.0
    assert_array_equal(p.state[pl.VEL], 0.0)
    assert p.on_ground


def test_never_sinks_below_the_ground_and_lands_level():
    s = pl.initial_state(V, pos_m=(0, 0, 0.2), euler_rad=(0.2, -0.1, 0.7), vel_m_s=(1, 0, -1))
    p = pl.Plant(V, SimParams(), s)
    lowest = math.inf
    for _ in range(3000):
        p.step()
        lowest = min(lowest, p.state[2])
    assert lowest == 0.0
    assert p.on_ground and not p.crashed
    # the landing gear rocks it onto its feet (no snapping: see the next test)
    assert_allclose(pl.euler_from_quat(p.state[pl.QUAT])[:2], 0.0, atol=1e-9)
    assert pl.euler_from_quat(p.state[pl.QUAT])[2] == pytest.approx(0.7, abs=0.02)


def _tilt_rad(state) -> float:
    q = state[pl.QUAT]
    return math.acos(min(1.0, 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2)))


def test_a_tilted_touchdown_is_not_snapped_level():
    # Regression: the ground contact used to set any tilt below 1 rad to level in the first step
    # on the ground. Now the landing gear's moment rocks the vehicle onto its feet over tens of
    # milliseconds: right after contact it is still tilted, and the tilt falls smoothly.
    s = pl.initial_state(V, pos_m=(0, 0, 0.005), euler_rad=(0.3, 0, 0), vel_m_s=(0, 0, -0.5))
    p = pl.Plant(V, SimParams(), s)
    tilts = []
    while len(tilts) < 400:
        p.step()
        if p.state[2] == 0.0:
            tilts.append(_tilt_rad(p.state))
    assert not p.crashed
    assert tilts[0] > 0.29  # touching down, still tilted
    steps = np.abs(np.diff(tilts))
    assert steps.max() < 0.02  # no jump to level
    assert 0.25 > tilts[40] > 0.2 and tilts[-1] < 1e-3  # on its feet within 0.4 s


@pytest.mark.parametrize(("start", "why"), [
    ({"pos_m": (0, 0, 0.02), "vel_m_s": (20, 0, -0.5), "euler_rad": (0.9, 0, 0)},
     "20 m/s sideways, tilted 0.9 rad"),
    ({"pos_m": (0, 0, 0.02), "vel_m_s": (3, 0, -0.3)}, "3 m/s sideways, level"),
    ({"pos_m": (0, 0, 0.02), "vel_m_s": (0, 0, -0.3), "euler_rad": (0, 0.7, 0)},
     "slow, tilted 40 degrees"),
])
def test_a_touchdown_at_speed_or_tilted_beyond_30_degrees_is_a_crash(start, why):
    # Regression: only a vertical speed above 3 m/s or a tilt above 1 rad counted.
    p = pl.Plant(V, SimParams(), pl.initial_state(V, **start))
    run(p, 0.5)
    assert p.crashed, why


def test_a_vehicle_pushed_over_on_the_ground_tips_and_crashes():
    # The gear holds at most N·l: a roll moment well above it tips the vehicle over.
    p = pl.Plant(V, SimParams())
    run(p, 0.1)
    assert p.on_ground and not p.crashed
    p.disturb(torque_n_m=(3.0 * V.weight_n * V.arm_length_m, 0.0, 0.0))
    run(p, 1.0)
    assert p.crashed


@pytest.mark.parametrize("start", [
    {"pos_m": (0, 0, 2), "vel_m_s": (1, 0, -3)},  # hits at about 6.8 m/s
    {"pos_m": (0, 0, 0.1), "euler_rad": (1.2, 0, 0)},  # on its side
    {"pos_m": (0, 0, 0.1), "euler_rad": (3.1, 0, 0)},  # upside down
])
def test_hard_or_tilted_touchdown_is_a_crash_and_the_wreck_stays(start):
    s = pl.initial_state(V, **start, omega0_rad_s=W0)
    p = pl.Plant(V, SimParams(), s)
    p.command([0.0] * 4, W0)
    run(p, 1.0)
    assert p.crashed and p.on_ground
    wreck = p.state.copy()
    p.command([0.3] * 4, W0)  # full thrust cannot lift a wreck
    run(p, 1.0)
    assert_array_equal(p.state, wreck)


def test_a_normal_landing_is_no_crash():
    s = pl.initial_state(V, pos_m=(0, 0, 0.3), vel_m_s=(0.3, 0, -0.5), euler_rad=(0.1, 0.1, 0))
    p = pl.Plant(V, SimParams(), s)
    run(p, 1.0)
    assert p.on_ground and not p.crashed


def test_slides_no_further_than_friction_allows():
    v0 = 1.5  # below crash_horizontal_speed_m_s
    v = VehicleParams(drag_linear_n_s2_m2=0.0)  # friction alone
    p = pl.Plant(v, SimParams(), pl.initial_state(v, vel_m_s=(v0, 0, 0)))
    run(p, 3.0)
    distance = v0**2 / (2 * v.ground_friction * v.gravity_m_s2)  # Coulomb, no thrust
    assert p.state[0] == pytest.approx(distance, abs=v0 * p.dt_s)
    assert p.state[3] == 0.0


def test_takes_off_when_thrust_exceeds_weight():
    p = pl.Plant(V, SimParams())
    p.state[pl.OMEGA0] = W0
    a = V.hover_pitch_rad(W0)
    p.command([a * 0.98] * 4, W0)
    run(p, 1.0)
    assert p.on_ground and p.state[2] == 0.0
    p.command([a * 1.05] * 4, W0)
    run(p, 1.0)
    assert not p.on_ground and p.state[2] > 0.05


# --- batch ---------------------------------------------------------------------------------

def test_batch_of_one_agrees_exactly_with_the_scalar_step():
    rng = np.random.default_rng(7)
    s = pl.initial_state(V, pos_m=(0, 0, 3), euler_rad=(0.3, -0.5, 1.0),
                         rates_rad_s=(0.5, -0.2, 0.1), omega0_rad_s=800.0)
    scalar = pl.Plant(V, SimParams(), s)
    batch = pl.BatchPlant(s[None, :], V, SimParams())
    fault = FaultSpec(1, 0.05)
    for k in range(2000):
        cmd = rng.uniform(-0.3, 0.3, 4)
        wind = rng.normal(0, 2, 3)
        scalar.command(cmd, 900.0)
        scalar.disturb(wind_m_s=wind)
        batch.inputs[0, pl.U_PITCH_CMD] = cmd
        batch.inputs[0, pl.U_OMEGA0_CMD] = 900.0
        batch.inputs[0, pl.U_WIND] = wind
        if k == 500:
            scalar.set_fault(fault)
            batch.set_fault(fault)
        scalar.step()
        batch.step()
        assert_array_equal(batch.states[0], scalar.state)


def test_batch_rows_are_independent_vehicles():
    s = np.stack([pl.initial_state(V, pos_m=(0, 0, 10), euler_rad=(r, 0, 0)) for r in (0, 0.5)])
    b = pl.BatchPlant(s, V, FREE_AIR)
    b.inputs[:, pl.U_OMEGA0_CMD] = 700.0
    for _ in range(100):
        b.step()
    single = pl.Plant(V, FREE_AIR, s[1])
    single.command([0, 0, 0, 0], 700.0)
    run(single, 0.1)
    assert_array_equal(b.states[1], single.state)


@pytest.mark.parametrize("threads", ["1", "2"])
def test_parallel_batch_kernel_agrees_exactly_with_the_scalar_step(monkeypatch, threads):
    """Issue 14: from PARALLEL_MIN_VEHICLES on, BatchPlant steps with the prange kernel (on
    $CVPP_SITL_THREADS threads); every vehicle is still the scalar step bit for bit, airborne,
    on the ground, hitting it and crashed."""
    monkeypatch.setenv("CVPP_SITL_THREADS", threads)
    rng = np.random.default_rng(3)
    n = pl.PARALLEL_MIN_VEHICLES + 5
    s = np.stack([pl.initial_state(V, pos_m=(0, 0, rng.uniform(0, 3)),
                                   euler_rad=rng.uniform(-0.8, 0.8, 3),
                                   vel_m_s=(0, 0, rng.uniform(-6, 1)),
                                   rates_rad_s=rng.uniform(-1, 1, 3), omega0_rad_s=800.0)
                  for _ in range(n)])
    batch = pl.BatchPlant(s, V, SimParams())
    assert batch.threads == min(int(threads), numba.config.NUMBA_NUM_THREADS)
    singles = [pl.Plant(V, SimParams(), row) for row in s]
    for _ in range(300):
        cmd = rng.uniform(-0.3, 0.3, (n, 4))
        batch.inputs[:, pl.U_PITCH_CMD] = cmd
        batch.inputs[:, pl.U_OMEGA0_CMD] = 900.0
        batch.step()
        for i, p in enumerate(singles):
            p.command(cmd[i], 900.0)
            p.step()
    assert_array_equal(batch.states, np.stack([p.state for p in singles]))
    assert batch.states[:, pl.CRASHED].any() and batch.states[:, pl.ON_GROUND].any()


# --- disturbances --------------------------------------------------------------------------

def test_wind_pushes_through_quadratic_drag():
    p = pl.Plant(V, FREE_AIR, pl.initial_state(V, pos_m=(0, 0, 100)))
    p.disturb(wind_m_s=(5.0, 0.0, 0.0))
    p.step()
    assert p.state[3] / p.dt_s == pytest.approx(V.drag_linear_n_s2_m2 * 25 / V.mass_kg, rel=1e-4)


def test_gusts_have_the_configured_statistics():
    wind = WindModel(WindParams(mean_east_m_s=3.0, gust_std_m_s=1.5, gust_time_constant_s=0.5),
                     dt_s=0.01)
    rng = np.random.default_rng(3)
    samples = np.array([wind.step(rng) for _ in range(100_000)])
    assert_allclose(samples.mean(axis=0), [3.0, 0.0, 0.0], atol=0.1)
    assert_allclose(samples.std(axis=0), 1.5, rtol=0.05)


def test_kicks_are_active_only_in_their_window():
    k = Kick(start_us=1000, duration_us=500, force_n=(1, 2, 3), torque_n_m=(0, 0, 0.5))
    assert_array_equal(kicks_at([k], 999)[0], 0)
    assert_array_equal(kicks_at([k], 1000)[0], [1, 2, 3])
    assert_array_equal(kicks_at([k, k], 1499)[1], [0, 0, 1.0])
    assert_array_equal(kicks_at([k], 1500)[0], 0)


def test_dryden_turbulence_has_the_mil_f_8785c_intensities():
    # Light turbulence (W20 = 15 kt) at 100 ft, hovering in a 5 m/s mean wind: σ_w = 0.1 W20,
    # σ_u = σ_v = σ_w / (0.177 + 0.000823 h)^0.4 (MIL-F-8785C, low altitude).
    from cvpp_sitl.model.disturbance import WindField
    from cvpp_sitl.model.params import TURBULENCE_W20_M_S

    w20 = TURBULENCE_W20_M_S["light"]
    field = WindField(WindParams(mean_east_m_s=5.0, turbulence_w20_m_s=w20), dt_s=0.01, n=200)
    rng = np.random.default_rng(2)
    pos = np.tile([0.0, 0.0, 100 * 0.3048], (200, 1))
    vel = np.zeros((200, 3))
    out = []
    for k in range(6000):
        w = field.step(rng, pos, vel, k * 10_000)
        if k >= 3000 and k % 20 == 0:
            out.append(w.copy())
    w = np.concatenate(out)
    sigma_w = 0.1 * w20
    sigma_u = sigma_w / (0.177 + 0.000823 * 100) ** 0.4
    assert_allclose(w.mean(axis=0), [5.0, 0.0, 0.0], atol=0.15)
    assert_allclose(w.std(axis=0), [sigma_u, sigma_u, sigma_w], rtol=0.08)


def test_a_discrete_gust_is_a_one_minus_cosine_along_the_mean_wind():
    from cvpp_sitl.model.disturbance import discrete_gust_m_s

    p = WindParams(mean_north_m_s=3.0, discrete_gust_m_s=4.0, discrete_gust_s=2.0,
                   discrete_gust_start_s=5.0, discrete_gust_period_s=10.0)
    assert discrete_gust_m_s(p, 4_999_000) == 0.0
    assert discrete_gust_m_s(p, 6_000_000) == pytest.approx(4.0)  # peak halfway
    assert discrete_gust_m_s(p, 7_500_000) == 0.0
    assert discrete_gust_m_s(p, 16_000_000) == pytest.approx(4.0)  # and again 10 s later
    wind = WindModel(p, dt_s=0.001)
    assert_allclose(wind.step(np.random.default_rng(0), now_us=6_000_000), [0, 7.0, 0])
