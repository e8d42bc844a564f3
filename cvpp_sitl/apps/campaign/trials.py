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
:class:`BatchController`, which hold the cell's fault, ω0 and noise figures for all N.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cvpp_sitl.control.controller import O_PITCH, O_W0, BatchController
from cvpp_sitl.control.estimator import Estimator
from cvpp_sitl.model import analysis
from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.params import FaultSpec, NoiseParams, SimParams, VehicleParams, WindParams
from cvpp_sitl.model.sensors import StateSensors
from cvpp_sitl.model.wind_batch import BatchWindModel

from .spec import FACTORS, CampaignSpec, trial_inputs, trial_rng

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

    if name in ID_COLUMNS or name == "prop":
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
    fault = FaultSpec(int(first["prop"]), float(first["c_rad"]))
    ctl = BatchController(vehicle, gains, None, n=n, fault=fault,
                          omega0=first["omega0"], control_hz=h.control_hz)
    w0 = ctl.omega0_target_rad_s
    alpha0 = trim_pitch_rad(vehicle, fault.prop, fault.angle_rad, w0)
    z0 = 0.0 if free_air else h.altitude_m
    states = np.empty((n, pl.NX))
    for i, r in enumerate(rows):
        states[i] = pl.initial_state(
            vehicle, pos_m=(0.0, 0.0, z0),
            vel_m_s=(r["vel0_east_m_s"], r["vel0_north_m_s"], r["vel0_up_m_s"]),
            euler_rad=(r["roll0_rad"], r["pitch0_rad"], r["yaw0_rad"]),
            rates_rad_s=(r["p0_rad_s"], r["q0_rad_s"], r["r0_rad_s"]),
            pitch_rad=alpha0, omega0_rad_s=w0)
    plant = pl.BatchPlant(states, vehicle, sim)
    plant.set_fault(fault)
    sensors = StateSensors(noise, n=n, rngs=[trial_rng(spec.seed, r["trial"], 1) for r in rows])
    est = Estimator(vehicle, noise, n=n, control_hz=h.control_hz)
    est.set_fault(fault)
    # the estimator starts from its first measurement (never the plant's state), its servo
    # model at the trim the servos were last commanded to
    est.command(states[:, pl.PITCH])
    wind = _hover_wind(spec, rows, sim.dt_s)
    target = np.zeros((n, 3))
    target[:, 2] = z0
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
        e = est.update(now_us, sensors.sample(plant.states))
        out = ctl.update(now_us, e, target, zero, yaw, armed)
        pitch = out[:, O_PITCH:O_PITCH + 4]
        est.command(pitch)
        plant.inputs[:, pl.U_PITCH_CMD] = pitch
        plant.inputs[:, pl.U_OMEGA0_CMD] = out[:, O_W0]
        for _ in range(div):
            if wind is not None:
                plant.inputs[:, pl.U_WIND] = wind.step()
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
            ok, dist = _within(plant.states, target, crit)
            max_dev = np.fmax(max_dev, np.where(np.isfinite(dist), dist, np.inf))
            settled_at = np.where(ok, np.where(np.isnan(settled_at), kk / h.control_hz,
                                               settled_at), math.nan)
            if kk == settle_tick:
                recovered = ok.copy()
    s = plant.states
    finite = np.all(np.isfinite(s), axis=1)
    crashed = (s[:, pl.CRASHED] > 0.5) | ~finite
    tilt, rate, dist = _figures(s, target)
    th = theory(vehicle, fault.prop, fault.angle_rad, w0)
    # The yaw moment acting over the window, from the yaw-rate balance of eq. (2) (Ix = Iy or
    # p, q ≈ 0 once recovered): l·u4 + τ_ext = Iz ṙ + kγ r|r|, and the rate at which it would
    # balance the drag, as eq. (12) does for u4*: r_eq = sgn(M) √(|M| / kγ).
    window_s = max(r_count, 1) / h.control_hz
    kg = vehicle.drag_rotational_n_m_s2
    moment = (vehicle.inertia_z_kg_m2 * (s[:, 12] - r_start) / window_s
              + kg * r_abs_sum / max(r_count, 1))
    r_eq = np.sign(moment) * np.sqrt(np.abs(moment) / kg) if kg > 0 else np.full(n, np.nan)
    return {
        "omega0_rad_s": np.full(n, w0),
        "admissible": np.full(n, th["admissible"]),
        "survived": recovered & ok & ~crashed,
        "recovered": recovered & ~crashed,
        "crashed": crashed,
        "max_deviation_m": max_dev,
        "settle_time_s": settled_at,
        "mean_r_rad_s": r_sum / max(r_count, 1),
        "spin_balance_r_rad_s": r_eq,
        "r_star_rad_s": np.full(n, th["r_star_rad_s"]),
        "final_omega0_rad_s": s[:, pl.OMEGA0].copy(),
        "final_tilt_rad": tilt,
        "final_rate_rad_s": rate,
        "final_distance_m": dist,
    }


