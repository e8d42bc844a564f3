"""Equilibrium, admissible intervals, linearisation and controllability of the faulty CVPP.

Closed forms of §3 (eqs (10)-(22)) generalised to a stuck pitch on any propeller 1..4, and the
linear analysis of §4 (eqs (23)-(26)), checked against the plant's own vector field.

Frames and units: the paper's z-up world, FLU body, SI units, radians. The 12-state vector is
the paper's order ``x = [x, y, z, φ, θ, ψ, p, q, r, u, v, w]`` (see :data:`state_index`); the
inputs are the pitch angles of the three free propellers in increasing propeller number.

Generalisation to any stuck propeller ("plus" layout 1:+x, 2:−y, 3:−x, 4:+y,
u4 = −τ1 + τ2 − τ3 + τ4): with propeller i stuck at c, the opposite propeller takes c as well (so
that u2 = 0 or u3 = 0), and the other pair carries mg/(2 b1) − c each (so that u1 = mg and the
other moment is zero). A fault on 1 or 3 gives u4* of eq. (11); a fault on 2 or 4 flips its sign.
The self-spin rate follows from ṙ = 0: u4* = k_γ·r*·|r*| (eqs (12), (14) with u4 a torque,
paper-notes item 2); ``VehicleParams.yaw_moment_paper_form`` gives the printed u4*·l instead.

Note (used throughout): b3/b1 = k3/k1 does not depend on ω0, so eq. (11) factorises as
u4* = ±2 (a − c) (k3 mg/(2 k1) + k4 ω0) with a = mg/(2 b1) − c, whose second factor is > 0; hence
sgn(u4*) = sgn(mg/(2 b1) − 2c), and r* = 0 exactly when c = mg/(4 k1 ω0²) (eq. (19)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .params import VehicleParams

# The paper's 12-state order (§2).
STATE_NAMES = ("x", "y", "z", "phi", "theta", "psi", "p", "q", "r", "u", "v", "w")
state_index: dict[str, int] = {name: i for i, name in enumerate(STATE_NAMES)}

# Sign with which each propeller's reaction torque enters u4 (eq. (3)).
_YAW_SIGN = (-1.0, 1.0, -1.0, 1.0)
# Relative tolerance on interval ends, so that a value printed by this module is accepted back.
_REL_TOL = 1e-9


def _finite(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return v


def _check_prop(prop) -> int:
    if isinstance(prop, bool) or not isinstance(prop, (int, np.integer)) or not 1 <= prop <= 4:
        raise ValueError(f"stuck propeller must be 1, 2, 3 or 4, got {prop!r}")
    return int(prop)


def opposite_prop(prop: int) -> int:
    """The propeller on the same body axis as ``prop`` (1<->3, 2<->4)."""
    return (_check_prop(prop) + 1) % 4 + 1


def free_props(prop: int) -> tuple[int, int, int]:
    """The three propellers whose pitch is still commanded, in increasing number (the inputs)."""
    p = _check_prop(prop)
    return tuple(i for i in (1, 2, 3, 4) if i != p)  # type: ignore[return-value]


# --- admissible intervals (§3.2) -----------------------------------------------------------------

def c_min_rad(vehicle: VehicleParams) -> float:
    """Smallest stuck angle with an equilibrium, eq. (17): mg/(2 k1 ω_max²) − α_sat [rad]."""
    return vehicle.weight_n / (2.0 * vehicle.k1_force * vehicle.omega_max_rad_s**2) - (
        vehicle.pitch_limit_rad
    )


def c_dagger_rad(vehicle: VehicleParams) -> float:
    """Smallest stuck angle for which zero spin is reachable, eq. (22): mg/(4 k1 ω_max²) [rad]."""
    return vehicle.weight_n / (4.0 * vehicle.k1_force * vehicle.omega_max_rad_s**2)


def _c_lower_rad(vehicle: VehicleParams) -> float:
    return max(c_min_rad(vehicle), -vehicle.pitch_limit_rad)


def _check_c(vehicle: VehicleParams, c_rad) -> float:
    lo, hi = _c_lower_rad(vehicle), vehicle.pitch_limit_rad
    try:
        c = float(c_rad)
    except (TypeError, ValueError):
        c = math.nan
    tol = _REL_TOL * hi
    if not lo - tol <= c <= hi + tol:  # also catches nan
        raise ValueError(
            f"stuck angle must be a finite number within [{lo:.6g}, {hi:.6g}] rad (c_min of "
            f"eq. (17) to alpha_sat), got {c_rad!r}"
        )
    return min(max(c, lo), hi)


def omega0_interval_rad_s(vehicle: VehicleParams, c_rad: float) -> tuple[float, float]:
    """Admissible motor speeds for stuck angle c, eq. (16): (√(mg/(2 k1 (α_sat + c))), ω_max)."""
    c = _check_c(vehicle, c_rad)
    lo = math.sqrt(vehicle.weight_n / (2.0 * vehicle.k1_force * (vehicle.pitch_limit_rad + c)))
    return min(lo, vehicle.omega_max_rad_s), vehicle.omega_max_rad_s


def omega0_zero_spin_rad_s(vehicle: VehicleParams, c_rad: float) -> float:
    """Motor speed with r* = 0, eq. (20): √(mg/(4 k1 c)) [rad/s]; nan when c <= 0.

    Not checked against the admissible intervals (see :func:`zero_spin_achievable`).
    """
    c = _finite("stuck angle", c_rad)
    if c <= 0.0:
        return math.nan
    return math.sqrt(vehicle.weight_n / (4.0 * vehicle.k1_force * c))


def zero_spin_achievable(vehicle: VehicleParams, c_rad: float) -> bool:
    """True when ω0* of eq. (20) lies in the admissible interval (16) (i.e. c >= c†)."""
    c = _check_c(vehicle, c_rad)
    w = omega0_zero_spin_rad_s(vehicle, c)
    if not math.isfinite(w):
        return False
    lo, hi = omega0_interval_rad_s(vehicle, c)
    return lo * (1 - _REL_TOL) <= w <= hi * (1 + _REL_TOL)


def _check_omega0(vehicle: VehicleParams, c: float, omega0_rad_s) -> float:
    lo, hi = omega0_interval_rad_s(vehicle, c)
    try:
        w = float(omega0_rad_s)
    except (TypeError, ValueError):
        w = math.nan
    if not lo * (1 - _REL_TOL) <= w <= hi * (1 + _REL_TOL):  # also catches nan
        raise ValueError(
            f"omega0 must be a finite number within [{lo:.6g}, {hi:.6g}] rad/s for stuck angle "
            f"{c:g} rad (eq. (16)), got {omega0_rad_s!r}"
        )
    return min(max(w, lo), hi)


# --- equilibrium (§3.1) ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Equilibrium:
    """The spinning equilibrium trajectory of eqs (10)-(14) for one stuck propeller.

    ``alpha_star_rad`` are the four pitch angles (index i-1 for propeller i; the stuck one is c),
    ``u4_star_nm`` the yaw input of eq. (11) [N·m per unit arm, as u4 of eq. (3)],
    ``r_star_rad_s`` the self-spin rate, ``b1..b4`` the coefficients of eq. (5) at ω0,
    ``n`` the torque slopes n_i = 2 α_i* b3 + b4 of eq. (23) [N·m/rad].
    """

    prop: int
    c_rad: float
    omega0_rad_s: float
    alpha_star_rad: tuple[float, float, float, float]
    u4_star_nm: float
    r_star_rad_s: float
    b1: float
    b2: float
    b3: float
    b4: float
    n: tuple[float, float, float, float]

    @property
    def free_props(self) -> tuple[int, int, int]:
        return free_props(self.prop)

    @property
    def alpha_free_rad(self) -> np.ndarray:
        """u_F* of §3.1: the pitch angles of the free propellers, shape (3,)."""
        return np.array([self.alpha_star_rad[i - 1] for i in self.free_props])


def _alpha_star(vehicle: VehicleParams, prop: int, c: float, omega0: float) -> np.ndarray:
    a = vehicle.weight_n / (2.0 * vehicle.b1(omega0)) - c  # eq. (10)
    alpha = np.full(4, a)
    alpha[prop - 1] = c
    alpha[opposite_prop(prop) - 1] = c
    return alpha


def _u4(vehicle: VehicleParams, alpha: np.ndarray, omega0: float) -> float:
    b3, b4 = vehicle.b3(omega0), vehicle.b4(omega0)
    return float(sum(s * (b3 * a * a + b4 * a) for s, a in zip(_YAW_SIGN, alpha, strict=True)))


def _spin_from_u4(vehicle: VehicleParams, u4):
    """r* = sgn(u4*) √(|u4*| / k_γ), from u4* = k_γ r*|r*| (eqs (12), (14), paper-notes item 2).

    In the paper's printed form (``yaw_moment_paper_form``) u4*·l = k_γ r*|r*| instead.
    """
    u4 = np.asarray(u4, dtype=float)
    kg = vehicle.drag_rotational_n_m_s2
    if kg == 0.0:
        return np.where(u4 == 0.0, 0.0, np.copysign(np.inf, u4))
    return np.sign(u4) * np.sqrt(np.abs(u4) * vehicle.yaw_moment_factor / kg)


def equilibrium(vehicle: VehicleParams, prop: int, c_rad: float,
                omega0_rad_s: float) -> Equilibrium:
    """The equilibrium trajectory for propeller ``prop`` (1..4) stuck at ``c_rad`` at ω0.

    Raises ValueError (naming the allowed range) for a propeller outside 1..4, c outside
    [max(c_min, −α_sat), α_sat], ω0 outside [ω0_min(c), ω_max] of eq. (16), or non-finite values.
    """
    prop = _check_prop(prop)
    c = _check_c(vehicle, c_rad)
    w = _check_omega0(vehicle, c, omega0_rad_s)
    alpha = _alpha_star(vehicle, prop, c, w)
    u4 = _u4(vehicle, alpha, w)
    b3, b4 = vehicle.b3(w), vehicle.b4(w)
    return Equilibrium(
        prop=prop,
        c_rad=c,
        omega0_rad_s=w,
        alpha_star_rad=tuple(float(a) for a in alpha),  # type: ignore[arg-type]
        u4_star_nm=u4,
        r_star_rad_s=float(_spin_from_u4(vehicle, u4)),
        b1=vehicle.b1(w),
        b2=vehicle.b2(w),
        b3=b3,
        b4=b4,
        n=tuple(float(2.0 * a * b3 + b4) for a in alpha),  # type: ignore[arg-type]
    )


def healthy_hover(vehicle: VehicleParams, omega0_rad_s: float) -> np.ndarray:
    """Pitch angles (4,) [rad] of a healthy hover at ω0: all equal to mg/(4 b1)."""
    w = _finite("omega0", omega0_rad_s)
    if not 0.0 < w <= vehicle.omega_max_rad_s * (1 + _REL_TOL):
        raise ValueError(
            f"omega0 must lie within (0, {vehicle.omega_max_rad_s:g}] rad/s, got {w:g}"
        )
    return np.full(4, vehicle.hover_pitch_rad(w))


def u4_star_nm(vehicle: VehicleParams, prop: int, c_rad: float, omega0_rad_s):
    """u4* of eqs (11)/(13) for a fault on ``prop``; vectorised over ω0 (no interval check)."""
    prop = _check_prop(prop)
    c = _finite("stuck angle", c_rad)
    w = np.asarray(omega0_rad_s, dtype=float)
    mg, k1 = vehicle.weight_n, vehicle.k1_force
    a = mg / (2.0 * k1 * w**2) - c  # eq. (10)
    u4 = 2.0 * (a - c) * (vehicle.k3_torque * mg / (2.0 * k1) + vehicle.k4_torque * w)
    sign = 1.0 if prop in (1, 3) else -1.0
    out = sign * u4
    return float(out) if out.ndim == 0 else out


def r_star_rad_s(vehicle: VehicleParams, prop: int, c_rad: float, omega0_rad_s):
    """Self-spin rate r* [rad/s] (eqs (12)/(14), u4 a torque); vectorised over ω0 (array in, out).

    A scalar ω0 is checked against eq. (16) (ValueError outside); an array is not checked.
    """
    if np.ndim(omega0_rad_s) == 0:
        return equilibrium(vehicle, prop, c_rad, float(omega0_rad_s)).r_star_rad_s
    _check_c(vehicle, c_rad)
    return _spin_from_u4(vehicle, u4_star_nm(vehicle, prop, c_rad, omega0_rad_s))


def omega0_min_abs_spin_rad_s(vehicle: VehicleParams, c_rad: float) -> float:
    """The admissible ω0 that minimises |r*| for stuck angle c [rad/s].

    ω0* of eq. (20) when it is admissible; otherwise the minimiser of |u4*| over the interval
    (16): for 0 < c < c† |u4*| decreases with ω0 and the answer is ω_max; for c <= 0 the
    minimum may be interior and is found by bounded scalar minimisation.
    """
    from scipy.optimize import minimize_scalar

    c = _check_c(vehicle, c_rad)
    if zero_spin_achievable(vehicle, c):
        return omega0_zero_spin_rad_s(vehicle, c)
    lo, hi = omega0_interval_rad_s(vehicle, c)
    if hi - lo <= 0.0:
        return hi

    def cost(w):
        return abs(u4_star_nm(vehicle, 1, c, w))

    grid = np.linspace(lo, hi, 401)
    k = int(np.argmin(np.abs(u4_star_nm(vehicle, 1, c, grid))))
    best = float(grid[k])
    if 0 < k < len(grid) - 1:
        res = minimize_scalar(cost, bounds=(grid[k - 1], grid[k + 1]), method="bounded",
                              options={"xatol": 1e-9 * hi})
        if res.success and cost(res.x) <= cost(best):
            best = float(res.x)
    return best


# --- the 12-state Euler-angle vector field, from the plant's own derivative (§2) ------------------

# Characteristic magnitudes used to scale states and inputs before any rank decision: position
# 1 m, angles 0.1 rad, body rates 1 rad/s, velocities 1 m/s; inputs 0.1 rad of pitch.
STATE_SCALE = np.array([1.0, 1.0, 1.0, 0.1, 0.1, 0.1, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
INPUT_SCALE_RAD = 0.1
# Relative tolerance of each staircase step of :func:`controllable_dimension` (see its docstring).
RANK_REL_TOL = 1e-6


def trim_state(eq: Equilibrium, psi_rad: float = 0.0) -> np.ndarray:
    """x* of §3.1 at yaw ψ*: level, at rest at the origin, spinning at r*; shape (12,)."""
    x = np.zeros(12)
    x[state_index["psi"]] = psi_rad
    x[state_index["r"]] = eq.r_star_rad_s
    return x


def _full_alpha(eq: Equilibrium, alpha_free_rad) -> np.ndarray:
    alpha = np.array(eq.alpha_star_rad, dtype=float)
    for k, i in enumerate(eq.free_props):
        alpha[i - 1] = alpha_free_rad[k]
    return alpha


def _free_air_params(vehicle: VehicleParams) -> np.ndarray:
    """The plant's packed parameters without ground contact (the paper has no ground: the
    trajectory is linearised at z = 0, where the landing gear would otherwise act)."""
    from . import plant
    from .params import SimParams

    return plant.pack_params(vehicle, SimParams(ground_enabled=False))


def euler_vector_field(vehicle: VehicleParams, eq: Equilibrium, x12, alpha_free_rad,
                       packed: np.ndarray | None = None) -> np.ndarray:
    """ẋ = f(x, u_F) in the paper's 12-state order, evaluated with the plant's own derivative.

    ``x12`` (12,) is [x, y, z, φ, θ, ψ, p, q, r, u, v, w] (z-up world, FLU body rates);
    ``alpha_free_rad`` (3,) the pitch angles of the free propellers (increasing number); the
    stuck propeller holds c and the motor runs at ω0 of ``eq``. The Euler angles are converted
    to the plant's quaternion, :func:`cvpp_sitl.model.plant.rigid_derivative` gives the
    accelerations, and the Euler rates follow from the body rates by the kinematic rows of eq. (2)
    (the same rates as mapping the plant's quaternion derivative back; the tests check that).
    """
    from . import plant

    p = _free_air_params(vehicle) if packed is None else packed
    x12 = np.asarray(x12, dtype=float)
    phi, theta, psi = x12[3:6]
    x13 = np.concatenate([x12[0:3], x12[9:12], plant.quat_from_euler(phi, theta, psi),
                          x12[6:9]])
    d = plant.rigid_derivative(x13, _full_alpha(eq, alpha_free_rad), eq.omega0_rad_s,
                               np.zeros(plant.NU), p)
    pr, qr, rr = x12[6:9]
    sphi, cphi = math.sin(phi), math.cos(phi)
    euler_rates = (
        pr + (qr * sphi + rr * cphi) * math.tan(theta),  # eq. (2), rows 1-3
        qr * cphi - rr * sphi,
        (qr * sphi + rr * cphi) / math.cos(theta),
    )
    return np.concatenate([d[0:3], euler_rates, d[10:13], d[3:6]])


def jacobians_numeric(vehicle: VehicleParams, eq: Equilibrium, psi_rad: float = 0.0,
                      step: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """A_num (12, 12), B_num (12, 3): central-difference Jacobians of the plant at x*(ψ*).

    ``step`` is the perturbation of each state [its unit] and of each pitch input [rad]. The
    function is smooth at x*, so the truncation error is O(step²) (about 1e-9 here) and the
    round-off about 1e-16 |f| / step.
    """

    packed = _free_air_params(vehicle)
    x0 = trim_state(eq, psi_rad)
    u0 = eq.alpha_free_rad
    a = np.empty((12, 12))
    b = np.empty((12, 3))
    for j in range(12):
        e = np.zeros(12)
        e[j] = step
        a[:, j] = (euler_vector_field(vehicle, eq, x0 + e, u0, packed)
                   - euler_vector_field(vehicle, eq, x0 - e, u0, packed)) / (2.0 * step)
    for j in range(3):
        e = np.zeros(3)
        e[j] = step
        b[:, j] = (euler_vector_field(vehicle, eq, x0, u0 + e, packed)
                   - euler_vector_field(vehicle, eq, x0, u0 - e, packed)) / (2.0 * step)
    return a, b


def e_matrix(vehicle: VehicleParams, psi_rad: float) -> np.ndarray:
    """E(ψ*) of eq. (23): d(u̇, v̇, ẇ)/d(φ, θ, ψ) at level hover, shape (3, 3)."""
    g = vehicle.gravity_m_s2
    s, c = math.sin(psi_rad), math.cos(psi_rad)
    return np.array([[g * s, g * c, 0.0], [-g * c, g * s, 0.0], [0.0, 0.0, 0.0]])


# Body position (x, y) of each propeller per unit arm ("plus" layout).
_PROP_XY = ((1.0, 0.0), (0.0, -1.0), (-1.0, 0.0), (0.0, 1.0))


def input_blocks(vehicle: VehicleParams, eq: Equilibrium) -> tuple[np.ndarray, np.ndarray]:
    """Q_c1 (3, 3) = d(ṗ, q̇, ṙ)/dα_F and Q_c2 (3, 3) = d(u̇, v̇, ẇ)/dα_F of eq. (23).

    Columns follow the free propellers in increasing number. Rows follow eqs (2)-(3) and the
    plant: ṗ from u3 = f4 − f2, q̇ from u2 = f3 − f1. (The paper prints Q_c1 for propeller 1
    with the ṗ and q̇ rows swapped relative to its own eqs (2)-(3); see
    :func:`paper_printed_q_c1`.)
    """
    ix, iy, iz = vehicle.inertia_x_kg_m2, vehicle.inertia_y_kg_m2, vehicle.inertia_z_kg_m2
    arm, b1 = vehicle.arm_length_m, eq.b1
    q1 = np.zeros((3, 3))
    q2 = np.zeros((3, 3))
    for k, i in enumerate(eq.free_props):
        px, py = _PROP_XY[i - 1]
        q1[0, k] = b1 * arm * py / ix  # τx = l (f4 − f2)
        q1[1, k] = -b1 * arm * px / iy  # τy = l (f3 − f1)
        # yaw moment u4 (a torque; l·u4 in the paper's form), n_i = dτ_i/dα_i
        q1[2, k] = _YAW_SIGN[i - 1] * eq.n[i - 1] * vehicle.yaw_moment_factor / iz
        q2[2, k] = b1 / vehicle.mass_kg
    return q1, q2


def paper_printed_q_c1(vehicle: VehicleParams, eq: Equilibrium) -> np.ndarray:
    """Q_c1 exactly as printed in eq. (23) for propeller 1 (rows ṗ and q̇ as the paper has them)."""
    if eq.prop != 1:
        raise ValueError("the paper prints Q_c1 for a fault on propeller 1 only")
    ix, iy, iz = vehicle.inertia_x_kg_m2, vehicle.inertia_y_kg_m2, vehicle.inertia_z_kg_m2
    arm, b1 = vehicle.arm_length_m, eq.b1
    n2, n3, n4 = eq.n[1], eq.n[2], eq.n[3]
    return np.array([
        [0.0, b1 * arm / ix, 0.0],
        [-b1 * arm / iy, 0.0, b1 * arm / iy],
        [n2 * arm / iz, -n3 * arm / iz, n4 * arm / iz],
    ])


def jacobians_paper(vehicle: VehicleParams, eq: Equilibrium,
                    psi_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The closed forms A(ψ*) (12, 12) and B (12, 3) of eq. (23), any stuck propeller.

    As in the paper, A keeps only the kinematic identities and the E(ψ*) block; it drops the
    terms proportional to r* (see :func:`rstar_terms`). B uses :func:`input_blocks`.
    """
    a = np.zeros((12, 12))
    a[0:3, 9:12] = np.eye(3)  # ẋ = u
    a[3:6, 6:9] = np.eye(3)  # Euler rates = body rates at level attitude
    a[9:12, 3:6] = e_matrix(vehicle, psi_rad)
    q1, q2 = input_blocks(vehicle, eq)
    b = np.zeros((12, 3))
    b[6:9] = q1
    b[9:12] = q2
    return a, b


def rstar_terms(vehicle: VehicleParams, eq: Equilibrium) -> np.ndarray:
    """The entries of the exact Jacobian at x* that eq. (23) drops, all ∝ r*; shape (12, 12).

    dφ̇/dθ = r* and dθ̇/dφ = −r* (Euler kinematics), dṗ/dq = (Iy − Iz) r*/Ix and
    dq̇/dp = (Iz − Ix) r*/Iy (gyroscopic), dṙ/dr = −2 k_γ |r*|/Iz (yaw drag).
    A_num(ψ) = A(ψ) + rstar_terms, up to finite-difference error.
    """
    ix, iy, iz = vehicle.inertia_x_kg_m2, vehicle.inertia_y_kg_m2, vehicle.inertia_z_kg_m2
    r = eq.r_star_rad_s
    i = state_index
    d = np.zeros((12, 12))
    d[i["phi"], i["theta"]] = r
    d[i["theta"], i["phi"]] = -r
    d[i["p"], i["q"]] = (iy - iz) * r / ix
    d[i["q"], i["p"]] = (iz - ix) * r / iy
    d[i["r"], i["r"]] = -2.0 * vehicle.drag_rotational_n_m_s2 * abs(r) / iz
    return d


# --- controllability (§4.2) -----------------------------------------------------------------------

def controllability_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[B, AB, ..., A^(n−1) B], shape (n, n·m)."""
    n = a.shape[0]
    blocks = [b]
    for _ in range(n - 1):
        blocks.append(a @ blocks[-1])
    return np.hstack(blocks)


def _scaled(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (a * STATE_SCALE[None, :] / STATE_SCALE[:, None],
            b * INPUT_SCALE_RAD / STATE_SCALE[:, None])


def controllable_basis(a: np.ndarray, b: np.ndarray,
                       rel_tol: float = RANK_REL_TOL) -> np.ndarray:
    """Orthonormal basis (n, k) of the controllable subspace, in scaled coordinates.

    States and inputs are first scaled by :data:`STATE_SCALE` and :data:`INPUT_SCALE_RAD`; then
    the orthogonal staircase (Boley 1984, ref. [24]): Z = B; repeat {remove from Z its component
    in the basis found so far, keep the left singular vectors of Z whose singular value exceeds
    ``rel_tol`` times max(‖A‖, ‖B‖), Z = A·(new vectors)}. Better conditioned than the rank of
    the Krylov matrix, whose columns span many orders of magnitude. The default 1e-6 sits far
    above finite-difference noise (~1e-9) and far below the r*-terms (>1e-4 for |r*| > 0.01).
    """
    a_s, b_s = _scaled(np.asarray(a, float), np.asarray(b, float))
    tol = rel_tol * max(np.linalg.norm(a_s, 2), np.linalg.norm(b_s, 2))
    n = a_s.shape[0]
    basis = np.zeros((n, 0))
    z = b_s
    while basis.shape[1] < n:
        z = z - basis @ (basis.T @ z)
        u, s, _ = np.linalg.svd(z, full_matrices=False)
        keep = int(np.sum(s > tol))
        if keep == 0:
            break
        basis = np.hstack([basis, u[:, :keep]])
        z = a_s @ u[:, :keep]
    return basis


def controllable_dimension(a: np.ndarray, b: np.ndarray, rel_tol: float = RANK_REL_TOL) -> int:
    """Rank of the controllability matrix, by the scaled staircase of :func:`controllable_basis`."""
    return controllable_basis(a, b, rel_tol).shape[1]


def uncontrollable_functionals(a: np.ndarray, b: np.ndarray,
                               rel_tol: float = RANK_REL_TOL) -> np.ndarray:
    """Rows v (k, 12) such that v·x̄ is not influenced by the inputs (left null space of Q_c).

    Expressed on the scaled states x̄_s = x̄ / STATE_SCALE, orthonormal rows.
    """
    basis = controllable_basis(a, b, rel_tol)
    u, _, _ = np.linalg.svd(basis, full_matrices=True)
    return u[:, basis.shape[1]:].T


def dominant_states(functionals: np.ndarray) -> list[str]:
    """The k states that weigh most in k uncontrollable functionals (e.g. ["psi", "r"])."""
    k = functionals.shape[0]
    if k == 0:
        return []
    weight = np.linalg.norm(functionals, axis=0)  # projection of each state axis on the space
    order = np.argsort(-weight, kind="stable")[:k]
    return [STATE_NAMES[i] for i in sorted(order)]


# --- Kalman decomposition (eqs (24)-(26)) ---------------------------------------------------------

def _selected_columns(prop: int) -> tuple[int, int]:
    """Indices (in the free-propeller order) of two columns of E·Q_c1 that are independent.

    The opposite propeller and the first free propeller of the other axis; for propeller 1
    these are propellers 2 and 3, columns (0, 1), as in the paper's Q_c4.
    """
    free = free_props(prop)
    other_axis = [i for i in free if i != opposite_prop(prop)]
    chosen = sorted((opposite_prop(prop), other_axis[0]))
    return free.index(chosen[0]), free.index(chosen[1])


def q_c4(vehicle: VehicleParams, eq: Equilibrium, psi_rad: float) -> np.ndarray:
    """Q_c4 (3, 2) of eq. (24): two independent columns of E(ψ*)·Q_c1 (velocity rows of A²B)."""
    q1, _ = input_blocks(vehicle, eq)
    return (e_matrix(vehicle, psi_rad) @ q1)[:, list(_selected_columns(eq.prop))]


def kalman_T(vehicle: VehicleParams, eq: Equilibrium, psi_rad: float) -> np.ndarray:
    """T(ψ*) (12, 12) of eq. (24), generalised to any stuck propeller.

    Columns: B (3), AB (3), two columns of A²B (velocity rows Q_c4), the same two of A³B
    (position rows Q_c4), e_r, e_ψ. The first ten span the controllable subspace of
    (A(ψ*), B); x̃ = T⁻¹ x̄.
    """
    q1, q2 = input_blocks(vehicle, eq)
    q4 = q_c4(vehicle, eq, psi_rad)
    t = np.zeros((12, 12))
    t[0:3, 3:6] = q2
    t[0:3, 8:10] = q4
    t[3:6, 3:6] = q1
    t[6:9, 0:3] = q1
    t[9:12, 0:3] = q2
    t[9:12, 6:8] = q4
    t[state_index["r"], 10] = 1.0  # Q_c6
    t[state_index["psi"], 11] = 1.0  # Q_c5
    return t


def uncontrollable_coefficients(vehicle: VehicleParams, eq: Equilibrium) -> tuple[float, float,
                                                                                  float]:
    """(k_w, k_p, k_q) with x̃11 = r + k_w w + k_p p + k_q q, x̃12 = ψ + k_w z + k_p φ + k_q θ.

    The last two rows of T⁻¹ (the uncontrollable coordinates, the corrected eq. (26)). They make
    the r-row of B vanish: k_w Q_c2[w] + k_p Q_c1[p] + k_q Q_c1[q] + Q_c1[r] = 0. For
    propeller 1: k_w = −m f (n2 + n4)/(2 Iz b1), k_p = f Ix (n2 − n4)/(2 Iz b1 l),
    k_q = f Iy (2 n3 + n2 + n4)/(2 Iz b1 l), with f = 1 (u4 a torque), or f = l in the
    paper's printed form (then k_w = −m l (n2 + n4)/(2 Iz b1), k_p = Ix (n2 − n4)/(2 Iz b1), ...).
    """
    q1, q2 = input_blocks(vehicle, eq)
    m = np.vstack([q2[2], q1[0], q1[1]]).T  # (3 free props) x (k_w, k_p, k_q)
    k = np.linalg.solve(m, -q1[2])
    return float(k[0]), float(k[1]), float(k[2])


def paper_printed_k_cbar(vehicle: VehicleParams, eq: Equilibrium) -> tuple[float, float, float]:
    """k_c̄1, k_c̄2, k_c̄3 exactly as printed under eq. (26) (propeller 1)."""
    iz, b1 = vehicle.inertia_z_kg_m2, eq.b1
    n2, n3, n4 = eq.n[1], eq.n[2], eq.n[3]
    return (vehicle.mass_kg * vehicle.arm_length_m * (n2 - n4) / (2 * iz * b1),
            vehicle.inertia_y_kg_m2 * (n2 + n4) / (2 * iz * b1),
            vehicle.inertia_x_kg_m2 * (2 * n3 - n2 + n4) / (2 * iz * b1))


def block_form(prop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The structure of eq. (25): (Ã_c (10, 10), B̃_c (10, 3), Ã_c̄ (2, 2)) for a stuck ``prop``.

    H (2, 3) is [[1, 0, −1], [0, 1, 0]] for propeller 1 as printed; in general the two selected
    columns are the identity and the remaining free propeller (same axis as the other-axis
    selected one) has −1 against it.
    """
    sel = _selected_columns(prop)
    free = free_props(prop)
    rem = next(k for k in range(3) if k not in sel)
    partner = next(k for k in sel if free[k] != opposite_prop(prop))
    h = np.zeros((2, 3))
    for j, k in enumerate(sel):
        h[j, k] = 1.0
    h[sel.index(partner), rem] = -1.0
    a_c = np.zeros((10, 10))
    a_c[3:6, 0:3] = np.eye(3)
    a_c[6:8, 3:6] = h
    a_c[8:10, 6:8] = np.eye(2)
    b_c = np.zeros((10, 3))
    b_c[0:3] = np.eye(3)
    a_cbar = np.array([[0.0, 0.0], [1.0, 0.0]])
    return a_c, b_c, a_cbar


def decompose(vehicle: VehicleParams, eq: Equilibrium, psi_rad: float,
              a: np.ndarray | None = None,
              b: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(T⁻¹ A T, T⁻¹ B) with T = T(ψ*); A, B default to the closed forms of eq. (23)."""
    if a is None or b is None:
        a0, b0 = jacobians_paper(vehicle, eq, psi_rad)
        a = a0 if a is None else a
        b = b0 if b is None else b
    t = kalman_T(vehicle, eq, psi_rad)
    return np.linalg.solve(t, a @ t), np.linalg.solve(t, b)


def controllable_subsystem(vehicle: VehicleParams,
                           eq: Equilibrium) -> tuple[np.ndarray, np.ndarray]:
    """(Ã_c (10, 10), B̃_c (10, 3)) of eq. (25) from the closed forms; independent of ψ*.

    Computed as the upper-left blocks of T⁻¹ A T and T⁻¹ B (at ψ* = 0; the tests check other
    ψ*). Equal to :func:`block_form` up to round-off.
    """
    a_t, b_t = decompose(vehicle, eq, 0.0)
    return a_t[:10, :10], b_t[:10]


# --- consistency with the simulator ---------------------------------------------------------------

def simulate_spin_up(vehicle: VehicleParams, prop: int, c_rad: float, omega0_rad_s: float,
                     duration_s: float, r0_rad_s: float = 0.0, physics_hz: int = 1000,
                     record_hz: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Open-loop plant (ground off) started on x* with the α* inputs; returns (t_s, r_rad_s).

    The stuck propeller holds c, the three free servos are commanded (and start) at α*, the
    motor at ω0; the vehicle starts level at 100 m with yaw rate ``r0_rad_s``. Without feedback
    r obeys Iz ṙ = u4* − k_γ r|r| (l·u4* in the paper's form) and settles to r*: from r = 0
    as r* tanh(k_γ |r*| t / Iz).
    Both arrays have shape (duration_s·record_hz + 1,).
    """
    from . import plant
    from .params import FaultSpec, SimParams

    eq = equilibrium(vehicle, prop, c_rad, omega0_rad_s)
    duration = _finite("duration_s", duration_s)
    if duration <= 0.0:
        raise ValueError(f"duration_s must be > 0, got {duration:g}")
    if physics_hz % record_hz:
        raise ValueError(f"record_hz must divide physics_hz={physics_hz}, got {record_hz}")
    sim = SimParams(physics_hz=physics_hz, control_hz=physics_hz, ground_enabled=False)
    alpha = np.array(eq.alpha_star_rad)
    state = plant.initial_state(vehicle, pos_m=(0.0, 0.0, 100.0), rates_rad_s=(0, 0, r0_rad_s),
                                pitch_rad=alpha, omega0_rad_s=eq.omega0_rad_s)
    pl = plant.Plant(vehicle, sim, state)
    pl.set_fault(FaultSpec(prop, eq.c_rad))
    pl.command(alpha, eq.omega0_rad_s)
    divider = physics_hz // record_hz
    n_rec = int(round(duration * record_hz))
    r = np.empty(n_rec + 1)
    r[0] = pl.state[12]
    for k in range(1, n_rec + 1):
        for _ in range(divider):
            pl.step()
        r[k] = pl.state[12]
    return np.arange(n_rec + 1) / record_hz, r


# --- Fig. 3 and the paper's quoted figures (paper-notes item 3) ----------------------------------

PAPER_C_DAGGER_RAD = 0.05  # §3.2, eq. (22): "c† ≈ 0.05"
PAPER_R_STAR_BOUND_RAD_S = 0.13  # §3.2 / Fig. 3: "r* within [−0.13, 0.13] rad/s"


def fig3_grid(vehicle: VehicleParams, prop: int = 1, n_c: int = 61,
              n_omega: int = 61) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(c (n_c,), ω0 (n_c, n_omega), r* (n_c, n_omega), u4* (n_c, n_omega)) over Fig. 3's domain.

    c runs over [c_min, α_sat] (eq. (17)), and for each c, ω0 over its interval (16).
    """
    cs = np.linspace(_c_lower_rad(vehicle), vehicle.pitch_limit_rad, n_c)
    ws = np.empty((n_c, n_omega))
    for k, c in enumerate(cs):
        lo, hi = omega0_interval_rad_s(vehicle, float(c))
        ws[k] = np.linspace(lo, hi, n_omega)
    u4 = np.stack([u4_star_nm(vehicle, prop, float(c), ws[k]) for k, c in enumerate(cs)])
    return cs, ws, _spin_from_u4(vehicle, u4), u4


def fig3_range(vehicle: VehicleParams, prop: int = 1) -> dict[str, float]:
    """Extremes of r* [rad/s] and u4* [N·m] over Fig. 3's domain.

    |u4*| is largest at ω_max for c = c_min and c = α_sat (u4* is monotone in c, and
    2c† − c_min = α_sat makes the two ends equal and opposite); the grid confirms it.
    """
    _, _, r, u4 = fig3_grid(vehicle, prop)
    corners = [(c, vehicle.omega_max_rad_s) for c in (_c_lower_rad(vehicle),
                                                      vehicle.pitch_limit_rad)]
    u4c = [u4_star_nm(vehicle, prop, c, w) for c, w in corners]
    u4_all = np.concatenate([u4.ravel(), u4c])
    r_all = _spin_from_u4(vehicle, u4_all)
    return {"r_star_min_rad_s": float(r_all.min()), "r_star_max_rad_s": float(r_all.max()),
            "u4_star_min_nm": float(u4_all.min()), "u4_star_max_nm": float(u4_all.max())}


def paper_hypotheses(vehicle: VehicleParams) -> list[dict]:
    """Candidate explanations of the paper's c† ≈ 0.05 rad and |r*| <= 0.13 rad/s, evaluated.

    Each entry: ``name``, ``c_dagger_rad`` and ``fig3_bound`` (the largest |plotted quantity|
    over Fig. 3's domain) that the hypothesis yields with Table 1 otherwise unchanged, and
    whether each lies within 10 % of the paper's figure. No parameter is tuned to force a
    match: the ω_max and k_γ entries show how far a parameter would have to move.
    """
    from .params import replace

    def bound_r(v: VehicleParams) -> float:
        rng = fig3_range(v)
        return max(abs(rng["r_star_min_rad_s"]), abs(rng["r_star_max_rad_s"]))

    def bound_u4(v: VehicleParams) -> float:
        rng = fig3_range(v)
        return max(abs(rng["u4_star_min_nm"]), abs(rng["u4_star_max_nm"]))

    r_ours = bound_r(vehicle)
    u4_ours = bound_u4(vehicle)
    kg = vehicle.drag_rotational_n_m_s2
    arm = vehicle.arm_length_m
    w_for_c = math.sqrt(vehicle.weight_n / (4 * vehicle.k1_force * PAPER_C_DAGGER_RAD))
    v_w = replace(vehicle, omega_max_rad_s=w_for_c)
    v_g = replace(vehicle, gravity_m_s2=9.81)
    v_rpm = replace(vehicle, omega_max_rad_s=12000 * math.pi / 30)
    cd = c_dagger_rad(vehicle)
    rows = [  # (kind, name, c†, Fig. 3 bound)
        ("as printed", "Table 1 with eqs (14), (22)", cd, r_ours),
        ("slip", "g = 9.81 m/s² instead of 10", c_dagger_rad(v_g), bound_r(v_g)),
        ("slip", "Fig. 3 plots u4* [N·m] of eq. (13) as r* (no square root, no /k_γ)",
         cd, u4_ours),
        ("slip", "Fig. 3 plots r* in rev/s", cd, r_ours / (2 * math.pi)),
        ("slip", "Fig. 3 plots r* in deg/s", cd, math.degrees(r_ours)),
        ("slip", "r* without the square root: |u4*| l / k_γ", cd, u4_ours * arm / kg),
        ("slip", "k_γ inverted: √(|u4*| k_γ / l)", cd, math.sqrt(u4_ours * kg / arm)),
        ("slip", "c† written in degrees/100 (4.57° quoted as 0.05)", math.degrees(cd) / 100,
         r_ours),
        ("slip", "ω_max = 12000 rpm = 1256.6 rad/s", c_dagger_rad(v_rpm), bound_r(v_rpm)),
        ("required change", f"ω_max that would give c† = 0.05: {w_for_c:.0f} rad/s",
         PAPER_C_DAGGER_RAD, bound_r(v_w)),
        ("required change",
         f"k_γ that would give |r*| <= 0.13: {kg * (r_ours / PAPER_R_STAR_BOUND_RAD_S) ** 2:.2f}",
         cd, PAPER_R_STAR_BOUND_RAD_S),
    ]
    out = []
    for kind, name, c_d, bound in rows:
        out.append({
            "kind": kind, "name": name, "c_dagger_rad": c_d, "fig3_bound": bound,
            "c_dagger_matches": abs(c_d / PAPER_C_DAGGER_RAD - 1.0) <= 0.1,
            "fig3_bound_matches": abs(bound / PAPER_R_STAR_BOUND_RAD_S - 1.0) <= 0.1,
        })
    return out


def paper_comparison(vehicle: VehicleParams) -> dict:
    """The paper's quoted c† and Fig. 3 bound beside ours, with the explanation judged likeliest.

    Keys: paper_c_dagger_rad, c_dagger_rad, c_dagger_deg, paper_r_star_range_rad_s (the bound
    0.13), r_star_range_rad_s and u4_star_range_nm ([min, max] over Fig. 3's domain),
    explanation (text), hypotheses (:func:`paper_hypotheses`).
    """
    cd = c_dagger_rad(vehicle)
    rng = fig3_range(vehicle)
    r_hi = max(abs(rng["r_star_min_rad_s"]), abs(rng["r_star_max_rad_s"]))
    u4_hi = max(abs(rng["u4_star_min_nm"]), abs(rng["u4_star_max_nm"]))
    w5 = omega0_zero_spin_rad_s(vehicle, math.radians(5.0))
    w10 = omega0_zero_spin_rad_s(vehicle, math.radians(10.0))
    r1 = r_star_rad_s(vehicle, 1, 0.18, 707.7)
    r2 = r_star_rad_s(vehicle, 1, 0.05, 996.9)
    text = (
        f"r*: Table 1 with eq. (14) gives |r*| up to {r_hi:.2f} rad/s over Fig. 3's domain, "
        f"not {PAPER_R_STAR_BOUND_RAD_S}. The paper's bound matches u4* of eq. (13) instead, "
        f"whose range is +-{u4_hi:.3f} N m (at omega_max, for c = c_min and c = alpha_sat): "
        "Fig. 3 most likely plots u4* under the label r* (the square root and the division by "
        "k_gamma of eq. (12) left out). No other slip tested (g = 9.81, rev/s, deg/s, only the "
        "root missing, k_gamma inverted, another omega_max) comes near. "
        f"c_dagger: eq. (22) gives mg/(4 k1 omega_max^2) = {cd:.4f} rad = "
        f"{math.degrees(cd):.2f} deg, not {PAPER_C_DAGGER_RAD} rad; g = 9.81 does not explain "
        f"it ({c_dagger_rad(_replace_g(vehicle)):.4f}). Most likely a degree/radian slip: "
        f"{math.degrees(cd):.2f} deg is about 5 deg, written 0.05 (5 deg is 0.087 rad). The "
        "experiments support this: experiment 2 (0.05 rad, 996.9 rad/s) lies within "
        f"{abs(996.9 / w5 - 1) * 100:.1f} % of the zero-spin speed of eq. (20) for c = 5 deg "
        f"({w5:.1f} rad/s), and experiment 1 (0.18 rad, 707.7 rad/s) matches it for "
        f"c = 10 deg = 0.1745 rad ({w10:.1f} rad/s): both look designed for zero spin at round "
        f"angles in degrees. As printed, ours give r* = {r1:+.3f} rad/s (experiment 1) and "
        f"{r2:+.3f} rad/s (experiment 2, where c = 0.05 < c_dagger makes zero spin unreachable)."
    )
    return {
        "paper_c_dagger_rad": PAPER_C_DAGGER_RAD,
        "c_dagger_rad": cd,
        "c_dagger_deg": math.degrees(cd),
        "paper_r_star_range_rad_s": PAPER_R_STAR_BOUND_RAD_S,
        "r_star_range_rad_s": [rng["r_star_min_rad_s"], rng["r_star_max_rad_s"]],
        "u4_star_range_nm": [rng["u4_star_min_nm"], rng["u4_star_max_nm"]],
        "explanation": text,
        "hypotheses": paper_hypotheses(vehicle),
    }


def _replace_g(vehicle: VehicleParams) -> VehicleParams:
    from .params import replace

    return replace(vehicle, gravity_m_s2=9.81)


def linear_report(vehicle: VehicleParams, eq: Equilibrium,
                  psis_rad=(0.0, 0.7, 1.9, -2.6)) -> dict:
    """Controllability of the closed forms and of the plant's Jacobian at several ψ*, in brief.

    Keys: controllability_rank (closed forms of eq. (23); min over ψ*), uncontrollable_states
    (of the closed forms), controllability_rank_plant_jacobian, plant_uncontrollable_functional
    (coefficients of the conserved combination, normalised on ψ, |coef| > 1e-6),
    yaw_rate_mode_eigenvalue_1_s (−2 k_γ |r*|/Iz, the r-mode of the plant's Jacobian),
    yaw_rate_mode_pbh_margin (smallest singular value of the scaled [A − λI, B] there; 0 means
    uncontrollable), max_rstar_term (largest entry that eq. (23) drops), max_jacobian_residual
    (max |A_num − A − rstar_terms|, the finite-difference error).
    """
    ranks_paper, ranks_num, residual, states_paper = [], [], 0.0, None
    functional = None
    margin = math.nan
    lam = -2.0 * vehicle.drag_rotational_n_m_s2 * abs(eq.r_star_rad_s) / vehicle.inertia_z_kg_m2
    for psi in psis_rad:
        a_p, b_p = jacobians_paper(vehicle, eq, psi)
        a_n, b_n = jacobians_numeric(vehicle, eq, psi)
        ranks_paper.append(controllable_dimension(a_p, b_p))
        ranks_num.append(controllable_dimension(a_n, b_n))
        residual = max(residual, float(np.abs(a_n - a_p - rstar_terms(vehicle, eq)).max()),
                       float(np.abs(b_n - b_p).max()))
        if states_paper is None:
            states_paper = dominant_states(uncontrollable_functionals(a_p, b_p))
            f = uncontrollable_functionals(a_n, b_n)
            if f.shape[0] == 1:
                v = f[0] / STATE_SCALE
                v = v / v[state_index["psi"]]
                functional = {n: float(c) for n, c in zip(STATE_NAMES, v, strict=True)
                              if abs(c) > 1e-6}
            a_s, b_s = _scaled(a_n, b_n)
            margin = float(np.linalg.svd(np.hstack([a_s - lam * np.eye(12), b_s]),
                                         compute_uv=False)[-1])
    return {
        "controllability_rank": min(ranks_paper),
        "uncontrollable_states": states_paper,
        "controllability_rank_plant_jacobian": max(ranks_num),
        "plant_uncontrollable_functional": functional,
        "yaw_rate_mode_eigenvalue_1_s": lam,
        "yaw_rate_mode_pbh_margin": margin,
        "max_rstar_term": float(np.abs(rstar_terms(vehicle, eq)).max()),
        "max_jacobian_residual": residual,
        "rank_rel_tol": RANK_REL_TOL,
    }
