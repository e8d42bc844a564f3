"""Tests of cvpp_sitl.model.analysis and ``cvpp-sitl analyze``: closed forms against the plant
itself.

Every closed form is compared with an independent numerical computation on the plant's own
derivative (:func:`cvpp_sitl.model.plant.rigid_derivative`) or its simulation, for a fault on
each of the four propellers.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.optimize import root

from cvpp_sitl.model import analysis as an
from cvpp_sitl.model import plant
from cvpp_sitl.model.params import VehicleParams

V = VehicleParams()
P = plant.pack_params(V)
PROPS = (1, 2, 3, 4)
EXP1 = (0.18, 707.7)  # the paper's experiment 1 (c [rad], ω0 [rad/s])
EXP2 = (0.05, 996.9)  # experiment 2
# (c, ω0) pairs: experiment 1 and 2, the zero-spin point of c = 0.18, a negative c, the corner.
CASES = (EXP1, EXP2, (0.18, an.omega0_zero_spin_rad_s(V, 0.18)), (-0.1, 1000.0),
         (V.pitch_limit_rad, V.omega_max_rad_s))


def _accelerations(alpha4, omega0, r, psi=0.4):
    """Plant derivative at level attitude, at rest, yaw ψ, yaw rate r: (u̇, v̇, ẇ, ṗ, q̇, ṙ)."""
    x = np.zeros(13)
    x[6:10] = plant.quat_from_euler(0.0, 0.0, psi)
    x[12] = r
    d = plant.rigid_derivative(x, np.asarray(alpha4, float), omega0, np.zeros(plant.NU), P)
    return np.concatenate([d[3:6], d[10:13]])


def _root_equilibrium(prop, c, omega0):
    """Solve for the three free pitches and r with ẇ = ṗ = q̇ = ṙ = 0, from the plant alone.

    The unknown for the spin is s = r|r| (smooth at r = 0); the start is the healthy hover.
    """
    free = [i for i in PROPS if i != prop]
    hover = V.weight_n / (4 * V.k1_force * omega0**2)

    def alpha_of(z):
        a = np.empty(4)
        a[prop - 1] = c
        a[[i - 1 for i in free]] = z[:3]
        return a

    def residual(z):
        r = math.copysign(math.sqrt(abs(z[3])), z[3])
        acc = _accelerations(alpha_of(z), omega0, r)
        return acc[2:6]

    sol = root(residual, np.array([hover, hover, hover, 0.0]), method="hybr", tol=1e-13)
    assert np.abs(residual(sol.x)).max() < 1e-12, sol.message
    r = math.copysign(math.sqrt(abs(sol.x[3])), sol.x[3])
    return alpha_of(sol.x), r


# --- equilibrium -----------------------------------------------------------------------------

@pytest.mark.parametrize("prop", PROPS)
@pytest.mark.parametrize("case", CASES)
def test_equilibrium_matches_root_finding_on_the_plant(prop, case):
    c, omega0 = case
    eq = an.equilibrium(V, prop, c, omega0)
    alpha_num, r_num = _root_equilibrium(prop, c, omega0)
    assert_allclose(eq.alpha_star_rad, alpha_num, atol=1e-10)
    assert_allclose(eq.r_star_rad_s, r_num, atol=1e-7)
    # the whole trajectory is an equilibrium of the plant: all accelerations vanish
    assert_allclose(_accelerations(eq.alpha_star_rad, omega0, eq.r_star_rad_s), 0.0, atol=1e-12)
    assert eq.alpha_star_rad[prop - 1] == c
    assert eq.alpha_star_rad[an.opposite_prop(prop) - 1] == c
    assert_allclose(eq.n, [2 * a * eq.b3 + eq.b4 for a in eq.alpha_star_rad])


@pytest.mark.parametrize("case", CASES)
def test_u4_and_r_star_match_eqs_13_and_14(case):
    """Eq. (13) and (14) (propeller 1), u4 a torque (paper-notes item 2), sign of eq. (12)."""
    c, w = case
    k1, k3, k4, mg = V.k1_force, V.k3_torque, V.k4_torque, V.weight_n
    u4 = (k3 * mg**2 / (2 * k1**2 * w**2) + k4 * mg / (k1 * w)
          - (2 * mg * k3 / k1 + 4 * k4 * w) * c)
    eq = an.equilibrium(V, 1, c, w)
    assert_allclose(eq.u4_star_nm, u4, rtol=1e-12, atol=1e-15)
    r = math.copysign(math.sqrt(abs(u4) / V.drag_rotational_n_m_s2), u4)
    # atol: at zero spin the round-off of eq. (13) (1e-17 N m) becomes 1e-8 rad/s under the root
    assert_allclose(eq.r_star_rad_s, r, rtol=1e-12, atol=1e-7)
    # faults on 2 and 4 flip the sign, 3 is the same as 1
    assert_allclose(an.equilibrium(V, 3, c, w).r_star_rad_s, eq.r_star_rad_s, atol=1e-12)
    assert_allclose(an.equilibrium(V, 2, c, w).r_star_rad_s, -eq.r_star_rad_s, atol=1e-12)
    assert_allclose(an.equilibrium(V, 4, c, w).u4_star_nm, -u4, atol=1e-15)


def test_r_star_is_vectorised_and_agrees_with_scalar():
    w = np.linspace(*an.omega0_interval_rad_s(V, 0.18), 7)
    vec = an.r_star_rad_s(V, 2, 0.18, w)
    assert vec.shape == (7,)
    assert_allclose(vec, [an.equilibrium(V, 2, 0.18, x).r_star_rad_s for x in w], atol=1e-12)


def test_healthy_hover_carries_the_weight_without_moments():
    alpha = an.healthy_hover(V, 800.0)
    assert_allclose(_accelerations(alpha, 800.0, 0.0), 0.0, atol=1e-12)


# --- admissible intervals ------------------------------------------------------------------------

def test_c_min_and_omega0_interval_from_the_pitch_limit():
    """Below ω0_min the free pair would need more than α_sat; c_min is where ω0_min = ω_max."""
    for c in (-0.15, 0.0, 0.18, 0.3):
        lo, hi = an.omega0_interval_rad_s(V, c)
        assert hi == V.omega_max_rad_s
        a_lo = an.equilibrium(V, 1, c, lo).alpha_star_rad[1]
        assert_allclose(a_lo, V.pitch_limit_rad, rtol=1e-9)
        with pytest.raises(ValueError, match="omega0"):
            an.equilibrium(V, 1, c, lo * (1 - 1e-6))
        with pytest.raises(ValueError, match="omega0"):
            an.equilibrium(V, 1, c, hi * (1 + 1e-6))
    # c_min by bisection on feasibility at ω_max (free pitch <= α_sat)
    lo, hi = -V.pitch_limit_rad, 0.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        need = V.weight_n / (2 * V.k1_force * V.omega_max_rad_s**2) - mid
        lo, hi = (mid, hi) if need > V.pitch_limit_rad else (lo, mid)
    assert_allclose(an.c_min_rad(V), hi, atol=1e-12)
    assert_allclose(an.c_min_rad(V), -0.154776, atol=1e-6)


def test_c_dagger_and_zero_spin_from_the_plant():
    """Zero spin is reachable iff ṙ(r = 0) changes sign over the ω0 interval, iff c >= c†."""
    cd = an.c_dagger_rad(V)
    assert_allclose(cd, 0.0797119, atol=1e-6)

    def rdot_at_rest(c, w):
        return _accelerations(an.equilibrium(V, 1, c, w).alpha_star_rad, w, 0.0)[5]

    for c in (cd - 1e-3, cd + 1e-3, 0.18, 0.05, -0.1, V.pitch_limit_rad * 0.99):
        lo, hi = an.omega0_interval_rad_s(V, c)
        changes = rdot_at_rest(c, lo) * rdot_at_rest(c, hi) <= 0.0
        assert an.zero_spin_achievable(V, c) == changes, c
        assert an.zero_spin_achievable(V, c) == (c >= cd)
    w0 = an.omega0_zero_spin_rad_s(V, 0.18)
    assert abs(rdot_at_rest(0.18, w0)) < 1e-14
    assert an.equilibrium(V, 4, 0.18, w0).r_star_rad_s == pytest.approx(0.0, abs=1e-6)
    assert math.isnan(an.omega0_zero_spin_rad_s(V, 0.0))
    assert math.isnan(an.omega0_zero_spin_rad_s(V, -0.1))


@pytest.mark.parametrize("c", [-0.15, -0.1, 0.0, 0.05, 0.079, 0.18, 0.3])
def test_omega0_min_abs_spin_is_the_grid_minimiser(c):
    lo, hi = an.omega0_interval_rad_s(V, c)
    grid = np.linspace(lo, hi, 4001)
    best = np.min(np.abs(an.r_star_rad_s(V, 1, c, grid)))
    w = an.omega0_min_abs_spin_rad_s(V, c)
    assert lo <= w <= hi
    assert abs(an.r_star_rad_s(V, 1, c, w)) <= best + 1e-9


@pytest.mark.parametrize("args, match", [
    ((0, 0.1, 800.0), "propeller"), ((5, 0.1, 800.0), "propeller"),
    ((True, 0.1, 800.0), "propeller"), ((1.5, 0.1, 800.0), "propeller"),
    ((1, math.nan, 800.0), r"stuck angle .*\[-0.154776, 0.3142\]"),
    ((1, 0.32, 800.0), "stuck angle"), ((1, -0.2, 1000.0), "c_min"),
    ((1, 0.1, math.nan), r"omega0 .*\[649.676, 1047.19\]"), ((1, 0.1, math.inf), "omega0"),
    ((1, 0.1, 500.0), "omega0"),
])
def test_equilibrium_rejects_bad_input_naming_the_range(args, match):
    with pytest.raises(ValueError, match=match):
        an.equilibrium(V, *args)


# --- linearisation ------------------------------------------------------------------------------

def test_euler_rates_agree_with_the_plant_quaternion_derivative():
    eq = an.equilibrium(V, 1, *EXP1)
    x12 = np.array([1.0, 2.0, 3.0, 0.3, -0.2, 1.1, 0.4, -0.5, 0.7, 0.1, 0.2, -0.3])
    f = an.euler_vector_field(V, eq, x12, eq.alpha_free_rad)
    x13 = np.concatenate([x12[0:3], x12[9:12], plant.quat_from_euler(*x12[3:6]), x12[6:9]])
    d = plant.rigid_derivative(x13, np.array(eq.alpha_star_rad), eq.omega0_rad_s,
                               np.zeros(plant.NU), P)
    h = 1e-6
    q = x13[6:10]
    rates = (plant.euler_from_quat(q + h * d[6:10]) - plant.euler_from_quat(q - h * d[6:10])) / (
        2 * h)
    assert_allclose(f[3:6], rates, atol=1e-8)
    assert_allclose(f[[0, 1, 2, 9, 10, 11, 6, 7, 8]], np.concatenate([d[0:6], d[10:13]]))


@pytest.mark.parametrize("prop", PROPS)
@pytest.mark.parametrize("case", [EXP1, EXP2, (V.pitch_limit_rad, V.omega_max_rad_s)])
def test_numeric_jacobians_match_closed_forms_plus_rstar_terms(prop, case):
    eq = an.equilibrium(V, prop, *case)
    extra = an.rstar_terms(V, eq)
    for psi in (0.0, 0.9, -2.3, 3.0):
        a_num, b_num = an.jacobians_numeric(V, eq, psi)
        a, b = an.jacobians_paper(V, eq, psi)
        # the only O(step) error: central differences of the |x|x drag terms at x = 0
        assert_allclose(a_num, a + extra, atol=1e-5)
        assert_allclose(b_num, b, rtol=1e-8, atol=1e-8)
        # the paper's structure holds within what the r*-terms explain, and they are real
        diff = np.abs(a_num - a).max()
        assert diff <= np.abs(extra).max() + 1e-5
        assert diff >= 0.9 * abs(eq.r_star_rad_s)


def test_paper_printed_q_c1_swaps_the_p_and_q_rows():
    eq = an.equilibrium(V, 1, *EXP1)
    _, b_num = an.jacobians_numeric(V, eq, 0.3)
    printed = an.paper_printed_q_c1(V, eq)
    assert_allclose(b_num[6:9], printed[[1, 0, 2]],  # Ix = Iy in Table 1
                    atol=1e-8)  # ṗ from α4 − α2, q̇ from α3; the ṙ row as printed
    assert np.abs(b_num[6:9] - printed).max() > 100.0


# --- controllability ----------------------------------------------------------------------------

@pytest.mark.parametrize("prop", PROPS)
def test_closed_form_rank_is_10_with_psi_and_r_uncontrollable(prop):
    for c, w in (EXP1, EXP2, (-0.1, 1000.0)):
        eq = an.equilibrium(V, prop, c, w)
        for psi in np.linspace(-math.pi, math.pi, 7):
            a, b = an.jacobians_paper(V, eq, psi)
            assert an.controllable_dimension(a, b) == 10
            assert an.dominant_states(an.uncontrollable_functionals(a, b)) == ["psi", "r"]
            # independent check: SVD rank of the scaled Krylov matrix, with a clear gap
            a_s = a * an.STATE_SCALE[None, :] / an.STATE_SCALE[:, None]
            b_s = b * an.INPUT_SCALE_RAD / an.STATE_SCALE[:, None]
            s = np.linalg.svd(an.controllability_matrix(a_s, b_s), compute_uv=False)
            assert s[9] / s[0] > 1e-3 and s[10] / s[0] < 1e-12


@pytest.mark.parametrize("prop", PROPS)
def test_plant_jacobian_rank(prop):
    """Rank 10 at zero spin; 11 when r* != 0 (the r-mode is weakly controllable)."""
    eq0 = an.equilibrium(V, prop, 0.18, an.omega0_zero_spin_rad_s(V, 0.18))
    eq = an.equilibrium(V, prop, *EXP1)
    for psi in (0.0, 1.2, -2.0):
        a0, b0 = an.jacobians_numeric(V, eq0, psi)
        assert an.controllable_dimension(a0, b0) == 10
        assert an.dominant_states(an.uncontrollable_functionals(a0, b0)) == ["psi", "r"]
        a, b = an.jacobians_numeric(V, eq, psi)
        assert an.controllable_dimension(a, b) == 11
        # the drag term alone already lifts the rank: ṙ = −2 k_γ |r*| r / Iz
        a_drag, b_p = an.jacobians_paper(V, eq, psi)
        a_drag[8, 8] = -2 * V.drag_rotational_n_m_s2 * abs(eq.r_star_rad_s) / V.inertia_z_kg_m2
        assert an.controllable_dimension(a_drag, b_p) == 11
    rep = an.linear_report(V, eq)
    assert rep["controllability_rank"] == 10
    assert rep["controllability_rank_plant_jacobian"] == 11
    assert 1e-5 < rep["yaw_rate_mode_pbh_margin"] < 1e-2
    # the conserved combination is ψ + (r + k_w w + k_p p + k_q q)/λ_r, up to small terms
    kw, kp, kq = an.uncontrollable_coefficients(V, eq)
    lam = rep["yaw_rate_mode_eigenvalue_1_s"]
    f = rep["plant_uncontrollable_functional"]
    assert f["psi"] == 1.0
    assert_allclose(f["r"], -1.0 / lam, rtol=1e-3)
    assert_allclose(f["w"], -kw / lam, rtol=1e-3)


# --- Kalman decomposition -----------------------------------------------------------------------

@pytest.mark.parametrize("prop", PROPS)
def test_kalman_T_block_form(prop):
    a_c0, b_c0, a_cbar0 = an.block_form(prop)
    for c, w in (EXP1, EXP2):
        eq = an.equilibrium(V, prop, c, w)
        kw, kp, kq = an.uncontrollable_coefficients(V, eq)
        for psi in (0.0, 0.5, 2.0, -1.4):
            t = an.kalman_T(V, eq, psi)
            assert np.linalg.cond(t) < 1e5
            a_t, b_t = an.decompose(V, eq, psi)
            assert_allclose(a_t[10:, :10], 0.0, atol=1e-12)  # lower-left 2x10
            assert_allclose(b_t[10:], 0.0, atol=1e-12)  # last two rows of T⁻¹B
            assert_allclose(a_t[:10, 10:], 0.0, atol=1e-12)  # Ã12 = 0
            assert_allclose(a_t[:10, :10], a_c0, atol=1e-10)
            assert_allclose(b_t[:10], b_c0, atol=1e-10)
            assert_allclose(a_t[10:, 10:], a_cbar0, atol=1e-12)
            t_inv = np.linalg.inv(t)
            i = an.state_index
            row11 = np.zeros(12)
            row11[[i["r"], i["w"], i["p"], i["q"]]] = [1.0, kw, kp, kq]
            row12 = np.zeros(12)
            row12[[i["psi"], i["z"], i["phi"], i["theta"]]] = [1.0, kw, kp, kq]
            assert_allclose(t_inv[10], row11, atol=1e-12)
            assert_allclose(t_inv[11], row12, atol=1e-12)
        # the controller's constant subsystem
        a_c, b_c = an.controllable_subsystem(V, eq)
        assert_allclose(a_c, a_c0, atol=1e-10)
        assert_allclose(b_c, b_c0, atol=1e-10)


def test_block_form_of_propeller_1_is_as_printed():
    a_c, b_c, _ = an.block_form(1)
    assert_allclose(a_c[6:8, 3:6], [[1, 0, -1], [0, 1, 0]])
    assert_allclose(b_c[0:3], np.eye(3))


def test_paper_printed_k_cbar_do_not_annihilate_B():
    """Eq. (26)'s k_c̄ as printed fail x̃11·B = 0 even with the paper's own Q_c1; ours pass."""
    eq = an.equilibrium(V, 1, *EXP1)
    q1p = an.paper_printed_q_c1(V, eq)
    k1, k2, k3 = an.paper_printed_k_cbar(V, eq)
    row = q1p[2] + k1 * eq.b1 / V.mass_kg - k2 * q1p[1] + k3 * q1p[0]
    assert np.abs(row).max() > 0.1 * np.abs(q1p[2]).max()
    q1, q2 = an.input_blocks(V, eq)
    kw, kp, kq = an.uncontrollable_coefficients(V, eq)
    assert_allclose(q1[2] + kw * q2[2] + kp * q1[0] + kq * q1[1], 0.0, atol=1e-14)


def test_numeric_jacobian_leaks_only_through_the_rstar_terms():
    eq = an.equilibrium(V, 1, *EXP1)
    a_num, b_num = an.jacobians_numeric(V, eq, 0.7)
    a_t, b_t = an.decompose(V, eq, 0.7, a_num, b_num)
    assert_allclose(b_t[10:], 0.0, atol=1e-8)
    assert np.abs(a_t[10:, :10]).max() > 1e-2  # the r*-terms couple into x̃11
    eq0 = an.equilibrium(V, 1, 0.18, an.omega0_zero_spin_rad_s(V, 0.18))
    a0, b0 = an.jacobians_numeric(V, eq0, 0.7)
    a0_t, _ = an.decompose(V, eq0, 0.7, a0, b0)
    assert np.abs(a0_t[10:, :10]).max() < 1e-4  # finite-difference error only


# --- the simulator ------------------------------------------------------------------------------

@pytest.mark.parametrize("prop, c, w, t_end", [(1, 0.18, 707.7, 60.0), (2, 0.3, 1000.0, 20.0),
                                               (3, 0.05, 996.9, 25.0), (4, -0.1, 1000.0, 20.0)])
def test_open_loop_spin_up_reaches_r_star(prop, c, w, t_end):
    eq = an.equilibrium(V, prop, c, w)
    t, r = an.simulate_spin_up(V, prop, c, w, t_end)
    assert r[0] == 0.0
    assert abs(r[-1] / eq.r_star_rad_s - 1.0) < 0.01
    # and along the way it follows r* tanh(k_γ |r*| t / Iz)
    k = len(t) // 4
    pred = eq.r_star_rad_s * math.tanh(V.drag_rotational_n_m_s2 * abs(eq.r_star_rad_s) * t[k]
                                       / V.inertia_z_kg_m2)
    assert_allclose(r[k], pred, rtol=0.01)


def test_spin_up_at_zero_spin_stays_still():
    w0 = an.omega0_zero_spin_rad_s(V, 0.18)
    _, r = an.simulate_spin_up(V, 1, 0.18, w0, 5.0)
    assert np.abs(r).max() < 1e-9


# --- Fig. 3 and the paper's figures -------------------------------------------------------------

def test_fig3_range_from_dense_evaluation():
    rng = an.fig3_range(V)
    best = 0.0
    for c in np.linspace(an.c_min_rad(V), V.pitch_limit_rad, 41):
        lo, hi = an.omega0_interval_rad_s(V, c)
        for w in np.linspace(lo, hi, 41):
            best = max(best, abs(an.equilibrium(V, 1, c, w).r_star_rad_s))
    assert_allclose(max(-rng["r_star_min_rad_s"], rng["r_star_max_rad_s"]), best, rtol=1e-6)
    assert_allclose(best, 1.6128, atol=1e-4)
    assert_allclose(rng["u4_star_max_nm"], 0.1301, atol=1e-4)
    assert_allclose(rng["u4_star_min_nm"], -rng["u4_star_max_nm"], rtol=1e-9)


def test_hypotheses_single_out_u4_for_fig3_and_degrees_for_c_dagger():
    hyp = an.paper_hypotheses(V)
    slips = [h for h in hyp if h["kind"] == "slip"]
    fig3 = [h["name"] for h in slips if h["fig3_bound_matches"]]
    cdag = [h["name"] for h in slips if h["c_dagger_matches"]]
    assert len(fig3) == 1 and "u4*" in fig3[0]
    assert len(cdag) == 1 and "degrees" in cdag[0]
    printed = next(h for h in hyp if h["kind"] == "as printed")
    assert not printed["c_dagger_matches"] and not printed["fig3_bound_matches"]
    # experiment 1's ω0 is the zero-spin speed of c = 10°
    assert_allclose(an.omega0_zero_spin_rad_s(V, math.radians(10.0)), 707.7, atol=0.05)


# --- CLI ----------------------------------------------------------------------------------------

def _run_cli(argv, capsys):
    from cvpp_sitl.cli import _Parser, analyze

    parser = _Parser(prog="cvpp-sitl")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    analyze.add_parser(sub)
    args = parser.parse_args(["analyze", *argv])
    rc = args.func(args)
    out, err = capsys.readouterr()
    return rc, out, err


def test_cli_json_defaults_are_experiment_1(capsys):
    rc, out, err = _run_cli(["--json"], capsys)
    assert rc == 0 and err == ""
    res = json.loads(out)
    eq = an.equilibrium(V, 1, *EXP1)
    for key in ("r_star_rad_s", "u4_star_nm", "alpha_star_rad", "c_min_rad", "c_dagger_rad",
                "omega0_min_rad_s", "omega0_max_rad_s", "omega0_zero_spin_rad_s",
                "zero_spin_achievable", "controllability_rank", "uncontrollable_states",
                "paper_c_dagger_rad", "paper_r_star_range_rad_s", "explanation"):
        assert key in res, key
    assert_allclose(res["r_star_rad_s"], eq.r_star_rad_s)
    assert_allclose(res["alpha_star_rad"], eq.alpha_star_rad)
    assert_allclose(res["omega0_zero_spin_rad_s"], an.omega0_zero_spin_rad_s(V, 0.18))
    assert res["zero_spin_achievable"] is True
    assert res["controllability_rank"] == 10
    assert res["uncontrollable_states"] == ["psi", "r"]
    assert res["controllability_rank_plant_jacobian"] == 11
    assert res["paper_c_dagger_rad"] == 0.05
    assert res["paper_r_star_range_rad_s"] == 0.13
    assert_allclose(res["c_dagger_rad"], 0.0797119, atol=1e-6)


def test_cli_other_prop_auto_omega0_table_and_plot(capsys, tmp_path):
    png = tmp_path / "fig3.png"
    rc, out, err = _run_cli(["--stuck-prop", "2", "--stuck-angle", "0.25", "--omega0", "auto",
                             "--plot", str(png)], capsys)
    assert rc == 0 and err == ""
    assert "r*" in out and "paper vs ours" in out and "0.0797" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rc, out, _ = _run_cli(["--stuck-prop", "2", "--stuck-angle", "0.25", "--omega0", "auto",
                           "--json"], capsys)
    res = json.loads(out)
    assert res["stuck_prop"] == 2
    assert abs(res["r_star_rad_s"]) < 1e-6
    assert res["omega0_zero_spin_rad_s"] == res["omega0_rad_s"]
    rc, out, _ = _run_cli(["--stuck-angle", "-0.1", "--omega0", "1000", "--json"], capsys)
    assert json.loads(out)["omega0_zero_spin_rad_s"] is None


@pytest.mark.parametrize("argv, needle", [
    (["--stuck-angle", "nan"], "[-0.154776, 0.3142] rad"),
    (["--stuck-angle", "0.5"], "[-0.154776, 0.3142] rad"),
    (["--stuck-angle", "abc"], "stuck angle must be a number"),
    (["--omega0", "300"], "[594.772, 1047.19] rad/s"),
    (["--omega0", "inf"], "[594.772, 1047.19] rad/s"),
    (["--stuck-prop", "5"], "1, 2, 3 or 4"),
    (["--stuck-prop", "0"], "1, 2, 3 or 4"),
])
def test_cli_bad_input_one_line_exit_2(argv, needle, capsys):
    rc, out, err = _run_cli(argv + ["--json"], capsys)
    assert rc == 2
    assert out == ""
    assert err.count("\n") == 1 and needle in err
    assert "Traceback" not in err


def test_cli_subprocess():
    from cvpp_sitl import cli

    if "analyze" not in cli.SUBCOMMANDS:
        pytest.skip("cvpp_sitl/cli/__init__.py does not register 'analyze' in SUBCOMMANDS yet")
    ok = subprocess.run([sys.executable, "-m", "cvpp_sitl.cli", "analyze", "--json"],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["controllability_rank"] == 10
    bad = subprocess.run([sys.executable, "-m", "cvpp_sitl.cli", "analyze", "--stuck-angle",
                          "nan"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr


def test_yaw_moment_is_a_torque_checked_with_half_metre_arms():
    """u4 is a torque: Iz ṙ = u4 + ... − k_γ r|r| (paper-notes item 2), so l does not enter r*.

    Independent value, by hand from Table 1 for experiment 1 (c = 0.18 rad, ω0 = 707.7 rad/s):
    b1 = k1 ω0² = 14.3240 N/rad, b3 = k3 ω0² = 0.328551, b4 = k4 ω0 = 0.0162063;
    the free pair's pitch a = mg/(2 b1) − c = 0.169065 rad; τ(α) = b3 α² + b4 α gives
    τ(c) = 0.0135622 and τ(a) = 0.0121308 N·m; u4* = 2 (τ(a) − τ(c)) = −0.0028628 N·m;
    r* = −√(|u4*| / k_γ) = −0.2393 rad/s, whatever the arm length. The paper's printed l·u4
    would give −√(l |u4*| / k_γ) = −0.1692 rad/s with l = 0.5 m.
    """
    from cvpp_sitl.model.params import replace

    half = replace(V, arm_length_m=0.5)
    eq = an.equilibrium(half, 1, 0.18, 707.7)
    assert_allclose(eq.u4_star_nm, -0.0028628, atol=2e-7)
    assert_allclose(eq.r_star_rad_s, -0.2393, atol=1e-4)
    paper = replace(half, yaw_moment_paper_form=True)
    assert_allclose(an.equilibrium(paper, 1, 0.18, 707.7).r_star_rad_s, -0.1692, atol=1e-4)
    # the plant itself, open loop: spins up to that rate (tanh law, time constant 21 s)
    for vehicle, expected in ((half, -0.2393), (paper, -0.1692)):
        _, r = an.simulate_spin_up(vehicle, 1, 0.18, 707.7, 120.0)
        assert_allclose(r[-1], expected, rtol=2e-3)
    # the linear analysis uses the same yaw moment: Jacobian of the plant against eq. (23)
    a_num, b_num = an.jacobians_numeric(half, eq)
    _, b_closed = an.jacobians_paper(half, eq)
    assert_allclose(b_num, b_closed, atol=1e-7)