def _figures(s: np.ndarray, target: np.ndarray):
    q = s[:, pl.QUAT]
    cos_tilt = 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2)
    tilt = np.arccos(np.clip(cos_tilt, -1.0, 1.0))
    rate = np.maximum(np.abs(s[:, 10]), np.abs(s[:, 11]))
    d = s[:, pl.POS] - target
    dist = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2 + d[:, 2] ** 2)
    return tilt, rate, dist


def _within(s: np.ndarray, target: np.ndarray, crit) -> tuple[np.ndarray, np.ndarray]:
    tilt, rate, dist = _figures(s, target)
    ok = (tilt < crit.tilt_rad) & (rate < crit.rate_rad_s) & (dist < crit.position_m)
    return ok, dist


def _hover_wind(spec: CampaignSpec, rows: list[dict], dt_s: float) -> BatchWindModel | None:
    mean = np.array([[r["wind_east_m_s"], r["wind_north_m_s"], r["wind_up_m_s"]] for r in rows])
    std = np.array([r["gust_std_m_s"] for r in rows])
    if not (np.any(mean != 0.0) or np.any(std > 0.0)):
        return None
    tau = np.array([r["gust_time_constant_s"] for r in rows])
    return BatchWindModel(mean, std, tau, dt_s,
                          [trial_rng(spec.seed, r["trial"], 2) for r in rows])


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
                                           "final_omega0_rad_s", "final_distance_m")}
    fs = spec.flight
    for r in rows:
        vehicle = cell_vehicle(spec, r)
        wind = WindParams(mean_east_m_s=r["wind_east_m_s"], mean_north_m_s=r["wind_north_m_s"],
                          mean_up_m_s=r["wind_up_m_s"], gust_std_m_s=r["gust_std_m_s"],
                          gust_time_constant_s=r["gust_time_constant_s"])
        sim = SimParams(control_hz=fs.control_hz, noise=NoiseParams(snr_db=float(r["snr_db"])),
                        wind=wind)
        seed = int(trial_rng(spec.seed, r["trial"], 3).integers(2**62))
        onset = float(r["fault_onset_s"])
        opt = FlightOptions(omega0=r["omega0"], fault=FaultSpec(int(r["prop"]),
                                                                float(r["c_rad"])),
                            fault_at_s=onset if onset > 0.0 else None, hover_s=fs.hover_s,
                            max_time_s=fs.max_time_s, seed=seed,
                            sensors="state",  # the campaign's `sensors` factor: state only
                            fault_knowledge="oracle")  # the spec's fault_knowledge factor
        res = fly(mission, vehicle=vehicle, sim=sim, options=opt, gains=gains)
        w0 = float(res.options["omega0_rad_s"])
        th = theory(vehicle, int(r["prop"]), float(r["c_rad"]), w0)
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


def _num(v) -> float:
    return math.nan if v is None else float(v)
