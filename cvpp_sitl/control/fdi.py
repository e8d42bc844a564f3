"""Onboard fault detection, isolation and estimation (FDI) of a stuck pitch servo, for N vehicles.

The detector sees what a flight controller has and nothing else: the pitch commands it sent
(:meth:`FaultDetector.command`), the gyro's body rates, the estimator's state (attitude, rates,
ω0, the touchdown switch: layout ``E_*`` of :mod:`cvpp_sitl.control.estimator`) and the actuator
readings of :mod:`cvpp_sitl.model.sensors` (the central motor's load torque; servo positions
only on a vehicle whose servos report them). Its thresholds follow from the sensors' declared
noise figures (:class:`FdiNoise`), not from one noise model. docs/fdi.md has the method, the
numbers and where it fails.

Method, per vehicle and control update (all of it one numba kernel over the N vehicles):

1. **Servo model.** A copy of the servo model (first-order lag, rate limit d_α, saturation)
   turns the commands into the pitches α_i the servos should have; after isolation the stuck
   propeller is held at the estimate ĉ.
2. **Residuals.** Two disturbance observers per body axis (state: rate and an unexplained
   angular acceleration d, double pole at the bandwidth) run on the gyro with the model's
   angular accelerations of eq. (2) from the modelled pitches (moments l·(f4 − f2), l·(f3 − f1),
   l·u4 of eqs (3)-(5), gyroscopic terms, rotational drag): the *fast* one (``fast_bandwidth_hz``)
   gives the residual d̂ [rad/s²] (zero in healthy flight up to noise), the *slow* one
   (``slow_bandwidth_hz``) gives innovations that are white under the healthy model. A gyro
   reading that is the mean rate over a window W (:attr:`FdiNoise.gyro_window_s`: the IMU's
   samples averaged over a control period) is predicted as such: it changed since the last one
   by this interval's moments and, with weight W / (2 dt), the previous interval's. The
   residual's σ is the noise's ⊕ ``moment_model_error`` times the fast observer's response to
   the model's own angular accelerations (what a gain error of eq. (2) would leave): the
   thresholds grow with what the vehicle is commanded to do.
3. **Hypotheses.** Propeller i stuck at c makes d on its axis (q for 1, 3; p for 2, 4) equal to
   s_i·(l/I)·b1·(c − α_i): a constant (from c) minus what its commands should have done. The
   constant is indistinguishable from a torque disturbance (a gust on an arm, a kick), but the
   second part is not: the residual must follow propeller i's command variations, with a known
   sign and gain. For each i, the high-passed command signature is passed through a noise-free
   copy of the slow observer ("shadow"), giving the innovation it would cause; its correlation
   with the actual innovations is a generalised likelihood ratio Λ_i (β = 1, "does not follow
   its command", against β = 0, exponential window ``window_s``), in units of the innovation
   variance, so Λ_i is dimensionless and its threshold independent of the noise level.
4. **Probe.** Opposite propellers (1 and 3, 2 and 4) are told apart only by their command
   variations that are *symmetric* within the pair (differential ones move both hypotheses
   alike). A small square wave in the pure-yaw direction (−δ, +δ, −δ, +δ) gives exactly that:
   it changes neither thrust nor roll/pitch moments and only a yaw moment that this vehicle
   barely feels (the reason it spins when a servo sticks), but a stuck servo does not follow
   its share and so leaves a roll or pitch residual with the tell-tale sign. It grows
   (``probe_boost``) from the first residual of an episode on, so that a jam where the servo
   already is (about 5σ per flip of the small probe) shows at the next flip; once suspected it
   also flips faster, for the onset regression.
5. **Decision.** ``suspected`` when the residual exceeds ``detect_sigma`` of its noise or a Λ
   exceeds ``suspect_llr``; ``isolated`` (propeller i) when Λ_i exceeds ``isolate_llr`` and every
   other Λ by ``separation_llr``; a suspicion that finds no propeller and fades for
   ``suspect_timeout_s`` goes back to healthy. The first time the residual passed
   ``first_sigma`` (or a Λ ``first_llr``) is the "first residual" of the episode.
6. **Estimate.** For each hypothesis c_i = F{α_i} + d̂/(s_i (l/I) b1), where F is the fast
   observer's response (a fast shadow), so the lags cancel; averaged over ``c_window_s``. After
   isolation the servo model holds ĉ, the residual measures c − ĉ and ĉ is refined with time
   constant ``refine_time_s``.
7. **Servo feedback** (when the vehicle has it): the servo reading minus the servo model,
   normalised by its noise, summed over ``feedback_window_s``: isolation as soon as one servo
   leaves its model by ``feedback_sigma``, with ĉ its reading.

Before flight, :class:`PreflightSweep` moves each servo in turn with the rotor spinning on the
ground and checks the central motor's load (eq. (4)) follows (or the servo's reading, if any).
"""

from __future__ import annotations

import hashlib
import marshal
import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from cvpp_sitl._kernels import njit
from cvpp_sitl.model.params import ActuatorSensorParams, NoiseParams, VehicleParams
from cvpp_sitl.model.sensors import A_MOTOR_LOAD, A_SERVO

from .estimator import E_OMEGA0, E_ON_GROUND, E_QUAT, E_RATES, E_VEL
from .gain_cache import cached_floats

STATUS_HEALTHY, STATUS_SUSPECTED, STATUS_ISOLATED = 0, 1, 2
STATUS_NAMES = ("healthy", "suspected", "isolated")

#: Body axis whose rate each propeller's thrust turns (0 roll p, 1 pitch q), and the sign of
#: that angular acceleration per unit thrust ("plus" layout, eq. (3): u2 = f3 − f1 drives q,
#: u3 = f4 − f2 drives p).
PROP_AXIS = np.array([1, 0, 1, 0], dtype=np.int64)
PROP_SIGN = np.array([-1.0, -1.0, 1.0, 1.0])
#: The probe's pattern: a pure yaw moment (the signs of u4, eq. (3)); no thrust, no roll/pitch.
PROBE_PATTERN = np.array([-1.0, 1.0, -1.0, 1.0])
_E_P = E_RATES.start  # estimate columns p, q, r
_E_Q = E_QUAT.start  # ... the attitude quaternion w, x, y, z
_E_V = E_VEL.start  # ... the velocity, world ENU
_A_SERVO0 = A_SERVO.start  # actuator reading columns of the four servos


