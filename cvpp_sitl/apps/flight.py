"""Headless flight: plant, sensors, estimator, controller, executor and recorder in lockstep.

One loop in simulated time, as fast as the machine allows (``cvpp-sitl fly``). The onboard side
is :class:`cvpp_sitl.autopilot.vehicle.SimVehicle`, the very object the real-time emulator runs
(same controller, estimator, commander and mission executor). Per control period (``SimParams.
control_hz``, an integer divider of the physics rate): the estimator samples the sensors from the
plant and filters, the commander's mission executor (at ``executor_hz``, its setpoint
extrapolated along its velocity in between) gives the reference, the controller computes the
commands, and the plant runs the physics steps of the period. The recorder gets the plant and
actuator state every physics step, every controller output, estimate and setpoint, the mission
events and the fault; the caller adds the run's options as metadata.

The vehicle starts disarmed at rest on the ground at home; ``fly`` uploads the mission, waits for
the pre-arm checks (the estimator converging from its first measurements: 0.8 s with the paper's
20 dB noise, none without noise), then arms and starts it, as a ground station would; the
commander disarms after the landing. A fault is present from the start (the paper's
experiments) or injected at ``fault_at_s`` (or ``fault_at_leg_s`` into the mission's legs). With
``fault_knowledge="detect"`` (the default) the onboard fault detector has to find it (a fault
present from the start fails the pre-flight sweep: the vehicle refuses to arm); ``"oracle"``
tells the controller at once, as the paper assumes. The figures of the detector (onset,
detection, delay, isolated propeller, estimated angle, false alarms) come with the result
(:class:`FdiTracker`). ``hover_s`` > 0 inserts a hover hold of that length
after the take-off (a LOITER_TIME item): the hover yaw rate is measured there (mean of the true
body rate r over the last ``yaw_window_s`` of the hold) and compared with r* of eq. (14).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from cvpp_sitl.autopilot.mission import (
    EventKind,
    ExecutorConfig,
    Mission,
    MissionItem,
    Phase,
    path_distance_m,
)
from cvpp_sitl.autopilot.tracking import phase_code, tracking_figures
from cvpp_sitl.autopilot.vehicle import SimVehicle, VehicleOptions, r_star_for
from cvpp_sitl.control.controller import ControllerConfig, ControllerGains
from cvpp_sitl.control.estimator import EstimatorConfig
from cvpp_sitl.control.fdi import FdiConfig
from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.frames import PX4_DEFAULT_HOME, Home
from cvpp_sitl.model.params import FaultSpec, ModelMismatch, SimParams, VehicleParams

#: The paper's 10 m square (experiment 1), in the repository's missions/ folder.
SQUARE_PLAN = Path(__file__).resolve().parents[2] / "missions" / "square.plan"


@dataclass(frozen=True)
class FlightOptions:
    """What shapes a headless flight besides the vehicle and :class:`SimParams`."""

    omega0: float | str = 707.7  # rad/s, or "auto"
    fault: FaultSpec | None = None  # stuck propeller; angle None = frozen where it is
    fault_at_s: float | None = None  # None: from the start (paper); else injection time [s]
    # ... or once the mission's legs (setpoint phase WAYPOINT) have taken this long [s]: the
    # same point of the mission whatever happened before (campaigns, detect against oracle)
    fault_at_leg_s: float | None = None
    hover_s: float = 60.0  # hover hold after take-off [s]; 0 = none
    yaw_window_s: float = 10.0  # the hover yaw rate is the mean over this end of the hold
    fault_window_s: float = 5.0  # altitude loss measured over this long after injection
    executor_hz: int = 50
    max_time_s: float = 600.0
    align_timeout_s: float = 60.0  # wait at most this long on the ground for the pre-arm checks
    sensors: str = "avionics"  # or "state": the paper's full-state model (VehicleOptions)
    mismatch: ModelMismatch = ModelMismatch()  # the plant's parameters / the nominal ones
    seed: int = 0
    fault_knowledge: str = "detect"  # "detect" (onboard detector) or "oracle" (told at once)

    def __post_init__(self) -> None:
        if self.fault_at_s is not None and self.fault_at_leg_s is not None:
            raise ValueError("fault_at_s and fault_at_leg_s exclude each other")
        if self.fault_at_leg_s is not None and not (math.isfinite(self.fault_at_leg_s)
                                                    and self.fault_at_leg_s >= 0.0):
            raise ValueError(f"fault_at_leg_s must be a finite time >= 0 s, got "
                             f"{self.fault_at_leg_s!r}")
        if self.fault_knowledge not in ("detect", "oracle"):
            raise ValueError(f"fault knowledge must be 'detect' or 'oracle', got "
                             f"{self.fault_knowledge!r}")
        if (self.fault is not None and self.fault.angle_rad is None and self.fault_at_s is None
                and self.fault_at_leg_s is None):
            raise ValueError(
                "a fault from the start needs its angle (--stuck-angle); an angle-less fault "
                "freezes the servo where it is, which needs an injection time (--fault-at-s)"
            )
        for name in ("hover_s", "max_time_s", "yaw_window_s", "fault_window_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.fault_at_s is not None and not (math.isfinite(self.fault_at_s)
                                                and self.fault_at_s >= 0.0):
            raise ValueError(f"fault_at_s must be a finite time >= 0 s, got {self.fault_at_s!r}")
        if not (isinstance(self.executor_hz, int) and self.executor_hz > 0):
            raise ValueError(f"executor_hz must be a positive integer, got {self.executor_hz!r}")


@dataclass
class FlightResult:
    """Figures of one flight (JSON-ready via :meth:`summary`) and a 50 Hz trace for plots."""

    mission_complete: bool
    landed: bool
    crashed: bool
    sim_time_s: float
    wall_time_s: float
    tracking: dict  # autopilot.tracking.tracking_figures: horizontal and 3-D, legs and flight
    landing_error_m: float
    hover_yaw_rate_rad_s: float | None
    r_star_rad_s: float | None
    fault_altitude_loss_m: float | None
    options: dict
    trace: dict[str, np.ndarray] = field(repr=False)
    path_enu_m: np.ndarray = field(repr=False)
    log_path: str | None = None
    impact: dict | None = None  # how it hit the ground, when crashed (vehicle.Impact)
    fdi: dict = field(default_factory=dict)  # FdiTracker.summary()

    @property
    def tracking_rmse_m(self) -> float:
        return self.tracking["tracking_rmse_m"]

    @property
    def max_tracking_error_m(self) -> float:
        return self.tracking["max_tracking_error_m"]

    @property
    def max_path_deviation_m(self) -> float:
        return self.tracking["max_path_deviation_m"]

    @property
    def realtime_factor(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else math.inf

    def summary(self) -> dict:
        def num(v):
            return None if v is None or not math.isfinite(v) else round(float(v), 6)

        return {
            "mission_complete": self.mission_complete,
            "landed": self.landed,
            "crashed": self.crashed,
            "impact": self.impact,
            "sim_time_s": num(self.sim_time_s),
            "wall_time_s": num(self.wall_time_s),
            "realtime_factor": num(self.realtime_factor),
            **{k: (v if isinstance(v, int) else num(v)) for k, v in self.tracking.items()},
            "landing_error_m": num(self.landing_error_m),
            "hover_yaw_rate_rad_s": num(self.hover_yaw_rate_rad_s),
            "r_star_rad_s": num(self.r_star_rad_s),
            "fault_altitude_loss_m": num(self.fault_altitude_loss_m),
            "log_path": self.log_path,
            **self.fdi,
            **self.options,
        }


class FdiTracker:
    """The detector's figures over one flight, from outside the vehicle (it may read the truth).

    ``onset`` marks the injection (the plant's fault). A *false alarm* is the detector leaving
    "healthy" (suspected or isolated) while the plant has no fault; the *detection* is its first
    departure from healthy at or after the onset; the isolation its first isolation after it.
    """

    def __init__(self):
        self.onset_us: int | None = None
        self.fault: FaultSpec | None = None
        self.false_alarms = 0
        self.detected_us: int | None = None
        self.first_residual_us: int | None = None
        self.isolated_us: int | None = None
        self.isolated_prop: int | None = None
        self.angle_at_isolation_rad: float | None = None
        self._status = 0

    def onset(self, veh: SimVehicle) -> None:
        self.onset_us = veh.now_us
        self.fault = veh.plant.fault

    def update(self, veh: SimVehicle) -> None:
        if veh.fdi is None:
            return
        o = veh.fdi.out[0]
        status = int(o["status"])
        # the detector's own times (the update that decided), not the clock after the step
        if status != 0 and self._status == 0:
            if self.onset_us is None:
                self.false_alarms += 1
            elif self.detected_us is None:
                self.detected_us = int(o["t_detect_us"])
                t_first = int(o["t_first_us"])
                self.first_residual_us = t_first if t_first >= self.onset_us else None
        if status == 2 and self.isolated_us is None and self.onset_us is not None:
            self.isolated_us = int(o["t_isolate_us"])
            self.isolated_prop = int(o["prop"])
            self.angle_at_isolation_rad = float(o["c_hat_rad"])
        self._status = status

    def summary(self, veh: SimVehicle) -> dict:
        """The JSON keys of ``fly --json`` (times in simulated seconds; None when n/a)."""
        def s(us):
            return None if us is None else round(us * 1e-6, 6)

        def delay(us):
            return None if us is None or self.onset_us is None else round(
                (us - self.onset_us) * 1e-6, 6)

        est = veh.fdi.isolated() if veh.fdi is not None else None
        truth = veh.plant.fault if self.fault is not None else None
        angle = None if est is None else round(est[1], 6)
        return {
            "fault_onset_s": s(self.onset_us),
            "fault_kind": None if self.fault is None else self.fault.kind,
            "fault_detected_s": s(self.detected_us),
            "detection_delay_s": delay(self.detected_us),
            "first_residual_s": s(self.first_residual_us),
            "fault_isolated_s": s(self.isolated_us),
            "isolation_delay_s": delay(self.isolated_us),
            "isolated_prop": None if est is None else est[0],
            "estimated_angle_rad": angle,
            "angle_at_isolation_rad": None if self.angle_at_isolation_rad is None
            else round(self.angle_at_isolation_rad, 6),
            "true_prop": None if truth is None else truth.prop,
            "true_angle_rad": None if truth is None else round(float(truth.angle_rad), 6),
            "angle_error_rad": None if est is None or truth is None
            else round(est[1] - float(truth.angle_rad), 6),
            "false_alarms": self.false_alarms if veh.fdi is not None else None,
        }


def with_hover_hold(items: tuple[MissionItem, ...], hover_s: float) -> tuple[tuple, int | None]:
    """Insert a LOITER_TIME of ``hover_s`` after the first TAKEOFF; returns (items, its seq)."""
    if hover_s <= 0.0:
        return items, None
    out: list[MissionItem] = []
    hold_seq = None
    for item in items:
        out.append(dataclasses.replace(item, seq=len(out) + 1))
        if hold_seq is None and item.command == mavlink.MAV_CMD_NAV_TAKEOFF:
            hold_seq = len(out) + 1
            out.append(MissionItem(seq=hold_seq, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                   command=mavlink.MAV_CMD_NAV_LOITER_TIME, param1=hover_s,
                                   x=0.0, y=0.0, z=0.0))
    return tuple(out), hold_seq


def fly(
    mission: Mission,
    *,
    vehicle: VehicleParams | None = None,
    sim: SimParams | None = None,
    options: FlightOptions | None = None,
    gains: ControllerGains | None = None,
    controller_config: ControllerConfig | None = None,
    estimator_config: EstimatorConfig | None = None,
    executor_config: ExecutorConfig | None = None,
    fdi_config: FdiConfig | None = None,
    recorder=None,
    home: Home | None = None,
    progress: Callable[[float], None] | None = None,
) -> FlightResult:
    """Fly ``mission`` headless and return its figures. ``recorder``: a Recorder or None.

    The onboard side is :class:`cvpp_sitl.autopilot.vehicle.SimVehicle`, the same object the
    real-time emulator runs: the mission is uploaded, the vehicle armed and the mission started
    through the commander's own commands, as a ground station would. ``gains`` default to
    :func:`cvpp_sitl.control.synthesis.default_gains` for the vehicle (computed once, offline);
    ``progress`` is called with the simulated time [s] about once per second.
    """
    from cvpp_sitl.autopilot import commands as lc

    vehicle = vehicle or VehicleParams()
    sim = sim or SimParams(control_hz=250)
    opt = options or FlightOptions()
    if opt.fault is not None:
        opt.fault.check_angle(vehicle)
    if sim.control_hz % opt.executor_hz:
        raise ValueError(f"executor_hz={opt.executor_hz} must divide control_hz={sim.control_hz}")
    if gains is None:
        from cvpp_sitl.control.synthesis import (
            default_gains,  # offline design (python-control), not the loop
        )

        gains = default_gains(vehicle)
    home = home or mission.home or PX4_DEFAULT_HOME
    items, hold_seq = with_hover_hold(mission.items, opt.hover_s)
    exec_cfg = executor_config or ExecutorConfig()
    veh = SimVehicle(
        vehicle, sim, home=home,
        options=VehicleOptions(omega0=opt.omega0, reference_hz=opt.executor_hz, seed=opt.seed,
                               sensors=opt.sensors, fault_knowledge=opt.fault_knowledge),
        gains=gains, controller_config=controller_config, estimator_config=estimator_config,
        executor_config=exec_cfg, fdi_config=fdi_config, recorder=recorder,
        mismatch=opt.mismatch,
    )
    origin = lc.Origin(link_id=0, sysid=255, compid=190)
    tracker = FdiTracker()
    mid_flight = opt.fault_at_s is not None or opt.fault_at_leg_s is not None
    if opt.fault is not None and not mid_flight:  # present from power-up: the servo is there
        veh.set_fault(opt.fault, source="fly", settle=True)
        tracker.onset(veh)
    # As a ground station would: wait (disarmed, on the ground) until the pre-arm checks pass,
    # i.e. the estimator has converged from its first measurements.
    wait_steps = round(opt.align_timeout_s * sim.control_hz)
    for _ in range(wait_steps):
        if veh.prearm_failure() is None:
            break
        veh.control_step()
    # The ground station uploads the mission once the vehicle knows where it is.
    veh.handle(lc.MissionUploaded(items=items, origin=origin), source="fly")
    path = veh.planned_path_enu_m  # the same path log info reads from /mission/items
    for cmd in (lc.Arm(origin=origin), lc.MissionStart(origin=origin)):
        decision = veh.handle(cmd)
        if decision is None or decision.result != 0:  # MAV_RESULT_ACCEPTED
            text = getattr(decision, "text", None) or "refused"
            raise ValueError(f"the vehicle refused {type(cmd).__name__}: {text}")
    fault_at_us = None if opt.fault_at_s is None else round(opt.fault_at_s * 1e6)
    leg_us, fault_at_leg_us = 0, None if opt.fault_at_leg_s is None else round(
        opt.fault_at_leg_s * 1e6)
    plant = veh.plant
    control_hz = sim.control_hz
    trace_div = control_hz // opt.executor_hz
    max_steps = round(opt.max_time_s * control_hz)
    mission_complete = False
    disarmed_at_us = None
    tr_t, tr_state, tr_ref, tr_phase, tr_seq = [], [], [], [], []
    fault_z0 = None
    fault_zmin = math.inf
    next_progress_us = 1_000_000
    t_wall0 = time.perf_counter()
    track_pos = np.empty((max_steps, 3))  # true position at the start of each period
    track_phase = np.empty(max_steps, dtype=np.int64)  # and the phase of that period
    track_est = np.empty((max_steps, 3))  # the onboard estimate of the position then
    n_track = 0
    for k in range(max_steps):
        now_us = plant.now_us
        if fault_at_leg_us is not None and fault_z0 is None and leg_us >= fault_at_leg_us:
            fault_at_us = now_us
        if fault_at_us is not None and fault_z0 is None and now_us >= fault_at_us:
            veh.set_fault(opt.fault, source="fly")
            tracker.onset(veh)
            fault_z0 = float(plant.state[2])
        track_pos[n_track] = plant.state[0:3]
        veh.control_step()
        if veh.setpoint is not None and veh.setpoint.phase == Phase.WAYPOINT:
            leg_us += plant.now_us - now_us
        tracker.update(veh)
        if veh.preflight_failure is not None:
            raise ValueError(f"the vehicle refused to arm: PreArm: {veh.sweep.failure}")
        track_est[n_track] = veh.est.est[0, 0:3]  # what it believed at that moment (t_k)
        track_phase[n_track] = phase_code(None if veh.setpoint is None else veh.setpoint.phase)
        n_track += 1
        for ev in veh.pop_events():
            if ev.kind == EventKind.MISSION_COMPLETE:
                mission_complete = True
        if k % trace_div == 0:
            s = plant.state.copy()
            sp = veh.setpoint
            tr_t.append(now_us)
            tr_state.append(s)
            tr_ref.append(s[0:3] if sp is None else sp.pos_enu_m)
            tr_phase.append(Phase.IDLE if sp is None else sp.phase)
            tr_seq.append(None if sp is None else sp.seq)
        if fault_z0 is not None and plant.now_us - fault_at_us <= opt.fault_window_s * 1e6:
            fault_zmin = min(fault_zmin, float(plant.state[2]))
        if disarmed_at_us is None and not veh.commander.armed:
            disarmed_at_us = plant.now_us
        if disarmed_at_us is not None and plant.now_us - disarmed_at_us >= 1_000_000:
            break
        if progress is not None and plant.now_us >= next_progress_us:
            progress(plant.now_us * 1e-6)
            next_progress_us += 1_000_000
    wall = time.perf_counter() - t_wall0
    if recorder is not None:
        recorder.flush()

    # -- figures ----------------------------------------------------------------------------
    t = np.array(tr_t) * 1e-6
    states = np.array(tr_state)
    pos = states[:, pl.POS]
    rates = states[:, pl.RATES]
    phase = np.array([str(p) for p in tr_phase])
    seq = np.array([-1 if q is None else q for q in tr_seq])
    dist = path_distance_m(pos, path)
    figures = tracking_figures(track_pos[:n_track], track_phase[:n_track], path)
    # The same on the onboard estimate: what the controller achieved in its own frame; the
    # difference to the figures above is the navigation error (GPS, EKF).
    believed = tracking_figures(track_est[:n_track], track_phase[:n_track], path)
    figures["estimate_tracking_rmse_3d_m"] = believed["tracking_rmse_3d_m"]
    figures["navigation_error_rms_m"] = float(np.sqrt(np.mean(np.sum(
        (track_est[:n_track] - track_pos[:n_track]) ** 2, axis=1)))) if n_track else math.nan
    landing_error = float(np.linalg.norm(plant.state[0:2] - path[-1, 0:2]))
    hover_r = None
    hover_w0 = None
    window_start_s = None
    if hold_seq is not None:
        in_hold = (seq == hold_seq) & (phase == str(Phase.LOITER))
        if in_hold.any():
            t_end = t[in_hold][-1]
            window = in_hold & (t >= t_end - opt.yaw_window_s)
            hover_r = float(np.mean(rates[window, 2]))
            hover_w0 = float(np.mean(states[window, pl.OMEGA0]))
            window_start_s = float(t[window][0])
    ctl = veh.ctl
    w0_final = ctl.omega0_target_rad_s
    r_star = None if ctl.fault is None else r_star_for(vehicle, ctl.fault, w0_final)
    spin = spin_up_check(vehicle, r_star, t, pos[:, 2], opt.fault_at_s, window_start_s,
                         opt.hover_s)
    fault_loss = None if fault_z0 is None else max(0.0, fault_z0 - fault_zmin)
    f = ctl.fault
    options = {
        "omega0": opt.omega0,
        "omega0_rad_s": round(w0_final, 6),
        # the motor's actual speed where the hover yaw rate is measured: with "auto" the yaw-rate
        # trim (beyond the paper, docs/controller.md) moves it off omega0_rad_s, the target r*
        # is computed at
        "hover_omega0_rad_s": None if hover_w0 is None else round(hover_w0, 6),
        "stuck_prop": None if f is None else f.prop,
        "stuck_angle_rad": None if f is None else round(float(f.angle_rad), 9),
        "fault_at_s": opt.fault_at_s,
        "fault_at_leg_s": opt.fault_at_leg_s,
        "fault_knowledge": opt.fault_knowledge,
        "sensors": opt.sensors,
        "mismatch": None if opt.mismatch.is_nominal else dataclasses.asdict(opt.mismatch),
        "wind": {k: v for k, v in dataclasses.asdict(sim.wind).items() if v} or None,
        "noise_snr_db": sim.noise.snr_db if sim.noise.enabled else None,
        "noise_sigma": sim.noise.sigma() if sim.noise.enabled else None,
        "servo_cutoff_hz": vehicle.servo_cutoff_hz,
        "control_hz": control_hz,
        "physics_hz": sim.physics_hz,
        "hover_s": opt.hover_s,
        "seed": opt.seed,
        **spin,
    }
    trace = {
        "t_s": t, "pos_enu_m": pos, "ref_enu_m": np.array(tr_ref),
        "euler_rad": pl.euler_from_quat(states[:, pl.QUAT]), "rates_rad_s": rates,
        "pitch_rad": states[:, pl.PITCH], "omega0_rad_s": states[:, pl.OMEGA0], "phase": phase,
        "path_distance_m": dist,
    }
    return FlightResult(
        mission_complete=mission_complete and not plant.crashed,
        landed=bool(plant.on_ground and not veh.commander.armed and not plant.crashed),
        crashed=plant.crashed,
        impact=None if veh.impact is None else {
            k: round(v, 4) for k, v in dataclasses.asdict(veh.impact).items()},
        sim_time_s=plant.now_us * 1e-6,
        wall_time_s=wall,
        tracking=figures,
        landing_error_m=landing_error,
        hover_yaw_rate_rad_s=hover_r,
        r_star_rad_s=r_star,
        fault_altitude_loss_m=fault_loss,
        options=options,
        trace=trace,
        path_enu_m=path,
        log_path=None if recorder is None or getattr(recorder, "path", None) is None
        else str(recorder.path),
        fdi=tracker.summary(veh),
    )


#: The hover yaw rate counts as converged when the tanh spin-up law leaves it within this share
#: of r* at the start of the measuring window.
SPIN_UP_TOLERANCE = 0.02


def spin_up_check(vehicle: VehicleParams, r_star: float | None, t_s: np.ndarray,
                  z_m: np.ndarray, fault_at_s: float | None, window_start_s: float | None,
                  hover_s: float) -> dict:
    """Has the yaw rate had time to reach r* before the hover window? (docs/controller.md §4)

    Without feedback on yaw, r obeys Iz ṙ = u4* − k_γ r|r|: from r = 0 it follows
    r* tanh(t/τ) with τ = Iz/(k_γ |r*|) (21 s for experiment 1). The spin starts when the
    vehicle leaves the ground with the fault in force (friction holds it on the ground). Returns
    ``spin_up_time_constant_s``, ``hover_yaw_rate_converged`` (None when not applicable) and
    ``hover_s_needed`` (the hold that would leave it within ``SPIN_UP_TOLERANCE`` of r*).
    """
    out = {"spin_up_time_constant_s": None, "hover_yaw_rate_converged": None,
           "hover_s_needed": None}
    if r_star is None or not math.isfinite(r_star) or r_star == 0.0:
        return out
    kg = vehicle.drag_rotational_n_m_s2
    if kg <= 0.0:
        return out
    tau = vehicle.inertia_z_kg_m2 / (kg * abs(r_star))
    out["spin_up_time_constant_s"] = round(tau, 3)
    if window_start_s is None:
        return out
    start = fault_at_s or 0.0
    airborne = (t_s >= start) & (z_m > 0.05)
    spin_start = float(t_s[airborne][0]) if airborne.any() else start
    need = math.atanh(1.0 - SPIN_UP_TOLERANCE) * tau  # time the spin needs before the window
    elapsed = window_start_s - spin_start
    out["hover_yaw_rate_converged"] = bool(elapsed >= need)
    out["hover_s_needed"] = round(hover_s + max(0.0, need - elapsed), 1)
    return out
# --- what a `fly` log records to be resimulated ----------------------------------------------

#: Name of the MCAP metadata record that describes a `fly` run (read by :func:`resimulate_fly`).
FLY_CONFIG = "fly_config"


def _json_safe(value):
    """Floats as JSON cannot hold them (inf, nan) as strings."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    return value


def fly_config_metadata(mission_text: str, *, vehicle: VehicleParams, sim: SimParams,
                        options: FlightOptions) -> dict[str, str]:
    """The ``fly_config`` metadata of a run: everything :func:`resimulate_fly` needs."""
    import json

    opts = dataclasses.asdict(options)
    return {
        "mission_text": mission_text,
        "options": json.dumps(_json_safe(opts)),
        "vehicle": json.dumps(_json_safe(dataclasses.asdict(vehicle))),
        "noise": json.dumps(_json_safe(dataclasses.asdict(sim.noise))),
        "wind": json.dumps(_json_safe(dataclasses.asdict(sim.wind))),
        "ground_enabled": json.dumps(sim.ground_enabled),
        "physics_hz": str(sim.physics_hz),
        "control_hz": str(sim.control_hz),
    }


def _fly_inputs(meta: dict[str, str], attachments) -> tuple:
    """(mission, vehicle, sim, options, notes) from ``fly_config`` (or, for logs written
    before it existed, the ``cvpp_sitl`` record of a fly log and its mission attachment).
    ValueError naming what is unreadable."""
    import json

    from cvpp_sitl.autopilot.mission import parse_plan, parse_wpl
    from cvpp_sitl.model.params import NoiseParams, WindParams

    notes = []

    def load(key: str, default=None):
        text = meta.get(key)
        if text is None:
            if default is not None:
                return default
            raise ValueError(f"fly metadata: {key} is missing")
        try:
            return json.loads(text) if isinstance(text, str) else text
        except (ValueError, RecursionError):
            raise ValueError(f"fly metadata: {key} is not JSON") from None

    def num(v):  # _json_safe wrote non-finite floats as their repr; other strings stay
        return float(v) if isinstance(v, str) and v in ("inf", "-inf", "nan") else v

    def obj(key: str) -> dict:
        value = load(key, {})
        if not isinstance(value, dict):
            raise ValueError(f"fly metadata: {key} is not an object")
        return {k: num(v) for k, v in value.items()}

    text = meta.get("mission_text")
    if text is None:  # an older fly log: the mission is its attachment
        found = [a for a in attachments if a.name.endswith((".plan", ".waypoints", ".txt"))]
        if not found:
            raise ValueError("fly metadata: no mission (no mission_text, no attachment)")
        text = found[-1].data.decode("utf-8", "replace")
        notes.append("options not recorded by this older log take their defaults")
    source = "<recorded mission>"
    mission = parse_plan(text, source) if text.lstrip().startswith("{") else parse_wpl(
        text.lstrip(), source)
    raw_opts = load("options")
    if not isinstance(raw_opts, dict):
        raise ValueError("fly metadata: options is not an object")
    fault = raw_opts.get("fault")
    mismatch = raw_opts.get("mismatch")
    opts = {k: num(v) for k, v in raw_opts.items() if k in {f.name for f in
                                                            dataclasses.fields(FlightOptions)}}
    if isinstance(mismatch, dict):  # issue 10's parameter mismatch, a dataclass of factors
        opts["mismatch"] = ModelMismatch(**{k: num(v) for k, v in mismatch.items()})
    elif mismatch is not None:
        raise ValueError("fly metadata: mismatch is not an object")
    if isinstance(fault, dict):
        opts["fault"] = FaultSpec(int(fault["prop"]), None if fault.get("angle_rad") is None
                                  else float(fault["angle_rad"]))
    elif fault is not None:
        raise ValueError("fly metadata: fault is not an object")
    for k in ("executor_hz", "seed"):
        if k in opts:
            opts[k] = int(opts[k])
    options = FlightOptions(**opts)
    vehicle = VehicleParams(**{k: num(v) for k, v in load("vehicle").items()})
    noise = obj("noise")
    if noise.get("snr_db") is None:
        noise["snr_db"] = math.inf
    ground = load("ground_enabled", True)
    if not isinstance(ground, bool):
        raise ValueError("fly metadata: ground_enabled is not true or false")
    sim = SimParams(physics_hz=int(meta.get("physics_hz", 1000)),
                    control_hz=int(meta.get("control_hz", 250)), noise=NoiseParams(**noise),
                    wind=WindParams(**obj("wind")), ground_enabled=ground)
    return mission, vehicle, sim, options, notes


def resimulate_fly(path, *, topics=("/plant/state",), out_path=None):
    """Re-fly a ``cvpp-sitl fly`` log from what it recorded and compare ``topics`` with it, byte
    for byte (a :class:`cvpp_sitl.logs.replay.ResimResult`). ``fly`` takes no input while it
    flies, so its options and mission are its whole input. The flight is bounded by the
    original's number of /plant/state messages (a crafted log cannot make it fly for ever).
    Raises :class:`cvpp_sitl.logs.logtools.LogError` for a log that is not one of ``fly``."""
    import tempfile

    from cvpp_sitl import __version__
    from cvpp_sitl.logs import logtools as lt
    from cvpp_sitl.logs import replay as rp
    from cvpp_sitl.logs.recorder import Recorder

    path = Path(path)
    topics = list(topics)
    if out_path is not None and Path(out_path).exists():
        raise lt.LogError(f"{out_path} exists: logs are never overwritten; choose a new --out")
    scan = lt.LogStream(path, [], attachment_data=True).run()
    meta = rp.meta_record(scan, FLY_CONFIG)
    if meta is None:
        base = rp.meta_record(scan, "cvpp_sitl") or {}
        if base.get("command") != "fly":
            raise lt.LogError(f"{path} is not a log of `cvpp-sitl fly` or `cvpp-sitl run`: "
                              "nothing to resimulate")
        meta = base
    try:
        mission, vehicle, sim, options, notes = _fly_inputs(meta, scan.attachments)
    except (ValueError, TypeError, KeyError) as err:
        raise lt.LogError(f"{path}: cannot rebuild the flight: {err}") from None
    end_us = rp.end_of_topic(scan, topics[0], path)
    bound_s = (end_us + 2_000_000) * 1e-6  # the original ended there (+ the last second)
    options = dataclasses.replace(options, max_time_s=min(options.max_time_s, bound_s))
    result = rp.ResimResult(path=path, comparisons=[], original_complete=scan.complete,
                            notes=notes)
    result.log_version = (rp.meta_record(scan, "cvpp_sitl") or {}).get("cvpp_sitl_version", "")
    if result.log_version and result.log_version != __version__:
        result.notes.append(
            f"log written by cvpp-sitl {result.log_version}, resimulated with {__version__}")
    wall0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cvpp-resim-") as tmp:
        out = Path(out_path) if out_path is not None else Path(tmp) / "resim.mcap"
        recorder = Recorder(out, metadata={"command": "replay --resimulate", "source": str(path)})
        try:
            flown = fly(mission, vehicle=vehicle, sim=sim, options=options, recorder=recorder)
        except ValueError as err:
            raise lt.LogError(f"{path}: cannot rebuild the flight: {err}") from None
        finally:
            recorder.close()
        result.sim_time_s = flown.sim_time_s
        result.wall_s = time.perf_counter() - wall0
        if recorder.error:
            raise lt.LogError(f"resimulation log: {recorder.error}")
        result.comparisons = rp.compare_logs(path, out, topics)
        if out_path is not None:
            result.out_path = out
    return result


def square_realtime_factor(recorder: bool = True, path: str | None = None) -> float:
    """Realtime factor of the headless square mission (experiment 1, no hover hold), for bench.

    With ``recorder`` the full MCAP log goes to ``path`` (a temporary file if None).
    """
    import tempfile

    from cvpp_sitl.autopilot.mission import load_mission
    from cvpp_sitl.logs.recorder import Recorder

    mission = load_mission(SQUARE_PLAN)
    opt = FlightOptions(fault=FaultSpec(1, 0.18), hover_s=0.0, fault_knowledge="oracle")
    if not recorder:
        return fly(mission, options=opt).realtime_factor
    with tempfile.TemporaryDirectory() as tmp:
        rec = Recorder(path or Path(tmp) / "bench.mcap", {"bench": "square"})
        try:
            return fly(mission, options=opt, recorder=rec).realtime_factor
        finally:
            rec.close()


def plot_flight(result: FlightResult, path: str) -> None:
    """Fig. 5 (track against the reference square) and Fig. 6 (states over time) in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = result.trace
    t = tr["t_s"]
    fig = plt.figure(figsize=(14, 8))
    grid = fig.add_gridspec(4, 2, width_ratios=(1.0, 1.0), wspace=0.3)
    ax3 = fig.add_subplot(grid[:, 0], projection="3d")
    ax3.plot(*result.path_enu_m.T, "r-", lw=1.5, label="reference path")
    ax3.plot(*tr["pos_enu_m"].T, "b:", lw=1.2, label="flown (true)")
    ax3.set_xlabel("x East [m]")
    ax3.set_ylabel("y North [m]")
    ax3.set_zlabel("z Up [m]")
    o = result.options
    fault = ("healthy" if o["stuck_prop"] is None
             else f"prop {o['stuck_prop']} stuck at {o['stuck_angle_rad']:.3g} rad")
    ax3.set_title(f"Fig. 5: track, {fault}, ω0 {o['omega0_rad_s']:.1f} rad/s\n"
                  f"RMSE {result.tracking_rmse_m:.3f} m, max {result.max_tracking_error_m:.3f} m")
    ax3.legend(loc="upper left")
    rows = [
        ("position [m]", tr["pos_enu_m"], ("x", "y", "z"), tr["ref_enu_m"]),
        ("attitude [rad]", tr["euler_rad"], ("φ", "θ", "ψ"), None),
        ("body rates [rad/s]", tr["rates_rad_s"], ("p", "q", "r"), None),
        ("pitch angles [rad]", tr["pitch_rad"], ("α1", "α2", "α3", "α4"), None),
    ]
    for i, (label, data, names, ref) in enumerate(rows):
        ax = fig.add_subplot(grid[i, 1])
        for j, name in enumerate(names):
            (line,) = ax.plot(t, data[:, j], lw=1, label=name)
            if ref is not None:
                ax.plot(t, ref[:, j], "--", lw=0.8, color=line.get_color())
        if label.startswith("body") and result.r_star_rad_s is not None:
            ax.axhline(result.r_star_rad_s, color="k", ls=":", lw=0.8, label="r* (eq. 14)")
        ax.set_ylabel(label)
        ax.legend(loc="upper right", fontsize=7, ncol=5)
        ax.grid(alpha=0.3)
    ax.set_xlabel("simulated time [s]")
    fig.suptitle("Fig. 6: states over time (dashed: setpoint)")
    fig.subplots_adjust(left=0.02, right=0.97, top=0.92, bottom=0.07, hspace=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)
