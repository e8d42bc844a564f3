"""The state estimate the controller flies on, from the sensors' measurements.

The estimator sees only what a flight controller has: the measurements of
:mod:`cvpp_sitl.model.sensors` (layout ``M_*`` there), the pitch commands it sent and the noise
figures of its sensors (:class:`~cvpp_sitl.model.params.NoiseParams`, from which its gains
follow), never the plant's state. The estimate also says whether the servo model hit the
pitch-rate limit d_α in the last interval (``E_SERVO_LIMITED``), which the controller uses for
anti-windup.

Filter: a steady-state Kalman filter per axis on (position, velocity) and per body axis on
(attitude angle, body rate), both measured. The prediction uses the model's own accelerations:
thrust along body z and the rotor moments from the commanded pitch through a copy of the servo
model (first-order lag, rate limit, saturation, the stuck propeller at c) and the measured ω0,
plus gravity, drag and the gyroscopic terms; on the ground the prediction is zero acceleration.
The attitude update is multiplicative: q ← q ⊗ exp(½ ρ) with ρ the Kalman correction of the
rotation-vector error between measurement and prediction. Gains are computed once (Riccati
recursion in numpy at construction); the per-update work is one numba kernel for all N vehicles.
With no measurement noise the gains are the identity: the estimate is the measurement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from cvpp_sitl._kernels import njit
from cvpp_sitl.model.params import FaultSpec, NoiseParams, VehicleParams
from cvpp_sitl.model.quaternion import qexp, qlog, qmul
from cvpp_sitl.model.sensors import M_OMEGA0, M_ON_GROUND, NM

# Estimate layout (what the controller reads).
E_POS = slice(0, 3)  # position, world ENU [m]
E_VEL = slice(3, 6)  # velocity, world ENU [m/s]
E_QUAT = slice(6, 10)  # attitude quaternion (w, x, y, z), body FLU -> world
E_RATES = slice(10, 13)  # body rates p, q, r [rad/s]
E_OMEGA0 = 13  # central motor speed [rad/s]
E_ON_GROUND = 14  # touchdown switch, 1.0 on the ground
E_SERVO_LIMITED = 15  # 1.0 when the servo model hit the rate limit in the last interval
NE = 16


# Internal filter state per vehicle: the estimate, then the servo model's pitch (4).
F_PITCH = NE
NF = NE + 4


@dataclass(frozen=True)
class EstimatorConfig:
    """Process noise of the Kalman filters (how much the model's prediction is trusted)."""

    accel_noise_m_s2: float = 0.2  # translational model error (wind, drag, thrust) [m/s²]
    angular_accel_noise_rad_s2: float = 3.0  # rotational model error [rad/s²]

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"estimator {f.name} must be a finite number > 0, got {v!r}")


def gain_sequence(dt_s: float, accel_std: float, pos_std: float, vel_std: float,
                  tol: float = 1e-13) -> np.ndarray:
    """Kalman gains (n, 2, 2) of x' = v, v' = a + w, measuring both x and v, from the start.

    Discrete white-noise acceleration model: Q = σ_a² G Gᵀ, G = (dt²/2, dt). The filter starts
    from one measurement (P0 = R) and the gains run to their steady state (the last entry):
    the estimate averages the first measurements as fast as it optimally can. With no
    measurement noise the gain is the identity (the estimate is the measurement).
    """
    if pos_std == 0.0 and vel_std == 0.0:
        return np.eye(2)[None]
    F = np.array([[1.0, dt_s], [0.0, 1.0]])
    G = np.array([[0.5 * dt_s * dt_s], [dt_s]])
    Q = accel_std**2 * (G @ G.T)
    R = np.diag([max(pos_std, 1e-12) ** 2, max(vel_std, 1e-12) ** 2])
    P = R.copy()  # after the first measurement, which the filter starts from
    gains = []
    K = np.eye(2)
    for _ in range(200_000):
        Pm = F @ P @ F.T + Q
        K_new = Pm @ np.linalg.inv(Pm + R)
        P = (np.eye(2) - K_new) @ Pm
        gains.append(K_new)
        if np.max(np.abs(K_new - K)) < tol:
            break
        K = K_new
    return np.ascontiguousarray(gains)


def updates_to_align(gains: np.ndarray, factor: float = 1.5) -> int:
    """Updates after which the filter started from one measurement is within ``factor`` of its
    steady-state accuracy: its first gain entry (the position or angle weight, which equals
    that variance over the measurement's) falls within ``factor`` of the steady value."""
    k00 = gains[:, 0, 0]
    return int(np.argmax(k00 <= factor * k00[-1]))