@dataclass(frozen=True)
class FdiConfig:
    """Tuning of the detector (see the module docstring; docs/fdi.md says why each value)."""

    probe_amplitude_rad: float = 0.01  # δ of the pure-yaw probe; 0 = no probe
    probe_amplitude_feedback_rad: float = 0.02  # ... on a vehicle with servo feedback
    probe_hz: float = 6.25  # square-wave frequency (half period: a whole number of updates)
    probe_hz_feedback: float = 25.0  # ... on a vehicle with servo feedback (jams show sooner)
    probe_boost: float = 3.0  # probe amplitude factor while a fault is suspected ...
    probe_suspect_half_s: float = 0.04  # ... and its half period then ...
    probe_first_flip_s: float = 0.024  # ... the first flip this long into the suspicion
    fast_bandwidth_hz: float = 8.0  # residual observer
    slow_bandwidth_hz: float = 0.5  # innovation observer of the likelihood ratios
    highpass_hz: float = 1.0  # command signatures are high-passed at this corner
    window_s: float = 0.25  # exponential window of the likelihood ratios
    first_sigma: float = 3.0  # residual of the "first residual" [σ of the residual]
    detect_sigma: float = 7.0  # residual that raises a suspicion [σ]
    first_llr: float = 8.0  # Λ of the "first residual"
    suspect_llr: float = 15.0  # Λ that raises a suspicion
    isolate_llr: float = 25.0  # Λ_i needed to isolate propeller i ...
    separation_llr: float = 20.0  # ... and its lead over every other Λ_j ...
    c_sigma_max_rad: float = 0.01  # ... and its angle's standard error below this
    suspect_timeout_s: float = 2.0  # a suspicion without isolation ends after this long quiet
    refine_time_s: float = 0.1  # time constant of the refinement of ĉ after isolation
    # floor on the gyro σ: the torques the detector must not take for a fault (the soak's kicks,
    # up to 0.05 N·m: 0.4 rad/s², about 5σ of the residual with this floor; 0.005 let them reach
    # 7.4σ in the default world) and the model error of noise-free runs
    gyro_sigma_floor_rad_s: float = 0.007
    moment_model_error: float = 0.02  # the angular accelerations of eq. (2) trusted to this share
    velocity_sigma_floor_m_s: float = 0.01  # ... on the vertical velocity σ (wind, drag)
    load_floor_n_m: float = 1e-4  # ... on the motor load σ
    load_model_error: float = 0.02  # the load model (eq. (4)) trusted to this share of the load
    load_window_s: float = 0.012  # window of the load residual's detection
    airborne_altitude_m: float = 0.3  # below (or touching the ground) the detector rests ...
    # (a large negative value: it works at any altitude, e.g. in free air without a ground)
    # ... and runs its windowed ratios this long after leaving the ground (the slow observer's
    # start-up error decays as (1 + ωt) e^(−ωt) at ω = 2π·0.5 Hz: 53 % left at 0.5 s, 18 % at
    # 1 s; the ratios take what is left for a servo not following its commands),
    settle_s: float = 1.0
    settle_fast_s: float = 0.1  # ... its residuals, load check and onset regression this long
    feedback_window_s: float = 0.012  # servo feedback: window of the normalised energy
    feedback_sigma: float = 4.0  # ... isolation when its RMS exceeds this many σ
    feedback_first_sigma: float = 2.0  # ... a first residual (the probe grows) at this many σ
    feedback_floor_rad: float = 2e-4  # floor on the servo reading σ (model error)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            lo = -math.inf if f.name == "airborne_altitude_m" else 0.0  # any altitude: no ground
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= lo):
                raise ValueError(f"fdi {f.name} must be a finite number >= {lo:g}, got {v!r}")
        for name in ("probe_hz", "probe_hz_feedback", "fast_bandwidth_hz", "slow_bandwidth_hz",
                     "highpass_hz", "window_s", "refine_time_s", "gyro_sigma_floor_rad_s",
                     "velocity_sigma_floor_m_s", "feedback_window_s", "feedback_floor_rad",
                     "load_floor_n_m", "load_window_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"fdi {name} must be > 0, got {getattr(self, name)!r}")
        if not self.first_sigma <= self.detect_sigma:
            raise ValueError("fdi first_sigma must not exceed detect_sigma")
        if not self.feedback_first_sigma <= self.feedback_sigma:
            raise ValueError("fdi feedback_first_sigma must not exceed feedback_sigma")
        if not self.first_llr <= self.suspect_llr <= self.isolate_llr:
            raise ValueError("fdi thresholds must satisfy first_llr <= suspect_llr <= isolate_llr")


@dataclass(frozen=True)
class FdiNoise:
    """The sensors' declared noise figures (1σ), what the thresholds are derived from."""

    gyro_std_rad_s: float
    velocity_std_m_s: float = 0.0  # the vertical velocity reading
    motor_load_std_n_m: float = 0.0
    servo_feedback_std_rad: float = 0.0
    #: the gyro reading is the mean rate over this window up to its time (0: a sample at its
    #: time, as the paper's state sensors; one control period: the mean of the IMU's samples)
    gyro_window_s: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"fdi noise {f.name} must be a finite number >= 0, got {v!r}")

    @classmethod
    def of(cls, noise: NoiseParams, actuators: ActuatorSensorParams | None = None) -> FdiNoise:
        """The figures of the paper's full-state sensors and the actuator sensors."""
        act = actuators or ActuatorSensorParams()
        on = noise.enabled
        sig = noise.sigma()
        return cls(sig["rate_rad_s"], sig["vel_m_s"], act.motor_load_std_n_m if on else 0.0,
                   act.servo_feedback_std_rad if on else 0.0)


def observer_gains(bandwidth_hz: float, dt_s: float) -> tuple[float, float]:
    """Gains (k_w, k_d) of a rate + disturbance observer with a double pole at the bandwidth.

    Predict w⁻ = w + (f + d) dt, correct w = w⁻ + k_w ν, d = d + k_d ν with ν = z − w⁻: the
    error dynamics (I − K H) F has the characteristic polynomial (z − p)², p = exp(−2π B dt).
    """
    p = math.exp(-2.0 * math.pi * bandwidth_hz * dt_s)
    return 1.0 - p * p, (1.0 - p) ** 2 / dt_s


def observer_noise(k_w: float, k_d: float, dt_s: float, sigma: float) -> tuple[float, float]:
    """(innovation variance, std of d̂) of the observer under white gyro noise ``sigma``:
    :func:`_observer_noise`, computed once per argument set and kept on disk (``run`` then
    imports no SciPy: issue 14)."""
    from importlib import metadata

    code = hashlib.sha256(marshal.dumps(_observer_noise.__code__)).hexdigest()
    what = {"args": [float(k_w), float(k_d), float(dt_s), float(sigma)], "code": code,
            "libraries": [metadata.version("scipy"), np.__version__]}
    s, std = cached_floats("fdi-noise", what, lambda: _observer_noise(k_w, k_d, dt_s, sigma))
    return s, std


def _observer_noise(k_w: float, k_d: float, dt_s: float, sigma: float) -> tuple[float, float]:
    from scipy.linalg import solve_discrete_lyapunov

    F = np.array([[1.0, dt_s], [0.0, 1.0]])
    K = np.array([[k_w], [k_d]])
    H = np.array([[1.0, 0.0]])
    M = (np.eye(2) - K @ H) @ F
    P = solve_discrete_lyapunov(M, sigma**2 * (K @ K.T))
    S = float((H @ F @ P @ F.T @ H.T)[0, 0] + sigma**2)
    return S, math.sqrt(P[1, 1])


