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
The self-spin rate follows from ṙ = 0: u4*·l = k_γ·r*·|r*| (NOTES item 2).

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
    c = _finite("stuck angle", c_rad)
    lo, hi = _c_lower_rad(vehicle), vehicle.pitch_limit_rad
    tol = _REL_TOL * hi
    if not lo - tol <= c <= hi + tol:
        raise ValueError(
            f"stuck angle must lie within [{lo:.6g}, {hi:.6g}] rad (c_min of eq. (17) to "
            f"α_sat), got {c:g}"
        )
    return min(max(c, lo), hi)


def omega0_interval_rad_s(vehicle: VehicleParams, c_rad: float) -> tuple[float, float]:
    """Admissible motor speeds for stuck angle c, eq. (16): (√(mg/(2 k1 (α_sat + c))), ω_max)."""
    c = _check_c(vehicle, c_rad)
    lo = math.sqrt(vehicle.weight_n / (2.0 * vehicle.k1_force * (vehicle.pitch_limit_rad + c)))
    return min(lo, vehicle.omega_max_rad_s), vehicle.omega_max_rad_s


def omega0_zero_spin_rad_s(vehicle: VehicleParams, c_rad: float) -> float:
    """Motor speed with r* = 0, eq. (20): √(mg/(4 k1 c)) [rad/s]; nan when c <= 0."""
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
    w = _finite("omega0", omega0_rad_s)
    lo, hi = omega0_interval_rad_s(vehicle, c)
    if not lo * (1 - _REL_TOL) <= w <= hi * (1 + _REL_TOL):
        raise ValueError(
            f"omega0 must lie within [{lo:.6g}, {hi:.6g}] rad/s for stuck angle {c:g} rad "
            f"(eq. (16)), got {w:g}"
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
    """r* = sgn(u4*) √(|u4*| l / k_γ), from u4*·l = k_γ r*|r*| (eq. (12), NOTES item 2)."""
    u4 = np.asarray(u4, dtype=float)
    kg = vehicle.drag_rotational_n_m_s2
    if kg == 0.0:
        return np.where(u4 == 0.0, 0.0, np.copysign(np.inf, u4))
    return np.sign(u4) * np.sqrt(np.abs(u4) * vehicle.arm_length_m / kg)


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
    """Self-spin rate r* [rad/s] (eqs (12)/(14) with l); vectorised over ω0 (an array in, out).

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
