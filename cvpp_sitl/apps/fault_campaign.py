"""Random mid-flight faults on a mission: the onboard detector against the oracle, same trials.

Each trial flies the mission (the paper's 10 m square by default) headless with
:func:`cvpp_sitl.apps.flight.fly` and injects one fault at a random point of its legs: the
propeller uniform over 1..4, the kind uniform over ``kinds``, the angle (jam-at, runaway)
uniform over the admissible range at the ω0 flown (c from mg/(2 k1 ω0²) − α_sat, where the
free pair's trim reaches α_sat, up to α_sat: eqs (15)-(17)), and the onset uniform over the
time the vehicle spends on the legs (setpoint phase WAYPOINT, measured on a healthy flight and
counted in flight, so ``detect`` and ``oracle`` get the fault at the same point of the mission).
Every trial runs with ``detect`` and with ``oracle`` on the same draw and the same noise seed.

Figures (:meth:`CampaignResult.summary`): detection delay percentiles (from the injection to the
detector's first departure from "healthy"; a fault never detected counts as infinitely late),
isolation accuracy (the right propeller), the angle error |ĉ − c| at the end of the flight,
survival (mission completed, no crash) of both, and false alarms. The trials are independent
scalar flights, spread over ``jobs`` processes.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from cvpp_sitl.model.params import (
    FAULT_KINDS,
    ActuatorSensorParams,
    FaultSpec,
    NoiseParams,
    SimParams,
    VehicleParams,
)

from .flight import SQUARE_PLAN, FlightOptions, fly
from .options import check_jobs_and_sensors


@dataclass(frozen=True)
class CampaignOptions:
    trials: int = 1000
    seed: int = 0
    kinds: tuple[str, ...] = ("jam", "jam-at", "runaway")
    omega0_rad_s: float = 707.7
    snr_db: float = 20.0  # the paper's 20 dB; inf = no noise
    sensors: str = "state"  # the paper's full-state sensors; "avionics": IMU, GPS, baro, EKF
    servo_feedback: bool = False
    knowledge: tuple[str, ...] = ("detect", "oracle")
    jobs: int = 2
    mission: str = str(SQUARE_PLAN)
    max_time_s: float = 150.0  # a flight that has not finished by then counts as failed

    def __post_init__(self) -> None:
        if not (isinstance(self.trials, int) and 1 <= self.trials <= 100_000):
            raise ValueError(f"trials must be an integer in 1..100000, got {self.trials!r}")
        bad = [k for k in self.kinds if k not in FAULT_KINDS]
        if bad or not self.kinds:
            raise ValueError(f"fault kinds must be among {', '.join(FAULT_KINDS)}, got "
                             f"{', '.join(self.kinds) or 'none'}")
        if not set(self.knowledge) <= {"detect", "oracle"} or not self.knowledge:
            raise ValueError(f"fault knowledge must be detect and/or oracle, got "
                             f"{self.knowledge!r}")
        check_jobs_and_sensors(self.jobs, self.sensors, self.snr_db)


@dataclass(frozen=True)
class Trial:
    index: int
    fault: FaultSpec
    leg_s: float  # onset: this long into the legs
    seed: int


def admissible_angles_rad(vehicle: VehicleParams, omega0_rad_s: float) -> tuple[float, float]:
    """Stuck angles with an equilibrium at ω0 (eq. (16) read for c): [mg/(2 b1) − α_sat, α_sat]."""
    lo = vehicle.weight_n / (2.0 * vehicle.b1(omega0_rad_s)) - vehicle.pitch_limit_rad
    return max(lo, -vehicle.pitch_limit_rad), vehicle.pitch_limit_rad


def leg_time_s(options: CampaignOptions, vehicle: VehicleParams, gains=None) -> float:
    """Time a healthy flight spends on the mission's legs (setpoint phase WAYPOINT) [s]."""
    from cvpp_sitl.autopilot.mission import load_mission

    res = fly(load_mission(options.mission), vehicle=vehicle, gains=gains,
              sim=SimParams(control_hz=250, noise=NoiseParams(snr_db=options.snr_db)),
              options=FlightOptions(omega0=options.omega0_rad_s, hover_s=0.0,
                                    sensors=options.sensors, fault_knowledge="oracle",
                                    seed=options.seed))
    phase = res.trace["phase"]
    dt = float(np.median(np.diff(res.trace["t_s"])))
    return float(np.sum(phase == "waypoint") * dt)