class FdiParams(NamedTuple):
    """Everything the kernel needs, computed once (units in the names)."""

    m_kg: float
    g: float
    kb: float  # translational drag k_β
    ix: float
    iy: float
    iz: float
    arm_m: float
    yaw_arm_m: float  # the factor of u4 in the yaw balance (l, the paper's form)
    k1: float
    k2: float
    k3: float
    k4: float
    kg: float
    asat_rad: float
    dmax_rad: float  # d_α·dt
    decay: float  # servo lag over one update
    kf_w: float
    kf_d: float
    ks_w: float
    ks_d: float
    hp: float  # high-pass coefficient of the command signatures
    lam: float  # window factor of Λ
    s_slow: float  # innovation variance of the slow observer [(rad/s)²]
    sigma_res: float  # std of the fast residual d̂ [rad/s²]
    moment_rel: float  # the model's angular accelerations trusted to this share
    first_sigma: float
    detect_sigma: float
    first_llr: float
    suspect_llr: float
    isolate_llr: float
    separation_llr: float
    timeout_us: float
    blip_us: float  # a first residual with no more evidence for this long was a blip
    min_samples: float  # the onset regression decides after this many samples ...
    c_sigma_max: float  # ... once the best hypothesis' c is known to this standard error [rad]
    gyro_lag: float  # W / (2 dt): the gyro reading is the mean rate over W before its time
    gyro_var: float  # variance of one gyro reading [(rad/s)²], floor included
    w_rot: float  # 1/gyro_var: weight of the rate channels in the onset regression
    w_vert: float  # 1/σ² of a vertical velocity reading, floor included
    load_var: float  # variance of one motor load reading [(N·m)²], floor included ...
    load_rel: float  # ... plus this share of the load (model error), squared
    lam_q: float  # window factor of the load residual
    refine: float  # dt / refine_time
    airborne_m: float
    settle_us: float
    settle_fast_us: float
    probe_rad: float
    probe_boost: float
    probe_half: int  # updates per probe half period
    probe_half_suspect: int  # ... while a fault is suspected
    probe_flip_updates: int  # the first flip comes this many updates into the suspicion
    feedback: bool
    fb_sigma_rad: float
    lam_fb: float
    fb_threshold: float  # on the windowed mean of z² (σ² units)
    fb_first: float  # ... of a first residual


#: FdiParams as the kernel gets it: a one-record array (cheap to pass, fields by name).
_INT_PARAMS = ("probe_half", "probe_half_suspect", "probe_flip_updates")
PARAMS_DTYPE = np.dtype([(name, np.int64 if name in _INT_PARAMS else
                          (np.bool_ if name == "feedback" else np.float64))
                         for name in FdiParams._fields])


def _pack(params: FdiParams) -> np.ndarray:
    rec = np.zeros(1, dtype=PARAMS_DTYPE)
    for name, value in zip(FdiParams._fields, params, strict=True):
        rec[name] = value
    return rec


#: Per-vehicle detector state (a numpy record array, one record per vehicle).
STATE_DTYPE = np.dtype([
    ("alpha", np.float64, 4),  # servo model: pitches at the end of the last interval [rad]
    ("abar_prev", np.float64, 4),  # ... their mean over the interval before it
    ("status", np.int64), ("prop", np.int64), ("c_hat", np.float64),
    ("t_first_us", np.int64), ("t_detect_us", np.int64), ("t_isolate_us", np.int64),
    ("t_active_us", np.int64), ("t_evidence_us", np.int64),
    ("w_prev", np.float64, 3),  # the estimated rates at the previous update
    ("fw", np.float64, 3), ("fd", np.float64, 3),  # fast observer per axis p, q, r
    ("sw", np.float64, 3), ("sd", np.float64, 3),  # slow observer
    ("hp_x", np.float64, 4), ("hp_y", np.float64, 4),  # high-pass of b1·α_i
    ("ss_e", np.float64, 4), ("ss_d", np.float64, 4),  # slow shadows of the signatures
    ("fs_e", np.float64, 4), ("fs_d", np.float64, 4),  # fast shadows of α_i
    ("ms_e", np.float64, 3), ("ms_d", np.float64, 3),  # fast shadows of the model's f per axis
    ("glr_c", np.float64, 4), ("glr_e", np.float64, 4),
    ("probe_k", np.int64), ("probe_sign", np.float64),
    ("fb_g", np.float64, 4), ("fb_c", np.float64, 4),
    # the onset regression (while a fault is suspected): channels p, q (gyro) and the vertical
    # velocity, since its start ...
    ("rg_n", np.float64), ("rg_t", np.float64), ("rg_st", np.float64), ("rg_stt", np.float64),
    ("rg_z0", np.float64, 3), ("rg_f", np.float64, 3),
    ("rg_su", np.float64, 3), ("rg_suu", np.float64, 3), ("rg_stu", np.float64, 3),
    # ... and per hypothesis and channel (its axis, vertical): P = Σ g b1 dt, Q = Σ g b1 α dt
    # and the sums of the line fit of Y = U + Q on P
    ("rg_p", np.float64, (4, 2)), ("rg_q", np.float64, (4, 2)), ("rg_sp", np.float64, (4, 2)),
    ("rg_spp", np.float64, (4, 2)), ("rg_sy", np.float64, (4, 2)),
    ("rg_syy", np.float64, (4, 2)), ("rg_spy", np.float64, (4, 2)),
    # ... the motor load: Σ w r² of its residual r, and per hypothesis Σ w, Σ w y, Σ w y² of
    # y_i = r + τ(α_i), which is τ(c) if propeller i is stuck at c
    ("rg_sqr", np.float64), ("rg_sw", np.float64), ("rg_sqy", np.float64, 4),
    ("rg_sqyy", np.float64, 4),
    ("lq", np.float64),  # windowed load residual [σ of one reading]
])

#: What the detector reports per vehicle (:attr:`FaultDetector.out`).
OUT_DTYPE = np.dtype([
    ("status", np.int64),  # STATUS_HEALTHY / _SUSPECTED / _ISOLATED
    ("prop", np.int64),  # isolated propeller 1..4, 0 = none
    ("c_hat_rad", np.float64),  # estimated stuck angle (nan until isolated)
    ("t_first_us", np.int64), ("t_detect_us", np.int64), ("t_isolate_us", np.int64),  # −1 none
    ("residual_rad_s2", np.float64, 3),  # unexplained angular acceleration p, q, r (fast d̂)
    ("residual_sigma_rad_s2", np.float64, 2),  # its σ on p, q now: noise ⊕ the model's error
    ("load_residual_n_m", np.float64),  # motor load reading − the model's Σ τ_i, eq. (4)
    ("llr", np.float64, 4),  # Λ_i: evidence that propeller i does not follow its command
    ("onset_llr", np.float64, 4),  # L_i of the onset regression (0 when not running)
    ("onset_llr_torque", np.float64, 2),  # L_d on the axes p, q: an unknown torque instead
    ("c_est_rad", np.float64, 4),  # the angle each hypothesis implies
    ("c_sigma_rad", np.float64, 4),  # ... and its standard error
    ("servo_residual", np.float64, 4),  # servo reading − model, windowed RMS [σ]; nan: none
    ("probe_rad", np.float64),  # probe amplitude for the next interval (0: off)
])


@njit(cache=True)
def _clip(v, lo, hi):
    return lo if v < lo else (hi if v > hi else v)


