"""Run one chunk of trials: hover recovery on the batch kernels, or flights on ``SimVehicle``.

:func:`run_chunk` is what a Dask worker executes. It gets the spec and a list of trial indices
(all in one cell for the hover scenario) and returns one row per trial, inputs then metrics, as
a ``pyarrow.Table``. Each trial's inputs come from :func:`spec.trial_inputs` and its noise and
gusts from its own streams (:func:`spec.trial_rng`), and every kernel works row by row, so a row
is the same whichever chunk, worker or machine computes it (tested).

Hover recovery (the paper's experiment 2, generalised): N vehicles start at the target, in free
air (or ``altitude_m`` above the ground, ground contact on), at the trial's attitude, rates and
velocity, the stuck propeller at c, the others at the trim u_F* of eq. (10) (clipped to ±α_sat
where the cell has no equilibrium), the motor at the controller's ω0 target. They run
``duration_s`` through :class:`BatchPlant`, :class:`StateSensors`, :class:`Estimator` and
:class:`BatchController`, which hold the cell's fault, ω0 and noise figures for all N. The
plant has a parameter row per trial (its mismatch, :func:`plant_vehicle`); the onboard side
keeps the nominal vehicle. The wind (:class:`BatchWindModel`: mean, Gauss-Markov gusts from
stream 2, Dryden turbulence from stream 4, a 1-cosine gust) is per trial too. The tilt of the
criterion is measured from the trim attitude for the trial's mean wind.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cvpp_sitl.control.controller import O_PITCH, O_W0, BatchController
from cvpp_sitl.control.estimator import Estimator
from cvpp_sitl.model import analysis
from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.params import (
    FaultSpec,
    ModelMismatch,
    NoiseParams,
    SimParams,
    VehicleParams,
    WindParams,
)
from cvpp_sitl.model.sensors import StateSensors
from cvpp_sitl.model.wind_batch import BatchWindModel

from .spec import (
    FACTORS,
    FDI_METRICS,
    MISMATCH_FIELDS,
    CampaignSpec,
    trial_inputs,
    trial_rng,
)

#: Input columns kept beside the factors (identity of the row).
ID_COLUMNS = ("trial", "cell", "rep")


def design_gains(spec: CampaignSpec):
    """The H∞ gains of the spec's vehicle (offline design; the client computes them once and
    sends them with every task, so workers never import python-control). They depend on the
    mass, inertia, arm and g only (synthesis.design), not on the servo lag, c or ω0."""
    from cvpp_sitl.control.synthesis import default_gains  # memoised per process

    return default_gains(spec.vehicle_params())


def cell_vehicle(spec: CampaignSpec, inputs: dict) -> VehicleParams:
    from cvpp_sitl.model.params import replace

    return replace(spec.vehicle_params(), servo_cutoff_hz=float(inputs["servo_cutoff_hz"]))


def plant_vehicle(vehicle: VehicleParams, inputs: dict) -> VehicleParams:
    """The simulated vehicle of a trial: ``vehicle`` scaled by its mismatch factors (the
    onboard side keeps ``vehicle``)."""
    m = _mismatch(inputs)
    return vehicle if m.is_nominal else m.apply(vehicle)


def trim_pitch_rad(vehicle: VehicleParams, prop: int, c_rad: float,
                   omega0_rad_s: float) -> np.ndarray:
    """u_F* of eq. (10): c on the stuck and opposite propellers, mg/(2 b1) − c on the free pair,
    clipped to ±α_sat (outside the admissible interval (16) there is no exact trim)."""
    a = vehicle.weight_n / (2.0 * vehicle.b1(omega0_rad_s)) - c_rad  # eq. (10)
    alpha = np.full(4, a)
    alpha[prop - 1] = c_rad
    alpha[analysis.opposite_prop(prop) - 1] = c_rad
    return np.clip(alpha, -vehicle.pitch_limit_rad, vehicle.pitch_limit_rad)


def theory(vehicle: VehicleParams, prop: int, c_rad: float, omega0_rad_s: float) -> dict:
    """r* of eq. (14) and whether (c, ω0) is admissible (eqs (16)-(17)); nan r* outside."""
    try:
        eq = analysis.equilibrium(vehicle, prop, c_rad, omega0_rad_s)
    except ValueError:
        return {"admissible": False, "r_star_rad_s": math.nan}
    return {"admissible": True, "r_star_rad_s": eq.r_star_rad_s}


def run_chunk(spec: CampaignSpec, trials: list[int], gains=None):
    """Rows (a ``pyarrow.Table``) of ``trials``; the hover scenario needs them in one cell.

    ``gains``: :func:`design_gains` of the spec (computed here when None)."""
    import pyarrow as pa

    gains = design_gains(spec) if gains is None else gains
    rows = [trial_inputs(spec, t) for t in trials]
    if spec.scenario == "hover":
        metrics = run_hover(spec, rows, gains)
    else:
        metrics = run_flights(spec, rows, gains)
    cols: dict[str, Any] = {name: [r[name] for r in rows] for name in ID_COLUMNS}
    for name in spec.factors:
        if name == "omega0":
            cols["omega0_auto"] = [r["omega0"] == "auto" for r in rows]
            continue
        cols[name] = [r[name] for r in rows]
    cols["omega0_rad_s"] = metrics.pop("omega0_rad_s")
    cols["admissible"] = metrics.pop("admissible")
    for name in spec.metrics:
        cols[name] = metrics[name]
    return pa.table({k: _arrow(k, v) for k, v in cols.items()})


def _arrow(name: str, values):
    import pyarrow as pa

    if name in ID_COLUMNS or name in ("prop", "isolated_prop", "false_alarms"):
        return pa.array(np.asarray(values, dtype=np.int64))
    v0 = values[0] if len(values) else 0.0
    if isinstance(v0, (bool, np.bool_)):
        return pa.array(np.asarray(values, dtype=bool))
    if isinstance(v0, str):
        return pa.array(list(values), type=pa.string())
    return pa.array(np.asarray(values, dtype=np.float64))


# --- hover recovery on the batch kernels -------------------------------------------------------

def run_hover(spec: CampaignSpec, rows: list[dict], gains) -> dict[str, np.ndarray]:
    """Metrics of the hover-recovery trials ``rows`` (one cell: shared fault, ω0, noise)."""
    first = rows[0]
    group = [f.name for f in FACTORS if f.group]
    for r in rows[1:]:
        if any(r[g] != first[g] for g in group):
            raise ValueError("a hover chunk must hold trials of one cell (shared fault, omega0)")
    h, crit = spec.hover, spec.criterion
    n = len(rows)
    vehicle = cell_vehicle(spec, first)
    noise = NoiseParams(snr_db=float(first["snr_db"]))
    free_air = math.isinf(h.altitude_m)
    sim = SimParams(control_hz=h.control_hz, ground_enabled=not free_air, noise=noise)
    fault = FaultSpec(int(first["prop"]), float(first["c_rad"]))  # the cell's (c, ω0)
    ctl = BatchController(vehicle, gains, None, n=n, fault=fault,
                          omega0=first["omega0"], control_hz=h.control_hz)
    w0 = ctl.omega0_target_rad_s  # the ω0 flown knowing the fault (theory's ω0)
    alpha0 = trim_pitch_rad(vehicle, fault.prop, fault.angle_rad, w0)
    # before a later onset the vehicle is healthy: all four at the healthy hover pitch
    alpha_healthy = np.full(4, vehicle.hover_pitch_rad(w0))
    faults = [trial_fault(spec, r) for r in rows]
    onset_us = np.array([round(float(r["fault_onset_s"]) * 1e6) for r in rows], dtype=np.int64)
    z0 = 0.0 if free_air else h.altitude_m
    states = np.empty((n, pl.NX))
    for i, r in enumerate(rows):
        states[i] = pl.initial_state(
            vehicle, pos_m=(0.0, 0.0, z0),
            vel_m_s=(r["vel0_east_m_s"], r["vel0_north_m_s"], r["vel0_up_m_s"]),
            euler_rad=(r["roll0_rad"], r["pitch0_rad"], r["yaw0_rad"]),
            rates_rad_s=(r["p0_rad_s"], r["q0_rad_s"], r["r0_rad_s"]),
            pitch_rad=alpha0 if onset_us[i] == 0 else alpha_healthy, omega0_rad_s=w0)
    plants = [plant_vehicle(vehicle, r) for r in rows]
    mismatched = any(p is not vehicle for p in plants)
    plant = pl.BatchPlant(states, vehicle, sim, vehicles=plants if mismatched else None)
    sensors = StateSensors(noise, n=n, rngs=[trial_rng(spec.seed, r["trial"], 1) for r in rows])
    est = Estimator(vehicle, noise, n=n, control_hz=h.control_hz)
    oracle = first["fault_knowledge"] == "oracle"
    pending = onset_us > 0  # not injected yet
    for i in range(n):
        if not pending[i]:  # there from power-up: the servo is at its angle already
            plant.set_fault_at(i, faults[i], settle=True)
        if oracle and not pending[i]:
            ctl.set_fault(plant.faults[i], index=i)
            est.set_fault(plant.faults[i], index=i)
        else:  # the law believes the vehicle healthy (until the onset, or the detection)
            ctl.set_fault(None, index=i)
            est.set_fault(None, index=i)
    # the estimator starts from its first measurement (never the plant's state), its servo
    # model at the trim the servos were last commanded to
    est.command(states[:, pl.PITCH])
    fdi = None if oracle else _Detection(vehicle, noise, spec, rows, h.control_hz, states)
    wind = _hover_wind(spec, rows, sim.dt_s)
    target = np.zeros((n, 3))
    target[:, 2] = z0
    # the tilt is measured from the trim attitude for the trial's mean wind (the thrust leans
    # into the drag k_β w|w|, eq. (1) at v = 0), not from the vertical
    trim_z = _trim_direction(plants, wind.mean_m_s if wind is not None else np.zeros((n, 3)))
    zero = np.zeros((n, 3))
    yaw = np.full(n, math.nan)
    armed = np.ones(n, dtype=np.bool_)

    div = sim.control_divider
    ticks = round(h.duration_s * h.control_hz)
    settle_tick = round(crit.settle_s * h.control_hz)
    mdiv = h.control_hz // h.metrics_hz
    r_from = ticks - round(h.r_window_s * h.control_hz)
    max_dev = np.zeros(n)
    settled_at = np.full(n, math.nan)
    recovered = np.zeros(n, dtype=bool)
    r_sum = np.zeros(n)
    r_abs_sum = np.zeros(n)  # Σ r|r| over the window (drag moment / kγ)
    r_start = np.zeros(n)
    r_count = 0
    ok = np.zeros(n, dtype=bool)
    for k in range(ticks):
        now_us = plant.now_us
        if pending.any():
            for i in np.flatnonzero(pending & (onset_us <= now_us)):
                i = int(i)
                plant.set_fault_at(i, faults[i])  # the servo slews there at d_α
                pending[i] = False
                if oracle:
                    ctl.set_fault(plant.faults[i], index=i)
                    est.set_fault(plant.faults[i], index=i)
        meas = sensors.sample(plant.states)
        e = est.update(now_us, meas)
        if fdi is not None:
            props, angles = fdi.update(now_us, meas, e, plant.states, ~pending)
            ctl.set_beliefs(props, angles)
            est.set_beliefs(props, angles)
        out = ctl.update(now_us, e, target, zero, yaw, armed)
        pitch = out[:, O_PITCH:O_PITCH + 4].copy()
        if fdi is not None:
            fdi.command(pitch)  # adds its probe (in place), records the commands
        est.command(pitch)
        plant.inputs[:, pl.U_PITCH_CMD] = pitch
        plant.inputs[:, pl.U_OMEGA0_CMD] = out[:, O_W0]
        for _ in range(div):
            if wind is not None:
                plant.inputs[:, pl.U_WIND] = wind.step(plant.states[:, pl.POS],
                                                       plant.states[:, pl.VEL])
            plant.step()
        kk = k + 1  # simulated time is now kk / control_hz
        if kk == r_from:
            r_start = plant.states[:, 12].copy()
        if kk >= r_from + 1:
            r = plant.states[:, 12]
            r_sum += r
            r_abs_sum += r * np.abs(r)
            r_count += 1
        if kk % mdiv == 0 or kk == settle_tick or kk == ticks:
            ok, dist = _within(plant.states, target, crit, trim_z)
            max_dev = np.fmax(max_dev, np.where(np.isfinite(dist), dist, np.inf))
            settled_at = np.where(ok, np.where(np.isnan(settled_at), kk / h.control_hz,
                                               settled_at), math.nan)
            if kk == settle_tick:
                recovered = ok.copy()
    s = plant.states
    finite = np.all(np.isfinite(s), axis=1)
    crashed = (s[:, pl.CRASHED] > 0.5) | ~finite
    tilt, rate, dist = _figures(s, target, trim_z)
    # the theory of the simulated vehicle (with a mismatch, not the one the controller knows)
    # at the angle its servo is stuck at (a jam: where it froze; pending: the cell's c)
    angles = [fault.angle_rad if f is None else float(f.angle_rad) for f in plant.faults]
    if mismatched or any(a != fault.angle_rad for a in angles):
        ths = [theory(p, fault.prop, a, w0) for p, a in zip(plants, angles, strict=True)]
        admissible = np.array([t["admissible"] for t in ths])
        r_star = np.array([t["r_star_rad_s"] for t in ths])
    else:
        th = theory(vehicle, fault.prop, fault.angle_rad, w0)
        admissible, r_star = np.full(n, th["admissible"]), np.full(n, th["r_star_rad_s"])
    # The yaw moment acting over the window, from the yaw-rate balance of eq. (2) (Ix = Iy or
    # p, q ≈ 0 once recovered): l·u4 + τ_ext = Iz ṙ + kγ r|r|, and the rate at which it would
    # balance the drag, as eq. (12) does for u4*: r_eq = sgn(M) √(|M| / kγ).
    # (with the simulated vehicle's Iz and kγ: this is a measurement of the plant's moment)
    window_s = max(r_count, 1) / h.control_hz
    kg = vehicle.drag_rotational_n_m_s2
    iz = np.array([p.inertia_z_kg_m2 for p in plants])
    moment = iz * (s[:, 12] - r_start) / window_s + kg * r_abs_sum / max(r_count, 1)
    r_eq = np.sign(moment) * np.sqrt(np.abs(moment) / kg) if kg > 0 else np.full(n, np.nan)
    return {
        "omega0_rad_s": np.full(n, w0),
        "admissible": admissible,
        "survived": recovered & ok & ~crashed,
        "recovered": recovered & ~crashed,
        "crashed": crashed,
        "max_deviation_m": max_dev,
        "settle_time_s": settled_at,
        "mean_r_rad_s": r_sum / max(r_count, 1),
        "spin_balance_r_rad_s": r_eq,
        "r_star_rad_s": r_star,
        "final_omega0_rad_s": s[:, pl.OMEGA0].copy(),
        "final_tilt_rad": tilt,
        "final_rate_rad_s": rate,
        "final_distance_m": dist,
        **(_no_detection(n) if fdi is None else fdi.metrics(onset_us, plant.faults)),
    }


def trial_fault(spec: CampaignSpec, inputs: dict) -> FaultSpec:
    """The plant's fault of a trial: its kind on its propeller at c (a jam from power-up
    freezes where the servo is: at c, the trim it starts at); an intermittent fault draws its
    episodes from the trial's stream 5."""
    prop, c, kind = int(inputs["prop"]), float(inputs["c_rad"]), inputs["fault_kind"]
    onset = float(inputs["fault_onset_s"])
    if kind == "jam-at" or (kind == "jam" and onset == 0.0):
        return FaultSpec(prop, c, "jam-at")
    if kind == "runaway":
        return FaultSpec(prop, c, "runaway")
    seed = int(trial_rng(spec.seed, inputs["trial"], 5).integers(2**31))
    return FaultSpec(prop, None, kind, seed=seed)


