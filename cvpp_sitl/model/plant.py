"""The CVPP quadcopter plant: rigid body, VPP forces, servos, central motor, stuck fault, ground.

Frames and units (docs/paper-notes.md, "Conventions"): world frame x East, y North, z Up; body
frame FLU (x forward, y left, z up); SI units, radians. "Plus" layout: propeller 1 on +x, 2 on
−y, 3 on −x, 4 on +y, so that u2 = f3 − f1 drives q and u3 = f4 − f2 drives p (eq. (3));
u4 = −τ1 + τ2 − τ3 + τ4 is the yaw moment about body +z as eq. (3) defines it (propellers 1, 3
"clockwise" in the paper's sense; which way they turn seen from above only flips the sign of r*).

The yaw balance is Iz·ṙ = u4 + (Ix − Iy)·p·q − k_γ·r·|r| with u4 = Σ ±τ_i of eq. (3) a torque
[N·m]. Eq. (2) prints l·u4 (paper-notes item 2: an extra metre, most likely copied from the roll
and pitch rows); ``VehicleParams.yaw_moment_paper_form`` selects that printed form for
reproducing the paper. With Table 1's l = 1 m both give the same numbers.

Physics per step (one fixed pipeline, as ArduPilot's SIM_Multicopter):

1. actuators: each pitch servo is a first-order lag (``servo_cutoff_hz``) towards its saturated
   command, with rate limit d_α, integrated exactly over the step; a stuck servo ignores its
   command: it keeps its angle (jam) or slews at d_α to its stuck target and stays (jam-at,
   runaway); an intermittent fault switches between stuck and free on its schedule
   (:class:`~cvpp_sitl.model.params.FaultSpec`).
   The central motor slews towards its command at most d_ω, within [0, ω_max].
2. rigid body: eqs (1)-(2) with the rigid-body gyroscopic terms I·ω̇ = τ − ω × (I·ω)
   (paper-notes item 1; the paper's sign is wrong), quadratic drag on the air-relative velocity,
   attitude as a unit quaternion, integrated by classic RK4 with the actuator outputs interpolated
   linearly across the step.
3. ground contact (optional): the ground is z = 0. The vehicle never sinks below it, and Coulomb
   friction removes up to μ·N·dt/m of horizontal speed (and the matching yaw rate), so it rests
   exactly, without jitter, and slides no further than friction allows. A tilted vehicle is not
   snapped level: while it touches the ground the landing gear exerts a moment on it, a stiff
   critically damped spring on the tilt (natural frequency ``GEAR_OMEGA_RAD_S``) bounded by what
   the normal force N can give at the feet (N·l), inside the rigid-body derivative, so it rocks
   onto its feet in a fraction of a second, and a vehicle pushed harder than N·l tips over.
   A touchdown faster than ``crash_speed_m_s`` vertically or ``crash_horizontal_speed_m_s``
   horizontally, or tilted beyond ``crash_tilt_rad`` (also later, tipping over on the ground), is
   a crash: the state freezes there and ``CRASHED`` latches, so a bad flight cannot be mistaken
   for a landing.

The state of one vehicle is a float64 vector of ``NX`` entries (slices below). The inputs are a
vector of ``NU`` entries. The numeric kernels are compiled with numba: the scalar step and the
batch step run the same compiled function per vehicle, so they agree bit for bit.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace

import numpy as np

from cvpp_sitl._kernels import njit, numba  # numba: imported when a batch needs threads

from .params import FaultSpec, SimParams, VehicleParams

# --- state vector layout -------------------------------------------------------------------
POS = slice(0, 3)  # position, world [m]
VEL = slice(3, 6)  # velocity, world [m/s]
QUAT = slice(6, 10)  # attitude quaternion (w, x, y, z), body FLU -> world
RATES = slice(10, 13)  # body rates p, q, r [rad/s]
PITCH = slice(13, 17)  # actual pitch angles α1..α4 [rad]
OMEGA0 = 17  # central motor speed ω0 [rad/s]
ON_GROUND = 18  # 1.0 while resting on the ground, else 0.0 (an output, not a dynamic state)
CRASHED = 19  # 1.0 once the vehicle hit the ground too hard or too tilted (latched)
NX = 20

# --- input vector layout -------------------------------------------------------------------
U_PITCH_CMD = slice(0, 4)  # commanded pitch angles [rad]
U_OMEGA0_CMD = 4  # commanded motor speed [rad/s]
U_WIND = slice(5, 8)  # wind velocity, world [m/s]
U_FORCE = slice(8, 11)  # external force, world [N]
U_TORQUE = slice(11, 14)  # external torque, body [N·m]
U_STUCK = 14  # stuck propeller index 0..3, or −1 for none
U_STUCK_TARGET = 15  # the stuck servo slews at d_α to this angle [rad]; nan = holds where it is
NU = 16

# --- packed vehicle parameters (order of _PARAM_FIELDS) --------------------------------------
_PARAM_FIELDS = (
    "mass_kg", "gravity_m_s2", "inertia_x_kg_m2", "inertia_y_kg_m2", "inertia_z_kg_m2",
    "arm_length_m", "k1_force", "k2_torque", "k3_torque", "k4_torque", "pitch_limit_rad",
    "pitch_rate_limit_rad_s", "omega_max_rad_s", "omega_rate_limit_rad_s2",
    "drag_linear_n_s2_m2", "drag_rotational_n_m_s2", "servo_cutoff_hz", "ground_friction",
    "crash_speed_m_s", "crash_tilt_rad", "crash_horizontal_speed_m_s",
)
(P_M, P_G, P_IX, P_IY, P_IZ, P_L, P_K1, P_K2, P_K3, P_K4, P_ASAT, P_DA, P_WMAX, P_DW,
 P_KB, P_KG, P_FC, P_MU, P_CRASH_V, P_CRASH_TILT, P_CRASH_VH) = range(len(_PARAM_FIELDS))
P_GROUND = len(_PARAM_FIELDS)  # 1.0 = ground contact on
P_YAWF = P_GROUND + 1  # VehicleParams.yaw_moment_factor: 1, or l in the paper's form
NP = P_YAWF + 1
NWORK = 77  # scratch floats per step (actuators and RK4 stages)

# Landing gear on the ground: the tilt spring's natural frequency [rad/s] (critically damped).
GEAR_OMEGA_RAD_S = 25.0

# Propeller geometry as data ("plus" layout): position (x, y) in the body frame per unit arm
# length, and the sign with which its reaction torque enters u4.
PROP_XY = np.array([[1.0, 0.0], [0.0, -1.0], [-1.0, 0.0], [0.0, 1.0]])
PROP_YAW_SIGN = np.array([-1.0, 1.0, -1.0, 1.0])


def pack_params(vehicle: VehicleParams, sim: SimParams | None = None) -> np.ndarray:
    """Pack the vehicle (and the ground switch) into the kernel's parameter vector, shape (NP,)."""
    ground = True if sim is None else sim.ground_enabled
    values = [float(getattr(vehicle, name)) for name in _PARAM_FIELDS]
    return np.array([*values, 1.0 if ground else 0.0, vehicle.yaw_moment_factor])