def draw_trials(options: CampaignOptions, vehicle: VehicleParams, legs_s: float) -> list[Trial]:
    """The random faults, reproducible from ``options.seed``."""
    rng = np.random.default_rng(options.seed)
    lo, hi = admissible_angles_rad(vehicle, options.omega0_rad_s)
    trials = []
    for i in range(options.trials):
        prop = int(rng.integers(1, 5))
        kind = options.kinds[int(rng.integers(len(options.kinds)))]
        angle = float(rng.uniform(lo, hi))
        onset = float(rng.uniform(0.0, legs_s))
        fault = FaultSpec(prop, angle if kind in ("jam-at", "runaway") else None, kind,
                          seed=int(rng.integers(2**31)))
        trials.append(Trial(i, fault, onset, options.seed * 100_003 + i))
    return trials


_WORKER: dict = {}


def _init_worker(vehicle: VehicleParams, gains, options: CampaignOptions) -> None:
    from cvpp_sitl.autopilot.mission import load_mission

    _WORKER.update(vehicle=vehicle, gains=gains, options=options,
                   mission=load_mission(options.mission))


def _run_trial(trial: Trial) -> dict:
    w = _WORKER
    opt: CampaignOptions = w["options"]
    sim = SimParams(control_hz=250, noise=NoiseParams(snr_db=opt.snr_db),
                    actuator_sensors=ActuatorSensorParams(servo_feedback=opt.servo_feedback))
    out = {"trial": trial.index, "prop": trial.fault.prop, "kind": trial.fault.kind,
           "angle_rad": trial.fault.angle_rad, "leg_s": trial.leg_s}
    for knowledge in opt.knowledge:
        res = fly(w["mission"], vehicle=w["vehicle"], sim=sim, gains=w["gains"],
                  options=FlightOptions(omega0=opt.omega0_rad_s, fault=trial.fault,
                                        fault_at_leg_s=trial.leg_s, hover_s=0.0,
                                        max_time_s=opt.max_time_s, seed=trial.seed,
                                        sensors=opt.sensors, fault_knowledge=knowledge))
        s = res.summary()
        out[knowledge] = {k: s[k] for k in (
            "mission_complete", "crashed", "fault_onset_s", "fault_detected_s",
            "detection_delay_s", "first_residual_s", "isolation_delay_s", "isolated_prop",
            "estimated_angle_rad", "angle_at_isolation_rad", "true_angle_rad",
            "angle_error_rad", "false_alarms", "max_path_deviation_m", "fault_altitude_loss_m",
            "sim_time_s")}
        out[knowledge]["survived"] = bool(s["mission_complete"] and not s["crashed"])
    return out


@dataclass
class CampaignResult:
    options: CampaignOptions
    legs_s: float
    trials: list[dict]
    wall_time_s: float
    noise_sigma: dict | None = field(default=None)

    def summary(self) -> dict:
        o = self.options
        out: dict = {
            "trials": len(self.trials), "seed": o.seed, "kinds": list(o.kinds),
            "omega0_rad_s": o.omega0_rad_s,
            "noise_snr_db": o.snr_db if math.isfinite(o.snr_db) else None,
            "noise_sigma": self.noise_sigma, "servo_feedback": o.servo_feedback,
            "mission": Path(o.mission).name, "legs_s": round(self.legs_s, 3),
            "wall_time_s": round(self.wall_time_s, 1),
        }
        for k in o.knowledge:
            surv = np.array([t[k]["survived"] for t in self.trials])
            out[f"{k}_survival"] = round(float(surv.mean()), 4)
            out[f"{k}_survived"] = int(surv.sum())
        if "detect" in o.knowledge:
            out["detect"] = detector_figures([t for t in self.trials], "detect")
            out["detect"]["by_kind"] = {
                kind: detector_figures([t for t in self.trials if t["kind"] == kind], "detect")
                for kind in o.kinds}
        # per trial, the keys of fly --json (detect's), with both survivals
        out["per_trial"] = [{
            "trial": t["trial"], "prop": t["prop"], "kind": t["kind"], "angle_rad": t["angle_rad"],
            **{k: t[o.knowledge[0]][k] for k in (
                "fault_onset_s", "fault_detected_s", "detection_delay_s", "isolated_prop",
                "estimated_angle_rad", "false_alarms")},
            **{f"survived_{k}": t[k]["survived"] for k in o.knowledge},
        } for t in self.trials]
        if set(o.knowledge) == {"detect", "oracle"}:
            lost = [t["trial"] for t in self.trials
                    if t["oracle"]["survived"] and not t["detect"]["survived"]]
            saved = [t["trial"] for t in self.trials
                     if t["detect"]["survived"] and not t["oracle"]["survived"]]
            out["survival_gap_pct"] = round(
                100.0 * (out["oracle_survival"] - out["detect_survival"]), 2)
            out["lost_by_detect"] = lost
            out["survived_only_with_detect"] = saved
        return out