def _no_detection(n: int) -> dict:
    nan = np.full(n, math.nan)
    return {"detection_delay_s": nan, "isolation_delay_s": nan.copy(),
            "isolated_prop": np.zeros(n, dtype=np.int64), "angle_error_rad": nan.copy(),
            "false_alarms": np.zeros(n, dtype=np.int64)}


class _Detection:
    """The onboard fault detector of a hover chunk (``fault_knowledge = "detect"``), as
    ``montecarlo``'s batch runs it, and its figures from outside (onset, truth)."""

    def __init__(self, vehicle, noise, spec, rows, control_hz, states):
        from cvpp_sitl.control.fdi import FaultDetector, FdiConfig, FdiNoise
        from cvpp_sitl.model.params import ActuatorSensorParams
        from cvpp_sitl.model.sensors import ActuatorSensors

        n = len(rows)
        self.actuators = ActuatorSensors(
            vehicle, ActuatorSensorParams(), noise.enabled, n=n,
            rngs=[trial_rng(spec.seed, r["trial"], 6) for r in rows])
        # the trials start airborne: the detector runs from the first update
        self.fdi = FaultDetector(vehicle, FdiNoise.of(noise), n=n, control_hz=control_hz,
                                 config=FdiConfig(airborne_altitude_m=-1e9))
        self.fdi.seed_servo_model(states[:, pl.PITCH])  # what the servos were last told
        self.detected_us = np.full(n, -1, dtype=np.int64)
        self.isolated_us = np.full(n, -1, dtype=np.int64)
        self.false_alarms = np.zeros(n, dtype=np.int64)
        self._was = np.zeros(n, dtype=np.int64)

    def update(self, now_us, meas, est, plant_states, injected):
        from cvpp_sitl.control.fdi import STATUS_ISOLATED
        from cvpp_sitl.model.sensors import M_RATES, M_VEL

        o = self.fdi.update(now_us, meas[:, M_RATES], meas[:, M_VEL.start + 2], est,
                            self.actuators.sample(plant_states))
        status = o["status"]
        started = (status != 0) & (self._was == 0)
        self.false_alarms += started & ~injected
        new = started & injected & (self.detected_us < 0)
        self.detected_us[new] = o["t_detect_us"][new]  # the update that decided
        iso = (status == STATUS_ISOLATED) & injected & (self.isolated_us < 0)
        self.isolated_us[iso] = o["t_isolate_us"][iso]
        self._was = status.copy()
        return np.where(status == STATUS_ISOLATED, o["prop"], 0), o["c_hat_rad"]

    def command(self, pitch):
        self.fdi.probe(pitch)
        self.fdi.command(pitch)

    def metrics(self, onset_us, faults) -> dict:
        from cvpp_sitl.control.fdi import STATUS_ISOLATED

        o = self.fdi.out
        held = o["status"] == STATUS_ISOLATED
        true = np.array([math.nan if f is None else float(f.angle_rad) for f in faults])

        def delay(t):
            return np.where(t >= 0, (t - onset_us) * 1e-6, math.nan)

        return {"detection_delay_s": delay(self.detected_us),
                "isolation_delay_s": delay(self.isolated_us),
                "isolated_prop": np.where(held, o["prop"], 0).astype(np.int64),
                "angle_error_rad": np.where(held, o["c_hat_rad"] - true, math.nan),
                "false_alarms": self.false_alarms.copy()}


