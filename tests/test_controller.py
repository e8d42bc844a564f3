"""Onboard law and estimator: allocation, trim, limits, anti-windup, shaping, ω0 choice, batch."""

import math
import subprocess
import sys

import numpy as np
import pytest
from numpy.testing import assert_allclose

from cvpp_sitl.control.controller import (
    O_PHASE,
    O_PITCH,
    O_SAT,
    O_W0,
    PHASE_FLYING,
    S_INT,
    S_VS,
    BatchController,
    Controller,
    ControllerConfig,
    ControllerGains,
    allocation_matrix,
    auto_omega0_rad_s,
)
from cvpp_sitl.control.estimator import E_RATES, NE, Estimator, steady_state_gain
from cvpp_sitl.control.synthesis import default_gains
from cvpp_sitl.model import analysis
from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.params import FaultSpec, NoiseParams, VehicleParams
from cvpp_sitl.model.sensors import M_RATES, StateSensors

V = VehicleParams()
G = default_gains(V)
W0 = 707.7


def estimate(pos=(0, 0, 5), vel=(0, 0, 0), euler=(0, 0, 0), rates=(0, 0, 0), omega0=W0,
             on_ground=False) -> np.ndarray:
    e = np.zeros(NE)
    e[0:3] = pos
    e[3:6] = vel
    e[6:10] = pl.quat_from_euler(*euler)
    e[10:13] = rates
    e[13] = omega0
    e[14] = 1.0 if on_ground else 0.0
    return e


def thrust_and_moments(alpha, omega0=W0):
    """u1 and the moments (Δτx/l, Δτy/l) and u4 of eq. (3) for four pitch angles."""
    b1, b3, b4 = V.b1(omega0), V.b3(omega0), V.b4(omega0)
    f = b1 * np.asarray(alpha)
    tau = b3 * np.asarray(alpha) ** 2 + b4 * np.asarray(alpha)
    return np.array([f.sum(), f[3] - f[1], f[2] - f[0], -tau[0] + tau[1] - tau[2] + tau[3]])


@pytest.mark.parametrize("prop", [None, 1, 2, 3, 4])
def test_allocation_inverts_the_force_map(prop):
    b1 = V.b1(W0)
    n = 2 * V.b3(W0) * V.hover_pitch_rad(W0) + V.b4(W0)
    M = allocation_matrix(prop, b1, n)
    # Forward linear map of pitch deviations at the hover point: rows u1, τx/l, τy/l (, u4).
    F = np.vstack([b1 * np.ones(4), b1 * np.array([0, -1, 0, 1]), b1 * np.array([-1, 0, 1, 0]),
                   n * np.array([-1, 1, -1, 1])])
    k = M.shape[1]
    assert_allclose(F[:k] @ M, np.eye(k), atol=1e-12)
    if prop is not None:
        assert_allclose(M[prop - 1], 0.0)  # the stuck servo is not used


@pytest.mark.parametrize("prop", [1, 2, 3, 4])
def test_trim_is_the_papers_u_f_star(prop):
    c = 0.18
    ctl = Controller(V, G, fault=FaultSpec(prop, c), omega0=W0)
    out = ctl.update(0, estimate(), (0, 0, 5), (0, 0, 0), None, True)
    eq = analysis.equilibrium(V, prop, c, W0)
    assert_allclose(out.pitch_cmd_rad, eq.alpha_star_rad, atol=1e-12)
    assert out.law == "fault" and out.phase == "flying" and not out.saturated
    u = thrust_and_moments(out.pitch_cmd_rad)
    assert u[0] == pytest.approx(V.weight_n)
    assert_allclose(u[1:3], 0.0, atol=1e-12)


def test_healthy_trim_is_the_hover_pitch():
    ctl = Controller(V, G, omega0=W0)
    out = ctl.update(0, estimate(), (0, 0, 5), (0, 0, 0), None, True)
    assert_allclose(out.pitch_cmd_rad, V.hover_pitch_rad(W0), atol=1e-12)
    assert out.law == "healthy"


