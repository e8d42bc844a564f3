"""Offline H∞ design: γ finite, stable loops on the design model and the plant linearisation."""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from cvpp_sitl.control import synthesis as sy
from cvpp_sitl.control.controller import FAULT_STATES, HEALTHY_STATES, allocation_matrix
from cvpp_sitl.model import analysis
from cvpp_sitl.model.params import VehicleParams

V = VehicleParams()


@pytest.fixture(scope="module")
def design():
    return sy.design(V)


def test_gamma_is_finite_and_achieved(design):
    for res in (design.healthy, design.fault):
        assert 0.0 < res.gamma_min < res.gamma < math.inf
        assert res.gamma == pytest.approx(design.weights.gamma_margin * res.gamma_min)
        # ‖T_zw‖∞ of the closed loop (slycot AB13DD) stays below the γ the gain was made for,
        # and cannot beat the optimum.
        assert res.gamma_min * (1 - 1e-3) <= res.hinf_norm <= res.gamma * (1 + 1e-6)
        assert np.all(np.isfinite(res.K))
        assert np.max(res.poles.real) < 0.0


def test_gamma_below_optimum_is_infeasible(design):
    assert sy._riccati(design.fault_model, 0.98 * design.fault.gamma_min) is None
    assert sy._riccati(design.fault_model, 1.02 * design.fault.gamma_min) is not None


def test_shapes_and_state_conventions(design):
    g = design.gains
    assert g.k_healthy.shape == (4, len(HEALTHY_STATES))
    assert g.k_fault.shape == (3, len(FAULT_STATES))
    # The yaw channel does not set γ, so the shared 13-state block of both laws is the same
    # design: switching laws at a fault changes only yaw and allocation.
    assert design.healthy.gamma_min == pytest.approx(design.fault.gamma_min, rel=1e-3)
    assert_allclose(g.k_healthy[:3, :13], g.k_fault, rtol=1e-3, atol=1e-6)
    # Yaw is decoupled at hover: the yaw moment uses only ψ and r.
    assert_allclose(g.k_healthy[3, :13], 0.0, atol=1e-6)
    assert g.k_healthy[3, 13] > 0 and g.k_healthy[3, 14] > 0
    # Restoring signs: a positive altitude error lowers the thrust; a positive roll raises
    # the moment against it.
    assert g.k_fault[0, FAULT_STATES.index("e_z")] > 0
    assert g.k_fault[1, FAULT_STATES.index("phi")] > 0
    assert g.k_fault[2, FAULT_STATES.index("theta")] > 0


def test_hinfsyn_with_measurement_noise_channel_agrees(design):
    # paper-notes item 5: the output-feedback synthesis is well posed once D21 != 0; as the noise
    # weight shrinks its γ approaches the state-feedback optimum from above.
    gam, poles = sy.hinfsyn_cross_check(design.fault_model, noise=1e-3)
    assert design.fault.gamma_min * (1 - 1e-3) <= gam <= 1.05 * design.fault.gamma_min
    assert np.max(poles.real) < 0.0


@pytest.mark.parametrize("prop", [1, 2, 3, 4])
@pytest.mark.parametrize("omega0", [700.0, 850.0, 1047.19])
def test_force_units_make_the_plant_independent_of_omega0_and_prop(prop, omega0):
    # Issue 3's hint: B scales with b1 = k1 ω0² while A does not, so in force units (pitch =
    # allocation · v) the linearised input matrix is the same for every ω0 and stuck propeller.
    c = 0.1
    lin = sy.linearise_plant(V, prop, c, omega0)
    force_B = lin.B @ allocation_matrix(prop, V.b1(omega0))[list(lin.free)]
    P = analysis.state_index
    expected = np.zeros((12, 3))
    expected[P["w"], 0] = 1.0 / V.mass_kg
    expected[P["p"], 1] = V.arm_length_m / V.inertia_x_kg_m2
    expected[P["q"], 2] = V.arm_length_m / V.inertia_y_kg_m2
    rows = [P[n] for n in ("x", "y", "z", "phi", "theta", "p", "q", "u", "v", "w")]
    assert_allclose(force_B[rows], expected[rows], atol=1e-5)


