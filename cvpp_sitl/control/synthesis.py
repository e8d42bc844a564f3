"""Offline H∞ state-feedback design of the healthy and stuck-propeller laws (python-control).

Runs before flight, never in the loop: :func:`design` returns a
:class:`~cvpp_sitl.control.controller. ControllerGains` of plain numpy arrays, which the onboard
controller applies with numpy only.

Design model ("force units", paper-notes item 5, Issue 3's hint)
----------------------------------------------------------
Linearised about hover (eq. (23)) and written in the *heading frame* (world x, y rotated by
−ψ, i.e. the paper's T(ψ) on positions and velocities, eq. (26)), the controllable dynamics do
not depend on ψ, on ω0, or on which propeller is stuck once the inputs are taken as forces
instead of pitch angles:

    v = [ΔT, Δτx/l, Δτy/l]  [N]      (healthy adds Δu4 [N·m], the yaw moment)

    i̇ = e,  ė = v_e,  v̇_x = g θ,  v̇_y = −g φ,  v̇_z = ΔT/m,
    φ̇ = p,  θ̇ = q,  ṗ = l·(Δτx/l)/Ix,  q̇ = l·(Δτy/l)/Iy      (healthy: ψ̇ = r, ṙ = Δu4/Iz)

with e the position error, v_e the velocity error, i the integral of e (integral action against
steady disturbances such as wind), all in the heading frame. The pitch angles follow by the
allocation α = α* + G⁻¹ v / b1(ω0) (controller.py): B scales with b1 = k1 ω0² while A does not,
so one gain in force units serves every ω0 (the `auto` ω0 moves without re-synthesis), and the
same 13-state design serves a stuck propeller 1, 2, 3 or 4 (only G changes).

The fault model has the 10 controllable states of eq. (25) (in physical coordinates, a constant
linear change of the paper's x̃_c) plus 3 integrators; yaw angle and yaw rate are the
uncontrollable modes and are left out. The healthy model adds ψ and r with the yaw input.

Synthesis (paper-notes item 5)
------------------------
State feedback, u = −K x, for ẋ = A x + B1 w + B2 u, z = C1 x + D12 u, with C1 = [W_x; 0],
D12 = [0; W_u] (so C1ᵀD12 = 0), B1 = B2·diag(d_u) plus horizontal force disturbances d_f. The
smallest achievable γ is found by bisection on the H∞ Riccati equation
AᵀX + XA − X(B2 R⁻¹ B2ᵀ − γ⁻² B1 B1ᵀ)X + C1ᵀC1 = 0 (solved by ``control.care`` with the
indefinite weight diag(R, −γ² I), slycot SB02MD): γ is feasible iff a stabilising X ⪰ 0 exists.
The design uses γ = ``gamma_margin``·γ_min, K = R⁻¹B2ᵀX, and checks ‖T_zw‖∞ < γ with
``control.norm`` (slycot AB13DD). :func:`hinfsyn_cross_check` repeats the design with
``control.hinfsyn`` (output feedback, y = x + ε·noise, so D21 ≠ 0) for comparison.

Verification on the true linearisation
--------------------------------------
:func:`linearise_plant` differentiates the plant's own vector field (``plant.rigid_derivative``)
along the spinning trajectory of eqs (10)-(14), in the rotating heading frame, with everything
the design model neglects (gyroscopic and kinematic r* couplings, Coriolis terms of the rotating
frame, rotational drag at r*). :func:`closed_loop` closes it with the force-unit gain, the
allocation and (optionally) the 10 Hz servo lag; its eigenvalues are what the tests check and the
``design`` command prints.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from cvpp_sitl.model import analysis
from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.params import SimParams, VehicleParams

from .controller import (
    FAULT_STATES,
    HEALTHY_INPUTS,
    HEALTHY_STATES,
    ControllerGains,
    allocation_matrix,
)


def _control():
    """python-control, imported when a design runs (it pulls in matplotlib and scipy.signal,
    a second or more of start-up that ``cvpp-sitl run`` does not need with cached gains)."""
    import control

    return control


# --------------------------------------------------------------------------------------------
# Weights
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DesignWeights:
    """Weights of the H∞ design, as the amplitudes one unit of z stands for (Bryson's rule).

    State and input entries are *bounds*: the performance output divides each state (and each
    input) by its bound. Disturbance entries are the size of the disturbance each channel of w
    stands for. ``gamma_margin`` > 1 backs off from the optimal γ (the gain grows without bound
    as γ → γ_min).
    """

    int_pos_m_s: float = 0.5  # integral of position error [m·s]
    pos_xy_m: float = 0.2  # horizontal position error [m]
    pos_z_m: float = 0.15  # altitude error [m]
    vel_xy_m_s: float = 0.6  # horizontal velocity error [m/s]
    vel_z_m_s: float = 0.5  # climb-rate error [m/s]
    tilt_rad: float = 0.15  # roll and pitch [rad]
    rate_rad_s: float = 1.5  # roll and pitch rates [rad/s]
    yaw_rad: float = 0.3  # healthy only: heading error [rad]
    yaw_rate_rad_s: float = 0.5  # healthy only: yaw rate [rad/s]
    thrust_n: float = 3.0  # collective thrust change [N]
    torque_n: float = 1.0  # roll / pitch moment per arm length [N]
    yaw_torque_n_m: float = 0.03  # healthy only: yaw moment u4 [N·m]
    dist_thrust_n: float = 1.0  # input disturbance on the thrust [N]
    dist_torque_n: float = 0.3  # input disturbance on roll / pitch moments [N]
    dist_yaw_torque_n_m: float = 0.005  # healthy only: yaw-moment disturbance [N·m]
    dist_force_n: float = 0.5  # horizontal force disturbance (wind) [N]
    gamma_margin: float = 1.2

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"{f.name} must be a finite number > 0, got {v!r}")
        if self.gamma_margin <= 1.0:
            raise ValueError(f"gamma_margin must be > 1, got {self.gamma_margin!r}")

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


# --------------------------------------------------------------------------------------------
# Design model
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DesignModel:
    """The generalised plant of the state-feedback H∞ problem (see the module docstring)."""

    A: np.ndarray
    B1: np.ndarray
    B2: np.ndarray
    C1: np.ndarray
    D12: np.ndarray
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    disturbance_names: tuple[str, ...]


def design_model(vehicle: VehicleParams, weights: DesignWeights, *, healthy: bool) -> DesignModel:
    """The force-unit design model (13 states fault, 15 healthy) with its weights."""
    names = HEALTHY_STATES if healthy else FAULT_STATES
    nx = len(names)
    nu = 4 if healthy else 3
    ix = {n: i for i, n in enumerate(names)}
    g, m, arm = vehicle.gravity_m_s2, vehicle.mass_kg, vehicle.arm_length_m
    A = np.zeros((nx, nx))
    B2 = np.zeros((nx, nu))
    for axis in "xyz":
        A[ix[f"int_{axis}"], ix[f"e_{axis}"]] = 1.0
        A[ix[f"e_{axis}"], ix[f"v_{axis}"]] = 1.0
    A[ix["v_x"], ix["theta"]] = g  # heading-frame E block of eq. (23)
    A[ix["v_y"], ix["phi"]] = -g
    A[ix["phi"], ix["p"]] = 1.0
    A[ix["theta"], ix["q"]] = 1.0
    B2[ix["v_z"], 0] = 1.0 / m
    B2[ix["p"], 1] = arm / vehicle.inertia_x_kg_m2
    B2[ix["q"], 2] = arm / vehicle.inertia_y_kg_m2
    if healthy:
        A[ix["psi"], ix["r"]] = 1.0
        B2[ix["r"], 3] = vehicle.yaw_moment_factor / vehicle.inertia_z_kg_m2  # u4 a torque
    w = weights
    state_bounds = {
        "int_x": w.int_pos_m_s, "int_y": w.int_pos_m_s, "int_z": w.int_pos_m_s,
        "e_x": w.pos_xy_m, "e_y": w.pos_xy_m, "e_z": w.pos_z_m,
        "v_x": w.vel_xy_m_s, "v_y": w.vel_xy_m_s, "v_z": w.vel_z_m_s,
        "phi": w.tilt_rad, "theta": w.tilt_rad, "p": w.rate_rad_s, "q": w.rate_rad_s,
        "psi": w.yaw_rad, "r": w.yaw_rate_rad_s,
    }
    input_bounds = [w.thrust_n, w.torque_n, w.torque_n, w.yaw_torque_n_m][:nu]
    dist = [w.dist_thrust_n, w.dist_torque_n, w.dist_torque_n, w.dist_yaw_torque_n_m][:nu]
    wx = np.array([1.0 / state_bounds[n] for n in names])
    wu = 1.0 / np.array(input_bounds)
    C1 = np.vstack([np.diag(wx), np.zeros((nu, nx))])
    D12 = np.vstack([np.zeros((nx, nu)), np.diag(wu)])
    # Disturbances: at the inputs (the paper's B1 = B2) and a horizontal force on each axis.
    Bf = np.zeros((nx, 2))
    Bf[ix["v_x"], 0] = w.dist_force_n / m
    Bf[ix["v_y"], 1] = w.dist_force_n / m
    B1 = np.hstack([B2 * np.array(dist), Bf])
    dnames = tuple(f"d_{n}" for n in HEALTHY_INPUTS[:nu]) + ("d_force_x", "d_force_y")
    return DesignModel(A, B1, B2, C1, D12, names, HEALTHY_INPUTS[:nu], dnames)


# --------------------------------------------------------------------------------------------
# State-feedback H∞ by γ-iteration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HinfResult:
    """One state-feedback H∞ design: u = −K x."""

    K: np.ndarray  # (nu, nx)
    gamma_min: float  # smallest feasible γ found by bisection
    gamma: float  # γ the gain was computed for
    hinf_norm: float  # achieved ‖T_zw‖∞ of the closed loop (<= γ)
    poles: np.ndarray  # closed-loop poles of the design model, sorted by real part
    X: np.ndarray = field(repr=False)


def _riccati(model: DesignModel, gamma: float) -> np.ndarray | None:
    """Stabilising X ⪰ 0 of the H∞ Riccati equation at γ, or None if γ is infeasible."""
    R = model.D12.T @ model.D12
    Q = model.C1.T @ model.C1
    nw = model.B1.shape[1]
    import scipy.linalg as sla  # with the design only (start-up and memory of `run`)

    Rg = sla.block_diag(R, -(gamma**2) * np.eye(nw))
    try:
        X, _, _ = _control().care(model.A, np.hstack([model.B2, model.B1]), Q, Rg)
    except Exception:  # slycot raises when the Hamiltonian has imaginary-axis eigenvalues
        return None
    X = 0.5 * (X + X.T)
    if not np.all(np.isfinite(X)) or np.min(np.linalg.eigvalsh(X)) < -1e-8 * max(
        1.0, np.max(np.abs(X))
    ):
        return None
    return X


def hinf_state_feedback(model: DesignModel, gamma_margin: float = 1.2,
                        rel_tol: float = 1e-4) -> HinfResult:
    """γ-iteration (bisection) for the state-feedback H∞ problem of ``model``."""
    lo, hi = 1e-6, 1.0
    while _riccati(model, hi) is None:
        hi *= 10.0
        if hi > 1e9:
            raise ValueError("H∞ design infeasible for every γ up to 1e9: check the weights")
    while hi / lo > 1.0 + rel_tol:
        mid = math.sqrt(lo * hi)
        if _riccati(model, mid) is None:
            lo = mid
        else:
            hi = mid
    gamma_min = hi
    gamma = gamma_margin * gamma_min
    X = _riccati(model, gamma)
    assert X is not None  # feasible above γ_min
    R = model.D12.T @ model.D12
    K = np.linalg.solve(R, model.B2.T @ X)
    Acl = model.A - model.B2 @ K
    poles = np.linalg.eigvals(Acl)
    if np.max(poles.real) >= 0.0:
        raise ValueError("H∞ design gave an unstable closed loop (a bug or degenerate weights)")
    tzw = _control().ss(Acl, model.B1, model.C1 - model.D12 @ K, 0.0)
    norm = float(_control().norm(tzw, p="inf"))
    return HinfResult(K=K, gamma_min=gamma_min, gamma=gamma, hinf_norm=norm,
                      poles=poles[np.argsort(poles.real)], X=X)


def hinfsyn_cross_check(model: DesignModel, noise: float = 1e-3) -> tuple[float, np.ndarray]:
    """``control.hinfsyn`` on the same problem with y = x + noise·n (D21 ≠ 0, paper-notes item 5).

    Returns (γ achieved by the output-feedback controller, closed-loop poles). As noise → 0 the
    γ approaches the state-feedback γ_min from above.
    """
    nx = model.A.shape[0]
    nu = model.B2.shape[1]
    nw = model.B1.shape[1]
    nz = model.C1.shape[0]
    B = np.hstack([model.B1, np.zeros((nx, nx)), model.B2])
    C = np.vstack([model.C1, np.eye(nx)])
    D = np.zeros((nz + nx, nw + nx + nu))
    D[:nz, nw + nx:] = model.D12
    D[nz:, nw:nw + nx] = noise * np.eye(nx)
    P = _control().ss(model.A, B, C, D)
    _, cl, gam, _ = _control().hinfsyn(P, nx, nu)
    return float(gam), np.linalg.eigvals(cl.A)


# --------------------------------------------------------------------------------------------
# The complete design
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Design:
    """Both laws for one vehicle, with what the ``design`` command prints."""

    gains: ControllerGains
    weights: DesignWeights
    healthy: HinfResult
    fault: HinfResult
    healthy_model: DesignModel
    fault_model: DesignModel


def design(vehicle: VehicleParams | None = None,
           weights: DesignWeights | None = None) -> Design:
    """Synthesise the healthy (15 states, 4 inputs) and fault (13 states, 3 inputs) gains.

    The gains are in force units (see the module docstring) and depend only on the vehicle's
    mass, inertia, arm and g, not on ω0, the stuck propeller or its angle: recompute when the
    vehicle changes.
    """
    vehicle = vehicle or VehicleParams()
    weights = weights or DesignWeights()
    hm = design_model(vehicle, weights, healthy=True)
    fm = design_model(vehicle, weights, healthy=False)
    h = hinf_state_feedback(hm, weights.gamma_margin)
    f = hinf_state_feedback(fm, weights.gamma_margin)
    gains = ControllerGains(
        k_healthy=np.ascontiguousarray(h.K), k_fault=np.ascontiguousarray(f.K),
        gamma_healthy=h.gamma, gamma_fault=f.gamma,
    )
    return Design(gains, weights, h, f, hm, fm)


_DEFAULT_CACHE: dict[tuple, ControllerGains] = {}


def default_gains(vehicle: VehicleParams | None = None, *,
                  disk_cache: bool = True) -> ControllerGains:
    """:func:`design` with default weights, memoised per vehicle in the process and (with
    ``disk_cache``) on disk, keyed by everything that determines the gains
    (:mod:`cvpp_sitl.control.gain_cache`): a run starts without the 0.2-0.3 s synthesis and
    without importing python-control; a changed parameter, weight or design code designs anew."""
    from . import gain_cache

    vehicle = vehicle or VehicleParams()
    key = tuple(asdict(vehicle).items())
    if key not in _DEFAULT_CACHE:
        weights = DesignWeights()
        if disk_cache:
            _DEFAULT_CACHE[key] = gain_cache.load_or_design(
                vehicle, weights, lambda: design(vehicle, weights).gains)
        else:
            _DEFAULT_CACHE[key] = design(vehicle, weights).gains
    return _DEFAULT_CACHE[key]


# --------------------------------------------------------------------------------------------
# Verification on the plant's own linearisation
# --------------------------------------------------------------------------------------------

# Order of the 12 physical states used below (the paper's, §2), plus integrators.
_P = analysis.state_index


def _euler_field(x12: np.ndarray, alpha: np.ndarray, omega0: float, params: np.ndarray):
    """Paper-order vector field f(x, α) from the plant's own rigid-body derivative."""
    phi, theta, psi = x12[3], x12[4], x12[5]
    p, q, r = x12[6], x12[7], x12[8]
    x13 = np.zeros(13)
    x13[0:3] = x12[0:3]
    x13[3:6] = x12[9:12]
    x13[6:10] = pl.quat_from_euler(phi, theta, psi)
    x13[10:13] = x12[6:9]
    d = pl.rigid_derivative(x13, np.asarray(alpha, float), float(omega0), np.zeros(pl.NU), params)
    out = np.zeros(12)
    out[0:3] = x12[9:12]
    # Euler kinematics of R = Rz(ψ) Ry(θ) Rx(φ) (eq. (2), first three rows).
    out[3] = p + (q * math.sin(phi) + r * math.cos(phi)) * math.tan(theta)
    out[4] = q * math.cos(phi) - r * math.sin(phi)
    out[5] = (q * math.sin(phi) + r * math.cos(phi)) / math.cos(theta)
    out[6:9] = d[10:13]
    out[9:12] = d[3:6]
    return out


@dataclass(frozen=True)
class TrajectoryLinearisation:
    """Linearisation along the spinning trajectory, heading frame (constant in time).

    States (paper order) x = [x_h, y_h, z, φ, θ, ψ − ψ*, p, q, r − r*, u_h, v_h, w] with x, y, u, v
    rotated by −ψ*(t); inputs: pitch deviations of the free propellers [rad] (healthy: all four).
    """

    A: np.ndarray  # (12, 12)
    B: np.ndarray  # (12, n_free)
    alpha_star_rad: np.ndarray  # (4,)
    r_star_rad_s: float
    omega0_rad_s: float
    free: tuple[int, ...]  # 0-based indices of the commanded propellers


def linearise_plant(vehicle: VehicleParams, prop: int | None, c_rad: float,
                    omega0_rad_s: float, h: float = 1e-6) -> TrajectoryLinearisation:
    """Central-difference Jacobian of the plant along the trajectory of eqs (10)-(14).

    ``prop`` None linearises the healthy hover (all four pitches free, r* = 0).
    """
    params = pl.pack_params(vehicle, SimParams(ground_enabled=False))  # free air, as the paper
    if prop is None:
        alpha = analysis.healthy_hover(vehicle, omega0_rad_s)
        r_star = 0.0
        free = (0, 1, 2, 3)
    else:
        eq = analysis.equilibrium(vehicle, prop, c_rad, omega0_rad_s)
        alpha = np.array(eq.alpha_star_rad)
        r_star = eq.r_star_rad_s
        free = tuple(i - 1 for i in analysis.free_props(prop))
    x0 = np.zeros(12)
    x0[2] = 10.0
    x0[_P["r"]] = r_star
    A = np.zeros((12, 12))
    for j in range(12):
        dx = np.zeros(12)
        dx[j] = h
        A[:, j] = (_euler_field(x0 + dx, alpha, omega0_rad_s, params)
                   - _euler_field(x0 - dx, alpha, omega0_rad_s, params)) / (2 * h)
    B = np.zeros((12, len(free)))
    for k, i in enumerate(free):
        da = np.zeros(4)
        da[i] = h
        B[:, k] = (_euler_field(x0, alpha + da, omega0_rad_s, params)
                   - _euler_field(x0, alpha - da, omega0_rad_s, params)) / (2 * h)
    # Rotating heading frame: d/dt Rz(−ψ*) x = Rz(−ψ*) ẋ − r* S Rz(−ψ*) x, S = [[0, −1], [1, 0]].
    S = np.array([[0.0, -1.0], [1.0, 0.0]])
    for blk in ((0, 1), (9, 10)):
        A[np.ix_(blk, blk)] -= r_star * S
    return TrajectoryLinearisation(A, B, alpha, r_star, omega0_rad_s, free)


def closed_loop(vehicle: VehicleParams, gains: ControllerGains, prop: int | None, c_rad: float,
                omega0_rad_s: float, *, servo_lag: bool = True) -> tuple[np.ndarray, list[str]]:
    """Closed-loop matrix of the linearised plant, the onboard law and (optionally) the servos.

    States: the 12 physical states (:class:`TrajectoryLinearisation`), the 3 position integrals
    (heading frame) and, with ``servo_lag``, the actual pitch of each commanded servo (first-order
    lag at ``vehicle.servo_cutoff_hz``). Returns (A_cl, state names).
    """
    lin = linearise_plant(vehicle, prop, c_rad, omega0_rad_s)
    healthy = prop is None
    K = gains.k_healthy if healthy else gains.k_fault
    names = HEALTHY_STATES if healthy else FAULT_STATES
    # Map the 15 (or 17) loop states to the controller's state vector.
    n_phys = 12
    n = n_phys + 3
    M = np.zeros((len(names), n))  # controller state = M @ [x12, i3]
    col = {"int_x": 12, "int_y": 13, "int_z": 14, "e_x": _P["x"], "e_y": _P["y"],
           "e_z": _P["z"], "v_x": _P["u"], "v_y": _P["v"], "v_z": _P["w"],
           "phi": _P["phi"], "theta": _P["theta"], "p": _P["p"], "q": _P["q"],
           "psi": _P["psi"], "r": _P["r"]}
    for i, name in enumerate(names):
        M[i, col[name]] = 1.0
    b1 = vehicle.b1(omega0_rad_s)
    n_yaw = 2.0 * vehicle.b3(omega0_rad_s) * lin.alpha_star_rad[0] + vehicle.b4(omega0_rad_s)
    G_inv = allocation_matrix(None if healthy else prop, b1, n_yaw)  # (4, nu): pitch per input
    pitch_per_state = -G_inv[list(lin.free), :] @ K @ M  # (n_free, n)
    Aol = np.zeros((n, n))
    Aol[:12, :12] = lin.A
    S = np.array([[0.0, -1.0], [1.0, 0.0]])
    Aol[12:14, [_P["x"], _P["y"]]] = np.eye(2)  # integrals of the heading-frame errors
    Aol[12:14, 12:14] = -lin.r_star_rad_s * S
    Aol[14, _P["z"]] = 1.0
    Bol = np.zeros((n, len(lin.free)))
    Bol[:12] = lin.B
    state_names = [*analysis.STATE_NAMES, "int_x", "int_y", "int_z"]
    if not servo_lag or vehicle.servo_cutoff_hz == 0.0:
        return Aol + Bol @ pitch_per_state, state_names
    wc = 2.0 * math.pi * vehicle.servo_cutoff_hz
    ns = len(lin.free)
    Acl = np.zeros((n + ns, n + ns))
    Acl[:n, :n] = Aol
    Acl[:n, n:] = Bol
    Acl[n:, :n] = wc * pitch_per_state
    Acl[n:, n:] = -wc * np.eye(ns)
    return Acl, state_names + [f"alpha{i + 1}" for i in lin.free]


def heading_coordinates(psi_rad: float) -> np.ndarray:
    """L(ψ) (10, 12): the law's non-integrator states (e_x … q of FAULT_STATES) from the paper's
    12-state deviation x̄ = [x, y, z, φ, θ, ψ, p, q, r, u, v, w] (x, y, u, v rotated by −ψ)."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    L = np.zeros((10, 12))
    for row, (a, b) in ((0, ("x", "y")), (3, ("u", "v"))):
        L[row, _P[a]], L[row, _P[b]] = c, s
        L[row + 1, _P[a]], L[row + 1, _P[b]] = -s, c
    for row, name in ((2, "z"), (5, "w"), (6, "phi"), (7, "theta"), (8, "p"), (9, "q")):
        L[row, _P[name]] = 1.0
    return L


def paper_form_gain(vehicle: VehicleParams, gains: ControllerGains, prop: int, c_rad: float,
                    omega0_rad_s: float, psi_rad: float = 0.0) -> np.ndarray:
    """The fault law's proportional part as the paper writes it: ū_F = −K̃ x̃_c (3, 10) [rad].

    x̃_c are the first ten coordinates T⁻¹(ψ*) x̄ of eq. (26) (analysis.kalman_T), ū_F the pitch
    deviations of the free propellers. K̃ = G⁻¹/b1 · K_force · L(ψ) · T(ψ)[:, :10]; it does not
    depend on ψ (the test checks), which is the paper's point that one constant gain on
    T⁻¹(ψ) x̄ serves the whole spinning trajectory. The integral part has no counterpart in (27).
    """
    eq = analysis.equilibrium(vehicle, prop, c_rad, omega0_rad_s)
    free = [i - 1 for i in analysis.free_props(prop)]
    alloc = allocation_matrix(prop, eq.b1)[free]
    T = analysis.kalman_T(vehicle, eq, psi_rad)
    return alloc @ gains.k_fault[:, 3:] @ heading_coordinates(psi_rad) @ T[:, :10]


def controllable_rank(vehicle: VehicleParams, prop: int, c_rad: float,
                      omega0_rad_s: float) -> int:
    """Rank of the controllability matrix of the plant's linearisation (the paper's 10, §4.2)."""
    lin = linearise_plant(vehicle, prop, c_rad, omega0_rad_s)
    ctrb = _control().ctrb(lin.A, lin.B)
    sv = np.linalg.svd(ctrb, compute_uv=False)
    return int(np.sum(sv > 1e-9 * sv[0]))


def split_poles(Acl: np.ndarray, names: list[str], tol: float = 1e-6):
    """(eigenvalues of the loop without the yaw angle, yaw-angle eigenvalue).

    The yaw angle ψ feeds nothing back (the fault law uses it only to rotate errors, which is a
    second-order effect), so it is an exact eigenvalue 0 of a stuck-fault loop.
    """
    i = names.index("psi")
    keep = [k for k in range(len(names)) if k != i]
    sub = Acl[np.ix_(keep, keep)]
    coupled = np.max(np.abs(Acl[keep, i])) > tol
    return np.linalg.eigvals(sub), (None if coupled else Acl[i, i])


# --------------------------------------------------------------------------------------------
# Robustness to the servo lag (issue 10)
# --------------------------------------------------------------------------------------------

#: Below this |eigenvalue| [1/s] a mode counts as one of the slow yaw modes the law leaves out.
SLOW_YAW_MODE = 0.35


def servo_loop_margin(vehicle: VehicleParams, gains: ControllerGains, prop: int | None,
                      c_rad: float, omega0_rad_s: float, cutoff_hz: float) -> tuple[float, float]:
    """(largest real part [1/s], smallest damping ratio) of the loop's modes with a first-order
    servo of ``cutoff_hz`` (the gains unchanged), leaving out ψ and the slow yaw-rate mode."""
    from cvpp_sitl.model.params import replace

    A, names = closed_loop(replace(vehicle, servo_cutoff_hz=cutoff_hz), gains, prop, c_rad,
                           omega0_rad_s, servo_lag=True)
    ev = split_poles(A, names)[0] if prop is not None else np.linalg.eigvals(A)
    ev = ev[np.abs(ev) > SLOW_YAW_MODE]
    return float(ev.real.max()), float(np.min(-ev.real / np.abs(ev)))


def min_stable_servo_hz(vehicle: VehicleParams, gains: ControllerGains, prop: int | None,
                        c_rad: float, omega0_rad_s: float, lo: float = 0.1,
                        hi: float = 100.0, rel_tol: float = 1e-3) -> float:
    """The servo cut-off [Hz] below which the linearised loop (fixed gains) is unstable, by
    bisection on :func:`servo_loop_margin` (a fast mode crosses into the right half-plane)."""
    if servo_loop_margin(vehicle, gains, prop, c_rad, omega0_rad_s, hi)[0] >= 0.0:
        return math.inf
    while hi / lo > 1.0 + rel_tol:
        mid = math.sqrt(lo * hi)
        if servo_loop_margin(vehicle, gains, prop, c_rad, omega0_rad_s, mid)[0] < 0.0:
            hi = mid
        else:
            lo = mid
    return hi