def _trim_direction(plants: list[VehicleParams], mean_wind_m_s: np.ndarray) -> np.ndarray | None:
    """Unit thrust direction (N, 3) of the trim in each trial's mean wind: m g ẑ − k_β w|w|
    (eq. (1) at v = 0); None when no trial has a wind (the trim is vertical)."""
    if not np.any(mean_wind_m_s != 0.0):
        return None
    kb = np.array([p.drag_linear_n_s2_m2 for p in plants])[:, None]
    d = -kb * mean_wind_m_s * np.abs(mean_wind_m_s)
    d[:, 2] += np.array([p.weight_n for p in plants])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _figures(s: np.ndarray, target: np.ndarray, trim_z: np.ndarray | None = None):
    q = s[:, pl.QUAT]
    cos_tilt = 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2)  # body z · world z
    if trim_z is not None:  # body z · the trim direction
        bx = 2.0 * (q[:, 1] * q[:, 3] + q[:, 0] * q[:, 2])
        by = 2.0 * (q[:, 2] * q[:, 3] - q[:, 0] * q[:, 1])
        cos_tilt = bx * trim_z[:, 0] + by * trim_z[:, 1] + cos_tilt * trim_z[:, 2]
    tilt = np.arccos(np.clip(cos_tilt, -1.0, 1.0))
    rate = np.maximum(np.abs(s[:, 10]), np.abs(s[:, 11]))
    d = s[:, pl.POS] - target
    dist = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2 + d[:, 2] ** 2)
    return tilt, rate, dist