def test_linearisation_matches_the_design_model_at_zero_spin():
    # At ω0* of eq. (20) r* = 0: the plant's exact linearisation is the design model (heading
    # frame E block g θ, −g φ), and the yaw modes are exactly uncontrollable: rank 10 (§4.2).
    c = 0.18
    w = analysis.omega0_zero_spin_rad_s(V, c)
    lin = sy.linearise_plant(V, 1, c, w)
    assert lin.r_star_rad_s == pytest.approx(0.0, abs=1e-9)
    P = analysis.state_index
    assert lin.A[P["u"], P["theta"]] == pytest.approx(V.gravity_m_s2, rel=1e-6)
    assert lin.A[P["v"], P["phi"]] == pytest.approx(-V.gravity_m_s2, rel=1e-6)
    assert sy.controllable_rank(V, 1, c, w) == 10


CASES = [
    (1, 0.18, 707.7),  # experiment 1
    (1, 0.05, 996.9),  # experiment 2
    (2, 0.18, 707.7),
    (3, 0.25, 707.7),
    (4, 0.1, 900.0),
]


@pytest.mark.parametrize("servo_lag", [False, True])
@pytest.mark.parametrize("prop,c,omega0", CASES)
def test_fault_loop_on_the_plant_linearisation_is_stable(design, prop, c, omega0, servo_lag):
    # The true linearisation along the spinning trajectory (gyroscopic, kinematic and Coriolis
    # r* terms, rotational drag) closed with the force-unit gain, the allocation at this ω0 and
    # the 10 Hz servo lag: every mode is stable except ψ, which is exactly 0 (uncontrollable, and
    # fed back by nothing); the yaw-rate mode is the drag decay −2 k_γ |r*| / Iz.
    A, names = sy.closed_loop(V, design.gains, prop, c, omega0, servo_lag=servo_lag)
    ev, psi_mode = sy.split_poles(A, names)
    assert psi_mode == 0.0
    r_star = analysis.equilibrium(V, prop, c, omega0).r_star_rad_s
    r_mode = -2.0 * V.drag_rotational_n_m_s2 * abs(r_star) / V.inertia_z_kg_m2
    k = int(np.argmin(np.abs(ev - r_mode)))
    assert ev[k] == pytest.approx(r_mode, abs=1e-3)
    others = np.delete(ev, k)
    assert np.max(others.real) < -0.25
    # Well damped: every fast oscillatory mode has damping ratio >= 0.5 (slow modes written in
    # the heading frame pick up ±j r* from the frame's rotation, which is not a lack of damping).
    osc = others[(np.abs(others.imag) > 1e-6) & (np.abs(others) > 3.0)]
    assert np.min(-osc.real / np.abs(osc)) > 0.5


@pytest.mark.parametrize("servo_lag", [False, True])
def test_healthy_loop_on_the_plant_linearisation_is_stable(design, servo_lag):
    A, _ = sy.closed_loop(V, design.gains, None, 0.0, 707.7, servo_lag=servo_lag)
    ev = np.linalg.eigvals(A)
    assert np.max(ev.real) < -0.25  # yaw is controlled too


def test_gains_depend_only_on_the_vehicle(design):
    heavy = VehicleParams(mass_kg=1.5)
    other = sy.design(heavy).gains
    assert not np.allclose(other.k_fault, design.gains.k_fault)
    assert sy.default_gains(V) is sy.default_gains(V)  # memoised per vehicle
    assert_allclose(sy.default_gains(V).k_fault, design.gains.k_fault)


def test_bad_weights_are_rejected():
    with pytest.raises(ValueError, match="gamma_margin"):
        sy.DesignWeights(gamma_margin=1.0)
    with pytest.raises(ValueError, match="pos_xy_m"):
        sy.DesignWeights(pos_xy_m=-1.0)


def test_paper_form_gain_is_independent_of_psi(design):
    # ū_F = −K̃ T⁻¹(ψ*) x̄ (eq. (27)'s state feedback): the same K̃ at every ψ* (paper-notes item 5).
    k0 = sy.paper_form_gain(V, design.gains, 1, 0.18, 707.7, 0.0)
    assert k0.shape == (3, 10) and np.all(np.isfinite(k0))
    for psi in (0.7, 2.0, -2.9):
        assert_allclose(sy.paper_form_gain(V, design.gains, 1, 0.18, 707.7, psi), k0,
                        rtol=1e-9, atol=1e-9)
    # ... and it reproduces the onboard law on any state: −K̃ x̃_c = Δα_free of the law.
    rng = np.random.default_rng(0)
    eq = analysis.equilibrium(V, 1, 0.18, 707.7)
    psi = 0.9
    xbar = rng.normal(size=12)
    xt = np.linalg.solve(analysis.kalman_T(V, eq, psi), xbar)
    alloc = allocation_matrix(1, eq.b1)[[1, 2, 3]]
    law = alloc @ design.gains.k_fault[:, 3:] @ sy.heading_coordinates(psi) @ xbar
    assert_allclose(sy.paper_form_gain(V, design.gains, 1, 0.18, 707.7, psi) @ xt[:10], law,
                    rtol=1e-9, atol=1e-12)