@njit(cache=True, fastmath=False)
def _rigid_derivative(x, alpha, omega0, u, p, out):
    """Derivative of the 13 rigid-body states x = (pos, vel, quat, rates) into ``out``.

    ``alpha`` (4,) actual pitch angles [rad] and ``omega0`` [rad/s] are the actuator outputs.
    """
    m = p[P_M]
    ix = p[P_IX]
    iy = p[P_IY]
    iz = p[P_IZ]
    arm = p[P_L]
    w2 = omega0 * omega0
    b1 = p[P_K1] * w2  # eq. (5)
    b3 = p[P_K3] * w2
    b4 = p[P_K4] * omega0
    f1 = b1 * alpha[0]
    f2 = b1 * alpha[1]
    f3 = b1 * alpha[2]
    f4 = b1 * alpha[3]
    # eq. (5): τi = b2 + b3 αi² + b4 αi; the b2 terms cancel in u4 (paper-notes item 4).
    t1 = b3 * alpha[0] * alpha[0] + b4 * alpha[0]
    t2 = b3 * alpha[1] * alpha[1] + b4 * alpha[1]
    t3 = b3 * alpha[2] * alpha[2] + b4 * alpha[2]
    t4 = b3 * alpha[3] * alpha[3] + b4 * alpha[3]
    u1 = f1 + f2 + f3 + f4  # eq. (3)
    u2 = f3 - f1
    u3 = f4 - f2
    u4 = -t1 + t2 - t3 + t4

    qw = x[6]
    qx = x[7]
    qy = x[8]
    qz = x[9]
    # Third column of the body-to-world rotation: thrust direction in the world frame.
    r13 = 2.0 * (qx * qz + qw * qy)
    r23 = 2.0 * (qy * qz - qw * qx)
    r33 = 1.0 - 2.0 * (qx * qx + qy * qy)

    kb = p[P_KB]
    ax = x[3] - u[5]
    ay = x[4] - u[6]
    az = x[5] - u[7]
    out[0] = x[3]
    out[1] = x[4]
    out[2] = x[5]
    out[3] = (r13 * u1 - kb * ax * abs(ax) + u[8]) / m  # eq. (1)
    out[4] = (r23 * u1 - kb * ay * abs(ay) + u[9]) / m
    out[5] = (r33 * u1 - kb * az * abs(az) + u[10]) / m - p[P_G]

    pr = x[10]
    qr = x[11]
    rr = x[12]
    out[6] = 0.5 * (-qx * pr - qy * qr - qz * rr)  # q̇ = ½ q ⊗ (0, ω)
    out[7] = 0.5 * (qw * pr + qy * rr - qz * qr)
    out[8] = 0.5 * (qw * qr + qz * pr - qx * rr)
    out[9] = 0.5 * (qw * rr + qx * qr - qy * pr)

    kg = p[P_KG]
    # Landing gear (module docstring, item 3): on the ground, a damped spring on the tilt, at most
    # what the normal force gives at the feet (N·l).
    gx = 0.0
    gy = 0.0
    if p[P_GROUND] > 0.0 and x[2] <= 0.0:
        normal = m * p[P_G] - r33 * u1 - u[10]
        if normal > 0.0:
            r31 = 2.0 * (qx * qz - qw * qy)  # world up in the body frame: (r31, r32, r33)
            r32 = 2.0 * (qy * qz + qw * qx)
            w2n = GEAR_OMEGA_RAD_S * GEAR_OMEGA_RAD_S
            gx = -ix * (w2n * r32 + 2.0 * GEAR_OMEGA_RAD_S * pr)
            gy = iy * (w2n * r31 - 2.0 * GEAR_OMEGA_RAD_S * qr)
            gn = math.sqrt(gx * gx + gy * gy)
            cap = normal * arm
            if gn > cap:
                gx *= cap / gn
                gy *= cap / gn
    # eq. (2) with rigid-body gyroscopic terms (paper-notes item 1), k_γ for k_y and u4 a torque
    # (item 2; P_YAWF = l restores the paper's printed l·u4).
    out[10] = ((iy - iz) * qr * rr + arm * u3 - kg * pr * abs(pr) + u[11] + gx) / ix
    out[11] = ((iz - ix) * rr * pr + arm * u2 - kg * qr * abs(qr) + u[12] + gy) / iy
    out[12] = ((ix - iy) * pr * qr + p[P_YAWF] * u4 - kg * rr * abs(rr) + u[13]) / iz