def _within(s: np.ndarray, target: np.ndarray, crit, trim_z=None):
    tilt, rate, dist = _figures(s, target, trim_z)
    ok = (tilt < crit.tilt_rad) & (rate < crit.rate_rad_s) & (dist < crit.position_m)
    return ok, dist


def _hover_wind(spec: CampaignSpec, rows: list[dict], dt_s: float) -> BatchWindModel | None:
    """The chunk's wind (None when calm): mean, Gauss-Markov gusts (stream 2), Dryden
    turbulence (stream 4, one W20 for the chunk: a group factor) and 1-cosine gusts."""
    def col(name):
        return np.array([r[name] for r in rows], dtype=float)

    mean = np.array([[r["wind_east_m_s"], r["wind_north_m_s"], r["wind_up_m_s"]] for r in rows])
    std, peak = col("gust_std_m_s"), col("gust_peak_m_s")
    w20 = float(rows[0]["turbulence_w20_m_s"])
    if not (np.any(mean != 0.0) or np.any(std > 0.0) or w20 > 0.0 or np.any(peak != 0.0)):
        return None
    return BatchWindModel(
        mean, std, col("gust_time_constant_s"), dt_s,
        [trial_rng(spec.seed, r["trial"], 2) for r in rows],
        turbulence_w20_m_s=w20,
        turbulence_rngs=[trial_rng(spec.seed, r["trial"], 4) for r in rows] if w20 > 0 else None,
        gust_peak_m_s=peak, gust_start_s=col("gust_start_s"),
        gust_duration_s=col("gust_duration_s"))


