"""Experiment 2 of the paper: recovery from random initial attitudes, all trials in one batch.

Each trial starts in free air at the target (0, 0, 0), yaw 0, with roll φ0 and pitch θ0 drawn
uniformly from ±``max_angle_rad`` (1.57 rad), propeller ``prop`` stuck at ``c`` (0.05 rad), the
motor at ω0 (996.9 rad/s) and the other servos at the trim u_F* of §3.1. Harder than the paper by
default: the paper's 20 dB noise on every state, the estimator started from its first
(noisy) measurement, and the initial body rates and velocity drawn too (uniform in
±``max_rate_rad_s`` per axis and ±``max_speed_m_s`` per axis). Optional: a mean wind per trial
(speed uniform in [0, ``max_wind_m_s``], direction uniform) with Dryden turbulence, the servo
bandwidth drawn per trial, and model mismatch (mass, inertia, k1..k4 each uniform within
±``mismatch``) in the plant only. The N trials run through
:class:`~cvpp_sitl.model.plant.BatchPlant` (one parameter row per trial), one
:class:`~cvpp_sitl.control.estimator.Estimator` and one
:class:`~cvpp_sitl.control.controller.BatchController` for all N at once, in simulated time.

What the controller knows of the fault is ``knowledge``: ``"oracle"`` (the paper's assumption, the
default of :func:`run`: told at once) or ``"detect"`` (the batch fault detector of
:mod:`cvpp_sitl.control.fdi` finds it, each vehicle on its own, and switches that vehicle's law).
The fault is present from the start (the paper), or injected at ``onset_s``; with
``random_faults`` each trial draws its propeller, kind (jam, jam-at, runaway), angle (uniform
over the admissible range at ω0) and onset (uniform over [0, ``max_onset_s``]).

The paper's criterion ("sufficiently close to the target after 5 s", paper-notes item 6) is made
numeric by :class:`SuccessCriterion`: at t = ``settle_s`` the tilt, the roll/pitch rates and the
distance to the target must all be below their bounds. The tilt is measured from the trim
attitude for the trial's mean wind (the thrust must lean into the drag), so a steady wind tilt
is not a failure. The yaw angle and yaw rate are not part of it: they are the uncontrollable
modes (r tends to r*, which is not 0 for c = 0.05 rad < c†). The success rate comes with its 95 %
confidence interval (Wilson score and Clopper-Pearson, scipy's ``binomtest``).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numba
import numpy as np

from cvpp_sitl.autopilot import batch_loop as fused_batch
from cvpp_sitl.control.controller import (
    O_PITCH,
    O_W0,
    BatchController,
    ControllerConfig,
    ControllerGains,
)
from cvpp_sitl.control.estimator import Estimator
from cvpp_sitl.model import analysis
from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.disturbance import WindField
from cvpp_sitl.model.params import (
    FaultSpec,
    ModelMismatch,
    NoiseParams,
    SimParams,
    VehicleParams,
    WindParams,
)
from cvpp_sitl.model.sensors import StateSensors


@dataclass(frozen=True)
class SuccessCriterion:
    """A trial succeeds when, at t = ``settle_s``, every figure is within its bound."""

    settle_s: float = 5.0  # evaluated this long after the start [s]
    tilt_rad: float = 0.05  # angle between body z and the trim thrust direction [rad]
    rate_rad_s: float = 0.1  # |p| and |q| [rad/s]
    position_m: float = 0.5  # distance to the target [m]

    def __post_init__(self) -> None:
        for name, v in asdict(self).items():
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"criterion {name} must be a finite number > 0, got {v!r}")

    def text(self) -> str:
        return (f"at t = {self.settle_s:g} s: tilt from the trim for the mean wind < "
                f"{self.tilt_rad:g} rad, |p|, |q| < "
                f"{self.rate_rad_s:g} rad/s, distance to target < {self.position_m:g} m")


@dataclass(frozen=True)
class MonteCarloOptions:
    trials: int = 100
    seed: int = 0
    prop: int = 1
    stuck_angle_rad: float = 0.05
    omega0_rad_s: float = 996.9
    max_angle_rad: float = 1.57
    max_rate_rad_s: float = 0.5  # initial p, q, r uniform in ± this (the paper: 0)
    max_speed_m_s: float = 1.0  # initial velocity uniform in ± this per axis (the paper: 0)
    max_wind_m_s: float = 0.0  # mean wind per trial uniform in [0, this], direction uniform
    turbulence_w20_m_s: float = 0.0  # Dryden turbulence on top (MIL-F-8785C W20)
    gust_m_s: float = 0.0  # a 1-cosine gust along each trial's mean wind, peak [m/s] ...
    gust_s: float = 1.0  # ... lasting this long, starting at gust_start_s
    gust_start_s: float = 1.0
    servo_hz_range: tuple[float, float] | None = None  # servo cut-off per trial, uniform
    mismatch: float = 0.0  # plant mass, inertia, k1..k4 each uniform in (1 ± this) x nominal
    criterion: SuccessCriterion = SuccessCriterion()
    # --- fault kinds, onset and random faults (issue 9) ------------------------------------
    fault_kind: str = "jam-at"  # of the fault at stuck_angle_rad (jam: frozen where it is)
    onset_s: float = 0.0  # 0: the fault is there from the start (the paper)
    random_faults: bool = False  # draw prop, kind, angle and onset per trial
    max_onset_s: float = 2.0  # ... the onset uniform over [0, this]

    def __post_init__(self) -> None:
        if not (isinstance(self.trials, int) and 1 <= self.trials <= 100_000):
            raise ValueError(f"trials must be an integer in 1..100000, got {self.trials!r}")
        if not (math.isfinite(self.max_angle_rad) and 0.0 <= self.max_angle_rad < math.pi):
            raise ValueError(f"max_angle_rad must be in [0, pi), got {self.max_angle_rad!r}")
        for name in ("max_rate_rad_s", "max_speed_m_s", "max_wind_m_s", "turbulence_w20_m_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not (math.isfinite(self.mismatch) and 0.0 <= self.mismatch < 1.0):
            raise ValueError(f"mismatch must be in [0, 1), got {self.mismatch!r}")
        if self.servo_hz_range is not None:
            lo, hi = self.servo_hz_range
            if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo <= hi):
                raise ValueError(f"servo_hz_range must be 0 < lo <= hi, got "
                                 f"{self.servo_hz_range!r}")
        if not (math.isfinite(self.onset_s) and 0.0 <= self.onset_s < self.criterion.settle_s):
            raise ValueError(f"onset_s must lie in [0, {self.criterion.settle_s:g}) s, got "
                             f"{self.onset_s!r}")
        if self.random_faults and not (math.isfinite(self.max_onset_s)
                                       and 0.0 <= self.max_onset_s < self.criterion.settle_s):
            raise ValueError(f"max_onset_s must lie in [0, {self.criterion.settle_s:g}) s, got "
                             f"{self.max_onset_s!r}")
        FaultSpec(self.prop, None if self.fault_kind in ("jam", "intermittent")
                  else self.stuck_angle_rad, self.fault_kind)


@dataclass
class MonteCarloResult:
    trials: int
    successes: int
    roll0_rad: np.ndarray
    pitch0_rad: np.ndarray
    success: np.ndarray  # (N,) bool
    final_tilt_rad: np.ndarray
    final_rate_rad_s: np.ndarray  # max(|p|, |q|)
    final_distance_m: np.ndarray
    wall_time_s: float  # the batched simulation loop
    sim_time_s: float
    setup_wall_time_s: float  # initial states, gains (synthesis), kernels (numba cache)
    options: MonteCarloOptions
    noise_snr_db: float | None
    r_star_rad_s: float
    noise_sigma: dict | None = None  # σ per state group (NoiseParams.sigma), None without noise
    draws: dict | None = None  # per-trial draws beyond the attitude (arrays (N,) or (N, 3))
    knowledge: str = "oracle"
    faults: list | None = None  # per trial (FaultSpec, onset_s)
    detector: dict | None = None  # detect: per trial onset, detection, isolation, and totals
    compared: MonteCarloResult | None = None  # the same trials with the other knowledge

    @property
    def success_rate(self) -> float:
        return self.successes / self.trials

    def confidence_interval(self, level: float = 0.95) -> dict[str, tuple[float, float]]:
        """The success rate's confidence interval: Wilson score and Clopper-Pearson (exact)."""
        from scipy.stats import binomtest

        test = binomtest(self.successes, self.trials)
        out = {}
        for name, method in (("wilson", "wilson"), ("clopper_pearson", "exact")):
            ci = test.proportion_ci(confidence_level=level, method=method)
            out[name] = (float(ci.low), float(ci.high))
        return out

    def summary(self) -> dict:
        o = self.options
        fails = [
            {"roll0_rad": round(float(r), 4), "pitch0_rad": round(float(p), 4),
             "tilt_rad": round(float(t), 4), "distance_m": round(float(d), 4)}
            for r, p, t, d, ok in zip(self.roll0_rad, self.pitch0_rad, self.final_tilt_rad,
                                      self.final_distance_m, self.success, strict=True)
            if not ok
        ]
        ci = self.confidence_interval()
        return {
            "trials": self.trials,
            "successes": self.successes,
            "success_rate": self.success_rate,
            "success_rate_ci95_wilson": [round(v, 4) for v in ci["wilson"]],
            "success_rate_ci95_clopper_pearson": [round(v, 4) for v in ci["clopper_pearson"]],
            "criterion": {**asdict(o.criterion), "text": o.criterion.text()},
            "wall_time_s": round(self.wall_time_s, 4),
            "setup_wall_time_s": round(self.setup_wall_time_s, 4),
            "sim_time_s": self.sim_time_s,
            "seed": o.seed,
            "stuck_prop": o.prop,
            "stuck_angle_rad": o.stuck_angle_rad,
            "omega0_rad_s": o.omega0_rad_s,
            "max_angle_rad": o.max_angle_rad,
            "max_rate_rad_s": o.max_rate_rad_s,
            "max_speed_m_s": o.max_speed_m_s,
            "max_wind_m_s": o.max_wind_m_s,
            "turbulence_w20_m_s": o.turbulence_w20_m_s,
            "gust": None if o.gust_m_s == 0.0 else {"peak_m_s": o.gust_m_s, "duration_s": o.gust_s,
                                                    "start_s": o.gust_start_s},
            "servo_hz_range": None if o.servo_hz_range is None else list(o.servo_hz_range),
            "mismatch": o.mismatch,
            "estimator_start": "first measurement",
            "noise_snr_db": self.noise_snr_db,
            "noise_sigma": self.noise_sigma,
            "r_star_rad_s": round(self.r_star_rad_s, 6),
            "failures": fails,
            "fault_knowledge": self.knowledge,
            "fault_kind": None if o.random_faults else o.fault_kind,
            "onset_s": None if o.random_faults else o.onset_s,
            "random_faults": o.random_faults,
            **({} if self.detector is None else {"detector": self.detector}),
            **({} if self.compared is None else {self.compared.knowledge: {
                "successes": self.compared.successes,
                "success_rate": self.compared.success_rate,
                "lost_by_detect": [int(i) for i in np.flatnonzero(
                    self.compared.success & ~self.success)],
            }}),
        }