def steady_state_gain(dt_s: float, accel_std: float, pos_std: float,
                      vel_std: float) -> np.ndarray:
    """Steady-state Kalman gain (2, 2) (the last of :func:`gain_sequence`)."""
    return gain_sequence(dt_s, accel_std, pos_std, vel_std)[-1]


# Kernel parameters.
(P_M, P_G, P_IX, P_IY, P_IZ, P_L, P_K1, P_K3, P_K4, P_ASAT, P_DA, P_FC, P_KB, P_KG,
 P_YAWF) = range(15)
NPE = 15


@njit(cache=True)
def _clip(v, lo, hi):
    return lo if v < lo else (hi if v > hi else v)


@njit(cache=True)
def filter_kernel(meas, fs, cmd, p, kt, ka, stuck_n, c_n, dt, est, euler):
    """Predict with the model over ``dt``, correct with ``meas``; writes est (N, NE), euler (N, 3).

    fs (N, NF) filter state (estimate + servo model), cmd (N, 4) pitch commands held over the
    last interval, kt / ka (2, 2) translational / rotational Kalman gains; per vehicle, the
    servo model's stuck propeller stuck_n (N,) (0-based, −1 = none) held at c_n (N,) [rad].
    """
    m_kg = p[P_M]
    g = p[P_G]
    ix = p[P_IX]
    iy = p[P_IY]
    iz = p[P_IZ]
    arm = p[P_L]
    asat = p[P_ASAT]
    fc = p[P_FC]
    decay = math.exp(-2.0 * math.pi * fc * dt) if fc > 0.0 else 0.0
    dmax = p[P_DA] * dt
    for n in range(meas.shape[0]):
        z = meas[n]
        f = fs[n]
        stuck = stuck_n[n]
        c_stuck = c_n[n]
        on_ground = z[M_ON_GROUND] > 0.5
        w0 = z[M_OMEGA0]
        b1 = p[P_K1] * w0 * w0
        b3 = p[P_K3] * w0 * w0
        b4 = p[P_K4] * w0
        # servo model over the last interval (average pitch used for the prediction)
        f1 = 0.0
        f2 = 0.0
        f3 = 0.0
        f4 = 0.0
        u4 = 0.0
        limited = 0.0
        for i in range(4):
            a_old = f[F_PITCH + i]
            if i == stuck:
                a_new = c_stuck
            else:
                target = _clip(cmd[n, i], -asat, asat)
                lagged = target + (a_old - target) * decay
                if abs(lagged - a_old) > dmax:
                    limited = 1.0
                a_new = a_old + _clip(lagged - a_old, -dmax, dmax)
            f[F_PITCH + i] = a_new
            a = 0.5 * (a_old + a_new)
            fi = b1 * a
            if i == 0:
                f1 = fi
            elif i == 1:
                f2 = fi
            elif i == 2:
                f3 = fi
            else:
                f4 = fi
            ti = b3 * a * a + b4 * a
            u4 += ti if (i == 1 or i == 3) else -ti
        thrust = f1 + f2 + f3 + f4
        qw, qx, qy, qz = f[6], f[7], f[8], f[9]
        pr, qr, rr = f[10], f[11], f[12]
        if on_ground:
            acc0 = 0.0
            acc1 = 0.0
            acc2 = 0.0
            dp = 0.0
            dq = 0.0
            dr = 0.0
        else:
            r13 = 2.0 * (qx * qz + qw * qy)
            r23 = 2.0 * (qy * qz - qw * qx)
            r33 = 1.0 - 2.0 * (qx * qx + qy * qy)
            kb = p[P_KB]
            acc0 = (r13 * thrust - kb * f[3] * abs(f[3])) / m_kg
            acc1 = (r23 * thrust - kb * f[4] * abs(f[4])) / m_kg
            acc2 = (r33 * thrust - kb * f[5] * abs(f[5])) / m_kg - g
            kg = p[P_KG]
            dp = ((iy - iz) * qr * rr + arm * (f4 - f2) - kg * pr * abs(pr)) / ix
            dq = ((iz - ix) * rr * pr + arm * (f3 - f1) - kg * qr * abs(qr)) / iy
            dr = ((ix - iy) * pr * qr + p[P_YAWF] * u4 - kg * rr * abs(rr)) / iz
        # -- translation: predict, then correct (per axis, 2x2 gain kt).
        acc = (acc0, acc1, acc2)
        for j in range(3):
            x = f[j] + f[3 + j] * dt + 0.5 * acc[j] * dt * dt
            v = f[3 + j] + acc[j] * dt
            ex = z[j] - x
            ev = z[3 + j] - v
            f[j] = x + kt[0, 0] * ex + kt[0, 1] * ev
            f[3 + j] = v + kt[1, 0] * ex + kt[1, 1] * ev
        # -- rotation: predict with the mid-interval rates, correct multiplicatively.
        wm0 = pr + 0.5 * dp * dt
        wm1 = qr + 0.5 * dq * dt
        wm2 = rr + 0.5 * dr * dt
        d0, d1, d2, d3 = qexp(wm0 * dt, wm1 * dt, wm2 * dt)
        qw, qx, qy, qz = qmul(qw, qx, qy, qz, d0, d1, d2, d3)
        pr += dp * dt
        qr += dq * dt
        rr += dr * dt
        # error rotation q⁻¹ ⊗ z_q (body frame)
        e0, e1, e2, e3 = qmul(qw, -qx, -qy, -qz, z[6], z[7], z[8], z[9])
        r0, r1, r2 = qlog(e0, e1, e2, e3)
        w_err0 = z[10] - pr
        w_err1 = z[11] - qr
        w_err2 = z[12] - rr
        c0, c1, c2, c3 = qexp(ka[0, 0] * r0 + ka[0, 1] * w_err0,
                               ka[0, 0] * r1 + ka[0, 1] * w_err1,
                               ka[0, 0] * r2 + ka[0, 1] * w_err2)
        qw, qx, qy, qz = qmul(qw, qx, qy, qz, c0, c1, c2, c3)
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        f[6] = qw / qn
        f[7] = qx / qn
        f[8] = qy / qn
        f[9] = qz / qn
        f[10] = pr + ka[1, 0] * r0 + ka[1, 1] * w_err0
        f[11] = qr + ka[1, 0] * r1 + ka[1, 1] * w_err1
        f[12] = rr + ka[1, 0] * r2 + ka[1, 1] * w_err2
        f[E_OMEGA0] = w0
        f[E_ON_GROUND] = z[M_ON_GROUND]
        f[E_SERVO_LIMITED] = limited
        e = est[n]
        for j in range(NE):
            e[j] = f[j]
        # Euler angles (φ, θ, ψ) of the estimate, for logs and telemetry.
        qw, qx, qy, qz = f[6], f[7], f[8], f[9]
        euler[n, 0] = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
        euler[n, 1] = math.asin(_clip(2.0 * (qw * qy - qz * qx), -1.0, 1.0))
        euler[n, 2] = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