# --- flights on the scalar SimVehicle ----------------------------------------------------------

def run_flights(spec: CampaignSpec, rows: list[dict], gains) -> dict[str, np.ndarray]:
    """Metrics of flight trials: each row flies the mission on its own ``SimVehicle``."""
    from cvpp_sitl.apps.flight import FlightOptions, fly
    from cvpp_sitl.autopilot.mission import parse_plan, parse_wpl

    text = spec.mission_text
    mission = (parse_plan(text, spec.flight.mission or "square.plan")
               if text.lstrip().startswith("{") else parse_wpl(text.lstrip(), spec.flight.mission))
    out: dict[str, list] = {k: [] for k in ("omega0_rad_s", "admissible", "survived", "crashed",
                                           "mission_complete", "max_deviation_m",
                                           "tracking_rmse_m", "mean_r_rad_s", "r_star_rad_s",
                                           "final_omega0_rad_s", "final_distance_m",
                                           *FDI_METRICS)}
    fs = spec.flight
    for r in rows:
        vehicle = cell_vehicle(spec, r)
        plant = plant_vehicle(vehicle, r)
        wind = WindParams(mean_east_m_s=r["wind_east_m_s"], mean_north_m_s=r["wind_north_m_s"],
                          mean_up_m_s=r["wind_up_m_s"], gust_std_m_s=r["gust_std_m_s"],
                          gust_time_constant_s=r["gust_time_constant_s"],
                          turbulence_w20_m_s=float(r["turbulence_w20_m_s"]),
                          discrete_gust_m_s=float(r["gust_peak_m_s"]),
                          discrete_gust_s=float(r["gust_duration_s"]),
                          discrete_gust_start_s=float(r["gust_start_s"]))
        sim = SimParams(control_hz=fs.control_hz, noise=NoiseParams(snr_db=float(r["snr_db"])),
                        wind=wind)
        seed = int(trial_rng(spec.seed, r["trial"], 3).integers(2**62))
        onset = float(r["fault_onset_s"])
        opt = FlightOptions(omega0=r["omega0"], fault=trial_fault(spec, r),
                            fault_at_s=onset if onset > 0.0 else None, hover_s=fs.hover_s,
                            max_time_s=fs.max_time_s, seed=seed, sensors=r["sensors"],
                            mismatch=_mismatch(r), fault_knowledge=r["fault_knowledge"])
        res = fly(mission, vehicle=vehicle, sim=sim, options=opt, gains=gains)
        w0 = float(res.options["omega0_rad_s"])
        fd = res.fdi
        angle = fd.get("true_angle_rad")  # where the servo stuck (a jam: where it froze)
        th = theory(plant, int(r["prop"]), float(r["c_rad"]) if angle is None else angle, w0)
        detect = r["fault_knowledge"] == "detect"
        out["detection_delay_s"].append(_num(fd.get("detection_delay_s")))
        out["isolation_delay_s"].append(_num(fd.get("isolation_delay_s")))
        out["isolated_prop"].append(int(fd.get("isolated_prop") or 0) if detect else 0)
        out["angle_error_rad"].append(_num(fd.get("angle_error_rad")) if detect else math.nan)
        out["false_alarms"].append(int(fd.get("false_alarms") or 0))
        out["omega0_rad_s"].append(w0)
        out["admissible"].append(th["admissible"])
        out["survived"].append(bool(res.mission_complete and not res.crashed))
        out["crashed"].append(bool(res.crashed))
        out["mission_complete"].append(bool(res.mission_complete))
        out["max_deviation_m"].append(_num(res.max_path_deviation_m))
        out["tracking_rmse_m"].append(_num(res.tracking_rmse_m))
        out["mean_r_rad_s"].append(_num(res.hover_yaw_rate_rad_s))
        out["r_star_rad_s"].append(th["r_star_rad_s"])
        out["final_omega0_rad_s"].append(float(res.trace["omega0_rad_s"][-1]))
        out["final_distance_m"].append(_num(res.landing_error_m))
    return {k: np.asarray(v) for k, v in out.items()}


def _mismatch(inputs: dict) -> ModelMismatch:
    return ModelMismatch(**{t: 1.0 + float(inputs.get(name, 0.0))
                            for name, targets in MISMATCH_FIELDS.items() for t in targets})


def _num(v) -> float:
    return math.nan if v is None else float(v)