def initial_states(vehicle: VehicleParams, opt: MonteCarloOptions,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(states (N, NX), roll0 (N,), pitch0 (N,)) of the trials (rates and velocity drawn too).

    The attitudes are drawn first, so a seed gives the paper-style attitudes whatever else is
    drawn after them (see :func:`draw_world`).
    """
    n = opt.trials
    roll = rng.uniform(-opt.max_angle_rad, opt.max_angle_rad, n)
    pitch = rng.uniform(-opt.max_angle_rad, opt.max_angle_rad, n)
    rates = rng.uniform(-opt.max_rate_rad_s, opt.max_rate_rad_s, (n, 3))
    vel = rng.uniform(-opt.max_speed_m_s, opt.max_speed_m_s, (n, 3))
    eq = analysis.equilibrium(vehicle, opt.prop, opt.stuck_angle_rad, opt.omega0_rad_s)
    states = np.empty((n, pl.NX))
    for i in range(n):
        states[i] = pl.initial_state(vehicle, euler_rad=(roll[i], pitch[i], 0.0),
                                     rates_rad_s=rates[i], vel_m_s=vel[i],
                                     pitch_rad=eq.alpha_star_rad,
                                     omega0_rad_s=opt.omega0_rad_s)
    return states, roll, pitch


def draw_world(vehicle: VehicleParams, opt: MonteCarloOptions, rng: np.random.Generator):
    """(plant per trial, mean wind per trial (N, 3), draws for the summary)."""
    n = opt.trials
    draws: dict = {}
    wind = np.zeros((n, 3))
    if opt.max_wind_m_s > 0.0:
        speed = rng.uniform(0.0, opt.max_wind_m_s, n)
        heading = rng.uniform(0.0, 2.0 * math.pi, n)
        wind[:, 0] = speed * np.cos(heading)
        wind[:, 1] = speed * np.sin(heading)
        draws["wind_speed_m_s"] = speed
    servo = None
    if opt.servo_hz_range is not None:
        servo = rng.uniform(*opt.servo_hz_range, n)
        draws["servo_cutoff_hz"] = servo
    plants = []
    keys = ("mass", "inertia_x", "inertia_y", "inertia_z", "k1", "k2", "k3", "k4")
    factors = (rng.uniform(1.0 - opt.mismatch, 1.0 + opt.mismatch, (n, len(keys)))
               if opt.mismatch > 0.0 else np.ones((n, len(keys))))
    if opt.mismatch > 0.0:
        draws["mismatch"] = {k: factors[:, j] for j, k in enumerate(keys)}
    for i in range(n):
        m = ModelMismatch(**dict(zip(keys, factors[i], strict=True)),
                          servo_cutoff=1.0 if servo is None or vehicle.servo_cutoff_hz == 0
                          else servo[i] / vehicle.servo_cutoff_hz)
        plants.append(m.apply(vehicle))
    return plants, wind, draws


def trim_tilt_rad(states: np.ndarray, plants: list[VehicleParams],
                  wind_enu_m_s: np.ndarray) -> np.ndarray:
    """Angle (N,) between body z and the trim thrust direction for each trial's mean wind.

    Hovering in a steady wind w the thrust balances gravity and the drag k_β w|w| (eq. (1) at
    v = 0): it leans along m g ẑ − k_β w|w|. The tilt from that is what the criterion bounds.
    """
    q = states[:, pl.QUAT]
    bz = np.stack([2 * (q[:, 1] * q[:, 3] + q[:, 0] * q[:, 2]),
                   2 * (q[:, 2] * q[:, 3] - q[:, 0] * q[:, 1]),
                   1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2)], axis=1)
    kb = np.array([v.drag_linear_n_s2_m2 for v in plants])[:, None]
    mg = np.array([v.weight_n for v in plants])
    trim = -kb * wind_enu_m_s * np.abs(wind_enu_m_s)
    trim[:, 2] += mg
    trim /= np.linalg.norm(trim, axis=1, keepdims=True)
    return np.arccos(np.clip(np.sum(bz * trim, axis=1), -1.0, 1.0))


def draw_faults(vehicle: VehicleParams, opt: MonteCarloOptions,
                rng: np.random.Generator) -> list[tuple[FaultSpec, float]]:
    """Each trial's fault and onset [s]: the options' fault, or random ones."""
    if not opt.random_faults:
        f = FaultSpec(opt.prop, None if opt.fault_kind in ("jam", "intermittent")
                      else opt.stuck_angle_rad, opt.fault_kind)
        return [(f, opt.onset_s)] * opt.trials
    lo = max(-vehicle.pitch_limit_rad,
             vehicle.weight_n / (2.0 * vehicle.b1(opt.omega0_rad_s)) - vehicle.pitch_limit_rad)
    kinds = ("jam", "jam-at", "runaway")
    out = []
    for _ in range(opt.trials):
        prop = int(rng.integers(1, 5))
        kind = kinds[int(rng.integers(3))]
        angle = float(rng.uniform(lo, vehicle.pitch_limit_rad))
        out.append((FaultSpec(prop, None if kind == "jam" else angle, kind),
                    float(rng.uniform(0.0, opt.max_onset_s))))
    return out


def run(options: MonteCarloOptions | None = None, *, vehicle: VehicleParams | None = None,
        noise: NoiseParams | None = None, control_hz: int = 250,
        gains: ControllerGains | None = None, controller_config: ControllerConfig | None = None,
        progress: Callable[[int, int], None] | None = None, knowledge: str = "oracle",
        compare: bool = False, loop: str = "auto") -> MonteCarloResult:
    """Run all trials at once; ``progress(done_steps, total_steps)`` is called now and then.

    ``knowledge`` "oracle" or "detect"; ``compare``: also run the other one on the same trials
    (the result's ``compared``). ``loop``: ``"fused"`` runs the closed loop as one compiled call
    per chunk of control periods (:mod:`cvpp_sitl.autopilot.batch_loop`: the same numbers bit
    for bit), ``"python"`` steps it from Python period by period, ``"auto"`` (the default) the
    fused loop wherever it applies (not with wind, intermittent faults or the ``auto`` ω0).
    """
    if loop not in ("auto", "fused", "python"):
        raise ValueError(f"loop must be 'auto', 'fused' or 'python', got {loop!r}")
    if knowledge not in ("oracle", "detect"):
        raise ValueError(f"fault knowledge must be 'detect' or 'oracle', got {knowledge!r}")
    vehicle = vehicle or VehicleParams()
    if gains is None:
        from cvpp_sitl.control.synthesis import default_gains  # offline, before the loop

        gains = default_gains(vehicle)
    noise = noise if noise is not None else NoiseParams(snr_db=20.0)  # the paper's, by default
    res = _run(options or MonteCarloOptions(), vehicle, noise, control_hz, gains,
               controller_config, progress, knowledge, loop)
    if compare:
        res.compared = _run(options or MonteCarloOptions(), vehicle, noise, control_hz, gains,
                            controller_config, progress,
                            "oracle" if knowledge == "detect" else "detect", loop)
    return res


def _run(opt, vehicle, noise, control_hz, gains, controller_config, progress, knowledge,
         loop="auto"):
    from cvpp_sitl.control.fdi import STATUS_ISOLATED, FaultDetector, FdiConfig, FdiNoise
    from cvpp_sitl.model.params import ActuatorSensorParams
    from cvpp_sitl.model.sensors import M_RATES, M_VEL, ActuatorSensors

    t_setup = time.perf_counter()
    sim = SimParams(control_hz=control_hz, ground_enabled=False, noise=noise)
    rng = np.random.default_rng(opt.seed)
    states, roll0, pitch0 = initial_states(vehicle, opt, rng)
    plants, mean_wind, draws = draw_world(vehicle, opt, rng)
    n = opt.trials
    # each trial's fault and onset (a generator of their own: the other draws stay as they were)
    faults = draw_faults(vehicle, opt, np.random.default_rng([opt.seed, 7]))
    onset_us = np.array([round(t * 1e6) for _, t in faults])
    pending = onset_us > 0  # not injected yet
    plant = pl.BatchPlant(states, vehicle, sim, vehicles=plants)  # the onboard side: nominal
    wind = None
    if opt.max_wind_m_s > 0.0 or opt.turbulence_w20_m_s > 0.0 or opt.gust_m_s != 0.0:
        wind = WindField(WindParams(turbulence_w20_m_s=opt.turbulence_w20_m_s,
                                    discrete_gust_m_s=opt.gust_m_s, discrete_gust_s=opt.gust_s,
                                    discrete_gust_start_s=opt.gust_start_s), sim.dt_s, n=n)
        wind.mean_m_s = mean_wind
    ctl = BatchController(vehicle, gains, controller_config, n=n, omega0=opt.omega0_rad_s,
                          control_hz=control_hz)
    sensors = StateSensors(noise, n=n, rng=rng)
    est = Estimator(vehicle, noise, n=n, control_hz=control_hz)
    for i, (f, _) in enumerate(faults):
        if onset_us[i] == 0:
            plant.set_fault_at(i, f, settle=True)
            if knowledge == "oracle":
                ctl.set_fault(plant.faults[i], index=i)
                est.set_fault(plant.faults[i], index=i)
    # The estimator starts from its first measurement (not the true state), its servo model at
    # the trim the servos were last commanded to.
    est.command(states[:, pl.PITCH])
    fdi = None
    if knowledge == "detect":
        act_sensors = ActuatorSensors(vehicle, ActuatorSensorParams(), noise.enabled, n=n,
                                      rng=np.random.default_rng([opt.seed, 1]))
        # free air at z = 0 (no ground): the detector works at any altitude, from the start
        fdi = FaultDetector(vehicle, FdiNoise.of(noise), n=n, control_hz=control_hz,
                            config=FdiConfig(airborne_altitude_m=-1e9))
        fdi.seed_servo_model(states[:, pl.PITCH])  # what the servos were last commanded to
        detected = np.full(n, -1, dtype=np.int64)
        isolated = np.full(n, -1, dtype=np.int64)
        false_alarms = np.zeros(n, dtype=np.int64)
        was = np.zeros(n, dtype=np.int64)
    else:
        act_sensors = detected = isolated = false_alarms = was = None
    pitch = np.zeros((n, 4))
    target = np.zeros((n, 3))
    zero = np.zeros((n, 3))
    yaw = np.full(n, math.nan)
    armed = np.ones(n, dtype=np.bool_)
    div = sim.control_divider
    ticks = round(opt.criterion.settle_s * control_hz)
    t0 = time.perf_counter()
    setup = t0 - t_setup
    def period() -> None:
        """One control period of every vehicle, stepped from Python."""
        now_us = plant.now_us
        if pending.any():
            for i in np.flatnonzero(pending & (onset_us <= now_us)):
                plant.set_fault_at(int(i), faults[i][0])
                pending[i] = False
                if knowledge == "oracle":
                    ctl.set_fault(plant.faults[i], index=int(i))
                    est.set_fault(plant.faults[i], index=int(i))
        meas = sensors.sample(plant.states)
        e = est.update(now_us, meas)
        if fdi is not None:
            o = fdi.update(now_us, meas[:, M_RATES], meas[:, M_VEL.start + 2], e,
                           act_sensors.sample(plant.states))
            status = o["status"]
            props = np.where(status == STATUS_ISOLATED, o["prop"], 0)
            ctl.set_beliefs(props, o["c_hat_rad"])
            est.set_beliefs(props, o["c_hat_rad"])
            started = (status != 0) & (was == 0)
            injected = ~pending
            false_alarms[:] += started & ~injected
            detected[started & injected & (detected < 0)] = now_us
            newly = (status == STATUS_ISOLATED) & (isolated < 0) & injected
            isolated[newly] = now_us
            was[:] = status
        out = ctl.update(now_us, e, target, zero, yaw, armed)
        pitch[:] = out[:, O_PITCH:O_PITCH + 4]
        if fdi is not None:
            fdi.probe(pitch)
            fdi.command(pitch)
        est.command(pitch)
        plant.inputs[:, pl.U_PITCH_CMD] = pitch
        plant.inputs[:, pl.U_OMEGA0_CMD] = out[:, O_W0]
        for _ in range(div):
            if wind is not None:
                plant.inputs[:, pl.U_WIND] = wind.step(rng, plant.states[:, pl.POS],
                                                       plant.states[:, pl.VEL], plant.now_us)
            plant.step()

    fused = None
    why = fused_batch.supported(plant, sensors, ctl, wind, act_sensors if fdi else None)
    if loop == "fused" and why is not None:
        raise ValueError(f"the fused batch loop cannot run this batch: {why}")
    if loop != "python" and why is None:
        fused = fused_batch.FusedBatchLoop(
            plant, sensors, est, ctl, faults=faults, onset_us=onset_us, pending=pending,
            knowledge=knowledge, fdi=fdi, act_sensors=act_sensors if fdi else None,
            bookkeeping=(detected, isolated, false_alarms, was) if fdi else None)
    saved_threads = numba.get_num_threads()  # the fused loop sets its own (batch_loop.threads)
    k = 0
    try:
        if fused is not None:
            fused.draw_first_blocks()
        while k < ticks:
            # the first period in Python: the estimator starts from its measurement and the
            # controller resets its heading there (NumPy's arithmetic, kept bit for bit)
            if fused is None or k == 0:
                period()
                k += 1
                if progress is not None and (k % 25 == 1 or k == ticks):
                    progress(k, ticks)
            else:
                k += fused.run(ticks - k)
                if progress is not None:
                    progress(k, ticks)
    finally:
        numba.set_num_threads(saved_threads)
    wall = time.perf_counter() - t0
    s = plant.states
    tilt = trim_tilt_rad(s, plants, mean_wind)  # from the trim attitude for the mean wind
    rate = np.max(np.abs(s[:, 10:12]), axis=1)
    dist = np.linalg.norm(s[:, pl.POS], axis=1)
    c = opt.criterion
    ok = (tilt < c.tilt_rad) & (rate < c.rate_rad_s) & (dist < c.position_m)
    ok &= np.all(np.isfinite(s), axis=1)
    r_star = analysis.equilibrium(vehicle, opt.prop, opt.stuck_angle_rad,
                                  opt.omega0_rad_s).r_star_rad_s
    detector = None
    if fdi is not None:
        detector = _detector_summary(faults, onset_us, detected, isolated, false_alarms, fdi,
                                     plant)
    return MonteCarloResult(
        trials=n, successes=int(ok.sum()), roll0_rad=roll0, pitch0_rad=pitch0, success=ok,
        final_tilt_rad=tilt, final_rate_rad_s=rate, final_distance_m=dist, wall_time_s=wall,
        sim_time_s=plant.now_us * 1e-6, setup_wall_time_s=setup, options=opt,
        noise_snr_db=noise.snr_db if noise.enabled else None, r_star_rad_s=r_star,
        noise_sigma=noise.sigma() if noise.enabled else None, draws=draws or None,
        knowledge=knowledge, faults=faults, detector=detector,
    )


def _detector_summary(faults, onset_us, detected, isolated, false_alarms, fdi, plant) -> dict:
    """Delay percentiles, isolation accuracy and angle error of the batch detector."""
    from cvpp_sitl.control.fdi import STATUS_ISOLATED

    o = fdi.out
    delay = np.where(detected >= 0, (detected - onset_us) * 1e-6, np.inf)
    iso = np.where(isolated >= 0, (isolated - onset_us) * 1e-6, np.inf)
    true_prop = np.array([f.prop for f, _ in faults])
    right = (o["status"] == STATUS_ISOLATED) & (o["prop"] == true_prop)
    truth = np.array([math.nan if f is None else f.angle_rad for f in plant.faults])
    err = np.abs(o["c_hat_rad"] - truth)[right]

    def pct(v, q):
        x = float(np.percentile(v, q, method="higher")) if v.size else math.nan
        return None if not math.isfinite(x) else round(x, 4)

    def num(x):
        return None if not math.isfinite(x) else round(float(x), 6)

    per_trial = [{
        "trial": i, "prop": f.prop, "kind": f.kind, "fault_onset_s": round(onset_us[i] * 1e-6, 6),
        "fault_detected_s": None if detected[i] < 0 else round(detected[i] * 1e-6, 6),
        "detection_delay_s": num(delay[i]),
        "isolated_prop": int(o["prop"][i]) if o["status"][i] == STATUS_ISOLATED else None,
        "estimated_angle_rad": num(o["c_hat_rad"][i]) if o["status"][i] == STATUS_ISOLATED
        else None, "true_angle_rad": num(truth[i]), "false_alarms": int(false_alarms[i]),
    } for i, (f, _) in enumerate(faults)]
    return {
        "per_trial": per_trial,
        "detected": int(np.isfinite(delay).sum()),
        "detection_delay_p50_s": pct(delay, 50), "detection_delay_p90_s": pct(delay, 90),
        "detection_delay_p99_s": pct(delay, 99),
        "isolation_delay_p50_s": pct(iso, 50), "isolation_delay_p99_s": pct(iso, 99),
        "isolation_accuracy": round(float(right.mean()), 4),
        "angle_error_p50_rad": pct(err, 50), "angle_error_p99_rad": pct(err, 99),
        "false_alarms": int(false_alarms.sum()),
    }


def tqdm_progress(total_label: str = "trials") -> tuple[Callable[[int, int], None], Callable]:
    """A (progress, close) pair drawing a tqdm bar on stderr when it is a terminal."""
    if not sys.stderr.isatty():
        return (lambda done, total: None), (lambda: None)
    from tqdm import tqdm

    bar = None

    def progress(done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=total, unit="tick", desc=f"simulating all {total_label}",
                       file=sys.stderr, leave=False)
        bar.update(done - bar.n)

    def close() -> None:
        if bar is not None:
            bar.close()

    return progress, close


def plot(result: MonteCarloResult, path: str) -> None:
    """Fig. 7: initial pitch (x) and roll (y); black circle = recovered, red cross = not."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 6))
    ok = result.success
    ax.scatter(result.pitch0_rad[ok], result.roll0_rad[ok], facecolors="none",
               edgecolors="k", label=f"stable ({ok.sum()})")
    ax.scatter(result.pitch0_rad[~ok], result.roll0_rad[~ok], marker="x", color="r",
               label=f"unstable ({(~ok).sum()})")
    lim = result.options.max_angle_rad * 1.05
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_xlabel("initial pitch θ0 [rad]")
    ax.set_ylabel("initial roll φ0 [rad]")
    o = result.options
    ax.set_title(f"Fig. 7: {result.trials} trials, prop {o.prop} stuck at {o.stuck_angle_rad:g} "
                 f"rad, ω0 {o.omega0_rad_s:g} rad/s\nsuccess {100 * result.success_rate:.0f} %: "
                 f"{o.criterion.text()}", fontsize=8)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
