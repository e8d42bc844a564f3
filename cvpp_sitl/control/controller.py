"""The onboard controller: healthy and stuck-propeller H∞ laws, setpoint shaping, ω0 choice.

Runs at the control rate on the state estimate, on arrays of N vehicles at once (N = 1 for a
single flight). It does not import python-control: the gains come in as plain numpy arrays
(:class:`ControllerGains`, computed offline by :mod:`cvpp_sitl.control.synthesis`) and the
per-update arithmetic is one compiled numba kernel (the same compiler the plant uses), with no
allocation and no scipy per update. (Only :meth:`BatchController.set_fault` in ``auto`` mode asks
analysis.py for the zero-spin ω0, once per fault.)

The law (see docs/controller.md for the derivation and the numbers)
------------------------------------------------------------------
1. **Setpoint shaping.** The raw reference (position, velocity feed-forward) drives a shaped
   reference (p_s, v_s, a_s) with bounded speed and acceleration: v_des = v_ref + e·min(k_s,
   √(2 a_max/|e|), v_max/|e|), a_s = sat(k_v (v_des − v_s), a_max), per horizontal plane and
   vertical axis. A smooth reference passes through (velocity feed-forward, no lag at constant
   speed); a 10 m step becomes a trapezoid at ``max_speed`` / ``max_accel``.
2. **Errors, valid far from hover.** Heading ψ is the twist of the attitude about world z
   (q = q_z(ψ) ⊗ q_tilt, ψ = 2 atan2(q_z, q_w), defined for every tilt below 180°); the tilt is the
   rotation vector of q_tilt, (φ_e, θ_e), equal to (φ, θ) to first order. Position and velocity
   errors (clipped in norm) and the position integral are rotated into the heading frame by −ψ:
   this is T(ψ) of eq. (26), so one constant gain serves the whole spinning trajectory. The
   tilt reference is the shaped acceleration a_s/g in the heading frame (flatness feed-forward).
3. **State feedback in force units.** v = −K x with x in :data:`FAULT_STATES` (13) or
   :data:`HEALTHY_STATES` (15): v = [ΔT, Δτx/l, Δτy/l(, Δu4)]. The healthy heading reference
   slews toward the yaw reference at ``yaw_rate_limit_rad_s`` and its rate is fed forward
   (the yaw-rate state is r minus it), so a turning heading is followed without the lag of the
   slow yaw loop. The collective part gets the
   vertical feed-forward m·a_s,z and is divided by cos(tilt) (clamped), so altitude holds while
   tilted.
4. **Allocation with priorities, no wind-up.** α = α* + G⁻¹ v / b1(ω0 measured) (yaw column
   / n = 2 b3 α* + b4): roll/pitch moments first (scaled down as a vector until every servo is
   within ±α_sat), then collective thrust (clipped to the interval all servos allow), then the
   healthy yaw moment. The trim α* is the healthy hover (all mg/(4 b1)) or u_F* of §3.1 for the
   stuck propeller (opposite propeller c, the other pair mg/(2 b1) − c, analysis.py). The
   position integrators stop while any of this clipping is active, while a servo is rate-limited
   (the estimator's servo model), while an error is clipped, and below ``airborne_altitude_m``
   (on the ground).
5. **Arming, spin-up, ω0.** Disarmed: motor 0, pitches 0. Armed on the ground: the motor ramps
   to ω0 first with zero pitch, the law takes over once ω0 is within ``spinup_fraction``. ω0 is
   fixed, or ``"auto"``: with a stuck propeller, the admissible ω0 that minimises |r*| (eq. (20)
   when c ≥ c†, analysis.omega0_min_abs_spin_rad_s), raised if needed so that the trim keeps
   ``auto_trim_margin_rad`` below α_sat; the command moves there at ``omega0_ramp_rad_s2``
   (≤ d_ω). When zero spin is reachable (c ≥ c†), ``auto`` also trims ω0 around ω0* with the
   low-passed yaw rate (:func:`auto_yaw_trim`): u4*(ω0) changes sign at ω0*, so ω0 is a slow yaw
   input, and r goes to 0 in tens of seconds instead of the hundreds quadratic drag alone needs
   near r = 0. The gains need no change when ω0 moves (force units).

6. **Lean and collective references (the stick modes).** Per vehicle, ``ref_mode`` says which
   axes follow the position reference. With ``REF_LEAN`` the horizontal position, velocity and
   integral states are zero and the tilt reference is the given lean instead of a_s/g: the same
   gain rows then act as an attitude controller (their roll/pitch block alone has closed-loop
   poles at -15.9 ± 6.6j for both laws, docs/controller.md). The lean is given on the ground
   (world frame) and turned into the heading frame by T(ψ), so with a stuck propeller "lean
   north" stays north while the body spins at r*: the paper's heading frame is what makes
   simple-mode piloting possible. With ``REF_THRUST`` the altitude states are zero and the
   collective is the given multiple of the weight (divided by cos tilt). The yaw reference works
   in every mode (healthy law only: the fault law has no yaw input). An axis that is not
   position-controlled keeps its shaped reference on the estimate and its integral frozen, so
   position control takes over again without a jump.

The fault (propeller, angle) is what the onboard side believes: given at once in the paper's
setting (``oracle``), or found in flight by the fault detector (:mod:`cvpp_sitl.control.fdi`,
``detect``). :meth:`BatchController.set_fault` switches the law of one vehicle or of all at once,
keeping the integrators (same meaning in both laws); each vehicle of a batch has its own fault,
law and ω0 target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from cvpp_sitl._kernels import njit
from cvpp_sitl.model.params import FaultSpec, VehicleParams

from .estimator import E_OMEGA0, E_ON_GROUND, E_QUAT, E_RATES, E_SERVO_LIMITED, NE

# --------------------------------------------------------------------------------------------
# Gains and their state/input conventions (shared with synthesis.py)
# --------------------------------------------------------------------------------------------

#: State of the fault law (heading frame; errors are estimate minus reference).
FAULT_STATES = ("int_x", "int_y", "int_z", "e_x", "e_y", "e_z", "v_x", "v_y", "v_z",
                "phi", "theta", "p", "q")
#: State of the healthy law: the fault state plus heading error and yaw rate.
HEALTHY_STATES = FAULT_STATES + ("psi", "r")
#: Virtual inputs: collective thrust [N], roll and pitch moments per arm length [N], yaw u4 [N·m].
HEALTHY_INPUTS = ("thrust_n", "roll_moment_n", "pitch_moment_n", "yaw_moment_n_m")


@dataclass(frozen=True)
class ControllerGains:
    """State-feedback gains in force units: v = −K x (see :mod:`cvpp_sitl.control.synthesis`)."""

    k_healthy: np.ndarray  # (4, 15)
    k_fault: np.ndarray  # (3, 13)
    gamma_healthy: float = math.nan
    gamma_fault: float = math.nan

    def __post_init__(self) -> None:
        kh = np.ascontiguousarray(self.k_healthy, dtype=float)
        kf = np.ascontiguousarray(self.k_fault, dtype=float)
        if kh.shape != (4, len(HEALTHY_STATES)) or kf.shape != (3, len(FAULT_STATES)):
            raise ValueError(
                f"gains must have shapes (4, {len(HEALTHY_STATES)}) and (3, {len(FAULT_STATES)}), "
                f"got {kh.shape} and {kf.shape}"
            )
        if not (np.all(np.isfinite(kh)) and np.all(np.isfinite(kf))):
            raise ValueError("gains must be finite")
        object.__setattr__(self, "k_healthy", kh)
        object.__setattr__(self, "k_fault", kf)

    def save(self, path) -> None:
        np.savez(path, k_healthy=self.k_healthy, k_fault=self.k_fault,
                 gamma_healthy=self.gamma_healthy, gamma_fault=self.gamma_fault)

    @classmethod
    def load(cls, path) -> ControllerGains:
        with np.load(path) as d:
            return cls(d["k_healthy"], d["k_fault"], float(d["gamma_healthy"]),
                       float(d["gamma_fault"]))


# Propeller geometry ("plus" layout, as plant.PROP_XY / PROP_YAW_SIGN): x, y per arm length.
_PROP_X = np.array([1.0, 0.0, -1.0, 0.0])
_PROP_Y = np.array([0.0, -1.0, 0.0, 1.0])
_YAW_SIGN = np.array([-1.0, 1.0, -1.0, 1.0])


def allocation_matrix(prop: int | None, b1: float, n_yaw: float = 1.0) -> np.ndarray:
    """Pitch change per virtual input: Δα (4,) = M @ v, M of shape (4, 4) healthy, (4, 3) fault.

    Healthy (``prop`` None): the exact inverse of the linearised map α → (ΔT, Δτx/l, Δτy/l,
    Δu4) at hover, with ``n_yaw`` = n = 2 b3 α* + b4 [N·m/rad]. Stuck ``prop`` (1..4): the
    inverse of the 3x3 map of the three free pitches to (ΔT, Δτx/l, Δτy/l); the stuck row is 0.
    """
    if prop is None:
        M = np.zeros((4, 4))
        M[:, 0] = 0.25 / b1
        M[:, 1] = 0.5 * _PROP_Y / b1
        M[:, 2] = -0.5 * _PROP_X / b1
        M[:, 3] = 0.25 * _YAW_SIGN / n_yaw
        return M
    free = [i for i in range(4) if i != prop - 1]
    G = np.vstack([np.ones(3), _PROP_Y[free], -_PROP_X[free]]) * b1
    M = np.zeros((4, 3))
    M[free, :] = np.linalg.inv(G)
    return M


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ControllerConfig:
    """Tuning of everything around the gains (shaping, limits, anti-windup, ω0 handling)."""

    max_speed_xy_m_s: float = 3.0  # shaped reference speed limits
    max_speed_z_m_s: float = 1.5
    max_accel_xy_m_s2: float = 1.5  # shaped reference acceleration limits
    max_accel_z_m_s2: float = 1.5
    shaping_pos_gain_1_s: float = 3.0  # k_s: position error -> correction speed
    shaping_vel_gain_1_s: float = 8.0  # k_v: speed error -> acceleration
    pos_error_limit_xy_m: float = 2.0  # the law never sees a larger position error
    pos_error_limit_z_m: float = 1.5
    vel_error_limit_xy_m_s: float = 3.0
    vel_error_limit_z_m_s: float = 2.0
    tilt_ff_limit_rad: float = 0.35  # limit of the tilt feed-forward a_s/g
    lean_limit_rad: float = 1.0  # hard limit of a lean reference (REF_LEAN; 57 deg)
    integrator_limit_m_s: float = 2.0  # |∫e dt| per axis
    airborne_altitude_m: float = 0.3  # integrators frozen below this estimated altitude
    spinup_fraction: float = 0.95  # law starts once ω0 reaches this share of its target
    cos_tilt_min: float = 0.5  # the collective is divided by max(cos tilt, this)
    yaw_rate_limit_rad_s: float = 0.3  # healthy heading reference slew
    omega0_ramp_rad_s2: float = 1000.0  # ω0 command slew (also capped by d_ω)
    healthy_omega0_rad_s: float = 707.7  # ω0 with ``auto`` while no propeller is stuck
    auto_trim_margin_rad: float = 0.05  # ``auto`` keeps the trim this far inside ±α_sat
    auto_yaw_rate_gain_1_s: float = 0.2  # ``auto`` with c >= c†: yaw-rate decay set via ω0
    auto_yaw_trim_limit_rad_s: float = 40.0  # ... within this much of the zero-spin ω0
    auto_yaw_filter_s: float = 1.0  # ... on the yaw rate low-passed with this time constant

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"controller {f.name} must be a finite number > 0, got {v!r}")
        if not self.spinup_fraction < 1.0 or not self.cos_tilt_min <= 1.0:
            raise ValueError("spinup_fraction must be < 1 and cos_tilt_min <= 1")


# Packed parameter vector of the kernel.
(C_M, C_G, C_K1, C_K3, C_K4, C_ASAT, C_VXY, C_VZ, C_AXY, C_AZ, C_KS, C_KV, C_EPXY, C_EPZ,
 C_EVXY, C_EVZ, C_TILTFF, C_INTMAX, C_AIRZ, C_SPIN, C_COSMIN, C_YAWRATE, C_WRAMP,
 C_RFILT, C_WMAX, C_LEANMAX) = range(26)
NC = 26

# Per-vehicle controller state.
S_PS = 0  # shaped position (3)
S_VS = 3  # shaped velocity (3)
S_INT = 6  # position-error integral, world frame (3)
S_YAW = 9  # heading reference (healthy law)
S_W0 = 10  # ω0 command
S_INIT = 11  # 1.0 once the shaped reference has been started from the estimate
S_RF = 12  # low-passed yaw rate for the ``auto`` ω0 trim [rad/s]
NS = 13

# Output columns.
O_PITCH = 0  # (4) pitch commands [rad]
O_W0 = 4  # ω0 command [rad/s]
O_U = 5  # (4) u1 total thrust [N], u2 = Δτy... see ControlOutput
O_ERR = 9  # (3) setpoint minus estimated position, world [m]
O_LAW = 12  # 0 healthy, 1 fault
O_PHASE = 13  # 0 disarmed, 1 spin-up, 2 flying
O_SAT = 14  # 1.0 when the allocation clipped anything
O_TILT = 15  # tilt angle [rad]
NO = 16

PHASE_DISARMED, PHASE_SPINUP, PHASE_FLYING = 0, 1, 2
LAW_HEALTHY, LAW_FAULT = 0, 1

# What the reference of one vehicle means (``ref_mode``, bit flags; 0 = position control).
REF_POSITION = 0  # horizontal and vertical: pos_ref / vel_ref, shaped
REF_LEAN = 1  # horizontal: lean_ref, the world-frame lean of the thrust axis [rad]
REF_THRUST = 2  # vertical: thrust_ref, the collective as a multiple of the weight

E_QUAT0 = E_QUAT.start
E_RATES0 = E_RATES.start
E_ONGROUND = E_ON_GROUND
E_SLIM = E_SERVO_LIMITED


def pack_config(vehicle: VehicleParams, config: ControllerConfig) -> np.ndarray:
    c = np.zeros(NC)
    c[C_M] = vehicle.mass_kg
    c[C_G] = vehicle.gravity_m_s2
    c[C_K1] = vehicle.k1_force
    c[C_K3] = vehicle.k3_torque
    c[C_K4] = vehicle.k4_torque
    c[C_ASAT] = vehicle.pitch_limit_rad
    c[C_VXY] = config.max_speed_xy_m_s
    c[C_VZ] = config.max_speed_z_m_s
    c[C_AXY] = config.max_accel_xy_m_s2
    c[C_AZ] = config.max_accel_z_m_s2
    c[C_KS] = config.shaping_pos_gain_1_s
    c[C_KV] = config.shaping_vel_gain_1_s
    c[C_EPXY] = config.pos_error_limit_xy_m
    c[C_EPZ] = config.pos_error_limit_z_m
    c[C_EVXY] = config.vel_error_limit_xy_m_s
    c[C_EVZ] = config.vel_error_limit_z_m_s
    c[C_TILTFF] = config.tilt_ff_limit_rad
    c[C_INTMAX] = config.integrator_limit_m_s
    c[C_AIRZ] = config.airborne_altitude_m
    c[C_SPIN] = config.spinup_fraction
    c[C_COSMIN] = config.cos_tilt_min
    c[C_YAWRATE] = config.yaw_rate_limit_rad_s
    c[C_WRAMP] = min(config.omega0_ramp_rad_s2, vehicle.omega_rate_limit_rad_s2)
    c[C_RFILT] = config.auto_yaw_filter_s
    c[C_WMAX] = vehicle.omega_max_rad_s
    c[C_LEANMAX] = config.lean_limit_rad
    return c


# --------------------------------------------------------------------------------------------
# The kernel
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _clip(v, lo, hi):
    return lo if v < lo else (hi if v > hi else v)


@njit(cache=True)
def _wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def _shape_axis2(pr0, pr1, vr0, vr1, s, i, vmax, amax, ks, kv, dt):
    """Shape the 2-D reference (horizontal) in place in s[i:i+2] (pos) and s[i+3:i+5] (vel)."""
    e0 = pr0 - s[i]
    e1 = pr1 - s[i + 1]
    en = math.sqrt(e0 * e0 + e1 * e1)
    g = ks
    if en > 1e-9:
        g = min(ks, math.sqrt(2.0 * amax / en), vmax / en)
    vd0 = vr0 + g * e0
    vd1 = vr1 + g * e1
    vn = math.sqrt(vd0 * vd0 + vd1 * vd1)
    if vn > vmax:
        vd0 *= vmax / vn
        vd1 *= vmax / vn
    a0 = kv * (vd0 - s[i + 3])
    a1 = kv * (vd1 - s[i + 4])
    an = math.sqrt(a0 * a0 + a1 * a1)
    if an > amax:
        a0 *= amax / an
        a1 *= amax / an
    s[i + 3] += a0 * dt
    s[i + 4] += a1 * dt
    s[i] += s[i + 3] * dt
    s[i + 1] += s[i + 4] * dt
    return a0, a1


@njit(cache=True)
def _shape_axis1(pr, vr, s, i, vmax, amax, ks, kv, dt):
    e = pr - s[i]
    en = abs(e)
    g = ks
    if en > 1e-9:
        g = min(ks, math.sqrt(2.0 * amax / en), vmax / en)
    vd = _clip(vr + g * e, -vmax, vmax)
    a = _clip(kv * (vd - s[i + 3]), -amax, amax)
    s[i + 3] += a * dt
    s[i] += s[i + 3] * dt
    return a


@njit(cache=True)
def _clip_norm2(a, b, lim):
    n = math.sqrt(a * a + b * b)
    if n > lim:
        return a * lim / n, b * lim / n, True
    return a, b, False


@njit(cache=True)
def control_kernel(est, pos_ref, vel_ref, yaw_ref, armed, hold, ref_mode, lean_ref, thrust_ref,
                   st, cfg, kh, kf, alloc_table, stuck_n, c_n, w0_target_n, w0_trim_n, dt, out,
                   x):
    """One control update for N vehicles (see the module docstring for the law).

    est (N, NE) estimates; pos_ref, vel_ref (N, 3) world [m, m/s]; yaw_ref (N,) [rad] or nan;
    armed (N,) bool; hold (N,) bool: armed but held in the spin-up phase (the pre-flight
    checks on the ground); ref_mode (N,) int REF_* flags; lean_ref (N, 2) world lean toward
    East and North [rad] (used with REF_LEAN); thrust_ref (N,) collective / weight (with
    REF_THRUST); st (N, NS) controller state (updated); cfg (NC,); kh (4, 15), kf (3, 13);
    alloc_table (5, 4, 4) unit allocations, healthy then stuck propeller 1..4 (columns scaled by
    1/b1 and, for yaw, by 1/n inside); per vehicle: stuck_n (N,) the stuck propeller's 0-based
    index or −1 (healthy law), c_n (N,) its angle [rad], w0_target_n (N,) [rad/s], w0_trim_n
    (N, 3) = (gain [rad/s per rad/s], limit [rad/s], ω0 floor [rad/s]) of the ``auto`` yaw-rate
    trim (gain 0 = off); dt [s]; out (N, NO) written; x (N, 15) scratch (the law's state).
    """
    m = cfg[C_M]
    g = cfg[C_G]
    asat = cfg[C_ASAT]
    mg = m * g
    for n in range(est.shape[0]):
        stuck = stuck_n[n]
        c_stuck = c_n[n]
        n_law = LAW_HEALTHY if stuck < 0 else LAW_FAULT
        alloc = alloc_table[stuck + 1]
        w0_target = w0_target_n[n]
        w0_trim = w0_trim_n[n]
        e = est[n]
        s = st[n]
        o = out[n]
        xv = x[n]
        qw = e[E_QUAT0]
        qx = e[E_QUAT0 + 1]
        qy = e[E_QUAT0 + 2]
        qz = e[E_QUAT0 + 3]
        psi = 2.0 * math.atan2(qz, qw)
        o[O_LAW] = float(n_law)
        o[O_SAT] = 0.0
        for j in range(3):
            o[O_ERR + j] = pos_ref[n, j] - e[j]
        if not armed[n]:
            for i in range(4):
                o[O_PITCH + i] = 0.0
                o[O_U + i] = 0.0
            if stuck >= 0:
                o[O_PITCH + stuck] = c_stuck
            o[O_W0] = 0.0
            o[O_PHASE] = PHASE_DISARMED
            o[O_TILT] = 0.0
            for j in range(3):
                s[S_PS + j] = e[j]
                s[S_VS + j] = e[3 + j]
                s[S_INT + j] = 0.0
            s[S_YAW] = psi
            s[S_W0] = e[E_OMEGA0]
            s[S_INIT] = 1.0
            continue
        if s[S_INIT] == 0.0:
            # First update, armed: start from where the vehicle is (no jump, no stored error).
            for j in range(3):
                s[S_PS + j] = e[j]
                s[S_VS + j] = e[3 + j]
                s[S_INT + j] = 0.0
            s[S_YAW] = psi
            s[S_W0] = e[E_OMEGA0]
            s[S_INIT] = 1.0
        # -- ω0 command: ramp towards the target (plus the auto yaw-rate trim when airborne).
        airborne = e[2] > cfg[C_AIRZ]
        w0t = w0_target
        if w0_trim[0] != 0.0:
            if airborne:
                s[S_RF] += (e[E_RATES0 + 2] - s[S_RF]) * min(1.0, dt / cfg[C_RFILT])
            else:
                s[S_RF] = 0.0
            trim = _clip(w0_trim[0] * s[S_RF], -w0_trim[1], w0_trim[1])
            w0t = _clip(w0_target + trim, w0_trim[2], cfg[C_WMAX])
        w0c = s[S_W0]
        step = cfg[C_WRAMP] * dt
        w0c += _clip(w0t - w0c, -step, step)
        s[S_W0] = w0c
        o[O_W0] = w0c
        w0m = e[E_OMEGA0]
        if hold[n] or (not airborne and w0m < cfg[C_SPIN] * w0_target):
            for i in range(4):
                o[O_PITCH + i] = 0.0
                o[O_U + i] = 0.0
            if stuck >= 0:
                o[O_PITCH + stuck] = c_stuck
            o[O_PHASE] = PHASE_SPINUP
            o[O_TILT] = 0.0
            for j in range(3):
                s[S_PS + j] = e[j]
                s[S_VS + j] = e[3 + j]
            s[S_YAW] = psi
            continue
        o[O_PHASE] = PHASE_FLYING
        wb = max(w0m, 0.5 * w0_target)
        b1 = cfg[C_K1] * wb * wb
        # -- setpoint shaping; an axis flown by lean or collective instead keeps its shaped
        # reference on the estimate, so that position control takes over without a jump.
        lean = (ref_mode[n] & REF_LEAN) != 0
        direct_thrust = (ref_mode[n] & REF_THRUST) != 0
        if lean:
            for j in range(2):
                s[S_PS + j] = e[j]
                s[S_VS + j] = e[3 + j]
            ax = 0.0
            ay = 0.0
        else:
            ax, ay = _shape_axis2(pos_ref[n, 0], pos_ref[n, 1], vel_ref[n, 0], vel_ref[n, 1],
                                  s, S_PS, cfg[C_VXY], cfg[C_AXY], cfg[C_KS], cfg[C_KV], dt)
        if direct_thrust:
            s[S_PS + 2] = e[2]
            s[S_VS + 2] = e[5]
            az = 0.0
        else:
            az = _shape_axis1(pos_ref[n, 2], vel_ref[n, 2], s, S_PS + 2, cfg[C_VZ], cfg[C_AZ],
                              cfg[C_KS], cfg[C_KV], dt)
        # -- errors (estimate minus shaped reference), clipped; zero on a lean / collective axis.
        ex, ey, c1 = _clip_norm2(e[0] - s[S_PS], e[1] - s[S_PS + 1], cfg[C_EPXY])
        ez = e[2] - s[S_PS + 2]
        c2 = abs(ez) > cfg[C_EPZ]
        ez = _clip(ez, -cfg[C_EPZ], cfg[C_EPZ])
        vx, vy, c3 = _clip_norm2(e[3] - s[S_VS], e[4] - s[S_VS + 1], cfg[C_EVXY])
        vz = e[5] - s[S_VS + 2]
        c4 = abs(vz) > cfg[C_EVZ]
        vz = _clip(vz, -cfg[C_EVZ], cfg[C_EVZ])
        clipped = c1 or c2 or c3 or c4
        # -- heading and tilt: q = q_z(ψ) ⊗ q_tilt.
        cz = math.cos(0.5 * psi)
        sz = math.sin(0.5 * psi)
        tw = cz * qw + sz * qz
        tx = cz * qx + sz * qy
        ty = cz * qy - sz * qx
        tn = math.sqrt(tx * tx + ty * ty)
        if tn > 1e-12:
            k = 2.0 * math.atan2(tn, tw) / tn
        else:
            k = 2.0 / tw if tw != 0.0 else 2.0
        phi_e = k * tx
        theta_e = k * ty
        cos_tilt = 1.0 - 2.0 * (qx * qx + qy * qy)
        o[O_TILT] = math.acos(_clip(cos_tilt, -1.0, 1.0))
        cp = math.cos(psi)
        sp = math.sin(psi)
        if lean:
            # The lean reference in the heading frame: T(psi) turns a lean fixed on the ground
            # into the tilt the (possibly spinning) body must hold. Forward lean is +theta,
            # leaning left is -phi (body FLU).
            lim = cfg[C_LEANMAX]
            lfwd = cp * lean_ref[n, 0] + sp * lean_ref[n, 1]
            lleft = -sp * lean_ref[n, 0] + cp * lean_ref[n, 1]
            theta_ff = _clip(lfwd, -lim, lim)
            phi_ff = _clip(-lleft, -lim, lim)
            ex = ey = vx = vy = 0.0
        else:
            # Heading-frame feed-forward of the shaped acceleration.
            ahx = cp * ax + sp * ay
            ahy = -sp * ax + cp * ay
            tlim = cfg[C_TILTFF]
            theta_ff = _clip(ahx / g, -tlim, tlim)
            phi_ff = _clip(-ahy / g, -tlim, tlim)
        if direct_thrust:
            ez = vz = 0.0
        # -- the law's state vector (FAULT_STATES / HEALTHY_STATES order).
        ix = 0.0 if lean else s[S_INT]
        iy = 0.0 if lean else s[S_INT + 1]
        xv[0] = cp * ix + sp * iy
        xv[1] = -sp * ix + cp * iy
        xv[2] = 0.0 if direct_thrust else s[S_INT + 2]
        xv[3] = cp * ex + sp * ey
        xv[4] = -sp * ex + cp * ey
        xv[5] = ez
        xv[6] = cp * vx + sp * vy
        xv[7] = -sp * vx + cp * vy
        xv[8] = vz
        xv[9] = phi_e - phi_ff
        xv[10] = theta_e - theta_ff
        xv[11] = e[E_RATES0]
        xv[12] = e[E_RATES0 + 1]
        if n_law == LAW_HEALTHY:
            yr = yaw_ref[n]
            r_ref = 0.0
            if not math.isnan(yr):
                dy = _wrap(yr - s[S_YAW])
                lim = cfg[C_YAWRATE] * dt
                step = _clip(dy, -lim, lim)
                s[S_YAW] = _wrap(s[S_YAW] + step)
                r_ref = step / dt  # the heading reference's own rate: feed-forward
            xv[13] = _wrap(psi - s[S_YAW])
            xv[14] = e[E_RATES0 + 2] - r_ref
            nxs = 15
        else:
            nxs = 13
        v0 = 0.0
        v1 = 0.0
        v2 = 0.0
        v3 = 0.0
        for j in range(nxs):
            xj = xv[j]
            if n_law == LAW_HEALTHY:
                v0 -= kh[0, j] * xj
                v1 -= kh[1, j] * xj
                v2 -= kh[2, j] * xj
                v3 -= kh[3, j] * xj
            else:
                v0 -= kf[0, j] * xj
                v1 -= kf[1, j] * xj
                v2 -= kf[2, j] * xj
        # Collective: feed-forward (or the pilot's collective), tilt compensation; deviation
        # from the trim's mg.
        if direct_thrust:
            thrust = max(thrust_ref[n], 0.0) * mg / max(cos_tilt, cfg[C_COSMIN])
        else:
            thrust = (mg + m * az + v0) / max(cos_tilt, cfg[C_COSMIN])
        if e[E_ONGROUND] > 0.5 and thrust < 0.0:
            thrust = 0.0  # resting on the ground: never push it down
        dT = thrust - mg
        # -- allocation with priorities.
        if stuck >= 0:
            a_pair = mg / (2.0 * b1) - c_stuck
        else:
            a_pair = mg / (4.0 * b1)
        n_yaw = 2.0 * cfg[C_K3] * wb * wb * a_pair + cfg[C_K4] * wb
        sat = False
        # trim and moment part
        s_att = 1.0
        for i in range(4):
            if i == stuck:
                continue
            a0 = a_pair
            if stuck >= 0 and (i - stuck) % 2 == 0:
                a0 = c_stuck  # the opposite propeller carries c (u_F*, §3.1)
            o[O_PITCH + i] = a0  # trim, for now
            d = (alloc[i, 1] * v1 + alloc[i, 2] * v2) / b1
            if d > 1e-15 and a0 + d > asat:
                s_att = min(s_att, max(0.0, (asat - a0) / d))
            elif d < -1e-15 and a0 + d < -asat:
                s_att = min(s_att, max(0.0, (-asat - a0) / d))
        if s_att < 1.0:
            sat = True
            v1 *= s_att
            v2 *= s_att
        lo = -1e300
        hi = 1e300
        for i in range(4):
            if i == stuck:
                continue
            a = o[O_PITCH + i] + (alloc[i, 1] * v1 + alloc[i, 2] * v2) / b1
            o[O_PITCH + i] = a
            gi = alloc[i, 0] / b1
            if gi > 1e-15:
                lo = max(lo, (-asat - a) / gi)
                hi = min(hi, (asat - a) / gi)
            elif gi < -1e-15:
                lo = max(lo, (asat - a) / gi)
                hi = min(hi, (-asat - a) / gi)
        if lo <= hi:
            if dT < lo or dT > hi:
                sat = True
            dT = _clip(dT, lo, hi)
        else:
            sat = True
            dT = 0.0
        for i in range(4):
            if i != stuck:
                o[O_PITCH + i] += alloc[i, 0] / b1 * dT
        if n_law == LAW_HEALTHY:
            lo = -1e300
            hi = 1e300
            for i in range(4):
                gi = alloc[i, 3] / n_yaw
                a = o[O_PITCH + i]
                if gi > 1e-15:
                    lo = max(lo, (-asat - a) / gi)
                    hi = min(hi, (asat - a) / gi)
                elif gi < -1e-15:
                    lo = max(lo, (asat - a) / gi)
                    hi = min(hi, (-asat - a) / gi)
            v3 = _clip(v3, lo, hi) if lo <= hi else 0.0
            for i in range(4):
                o[O_PITCH + i] += alloc[i, 3] / n_yaw * v3
        for i in range(4):
            o[O_PITCH + i] = _clip(o[O_PITCH + i], -asat, asat)
        if stuck >= 0:
            o[O_PITCH + stuck] = c_stuck
        o[O_U] = mg + dT
        o[O_U + 1] = v1
        o[O_U + 2] = v2
        o[O_U + 3] = v3
        if e[E_SLIM] > 0.5:
            sat = True  # a servo is rate-limited (d_α): the pitch lags its command
        o[O_SAT] = 1.0 if sat else 0.0
        # -- integrators (anti-windup: frozen while saturated, clipped or on the ground).
        # An axis flown by lean or collective keeps its integral for when position control
        # returns (the wind it learned is still there).
        if airborne and not sat and not clipped:
            imax = cfg[C_INTMAX]
            if not lean:
                s[S_INT] = _clip(s[S_INT] + ex * dt, -imax, imax)
                s[S_INT + 1] = _clip(s[S_INT + 1] + ey * dt, -imax, imax)
            if not direct_thrust:
                s[S_INT + 2] = _clip(s[S_INT + 2] + ez * dt, -imax, imax)


# --------------------------------------------------------------------------------------------
# Python API
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class ControlOutput:
    """One vehicle's controller output. The arrays are views valid until the next update.

    ``u_cmd``: u1 total thrust [N], then the roll moment Δτx/l [N], the pitch moment Δτy/l [N]
    and the yaw moment Δu4 [N·m] the law asked for (after the allocation's limits).
    """

    pitch_cmd_rad: np.ndarray  # (4,)
    omega0_cmd_rad_s: float
    law: str  # "healthy" or "fault"
    phase: str  # "disarmed", "spinup" or "flying"
    saturated: bool
    u_cmd: np.ndarray  # (4,)
    tracking_error_enu_m: np.ndarray  # (3,) setpoint minus estimated position


_PHASE_NAMES = ("disarmed", "spinup", "flying")
_LAW_NAMES = ("healthy", "fault")


def auto_omega0_rad_s(vehicle: VehicleParams, fault: FaultSpec | None,
                      config: ControllerConfig) -> float:
    """The ω0 the ``auto`` mode steers to (see the module docstring, item 5)."""
    if fault is None:
        return config.healthy_omega0_rad_s
    from cvpp_sitl.model import (
        analysis,  # closed forms; scipy only here, at fault time, not per update
    )

    c = float(fault.angle_rad)
    w = analysis.omega0_min_abs_spin_rad_s(vehicle, c)
    # Keep the trim of the free pair (mg/(2 b1) − c) at least the margin inside α_sat.
    room = vehicle.pitch_limit_rad - config.auto_trim_margin_rad + c
    if room > 0.0:
        w_floor = math.sqrt(vehicle.weight_n / (2.0 * vehicle.k1_force * room))
        w = max(w, min(w_floor, vehicle.omega_max_rad_s))
    return min(w, vehicle.omega_max_rad_s)


def auto_yaw_trim(vehicle: VehicleParams, fault: FaultSpec | None, config: ControllerConfig,
                  omega0_target_rad_s: float) -> np.ndarray:
    """(gain, limit, floor) of the ``auto`` yaw-rate trim on ω0; gain 0 when not applicable.

    With c >= c† the zero-spin ω0* exists and u4*(ω0) changes sign there, so ω0 is a (slow) yaw
    input: Δω0 = −Iz λ r / (∂u4*/∂ω0) makes the yaw rate decay at λ (beyond the paper, which
    holds ω0 fixed; paper-notes item 7). It only speeds up the decay towards r* = 0, which the
    quadratic drag alone makes very slow near r = 0.
    """
    if fault is None:
        return np.zeros(3)
    from cvpp_sitl.model import analysis

    c = float(fault.angle_rad)
    if not analysis.zero_spin_achievable(vehicle, c):
        return np.zeros(3)
    w = omega0_target_rad_s
    h = 1e-3 * w
    du4 = (analysis.u4_star_nm(vehicle, fault.prop, c, w + h)
           - analysis.u4_star_nm(vehicle, fault.prop, c, w - h)) / (2.0 * h)
    if du4 == 0.0:
        return np.zeros(3)
    gain = -vehicle.inertia_z_kg_m2 * config.auto_yaw_rate_gain_1_s / (
        vehicle.yaw_moment_factor * du4)
    room = vehicle.pitch_limit_rad - config.auto_trim_margin_rad + c
    floor = math.sqrt(vehicle.weight_n / (2.0 * vehicle.k1_force * room)) if room > 0 else 0.0
    return np.array([gain, config.auto_yaw_trim_limit_rad_s, floor])


class BatchController:
    """The onboard law for N vehicles sharing one vehicle model, gains and ω0 mode.

    ``update`` takes (N, ...) arrays and writes :attr:`out` (N, NO); see the column constants
    ``O_*``. Each vehicle has its own fault belief (:meth:`set_fault` with ``index``), law and ω0
    target. Construction compiles (or loads from numba's cache) the kernel once.
    """

    def __init__(self, vehicle: VehicleParams, gains: ControllerGains,
                 config: ControllerConfig | None = None, *, n: int = 1,
                 fault: FaultSpec | None = None, omega0: float | str = 707.7,
                 control_hz: int = 250):
        self.vehicle = vehicle
        self.gains = gains
        self.config = config or ControllerConfig()
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"number of vehicles must be a positive integer, got {n!r}")
        if not (isinstance(control_hz, int) and control_hz > 0):
            raise ValueError(f"control_hz must be a positive integer, got {control_hz!r}")
        self.n = n
        self.dt_s = 1.0 / control_hz
        self._cfg = pack_config(vehicle, self.config)
        self.state = np.zeros((n, NS))
        self.out = np.zeros((n, NO))
        self._x = np.zeros((n, 15))
        # Unit allocations: healthy, then propeller 1..4 stuck (yaw column 0).
        self._alloc = np.zeros((5, 4, 4))
        self._alloc[0] = allocation_matrix(None, 1.0, 1.0)
        for prop in range(1, 5):
            self._alloc[prop, :, :3] = allocation_matrix(prop, 1.0)
        self._ref_mode = np.zeros(n, dtype=np.int64)  # REF_POSITION for all, when not given
        self._lean_ref = np.zeros((n, 2))
        self._thrust_ref = np.ones(n)
        self._last_us: int | None = None
        # Each vehicle's fault belief (what its law assumes): stuck propeller (0-based, −1 =
        # healthy law) and angle; the ω0 target of ``auto`` was computed at angle _c_basis.
        self._stuck = np.full(n, -1, dtype=np.int64)
        self._c = np.zeros(n)
        self._c_basis = np.zeros(n)
        self._w0_target = np.zeros(n)
        self._w0_trim = np.zeros((n, 3))
        self._reset_yaw = np.zeros(n, dtype=np.bool_)
        self._reset_yaw_pending = False  # any of _reset_yaw (a flag: issue 14)
        self._no_hold = np.zeros(n, dtype=np.bool_)
        # control_kernel's arguments after the gains (changed in place only: issue 14)
        self._kernel_args = (self._alloc, self._stuck, self._c, self._w0_target, self._w0_trim)
        self.omega0_mode: float | str = "auto"
        self.set_omega0(omega0)
        self.set_fault(fault)
        self._warm_up()

    def _warm_up(self) -> None:
        """Compile (or load from numba's cache) the kernel now, not in the first update."""
        est = np.zeros((1, NE))
        est[0, E_QUAT0] = 1.0
        z3 = np.zeros((1, 3))
        control_kernel(est, z3, z3, np.zeros(1), np.ones(1, dtype=np.bool_),
                       np.zeros(1, dtype=np.bool_), np.zeros(1, dtype=np.int64),
                       np.zeros((1, 2)), np.zeros(1), np.zeros((1, NS)),
                       self._cfg, self.gains.k_healthy, self.gains.k_fault, self._alloc,
                       np.full(1, -1, dtype=np.int64), np.zeros(1), np.full(1, 700.0),
                       np.zeros((1, 3)), self.dt_s, np.zeros((1, NO)), np.zeros((1, 15)))

    # -- configuration -------------------------------------------------------------------------
    def set_omega0(self, omega0: float | str) -> None:
        """Fixed ω0 [rad/s] in (0, ω_max], or ``"auto"`` (minimise |r*| for the stuck angle)."""
        if isinstance(omega0, str):
            if omega0.strip().lower() != "auto":
                raise ValueError(f"omega0 must be a speed in rad/s or 'auto', got {omega0!r}")
            self.omega0_mode = "auto"
        else:
            w = float(omega0)
            if not (math.isfinite(w) and 0.0 < w <= self.vehicle.omega_max_rad_s):
                raise ValueError(
                    f"omega0 must lie within (0, {self.vehicle.omega_max_rad_s:g}] rad/s "
                    f"(ω_max), got {omega0!r}"
                )
            self.omega0_mode = w
        for i in range(self.n):
            self._update_target(i)

    def set_fault(self, fault: FaultSpec | None, index: int | None = None) -> None:
        """Switch vehicle ``index`` (all vehicles when None) to the stuck-propeller law for
        ``fault`` (its prop and angle; the angle is required), or back to the healthy law."""
        if fault is not None:
            if fault.angle_rad is None:
                raise ValueError(
                    "the controller needs the stuck angle: pass FaultSpec(prop, angle_rad) "
                    "(the plant resolves a fault frozen 'where it is' into an angle)"
                )
            fault.check_angle(self.vehicle)
        for i in range(self.n) if index is None else (index,):
            if fault is None:
                self._stuck[i] = -1
                self._c[i] = 0.0
                # The healthy law holds the heading the vehicle has when it takes over.
                self._reset_yaw[i] = True
                self._reset_yaw_pending = True
            else:
                self._stuck[i] = fault.prop - 1
                self._c[i] = float(fault.angle_rad)
            self._update_target(i)

    def set_beliefs(self, props: np.ndarray, angles_rad: np.ndarray,
                    retarget_rad: float = 0.005) -> None:
        """Every vehicle's belief at once (the fault detector's output): ``props`` (N,) 0 =
        healthy or the stuck propeller 1..4, ``angles_rad`` (N,) its angle. A law switches only
        where the propeller changed; a refined angle takes effect at once, and with ``auto``
        the ω0 target follows once the angle has moved by ``retarget_rad``."""
        stuck = np.asarray(props, dtype=np.int64) - 1
        for i in np.flatnonzero(stuck != self._stuck):
            p = int(stuck[i]) + 1
            self.set_fault(None if p == 0 else FaultSpec(p, float(angles_rad[i])), index=int(i))
        on = stuck >= 0
        lim = self.vehicle.pitch_limit_rad
        self._c[on] = np.clip(np.asarray(angles_rad)[on], -lim, lim)
        if self.omega0_mode == "auto":
            for i in np.flatnonzero(on & (np.abs(self._c - self._c_basis) > retarget_rad)):
                self._update_target(int(i))

    def _update_target(self, i: int) -> None:
        if not hasattr(self, "_stuck"):
            return
        self._w0_trim[i] = 0.0
        self._c_basis[i] = self._c[i]
        if self.omega0_mode == "auto":
            f = self._fault_of(i)
            self._w0_target[i] = auto_omega0_rad_s(self.vehicle, f, self.config)
            self._w0_trim[i] = auto_yaw_trim(self.vehicle, f, self.config, self._w0_target[i])
        else:
            self._w0_target[i] = float(self.omega0_mode)

    def _fault_of(self, i: int) -> FaultSpec | None:
        return None if self._stuck[i] < 0 else FaultSpec(int(self._stuck[i]) + 1,
                                                          float(self._c[i]))

    @property
    def faults(self) -> list[FaultSpec | None]:
        """Each vehicle's fault belief (what its law assumes), None = healthy law."""
        return [self._fault_of(i) for i in range(self.n)]

    @property
    def fault(self) -> FaultSpec | None:
        """Vehicle 0's fault belief (the only vehicle when N = 1): what its law assumes."""
        return self._fault_of(0)

    @property
    def omega0_target_rad_s(self) -> float:
        """Vehicle 0's ω0 target [rad/s] (:attr:`omega0_targets_rad_s` for all)."""
        return float(self._w0_target[0])

    @property
    def omega0_targets_rad_s(self) -> np.ndarray:
        return self._w0_target

    @property
    def law(self) -> str:
        return "healthy" if self.fault is None else "fault"

    # -- the loop ------------------------------------------------------------------------------
    def update(self, now_us: int, est: np.ndarray, pos_ref: np.ndarray, vel_ref: np.ndarray,
               yaw_ref: np.ndarray, armed: np.ndarray,
               hold: np.ndarray | None = None, *, ref_mode: np.ndarray | None = None,
               lean_ref: np.ndarray | None = None,
               thrust_ref: np.ndarray | None = None) -> np.ndarray:
        """One control step for all vehicles; returns :attr:`out` (N, NO), overwritten each call.

        est (N, NE) from :mod:`cvpp_sitl.control.estimator`; pos_ref, vel_ref (N, 3) world ENU [m],
        [m/s]; yaw_ref (N,) [rad], nan = hold; armed (N,) bool; hold (N,) bool (None: none)
        keeps armed vehicles in the spin-up phase (motor to ω0, pitches 0) for pre-flight checks.
        The step length is the time since the previous update (the nominal control period on the
        first), capped at 0.1 s.

        The stick modes' references (None = position control for all): ``ref_mode`` (N,) int of
        REF_* flags; with REF_LEAN the horizontal axes fly ``lean_ref`` (N, 2), the world-frame
        lean [rad] of the thrust axis toward East and North (rotated into the heading frame here,
        so that it means the same direction on the ground while the body spins); with REF_THRUST
        the collective is ``thrust_ref`` (N,) times the weight, divided by cos(tilt) (ArduCopter's
        angle boost). The yaw reference keeps its meaning in every mode.
        """
        if self._last_us is None:
            dt = self.dt_s
        else:
            dt = min(max((now_us - self._last_us) * 1e-6, 0.0), 0.1)
        self._last_us = now_us
        if self._reset_yaw_pending:
            q = est[self._reset_yaw, E_QUAT0:E_QUAT0 + 4]
            self.state[self._reset_yaw, S_YAW] = 2.0 * np.arctan2(q[:, 3], q[:, 0])
            self._reset_yaw[:] = False
            self._reset_yaw_pending = False
        if hold is None:
            hold = self._no_hold
        g = self.gains
        control_kernel(est, pos_ref, vel_ref, yaw_ref, armed, hold,
                       self._ref_mode if ref_mode is None else ref_mode,
                       self._lean_ref if lean_ref is None else lean_ref,
                       self._thrust_ref if thrust_ref is None else thrust_ref,
                       self.state, self._cfg, g.k_healthy, g.k_fault, *self._kernel_args, dt,
                       self.out, self._x)
        return self.out

    def reset(self) -> None:
        """Forget the shaped reference, integrators and timing (as after power-up)."""
        self.state[:] = 0.0
        self._last_us = None


class Controller:
    """The onboard law for one vehicle (a :class:`BatchController` with N = 1).

    >>> ctl = Controller(vehicle, gains, omega0=707.7)          # doctest: +SKIP
    >>> out = ctl.update(now_us, est, pos_ref, vel_ref, None, armed=True)  # doctest: +SKIP
    """

    def __init__(self, vehicle: VehicleParams, gains: ControllerGains,
                 config: ControllerConfig | None = None, *, fault: FaultSpec | None = None,
                 omega0: float | str = 707.7, control_hz: int = 250):
        self.batch = BatchController(vehicle, gains, config, n=1, fault=fault, omega0=omega0,
                                     control_hz=control_hz)
        self._pos = np.zeros((1, 3))
        self._vel = np.zeros((1, 3))
        self._yaw = np.full(1, math.nan)
        self._armed = np.zeros(1, dtype=np.bool_)
        self._mode = np.zeros(1, dtype=np.int64)
        self._lean = np.zeros((1, 2))
        self._thrust = np.ones(1)
        o = self.batch.out[0]
        self._views = (o[O_PITCH:O_PITCH + 4], o[O_U:O_U + 4], o[O_ERR:O_ERR + 3])

    def set_fault(self, fault: FaultSpec | None) -> None:
        self.batch.set_fault(fault)

    def set_omega0(self, omega0: float | str) -> None:
        self.batch.set_omega0(omega0)

    @property
    def fault(self) -> FaultSpec | None:
        return self.batch.fault

    @property
    def omega0_target_rad_s(self) -> float:
        return self.batch.omega0_target_rad_s

    @property
    def law(self) -> str:
        return self.batch.law

    def update(self, now_us: int, est: np.ndarray, pos_ref_enu_m, vel_ref_enu_m_s,
               yaw_ref_rad: float | None, armed: bool, *, lean_enu_rad=None,
               thrust_to_weight: float | None = None) -> ControlOutput:
        """One control step. ``est`` (NE,) or (1, NE); references world ENU; yaw None = hold.

        ``lean_enu_rad`` (2,) flies the horizontal axes by lean instead of position,
        ``thrust_to_weight`` the vertical axis by collective (see :meth:`BatchController.update`).
        """
        self._pos[0] = pos_ref_enu_m
        self._vel[0] = vel_ref_enu_m_s
        self._yaw[0] = math.nan if yaw_ref_rad is None else yaw_ref_rad
        self._armed[0] = armed
        self._mode[0] = ((0 if lean_enu_rad is None else REF_LEAN)
                         | (0 if thrust_to_weight is None else REF_THRUST))
        if lean_enu_rad is not None:
            self._lean[0] = lean_enu_rad
        if thrust_to_weight is not None:
            self._thrust[0] = thrust_to_weight
        e = est if est.ndim == 2 else est.reshape(1, NE)
        o = self.batch.update(now_us, e, self._pos, self._vel, self._yaw, self._armed,
                              ref_mode=self._mode, lean_ref=self._lean,
                              thrust_ref=self._thrust)[0]
        pitch, u, err = self._views
        return ControlOutput(pitch, float(o[O_W0]), _LAW_NAMES[int(o[O_LAW])],
                             _PHASE_NAMES[int(o[O_PHASE])], bool(o[O_SAT]), u, err)
