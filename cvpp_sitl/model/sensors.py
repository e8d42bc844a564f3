"""What the onboard side measures of the plant: the sensors, sampled from the true state.

This is the world's side of the boundary the onboard code may not cross: the plant's true state
goes in, measurements come out, and the estimator (``control/estimator.py``) sees only these.

:class:`StateSensors` is the paper's measurement model ("20 dB SNR on all states", paper-notes
item 6), one sample per control update:

* position [m] and velocity [m/s], world ENU, each axis + N(0, σ²);
* attitude: the true quaternion times a small random body rotation exp(½ n), n ~ N(0, σ_θ² I)
  (for small angles the same as σ_θ on each Euler angle, and defined at any attitude);
* body rates p, q, r [rad/s] + N(0, σ²);
* central motor speed ω0 (an RPM sensor, exact) and the touchdown switch (exact).

σ per group comes from :class:`~cvpp_sitl.model.params.NoiseParams`: σ = A·10^(−SNR/20); with
noise off the measurement is the truth. Noise is drawn from the generator given at construction
in blocks of ``block`` samples, so a seed gives the same sequence whatever the caller's timing.

:class:`ActuatorSensors` measures the actuators (:class:`~cvpp_sitl.model.params.
ActuatorSensorParams`): the central motor's load torque, Σ τ_i of eq. (4) at the actual pitches
(what its ESC's current says), and, on a vehicle whose servos have position feedback, the four
actual pitch angles; NaN where the vehicle has no such sensor.
"""

from __future__ import annotations

import numpy as np

from cvpp_sitl._kernels import njit

from . import plant as pl
from .params import ActuatorSensorParams, NoiseParams, VehicleParams
from .quaternion import qexp, qmul

# Measurement layout (N, NM).
M_POS = slice(0, 3)  # position, world ENU [m]
M_VEL = slice(3, 6)  # velocity, world ENU [m/s]
M_QUAT = slice(6, 10)  # attitude quaternion (w, x, y, z), body FLU -> world
M_RATES = slice(10, 13)  # body rates p, q, r [rad/s]
M_OMEGA0 = 13  # central motor speed [rad/s]
M_ON_GROUND = 14  # touchdown switch, 1.0 on the ground
NM = 15

# Kernel parameters: the noise standard deviations.
S_POS, S_VEL, S_ANGLE, S_RATE = range(4)


@njit(cache=True)
def measure_kernel(truth, noise, sigma, meas):
    """Noisy measurements (N, NM) from the plant states (N, NX) and unit normals (N, 12)."""
    for n in range(truth.shape[0]):
        t = truth[n]
        z = noise[n]
        m = meas[n]
        for j in range(3):
            m[j] = t[j] + sigma[S_POS] * z[j]
            m[3 + j] = t[3 + j] + sigma[S_VEL] * z[3 + j]
            m[10 + j] = t[10 + j] + sigma[S_RATE] * z[9 + j]
        e0, e1, e2, e3 = qexp(sigma[S_ANGLE] * z[6], sigma[S_ANGLE] * z[7], sigma[S_ANGLE] * z[8])
        a0, a1, a2, a3 = qmul(t[6], t[7], t[8], t[9], e0, e1, e2, e3)
        m[6] = a0
        m[7] = a1
        m[8] = a2
        m[9] = a3
        m[M_OMEGA0] = t[pl.OMEGA0]
        m[M_ON_GROUND] = t[pl.ON_GROUND]