@njit(cache=True)
def _clip(v, lo, hi):
    return lo if v < lo else (hi if v > hi else v)


@njit(cache=True)
def _step_one(s, u, p, dt, out, work):
    """Advance one vehicle's state ``s`` (NX,) by ``dt`` seconds under inputs ``u`` (NU,).

    ``work`` is scratch space of ``NWORK`` floats (kept by the caller so the step allocates
    nothing). A crashed vehicle is a wreck: its state no longer changes.
    """
    if s[CRASHED] > 0.5:
        for j in range(NX):
            out[j] = s[j]
        return
    # 1. actuators, exact over the step (lag), then the rate limit on the step's change.
    asat = p[P_ASAT]
    da_max = p[P_DA] * dt
    fc = p[P_FC]
    decay = math.exp(-2.0 * math.pi * fc * dt) if fc > 0.0 else 0.0
    stuck = int(u[U_STUCK])
    a0 = work[0:4]
    a1 = work[4:8]
    for i in range(4):
        a0[i] = s[13 + i]
        if i == stuck:
            tgt = u[U_STUCK_TARGET]
            if tgt != tgt:  # nan: jammed where it is
                a1[i] = a0[i]
            else:  # jam-at / runaway: at the rate limit to the target, then held there
                a1[i] = a0[i] + _clip(_clip(tgt, -asat, asat) - a0[i], -da_max, da_max)
            continue
        target = _clip(u[i], -asat, asat)
        lagged = target + (a0[i] - target) * decay
        a1[i] = a0[i] + _clip(lagged - a0[i], -da_max, da_max)
    w0 = s[OMEGA0]
    w_target = _clip(u[U_OMEGA0_CMD], 0.0, p[P_WMAX])
    w1 = w0 + _clip(w_target - w0, -p[P_DW] * dt, p[P_DW] * dt)

    # 2. rigid body, RK4 with the actuator outputs interpolated across the step.
    x = s[:13]
    amid = work[8:12]
    k1 = work[12:25]
    k2 = work[25:38]
    k3 = work[38:51]
    k4 = work[51:64]
    xt = work[64:77]
    for i in range(4):
        amid[i] = 0.5 * (a0[i] + a1[i])
    wmid = 0.5 * (w0 + w1)
    _rigid_derivative(x, a0, w0, u, p, k1)
    for j in range(13):
        xt[j] = x[j] + 0.5 * dt * k1[j]
    _rigid_derivative(xt, amid, wmid, u, p, k2)
    for j in range(13):
        xt[j] = x[j] + 0.5 * dt * k2[j]
    _rigid_derivative(xt, amid, wmid, u, p, k3)
    for j in range(13):
        xt[j] = x[j] + dt * k3[j]
    _rigid_derivative(xt, a1, w1, u, p, k4)
    for j in range(13):
        out[j] = x[j] + dt / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    qn = math.sqrt(out[6] ** 2 + out[7] ** 2 + out[8] ** 2 + out[9] ** 2)
    for j in range(6, 10):
        out[j] /= qn
    for i in range(4):
        out[13 + i] = a1[i]
    out[OMEGA0] = w1
    out[ON_GROUND] = 0.0
    out[CRASHED] = 0.0

    # 3. ground contact.
    if p[P_GROUND] > 0.0 and out[2] <= 0.0:
        _ground_contact(out, a1, w1, u, p, dt)


@njit(cache=True)
def _ground_contact(out, alpha, omega0, u, p, dt):
    """Keep the state on or above the ground z = 0, with Coulomb friction (module docstring).

    A touchdown faster than ``crash_speed_m_s`` (vertical) or ``crash_horizontal_speed_m_s``, or
    tilted beyond ``crash_tilt_rad`` (also tipping over later), is a crash: the state freezes
    where it hit (CRASHED latches; the vehicle does not fly again). The tilt is left to the
    landing gear's moment in the derivative: nothing here levels the vehicle.
    """
    cos_tilt = 1.0 - 2.0 * (out[7] * out[7] + out[8] * out[8])  # body z against world z
    speed_h = math.sqrt(out[3] * out[3] + out[4] * out[4])
    if (out[5] < -p[P_CRASH_V] or speed_h > p[P_CRASH_VH]
            or cos_tilt < math.cos(p[P_CRASH_TILT])):
        out[2] = 0.0
        for j in range(3, 6):
            out[j] = 0.0
        for j in range(10, 13):
            out[j] = 0.0
        out[ON_GROUND] = 1.0
        out[CRASHED] = 1.0
        return
    out[2] = 0.0
    if out[5] < 0.0:
        out[5] = 0.0
    # Normal force: the weight the thrust's vertical part does not carry.
    b1 = p[P_K1] * omega0 * omega0
    thrust = b1 * (alpha[0] + alpha[1] + alpha[2] + alpha[3]) * cos_tilt + u[10]
    normal = p[P_M] * p[P_G] - thrust
    if normal <= 0.0:
        return  # thrust carries the weight: lifting off, no friction
    out[ON_GROUND] = 1.0
    dv = p[P_MU] * normal / p[P_M] * dt  # speed friction can take out this step
    speed = math.sqrt(out[3] ** 2 + out[4] ** 2)
    if speed <= dv:
        out[3] = 0.0
        out[4] = 0.0
    else:
        out[3] -= dv * out[3] / speed
        out[4] -= dv * out[4] / speed
    # Yaw: friction at the feet (arm length from the centre) opposes the yaw rate.
    dr = p[P_MU] * normal * p[P_L] / p[P_IZ] * dt
    if abs(out[12]) <= dr:
        out[12] = 0.0
    else:
        out[12] -= math.copysign(dr, out[12])