class Estimator:
    """The filter for N vehicles (N = 1 for a single flight).

    Per control update: :meth:`update` with the sensors' measurements (N, NM), then, once the
    controller has run, :meth:`command` (the pitch commands the prediction of the next update
    integrates). ``noise`` is what the estimator knows of its sensors (their noise figures, for
    the gains), not the noise itself.
    """

    def __init__(self, vehicle: VehicleParams, noise: NoiseParams | None = None, *,
                 n: int = 1, control_hz: int = 250, config: EstimatorConfig | None = None):
        self.vehicle = vehicle
        self.noise = noise or NoiseParams()
        self.config = config or EstimatorConfig()
        self.n = n
        self.dt_s = 1.0 / control_hz
        self.sigma = self.noise.sigma()
        p = np.zeros(NPE)
        v = vehicle
        p[P_M], p[P_G] = v.mass_kg, v.gravity_m_s2
        p[P_IX], p[P_IY], p[P_IZ] = v.inertia_x_kg_m2, v.inertia_y_kg_m2, v.inertia_z_kg_m2
        p[P_L], p[P_K1], p[P_K3], p[P_K4] = v.arm_length_m, v.k1_force, v.k3_torque, v.k4_torque
        p[P_ASAT], p[P_DA], p[P_FC] = v.pitch_limit_rad, v.pitch_rate_limit_rad_s, v.servo_cutoff_hz
        p[P_KB], p[P_KG] = v.drag_linear_n_s2_m2, v.drag_rotational_n_m_s2
        p[P_YAWF] = v.yaw_moment_factor
        self._p = p
        # Gains from the start (one measurement) to the steady state, per update (gain_sequence).
        self._gains_translation = gain_sequence(
            self.dt_s, self.config.accel_noise_m_s2, self.sigma["pos_m"], self.sigma["vel_m_s"])
        self._gains_rotation = gain_sequence(
            self.dt_s, self.config.angular_accel_noise_rad_s2, self.sigma["angle_rad"],
            self.sigma["rate_rad_s"])
        self.gain_translation = self._gains_translation[-1]  # steady state
        self.gain_rotation = self._gains_rotation[-1]
        self._k = 0  # updates since the start
        #: updates before the estimate is within 1.5x of its steady-state variance (pre-arm)
        self.align_updates = max(updates_to_align(self._gains_translation),
                                 updates_to_align(self._gains_rotation))
        self.est = np.zeros((n, NE))
        self.euler = np.zeros((n, 3))
        self._fs = np.zeros((n, NF))
        self._cmd = np.zeros((n, 4))
        self._last_us: int | None = None
        self._initialized = False  # the first update starts from its measurement
        self._stuck = np.full(n, -1, dtype=np.int64)  # per vehicle: the onboard belief
        self._c = np.zeros(n)
        # Compile (or load from numba's cache) the kernel now, not in the first update.
        m1 = np.zeros((1, NM))
        m1[0, 6] = 1.0
        f1 = np.zeros((1, NF))
        f1[0, 6] = 1.0
        filter_kernel(m1, f1, np.zeros((1, 4)), self._p, self.gain_translation,
                      self.gain_rotation, np.full(1, -1, dtype=np.int64), np.zeros(1),
                      self.dt_s, np.zeros((1, NE)), np.zeros((1, 3)))

    def set_fault(self, fault: FaultSpec | None, index: int | None = None) -> None:
        """The servo model of vehicle ``index`` (all when None) holds the stuck propeller at its
        angle: the onboard belief (given in the paper's setting, or found by the detector)."""
        if fault is not None and fault.angle_rad is None:
            raise ValueError("the estimator needs the stuck angle (FaultSpec.angle_rad)")
        sel = slice(None) if index is None else index
        self._stuck[sel] = -1 if fault is None else fault.prop - 1
        self._c[sel] = 0.0 if fault is None else float(fault.angle_rad)

    def set_beliefs(self, props: np.ndarray, angles_rad: np.ndarray) -> None:
        """Every vehicle's servo-model belief at once: ``props`` (N,) 0 = none or 1..4,
        ``angles_rad`` (N,) the stuck angle (the fault detector's output)."""
        self._stuck[:] = np.asarray(props, dtype=np.int64) - 1
        self._c[:] = np.where(self._stuck >= 0, angles_rad, 0.0)

    def reset(self) -> None:
        """Forget the estimate: the next :meth:`update` starts from its own measurement.

        The filter never starts from the plant's state (it has none): the first update takes
        the measured position, velocity, attitude and rates as they are, and the servo model
        starts at the pitch commands given to :meth:`command` before it (what the servos were
        last told, zero after power-up).
        """
        self._initialized = False
        self._last_us = None
        self._k = 0

    @property
    def aligned(self) -> bool:
        """True once the estimate has converged from its measured start (a pre-arm check)."""
        return self._initialized and self._k >= self.align_updates

    def _start_from(self, meas: np.ndarray) -> None:
        """The first estimate: the measurement itself (attitude normalised), servos at command."""
        f = self._fs
        f[:, 0:13] = meas[:, 0:13]  # position, velocity, attitude, rates (same layout, M_*)
        f[:, 6:10] /= np.linalg.norm(f[:, 6:10], axis=1, keepdims=True)
        f[:, E_OMEGA0] = meas[:, M_OMEGA0]
        f[:, E_ON_GROUND] = meas[:, M_ON_GROUND]
        f[:, E_SERVO_LIMITED] = 0.0
        lim = self.vehicle.pitch_limit_rad
        f[:, F_PITCH:F_PITCH + 4] = np.clip(self._cmd, -lim, lim)
        for i in np.flatnonzero(self._stuck >= 0):
            f[i, F_PITCH + self._stuck[i]] = self._c[i]
        self.est[:] = f[:, :NE]
        q = f[:, 6:10]
        self.euler[:] = np.stack([
            np.arctan2(2 * (q[:, 0] * q[:, 1] + q[:, 2] * q[:, 3]),
                       1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2)),
            np.arcsin(np.clip(2 * (q[:, 0] * q[:, 2] - q[:, 3] * q[:, 1]), -1, 1)),
            np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]),
                       1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))], axis=1)
        self._initialized = True

    def command(self, pitch_cmd_rad: np.ndarray) -> None:
        """The pitch commands (N, 4) [rad] sent to the servos after this update."""
        self._cmd[:] = pitch_cmd_rad

    def update(self, now_us: int, meas: np.ndarray) -> np.ndarray:
        """Filter one measurement of each vehicle (N, NM); returns est (N, NE)."""
        if not self._initialized:
            self._start_from(meas)
            self._last_us = now_us
            return self.est
        if self._last_us is None:
            dt = self.dt_s
        else:
            dt = min(max((now_us - self._last_us) * 1e-6, 0.0), 0.1)
        self._last_us = now_us
        k = self._k
        self._k += 1
        kt = self._gains_translation[min(k, len(self._gains_translation) - 1)]
        ka = self._gains_rotation[min(k, len(self._gains_rotation) - 1)]
        filter_kernel(meas, self._fs, self._cmd, self._p, kt, ka, self._stuck, self._c, dt,
                      self.est, self.euler)
        return self.est