class StateSensors:
    """The paper's noisy full-state measurement for N vehicles (see the module docstring)."""

    def __init__(self, noise: NoiseParams | None = None, *, n: int = 1,
                 rng: np.random.Generator | None = None, block: int = 256,
                 rngs: list[np.random.Generator] | None = None):
        self.noise = noise or NoiseParams()
        self.n = n
        self.rng = rng if rng is not None else np.random.default_rng(0)
        if rngs is not None and (rng is not None or len(rngs) != n):
            raise ValueError(f"give rng or {n} rngs (one per vehicle), not both")
        self.rngs = None if rngs is None else list(rngs)
        s = self.noise.sigma()
        self._sigma = np.array([s["pos_m"], s["vel_m_s"], s["angle_rad"], s["rate_rad_s"]])
        self.meas = np.zeros((n, NM))
        self._block = block
        self._normals = np.zeros((block, n, 12))
        self._k = block
        # Compile (or load from numba's cache) now, not in the first sample.
        dummy = np.zeros((1, pl.NX))
        dummy[0, 6] = 1.0
        measure_kernel(dummy, np.zeros((1, 12)), self._sigma, np.zeros((1, NM)))

    def sample(self, plant_states: np.ndarray) -> np.ndarray:
        """One measurement of each vehicle (N, NM) from the true states (N, NX)."""
        if self._k >= self._block:
            if self.noise.enabled and self.rngs is not None:
                for i, r in enumerate(self.rngs):  # vehicle i's own stream
                    self._normals[:, i, :] = r.standard_normal((self._block, 12))
            elif self.noise.enabled:
                self.rng.standard_normal(out=self._normals)
            self._k = 0
        z = self._normals[self._k]
        self._k += 1
        measure_kernel(plant_states, z, self._sigma, self.meas)
        return self.meas


# Actuator measurement layout (N, NA).
A_MOTOR_LOAD = 0  # central motor load torque Σ τ_i, eq. (4) [N·m]
A_SERVO = slice(1, 5)  # pitch servo positions α1..α4 [rad]; nan without servo feedback
NA = 5


@njit(cache=True)
def actuator_kernel(truth, noise, k, sig, feedback, meas):
    """Actuator measurements (N, NA) from plant states (N, NX), unit normals (N, 5).

    k = (k2, k3, k4) of eq. (4); sig = (σ load, σ servo); feedback 0/1.
    """
    for n in range(truth.shape[0]):
        t = truth[n]
        w = t[pl.OMEGA0]
        load = 0.0
        for i in range(4):
            a = t[13 + i]
            load += k[0] * w * w + k[1] * w * w * a * a + k[2] * w * a  # eq. (4)
            meas[n, 1 + i] = a + sig[1] * noise[n, 1 + i] if feedback else np.nan
        meas[n, A_MOTOR_LOAD] = load + sig[0] * noise[n, 0]


class ActuatorSensors:
    """Motor load and (optional) servo position readings for N vehicles, once per control update."""

    def __init__(self, vehicle: VehicleParams, params: ActuatorSensorParams | None = None,
                 noise_on: bool = False, *, n: int = 1,
                 rng: np.random.Generator | None = None, block: int = 256,
                 rngs: list[np.random.Generator] | None = None):
        self.params = params or ActuatorSensorParams()
        self.n = n
        self.rng = rng if rng is not None else np.random.default_rng(0)
        # ``rngs``: one generator per vehicle (a campaign's per-trial streams: a vehicle's
        # readings then do not depend on the others in the batch); else ``rng`` for all
        if rngs is not None and len(rngs) != n:
            raise ValueError(f"rngs: need one generator per vehicle ({n}), got {len(rngs)}")
        self.rngs = rngs
        self.noise_on = bool(noise_on)
        self._k = np.array([vehicle.k2_torque, vehicle.k3_torque, vehicle.k4_torque])
        self._sig = (np.array([self.params.motor_load_std_n_m, self.params.servo_feedback_std_rad])
                     if self.noise_on else np.zeros(2))
        self.meas = np.zeros((n, NA))
        self._block = block
        self._normals = np.zeros((block, n, NA))
        self._i = block
        dummy = np.zeros((1, pl.NX))
        actuator_kernel(dummy, np.zeros((1, NA)), self._k, self._sig, False, np.zeros((1, NA)))

    def sample(self, plant_states: np.ndarray) -> np.ndarray:
        """One reading of each vehicle (N, NA) from the true states (N, NX)."""
        if self._i >= self._block:
            if self.noise_on and self.rngs is not None:
                for i, r in enumerate(self.rngs):
                    self._normals[:, i, :] = r.standard_normal(self._normals.shape[::2])
            elif self.noise_on:
                self.rng.standard_normal(out=self._normals)
            self._i = 0
        z = self._normals[self._i]
        self._i += 1
        actuator_kernel(plant_states, z, self._k, self._sig, self.params.servo_feedback,
                        self.meas)
        return self.meas