def test_restoring_signs_far_from_hover():
    # At 1.5 rad of roll the roll moment still acts against the roll (the tilt comes from the
    # attitude quaternion, not from a small-angle formula), and the same for pitch.
    f = FaultSpec(1, 0.05)
    for euler, col in (((1.5, 0, 0), 1), ((-1.5, 0, 0), 1), ((0, 1.5, 0), 2), ((0, -1.5, 0), 2)):
        ctl = Controller(V, G, fault=f, omega0=996.9)
        out = ctl.update(0, estimate(pos=(0, 0, 0), euler=euler, omega0=996.9), (0, 0, 0),
                         (0, 0, 0), None, True)
        sign = np.sign(euler[0] if col == 1 else euler[1])
        assert out.u_cmd[col] * sign < 0
        assert np.all(np.abs(out.pitch_cmd_rad) <= V.pitch_limit_rad + 1e-12)


def test_large_errors_saturate_without_windup():
    ctl = Controller(V, G, fault=FaultSpec(1, 0.18), omega0=W0)
    st = ctl.batch.state
    for k in range(50):
        # Falling fast and tilted far: every limit is hit.
        out = ctl.update(k * 4000, estimate(vel=(5, -5, -8), euler=(0.9, -0.7, 0.3),
                                            rates=(3, -3, 0)), (0, 0, 5), (0, 0, 0), None, True)
        assert np.all(np.abs(out.pitch_cmd_rad) <= V.pitch_limit_rad + 1e-12)
        assert out.saturated
    assert_allclose(st[0, S_INT:S_INT + 3], 0.0)  # integrators frozen while saturated


def test_integrators_run_only_when_airborne_and_free():
    ctl = Controller(V, G, omega0=W0)
    for k in range(100):  # small steady error in the air: the integral grows
        ctl.update(k * 4000, estimate(pos=(0.1, 0, 5)), (0, 0, 5), (0, 0, 0), None, True)
    assert ctl.batch.state[0, S_INT] > 0.005
    ctl2 = Controller(V, G, omega0=W0)
    for k in range(100):  # on the ground (below the airborne altitude): frozen
        ctl2.update(k * 4000, estimate(pos=(0.1, 0, 0), on_ground=True), (0, 0, 0), (0, 0, 0),
                    None, True)
    assert_allclose(ctl2.batch.state[0, S_INT:S_INT + 3], 0.0)


def test_disarmed_spinup_flying():
    f = FaultSpec(2, 0.15)
    ctl = Controller(V, G, fault=f, omega0=W0)
    out = ctl.update(0, estimate(pos=(0, 0, 0), omega0=0, on_ground=True), (0, 0, 0), (0, 0, 0),
                     None, False)
    assert out.phase == "disarmed" and out.omega0_cmd_rad_s == 0.0
    assert_allclose(out.pitch_cmd_rad, [0, 0.15, 0, 0])  # the stuck one reads back as stuck
    out = ctl.update(4000, estimate(pos=(0, 0, 0), omega0=100, on_ground=True), (0, 0, 5),
                     (0, 0, 0), None, True)
    assert out.phase == "spinup"
    assert 0 < out.omega0_cmd_rad_s < W0  # ramping, within the motor's slew
    assert_allclose(out.pitch_cmd_rad, [0, 0.15, 0, 0])
    out = ctl.update(8000, estimate(pos=(0, 0, 0), omega0=W0, on_ground=True), (0, 0, 5),
                     (0, 0, 0), None, True)
    assert out.phase == "flying"
    assert thrust_and_moments(out.pitch_cmd_rad)[0] > V.weight_n  # taking off


