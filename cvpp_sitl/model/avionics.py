"""The flight controller's sensors: IMU, GPS, barometer and magnetometer, sampled from the plant.

The world side of the sensor boundary (as :mod:`cvpp_sitl.model.sensors` for the paper's
full-state model): the plant's true state goes in, the measurements a flight controller's drivers
deliver come out, and the onboard navigation filter (:mod:`cvpp_sitl.control.ekf`) sees only
these. Every figure is a parameter (``SIM_IMU_*``, ``SIM_GPS_*``, ``SIM_BARO_*``, ``SIM_MAG_*``)
with a default from common hardware; ``docs/sensors.md`` gives each source.

* **IMU** (defaults: TDK InvenSense ICM-42688-P), sampled every physics step. The gyro measures
  the mean body rate over the step, the accelerometer the mean specific force (the change of
  the true world velocity over the step, minus gravity, in the body frame): what a delta-angle /
  delta-velocity IMU integrates. Each adds white noise of density ND (σ = ND·√(f_s/2) per sample
  at the sample rate f_s) and a bias: a turn-on value drawn once, then a random walk.
* **GPS** (u-blox M8-class): fixes at ``rate_hz``, delivered ``lag_ms`` later (the receiver's
  computation and the serial link). Position = truth + the slowly wandering error of a
  single-frequency receiver (a first-order Gauss-Markov process, σ per axis and correlation time
  of minutes, smoothed by a second first-order stage: smooth over seconds) + white noise;
  velocity = truth + white noise. ``set_fix(False)`` drops the fix (no fixes until it is
  restored), as ArduPilot's SIM_GPS_DISABLE.
* **Barometer** (MEAS MS5611 at OSR 4096), altitude above the boot level at ``rate_hz``: truth +
  white noise + a random-walk drift from zero at boot (the flight controller zeroes its
  barometer when it boots).
* **Magnetometer**: the Earth's field at home (strength, inclination, declination) in the body
  frame + white noise and a residual hard-iron offset.
* The motor's RPM sensor (ESC telemetry) and the landing-gear switch are exact, as in
  :mod:`~cvpp_sitl.model.sensors`.

Randomness comes from the generator given at construction, time from the sample calls, so a
seed gives the same measurements whatever the caller's timing.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, fields

import numpy as np

from cvpp_sitl._kernels import njit

from . import plant as pl


def _positive(obj, *names):
    for name in names:
        v = getattr(obj, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")


def _non_negative(obj):
    for f in fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, bool):
            continue
        if isinstance(v, (int, float)) and not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{f.name} must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class ImuParams:
    """Gyro and accelerometer (TDK InvenSense ICM-42688-P datasheet, low-noise mode)."""

    gyro_noise_density_rad_s_rt_hz: float = 4.89e-5  # 0.0028 °/s/√Hz
    gyro_bias_turn_on_rad_s: float = 8.7e-3  # σ; datasheet zero-rate offset ±0.5 °/s
    gyro_bias_walk_rad_s_rt_s: float = 1e-5  # not in the datasheet: consumer-MEMS class
    accel_noise_density_m_s2_rt_hz: float = 6.9e-4  # 70 µg/√Hz
    accel_bias_turn_on_m_s2: float = 0.049  # σ; 5 mg left after calibration (raw: ±20 mg)
    accel_bias_walk_m_s2_rt_s: float = 1e-4  # not in the datasheet: consumer-MEMS class

    def __post_init__(self) -> None:
        _non_negative(self)


@dataclass(frozen=True)
class GpsParams:
    """GNSS receiver (u-blox NEO-M8N class: datasheet CEP 2.0 m GPS+GLONASS+SBAS, 0.05 m/s)."""

    rate_hz: int = 5  # ArduPilot configures u-blox receivers at 5 Hz (GPS_RATE_MS 200)
    lag_ms: int = 120  # fix to flight controller: 100-200 ms for a u-blox at 5 Hz
    horizontal_error_m: float = 1.7  # σ per axis of the wandering error (CEP 2.0 m / 1.18)
    vertical_error_m: float = 3.0  # σ; receivers are ~1.7x worse vertically
    error_time_constant_s: float = 200.0  # correlation time of that error (minutes)
    error_smoothing_s: float = 20.0  # ... and smooth over seconds (a second first-order stage)
    horizontal_noise_m: float = 0.1  # white jitter per fix
    vertical_noise_m: float = 0.2
    velocity_noise_m_s: float = 0.05  # datasheet velocity accuracy

    def __post_init__(self) -> None:
        _non_negative(self)
        _positive(self, "rate_hz", "error_time_constant_s", "error_smoothing_s")
        if not isinstance(self.rate_hz, int) or 1_000 % self.rate_hz:
            raise ValueError(f"GPS rate_hz must be an integer dividing 1000, got {self.rate_hz!r}")
        if not isinstance(self.lag_ms, int) or not 0 <= self.lag_ms <= 1000:
            raise ValueError(f"GPS lag_ms must be an integer in 0..1000, got {self.lag_ms!r}")

    @property
    def declared_position_std_m(self) -> tuple[float, float]:
        """(horizontal, vertical) accuracy the receiver reports (h_acc, v_acc): error ⊕ noise."""
        return (math.hypot(self.horizontal_error_m, self.horizontal_noise_m),
                math.hypot(self.vertical_error_m, self.vertical_noise_m))


@dataclass(frozen=True)
class BaroParams:
    """Barometer (MEAS MS5611 at OSR 4096: 0.012 mbar RMS resolution, about 0.1 m)."""

    rate_hz: int = 50
    noise_m: float = 0.1
    drift_m_rt_s: float = 0.01  # random walk (temperature): about 0.2 m after 5 min (assumed)

    def __post_init__(self) -> None:
        _non_negative(self)
        if not isinstance(self.rate_hz, int) or self.rate_hz <= 0 or 1_000 % self.rate_hz:
            raise ValueError(f"baro rate_hz must be an integer dividing 1000, got "
                             f"{self.rate_hz!r}")


@dataclass(frozen=True)
class MagParams:
    """Magnetometer (Honeywell HMC5883L / QST QMC5883L class: 2 mG noise) and the Earth field
    at the default home (Zurich, WMM: 0.48 G, inclination 63°, declination 3°)."""

    rate_hz: int = 50
    noise_gauss: float = 0.002
    offset_gauss: float = 0.0  # hard-iron residual after calibration, per axis (σ of a draw)
    field_gauss: float = 0.48
    inclination_deg: float = 63.0
    declination_deg: float = 3.0

    def __post_init__(self) -> None:
        _non_negative(self)
        _positive(self, "field_gauss")
        if not isinstance(self.rate_hz, int) or self.rate_hz <= 0 or 1_000 % self.rate_hz:
            raise ValueError(f"mag rate_hz must be an integer dividing 1000, got {self.rate_hz!r}")

    @property
    def field_enu_gauss(self) -> np.ndarray:
        """The Earth field in the world frame (x East, y North, z Up) [G]."""
        inc, dec = math.radians(self.inclination_deg), math.radians(self.declination_deg)
        h = self.field_gauss * math.cos(inc)
        return np.array([h * math.sin(dec), h * math.cos(dec), -self.field_gauss * math.sin(inc)])


@dataclass(frozen=True)
class AvionicsParams:
    """The whole sensor suite."""

    imu: ImuParams = field(default_factory=ImuParams)
    gps: GpsParams = field(default_factory=GpsParams)
    baro: BaroParams = field(default_factory=BaroParams)
    mag: MagParams = field(default_factory=MagParams)


# What the flight controller's drivers hand the estimator each control period, per vehicle:
# the latest GPS fix, baro and mag samples, each with a "new since the last period" flag.
A_GPS_NEW = 0  # 1.0 when a fix arrived this period
A_GPS_POS = slice(1, 4)  # position, world ENU around home [m] (the receiver's lat/lon/alt)
A_GPS_VEL = slice(4, 7)  # velocity, world ENU [m/s]
A_GPS_AGE_S = 7  # how long ago the fix was valid (the lag) [s]
A_GPS_FIX = 8  # 1.0 while the receiver has a 3-D fix
A_BARO_NEW = 9
A_BARO_ALT = 10  # altitude above the boot level [m]
A_MAG_NEW = 11
A_MAG = slice(12, 15)  # field, body FLU [G]
A_OMEGA0 = 15  # motor speed (ESC telemetry) [rad/s]
A_ON_GROUND = 16  # landing-gear switch
NA = 17

# IMU sample layout (div, N, 6): gyro p q r [rad/s], accel x y z [m/s²], body FLU.
I_GYRO = slice(0, 3)
I_ACCEL = slice(3, 6)


@njit(cache=True)
def imu_kernel(prev, nxt, dt, g, bias, noise, sigma, walk, out):
    """IMU samples (N, 6) over one physics step from the states before/after it (N, NX).

    bias (N, 6) biases (advanced here by their random walk), noise (N, 12) unit normals (white
    noise, then the walk), sigma (2,) white σ (gyro, accel), walk (6,) walk σ per step.
    """
    for n in range(prev.shape[0]):
        for j in range(6):
            bias[n, j] += walk[j] * noise[n, 6 + j]
        a = prev[n]
        b = nxt[n]
        # attitude at mid-step (normalised average of the two quaternions: small steps)
        q0 = a[6] + b[6]
        q1 = a[7] + b[7]
        q2 = a[8] + b[8]
        q3 = a[9] + b[9]
        qn = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        q0 /= qn
        q1 /= qn
        q2 /= qn
        q3 /= qn
        fx = (b[3] - a[3]) / dt
        fy = (b[4] - a[4]) / dt
        fz = (b[5] - a[5]) / dt + g
        # body = Rᵀ world
        r11 = 1 - 2 * (q2 * q2 + q3 * q3)
        r12 = 2 * (q1 * q2 - q0 * q3)
        r13 = 2 * (q1 * q3 + q0 * q2)
        r21 = 2 * (q1 * q2 + q0 * q3)
        r22 = 1 - 2 * (q1 * q1 + q3 * q3)
        r23 = 2 * (q2 * q3 - q0 * q1)
        r31 = 2 * (q1 * q3 - q0 * q2)
        r32 = 2 * (q2 * q3 + q0 * q1)
        r33 = 1 - 2 * (q1 * q1 + q2 * q2)
        o = out[n]
        for j in range(3):
            o[j] = 0.5 * (a[10 + j] + b[10 + j]) + bias[n, j] + sigma[0] * noise[n, j]
        o[3] = r11 * fx + r21 * fy + r31 * fz + bias[n, 3] + sigma[1] * noise[n, 3]
        o[4] = r12 * fx + r22 * fy + r32 * fz + bias[n, 4] + sigma[1] * noise[n, 4]
        o[5] = r13 * fx + r23 * fy + r33 * fz + bias[n, 5] + sigma[1] * noise[n, 5]


@njit(cache=True)
def mag_kernel(states, field_enu, offset, noise, sigma, out):
    """Magnetometer (N, 3) in the body frame: Rᵀ m_world + offset + noise."""
    for n in range(states.shape[0]):
        s = states[n]
        q0, q1, q2, q3 = s[6], s[7], s[8], s[9]
        r11 = 1 - 2 * (q2 * q2 + q3 * q3)
        r12 = 2 * (q1 * q2 - q0 * q3)
        r13 = 2 * (q1 * q3 + q0 * q2)
        r21 = 2 * (q1 * q2 + q0 * q3)
        r22 = 1 - 2 * (q1 * q1 + q3 * q3)
        r23 = 2 * (q2 * q3 - q0 * q1)
        r31 = 2 * (q1 * q3 - q0 * q2)
        r32 = 2 * (q2 * q3 + q0 * q1)
        r33 = 1 - 2 * (q1 * q1 + q2 * q2)
        mx, my, mz = field_enu[0], field_enu[1], field_enu[2]
        out[n, 0] = r11 * mx + r21 * my + r31 * mz + offset[n, 0] + sigma * noise[n, 0]
        out[n, 1] = r12 * mx + r22 * my + r32 * mz + offset[n, 1] + sigma * noise[n, 1]
        out[n, 2] = r13 * mx + r23 * my + r33 * mz + offset[n, 2] + sigma * noise[n, 2]


class Avionics:
    """The sensor suite of N vehicles sharing one physics clock (see the module docstring).

    Per physics step: :meth:`imu_step` with the states before and after it (``BatchPlant`` and
    ``Plant`` keep the previous state in ``_next`` after a step). Per control period:
    :meth:`frame` with the time and the current states, which samples GPS, baro and mag when
    they are due and returns (the IMU samples since the last frame (k, N, 6), frame (N, NA)).
    """

    def __init__(self, params: AvionicsParams | None = None, *, n: int = 1, physics_hz: int,
                 control_hz: int, gravity_m_s2: float, rng: np.random.Generator | None = None):
        self.params = p = params or AvionicsParams()
        self.n = n
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.dt_s = 1.0 / physics_hz
        self.div = physics_hz // control_hz
        self.g = float(gravity_m_s2)
        imu = p.imu
        self._imu_sigma = np.array([imu.gyro_noise_density_rad_s_rt_hz,
                                    imu.accel_noise_density_m_s2_rt_hz]) * math.sqrt(physics_hz / 2)
        self._bias_walk = np.array([imu.gyro_bias_walk_rad_s_rt_s] * 3
                                   + [imu.accel_bias_walk_m_s2_rt_s] * 3) * math.sqrt(self.dt_s)
        turn_on = np.array([imu.gyro_bias_turn_on_rad_s] * 3 + [imu.accel_bias_turn_on_m_s2] * 3)
        self.imu_bias = self.rng.standard_normal((n, 6)) * turn_on  # the truth, world side
        self.imu = np.zeros((self.div, n, 6))
        self._k_imu = 0  # samples since the last frame
        self._block = 256  # unit normals drawn in blocks of this many steps
        self._imu_noise = np.zeros((self._block, n, 12))
        self._k_noise = self._block
        # GPS
        self._gps_period_us = 1_000_000 // p.gps.rate_hz
        self._gps_next_us = 0
        self._gps_queue: deque = deque()
        self._gps_err = self.rng.standard_normal((n, 3)) * np.array(
            [p.gps.horizontal_error_m] * 2 + [p.gps.vertical_error_m])
        self._gps_a = math.exp(-self._gps_period_us * 1e-6 / p.gps.error_time_constant_s)
        self._gps_a2 = math.exp(-self._gps_period_us * 1e-6 / p.gps.error_smoothing_s)
        # the smoothed error starts in its stationary distribution too (variance ≈ σ² τ/(τ+τs))
        self._gps_err2 = self._gps_err * math.sqrt(
            p.gps.error_time_constant_s / (p.gps.error_time_constant_s + p.gps.error_smoothing_s))
        self.gps_fix = True
        self._last_fix = np.zeros((n, 7))  # pos, vel, age
        # baro
        self._baro_period_us = 1_000_000 // p.baro.rate_hz
        self._baro_next_us = 0
        self.baro_drift_m = np.zeros(n)
        self._baro_z0: np.ndarray | None = None
        self._last_baro = np.zeros(n)
        # mag
        self._mag_period_us = 1_000_000 // p.mag.rate_hz
        self._mag_next_us = 0
        self._mag_field = p.mag.field_enu_gauss
        self._mag_offset = self.rng.standard_normal((n, 3)) * p.mag.offset_gauss
        self._last_mag = np.zeros((n, 3))
        self.frame_out = np.zeros((n, NA))
        self._flags_set = False
        self._mag_tmp = np.zeros((n, 3))
        # compile (or load from numba's cache) now
        z = np.zeros((1, pl.NX))
        z[0, 6] = 1.0
        imu_kernel(z, z, 1e-3, 10.0, np.zeros((1, 6)), np.zeros((1, 12)), np.ones(2),
                   np.zeros(6), np.zeros((1, 6)))
        mag_kernel(z, self._mag_field, np.zeros((1, 3)), np.zeros((1, 3)), 0.0, np.zeros((1, 3)))

    # --- requests from the simulation (ArduPilot's SIM_GPS_DISABLE) -------------------------
    def set_fix(self, fix: bool) -> None:
        """Drop (False) or restore (True) the GPS fix."""
        self.gps_fix = bool(fix)
        if not self.gps_fix:
            self._gps_queue.clear()

    # --- sampling ------------------------------------------------------------------------
    def imu_step(self, prev: np.ndarray, nxt: np.ndarray) -> None:
        """One IMU sample of each vehicle over the physics step from ``prev`` to ``nxt``."""
        if self._k_noise >= self._block:
            self.rng.standard_normal(out=self._imu_noise)
            self._k_noise = 0
        if self._k_imu >= self.div:
            raise RuntimeError("more IMU samples than a control period holds: call frame()")
        imu_kernel(prev, nxt, self.dt_s, self.g, self.imu_bias, self._imu_noise[self._k_noise],
                   self._imu_sigma, self._bias_walk, self.imu[self._k_imu])
        self._k_noise += 1
        self._k_imu += 1

    def frame(self, now_us: int, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(imu (k, N, 6): the k samples since the last frame, frame (N, NA)) at ``now_us``."""
        p = self.params
        out = self.frame_out
        imu = self.imu[:self._k_imu]
        self._k_imu = 0
        # one vehicle: its cells by scalar (issue 14: a column assignment costs ~2,500
        # instructions, a scalar's ~300); the arithmetic and the random draws are the same
        one = self.n == 1
        if self._flags_set:
            if one:
                out[0, A_GPS_NEW] = out[0, A_BARO_NEW] = out[0, A_MAG_NEW] = 0.0
            else:
                out[:, A_GPS_NEW] = 0.0
                out[:, A_BARO_NEW] = 0.0
                out[:, A_MAG_NEW] = 0.0
            self._flags_set = False
        head = self._gps_queue[0][0] if self._gps_queue else now_us + 1
        if (now_us < self._gps_next_us and now_us < self._baro_next_us
                and now_us < self._mag_next_us and now_us < head and self._baro_z0 is not None):
            _rpm_and_gear(states, out, one)  # nothing else due
            return imu, out
        self._flags_set = True
        # GPS: fixes computed on schedule, delivered lag_ms later
        while now_us >= self._gps_next_us:
            t_fix = self._gps_next_us
            self._gps_next_us += self._gps_period_us
            if not self.gps_fix:
                continue
            g = p.gps
            a = self._gps_a
            scale = np.array([g.horizontal_error_m] * 2 + [g.vertical_error_m])
            self._gps_err = a * self._gps_err + scale * math.sqrt(1 - a * a) * (
                self.rng.standard_normal((self.n, 3)))
            white = self.rng.standard_normal((self.n, 6)) * np.array(
                [g.horizontal_noise_m] * 2 + [g.vertical_noise_m] + [g.velocity_noise_m_s] * 3)
            fix = np.empty((self.n, 6))
            a2 = self._gps_a2
            self._gps_err2 = a2 * self._gps_err2 + (1.0 - a2) * self._gps_err
            fix[:, 0:3] = states[:, pl.POS] + self._gps_err2 + white[:, 0:3]
            fix[:, 3:6] = states[:, pl.VEL] + white[:, 3:6]
            self._gps_queue.append((t_fix + g.lag_ms * 1000, t_fix, fix))
        while self._gps_queue and self._gps_queue[0][0] <= now_us:
            _, t_fix, fix = self._gps_queue.popleft()
            out[:, A_GPS_POS] = fix[:, 0:3]
            out[:, A_GPS_VEL] = fix[:, 3:6]
            out[:, A_GPS_AGE_S] = (now_us - t_fix) * 1e-6
            out[:, A_GPS_NEW] = 1.0
        if one:
            out[0, A_GPS_FIX] = 1.0 if self.gps_fix else 0.0
        else:
            out[:, A_GPS_FIX] = 1.0 if self.gps_fix else 0.0
        # barometer
        if self._baro_z0 is None:
            self._baro_z0 = states[:, 2].copy()  # zeroed at boot
        while now_us >= self._baro_next_us:
            self._baro_next_us += self._baro_period_us
            b = p.baro
            if one:
                self.baro_drift_m[0] += b.drift_m_rt_s * math.sqrt(
                    self._baro_period_us * 1e-6) * self.rng.standard_normal(1)[0]
                out[0, A_BARO_ALT] = (states[0, 2] - self._baro_z0[0] + self.baro_drift_m[0]
                                      + b.noise_m * self.rng.standard_normal(1)[0])
                out[0, A_BARO_NEW] = 1.0
                continue
            self.baro_drift_m += b.drift_m_rt_s * math.sqrt(self._baro_period_us * 1e-6) * (
                self.rng.standard_normal(self.n))
            out[:, A_BARO_ALT] = (states[:, 2] - self._baro_z0 + self.baro_drift_m
                                  + b.noise_m * self.rng.standard_normal(self.n))
            out[:, A_BARO_NEW] = 1.0
        # magnetometer
        while now_us >= self._mag_next_us:
            self._mag_next_us += self._mag_period_us
            mag_kernel(states, self._mag_field, self._mag_offset,
                       self.rng.standard_normal((self.n, 3)), p.mag.noise_gauss, self._mag_tmp)
            out[:, A_MAG] = self._mag_tmp
            if one:
                out[0, A_MAG_NEW] = 1.0
            else:
                out[:, A_MAG_NEW] = 1.0
        _rpm_and_gear(states, out, one)
        return imu, out


def _rpm_and_gear(states: np.ndarray, out: np.ndarray, one: bool) -> None:
    """The frame's RPM and gear switch, every period (by scalar cells for one vehicle: a
    column assignment costs ~8x as much)."""
    if one:
        out[0, A_OMEGA0] = states[0, pl.OMEGA0]
        out[0, A_ON_GROUND] = states[0, pl.ON_GROUND]
    else:
        out[:, A_OMEGA0] = states[:, pl.OMEGA0]
        out[:, A_ON_GROUND] = states[:, pl.ON_GROUND]