@njit(cache=True)
def step_kernel(s, u, p, dt, out, work):
    """Scalar step: one vehicle, ``s`` and ``out`` of shape (NX,), ``u`` of shape (NU,)."""
    _step_one(s, u, p, dt, out, work)


@njit(cache=True)
def step_batch_kernel(states, inputs, p, dt, out, work):
    """Batch step: N vehicles, ``states``/``out`` (N, NX), ``inputs`` (N, NU), params (N, NP)
    (one row per vehicle: the plants may differ, e.g. Monte Carlo draws of model mismatch)."""
    for n in range(states.shape[0]):
        _step_one(states[n], inputs[n], p[n], dt, out[n], work)


@njit(cache=True, parallel=True)
def step_batch_parallel_kernel(states, inputs, p, dt, out, work):
    """:func:`step_batch_kernel` with the vehicles shared among numba's threads (issue 14):
    ``work`` (N, NWORK), a scratch row per vehicle. Each vehicle's arithmetic is the scalar
    step's, so the results are the same bit for bit."""
    for n in numba.prange(states.shape[0]):
        _step_one(states[n], inputs[n], p[n], dt, out[n], work[n])


# --- structure of arrays: a block of LANES vehicles, for the fused batch loop (issue 14) ----
#: vehicles per block of the structure-of-arrays step: a compile-time constant, so that every
#: state variable's row of the block lies at a known offset and LLVM vectorises the lanes
LANES = 32


@njit(cache=True, error_model="numpy", inline="always")
def _lane_derivative(x, alpha, omega0, c, ext):
    """:func:`_rigid_derivative` in free air (no ground), on tuples: x the 13 rigid states,
    alpha the 4 pitches, c = (m, Ix, Iy, Iz, l, k1, k3, k4, k_β, k_γ, g, yaw factor), ext =
    (wind, force, torque); the same arithmetic in the same order, so the same bits (the landing
    gear's moments gx = gy = 0.0 are added as there: x + 0.0 is not x when x is −0.0). Inlined
    (numba's IR), so the lanes' loop has no call in it and vectorises."""
    x0, x1, x2, x3, x4, x5, qw, qx, qy, qz, pr, qr, rr = x
    a0, a1, a2, a3 = alpha
    m, ix, iy, iz, arm, k1, k3, k4, kb, kg, g, yawf = c
    w0, w1, w2, f0, f1, f2, t0, t1, t2 = ext
    gx = 0.0
    gy = 0.0
    w2o = omega0 * omega0
    b1 = k1 * w2o  # eq. (5)
    b3 = k3 * w2o
    b4 = k4 * omega0
    fa = b1 * a0
    fb = b1 * a1
    fc = b1 * a2
    fd = b1 * a3
    ta = b3 * a0 * a0 + b4 * a0
    tb = b3 * a1 * a1 + b4 * a1
    tc = b3 * a2 * a2 + b4 * a2
    td = b3 * a3 * a3 + b4 * a3
    u1 = fa + fb + fc + fd  # eq. (3)
    u2 = fc - fa
    u3 = fd - fb
    u4 = -ta + tb - tc + td
    r13 = 2.0 * (qx * qz + qw * qy)
    r23 = 2.0 * (qy * qz - qw * qx)
    r33 = 1.0 - 2.0 * (qx * qx + qy * qy)
    ax = x3 - w0
    ay = x4 - w1
    az = x5 - w2
    d3 = (r13 * u1 - kb * ax * abs(ax) + f0) / m  # eq. (1)
    d4 = (r23 * u1 - kb * ay * abs(ay) + f1) / m
    d5 = (r33 * u1 - kb * az * abs(az) + f2) / m - g
    d6 = 0.5 * (-qx * pr - qy * qr - qz * rr)  # q̇ = ½ q ⊗ (0, ω)
    d7 = 0.5 * (qw * pr + qy * rr - qz * qr)
    d8 = 0.5 * (qw * qr + qz * pr - qx * rr)
    d9 = 0.5 * (qw * rr + qx * qr - qy * pr)
    d10 = ((iy - iz) * qr * rr + arm * u3 - kg * pr * abs(pr) + t0 + gx) / ix  # eq. (2)
    d11 = ((iz - ix) * rr * pr + arm * u2 - kg * qr * abs(qr) + t1 + gy) / iy
    d12 = ((ix - iy) * pr * qr + yawf * u4 - kg * rr * abs(rr) + t2) / iz
    return x3, x4, x5, d3, d4, d5, d6, d7, d8, d9, d10, d11, d12


@njit(cache=True)
def lane_decay(p, dt, decay):
    """The servo lag's decay over ``dt`` per lane (as :func:`_step_one` computes it), from the
    lanes' parameters ``p`` (NP * LANES,) into ``decay`` (LANES,)."""
    for j in range(LANES):
        fc = p[P_FC * LANES + j]
        decay[j] = math.exp(-2.0 * math.pi * fc * dt) if fc > 0.0 else 0.0