@njit(cache=True)
def _rest(s, o, p, z, now_us):
    """On the ground or below the airborne altitude: observers at the measurement, nothing
    accumulated; a suspicion ends, an isolation stays (the belief latches)."""
    for j in range(3):
        s.w_prev[j] = z[j]
        s.fw[j] = z[j]
        s.sw[j] = z[j]
        s.fd[j] = 0.0
        s.sd[j] = 0.0
        s.ms_e[j] = 0.0
        s.ms_d[j] = 0.0
        if j < 2:
            o.residual_sigma_rad_s2[j] = p.sigma_res
        o.residual_rad_s2[j] = 0.0
    for i in range(4):
        s.hp_x[i] = 0.0
        s.hp_y[i] = 0.0
        s.ss_e[i] = 0.0
        s.ss_d[i] = 0.0
        s.fs_e[i] = 0.0
        s.fs_d[i] = s.alpha[i]
        s.glr_c[i] = 0.0
        s.glr_e[i] = 0.0
        s.fb_g[i] = 0.0
        o.llr[i] = 0.0
    s.rg_n = 0.0
    s.lq = 0.0
    o.load_residual_n_m = 0.0
    s.t_active_us = now_us
    if s.status == 1:
        s.status = 0
    if s.status == 0:
        s.t_first_us = -1
        s.t_detect_us = -1


@njit(cache=True)
def _gain(p, i, b1):
    """d on propeller i's axis per radian of its pitch: s_i (l/I) b1 [rad/s² per rad]."""
    inertia = p.iy if PROP_AXIS[i] == 1 else p.ix
    return PROP_SIGN[i] * p.arm_m / inertia * b1


@njit(cache=True)
def _isolate(s, i, c, p, b1, now_us):
    """Isolate propeller i (0-based) at angle c. The fast observer's d̂ on its axis restarts at
    0: the new model (the stuck propeller held at c) explains what it was tracking, and its
    lagging estimate of the old residual would otherwise pull the refinement of c."""
    c = _clip(c, -p.asat_rad, p.asat_rad)
    s.fd[PROP_AXIS[i]] = 0.0
    s.status = 2
    s.prop = i + 1
    s.c_hat = c
    s.alpha[i] = c
    s.t_isolate_us = now_us
    s.rg_n = 0.0
    if s.t_detect_us < 0:
        s.t_detect_us = now_us
    if s.t_first_us < 0:
        s.t_first_us = now_us


@njit(cache=True)
def _onset_step(s, meas, fa, abar, ag, p, b1, r33, dt, load_r, load_w, alpha, b3, b4):
    """One sample of the onset regression (started when the fault is suspected, at k0).

    Channels: the body rates p, q (gyro) and the vertical velocity (``meas`` (3,)); ``fa`` (3,)
    the healthy model's p, q and vertical accelerations over the last interval. U_k = meas_k −
    meas_k0 − Σ f dt is what the healthy model does not explain. Under "propeller i stuck at c",
    on its axis and on the vertical, U_k = u0 + c P_k − Q_k + noise with P_k = Σ g b1 dt,
    Q_k = Σ g b1 α_i dt (g: the rate per unit thrust, :func:`_gain`, and r33/m vertically):
    a line fit of Y = U + Q on P with one c for both channels. The fault's onset step is the c
    part, fitted, so it biases no hypothesis; what tells them apart is how the residual
    follows each propeller's commands (the probe, the controller's reactions, the jitter) and
    the sign of the vertical part. The motor load adds a check per sample: y_i = r + τ(α_i)
    (r its residual, τ(α) = b3 α² + b4 α, eq. (5)) is τ(c) under propeller i stuck at c.
    """
    if s.rg_n == 0.0:
        s.rg_t = 0.0
        s.rg_st = 0.0
        s.rg_stt = 0.0
        for ch in range(3):
            s.rg_z0[ch] = meas[ch]
            s.rg_f[ch] = 0.0
            s.rg_su[ch] = 0.0
            s.rg_suu[ch] = 0.0
            s.rg_stu[ch] = 0.0
        s.rg_sqr = 0.0
        s.rg_sw = 0.0
        for i in range(4):
            s.rg_sqy[i] = 0.0
            s.rg_sqyy[i] = 0.0
            for k in range(2):
                s.rg_p[i, k] = 0.0
                s.rg_q[i, k] = 0.0
                s.rg_sp[i, k] = 0.0
                s.rg_spp[i, k] = 0.0
                s.rg_sy[i, k] = 0.0
                s.rg_syy[i, k] = 0.0
                s.rg_spy[i, k] = 0.0
    else:
        s.rg_t += dt
        for ch in range(3):
            s.rg_f[ch] += fa[ch] * dt
        gz = r33 * b1 / p.m_kg
        for i in range(4):
            g = _gain(p, i, b1)
            s.rg_p[i, 0] += g * dt
            s.rg_q[i, 0] += g * ag[i] * dt
            s.rg_p[i, 1] += gz * dt
            s.rg_q[i, 1] += gz * abar[i] * dt
    s.rg_n += 1.0
    t = s.rg_t
    s.rg_st += t
    s.rg_stt += t * t
    for ch in range(3):
        u = meas[ch] - s.rg_z0[ch] - s.rg_f[ch]
        s.rg_su[ch] += u
        s.rg_suu[ch] += u * u
        s.rg_stu[ch] += t * u
    s.rg_sqr += load_w * load_r * load_r
    s.rg_sw += load_w
    for i in range(4):
        y = load_r + b3 * alpha[i] * alpha[i] + b4 * alpha[i]
        s.rg_sqy[i] += load_w * y
        s.rg_sqyy[i] += load_w * y * y
    for i in range(4):
        for k in range(2):
            ch = PROP_AXIS[i] if k == 0 else 2
            y = meas[ch] - s.rg_z0[ch] - s.rg_f[ch] + s.rg_q[i, k]
            x = s.rg_p[i, k]
            s.rg_sp[i, k] += x
            s.rg_spp[i, k] += x * x
            s.rg_sy[i, k] += y
            s.rg_syy[i, k] += y * y
            s.rg_spy[i, k] += x * y


@njit(cache=True)
def _line_rss(n, sx, sxx, sy, syy, sxy):
    """(residual sum of squares, slope) of the least-squares line y = a + b x."""
    vx = sxx - sx * sx / n
    vy = syy - sy * sy / n
    cxy = sxy - sx * sy / n
    if vx <= 1e-300:
        return vy, 0.0
    return max(vy - cxy * cxy / vx, 0.0), cxy / vx