def _pct(values: np.ndarray, q: float) -> float | None:
    if values.size == 0:
        return None
    v = float(np.percentile(values, q, method="higher"))
    return None if not math.isfinite(v) else round(v, 4)


def detector_figures(trials: list[dict], key: str = "detect") -> dict:
    """Delay percentiles, isolation accuracy, angle error and false alarms over ``trials``."""
    n = len(trials)
    if n == 0:
        return {"trials": 0}
    rows = [t[key] for t in trials]
    delay = np.array([math.inf if r["detection_delay_s"] is None else r["detection_delay_s"]
                      for r in rows])
    iso = np.array([math.inf if r["isolation_delay_s"] is None else r["isolation_delay_s"]
                    for r in rows])
    right = np.array([r["isolated_prop"] == t["prop"] for r, t in zip(rows, trials,
                                                                      strict=True)])
    wrong = [t["trial"] for r, t in zip(rows, trials, strict=True)
             if r["isolated_prop"] is not None and r["isolated_prop"] != t["prop"]]
    err = np.array([abs(r["angle_error_rad"]) for r, ok in zip(rows, right, strict=True)
                    if ok and r["angle_error_rad"] is not None])
    return {
        "trials": n,
        "detected": int(np.isfinite(delay).sum()),
        "detection_delay_p50_s": _pct(delay, 50), "detection_delay_p90_s": _pct(delay, 90),
        "detection_delay_p99_s": _pct(delay, 99), "detection_delay_max_s": _pct(delay, 100),
        "isolation_delay_p50_s": _pct(iso, 50), "isolation_delay_p99_s": _pct(iso, 99),
        "isolation_accuracy": round(float(right.mean()), 4),
        "isolated_wrong_prop": wrong,
        "not_isolated": [t["trial"] for r, t in zip(rows, trials, strict=True)
                         if r["isolated_prop"] is None],
        "angle_error_p50_rad": _pct(err, 50), "angle_error_p99_rad": _pct(err, 99),
        "angle_error_max_rad": _pct(err, 100),
        "false_alarms": int(sum(r["false_alarms"] or 0 for r in rows)),
    }


def run(options: CampaignOptions | None = None, *, vehicle: VehicleParams | None = None,
        progress: Callable[[int, int], None] | None = None) -> CampaignResult:
    """Draw and fly every trial (both fault knowledges); ``progress(done, total)``."""
    from cvpp_sitl.control.synthesis import default_gains

    opt = options or CampaignOptions()
    vehicle = vehicle or VehicleParams()
    t0 = time.perf_counter()
    gains = default_gains(vehicle)
    legs = leg_time_s(opt, vehicle, gains)
    trials = draw_trials(opt, vehicle, legs)
    results: list[dict] = []
    if opt.jobs == 1:
        _init_worker(vehicle, gains, opt)
        for t in trials:
            results.append(_run_trial(t))
            if progress is not None:
                progress(len(results), len(trials))
    else:
        with ProcessPoolExecutor(max_workers=min(opt.jobs, os.cpu_count() or 1),
                                 initializer=_init_worker,
                                 initargs=(vehicle, gains, opt)) as pool:
            for r in pool.map(_run_trial, trials, chunksize=4):
                results.append(r)
                if progress is not None:
                    progress(len(results), len(trials))
    noise = NoiseParams(snr_db=opt.snr_db)
    return CampaignResult(opt, legs, results, time.perf_counter() - t0,
                          noise.sigma() if noise.enabled else None)


def trial_dict(trial: Trial) -> dict:
    return {"trial": trial.index, "fault": asdict(trial.fault), "leg_s": trial.leg_s}