@njit(cache=True, error_model="numpy")
def step_lanes_kernel(s, u, p, decay, dt, out):
    """One physics step of LANES vehicles in free air, structure of arrays: ``s``/``out``
    (NX * LANES,), ``u`` (NU * LANES,), ``p`` (NP * LANES,), entry [k * LANES + j] the k-th
    state (input, parameter) of lane j; ``decay`` from :func:`lane_decay`.

    The arithmetic of :func:`_step_one` lane by lane, in the same order (bit for bit the same
    results, tests/test_batch_loop.py), without the ground (the caller steps a block with the
    ground on by :func:`_step_one`): the branches are selects, so the lanes vectorise. A
    crashed lane keeps its state.
    """
    L = LANES
    for j in range(L):
        asat = p[P_ASAT * L + j]
        da_max = p[P_DA * L + j] * dt
        dec = decay[j]
        stuck = int(u[U_STUCK * L + j])
        tgt = u[U_STUCK_TARGET * L + j]
        a00 = s[13 * L + j]
        a01 = s[14 * L + j]
        a02 = s[15 * L + j]
        a03 = s[16 * L + j]
        # 1. actuators (as _step_one): the stuck servo holds or slews to its target
        held = tgt != tgt
        ts = _clip(tgt, -asat, asat)
        c0 = _clip(u[0 * L + j], -asat, asat)
        c1 = _clip(u[1 * L + j], -asat, asat)
        c2 = _clip(u[2 * L + j], -asat, asat)
        c3 = _clip(u[3 * L + j], -asat, asat)
        f0 = a00 + _clip(c0 + (a00 - c0) * dec - a00, -da_max, da_max)
        f1 = a01 + _clip(c1 + (a01 - c1) * dec - a01, -da_max, da_max)
        f2 = a02 + _clip(c2 + (a02 - c2) * dec - a02, -da_max, da_max)
        f3 = a03 + _clip(c3 + (a03 - c3) * dec - a03, -da_max, da_max)
        h0 = a00 if held else a00 + _clip(ts - a00, -da_max, da_max)
        h1 = a01 if held else a01 + _clip(ts - a01, -da_max, da_max)
        h2 = a02 if held else a02 + _clip(ts - a02, -da_max, da_max)
        h3 = a03 if held else a03 + _clip(ts - a03, -da_max, da_max)
        a10 = h0 if stuck == 0 else f0
        a11 = h1 if stuck == 1 else f1
        a12 = h2 if stuck == 2 else f2
        a13 = h3 if stuck == 3 else f3
        w0 = s[OMEGA0 * L + j]
        w_target = _clip(u[U_OMEGA0_CMD * L + j], 0.0, p[P_WMAX * L + j])
        w1 = w0 + _clip(w_target - w0, -p[P_DW * L + j] * dt, p[P_DW * L + j] * dt)
        # 2. rigid body, RK4 with the actuator outputs interpolated across the step
        m = p[P_M * L + j]
        ix = p[P_IX * L + j]
        iy = p[P_IY * L + j]
        iz = p[P_IZ * L + j]
        arm = p[P_L * L + j]
        k1c = p[P_K1 * L + j]
        k3c = p[P_K3 * L + j]
        k4c = p[P_K4 * L + j]
        kb = p[P_KB * L + j]
        kg = p[P_KG * L + j]
        g = p[P_G * L + j]
        yawf = p[P_YAWF * L + j]
        uw0 = u[5 * L + j]
        uw1 = u[6 * L + j]
        uw2 = u[7 * L + j]
        uf0 = u[8 * L + j]
        uf1 = u[9 * L + j]
        uf2 = u[10 * L + j]
        ut0 = u[11 * L + j]
        ut1 = u[12 * L + j]
        ut2 = u[13 * L + j]
        m0 = 0.5 * (a00 + a10)
        m1 = 0.5 * (a01 + a11)
        m2 = 0.5 * (a02 + a12)
        m3 = 0.5 * (a03 + a13)
        wmid = 0.5 * (w0 + w1)
        x0 = s[0 * L + j]
        x1 = s[1 * L + j]
        x2 = s[2 * L + j]
        x3 = s[3 * L + j]
        x4 = s[4 * L + j]
        x5 = s[5 * L + j]
        x6 = s[6 * L + j]
        x7 = s[7 * L + j]
        x8 = s[8 * L + j]
        x9 = s[9 * L + j]
        x10 = s[10 * L + j]
        x11 = s[11 * L + j]
        x12 = s[12 * L + j]
        c = (m, ix, iy, iz, arm, k1c, k3c, k4c, kb, kg, g, yawf)
        ext = (uw0, uw1, uw2, uf0, uf1, uf2, ut0, ut1, ut2)
        (k1_0, k1_1, k1_2, k1_3, k1_4, k1_5, k1_6, k1_7, k1_8, k1_9, k1_10, k1_11,
         k1_12) = _lane_derivative((x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12),
                                   (a00, a01, a02, a03), w0, c, ext)
        hd = 0.5 * dt
        (k2_0, k2_1, k2_2, k2_3, k2_4, k2_5, k2_6, k2_7, k2_8, k2_9, k2_10, k2_11,
         k2_12) = _lane_derivative(
            (x0 + hd * k1_0, x1 + hd * k1_1, x2 + hd * k1_2, x3 + hd * k1_3, x4 + hd * k1_4,
             x5 + hd * k1_5, x6 + hd * k1_6, x7 + hd * k1_7, x8 + hd * k1_8, x9 + hd * k1_9,
             x10 + hd * k1_10, x11 + hd * k1_11, x12 + hd * k1_12),
            (m0, m1, m2, m3), wmid, c, ext)
        (k3_0, k3_1, k3_2, k3_3, k3_4, k3_5, k3_6, k3_7, k3_8, k3_9, k3_10, k3_11,
         k3_12) = _lane_derivative(
            (x0 + hd * k2_0, x1 + hd * k2_1, x2 + hd * k2_2, x3 + hd * k2_3, x4 + hd * k2_4,
             x5 + hd * k2_5, x6 + hd * k2_6, x7 + hd * k2_7, x8 + hd * k2_8, x9 + hd * k2_9,
             x10 + hd * k2_10, x11 + hd * k2_11, x12 + hd * k2_12),
            (m0, m1, m2, m3), wmid, c, ext)
        (k4_0, k4_1, k4_2, k4_3, k4_4, k4_5, k4_6, k4_7, k4_8, k4_9, k4_10, k4_11,
         k4_12) = _lane_derivative(
            (x0 + dt * k3_0, x1 + dt * k3_1, x2 + dt * k3_2, x3 + dt * k3_3, x4 + dt * k3_4,
             x5 + dt * k3_5, x6 + dt * k3_6, x7 + dt * k3_7, x8 + dt * k3_8, x9 + dt * k3_9,
             x10 + dt * k3_10, x11 + dt * k3_11, x12 + dt * k3_12),
            (a10, a11, a12, a13), w1, c, ext)
        h6 = dt / 6.0
        y0 = x0 + h6 * (k1_0 + 2.0 * k2_0 + 2.0 * k3_0 + k4_0)
        y1 = x1 + h6 * (k1_1 + 2.0 * k2_1 + 2.0 * k3_1 + k4_1)
        y2 = x2 + h6 * (k1_2 + 2.0 * k2_2 + 2.0 * k3_2 + k4_2)
        y3 = x3 + h6 * (k1_3 + 2.0 * k2_3 + 2.0 * k3_3 + k4_3)
        y4 = x4 + h6 * (k1_4 + 2.0 * k2_4 + 2.0 * k3_4 + k4_4)
        y5 = x5 + h6 * (k1_5 + 2.0 * k2_5 + 2.0 * k3_5 + k4_5)
        y6 = x6 + h6 * (k1_6 + 2.0 * k2_6 + 2.0 * k3_6 + k4_6)
        y7 = x7 + h6 * (k1_7 + 2.0 * k2_7 + 2.0 * k3_7 + k4_7)
        y8 = x8 + h6 * (k1_8 + 2.0 * k2_8 + 2.0 * k3_8 + k4_8)
        y9 = x9 + h6 * (k1_9 + 2.0 * k2_9 + 2.0 * k3_9 + k4_9)
        y10 = x10 + h6 * (k1_10 + 2.0 * k2_10 + 2.0 * k3_10 + k4_10)
        y11 = x11 + h6 * (k1_11 + 2.0 * k2_11 + 2.0 * k3_11 + k4_11)
        y12 = x12 + h6 * (k1_12 + 2.0 * k2_12 + 2.0 * k3_12 + k4_12)
        qn = math.sqrt(y6 ** 2 + y7 ** 2 + y8 ** 2 + y9 ** 2)
        y6 /= qn
        y7 /= qn
        y8 /= qn
        y9 /= qn
        wreck = s[CRASHED * L + j] > 0.5  # a wreck keeps its state
        out[0 * L + j] = x0 if wreck else y0
        out[1 * L + j] = x1 if wreck else y1
        out[2 * L + j] = x2 if wreck else y2
        out[3 * L + j] = x3 if wreck else y3
        out[4 * L + j] = x4 if wreck else y4
        out[5 * L + j] = x5 if wreck else y5
        out[6 * L + j] = x6 if wreck else y6
        out[7 * L + j] = x7 if wreck else y7
        out[8 * L + j] = x8 if wreck else y8
        out[9 * L + j] = x9 if wreck else y9
        out[10 * L + j] = x10 if wreck else y10
        out[11 * L + j] = x11 if wreck else y11
        out[12 * L + j] = x12 if wreck else y12
        out[13 * L + j] = a00 if wreck else a10
        out[14 * L + j] = a01 if wreck else a11
        out[15 * L + j] = a02 if wreck else a12
        out[16 * L + j] = a03 if wreck else a13
        out[OMEGA0 * L + j] = w0 if wreck else w1
        out[ON_GROUND * L + j] = s[ON_GROUND * L + j] if wreck else 0.0
        out[CRASHED * L + j] = s[CRASHED * L + j] if wreck else 0.0