def test_design_cli_prints_weights_gamma_and_poles(capsys):
    import json

    from test_flight import cli

    assert cli(["design", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["weights"]["gamma_margin"] == 1.2
    for law in ("healthy", "fault"):
        assert 0 < out[law]["gamma_min"] < out[law]["gamma"]
        assert all(re < 0 for re, _ in out[law]["poles"])
    check = out["check"]
    assert check["psi_mode"] == 0.0
    assert max(re for re, _ in check["fault_loop_poles_with_servo_lag"]) < 0
    assert len(check["paper_form_gain_rad"]) == 3
    assert cli(["design"]) == 0
    text = capsys.readouterr().out
    assert "gamma_min" in text and "poles" in text


def test_the_servo_lag_margin_of_the_design():
    # The loop with these gains goes unstable below a servo cut-off of 1.72 Hz (experiment 1,
    # fault law; 1.69 Hz healthy), and its worst damping falls as the servo slows: 0.69 at the
    # paper's 10 Hz, 0.37 at 5 Hz, 0.18 at 3 Hz, 0.04 at 2 Hz (docs/controller.md §1).
    from cvpp_sitl.control import synthesis as sy
    from cvpp_sitl.control.synthesis import default_gains

    gains = default_gains(V)
    limit = sy.min_stable_servo_hz(V, gains, 1, 0.18, 707.7)
    assert limit == pytest.approx(1.725, abs=0.01)
    assert sy.servo_loop_margin(V, gains, 1, 0.18, 707.7, 0.99 * limit)[0] > 0.0
    assert sy.servo_loop_margin(V, gains, 1, 0.18, 707.7, 1.01 * limit)[0] < 0.0
    damping = [sy.servo_loop_margin(V, gains, 1, 0.18, 707.7, f)[1] for f in (2, 3, 5, 10)]
    assert damping == sorted(damping) and damping[0] < 0.1 < 0.6 < damping[-1]


# --- issue 14: the gains cached on disk --------------------------------------------------------
def test_cached_gains_are_the_fresh_design_and_follow_the_parameters(tmp_path, monkeypatch):
    from dataclasses import replace

    from cvpp_sitl.control import gain_cache

    monkeypatch.setenv("CVPP_SITL_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(sy, "_DEFAULT_CACHE", {})
    vehicle = VehicleParams()
    designs = []

    def counted(v):
        designs.append(v)
        return sy.design(v).gains

    def gains(v):
        sy._DEFAULT_CACHE.clear()  # the process memo: every call below goes to the disk cache
        return gain_cache.load_or_design(v, sy.DesignWeights(), lambda: counted(v))

    first = gains(vehicle)  # designed and stored
    again = gains(vehicle)  # loaded
    fresh = sy.design(vehicle).gains
    assert len(designs) == 1 and len(list(tmp_path.glob("gains-*.npz"))) == 1
    for g in (first, again):
        assert np.array_equal(g.k_healthy, fresh.k_healthy)  # bit for bit
        assert np.array_equal(g.k_fault, fresh.k_fault)
        assert (g.gamma_healthy, g.gamma_fault) == (fresh.gamma_healthy, fresh.gamma_fault)
    heavier = replace(vehicle, mass_kg=vehicle.mass_kg * 1.1)  # a parameter the design reads
    assert gain_cache.gains_key(heavier, sy.DesignWeights()) != gain_cache.gains_key(
        vehicle, sy.DesignWeights())
    other = gains(heavier)
    assert len(designs) == 2 and not np.array_equal(other.k_healthy, fresh.k_healthy)
    assert np.array_equal(other.k_healthy, sy.design(heavier).gains.k_healthy)
    # a truncated file is designed again, not trusted
    for path in tmp_path.glob("gains-*.npz"):
        path.write_bytes(path.read_bytes()[:50])
    assert np.array_equal(gains(vehicle).k_healthy, fresh.k_healthy) and len(designs) == 3
    # default_gains goes through the same cache
    sy._DEFAULT_CACHE.clear()
    assert np.array_equal(sy.default_gains(vehicle).k_healthy, fresh.k_healthy)
