"""False alarms of the onboard fault detector: hours of healthy flight, noise, gusts, kicks.

Healthy vehicles (no fault anywhere) fly GUIDED for ``segment_s`` each: take off, then jump to a
new random position target (a box of ±``box_m`` horizontally, ``alt_m`` vertically) with a random
heading every 2-6 s, so the controller runs its shaped reference at its speed and acceleration
limits and the yaw loop turns the vehicle (symmetric pitch changes, the ones that tell opposite
propellers apart). The 20 dB measurement noise, a mean wind with Gauss-Markov gusts and random
force/torque kicks act throughout. A *false alarm* is any departure of the detector from
"healthy" (suspected or isolated); an isolation would switch the law. Also reported: the largest
residual and likelihood ratio seen, against their thresholds (the margin).

Segments are independent (own seed), spread over ``jobs`` processes.
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass

import numpy as np

from cvpp_sitl.model.disturbance import Kick
from cvpp_sitl.model.params import NoiseParams, SimParams, VehicleParams, WindParams

from .options import check_jobs_and_sensors


@dataclass(frozen=True)
class SoakOptions:
    hours: float = 10.0
    segment_s: float = 600.0
    seed: int = 0
    jobs: int = 2
    snr_db: float = 20.0
    sensors: str = "state"  # the paper's full-state sensors; "avionics": IMU, GPS, baro, EKF
    wind_m_s: float = 3.0  # mean wind, random direction per segment
    gust_std_m_s: float = 1.5
    gust_time_constant_s: float = 2.0
    kick_every_s: float = 5.0  # mean time between kicks
    kick_force_n: float = 3.0  # force up to this (30 % of the weight), world, random direction
    kick_torque_n_m: float = 0.05  # torque up to this, body, random direction
    kick_duration_s: tuple[float, float] = (0.02, 0.2)
    box_m: float = 15.0
    alt_m: tuple[float, float] = (3.0, 15.0)
    omega0_rad_s: float = 707.7

    def __post_init__(self) -> None:
        if not (math.isfinite(self.hours) and self.hours > 0.0):
            raise ValueError(f"hours must be a finite number > 0, got {self.hours!r}")
        if not (math.isfinite(self.segment_s) and self.segment_s >= 20.0):
            raise ValueError(f"segment_s must be at least 20 s, got {self.segment_s!r}")
        check_jobs_and_sensors(self.jobs, self.sensors, self.snr_db)

    @property
    def segments(self) -> int:
        return max(1, math.ceil(self.hours * 3600.0 / self.segment_s))


def random_kicks(opt: SoakOptions, rng: np.random.Generator) -> tuple[Kick, ...]:
    """Kicks at exponential intervals over a segment: force world, torque body."""
    kicks = []
    t = rng.exponential(opt.kick_every_s)
    while t < opt.segment_s:
        f = rng.normal(size=3)
        f *= rng.uniform(0.0, opt.kick_force_n) / np.linalg.norm(f)
        q = rng.normal(size=3)
        q *= rng.uniform(0.0, opt.kick_torque_n_m) / np.linalg.norm(q)
        dur = rng.uniform(*opt.kick_duration_s)
        kicks.append(Kick(round(t * 1e6), max(1, round(dur * 1e6)), tuple(f), tuple(q)))
        t += rng.exponential(opt.kick_every_s)
    return tuple(kicks)


_WORKER: dict = {}


def _init(vehicle, gains, opt, fdi_config=None) -> None:
    _WORKER.update(vehicle=vehicle, gains=gains, options=opt, fdi_config=fdi_config)


def fly_segment(index: int) -> dict:
    """One healthy GUIDED segment; returns its false alarms and margins."""
    from cvpp_sitl.autopilot import commands as lc
    from cvpp_sitl.autopilot.vehicle import SimVehicle, VehicleOptions
    from cvpp_sitl.autopilot.vocabulary import CopterMode
    from cvpp_sitl.control.fdi import STATUS_HEALTHY, STATUS_ISOLATED

    w = _WORKER
    opt: SoakOptions = w["options"]
    rng = np.random.default_rng([opt.seed, index])
    wdir = rng.uniform(0.0, 2.0 * math.pi)
    wind = WindParams(mean_east_m_s=opt.wind_m_s * math.cos(wdir),
                      mean_north_m_s=opt.wind_m_s * math.sin(wdir),
                      gust_std_m_s=opt.gust_std_m_s,
                      gust_time_constant_s=opt.gust_time_constant_s)
    sim = SimParams(control_hz=250, noise=NoiseParams(snr_db=opt.snr_db), wind=wind)
    veh = SimVehicle(w["vehicle"], sim, gains=w["gains"], kicks=random_kicks(opt, rng),
                     fdi_config=w.get("fdi_config"),
                     options=VehicleOptions(omega0=opt.omega0_rad_s, sensors=opt.sensors,
                                            seed=int(rng.integers(2**31))))
    origin = lc.Origin(link_id=0, sysid=255, compid=190)
    for _ in range(round(5.0 * sim.control_hz)):  # the estimator aligns before it will arm
        if veh.est.aligned:
            break
        veh.control_step()
    for cmd in (lc.SetMode(custom_mode=CopterMode.GUIDED, origin=origin), lc.Arm(origin=origin),
                lc.Takeoff(alt_m=8.0, origin=origin)):
        d = veh.handle(cmd)
        if d is None or d.result != 0:
            raise RuntimeError(f"soak segment {index}: {type(cmd).__name__} refused: {d}")
    fdi = veh.fdi
    lam = fdi.params.lam_q
    lq_sigma = math.sqrt((1.0 - lam) / (1.0 + lam))  # the windowed load residual's σ
    steps = round(opt.segment_s * sim.control_hz)
    next_target = round(8.0 * sim.control_hz)  # after the climb
    alarms, isolations, was = 0, 0, STATUS_HEALTHY
    max_res, max_load, max_llr, max_onset_lead, flying_s = 0.0, 0.0, -math.inf, -math.inf, 0.0
    for k in range(steps):
        if k == next_target:
            pos = (rng.uniform(-opt.box_m, opt.box_m), rng.uniform(-opt.box_m, opt.box_m),
                   rng.uniform(*opt.alt_m))
            veh.handle(lc.PositionTarget(pos_enu_m=pos, yaw_rad=rng.uniform(-math.pi, math.pi),
                                         origin=origin))
            next_target = k + round(rng.uniform(2.0, 6.0) * sim.control_hz)
        veh.control_step()
        o = fdi.out[0]
        status = int(o["status"])
        if status != STATUS_HEALTHY and was == STATUS_HEALTHY:
            alarms += 1
        if status == STATUS_ISOLATED and was != STATUS_ISOLATED:
            isolations += 1
        was = status
        if veh.plant.state[2] > 0.5:
            flying_s += 1.0 / sim.control_hz
            max_res = max(max_res, float(np.max(np.abs(o["residual_rad_s2"][:2])
                                                / o["residual_sigma_rad_s2"])))
            max_load = max(max_load, abs(float(fdi.state["lq"][0])) / lq_sigma)
            max_llr = max(max_llr, float(np.max(o["llr"])))
            on = o["onset_llr"]
            if np.any(on != 0.0):
                lead = float(np.max(on) - np.partition(on, -2)[-2])
                max_onset_lead = max(max_onset_lead, lead)
        if veh.plant.crashed:
            break
    return {"segment": index, "false_alarms": alarms, "isolations": isolations,
            "flying_s": flying_s, "crashed": veh.plant.crashed, "kicks": len(veh.kicks),
            "max_residual_sigma": max_res, "max_load_sigma": max_load, "max_llr": max_llr,
            "max_onset_lead": None if max_onset_lead == -math.inf else max_onset_lead}


def run(options: SoakOptions | None = None, *, vehicle: VehicleParams | None = None,
        progress=None, fdi_config=None) -> dict:
    """Fly every segment; returns the totals (JSON-ready)."""
    from cvpp_sitl.control.fdi import FdiConfig
    from cvpp_sitl.control.synthesis import default_gains

    opt = options or SoakOptions()
    vehicle = vehicle or VehicleParams()
    t0 = time.perf_counter()
    gains = default_gains(vehicle)
    n = opt.segments
    results = []
    if opt.jobs == 1:
        _init(vehicle, gains, opt, fdi_config)
        for i in range(n):
            results.append(fly_segment(i))
            if progress is not None:
                progress(len(results), n)
    else:
        with ProcessPoolExecutor(max_workers=min(opt.jobs, os.cpu_count() or 1),
                                 initializer=_init,
                                 initargs=(vehicle, gains, opt, fdi_config)) as pool:
            for r in pool.map(fly_segment, range(n)):
                results.append(r)
                if progress is not None:
                    progress(len(results), n)
    cfg = fdi_config or FdiConfig()
    return {
        "flying_hours": round(sum(r["flying_s"] for r in results) / 3600.0, 3),
        "segments": n,
        "false_alarms": sum(r["false_alarms"] for r in results),
        "false_isolations": sum(r["isolations"] for r in results),
        "crashes": sum(r["crashed"] for r in results),
        "kicks": sum(r["kicks"] for r in results),
        "max_residual_sigma": round(max(r["max_residual_sigma"] for r in results), 3),
        "max_load_residual_sigma": round(max(r["max_load_sigma"] for r in results), 3),
        "detect_sigma": cfg.detect_sigma,
        "max_llr": round(max(r["max_llr"] for r in results), 2),
        "suspect_llr": cfg.suspect_llr,
        "options": asdict(opt),
        "wall_time_s": round(time.perf_counter() - t0, 1),
        "segments_with_alarms": [r["segment"] for r in results if r["false_alarms"]],
    }