#: from this many vehicles on, BatchPlant steps them with the parallel kernel
PARALLEL_MIN_VEHICLES = 64


def batch_threads() -> int:
    """Threads of the parallel batch kernel: ``$CVPP_SITL_THREADS``, default 1.

    The kernel compiled for prange is about 3x faster than the serial loop even on one thread
    (measured by ``cvpp-sitl bench``). More threads help on an idle machine only: each physics
    step is a parallel region of well under a millisecond, and when other processes load the
    cores every region waits for a descheduled thread (2 threads at load 7 on 2 cores ran the
    closed-loop batch 15x slower than 1), so they are asked for, not assumed."""
    try:
        n = int(os.environ.get("CVPP_SITL_THREADS", "1"))
    except ValueError:
        n = 1
    return max(1, min(n, numba.config.NUMBA_NUM_THREADS))


@njit(cache=True)
def rigid_derivative(x, alpha, omega0, u, p):
    """Derivative of the 13 rigid states, returned as a new array (for analysis and tests)."""
    out = np.empty(13)
    _rigid_derivative(x, alpha, omega0, u, p, out)
    return out


# --- attitude helpers (pure numpy) -----------------------------------------------------------

def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of R = Rz(ψ) Ry(θ) Rx(φ), body FLU -> world."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def euler_from_quat(q: np.ndarray) -> np.ndarray:
    """(φ, θ, ψ) [rad] of a quaternion (w, x, y, z) or an array (..., 4) of them.

    At θ = ±90° (gimbal lock) φ and ψ are not separable; the split returned there is arbitrary
    but the rotation it describes is right. The plant itself never uses Euler angles.
    """
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def rotation_from_quat(q: np.ndarray) -> np.ndarray:
    """Body-to-world rotation matrix (3, 3) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


# --- the Python-facing plant ------------------------------------------------------------------

def initial_state(
    vehicle: VehicleParams,
    *,
    pos_m=(0.0, 0.0, 0.0),
    vel_m_s=(0.0, 0.0, 0.0),
    euler_rad=(0.0, 0.0, 0.0),
    rates_rad_s=(0.0, 0.0, 0.0),
    pitch_rad=None,
    omega0_rad_s: float = 0.0,
) -> np.ndarray:
    """A state vector (NX,). Default: at rest on the ground at the origin, motor stopped."""
    s = np.zeros(NX)
    s[POS] = pos_m
    s[VEL] = vel_m_s
    s[QUAT] = quat_from_euler(*euler_rad)
    s[RATES] = rates_rad_s
    s[PITCH] = 0.0 if pitch_rad is None else pitch_rad
    s[OMEGA0] = omega0_rad_s
    return s


@dataclass
class Disturbance:
    """External inputs for one step: wind velocity (world), force (world) and torque (body)."""

    wind_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_n_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


class _Intermittent:
    """The stuck/free timeline of one intermittent fault (``FaultSpec.stuck_intervals_us``)."""

    def __init__(self, fault: FaultSpec, onset_us: int):
        self._intervals = fault.stuck_intervals_us(onset_us)
        self.stuck = False
        self.next_us: int | None = None
        self._end_us = 0
        self._advance()

    def _advance(self) -> None:
        nxt = next(self._intervals, None)
        if nxt is None:
            self.next_us = None
        else:
            self.next_us, self._end_us = nxt

    def toggle(self) -> bool:
        """Switch at ``next_us``; returns whether the servo is stuck from now on."""
        if self.stuck:
            self.stuck = False
            self._advance()
        else:
            self.stuck = True
            self.next_us = self._end_us
        return self.stuck


def _resolve(fault: FaultSpec, vehicle: VehicleParams, angle_now: float) -> FaultSpec:
    """The fault with the angle the servo holds or heads to filled in (see FaultSpec)."""
    fault.check_angle(vehicle)
    if fault.kind in ("jam", "intermittent"):
        return replace(fault, angle_rad=float(angle_now))
    if fault.kind == "runaway" and fault.angle_rad is None:
        return replace(fault, angle_rad=vehicle.pitch_limit_rad)  # hard-over, + end stop
    return fault


class Plant:
    """One vehicle: state, fault and the scalar RK4 step at the physics rate.

    The plant holds no clock: ``now_us`` advances by ``dt_us`` per :meth:`step`, and the caller
    sets commands and disturbances before each step.
    """

    def __init__(self, vehicle: VehicleParams | None = None, sim: SimParams | None = None,
                 state: np.ndarray | None = None):
        self.vehicle = vehicle or VehicleParams()
        self.sim = sim or SimParams()
        self.params = pack_params(self.vehicle, self.sim)
        self.dt_us = self.sim.dt_us
        self.dt_s = self.sim.dt_s
        self.now_us = 0
        self.state = initial_state(self.vehicle) if state is None else np.array(state, float)
        self.inputs = np.zeros(NU)
        self.inputs[U_STUCK] = -1.0
        self.inputs[U_STUCK_TARGET] = math.nan
        #: the injected fault with its angle resolved (the truth; see :meth:`set_fault`)
        self.fault: FaultSpec | None = None
        self._intermittent: _Intermittent | None = None
        self._next = np.empty(NX)
        self._work = np.empty(NWORK)

    # commands ---------------------------------------------------------------------------
    def command(self, pitch_cmd_rad, omega0_cmd_rad_s: float) -> None:
        """Set the servo and motor commands held until the next call."""
        self.inputs[U_PITCH_CMD] = pitch_cmd_rad
        self.inputs[U_OMEGA0_CMD] = omega0_cmd_rad_s

    def disturb(self, wind_m_s=(0.0, 0.0, 0.0), force_n=(0.0, 0.0, 0.0),
                torque_n_m=(0.0, 0.0, 0.0)) -> None:
        self.inputs[U_WIND] = wind_m_s
        self.inputs[U_FORCE] = force_n
        self.inputs[U_TORQUE] = torque_n_m

    def set_fault(self, fault: FaultSpec | None, *, settle: bool = False) -> None:
        """Inject ``fault`` now (see :class:`FaultSpec` for the kinds), or clear with None.

        The servo never teleports: a jam-at or runaway slews there at d_α from the next step,
        unless ``settle``: the servo is there already (a fault present from power-up, as in the
        paper's experiments). :attr:`fault` is the fault with its angle filled in (where a jam
        froze, the hard-over angle of a runaway, the angle of an intermittent's latest episode).
        """
        self._intermittent = None
        if fault is None:
            self.fault = None
            self.inputs[U_STUCK] = -1.0
            self.inputs[U_STUCK_TARGET] = math.nan
            return
        i = fault.prop - 1
        fault = _resolve(fault, self.vehicle, self.state[13 + i])
        self.fault = fault
        if fault.kind == "intermittent":
            self._intermittent = _Intermittent(fault, self.now_us)
            self.inputs[U_STUCK] = -1.0
            self.inputs[U_STUCK_TARGET] = math.nan
            self._poll_intermittent()
            return
        if fault.kind == "jam":
            self.inputs[U_STUCK_TARGET] = math.nan
        else:
            self.inputs[U_STUCK_TARGET] = fault.angle_rad
            if settle:
                self.state[13 + i] = fault.angle_rad
        self.inputs[U_STUCK] = float(i)

    def _poll_intermittent(self) -> None:
        it = self._intermittent
        while it.next_us is not None and self.now_us >= it.next_us:
            i = self.fault.prop - 1
            if it.toggle():
                self.fault = replace(self.fault, angle_rad=float(self.state[13 + i]))
                self.inputs[U_STUCK] = float(i)
            else:
                self.inputs[U_STUCK] = -1.0

    @property
    def servo_stuck(self) -> bool:
        """True while the faulty servo ignores its command (always, except an intermittent
        fault's free spells)."""
        return self.fault is not None and self.inputs[U_STUCK] >= 0.0

    # stepping ---------------------------------------------------------------------------
    def step(self) -> np.ndarray:
        """Advance one physics step; returns the new state (a view, do not keep it)."""
        if self._intermittent is not None:
            self._poll_intermittent()
        step_kernel(self.state, self.inputs, self.params, self.dt_s, self._next, self._work)
        self.state, self._next = self._next, self.state
        self.now_us += self.dt_us
        return self.state

    # outputs ----------------------------------------------------------------------------
    @property
    def on_ground(self) -> bool:
        return bool(self.state[ON_GROUND] > 0.5)

    @property
    def crashed(self) -> bool:
        """True once the vehicle hit the ground too fast or too tilted (see _ground_contact)."""
        return bool(self.state[CRASHED] > 0.5)

    def euler_rad(self) -> np.ndarray:
        return euler_from_quat(self.state[QUAT])


class BatchPlant:
    """N vehicles stepped together; the same compiled step as :class:`Plant`, per vehicle.

    ``states`` (N, NX) and ``inputs`` (N, NU) are public arrays: set ``inputs[:, U_PITCH_CMD]``
    etc. before each :meth:`step`. Each vehicle may have its own fault (:meth:`set_fault_at`).
    """

    def __init__(self, states: np.ndarray, vehicle: VehicleParams | None = None,
                 sim: SimParams | None = None, vehicles: list[VehicleParams] | None = None):
        self.vehicle = vehicle or VehicleParams()
        self.sim = sim or SimParams()
        n_states = np.asarray(states).shape[0]
        # one parameter row per vehicle (``vehicles``: each its own plant; else all ``vehicle``)
        rows = vehicles if vehicles is not None else [self.vehicle] * n_states
        if len(rows) != n_states:
            raise ValueError(f"vehicles must have one entry per state ({n_states}), "
                             f"got {len(rows)}")
        self.params = np.ascontiguousarray([pack_params(v, self.sim) for v in rows])
        self.dt_s = self.sim.dt_s
        self.dt_us = self.sim.dt_us
        self.now_us = 0
        self.states = np.array(states, dtype=float, order="C")  # a copy: the caller keeps theirs
        if self.states.ndim != 2 or self.states.shape[1] != NX:
            raise ValueError(f"states must have shape (N, {NX}), got {self.states.shape}")
        n = self.states.shape[0]
        self.inputs = np.zeros((n, NU))
        self.inputs[:, U_STUCK] = -1.0
        self.inputs[:, U_STUCK_TARGET] = math.nan
        #: each vehicle's injected fault, angle resolved (the truth), or None
        self.faults: list[FaultSpec | None] = [None] * n
        self._intermittent: dict[int, _Intermittent] = {}
        self._next_toggle_us: int | None = None
        self._next = np.empty_like(self.states)
        self._work = np.empty(NWORK)
        self.threads = batch_threads()  # of the parallel kernel (N >= PARALLEL_MIN_VEHICLES)

    def set_fault(self, fault: FaultSpec | None, *, settle: bool = False) -> None:
        """The same fault on every vehicle (see :meth:`Plant.set_fault`)."""
        for n in range(self.states.shape[0]):
            self.set_fault_at(n, fault, settle=settle)

    def set_fault_at(self, index: int, fault: FaultSpec | None, *, settle: bool = False) -> None:
        """Inject ``fault`` on vehicle ``index`` now, or clear it (see :meth:`Plant.set_fault`)."""
        u = self.inputs[index]
        self._intermittent.pop(index, None)
        if fault is None:
            self.faults[index] = None
            u[U_STUCK] = -1.0
            u[U_STUCK_TARGET] = math.nan
            self._schedule()
            return
        i = fault.prop - 1
        fault = _resolve(fault, self.vehicle, self.states[index, 13 + i])
        self.faults[index] = fault
        u[U_STUCK_TARGET] = math.nan if fault.kind in ("jam", "intermittent") else fault.angle_rad
        if fault.kind == "intermittent":
            u[U_STUCK] = -1.0
            self._intermittent[index] = _Intermittent(fault, self.now_us)
            self._schedule()
            self._poll_intermittent()
            return
        if settle and fault.kind != "jam":
            self.states[index, 13 + i] = fault.angle_rad
        u[U_STUCK] = float(i)
        self._schedule()

    def _schedule(self) -> None:
        times = [it.next_us for it in self._intermittent.values() if it.next_us is not None]
        self._next_toggle_us = min(times) if times else None

    def _poll_intermittent(self) -> None:
        for n, it in self._intermittent.items():
            while it.next_us is not None and self.now_us >= it.next_us:
                i = self.faults[n].prop - 1
                if it.toggle():
                    self.faults[n] = replace(self.faults[n],
                                             angle_rad=float(self.states[n, 13 + i]))
                    self.inputs[n, U_STUCK] = float(i)
                else:
                    self.inputs[n, U_STUCK] = -1.0
        self._schedule()

    def step(self) -> np.ndarray:
        if self._next_toggle_us is not None and self.now_us >= self._next_toggle_us:
            self._poll_intermittent()
        if self.states.shape[0] >= PARALLEL_MIN_VEHICLES:
            if self._work.ndim == 1:
                self._work = np.empty((self.states.shape[0], NWORK))
            numba.set_num_threads(self.threads)
            step_batch_parallel_kernel(self.states, self.inputs, self.params, self.dt_s,
                                       self._next, self._work)
        else:
            step_batch_kernel(self.states, self.inputs, self.params, self.dt_s, self._next,
                              self._work)
        self.states, self._next = self._next, self.states
        self.now_us += self.dt_us
        return self.states