def test_setpoint_shaping_bounds_a_10_m_step():
    cfg = ControllerConfig()
    ctl = Controller(V, G, cfg, omega0=W0, control_hz=250)
    speeds, accels = [], []
    prev = None
    for k in range(250 * 12):
        ctl.update(k * 4000, estimate(), (10, 0, 5), (0, 0, 0), None, True)
        v = ctl.batch.state[0, S_VS:S_VS + 3].copy()
        speeds.append(np.linalg.norm(v))
        if prev is not None:
            accels.append(np.linalg.norm(v - prev) / 0.004)
        prev = v
    assert max(speeds) <= cfg.max_speed_xy_m_s + 1e-9
    assert max(accels) <= cfg.max_accel_xy_m_s2 + 1e-6
    assert ctl.batch.state[0, 0] == pytest.approx(10.0, abs=1e-3)  # arrives, no overshoot
    assert max(speeds) > 0.9 * cfg.max_speed_xy_m_s  # and uses the speed it may


def test_batch_equals_single():
    rng = np.random.default_rng(3)
    n = 5
    est = np.stack([estimate(pos=rng.normal(0, 1, 3) + (0, 0, 5), vel=rng.normal(0, 1, 3),
                             euler=rng.normal(0, 0.3, 3), rates=rng.normal(0, 0.5, 3))
                    for _ in range(n)])
    refs = rng.normal(0, 2, (n, 3)) + (0, 0, 5)
    f = FaultSpec(1, 0.18)
    batch = BatchController(V, G, n=n, fault=f, omega0=W0)
    out = batch.update(0, est, refs, np.zeros((n, 3)), np.full(n, math.nan), np.ones(n, bool))
    for i in range(n):
        single = Controller(V, G, fault=f, omega0=W0)
        o = single.update(0, est[i], refs[i], (0, 0, 0), None, True)
        assert_allclose(out[i, O_PITCH:O_PITCH + 4], o.pitch_cmd_rad, rtol=0, atol=0)
    assert np.all(out[:, O_PHASE] == PHASE_FLYING)
    assert np.all(out[:, O_W0] > 0)
    assert set(np.unique(out[:, O_SAT])) <= {0.0, 1.0}


def test_auto_omega0_targets():
    cfg = ControllerConfig()
    # c >= c†: the zero-spin speed of eq. (20).
    w = auto_omega0_rad_s(V, FaultSpec(1, 0.18), cfg)
    assert w == pytest.approx(math.sqrt(V.weight_n / (4 * V.k1_force * 0.18)))
    assert analysis.r_star_rad_s(V, 1, 0.18, w) == pytest.approx(0.0, abs=1e-9)
    # c < c†: |r*| decreases with ω0 up to ω_max.
    assert analysis.c_dagger_rad(V) > 0.05
    assert auto_omega0_rad_s(V, FaultSpec(1, 0.05), cfg) == pytest.approx(V.omega_max_rad_s)
    # Healthy: the configured speed.
    assert auto_omega0_rad_s(V, None, cfg) == cfg.healthy_omega0_rad_s
    ctl = Controller(V, G, fault=FaultSpec(1, 0.18), omega0="auto")
    assert ctl.omega0_target_rad_s == pytest.approx(w)
    ctl.set_omega0(800.0)
    assert ctl.omega0_target_rad_s == 800.0


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="stuck angle"):
        Controller(V, G, fault=FaultSpec(1, None))
    with pytest.raises(ValueError, match="omega0"):
        Controller(V, G, omega0=2000.0)
    with pytest.raises(ValueError, match="omega0"):
        Controller(V, G, omega0="fast")
    with pytest.raises(ValueError, match="gains"):
        ControllerGains(np.zeros((3, 3)), np.zeros((3, 13)))
    with pytest.raises(ValueError, match="max_speed_xy_m_s"):
        ControllerConfig(max_speed_xy_m_s=0.0)