@njit(cache=True)
def _onset_llr(s, o, p, b3, b4):
    """L_i (propeller i stuck) and L_d (an unknown torque and vertical force, per axis: the load
    says "healthy" then) against "healthy", as log-likelihood ratios (×2) of the weighted fits;
    out.c_est_rad the c of each propeller's fit."""
    n = s.rg_n
    w = (p.w_rot, p.w_rot, p.w_vert)
    rss0 = np.empty(3)
    rss_d = np.empty(3)
    for ch in range(3):
        rss0[ch] = w[ch] * max(s.rg_suu[ch] - s.rg_su[ch] * s.rg_su[ch] / n, 0.0)
        r, _ = _line_rss(n, s.rg_st, s.rg_stt, s.rg_su[ch], s.rg_suu[ch], s.rg_stu[ch])
        rss_d[ch] = w[ch] * r
    for a in range(2):
        o.onset_llr_torque[a] = rss0[a] + rss0[2] - rss_d[a] - rss_d[2]
    for i in range(4):
        num = 0.0
        den = 0.0
        yy = 0.0
        for k in range(2):
            wk = p.w_rot if k == 0 else p.w_vert
            num += wk * (s.rg_spy[i, k] - s.rg_sp[i, k] * s.rg_sy[i, k] / n)
            den += wk * (s.rg_spp[i, k] - s.rg_sp[i, k] * s.rg_sp[i, k] / n)
            yy += wk * (s.rg_syy[i, k] - s.rg_sy[i, k] * s.rg_sy[i, k] / n)
        if den <= 1e-300:
            o.onset_llr[i] = 0.0
            o.c_est_rad[i] = np.nan
            o.c_sigma_rad[i] = np.inf
            continue
        # RSS(c) = yy − 2 c num + c² den (rates, vertical) + Σ w (y_i − τ(c))² (the load, with
        # τ(c) = b3 c² + b4 c): minimised by Gauss-Newton from the linear channels' c.
        c = num / den
        info = den
        for _ in range(3):
            tau = b3 * c * c + b4 * c
            dtau = 2.0 * b3 * c + b4
            grad = c * den - num + dtau * (tau * s.rg_sw - s.rg_sqy[i])
            info = den + dtau * dtau * s.rg_sw
            c = _clip(c - grad / info, -p.asat_rad, p.asat_rad)
        tau = b3 * c * c + b4 * c
        rss = max(yy - 2.0 * c * num + c * c * den, 0.0)
        rss_q = max(s.rg_sqyy[i] - 2.0 * tau * s.rg_sqy[i] + tau * tau * s.rg_sw, 0.0)
        o.onset_llr[i] = rss0[PROP_AXIS[i]] + rss0[2] - rss + s.rg_sqr - rss_q
        o.c_est_rad[i] = c
        o.c_sigma_rad[i] = 1.0 / math.sqrt(info)


@njit(cache=True)
def fdi_kernel(gyro, vel_up, est, act, cmd, st, out, params, now_us, dt):
    """One detector update for N vehicles (module docstring). gyro (N, 3) body rates [rad/s],
    vel_up (N,) measured vertical velocity, world up [m/s] (nan: none this update; the
    vertical channel then adds nothing), est (N, NE), act (N, NA), cmd (N, 4) the pitch
    commands held over the last interval,
    st (N,) STATE_DTYPE, out (N,) OUT_DTYPE, params (1,) PARAMS_DTYPE, now_us, dt [s]."""
    p = params[0]
    abar = np.empty(4)
    ag = np.empty(4)
    nu = np.empty(3)
    fa = np.empty(3)
    meas = np.empty(3)
    for n in range(gyro.shape[0]):
        s = st[n]
        o = out[n]
        e = est[n]
        z = gyro[n]
        w0 = e[E_OMEGA0]
        b1 = p.k1 * w0 * w0
        b3 = p.k3 * w0 * w0
        b4 = p.k4 * w0
        stuck = s.prop - 1 if s.status == 2 else -1
        # 1. servo model over the last interval; mid-interval pitch for the moments.
        for i in range(4):
            a_old = s.alpha[i]
            if i == stuck:
                a_new = s.c_hat
            else:
                target = _clip(cmd[n, i], -p.asat_rad, p.asat_rad)
                lagged = target + (a_old - target) * p.decay
                a_new = a_old + _clip(lagged - a_old, -p.dmax_rad, p.dmax_rad)
            s.alpha[i] = a_new
            abar[i] = 0.5 * (a_old + a_new)
            # ... and the pitches behind the gyro reading's change: a reading that is the mean
            # rate over a window W before its time changed since the last one by what the
            # interval's and, with weight W / (2 dt), the previous interval's moments did
            ag[i] = abar[i] + p.gyro_lag * (s.abar_prev[i] - abar[i])
            s.abar_prev[i] = abar[i]
        flying = e[E_ON_GROUND] < 0.5 and e[2] > p.airborne_m and b1 > 0.0
        if not flying:
            _rest(s, o, p, z, now_us)
            _report(s, o, p, False)
            continue
        # 2. model angular accelerations over the interval, eqs (2)-(5), with the estimated rates
        # at its middle (the mean of its ends: the drag and gyroscopic terms are quadratic) and
        # the pitches ag behind the gyro reading.
        pr = 0.5 * (e[_E_P] + s.w_prev[0])
        qr = 0.5 * (e[_E_P + 1] + s.w_prev[1])
        rr = 0.5 * (e[_E_P + 2] + s.w_prev[2])
        for j in range(3):
            s.w_prev[j] = e[_E_P + j]
        u4 = 0.0
        for i in range(4):
            t = b3 * ag[i] * ag[i] + b4 * ag[i]
            u4 += t if (i == 1 or i == 3) else -t
        fa[0] = ((p.iy - p.iz) * qr * rr + p.arm_m * b1 * (ag[3] - ag[1])
                 - p.kg * pr * abs(pr)) / p.ix
        fa[1] = ((p.iz - p.ix) * rr * pr + p.arm_m * b1 * (ag[2] - ag[0])
                 - p.kg * qr * abs(qr)) / p.iy
        fa[2] = ((p.ix - p.iy) * pr * qr + p.yaw_arm_m * u4 - p.kg * rr * abs(rr)) / p.iz
        qx = e[_E_Q + 1]
        qy = e[_E_Q + 2]
        r33 = 1.0 - 2.0 * (qx * qx + qy * qy)
        vz = e[_E_V + 2]
        # vertical: eq. (1) along world z with the modelled thrust and the estimated velocity
        az = (r33 * b1 * (abar[0] + abar[1] + abar[2] + abar[3])
              - p.kb * vz * abs(vz)) / p.m_kg - p.g
        for j in range(3):
            wm = s.fw[j] + (fa[j] + s.fd[j]) * dt
            v = z[j] - wm
            s.fw[j] = wm + p.kf_w * v
            s.fd[j] += p.kf_d * v
            wm = s.sw[j] + (fa[j] + s.sd[j]) * dt
            v = z[j] - wm
            s.sw[j] = wm + p.ks_w * v
            s.sd[j] += p.ks_d * v
            nu[j] = v
            o.residual_rad_s2[j] = s.fd[j]
            # what d̂ would read if the model's f were wrong by 100 %: its share moment_rel is
            # the residual's model error now (a gain error of eq. (2) shows through the same
            # observer), added to the noise's σ in the decision
            ev = s.ms_e[j] + (fa[j] - s.ms_d[j]) * dt
            s.ms_e[j] = (1.0 - p.kf_w) * ev
            s.ms_d[j] += p.kf_d * ev
            if j < 2:
                m = p.moment_rel * s.ms_d[j]
                o.residual_sigma_rad_s2[j] = math.sqrt(p.sigma_res * p.sigma_res + m * m)
        # 3. hypotheses: shadows and windowed likelihood ratios (the cheap, always-on test).
        # The windowed ratios wait for the slow observer to settle; the residuals, the load and
        # the onset regression only for the fast one.
        settled = now_us - s.t_active_us >= p.settle_us
        awake = now_us - s.t_active_us >= p.settle_fast_us
        for i in range(4):
            g = _gain(p, i, 1.0)
            x = b1 * ag[i]
            s.hp_y[i] = p.hp * (s.hp_y[i] + x - s.hp_x[i])
            s.hp_x[i] = x
            sig = -g * s.hp_y[i]  # what d would gain from this propeller not following
            ev = s.ss_e[i] + (sig - s.ss_d[i]) * dt
            s.ss_e[i] = (1.0 - p.ks_w) * ev
            s.ss_d[i] += p.ks_d * ev
            ev2 = s.fs_e[i] + (ag[i] - s.fs_d[i]) * dt
            s.fs_e[i] = (1.0 - p.kf_w) * ev2
            s.fs_d[i] += p.kf_d * ev2
            if settled:
                s.glr_c[i] = p.lam * s.glr_c[i] + nu[PROP_AXIS[i]] * ev
                s.glr_e[i] = p.lam * s.glr_e[i] + ev * ev
            o.llr[i] = (2.0 * s.glr_c[i] - s.glr_e[i]) / p.s_slow if settled else -np.inf
        fb = _feedback(s, o, act[n], p)
        if awake:
            meas[0] = z[0]
            meas[1] = z[1]
            # a missing vertical reading: the model's own prediction (adds no evidence)
            meas[2] = vel_up[n] if vel_up[n] == vel_up[n] else (
                s.rg_z0[2] + s.rg_f[2] + az * dt if s.rg_n > 0.0 else 0.0)
            fa[2] = az
            # the motor load against eq. (4) at the modelled pitches (the reading's instant)
            q_model = 0.0
            for i in range(4):
                a = s.alpha[i]
                q_model += p.k2 * w0 * w0 + b3 * a * a + b4 * a
            q_meas = act[n, A_MOTOR_LOAD]
            if q_meas == q_meas:
                load_r = q_meas - q_model
                load_w = 1.0 / (p.load_var + (p.load_rel * q_model) ** 2)
            else:
                load_r = 0.0
                load_w = 0.0
            o.load_residual_n_m = load_r
            s.lq = p.lam_q * s.lq + (1.0 - p.lam_q) * load_r * math.sqrt(load_w)
            zq = abs(s.lq) / math.sqrt((1.0 - p.lam_q) / (1.0 + p.lam_q))
            _decide(s, o, p, now_us, dt, b1, b3, b4, r33, meas, fa, abar, ag, fb, load_r, load_w,
                    zq)
        else:
            for i in range(4):
                o.onset_llr[i] = 0.0
                o.c_est_rad[i] = np.nan
        _report(s, o, p, awake)


