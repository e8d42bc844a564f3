"""One simulated CVPP vehicle: plant, sensors and estimator, controller, commander, recorder.

This is the onboard side of the emulator, without any MAVLink or sockets: the real-time runtime
(``cvpp-sitl run``) feeds it decoded link commands and reads :meth:`SimVehicle.snapshot` for
telemetry; the headless tools drive it with the same commands. Per control period
(``SimParams.control_hz``):

1. the sensors sample the plant, the estimator filters their measurements; with
   ``fault_knowledge="detect"`` (the default) the fault detector (control/fdi.py) reads the gyro,
   the estimate and the actuator readings, and its belief (healthy, or propeller i stuck at ĉ)
   is what the controller and the estimator assume; with ``"oracle"`` (the paper's assumption)
   they are told the plant's fault when it is injected;
2. the commander (at ``reference_hz``; its setpoint extrapolated along its velocity between
   updates) gives the reference from the flight mode: mission executor, GUIDED target, hold;
3. the controller computes the pitch and motor commands (plus the detector's probe, or the
   pre-flight servo sweep while it runs on the ground after arming);
4. the plant runs the physics steps of the period, with wind and kicks.

What the onboard side knows never comes from the plant: with ``detect``, injecting a fault
(:meth:`SimVehicle.set_fault`) changes only the plant. ``ctl.fault`` is the onboard belief (the
law in force), and that is what the snapshot (the ground's view) reports.

The recorder gets the plant and actuator state every physics step, every controller output,
estimate and setpoint, the pose, mission events, faults and texts.

Pure in the sense of the design: time advances only by stepping (``now_us``), randomness comes
from the seeded generator given at construction.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numba
import numpy as np

from cvpp_sitl.control.controller import O_LAW, O_PITCH, O_W0, BatchController, ControllerConfig
from cvpp_sitl.control.estimator import (
    E_OMEGA0,
    E_ON_GROUND,
    E_POS,
    E_VEL,
    Estimator,
    EstimatorConfig,
)
from cvpp_sitl.control.fdi import (
    STATUS_HEALTHY,
    STATUS_ISOLATED,
    STATUS_SUSPECTED,
    FaultDetector,
    FdiConfig,
    FdiNoise,
    PreflightSweep,
)
from cvpp_sitl.model import analysis
from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.disturbance import Kick, WindModel, kicks_at
from cvpp_sitl.model.frames import PX4_DEFAULT_HOME, Home, enu_to_geodetic
from cvpp_sitl.model.params import FaultSpec, SimParams, VehicleParams, WindParams
from cvpp_sitl.model.sensors import M_RATES, M_VEL, ActuatorSensors, StateSensors

from . import commands as lc
from .commander import Commander, CommanderConfig, Decision
from .mission import ExecutorConfig, MissionEvent, Phase, Setpoint, VehicleView
from .snapshot import VehicleSnapshot
from .vocabulary import FdiState, LandedState, Severity

FAULT_KNOWLEDGE = ("detect", "oracle")


@dataclass(frozen=True)
class VehicleOptions:
    """Run options of one vehicle beyond the physical parameters."""

    omega0: float | str = 707.7  # fixed central-motor speed [rad/s], or "auto"
    reference_hz: int = 50  # commander / mission executor rate (divides control_hz)
    pose_hz: int = 50  # Foxglove pose topics
    r_star_hz: int = 10  # /analysis/r_star
    seed: int = 0
    # What the onboard side knows of a fault: "detect" finds it (control/fdi.py), "oracle" is
    # told at once (the paper's assumption, for reproducing its experiments).
    fault_knowledge: str = "detect"
    preflight_sweep: bool = True  # with "detect": sweep the servos after arming, on the ground

    def __post_init__(self) -> None:
        for name in ("reference_hz", "pose_hz", "r_star_hz"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v > 0):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.fault_knowledge not in FAULT_KNOWLEDGE:
            raise ValueError(f"fault knowledge must be 'detect' or 'oracle', got "
                             f"{self.fault_knowledge!r}")


def r_star_for(vehicle: VehicleParams, fault: FaultSpec | None, omega0_rad_s: float) -> float:
    """Predicted self-spin rate of eq. (14) [rad/s]; 0 when healthy, nan without equilibrium."""
    if fault is None or fault.angle_rad is None:
        return 0.0
    try:
        return analysis.equilibrium(vehicle, fault.prop, fault.angle_rad,
                                    omega0_rad_s).r_star_rad_s
    except ValueError:
        return math.nan


def _zero_spin(vehicle: VehicleParams, c_rad: float) -> bool:
    try:
        return analysis.zero_spin_achievable(vehicle, c_rad)
    except ValueError:  # c outside [c_min, α_sat]: no equilibrium at all
        return False


class SimVehicle:
    """The vehicle: call :meth:`control_step` repeatedly; commands go through :meth:`handle`."""

    def __init__(
        self,
        vehicle: VehicleParams | None = None,
        sim: SimParams | None = None,
        *,
        home: Home = PX4_DEFAULT_HOME,
        options: VehicleOptions | None = None,
        gains=None,
        controller_config: ControllerConfig | None = None,
        estimator_config: EstimatorConfig | None = None,
        commander_config: CommanderConfig | None = None,
        executor_config: ExecutorConfig | None = None,
        fdi_config: FdiConfig | None = None,
        kicks: tuple[Kick, ...] = (),
        recorder=None,
    ):
        self.vehicle = vehicle or VehicleParams()
        self.sim = sim or SimParams(control_hz=250)
        self.options = options or VehicleOptions()
        self.home = home
        if self.sim.control_hz % self.options.reference_hz:
            raise ValueError(f"reference_hz={self.options.reference_hz} must divide "
                             f"control_hz={self.sim.control_hz}")
        if gains is None:
            from cvpp_sitl.control.synthesis import (
                default_gains,  # offline design, once, before flight
            )

            gains = default_gains(self.vehicle)
        self.gains = gains
        self.rng = np.random.default_rng(self.options.seed)
        self.plant = pl.Plant(self.vehicle, self.sim)
        hz = self.sim.control_hz
        self.ctl = BatchController(self.vehicle, gains, controller_config, n=1,
                                   omega0=self.options.omega0, control_hz=hz)
        self.sensors = StateSensors(self.sim.noise, n=1, rng=self.rng)
        self.est = Estimator(self.vehicle, self.sim.noise, n=1, control_hz=hz,
                             config=estimator_config)
        self.est.reset(self.plant.state[None])
        act = self.sim.actuator_sensors
        # Their own noise stream: the state sensors' draws stay what they were without them.
        self.actuators = ActuatorSensors(self.vehicle, act, self.sim.noise.enabled, n=1,
                                         rng=np.random.default_rng([self.options.seed, 1]))
        self.fdi: FaultDetector | None = None
        self.sweep: PreflightSweep | None = None
        if self.options.fault_knowledge == "detect":
            self.fdi = FaultDetector(self.vehicle, FdiNoise.of(self.sim.noise, act), n=1,
                                     control_hz=hz, config=fdi_config,
                                     servo_feedback=act.servo_feedback)
            self.fdi.seed_servo_model(self.plant.state[None, pl.PITCH])
            if self.options.preflight_sweep:
                self.sweep = PreflightSweep(self.vehicle, hz, servo_feedback=act.servo_feedback)
        #: a failed pre-flight sweep: arming is refused with it until a reboot
        self.preflight_failure: str | None = None
        self._fdi_seen = (STATUS_HEALTHY, 0)
        self._fdi_c_applied = math.nan
        self._fdi_recovered = False
        self._fdi_c_trace: list[tuple[int, float]] = []
        self._oracle_told: FaultSpec | None = None
        self._texts: list[tuple[int, str]] = []
        self._hold = np.zeros(1, dtype=np.bool_)
        self._pitch_cmd = np.zeros((1, 4))
        self.commander = Commander(home, commander_config, executor_config)
        self.wind = WindModel(self.sim.wind, self.sim.dt_s) if self.sim.wind.enabled else None
        self.kicks = tuple(kicks)
        self.recorder = recorder
        self.setpoint: Setpoint | None = None
        self._sp_us = 0
        self._k = 0  # control steps done
        self._ref_div = hz // self.options.reference_hz
        self._pose_div = max(1, hz // self.options.pose_hz)
        self._rstar_div = max(1, hz // self.options.r_star_hz)
        self._pos_ref = np.zeros((1, 3))
        self._vel_ref = np.zeros((1, 3))
        self._yaw_ref = np.full(1, math.nan)
        self._armed = np.zeros(1, dtype=np.bool_)
        self._row = np.zeros(23)
        self._events: list[MissionEvent] = []
        self.last_gcs_heartbeat_us: int | None = None
        self._crash_reported = False
        self._facts_key: tuple | None = None
        self._facts: dict = {}
        if recorder is not None:
            self._t_state = recorder.topic("/plant/state")
            self._t_ctl = recorder.topic("/controller/output")
            self._t_est = recorder.topic("/estimator/state")
            self._t_sp = recorder.topic("/setpoint")
            self._t_rstar = recorder.topic("/analysis/r_star")
            self._t_event = recorder.topic("/mission/event")
            self._t_fault = recorder.topic("/fault")
            if self.fdi is not None:
                self._t_fdi = recorder.topic("/fdi/residual")
                self._t_fdi_event = recorder.topic("/fdi/event")

    # --- time and state ----------------------------------------------------------------------
    @property
    def now_us(self) -> int:
        return self.plant.now_us

    def view(self) -> VehicleView:
        e = self.est.est[0]
        return VehicleView(e[E_POS], e[E_VEL], bool(e[E_ON_GROUND] > 0.5))

    # --- commands ----------------------------------------------------------------------------
    def prearm_failure(self) -> str | None:
        """The first failed pre-arm check, or None."""
        if not np.all(np.isfinite(self.sensors.meas)):  # what the sensors say, not the truth
            return "sensor readings are not finite"
        if not np.all(np.isfinite(self.est.est)):
            return "estimator not healthy"
        if self.preflight_failure is not None:
            return self.preflight_failure
        return self._fault_facts()["prearm"]

    def _fault_facts(self) -> dict:
        """What the closed forms say about the fault the onboard side believes in, at the ω0
        target (r*, c†, zero spin, whether the speed can balance it), cached: it changes only
        with them."""
        f = self.ctl.fault
        w = self.ctl.omega0_target_rad_s
        key = (f, w)
        if self._facts_key == key:
            return self._facts
        prearm = None
        if f is not None:
            try:
                lo, hi = analysis.omega0_interval_rad_s(self.vehicle, f.angle_rad)
                if not lo <= w <= hi:
                    prearm = (f"omega0 {w:.1f} rad/s cannot balance propeller {f.prop} stuck at "
                              f"{f.angle_rad:.3f} rad (needs {lo:.1f}..{hi:.1f} rad/s)")
            except ValueError as err:  # c below c_min (eq. (17)): no speed balances it
                prearm = f"propeller {f.prop} stuck at {f.angle_rad:.3f} rad: {err}"
        self._facts = {
            "prearm": prearm,
            "r_star_rad_s": r_star_for(self.vehicle, f, w),
            "c_dagger_rad": analysis.c_dagger_rad(self.vehicle),
            "zero_spin": f is not None and _zero_spin(self.vehicle, f.angle_rad),
        }
        self._facts_key = key
        return self._facts

    def handle(self, cmd: lc.Command, source: str = "mavlink") -> Decision | None:
        """The commander's decision on a link command (None: not a flight command).

        An accepted mission goes to the recorder's /mission/items, with ``source`` (who sent it:
        "mavlink", "fly", the file a ``--mission`` came from).
        """
        was_armed = self.commander.armed
        decision = self.commander.handle(cmd, self.now_us, self.view(), self.prearm_failure())
        if (isinstance(cmd, lc.Arm) and not was_armed and self.commander.armed
                and self.sweep is not None and not cmd.force
                and not self.commander.flying(self.view())):
            self.sweep.start()
        if (isinstance(cmd, lc.MissionUploaded) and self.recorder is not None
                and decision is not None and decision.result == 0):  # MAV_RESULT_ACCEPTED
            self.recorder.write(self.recorder.topic("/mission/items"), self.now_us, {
                "source": source, "link": cmd.origin.link_id, "items": [
                    {k: (None if isinstance(v, float) and math.isnan(v) else v)
                     for k, v in asdict(item).items()} for item in cmd.items]})
        return decision

    def set_fault(self, fault: FaultSpec | None, source: str = "", *,
                  settle: bool = False) -> FaultSpec | None:
        """Inject ``fault`` in the plant (or clear it with None); returns it as the plant holds
        it (the angle filled in). ``settle``: present from power-up (the servo is there).

        With ``oracle`` the estimator and controller are told at once (the paper's assumption);
        with ``detect`` nothing onboard changes: the detector has to find it. The recorder gets
        a /fault event (the truth, for analysis; the onboard side never reads it).
        """
        self.plant.set_fault(fault, settle=settle)
        resolved = self.plant.fault
        if self.options.fault_knowledge == "oracle":
            self._oracle_sync()
        if self.recorder is not None:
            if resolved is None:
                self.recorder.write(self._t_fault, self.now_us,
                                    {"event": "clear", "source": source})
            else:
                self.recorder.write(self._t_fault, self.now_us, {
                    "event": "inject", "prop": resolved.prop, "kind": resolved.kind,
                    "angle_rad": float(resolved.angle_rad), "source": source})
        return resolved

    def _oracle_sync(self) -> None:
        """``oracle``: the controller and estimator assume what the stuck servo does now (an
        intermittent fault's free spells included)."""
        f = self.plant.fault
        told = FaultSpec(f.prop, f.angle_rad) if f is not None and self.plant.servo_stuck else None
        if told != self._oracle_told:
            self.ctl.set_fault(told)
            self.est.set_fault(told)
            self._oracle_told = told

    @property
    def fdi_state(self) -> FdiState:
        if self.fdi is None:
            return FdiState.OFF
        return FdiState(int(self.fdi.out["status"][0]))

    def set_omega0(self, omega0: float | str) -> None:
        self.ctl.set_omega0(omega0)

    def set_wind(self, wind: WindParams) -> None:
        """Change the wind (mean and gusts) from the next physics step on."""
        self.sim = replace(self.sim, wind=wind)
        self.wind = WindModel(wind, self.sim.dt_s) if wind.enabled else None
        if self.wind is None:
            self.plant.disturb()

    def pop_events(self) -> list[MissionEvent]:
        events, self._events = self._events, []
        return events

    def pop_texts(self) -> list[tuple[int, str]]:
        texts, self._texts = self._texts, []
        return texts + self.commander.pop_texts()

    def _say(self, severity: int, text: str) -> None:
        self._texts.append((severity, text))

    # --- the loop ----------------------------------------------------------------------------
    def control_step(self) -> None:
        """One control period: estimate, detect, reference, control, physics steps."""
        now_us = self.plant.now_us
        rec = self.recorder
        states = self.plant.state.reshape(1, pl.NX)
        meas = self.sensors.sample(states)
        act = self._actuator_readings(states)
        e = self.est.update(now_us, meas)
        if self.fdi is not None:
            self._fdi_step(now_us, meas[:, M_RATES], meas[:, M_VEL.start + 2], e, act)
        elif self.options.fault_knowledge == "oracle":
            self._oracle_sync()
        if self._k % self._ref_div == 0:
            self.commander.yaw_rad = float(self.est.euler[0, 2])
            sp = self.commander.update(now_us, self.view(), self.last_gcs_heartbeat_us)
            self._armed[0] = sp is not None
            self.setpoint = sp
            self._sp_us = now_us
            for ev in self.commander.pop_events():
                self._events.append(ev)
                if rec is not None:
                    rec.write(self._t_event, now_us, {
                        "event": str(ev.kind), **({} if ev.seq is None else {"seq": ev.seq})})
        sp = self.setpoint
        if sp is None:
            self._pos_ref[0] = e[0, E_POS]
            self._vel_ref[0] = 0.0
            self._yaw_ref[0] = math.nan
        else:
            age_s = (now_us - self._sp_us) * 1e-6
            self._pos_ref[0] = sp.pos_enu_m + age_s * sp.vel_enu_m_s
            self._vel_ref[0] = sp.vel_enu_m_s
            self._yaw_ref[0] = math.nan if sp.yaw_rad is None else sp.yaw_rad
        sweep_cmd = self._sweep_step(e, act)
        o = self.ctl.update(now_us, e, self._pos_ref, self._vel_ref, self._yaw_ref, self._armed,
                            self._hold)
        pitch_cmd = self._pitch_cmd
        pitch_cmd[0] = o[0, O_PITCH:O_PITCH + 4]
        if sweep_cmd is not None:
            pitch_cmd[0] = sweep_cmd
        elif self.fdi is not None:
            self.fdi.probe(pitch_cmd)
        self.est.command(pitch_cmd)
        if self.fdi is not None:
            self.fdi.command(pitch_cmd)
        self.plant.command(pitch_cmd[0], o[0, O_W0])
        if rec is not None:
            self._record_control(now_us, o, e)
        self._physics(rec)
        self._k += 1
        if self.plant.crashed and not self._crash_reported:
            self._crash_reported = True
            self.commander.crash(f"Crash: hit the ground at {self.now_us * 1e-6:.2f} s")

    # --- fault detection (fault_knowledge="detect") ------------------------------------------
    def _actuator_readings(self, states: np.ndarray) -> np.ndarray:
        """The actuator sensors, sampled when something onboard reads them (the detector and its
        sweep); their noise has its own generator, so skipping them changes nothing else."""
        if self.fdi is None:
            return self.actuators.meas
        return self.actuators.sample(states)

    def _sweep_step(self, e: np.ndarray, act: np.ndarray) -> np.ndarray | None:
        """The pre-flight sweep's commands while it runs (the controller held in spin-up)."""
        sw = self.sweep
        self._hold[0] = False
        if sw is None or not sw.active:
            return None
        if not self.commander.armed:
            sw.active = False  # disarmed meanwhile
            return None
        self._hold[0] = True
        if e[0, E_OMEGA0] < self.ctl.config.spinup_fraction * self.ctl.omega0_target_rad_s:
            return None  # the rotor is still spinning up
        cmd = sw.update(act[0], float(e[0, E_OMEGA0]))
        if cmd is not None:
            return cmd
        self._hold[0] = False
        fdi_event = {"event": "preflight_pass" if sw.failure is None else "preflight_fail"}
        if sw.failure is None:
            self._say(Severity.INFO, "FDI: pre-flight servo sweep passed")
            if self.fdi.isolated() is not None:  # the servos follow again: forget the fault
                self.fdi.reset()
                self.fdi.seed_servo_model(self._pitch_cmd)
                self._apply_fdi_beliefs()
                self._fdi_seen = (STATUS_HEALTHY, 0)
        else:
            # STATUSTEXT holds 50 characters unsplit: the gist first, the figures after
            prop = sw.failed_prop
            self.preflight_failure = f"propeller {prop} servo failed the sweep; reboot"
            self.commander.abort_arming(f"PreArm: propeller {prop} servo fails the sweep")
            self._say(Severity.CRITICAL, f"FDI: {sw.failure}")
            fdi_event.update(text=sw.failure, prop=prop)
        if self.recorder is not None:
            self.recorder.write(self._t_fdi_event, self.now_us, fdi_event)
        return None

    def _apply_fdi_beliefs(self) -> None:
        out = self.fdi.out
        props = np.where(out["status"] == STATUS_ISOLATED, out["prop"], 0)
        self.ctl.set_beliefs(props, out["c_hat_rad"])
        self.est.set_beliefs(props, out["c_hat_rad"])

    def _fdi_step(self, now_us: int, gyro: np.ndarray, vel_up: np.ndarray, e: np.ndarray,
                  act: np.ndarray) -> None:
        out = self.fdi.update(now_us, gyro, vel_up, e, act)
        o = out[0]
        status, prop = int(o["status"]), int(o["prop"])
        if status == STATUS_ISOLATED or self._fdi_seen[0] == STATUS_ISOLATED:
            c = float(o["c_hat_rad"])
            # a refined angle reaches the law once it moved 0.1 mrad (the law does not notice less)
            if (status, prop) != self._fdi_seen or abs(c - self._fdi_c_applied) > 1e-4:
                self._apply_fdi_beliefs()
                self._fdi_c_applied = c
        if (status, prop) != self._fdi_seen:
            self._announce_fdi(now_us, o, self._fdi_seen[0])
            self._fdi_seen = (status, prop)
        if status == STATUS_ISOLATED and not self._fdi_recovered:
            self._check_recovered(now_us, o)
        if self.recorder is not None:
            self.recorder.write(self._t_fdi, now_us, (
                status, prop, float(o["c_hat_rad"]), *o["residual_rad_s2"].tolist(),
                self.fdi.residual_sigma_rad_s2, *o["llr"].tolist(), *o["onset_llr"].tolist(),
                *o["onset_llr_torque"].tolist(), float(o["load_residual_n_m"]),
                *o["c_est_rad"].tolist(), *o["servo_residual"].tolist(),
                float(o["probe_rad"])))

    def _announce_fdi(self, now_us: int, o, was: int) -> None:
        """STATUSTEXT and /fdi/event at each change of the detector's belief."""
        t_first = int(o["t_first_us"])
        since = (now_us - t_first) * 1e-6 if t_first >= 0 else 0.0
        status = int(o["status"])
        events = []
        # Each text fits one STATUSTEXT (50 characters): ground stations show it whole.
        if was == STATUS_HEALTHY and status in (STATUS_SUSPECTED, STATUS_ISOLATED):
            res = float(np.max(np.abs(o["residual_rad_s2"][:2])))
            self._say(Severity.WARNING, f"FDI: fault detected {since:.3f} s after 1st residual")
            events.append({"event": "detected", "t_first_us": t_first, "since_first_s": since,
                           "residual_rad_s2": res})
        if status == STATUS_ISOLATED:
            prop, c = int(o["prop"]), float(o["c_hat_rad"])
            self._say(Severity.CRITICAL, f"FDI: propeller {prop} pitch stuck at {c:.3f} rad")
            self._say(Severity.CRITICAL, f"FDI: stuck law on, {since:.3f} s after 1st residual")
            events.append({"event": "isolated", "prop": prop, "angle_rad": c,
                           "t_first_us": t_first, "since_first_s": since})
            self._fdi_recovered = False
            self._fdi_c_trace = [(now_us, c)]
        elif status == STATUS_HEALTHY and was == STATUS_SUSPECTED:
            self._say(Severity.INFO, "FDI: suspicion cleared, no propeller explains it")
            events.append({"event": "cleared"})
        if self.recorder is not None:
            for ev in events:
                self.recorder.write(self._t_fdi_event, now_us, ev)

    def _check_recovered(self, now_us: int, o) -> None:
        """Announce the recovery once ĉ has settled (moved < 2 mrad over 0.5 s) and the vehicle
        is level again (estimated tilt < 0.1 rad)."""
        c = float(o["c_hat_rad"])
        trace = self._fdi_c_trace
        if now_us - trace[-1][0] >= 100_000:
            trace.append((now_us, c))
            del trace[:-6]
        if len(trace) < 6 or max(v for _, v in trace) - min(v for _, v in trace) > 0.002:
            return
        q = self.est.est[0, 6:10]
        if 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2) < math.cos(0.1):
            return
        self._fdi_recovered = True
        self._say(Severity.INFO, f"FDI: recovered, propeller {int(o['prop'])} at {c:.3f} rad")
        if self.recorder is not None:
            self.recorder.write(self._t_fdi_event, now_us, {
                "event": "recovered", "prop": int(o["prop"]), "angle_rad": c})

    def _physics(self, rec) -> None:
        plant = self.plant
        f = plant.fault if plant.servo_stuck else None
        stuck_prop = 0 if f is None else f.prop
        stuck_angle = math.nan if f is None else float(f.angle_rad)
        for _ in range(self.sim.control_divider):
            if self.wind is not None or self.kicks:
                wind = self.wind.step(self.rng) if self.wind is not None else (0.0, 0.0, 0.0)
                force, torque = kicks_at(self.kicks, plant.now_us)
                plant.disturb(wind, force, torque)
            s = plant.step()
            if rec is not None:
                state_row(s, stuck_angle, self._row)
                vals = self._row.tolist()
                vals.append(stuck_prop)
                rec.write(self._t_state, plant.now_us, vals)

    def _record_control(self, now_us: int, o: np.ndarray, e: np.ndarray) -> None:
        rec = self.recorder
        vals = o[0, 0:12].tolist()
        vals.append(int(o[0, O_LAW]))
        rec.write(self._t_ctl, now_us, vals)
        rec.write(self._t_est, now_us, (*e[0, 0:6].tolist(), *self.est.euler[0].tolist(),
                                        *e[0, 10:13].tolist()))
        yaw = self._yaw_ref[0]
        rec.write(self._t_sp, now_us, (*self._pos_ref[0].tolist(), *self._vel_ref[0].tolist(),
                                       float(yaw)))
        s = self.plant.state
        if self._k % self._rstar_div == 0:
            f = self.ctl.fault
            w0 = self.ctl.omega0_target_rad_s
            rec.write(self._t_rstar, now_us, (r_star_for(self.vehicle, f, w0), float(s[12]),
                                              math.nan if f is None else float(f.angle_rad), w0))
        if self._k % self._pose_div == 0:
            geo = (enu_to_geodetic(self.home, s[0:3]) if self._k % (10 * self._pose_div) == 0
                   else (None, None, None))
            rec.write_pose(now_us, s[0:3], s[6:10], *geo)

    # --- telemetry ---------------------------------------------------------------------------
    def landed_state(self) -> LandedState:
        if self.plant.on_ground:
            return LandedState.ON_GROUND
        phase = None if self.setpoint is None else self.setpoint.phase
        if phase == Phase.TAKEOFF:
            return LandedState.TAKEOFF
        if phase == Phase.LAND:
            return LandedState.LANDING
        return LandedState.IN_AIR

    def _fdi_snapshot(self) -> dict:
        if self.fdi is None:
            return {}
        o = self.fdi.out[0]
        return {"fdi_state": FdiState(int(o["status"])), "fdi_prop": int(o["prop"]),
                "fdi_angle_rad": float(o["c_hat_rad"]), "fdi_detect_us": int(o["t_detect_us"])}

    def snapshot(self, **extra) -> VehicleSnapshot:
        """The vehicle now, for the MAVLink endpoint (paper frame, SI units)."""
        s = self.plant.state
        f = self.ctl.fault
        w0_target = self.ctl.omega0_target_rad_s
        cmd = self.plant.inputs[pl.U_PITCH_CMD]
        facts = self._fault_facts()
        return VehicleSnapshot(
            now_us=self.now_us,
            home=self.home,
            armed=self.commander.armed,
            custom_mode=self.commander.mode,
            failsafe=self.commander.failsafe,
            landed_state=self.landed_state(),
            pos_enu_m=tuple(s[0:3]),
            vel_enu_m_s=tuple(s[3:6]),
            euler_rad=tuple(pl.euler_from_quat(s[pl.QUAT])),
            quat_wxyz=tuple(s[pl.QUAT]),
            body_rates_flu_rad_s=tuple(s[pl.RATES]),
            pitch_rad=tuple(s[pl.PITCH]),
            pitch_cmd_rad=tuple(cmd),
            pitch_limit_rad=self.vehicle.pitch_limit_rad,
            omega0_rad_s=float(s[pl.OMEGA0]),
            omega0_target_rad_s=w0_target,
            stuck_prop=0 if f is None else f.prop,
            stuck_angle_rad=0.0 if f is None else float(f.angle_rad),
            r_star_rad_s=facts["r_star_rad_s"],
            c_dagger_rad=facts["c_dagger_rad"],
            fault_law_active=f is not None,
            zero_spin_achievable=facts["zero_spin"],
            omega0_auto=self.ctl.omega0_mode == "auto",
            **self._fdi_snapshot(),
            mission_seq=self.commander.mission_seq,
            mission_total=len(self.commander.mission),
            mission_active=self.commander.mission_active,
            mission_finished=self.commander.mission_finished,
            prearm_ok=self.prearm_failure() is None,
            throttle_pct=float(np.clip(100.0 * np.mean(np.abs(cmd))
                                       / self.vehicle.pitch_limit_rad, 0.0, 100.0)),
            **extra,
        )


@numba.njit(cache=True)
def state_row(s, stuck_angle, row):
    """/plant/state values (all but the trailing stuck_prop) of one plant state into ``row``."""
    for j in range(10):
        row[j] = s[j]
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    row[10] = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    v = 2.0 * (qw * qy - qz * qx)
    row[11] = math.asin(-1.0 if v < -1.0 else (1.0 if v > 1.0 else v))
    row[12] = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    for j in range(3):
        row[13 + j] = s[10 + j]
    for j in range(4):
        row[16 + j] = s[13 + j]
    row[20] = s[pl.OMEGA0]
    row[21] = stuck_angle
    row[22] = s[pl.ON_GROUND]