def test_controller_does_not_import_python_control():
    code = ("import sys, cvpp_sitl.control.controller, cvpp_sitl.control.estimator, "
            "cvpp_sitl.apps.flight; "
            "bad = [m for m in ('control', 'scipy', 'slycot') if m in sys.modules]; "
            "print(bad); sys.exit(1 if 'control' in bad or 'slycot' in bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


# --- estimator -----------------------------------------------------------------------------


def test_kalman_gain_limits():
    assert_allclose(steady_state_gain(0.004, 0.5, 0.0, 0.0), np.eye(2))
    K = steady_state_gain(0.004, 0.2, 0.1, 0.1)
    assert np.all(np.linalg.eigvals(K).real > 0) and np.all(np.diag(K) < 0.2)


def _hover_plant(c=0.18):
    eq = analysis.equilibrium(V, 1, c, W0)
    s = pl.initial_state(V, pos_m=(0, 0, 5), pitch_rad=eq.alpha_star_rad, omega0_rad_s=W0)
    from cvpp_sitl.model.params import SimParams

    p = pl.Plant(V, SimParams(control_hz=250, ground_enabled=False), s)
    p.set_fault(FaultSpec(1, c))
    p.command(eq.alpha_star_rad, W0)
    return p


def test_estimate_is_truth_without_noise():
    p = _hover_plant()
    est = Estimator(V, NoiseParams(), control_hz=250)
    sensors = StateSensors(NoiseParams())
    est.set_fault(FaultSpec(1, 0.18))
    est.command(p.inputs[None, pl.U_PITCH_CMD])  # what the servos were told
    for k in range(50):
        for _ in range(4):
            p.step()
        e = est.update((k + 1) * 4000, sensors.sample(p.state[None]))
        assert_allclose(e[0, 0:13], p.state[0:13], atol=1e-12)


def test_estimate_beats_the_raw_measurements_with_noise():
    p = _hover_plant()
    noise = NoiseParams(snr_db=20.0)
    est = Estimator(V, noise, control_hz=250)
    sensors = StateSensors(noise, rng=np.random.default_rng(7))
    est.set_fault(FaultSpec(1, 0.18))
    est.command(p.inputs[None, pl.U_PITCH_CMD])
    meas_err, est_err, rate_meas, rate_est = [], [], [], []
    for k in range(1000):
        for _ in range(4):
            p.step()
        meas = sensors.sample(p.state[None])
        e = est.update((k + 1) * 4000, meas)
        if k > 100:
            meas_err.append(meas[0, 0:6] - p.state[0:6])
            est_err.append(e[0, 0:6] - p.state[0:6])
            rate_meas.append(meas[0, M_RATES] - p.state[pl.RATES])
            rate_est.append(e[0, E_RATES] - p.state[pl.RATES])
    rms = lambda a: np.sqrt(np.mean(np.square(a), axis=0))  # noqa: E731
    m, s = rms(meas_err), rms(est_err)
    assert_allclose(m[:3], 0.1, rtol=0.15)  # σ = 1 m · 10^(−20/20) on position (NoiseParams)
    assert np.all(s < 0.5 * m)
    assert np.all(rms(rate_est) < rms(rate_meas))


def test_rate_limited_servo_freezes_the_integrators():
    from cvpp_sitl.control.estimator import E_SERVO_LIMITED

    e = estimate(pos=(0.1, 0, 5))
    e[E_SERVO_LIMITED] = 1.0
    ctl = Controller(V, G, omega0=W0)
    for k in range(100):
        out = ctl.update(k * 4000, e, (0, 0, 5), (0, 0, 0), None, True)
        assert out.saturated
    assert_allclose(ctl.batch.state[0, S_INT:S_INT + 3], 0.0)


def test_servo_model_reports_the_rate_limit():
    p = _hover_plant()
    est = Estimator(V, NoiseParams(), control_hz=250)
    est.set_fault(FaultSpec(1, 0.18))
    est.command(p.inputs[None, pl.U_PITCH_CMD])
    from cvpp_sitl.control.estimator import E_SERVO_LIMITED

    sensors = StateSensors(NoiseParams())
    e = est.update(4000, sensors.sample(p.state[None]))
    assert e[0, E_SERVO_LIMITED] == 0.0
    est.command(np.array([[0.18, -0.3, 0.3, -0.3]]))  # a 0.5 rad step: 63 rad/s > d_α
    e = est.update(8000, sensors.sample(p.state[None]))
    assert e[0, E_SERVO_LIMITED] == 1.0