@njit(cache=True)
def _feedback(s, o, a, p):
    """Servo readings against the model: windowed mean of z² per servo; nan without feedback."""
    if not p.feedback:
        for i in range(4):
            o.servo_residual[i] = np.nan
        return np.nan
    worst = 0.0
    for i in range(4):
        zf = (a[_A_SERVO0 + i] - s.alpha[i]) / p.fb_sigma_rad
        s.fb_g[i] = p.lam_fb * s.fb_g[i] + (1.0 - p.lam_fb) * zf * zf
        s.fb_c[i] = p.lam_fb * s.fb_c[i] + (1.0 - p.lam_fb) * a[_A_SERVO0 + i]
        o.servo_residual[i] = math.sqrt(s.fb_g[i])
        worst = max(worst, s.fb_g[i])
    return worst


@njit(cache=True)
def _decide(s, o, p, now_us, dt, b1, b3, b4, r33, meas, fa, abar, ag, fb_worst, load_r, load_w,
            zq):
    """Steps 5-7 of the module docstring: suspicion, isolation, refinement."""
    if s.status == 2:
        i = s.prop - 1
        if p.feedback:
            s.c_hat = _clip(s.fb_c[i], -p.asat_rad, p.asat_rad)
        else:
            s.c_hat = _clip(s.c_hat + p.refine * s.fd[PROP_AXIS[i]] / _gain(p, i, b1),
                            -p.asat_rad, p.asat_rad)
        s.alpha[i] = s.c_hat
        for i in range(4):
            o.onset_llr[i] = 0.0
            o.c_est_rad[i] = np.nan
        return
    res = max(max(abs(s.fd[0]) / o.residual_sigma_rad_s2[0],
                  abs(s.fd[1]) / o.residual_sigma_rad_s2[1]), zq)
    top = max(max(o.llr[0], o.llr[1]), max(o.llr[2], o.llr[3]))
    if res >= p.first_sigma or top >= p.first_llr or fb_worst >= p.fb_first:
        s.t_evidence_us = now_us
        if s.t_first_us < 0:
            s.t_first_us = now_us
            if s.status == 0:  # the probe grows, its first flip soon (see the suspicion below;
                # with servo feedback at the next update: one flip shows a jam there)
                s.probe_k = (p.probe_half - 1 if p.feedback
                             else p.probe_half - p.probe_flip_updates)
    elif s.status == 0 and s.t_first_us >= 0 and now_us - s.t_evidence_us > p.blip_us:
        s.t_first_us = -1  # a blip: not an episode
    if p.feedback and fb_worst >= p.fb_threshold:
        worst = 0
        for i in range(1, 4):
            if s.fb_g[i] > s.fb_g[worst]:
                worst = i
        _isolate(s, worst, s.fb_c[worst], p, b1, now_us)
        return
    if s.status == 0 and (res >= p.detect_sigma or top >= p.suspect_llr):
        s.status = 1
        s.t_detect_us = now_us
        s.rg_n = 0.0  # the onset regression starts now
        # ... and the probe flips two updates later (then flips faster): a flip inside the
        # regression's window, where it cannot pass for a change of c
        s.probe_k = p.probe_half_suspect - p.probe_flip_updates
    if s.status == 1:
        _onset_step(s, meas, fa, abar, ag, p, b1, r33, dt, load_r, load_w, s.alpha, b3, b4)
        _onset_llr(s, o, p, b3, b4)
        best = 0
        for i in range(1, 4):
            if o.onset_llr[i] > o.onset_llr[best]:
                best = i
        second = -1e300
        for i in range(4):
            if i != best:
                second = max(second, o.onset_llr[i])
        lead = o.onset_llr[best] - max(second, o.onset_llr_torque[PROP_AXIS[best]])
        if (s.rg_n >= p.min_samples and o.onset_llr[best] >= p.isolate_llr
                and lead >= p.separation_llr and o.c_sigma_rad[best] <= p.c_sigma_max):
            _isolate(s, best, o.c_est_rad[best], p, b1, now_us)
            return
    else:
        for i in range(4):
            o.onset_llr[i] = 0.0
            o.c_est_rad[i] = np.nan
    if s.status == 1 and now_us - s.t_evidence_us > p.timeout_us:
        s.status = 0
        s.t_first_us = -1
        s.t_detect_us = -1
        s.rg_n = 0.0


@njit(cache=True)
def _report(s, o, p, settled):
    o.status = s.status
    o.prop = s.prop if s.status == 2 else 0
    o.c_hat_rad = s.c_hat if s.status == 2 else np.nan
    o.t_first_us = s.t_first_us
    o.t_detect_us = s.t_detect_us
    o.t_isolate_us = s.t_isolate_us if s.status == 2 else -1
    # probe for the next interval: while flying and not isolated
    if s.status == 2 or not settled or p.probe_rad == 0.0:
        o.probe_rad = 0.0
        return
    # boosted from the first residual of an episode on (a suspicion, or the 3σ before one)
    boost = s.status == 1 or s.t_first_us >= 0
    s.probe_k += 1
    # (flipping faster once suspected, for the onset regression; before that at its own pace:
    # a 12.5 Hz square wave is more than the 8 Hz residual observer follows)
    if s.probe_k >= (p.probe_half_suspect if s.status == 1 and not p.feedback
                     else p.probe_half):
        s.probe_k = 0
        s.probe_sign = -s.probe_sign
    amp = p.probe_rad * (p.probe_boost if boost else 1.0)
    o.probe_rad = amp * s.probe_sign


@njit(cache=True)
def probe_kernel(cmd, amp, lim):
    """cmd (N, 4) += amp (N,) × PROBE_PATTERN, within ±lim (in place)."""
    for n in range(cmd.shape[0]):
        if amp[n] != 0.0:
            for i in range(4):
                cmd[n, i] = _clip(cmd[n, i] + amp[n] * PROBE_PATTERN[i], -lim, lim)


class FaultDetector:
    """The detector for N vehicles (N = 1 for a single flight); see the module docstring.

    Per control update: :meth:`update` with the gyro, the estimate and the actuator readings;
    then the controller runs; :meth:`probe` adds the probe to its pitch commands (in place);
    :meth:`command` records the commands sent. :attr:`out` (a record array, ``OUT_DTYPE``) is
    what the rest of the vehicle reads: status, propeller, ĉ, the times, the residuals.
    """

    def __init__(self, vehicle: VehicleParams, noise: FdiNoise, *, n: int = 1,
                 control_hz: int = 250, config: FdiConfig | None = None,
                 servo_feedback: bool = False):
        self.vehicle = vehicle
        self.noise = noise
        self.config = cfg = config or FdiConfig()
        self.n = n
        self.servo_feedback = bool(servo_feedback)
        self.dt_s = dt = 1.0 / control_hz
        probe_hz = cfg.probe_hz_feedback if servo_feedback else cfg.probe_hz
        half = control_hz / (2.0 * probe_hz)
        if abs(half - round(half)) > 1e-9 or round(half) < 1:
            raise ValueError(f"the probe's half period must be a whole number of control "
                             f"updates: {probe_hz:g} Hz at {control_hz} Hz gives {half:g}")
        sigma = math.hypot(noise.gyro_std_rad_s, cfg.gyro_sigma_floor_rad_s)
        sigma_v = math.hypot(noise.velocity_std_m_s, cfg.velocity_sigma_floor_m_s)
        kf = observer_gains(cfg.fast_bandwidth_hz, dt)
        ks = observer_gains(cfg.slow_bandwidth_hz, dt)
        s_slow, _ = observer_noise(*ks, dt, sigma)
        _, sigma_res = observer_noise(*kf, dt, sigma)
        #: the residual's standard deviation in healthy flight [rad/s²], from the gyro's σ
        self.residual_sigma_rad_s2 = sigma_res
        self.innovation_variance = s_slow
        v = vehicle
        fc = v.servo_cutoff_hz
        lam_fb = math.exp(-dt / cfg.feedback_window_s)
        self.params = FdiParams(
            m_kg=v.mass_kg, g=v.gravity_m_s2, kb=v.drag_linear_n_s2_m2,
            ix=v.inertia_x_kg_m2, iy=v.inertia_y_kg_m2, iz=v.inertia_z_kg_m2,
            arm_m=v.arm_length_m, yaw_arm_m=v.arm_length_m, k1=v.k1_force, k2=v.k2_torque,
            k3=v.k3_torque,
            k4=v.k4_torque, kg=v.drag_rotational_n_m_s2, asat_rad=v.pitch_limit_rad,
            dmax_rad=v.pitch_rate_limit_rad_s * dt,
            decay=math.exp(-2.0 * math.pi * fc * dt) if fc > 0.0 else 0.0,
            kf_w=kf[0], kf_d=kf[1], ks_w=ks[0], ks_d=ks[1],
            hp=1.0 / (1.0 + 2.0 * math.pi * cfg.highpass_hz * dt),
            lam=math.exp(-dt / cfg.window_s),
            s_slow=s_slow, sigma_res=sigma_res, moment_rel=cfg.moment_model_error,
            first_sigma=cfg.first_sigma,
            detect_sigma=cfg.detect_sigma, first_llr=cfg.first_llr,
            suspect_llr=cfg.suspect_llr, isolate_llr=cfg.isolate_llr,
            separation_llr=cfg.separation_llr, timeout_us=cfg.suspect_timeout_s * 1e6,
            gyro_lag=min(max(noise.gyro_window_s, 0.0), dt) / (2.0 * dt),
            blip_us=0.1e6, min_samples=5.0, c_sigma_max=cfg.c_sigma_max_rad, gyro_var=sigma * sigma,
            w_rot=1.0 / (sigma * sigma), w_vert=1.0 / sigma_v**2,
            load_var=noise.motor_load_std_n_m**2 + cfg.load_floor_n_m**2,
            load_rel=cfg.load_model_error, lam_q=math.exp(-dt / cfg.load_window_s),
            refine=min(1.0, dt / cfg.refine_time_s), airborne_m=cfg.airborne_altitude_m,
            settle_us=cfg.settle_s * 1e6,
            settle_fast_us=min(cfg.settle_fast_s, cfg.settle_s) * 1e6,
            probe_rad=cfg.probe_amplitude_feedback_rad if servo_feedback
            else cfg.probe_amplitude_rad,
            probe_boost=cfg.probe_boost, probe_half=int(round(half)),
            probe_half_suspect=max(1, round(cfg.probe_suspect_half_s * control_hz)),
            probe_flip_updates=max(1, min(round(cfg.probe_first_flip_s * control_hz),
                                          round(cfg.probe_suspect_half_s * control_hz))),
            feedback=self.servo_feedback,
            fb_sigma_rad=math.hypot(noise.servo_feedback_std_rad, cfg.feedback_floor_rad),
            lam_fb=lam_fb, fb_threshold=cfg.feedback_sigma**2,
            fb_first=cfg.feedback_first_sigma**2 if servo_feedback else math.inf,
        )
        self._params = _pack(self.params)
        self.state = np.zeros(n, dtype=STATE_DTYPE)
        self.out = np.zeros(n, dtype=OUT_DTYPE)
        self._probe = self.out["probe_rad"]  # a view
        self._cmd = np.zeros((n, 4))
        self._last_us: int | None = None
        self.reset()
        # Compile (or load from numba's cache) the kernel now, not in the first update.
        st = np.zeros(1, dtype=STATE_DTYPE)
        st["probe_sign"] = 1.0
        fdi_kernel(np.zeros((1, 3)), np.zeros(1), np.zeros((1, 16)), np.zeros((1, 5)),
                   np.zeros((1, 4)),
                   st, np.zeros(1, dtype=OUT_DTYPE), self._params, 0, dt)
        probe_kernel(np.zeros((1, 4)), np.zeros(1), 0.3)

    def reset(self) -> None:
        """Healthy, nothing seen (as at power-up)."""
        self.state[:] = 0
        for name in ("t_first_us", "t_detect_us", "t_isolate_us"):
            self.state[name] = -1
        self.state["probe_sign"] = 1.0
        self.out[:] = 0
        for name in ("t_first_us", "t_detect_us", "t_isolate_us"):
            self.out[name] = -1
        self.out["residual_sigma_rad_s2"] = self.residual_sigma_rad_s2
        self.out["c_hat_rad"] = np.nan
        self._last_us = None

    def update(self, now_us: int, gyro_rad_s: np.ndarray, vel_up_m_s: np.ndarray,
               est: np.ndarray, actuators: np.ndarray) -> np.ndarray:
        """One update from the gyro (N, 3), the measured vertical velocity (N,) (world up; nan
        where there is no reading this update), the estimate (N, NE) and the actuator readings
        (N, NA); returns :attr:`out`."""
        if self._last_us is None:
            dt = self.dt_s
        else:
            dt = min(max((now_us - self._last_us) * 1e-6, 1e-6), 0.1)
        self._last_us = now_us
        fdi_kernel(gyro_rad_s, vel_up_m_s, est, actuators, self._cmd, self.state, self.out,
                   self._params, now_us, dt)
        return self.out

    def probe(self, pitch_cmd_rad: np.ndarray) -> np.ndarray:
        """Add the probe (pure yaw, :data:`PROBE_PATTERN`) to the commands (N, 4), in place."""
        probe_kernel(pitch_cmd_rad, self._probe, self.vehicle.pitch_limit_rad)
        return pitch_cmd_rad

    def command(self, pitch_cmd_rad: np.ndarray) -> None:
        """The pitch commands (N, 4) [rad] sent to the servos after this update."""
        self._cmd[:] = pitch_cmd_rad

    def seed_servo_model(self, pitch_rad: np.ndarray) -> None:
        """Start the servo model at these pitches (N, 4), e.g. a vehicle started in the air."""
        self.state["alpha"][:] = pitch_rad
        self.state["abar_prev"][:] = pitch_rad
        self._cmd[:] = pitch_rad

    def isolated(self, index: int = 0) -> tuple[int, float] | None:
        """(propeller, ĉ) of vehicle ``index`` once isolated, else None."""
        o = self.out[index]
        return (int(o["prop"]), float(o["c_hat_rad"])) if o["status"] == STATUS_ISOLATED else None


@dataclass(frozen=True)
class SweepConfig:
    """The pre-flight servo sweep (:class:`PreflightSweep`)."""

    angle_rad: float = 0.1  # each servo goes to +angle, then −angle (the others at 0)
    settle_s: float = 0.06  # wait this long after each move (servo lag 1/(2π f_c) ~ 16 ms) ...
    hold_s: float = 0.06  # ... then average the readings over this long
    pass_fraction: float = 0.5  # the reading must change by at least this share of the model's

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"sweep {f.name} must be a finite number > 0, got {v!r}")
        if not self.pass_fraction < 1.0:
            raise ValueError("sweep pass_fraction must be < 1")


class PreflightSweep:
    """Before flight: does each pitch servo follow a sweep? (one vehicle, on the ground)

    With the vehicle armed on the ground and the rotor at its speed (the controller holds its
    spin-up, pitches 0: no lift), each servo in turn is commanded to +``angle_rad`` and to
    −``angle_rad`` while the others stay at 0. The central motor's load torque is Σ τ_i of
    eq. (4), so between the two holds it should change by what the servo model predicts,
    ≈ 2 k4 ω0 · angle (the k3 terms cancel): a servo that does not move leaves the load
    unchanged. With servo feedback the servo's own reading is compared instead. Holding the
    vehicle on the ground, one propeller at 0.1 rad lifts 1.4 N of a 10 N vehicle at
    707.7 rad/s: it stays down. The thresholds follow from the load sensor's noise: the
    difference of two means of ``hold_s`` is expected at tens of σ.
    """

    def __init__(self, vehicle: VehicleParams, control_hz: int = 250,
                 config: SweepConfig | None = None, servo_feedback: bool = False):
        self.vehicle = vehicle
        self.config = cfg = config or SweepConfig()
        self.servo_feedback = servo_feedback
        self._settle = max(1, round(cfg.settle_s * control_hz))
        self._hold = max(1, round(cfg.hold_s * control_hz))
        fc = vehicle.servo_cutoff_hz
        self._decay = math.exp(-2.0 * math.pi * fc / control_hz) if fc > 0.0 else 0.0
        self._dmax = vehicle.pitch_rate_limit_rad_s / control_hz
        self.active = False
        self.failure: str | None = None  # the last sweep's verdict (None: passed or not run)
        self.failed_prop: int | None = None  # ... the propeller that failed it
        self._k = 0
        self._alpha = np.zeros(4)
        self._cmd = np.zeros(4)
        self._sums = np.zeros((4, 2, 2))  # prop, (+, −), (measured, model)

    @property
    def steps(self) -> int:
        """Control updates one sweep takes."""
        return 8 * (self._settle + self._hold)

    def start(self) -> None:
        self.active = True
        self.failure = None
        self.failed_prop = None
        self._k = 0
        self._alpha[:] = 0.0
        self._cmd[:] = 0.0
        self._sums[:] = 0.0

    def _load(self, alpha: np.ndarray, w0: float) -> float:
        v = self.vehicle
        return float(np.sum(v.k2_torque * w0 * w0 + v.k3_torque * w0 * w0 * alpha * alpha
                            + v.k4_torque * w0 * alpha))  # eq. (4)

    def update(self, actuators: np.ndarray, omega0_rad_s: float) -> np.ndarray | None:
        """One control update with this update's actuator readings (NA,); returns the pitch
        commands (4,) to send until the next update, or None once the sweep is over (then
        :attr:`failure` says what failed, None if all four servos followed)."""
        if not self.active:
            return None
        # servo model over the last interval (the commands this class sent)
        target = np.clip(self._cmd, -self.vehicle.pitch_limit_rad, self.vehicle.pitch_limit_rad)
        lagged = target + (self._alpha - target) * self._decay
        self._alpha += np.clip(lagged - self._alpha, -self._dmax, self._dmax)
        if self._k > 0:  # this reading follows the command of the previous update
            prop, side, r = self._phase(self._k - 1)
            if r >= self._settle:
                if self.servo_feedback:
                    meas, model = actuators[A_SERVO][prop], self._alpha[prop]
                else:
                    meas, model = actuators[A_MOTOR_LOAD], self._load(self._alpha, omega0_rad_s)
                self._sums[prop, side, 0] += meas
                self._sums[prop, side, 1] += model
        if self._k >= self.steps:
            self.active = False
            self.failure = self._verdict()
            return None
        prop, side, _ = self._phase(self._k)
        self._cmd[:] = 0.0
        self._cmd[prop] = self.config.angle_rad if side == 0 else -self.config.angle_rad
        self._k += 1
        return self._cmd.copy()

    def _phase(self, k: int) -> tuple[int, int, int]:
        """(propeller 0..3, side 0 = +angle / 1 = −angle, update within the side) of update k."""
        prop, r = divmod(k, 2 * (self._settle + self._hold))
        side, r = divmod(r, self._settle + self._hold)
        return prop, side, r

    def _verdict(self) -> str | None:
        what = "position" if self.servo_feedback else "motor load"
        unit = "rad" if self.servo_feedback else "N·m"
        for i in range(4):
            measured = (self._sums[i, 0, 0] - self._sums[i, 1, 0]) / self._hold
            expected = (self._sums[i, 0, 1] - self._sums[i, 1, 1]) / self._hold
            ratio = measured / expected if expected != 0.0 else 0.0
            if not self.config.pass_fraction <= ratio <= 2.0 - self.config.pass_fraction:
                self.failed_prop = i + 1
                return (f"propeller {i + 1} pitch servo does not follow the pre-flight sweep "
                        f"({what} changed {measured:.2g} {unit}, expected {expected:.2g})")
        return None
