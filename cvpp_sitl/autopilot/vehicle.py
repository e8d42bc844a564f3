"""One simulated CVPP vehicle: plant, sensors and estimator, controller, commander, recorder.

This is the onboard side of the emulator, without any MAVLink or sockets: the real-time runtime
(``cvpp-sitl run``) feeds it decoded link commands and reads :meth:`SimVehicle.snapshot` for
telemetry; the headless tools drive it with the same commands. Per control period
(``SimParams.control_hz``):

1. the sensors sample the plant, the estimator filters their measurements; with
   ``fault_knowledge="detect"`` (the default) the fault detector (control/fdi.py) reads the gyro,
   the vertical velocity (state sensors), the estimate and the actuator readings, and its belief
   (healthy, or propeller i stuck at ĉ) is what the controller and the estimator assume; with
   ``"oracle"`` (the paper's assumption) they are told the plant's fault when it is injected;
2. the commander (at ``reference_hz``; its setpoint extrapolated along its velocity between
   updates) gives the reference from the flight mode: mission executor, GUIDED target, the
   pilot's sticks, hold; it learns the fault from the controller's law in force (onboard
   knowledge, never the plant's);
3. the controller computes the pitch and motor commands (plus the detector's probe, or the
   pre-flight servo sweep while it runs on the ground after arming);
4. the plant runs the physics steps of the period, with wind and kicks.

What the onboard side knows never comes from the plant: with ``detect``, injecting a fault
(:meth:`SimVehicle.set_fault`) changes only the plant. ``ctl.fault`` is the onboard belief (the
law in force), and that is what the snapshot (the ground's view) reports.

The recorder gets the plant and actuator state every physics step, every controller output,
estimate and setpoint, the pose, the flight mode with the pilot's sticks and the stick modes'
lean and collective references (/pilot, every reference step), mission events, faults and texts.

The battery (issue 13): after the physics steps the pack (world side, ``model/battery.py``)
supplies the motor's shaft power, the servos and the avionics, and the onboard monitor
(``autopilot/battery.py``, inside the commander's safety state) reads the power module's pins.
A depleted pack stops the central motor. :meth:`SimVehicle.sensor_report` is the one place the
raw-sensor telemetry (IMU, barometer, compass, vibration, EKF status, wind) is computed.

Pure in the sense of the design: time advances only by stepping (``now_us``), randomness comes
from the seeded generator given at construction.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import NamedTuple

import numpy as np

from cvpp_sitl._kernels import njit
from cvpp_sitl.control.controller import (
    O_LAW,
    O_PITCH,
    O_W0,
    REF_LEAN,
    REF_THRUST,
    BatchController,
    ControllerConfig,
)
from cvpp_sitl.control.ekf import D_P, D_V, Ekf, EkfConfig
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
    probe_kernel,
)
from cvpp_sitl.model import analysis
from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.avionics import A_BARO_ALT, A_MAG, Avionics, AvionicsParams, imu_kernel
from cvpp_sitl.model.battery import (
    BatteryPack,
    BatteryParams,
    PowerParams,
    electrical_power_w,
    power_module_pins,
    shaft_power_w,
)
from cvpp_sitl.model.disturbance import Kick, WindModel, kicks_at
from cvpp_sitl.model.frames import PX4_DEFAULT_HOME, Home, enu_to_geodetic
from cvpp_sitl.model.params import (
    FaultSpec,
    ModelMismatch,
    SimParams,
    VehicleParams,
    WindParams,
)
from cvpp_sitl.model.sensors import M_RATES, M_VEL, ActuatorSensors, StateSensors

from . import commands as lc
from .battery import BatteryConfig
from .circle import CircleConfig
from .commander import Commander, CommanderConfig, Decision
from .mission import (
    ExecutorConfig,
    MissionEvent,
    Phase,
    Setpoint,
    VehicleView,
    planned_path_enu_m,
)
from .pilot import PilotConfig
from .rc import RcConfig
from .smart_rtl import SmartRtlConfig
from .snapshot import EKF_GOOD_FLAGS, SensorReport, VehicleSnapshot
from .throw import ThrowConfig
from .tracking import phase_code
from .vocabulary import CopterMode, FdiState, LandedState, Severity

FAULT_KNOWLEDGE = ("detect", "oracle")

SENSOR_MODELS = ("avionics", "state")


@dataclass(frozen=True)
class VehicleOptions:
    """Run options of one vehicle beyond the physical parameters."""

    omega0: float | str = 707.7  # fixed central-motor speed [rad/s], or "auto"
    reference_hz: int = 50  # commander / mission executor rate (divides control_hz)
    pose_hz: int = 50  # Foxglove pose topics
    r_star_hz: int = 10  # /analysis/r_star
    seed: int = 0
    # What the flight controller measures (docs/sensors.md): "avionics" (default) the IMU, GPS,
    # barometer and magnetometer of model/avionics.py with the navigation filter control/ekf.py;
    # "state" the paper's full-state measurement (SimParams.noise: 20 dB with --noise, the truth
    # without noise) with control/estimator.py, for reproducing the paper.
    sensors: str = "avionics"
    # What the onboard side knows of a fault: "detect" finds it (control/fdi.py), "oracle" is
    # told at once (the paper's assumption, for reproducing its experiments).
    fault_knowledge: str = "detect"
    preflight_sweep: bool = True  # with "detect": sweep the servos after arming, on the ground

    def __post_init__(self) -> None:
        if self.sensors not in SENSOR_MODELS:
            raise ValueError(f"sensors must be one of {', '.join(SENSOR_MODELS)}, got "
                             f"{self.sensors!r}")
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


@dataclass(frozen=True)
class Impact:
    """How the vehicle hit the ground when it crashed (the state just before the crash step)."""

    down_speed_m_s: float
    horizontal_speed_m_s: float
    tilt_rad: float

    @classmethod
    def of(cls, s: np.ndarray) -> Impact:
        cos_tilt = 1.0 - 2.0 * (s[7] ** 2 + s[8] ** 2)
        return cls(float(-s[5]), float(math.hypot(s[3], s[4])),
                   float(math.acos(min(1.0, max(-1.0, cos_tilt)))))

    def text(self) -> str:
        return (f"{self.down_speed_m_s:.1f} m/s down, {self.horizontal_speed_m_s:.1f} m/s "
                f"sideways, tilted {math.degrees(self.tilt_rad):.0f} deg")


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
        avionics: AvionicsParams | None = None,
        ekf_config: EkfConfig | None = None,
        commander_config: CommanderConfig | None = None,
        executor_config: ExecutorConfig | None = None,
        fdi_config: FdiConfig | None = None,
        pilot_config: PilotConfig | None = None,
        rc_config: RcConfig | None = None,
        circle_config: CircleConfig | None = None,
        smart_rtl_config: SmartRtlConfig | None = None,
        throw_config: ThrowConfig | None = None,
        kicks: tuple[Kick, ...] = (),
        recorder=None,
        mismatch: ModelMismatch | None = None,
        battery: BatteryParams | None = None,
        power: PowerParams | None = None,
        battery_config: BatteryConfig | None = None,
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
        # The simulated vehicle may differ from the model the onboard side knows (mismatch):
        # the plant gets the perturbed parameters, everything onboard keeps ``self.vehicle``.
        self.mismatch = mismatch or ModelMismatch()
        self.plant_vehicle = self.mismatch.apply(self.vehicle)
        self.plant = pl.Plant(self.plant_vehicle, self.sim)
        hz = self.sim.control_hz
        self.ctl = BatchController(self.vehicle, gains, controller_config, n=1,
                                   omega0=self.options.omega0, control_hz=hz)
        self.sensor_model = self.options.sensors
        if self.sensor_model == "state":
            self.sensors = StateSensors(self.sim.noise, n=1, rng=self.rng)
            self.est = Estimator(self.vehicle, self.sim.noise, n=1, control_hz=hz,
                                 config=estimator_config)
        else:
            if self.sim.noise.enabled:
                raise ValueError("measurement noise as SNR (NoiseParams, --noise) is the paper's "
                                 "full-state sensor model: use sensors='state' (--sensors state)")
            self.avionics_params = avionics or AvionicsParams()
            self.sensors = Avionics(self.avionics_params, n=1, physics_hz=self.sim.physics_hz,
                                    control_hz=hz, gravity_m_s2=self.vehicle.gravity_m_s2,
                                    rng=self.rng)
            self.est = Ekf(self.vehicle, self.avionics_params, n=1,
                           physics_hz=self.sim.physics_hz, control_hz=hz, config=ekf_config)
        self._init_fdi(fdi_config)
        # Boot: the flight controller samples its sensors once and starts its estimate there.
        self._estimate(self.plant.now_us)
        self.commander = Commander(
            home, commander_config, executor_config,
            pilot_config=self._pilot_limits(pilot_config or PilotConfig()), rc_config=rc_config,
            circle_config=circle_config, smart_rtl_config=smart_rtl_config,
            throw_config=throw_config)
        # the battery: the pack and its loads (world), the monitor (onboard, in the commander)
        self.battery = BatteryPack(battery)
        self.power = power or PowerParams()
        self.commander.safety.battery.config = battery_config or BatteryConfig()
        self.commander.safety.battery.measure(0, *power_module_pins(self.battery.voltage_v, 0.0))
        self._pitch_prev = self.plant.state[pl.PITCH].tolist()
        self._shaft_power_w = 0.0
        self._electrical_power_w = 0.0
        self._battery_steps = hz // self.options.reference_hz  # the pack at the reference rate
        self._battery_record_div = self._battery_steps * max(1, self.options.reference_hz // 10)
        self._sensor_filters = _SensorFilters(self.vehicle.gravity_m_s2)
        self._wind_enu_m_s = np.zeros(3)
        self.wind = WindModel(self.sim.wind, self.sim.dt_s) if self.sim.wind.enabled else None
        self.kicks = tuple(kicks)
        self.recorder = recorder
        self.setpoint: Setpoint | None = None
        #: the planned path of the last accepted mission (M, 3) ENU [m] (tracking figures)
        self.planned_path_enu_m: np.ndarray | None = None
        self._sp_us = 0
        self._k = 0  # control steps done
        self._ref_div = hz // self.options.reference_hz
        self._pose_div = max(1, hz // self.options.pose_hz)
        self._pose_rec_div = self._pose_div
        self._state_rec_div = 1  # /plant/state every this many physics steps (set_log_rate)
        self._ctl_rec_div = 1  # control topics every this many control periods
        self._rstar_div = max(1, hz // self.options.r_star_hz)
        self._pos_ref = np.zeros((1, 3))
        self._vel_ref = np.zeros((1, 3))
        self._pos_ref0, self._vel_ref0 = self._pos_ref[0], self._vel_ref[0]  # (row views)
        self._yaw_ref = np.full(1, math.nan)
        self._ref_mode = np.zeros(1, dtype=np.int64)
        self._lean_ref = np.zeros((1, 2))
        self._thrust_ref = np.ones(1)
        self._armed = np.zeros(1, dtype=np.bool_)
        self._row = np.zeros(23)
        self._rows = np.zeros((self.sim.control_divider, 23))  # /plant/state of a period
        self._before = np.zeros(pl.NX)
        self._no_imu = (np.zeros((1, 1, 12)), 0, np.zeros((1, 6)), np.zeros(2), np.zeros(6),
                        np.zeros((1, 1, 6)), 0)  # (period_kernel's IMU arguments, unused)
        self._events: list[MissionEvent] = []
        self.last_gcs_heartbeat_us: int | None = None
        self._crash_reported = False
        self.impact: Impact | None = None  # how the plant hit the ground, once it crashed
        self._facts_key: tuple | None = None
        self._facts: dict = {}
        #: pre-arm checks of the system around the vehicle (the runtime's "Logging failed"):
        #: each returns the failure's text or None; they run after the vehicle's own
        self.extra_prearm_checks: list[Callable[[], str | None]] = []
        # /plant/state message records packed by period_kernel (issue 14), when the recorder's
        # layout of the topic is the one the kernel writes
        # (without a recorder, or another layout: a zero template, never packed)
        self._state_template = np.zeros(STATE_RECORD_SIZE, np.uint8)
        self._state_pack = False
        self._state_records = np.zeros(self.sim.control_divider * STATE_RECORD_SIZE, np.uint8)
        self._state_records_view = memoryview(self._state_records)
        # the control-rate records packed by control_records (issue 14), likewise
        self._ctl_templates: np.ndarray | None = None
        self._ctl_records = np.zeros(sum(CONTROL_RECORD_SIZES), np.uint8)
        self._ctl_records_view = memoryview(self._ctl_records)
        if recorder is not None:
            self._t_state = recorder.topic("/plant/state")
            template = state_record_template(self._t_state)
            if template is not None:
                self._state_template, self._state_pack = template, True
            self._t_ctl = recorder.topic("/controller/output")
            self._t_est = recorder.topic("/estimator/state")
            self._t_sp = recorder.topic("/setpoint")
            self._ctl_topics = (self._t_ctl, self._t_est, self._t_sp)
            self._ctl_templates = control_record_templates(self._ctl_topics)
            self._t_rstar = recorder.topic("/analysis/r_star")
            self._t_event = recorder.topic("/mission/event")
            self._t_fault = recorder.topic("/fault")
            self._t_pilot = recorder.topic("/pilot")
            self._t_battery = recorder.topic("/battery")
            if self.fdi is not None:
                self._t_fdi = recorder.topic("/fdi/residual")
                self._t_fdi_event = recorder.topic("/fdi/event")

    def _pilot_limits(self, pilot: PilotConfig) -> PilotConfig:
        """The stick modes' settings with the controller's own limits filled in."""
        c = self.ctl.config
        w0 = self.ctl.config.healthy_omega0_rad_s
        ttw = 4.0 * self.vehicle.b1(w0) * self.vehicle.pitch_limit_rad / self.vehicle.weight_n
        return replace(pilot, max_speed_xy_m_s=c.max_speed_xy_m_s,
                       max_speed_z_m_s=c.max_speed_z_m_s, max_accel_xy_m_s2=c.max_accel_xy_m_s2,
                       max_accel_z_m_s2=c.max_accel_z_m_s2,
                       yaw_rate_limit_rad_s=c.yaw_rate_limit_rad_s,
                       lean_limit_rad=c.lean_limit_rad, max_thrust_to_weight=max(ttw, 1.01))

    def set_pilot_config(self, pilot: PilotConfig) -> None:
        """New stick-mode settings (parameters changed), with the controller's limits."""
        self.commander.pilot_config = self._pilot_limits(pilot)

    def shove(self, accel_enu_m_s2, duration_us: int) -> None:
        """Push the vehicle with ``accel_enu_m_s2`` [m/s², world] from now for ``duration_us``
        (ArduPilot SITL's SIM_SHOVE: how a simulated vehicle is thrown)."""
        force = tuple(float(a) * self.vehicle.mass_kg for a in accel_enu_m_s2)
        self.kicks = (*self.kicks, Kick(self.now_us, int(duration_us), force))

    # --- time and state ----------------------------------------------------------------------
    @property
    def now_us(self) -> int:
        return self.plant.now_us

    def view(self) -> VehicleView:
        e = self.est.est[0]
        if not all(map(math.isfinite, e[0:6].tolist())):  # VehicleView says what is wrong
            return VehicleView(e[E_POS], e[E_VEL], bool(e[E_ON_GROUND] > 0.5))
        view = object.__new__(VehicleView)  # checked above: skip its validation (issue 14)
        object.__setattr__(view, "pos_enu_m", e[E_POS].copy())
        object.__setattr__(view, "vel_enu_m_s", e[E_VEL].copy())
        object.__setattr__(view, "on_ground", bool(e[E_ON_GROUND] > 0.5))
        return view

    # --- commands ----------------------------------------------------------------------------
    def prearm_failure(self) -> str | None:
        """The first failed pre-arm check, or None."""
        # what the estimate says, not the truth
        if not all(map(math.isfinite, self.est.est.ravel().tolist())):
            return "estimator not healthy"
        if self.preflight_failure is not None:
            return self.preflight_failure
        if not self.est.aligned:
            why = (self.est.alignment_failure() if self.sensor_model == "avionics"
                   else "converging from its first measurements")
            return f"estimator still aligning ({why})"
        failure = (self._fault_facts()["prearm"]
                   or self.commander.safety.prearm_failure(self.view()))
        if failure is None:
            for check in self.extra_prearm_checks:
                failure = check()
                if failure is not None:
                    break
        return failure

    def fault_facts(self) -> dict:
        """r*, c†, zero spin and the pre-arm verdict for the fault the controller knows."""
        return self._fault_facts()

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
        # The pre-flight servo sweep runs once armed on the ground with the rotor spinning; THROW
        # arms with the motor stopped (no rotor, no load to read): no sweep there.
        if (isinstance(cmd, lc.Arm) and not was_armed and self.commander.armed
                and self.sweep is not None and not cmd.force
                and self.commander.mode != CopterMode.THROW
                and not self.commander.flying(self.view())):
            self.sweep.start()
        if (isinstance(cmd, lc.MissionUploaded) and decision is not None
                and decision.result == 0):  # MAV_RESULT_ACCEPTED
            # The path the mission plans from where the vehicle thinks it is (tracking figures).
            start = self.est.est[0, E_POS].copy()
            start[2] = max(0.0, start[2])
            self.planned_path_enu_m = planned_path_enu_m(
                cmd.items, self.home, start, self.commander.executor_config.rtl_altitude_m)
            if self.recorder is not None:
                self.recorder.write(self.recorder.topic("/mission/items"), self.now_us, {
                    "source": source, "link": cmd.origin.link_id, "items": [
                        {k: (None if isinstance(v, float) and math.isnan(v) else v)
                         for k, v in asdict(item).items()} for item in cmd.items],
                    "path_enu_m": self.planned_path_enu_m.tolist()})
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

    def set_log_rate(self, max_hz: float) -> None:
        """Cap the recorded state topics at ``max_hz`` (0 = full rate: /plant/state every
        physics step, the control topics every period): the decimated log of long runs
        (LOG_FILE_RATEMAX; rates below 1 Hz are 1 Hz). The vehicle's computation does not
        change."""
        if not (math.isfinite(max_hz) and max_hz >= 0.0):
            raise ValueError(f"log rate must be a finite number >= 0, got {max_hz!r}")
        max_hz = max_hz if max_hz == 0.0 else max(1.0, max_hz)
        if max_hz == 0.0:
            self._state_rec_div = self._ctl_rec_div = 1
        else:
            self._state_rec_div = max(1, math.ceil(self.sim.physics_hz / max_hz))
            self._ctl_rec_div = max(1, math.ceil(self.sim.control_hz / max_hz))
        self._pose_rec_div = max(self._pose_div, self._ctl_rec_div)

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
        """One control period: estimate, reference, control, physics steps."""
        now_us = self.plant.now_us
        rec = self.recorder
        e = self._estimate(now_us)
        if self.fdi is not None:
            self._fdi_step(now_us, e)
        elif self.options.fault_knowledge == "oracle":
            self._oracle_sync()
        if self._k % self._ref_div == 0:
            euler = self.est.euler[0]
            self.commander.yaw_rad = float(euler[2])
            self.commander.tilt_rad = math.acos(max(-1.0, min(1.0, math.cos(euler[0])
                                                              * math.cos(euler[1]))))
            # Onboard knowledge of the fault: the law the controller has in force.
            self.commander.stuck_prop = 0 if self.ctl.fault is None else self.ctl.fault.prop
            sp = self.commander.update(now_us, self.view(), self.last_gcs_heartbeat_us)
            self._armed[0] = sp is not None and not sp.motors_stopped
            self.setpoint = sp
            self._sp_us = now_us
            if rec is not None:
                self._record_pilot(now_us, sp)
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
            # in plain floats, the same sums as numpy's (issue 14: 4 array operations a period)
            age_s = (now_us - self._sp_us) * 1e-6
            (px, py, pz), (vx, vy, vz) = _floats(sp.pos_enu_m), _floats(sp.vel_enu_m_s)
            pos, vel = self._pos_ref0, self._vel_ref0
            pos[0] = px + age_s * vx
            pos[1] = py + age_s * vy
            pos[2] = pz + age_s * vz
            vel[0] = vx
            vel[1] = vy
            vel[2] = vz
            self._yaw_ref[0] = math.nan if sp.yaw_rad is None else sp.yaw_rad
        mode = 0
        if sp is not None and sp.lean_enu_rad is not None:
            mode |= REF_LEAN
            self._lean_ref[0] = sp.lean_enu_rad
        if sp is not None and sp.thrust_to_weight is not None:
            mode |= REF_THRUST
            self._thrust_ref[0] = sp.thrust_to_weight
        self._ref_mode[0] = mode
        sweep_cmd = self._sweep_step(e)
        o = self.ctl.update(now_us, e, self._pos_ref, self._vel_ref, self._yaw_ref, self._armed,
                            self._hold, ref_mode=self._ref_mode, lean_ref=self._lean_ref,
                            thrust_ref=self._thrust_ref)
        pitch_cmd = self._pitch_cmd
        fdi = self.fdi
        # A depleted pack cannot turn the central motor (world physics, model/battery.py).
        depleted = self.battery.depleted
        if sweep_cmd is None:  # issue 14: the commands to the probe, estimator, detector, plant
            command_kernel(o, pitch_cmd, fdi is not None, self._probe_amp, self._pitch_limit,
                           self.est._cmd, self._fdi_cmd, self.plant.inputs, depleted)
        else:  # the pre-flight sweep moves the servos itself
            pitch_cmd[0] = o[0, O_PITCH:O_PITCH + 4]
            pitch_cmd[0] = sweep_cmd
            self.est.command(pitch_cmd)
            if fdi is not None:
                fdi.command(pitch_cmd)
            self.plant.command(pitch_cmd[0], 0.0 if depleted else o[0, O_W0])
        if rec is not None:
            self._record_control(now_us, o, e)
        self._physics(rec)
        if self._k % self._battery_steps == self._battery_steps - 1:  # the reference rate
            self._battery_step(rec)
            self._sensor_filters.update(self.plant.state, self._battery_steps / self.sim.control_hz)
        self._k += 1
        if self.plant.crashed and not self._crash_reported:
            self._crash_reported = True
            self.commander.crash(f"Crash: hit the ground at {self.now_us * 1e-6:.2f} s"
                                 + ("" if self.impact is None else f" ({self.impact.text()})"))

    def _estimate(self, now_us: int) -> np.ndarray:
        """The sensors sample the plant, the estimator filters their measurements only. The
        fault detector's rate and vertical-velocity readings are kept aside (``_fdi_in``): the
        state sensors' rates and vertical velocity, or the mean of the IMU's gyro samples over
        the period (no vertical velocity reading at the control rate then: nan)."""
        states = self.plant.state.reshape(1, pl.NX)
        if self.sensor_model == "state":
            meas = self.sensors.sample(states)
            self._fdi_gyro[:] = meas[:, M_RATES]
            self._fdi_vz[:] = meas[:, M_VEL.start + 2]
            return self.est.update(now_us, meas)
        imu, frame = self.sensors.frame(now_us, states)
        if len(imu):
            self._fdi_gyro[0] = mean_gyro(imu)
        return self.est.update(now_us, imu, frame)

    # --- fault detection (fault_knowledge="detect") ------------------------------------------
    def _init_fdi(self, fdi_config: FdiConfig | None) -> None:
        """The fault detector, the pre-flight sweep and the actuator sensors they read."""
        hz = self.sim.control_hz
        act = self.sim.actuator_sensors
        # Their own noise stream: the other sensors' draws stay what they were without them.
        # Real: noisy with the flight controller's sensors, as the paper's switch says else.
        noisy = self.sim.noise.enabled or self.sensor_model == "avionics"
        self.actuators = ActuatorSensors(self.vehicle, act, noisy, n=1,
                                         rng=np.random.default_rng([self.options.seed, 1]))
        self._act = self.actuators.meas
        self._fdi_gyro = np.zeros((1, 3))
        self._fdi_vz = np.full(1, math.nan)
        self.fdi: FaultDetector | None = None
        self.sweep: PreflightSweep | None = None
        if self.options.fault_knowledge == "detect":
            if self.sensor_model == "state":
                noise = FdiNoise.of(self.sim.noise, act)
            else:  # the IMU's gyro, averaged over a control period
                imu = self.avionics_params.imu
                div = self.sim.physics_hz // hz
                noise = FdiNoise(imu.gyro_noise_density_rad_s_rt_hz
                                 * math.sqrt(self.sim.physics_hz / 2.0) / math.sqrt(div),
                                 0.0, act.motor_load_std_n_m, act.servo_feedback_std_rad,
                                 gyro_window_s=1.0 / hz)
            self.fdi = FaultDetector(self.vehicle, noise, n=1, control_hz=hz, config=fdi_config,
                                     servo_feedback=act.servo_feedback)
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
        # command_kernel's arguments: the detector's probe amplitude and command record (the
        # probe's amplitudes and a scratch record without a detector)
        self._probe_amp = np.zeros(1) if self.fdi is None else self.fdi._probe
        self._fdi_cmd = np.zeros((1, 4)) if self.fdi is None else self.fdi._cmd
        self._pitch_limit = float(self.vehicle.pitch_limit_rad)

    def _actuator_readings(self, states: np.ndarray) -> np.ndarray:
        """The actuator sensors, sampled when something onboard reads them (the detector and its
        sweep); their noise has its own generator, so skipping them changes nothing else."""
        if self.fdi is None:
            return self.actuators.meas
        return self.actuators.sample(states)

    def _sweep_step(self, e: np.ndarray) -> np.ndarray | None:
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
        cmd = sw.update(self._act[0], float(e[0, E_OMEGA0]))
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

    def _fdi_step(self, now_us: int, e: np.ndarray) -> None:
        self._act = self._actuator_readings(self.plant.state.reshape(1, pl.NX))
        out = self.fdi.update(now_us, self._fdi_gyro, self._fdi_vz, e, self._act)
        o = out[0]
        ints, floats, at = self._fdi_views()
        status, prop = int(ints[at.status]), int(ints[at.prop])
        if status == STATUS_ISOLATED or self._fdi_seen[0] == STATUS_ISOLATED:
            c = float(floats[at.c_hat])
            # a refined angle reaches the law once it moved 0.1 mrad (the law does not notice less)
            if (status, prop) != self._fdi_seen or abs(c - self._fdi_c_applied) > 1e-4:
                self._apply_fdi_beliefs()
                self._fdi_c_applied = c
        if (status, prop) != self._fdi_seen:
            self._announce_fdi(now_us, o, self._fdi_seen[0])
            self._fdi_seen = (status, prop)
        if status == STATUS_ISOLATED and not self._fdi_recovered:
            self._check_recovered(now_us, o)
        if self.recorder is not None and (self._ctl_rec_div == 1
                                          or self._k % self._ctl_rec_div == 0):  # issue 14
            self.recorder.write(self._t_fdi, now_us, self._fdi_record(status, prop))

    def _fdi_record(self, status: int, prop: int) -> list:
        """The /fdi/residual row of the detector's output now: its float fields read with one
        ``tolist`` of a float64 view (issue 14: 8 µs a period by field, 2 µs so); the same
        Python floats as ``float(out[0][name])``."""
        _, floats, at = self._fdi_views()
        f = floats.tolist()
        llr = at.llr
        return [status, prop, f[at.c_hat], *f[at.residual:at.residual + 3],
                *f[at.sigma:at.sigma + 2], *f[llr:llr + 10], f[at.load],
                *f[at.c_est:at.c_est + 4], *f[at.servo:at.servo + 4], f[at.probe]]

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

    def _battery_step(self, rec) -> None:
        """The pack supplies the load of the last ``_battery_steps`` control periods (at the
        reference rate); the onboard monitor reads the power module."""
        s = self.plant.state
        dt_s = self._battery_steps / self.sim.control_hz
        pitch = s[pl.PITCH].tolist()
        rate = [(a - b) / dt_s for a, b in zip(pitch, self._pitch_prev, strict=True)]
        self._pitch_prev = pitch
        omega0 = float(s[pl.OMEGA0])
        self._shaft_power_w = shaft_power_w(self.vehicle, pitch, omega0)
        self._electrical_power_w = electrical_power_w(self.vehicle, self.power, pitch, rate,
                                                      omega0, self._shaft_power_w)
        was_depleted = self.battery.depleted
        volts, amps = self.battery.step(self._electrical_power_w, dt_s)
        self.commander.safety.battery.measure(self.now_us, *power_module_pins(volts, amps))
        if rec is not None and (self._k % self._battery_record_div == 0
                                or self.battery.depleted != was_depleted):
            rec.write(self._t_battery, self.now_us, (
                volts, amps, self.battery.soc_pct, self._shaft_power_w,
                self._electrical_power_w, self.battery.depleted))

    def _physics(self, rec) -> None:
        plant = self.plant
        f = plant.fault if plant.servo_stuck else None
        stuck_prop = 0 if f is None else f.prop
        stuck_angle = math.nan if f is None else float(f.angle_rad)
        if (self.wind is None and not self.kicks
                and getattr(plant, "_intermittent", None) is None  # (its schedule per step)
                and self._physics_period(rec, stuck_prop, stuck_angle)):
            return
        for _ in range(self.sim.control_divider):
            if self.wind is not None or self.kicks:
                wind = ((0.0, 0.0, 0.0) if self.wind is None else self.wind.step(
                    self.rng, plant.state[pl.POS], plant.state[pl.VEL], plant.now_us))
                self._wind_enu_m_s = np.asarray(wind, dtype=float)
                force, torque = kicks_at(self.kicks, plant.now_us)
                plant.disturb(wind, force, torque)
            before = plant.state.copy() if plant.state[2] < 1.0 and not plant.crashed else None
            s = plant.step()
            if self.sensor_model == "avionics":  # the IMU samples every physics step
                self.sensors.imu_step(plant._next.reshape(1, pl.NX), s.reshape(1, pl.NX))
            if before is not None and plant.crashed:
                self.impact = Impact.of(before)
            if rec is not None and (plant.now_us // plant.dt_us) % self._state_rec_div == 0:
                state_row(s, stuck_angle, self._row)
                vals = self._row.tolist()
                vals.append(stuck_prop)
                rec.write(self._t_state, plant.now_us, vals)

    def _physics_period(self, rec, stuck_prop: int, stuck_angle: float) -> bool:
        """The physics steps of one control period in one compiled call (issue 14): plant
        steps, the IMU sample of each and the /plant/state rows, the same arithmetic and the
        same random draws as the step-by-step loop of :meth:`_physics` (which runs with wind or
        kicks, whose models step in Python between physics steps). False: not possible here
        (the IMU's noise block would run out inside the period), take the loop."""
        plant = self.plant
        n = self.sim.control_divider
        imu = self.sensor_model == "avionics"
        sen = self.sensors
        if imu:
            if sen._k_noise >= sen._block:  # what imu_step does before a sample
                sen.rng.standard_normal(out=sen._imu_noise)
                sen._k_noise = 0
            if sen._k_noise + n > sen._block or sen._k_imu + n > sen.div:
                return False
            noise, k_noise, bias, sigma, walk, out, k_imu = (
                sen._imu_noise, sen._k_noise, sen.imu_bias, sen._imu_sigma, sen._bias_walk,
                sen.imu, sen._k_imu)
        else:
            noise, k_noise, bias, sigma, walk, out, k_imu = self._no_imu
        t0_us = plant.now_us
        pack = rec is not None and self._state_rec_div == 1 and self._state_pack
        crash_k = period_kernel(plant.state, plant._next, plant.inputs, plant.params,
                                plant.dt_s, plant._work, n, imu, sen.dt_s if imu else 0.0,
                                sen.g if imu else 0.0, bias, noise, k_noise, sigma, walk, out,
                                k_imu, stuck_angle, self._rows, self._before, pack,
                                self._state_template, t0_us * 1000, plant.dt_us * 1000,
                                stuck_prop, self._state_records)
        if n % 2:  # the steps alternate between the two buffers (see period_kernel)
            plant.state, plant._next = plant._next, plant.state
        plant.now_us += n * plant.dt_us
        if imu:
            sen._k_noise += n
            sen._k_imu += n
        if crash_k >= 0:
            self.impact = Impact.of(self._before.copy())
        if pack:  # full rate: the period's records packed by the kernel (issue 14)
            rec.write_records(self._t_state, t0_us, plant.dt_us,
                              self._state_records_view[:n * STATE_RECORD_SIZE],
                              STATE_RECORD_SIZE)
            return True
        if rec is not None:
            t_state, dt_us, div = self._t_state, plant.dt_us, self._state_rec_div
            rows = self._rows[:n].tolist()
            if div == 1:  # full rate: the period's rows in one write (issue 14)
                for vals in rows:
                    vals.append(stuck_prop)
                rec.write_rows(t_state, [t0_us + k * dt_us for k in range(1, n + 1)], rows)
                return True
            k0 = t0_us // dt_us
            for k, vals in enumerate(rows, 1):
                if (k0 + k) % div == 0:
                    vals.append(stuck_prop)
                    rec.write(t_state, t0_us + k * dt_us, vals)
        return True

    def _record_pilot(self, now_us: int, sp: Setpoint | None) -> None:
        c = self.commander
        sticks = c.rc.sticks(now_us)
        lean = (math.nan, math.nan) if sp is None or sp.lean_enu_rad is None else tuple(
            float(v) for v in sp.lean_enu_rad)
        thrust = math.nan if sp is None or sp.thrust_to_weight is None else sp.thrust_to_weight
        flags = 0 if sp is None else ((REF_LEAN if sp.lean_enu_rad is not None else 0)
                                      | (REF_THRUST if sp.thrust_to_weight is not None else 0))
        stick_values = ((math.nan,) * 4 if sticks is None else
                        (sticks.right, sticks.forward, sticks.yaw_right, sticks.throttle))
        self.recorder.write(self._t_pilot, now_us, (int(c.mode), flags, *lean, float(thrust),
                                                    *stick_values, sticks is not None,
                                                    c.radio_failsafe))

    def _record_control(self, now_us: int, o: np.ndarray, e: np.ndarray) -> None:
        rec = self.recorder
        if self._ctl_rec_div > 1 and self._k % self._ctl_rec_div:
            self._record_slow(now_us, rec, self.plant.state)
            return
        sp = self.setpoint
        if self._ctl_templates is not None:  # the three records packed at once (issue 14)
            control_records(o, e, self.est.euler, self._pos_ref0, self._vel_ref0,
                            self._yaw_ref, phase_code(None if sp is None else sp.phase),
                            -1 if sp is None or sp.seq is None else int(sp.seq),
                            now_us * 1000, self._ctl_templates, self._ctl_records)
            rec.write_packed(self._ctl_topics, now_us, self._ctl_records_view,
                             CONTROL_RECORD_SIZES)
            self._record_slow(now_us, rec, self.plant.state)
            return
        # each row from one tolist and list slices (issue 14: numpy slices cost more)
        out = o[0].tolist()
        vals = out[0:12]
        vals.append(int(out[O_LAW]))
        rec.write(self._t_ctl, now_us, vals)
        est = e[0].tolist()
        rec.write(self._t_est, now_us, (*est[0:6], *self.est.euler[0].tolist(), *est[10:13]))
        sp = self.setpoint
        rec.write(self._t_sp, now_us, (*self._pos_ref0.tolist(), *self._vel_ref0.tolist(),
                                       self._yaw_ref.item(0),
                                       phase_code(None if sp is None else sp.phase),
                                       -1 if sp is None or sp.seq is None else int(sp.seq)))
        self._record_slow(now_us, rec, self.plant.state)

    def _record_slow(self, now_us: int, rec, s: np.ndarray) -> None:
        """/analysis/r_star (10 Hz) and the pose topics (50 Hz, /gps 5 Hz; at most the log
        rate of :meth:`set_log_rate`)."""
        if self._k % self._rstar_div == 0:
            f = self.ctl.fault
            w0 = self.ctl.omega0_target_rad_s
            rec.write(self._t_rstar, now_us, (r_star_for(self.vehicle, f, w0), float(s[12]),
                                              math.nan if f is None else float(f.angle_rad), w0))
        div = self._pose_rec_div
        if self._k % div == 0:
            geo = (enu_to_geodetic(self.home, s[0:3]) if self._k % (10 * div) == 0
                   else (None, None, None))
            rec.write_pose(now_us, s[0:3], s[6:10], *geo)

    # --- telemetry ---------------------------------------------------------------------------
    def landed_state(self) -> LandedState:
        """EXTENDED_SYS_STATE's landed state from the onboard side's knowledge, as
        ArduCopter's: on the ground when disarmed or landed (land_complete), landing during a
        landing's descent (is_landing), taking off on a takeoff's climb. (It read the plant's
        ground contact, and said "landing" on the leg to a NAV_LAND's point.)"""
        c = self.commander
        if c.land_complete(self.view()):
            return LandedState.ON_GROUND
        if c.landing:
            return LandedState.LANDING
        if self.setpoint is not None and self.setpoint.phase == Phase.TAKEOFF:
            return LandedState.TAKEOFF
        return LandedState.IN_AIR

    def _fdi_snapshot(self) -> dict:
        if self.fdi is None:
            return {}
        ints, floats, at = self._fdi_views()
        return {"fdi_state": FdiState(int(ints[at.status])), "fdi_prop": int(ints[at.prop]),
                "fdi_angle_rad": float(floats[at.c_hat]),
                "fdi_detect_us": int(ints[at.t_detect])}

    def _fdi_views(self) -> tuple[np.ndarray, np.ndarray, FdiOffsets]:
        """int64 and float64 views of the detector's output record (vehicle 0) and where its
        fields sit in them (issue 14: a structured field read costs ~1 µs, a view's ~0.1)."""
        out = self.fdi.out
        if getattr(self, "_fdi_views_of", None) is not out:
            flat = out.reshape(1)
            self._fdi_views_of = out
            self._fdi_view_cache = (flat.view(np.int64), flat.view(np.float64),
                                    fdi_offsets(out.dtype))
        return self._fdi_view_cache

    def snapshot(self, **extra) -> VehicleSnapshot:
        """The vehicle now, for the MAVLink endpoint (paper frame, SI units).

        Built from plain floats (``tolist``) without re-validation (issue 14: one per
        telemetry poll, 50 a second of simulated time)."""
        s = self.plant.state.tolist()
        f = self.ctl.fault
        w0_target = self.ctl.omega0_target_rad_s
        cmd = self.plant.inputs[pl.U_PITCH_CMD].tolist()
        facts = self._fault_facts()
        c = self.commander
        now = self.now_us
        e = self.est.est[0].tolist()
        limit = self.vehicle.pitch_limit_rad
        throttle = 100.0 * (sum(abs(v) for v in cmd) / 4.0) / limit
        return VehicleSnapshot.trusted(
            now_us=now,
            home=c.home,
            origin=self.home,
            home_enu_m=tuple(c.home_enu_m.tolist()),
            rc_channels_pwm=c.rc.channels_pwm(now),
            rc_present=c.rc.present(now),
            pilot_frame_yaw_rad=c.simple_frame_yaw_rad,
            armed=self.commander.armed,
            custom_mode=CopterMode(self.commander.mode),
            failsafe=self.commander.failsafe,
            landed_state=self.landed_state(),
            # the onboard estimate, as a flight controller reports it (truth: sensor_fields)
            pos_enu_m=(e[0], e[1], e[2]),
            vel_enu_m_s=(e[3], e[4], e[5]),
            euler_rad=tuple(self.est.euler[0].tolist()),
            quat_wxyz=(e[6], e[7], e[8], e[9]),
            body_rates_flu_rad_s=(e[10], e[11], e[12]),
            pitch_rad=(s[13], s[14], s[15], s[16]),
            pitch_cmd_rad=tuple(cmd),
            pitch_limit_rad=limit,
            omega0_rad_s=s[pl.OMEGA0],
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
            throttle_pct=min(100.0, max(0.0, throttle)),
            **self.sensor_fields(s),
            **self._battery_and_fence(),
            sensors=self.sensor_report(),
            **extra,
        )

    def sensor_fields(self, s: list | None = None) -> dict:
        """Truth (for SIMSTATE), the latest sensor samples and the filter's health.

        ``s``: the plant state as a list (``plant.state.tolist()``), if the caller has it."""
        s = self.plant.state.tolist() if s is None else s
        prev = self.plant._next  # the state before the last physics step
        vx0, vy0, vz0 = prev[3:6].tolist()
        qw, qx, qy, qz = s[6:10]
        dt, g = self.sim.dt_s, self.vehicle.gravity_m_s2
        fx, fy, fz = (s[3] - vx0) / dt, (s[4] - vy0) / dt, (s[5] - vz0) / dt + g
        # specific force in the body: Rᵀ f_world, R of the unit quaternion (body -> world)
        bx = ((1 - 2 * (qy * qy + qz * qz)) * fx + 2 * (qx * qy + qw * qz) * fy
              + 2 * (qx * qz - qw * qy) * fz)
        by = (2 * (qx * qy - qw * qz) * fx + (1 - 2 * (qx * qx + qz * qz)) * fy
              + 2 * (qy * qz + qw * qx) * fz)
        bz = (2 * (qx * qz + qw * qy) * fx + 2 * (qy * qz - qw * qx) * fy
              + (1 - 2 * (qx * qx + qy * qy)) * fz)
        sin_pitch = 2.0 * (qw * qy - qz * qx)
        out = {
            "true_pos_enu_m": (s[0], s[1], s[2]),
            "true_euler_rad": (
                math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy)),
                math.asin(min(1.0, max(-1.0, sin_pitch))) if sin_pitch == sin_pitch
                else math.nan,
                math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))),
            "true_body_rates_flu_rad_s": (s[10], s[11], s[12]),
            "true_accel_flu_m_s2": (bx, by, bz),
            "true_wind_enu_m_s": tuple(self.plant.inputs[pl.U_WIND].tolist()),
        }
        if self.sensor_model == "avionics":
            sen, est = self.sensors, self.est
            last = (sen.imu[max(0, sen._k_imu - 1)] if sen._k_imu else sen.imu[-1])[0].tolist()
            frame = sen.frame_out[0].tolist()
            P = est.P[0]
            out.update(
                gps_ok=bool(sen.gps_fix),
                imu_gyro_flu_rad_s=(last[0], last[1], last[2]),
                imu_accel_flu_m_s2=(last[3], last[4], last[5]),
                mag_flu_gauss=tuple(frame[A_MAG]),
                baro_alt_m=frame[A_BARO_ALT],
                ekf_aligned=est.aligned,
                ekf_test_ratios=tuple(est.ratios[0].tolist()),
                ekf_position_std_m=tuple(math.sqrt(max(v, 0.0)) for v in
                                         (P[D_P, D_P], P[D_P + 1, D_P + 1], P[D_P + 2, D_P + 2])),
                ekf_velocity_std_m_s=tuple(math.sqrt(max(v, 0.0)) for v in
                                           (P[D_V, D_V], P[D_V + 1, D_V + 1],
                                            P[D_V + 2, D_V + 2])),
                wind_estimate_enu_m_s=(tuple(est.wind_enu_m_s[0].tolist())
                                       if est._wind_valid[0] else None),
            )
        else:
            out["ekf_aligned"] = bool(self.est.aligned)
        return out

    # --- battery, fence and sensor telemetry (issue 13) ---------------------------------------
    def _battery_and_fence(self) -> dict:
        """Snapshot fields of the onboard battery monitor and the geofence."""
        mon = self.commander.safety.battery
        fence = self.commander.safety.fence
        return dict(
            battery_present=mon.enabled,
            battery_voltage_v=mon.voltage_v if mon.enabled else 0.0,
            battery_current_a=mon.current_a if mon.enabled else None,
            battery_remaining_pct=mon.remaining_pct if mon.enabled else None,
            battery_consumed_mah=mon.consumed_mah if mon.config.has_current else None,
            battery_energy_wh=mon.consumed_wh if mon.config.has_current else None,
            battery_time_remaining_s=mon.time_remaining_s,
            battery_level=int(mon.level),
            fence_enabled=bool(fence.active_types),
            fence_breached=bool(fence.breaches),
            fence_breach_count=fence.breach_count,
            fence_breach_types=int(fence.last_breach),
            fence_breach_time_us=fence.breach_time_us,
        )

    def sensor_report(self) -> SensorReport:
        """The raw-sensor telemetry now: the one place it is computed. With the flight
        controller's sensors (the default) it is their latest samples (IMU, magnetometer, the
        barometer's pressure), the EKF's innovation test ratios and health, and its wind
        estimate; with the paper's state model the specific force and rates come from the
        plant's motion, the field and pressure from models of them, the EKF status from the
        estimator against its latest measurements, the wind from the wind model."""
        if self.sensor_model == "avionics":
            return self._avionics_report()
        s = self.plant.state
        f = self._sensor_filters
        alt_amsl_m = self.home.alt_amsl_m + float(s[2])
        pressure_pa, temperature_c = isa_static(alt_amsl_m)
        rot = pl.rotation_from_quat(s[pl.QUAT])
        mag = rot.T @ EARTH_FIELD_ENU_GAUSS
        sigma = self.sim.noise.sigma()
        meas, est = self.sensors.meas[0], self.est.est[0]

        def ratio(i0, i1, sig):
            if not sig > 0.0:
                return 0.0
            return float(np.linalg.norm(meas[i0:i1] - est[i0:i1]) / (5.0 * sig))

        finite = bool(np.all(np.isfinite(est)))
        return SensorReport(
            accel_flu_m_s2=tuple(f.accel_flu_m_s2),
            gyro_flu_rad_s=tuple(s[pl.RATES]),
            mag_flu_gauss=tuple(mag),
            pressure_pa=pressure_pa,
            temperature_c=temperature_c,
            vibration_m_s2=tuple(math.sqrt(v) for v in f.vibration_var),
            clipping=tuple(f.clipping),
            ekf_flags=EKF_GOOD_FLAGS if finite else 1024,  # EKF_UNINITIALIZED
            ekf_velocity_ratio=ratio(3, 6, sigma["vel_m_s"]),
            ekf_pos_horiz_ratio=ratio(0, 2, sigma["pos_m"]),
            ekf_pos_vert_ratio=ratio(2, 3, sigma["pos_m"]),
            ekf_compass_ratio=0.0,
            wind_enu_m_s=tuple(float(w) for w in self._wind_enu_m_s),
        )


    def _avionics_report(self) -> SensorReport:
        """SensorReport from model/avionics.py's samples and control/ekf.py's state."""
        sen, est = self.sensors, self.est
        f = self._sensor_filters
        last = (sen.imu[sen._k_imu - 1] if sen._k_imu else sen.imu[-1])[0].tolist()
        frame = sen.frame_out[0].tolist()
        baro_alt_m = frame[A_BARO_ALT]
        pressure_pa, temperature_c = isa_static(self.home.alt_amsl_m + baro_alt_m)
        ratios = est.ratios[0].tolist()
        ok = est.aligned and all(map(math.isfinite, est.est.ravel().tolist()))
        flags = EKF_GOOD_FLAGS if ok else (1024 if est.status[0, 0] < 1.0 else 0)
        if ok and not sen.gps_fix:
            flags &= ~(8 | 16)  # no absolute horizontal position (EKF_POS_HORIZ_ABS, _REL)
        wind = est.wind_enu_m_s[0].tolist() if est._wind_valid[0] else [0.0, 0.0, 0.0]
        return SensorReport(
            accel_flu_m_s2=(last[3], last[4], last[5]),
            gyro_flu_rad_s=(last[0], last[1], last[2]),
            mag_flu_gauss=tuple(frame[A_MAG]),
            pressure_pa=pressure_pa,
            temperature_c=temperature_c,
            vibration_m_s2=tuple(math.sqrt(v) for v in f.vibration_var),
            clipping=tuple(f.clipping),
            ekf_flags=flags,
            ekf_velocity_ratio=ratios[0],
            ekf_pos_horiz_ratio=ratios[1],
            ekf_pos_vert_ratio=ratios[2],
            ekf_compass_ratio=ratios[3],
            wind_enu_m_s=tuple(wind),
        )



def _floats(v) -> list[float]:
    """A vector's values as Python floats (what numpy computes with)."""
    return v.tolist() if isinstance(v, np.ndarray) else [float(x) for x in v]


def mean_gyro(imu: np.ndarray) -> tuple[float, float, float]:
    """The mean gyro reading (rad/s) of vehicle 0 over the IMU samples (k ≥ 1, N, 6) of a
    period: ``imu[:, 0, 0:3].mean(axis=0)`` to the last bit (the same sums in the same order,
    one division), in plain floats (issue 14: 1.5 µs against numpy's 8 µs)."""
    rows = imu[:, 0, 0:3].tolist()
    x = y = z = 0.0  # numpy's reduction starts from its identity (0.0 + -0.0 is 0.0)
    for r in rows:
        x += r[0]
        y += r[1]
        z += r[2]
    k = len(rows)
    return x / k, y / k, z / k


class FdiOffsets(NamedTuple):
    """Where the detector's output fields sit in an int64 / float64 view of one record, in
    8-byte words (llr: llr[4], onset_llr[4], onset_llr_torque[2] back to back)."""

    status: int
    prop: int
    c_hat: int
    t_detect: int
    residual: int
    sigma: int  # the residual's σ on p, q (2 words)
    llr: int
    load: int
    c_est: int
    servo: int
    probe: int


def fdi_offsets(dtype: np.dtype) -> FdiOffsets:
    """:class:`FdiOffsets` of the detector's output dtype, checked against what it assumes."""
    if dtype.itemsize % 8 or any(dtype.fields[n][0].base.itemsize != 8 for n in dtype.names):
        raise ValueError("the detector's output is not all 8-byte fields")
    at = {name: dtype.fields[name][1] // 8 for name in dtype.names}
    if not (at["onset_llr"] == at["llr"] + 4 and at["onset_llr_torque"] == at["llr"] + 8):
        raise ValueError("the detector's llr, onset_llr, onset_llr_torque are not contiguous")
    return FdiOffsets(at["status"], at["prop"], at["c_hat_rad"], at["t_detect_us"],
                      at["residual_rad_s2"], at["residual_sigma_rad_s2"], at["llr"],
                      at["load_residual_n_m"],
                      at["c_est_rad"], at["servo_residual"], at["probe_rad"])


@njit(cache=True)
def period_kernel(state, nxt, inputs, params, dt, work, n, imu, imu_dt, g, bias, noise, k_noise,
                  sigma, walk, imu_out, k_imu, stuck_angle, rows, before, pack, template, t0_ns,
                  dt_ns, stuck_prop, records):
    """``n`` physics steps of one vehicle (the plant's RK4 step), alternating between the
    buffers ``state`` and ``nxt`` (after an odd ``n`` the latest state is in ``nxt``), with the
    IMU sample of each step (``imu``: model/avionics.py's imu_kernel on the noise block from row
    ``k_noise``, into ``imu_out`` from row ``k_imu``) and each new state's /plant/state row into
    ``rows`` (and, with ``pack``, its MCAP message record into ``records``: see
    :func:`state_records`). Returns the step at which the vehicle crashed (its state before
    that step in ``before``), or -1."""
    a, b = state, nxt
    nx = state.shape[0]
    crash_k = -1
    for k in range(n):
        watch = a[2] < 1.0 and not a[pl.CRASHED] > 0.5
        pl._step_one(a, inputs, params, dt, b, work)
        if imu:
            imu_kernel(a.reshape((1, nx)), b.reshape((1, nx)), imu_dt, g, bias,
                       noise[k_noise + k], sigma, walk, imu_out[k_imu + k])
        if watch and b[pl.CRASHED] > 0.5:
            before[:] = a
            crash_k = k
        state_row(b, stuck_angle, rows[k])
        a, b = b, a
    if pack:
        state_records(rows, n, template, t0_ns, dt_ns, stuck_prop, records)
    return crash_k


#: The byte layout of one /plant/state message record that :func:`state_records` writes
#: (logs/recorder.py's, which SimVehicle checks before it uses the kernel): the MCAP message
#: header (opcode, record length, channel, sequence, log and publish time: "<BQHIQQ"), the CDR
#: encapsulation header, 22 float64 fields, on_ground (bool) and stuck_prop (uint8).
STATE_RECORD_FORMAT = "<BQHIQQI3d3d4d3d3d4d1d1d1?1B"
STATE_RECORD_SIZE = 213


@njit(cache=True)
def state_records(rows, n, template, t0_ns, dt_ns, stuck_prop, records):
    """The MCAP message records of the /plant/state rows ``rows[:n]`` (23 values each, as
    :func:`state_row` writes them) into ``records[: n * 213]``, record k at log time
    ``t0_ns + (k + 1) * dt_ns``: the bytes ``struct.pack`` gives for them with
    :data:`STATE_RECORD_FORMAT` (``template``: a record with zero times, for the header)."""
    size = template.shape[0]
    word = np.zeros(1)
    wbytes = word.view(np.uint8)
    for k in range(n):
        at = k * size
        for j in range(35):  # opcode, length, channel, sequence, (times), CDR header
            records[at + j] = template[j]
        t = t0_ns + (k + 1) * dt_ns
        for j in range(8):
            byte = (t >> (8 * j)) & 0xFF
            records[at + 15 + j] = byte  # log time
            records[at + 23 + j] = byte  # publish time
        for i in range(22):
            word[0] = rows[k, i]
            for j in range(8):
                records[at + 35 + 8 * i + j] = wbytes[j]
        records[at + 211] = 1 if rows[k, 22] != 0.0 else 0  # struct's "?": the value's truth
        records[at + 212] = stuck_prop


_U_PITCH0 = pl.U_PITCH_CMD.start  # the plant inputs' first pitch command


#: The byte layouts of the /controller/output, /estimator/state and /setpoint message records
#: that :func:`control_records` writes (logs/recorder.py's, checked before use): the MCAP
#: message header and the CDR header as in :data:`STATE_RECORD_FORMAT`, then the topics' fields.
CONTROL_RECORD_FORMATS = ("<BQHIQQI4d1d4d3d1B", "<BQHIQQI3d3d3d3d", "<BQHIQQI3d3d1d1B3x1i")
CONTROL_RECORD_SIZES = (132, 131, 99)


@njit(cache=True)
def _put_f64(out, at, v, word, wbytes):
    word[0] = v
    for j in range(8):
        out[at + j] = wbytes[j]


@njit(cache=True)
def control_records(o, e, euler, pos_ref, vel_ref, yaw_ref, phase, seq, t_ns, templates, out):
    """The /controller/output, /estimator/state and /setpoint message records of one control
    period at log time ``t_ns`` into ``out[:362]``, back to back (issue 14): the bytes
    ``struct.pack`` gives with :data:`CONTROL_RECORD_FORMATS` for the values the vehicle logs
    (``templates``: the three records with zero times and values, for their headers)."""
    word = np.zeros(1)
    wbytes = word.view(np.uint8)
    for j in range(362):
        out[j] = templates[j]
    for base in (0, 132, 263):
        for j in range(8):
            byte = (t_ns >> (8 * j)) & 0xFF
            out[base + 15 + j] = byte
            out[base + 23 + j] = byte
    for i in range(12):  # /controller/output: pitch commands, ω0, u, tracking error, law
        _put_f64(out, 35 + 8 * i, o[0, i], word, wbytes)
    out[131] = np.uint8(int(o[0, 12]))
    for i in range(6):  # /estimator/state: position, velocity, Euler angles, rates
        _put_f64(out, 132 + 35 + 8 * i, e[0, i], word, wbytes)
    for i in range(3):
        _put_f64(out, 132 + 35 + 48 + 8 * i, euler[0, i], word, wbytes)
        _put_f64(out, 132 + 35 + 72 + 8 * i, e[0, 10 + i], word, wbytes)
    at = 263 + 35  # /setpoint: position, velocity, yaw, phase, (3 pad bytes), seq
    for i in range(3):
        _put_f64(out, at + 8 * i, pos_ref[i], word, wbytes)
        _put_f64(out, at + 24 + 8 * i, vel_ref[i], word, wbytes)
    _put_f64(out, at + 48, yaw_ref[0], word, wbytes)
    out[at + 56] = phase
    for j in range(4):
        out[at + 60 + j] = (seq >> (8 * j)) & 0xFF


def control_record_templates(topics) -> np.ndarray | None:
    """The three control-rate records with zero times and values, back to back (the headers
    :func:`control_records` copies), or None when the topics do not pack
    :data:`CONTROL_RECORD_FORMATS` (another recorder: the rows then go through ``write``)."""
    zeros = ([0.0] * 12 + [0], [0.0] * 12, [0.0] * 7 + [0, 0])
    parts = []
    for topic, fmt, size, vals in zip(topics, CONTROL_RECORD_FORMATS, CONTROL_RECORD_SIZES,
                                      zeros, strict=True):
        pack = getattr(topic, "_pack", None)
        if pack is None or getattr(topic, "channel_id", 0) <= 0:
            return None
        try:
            record = pack(0, 0, 0x00000100, *vals)
        except Exception:  # noqa: BLE001 - not the recorder's CDR topic: no template
            return None
        if len(record) != size or record != struct.pack(
                fmt, record[0], struct.unpack_from("<Q", record, 1)[0], topic.channel_id, 0,
                0, 0, 0x00000100, *vals):
            return None
        parts.append(record)
    return np.frombuffer(b"".join(parts), dtype=np.uint8).copy()


def state_record_template(topic) -> np.ndarray | None:
    """A /plant/state message record with zero times and values (the header the kernel
    copies), or None when ``topic`` does not pack :data:`STATE_RECORD_FORMAT` (another
    recorder: the rows then go through its ``write_rows``)."""
    pack = getattr(topic, "_pack", None)
    if pack is None or getattr(topic, "channel_id", 0) <= 0:
        return None
    zeros = [0.0] * 22 + [False, 0]
    try:
        record = pack(0, 0, 0x00000100, *zeros)
    except Exception:  # noqa: BLE001 - not the recorder's CDR topic: no template
        return None
    if len(record) != STATE_RECORD_SIZE or record != struct.pack(
            STATE_RECORD_FORMAT, record[0], struct.unpack_from("<Q", record, 1)[0],
            topic.channel_id, 0, 0, 0, 0x00000100, *zeros):
        return None
    return np.frombuffer(record, dtype=np.uint8).copy()


@njit(cache=True)
def command_kernel(o, pitch_cmd, probe, probe_amp, limit, est_cmd, fdi_cmd, inputs, depleted):
    """The controller's output ``o`` (1, NO) to the servos and the motor (issue 14: one call
    for what took seven numpy assignments and calls): its pitch commands into ``pitch_cmd``
    (1, 4), with the detector's probe (``probe``: control/fdi.py's probe_kernel), then into the
    estimator's and the detector's command records (1, 4) and the plant's inputs (its pitch
    commands and the ω0 command, 0 when the pack is ``depleted``)."""
    for i in range(4):
        pitch_cmd[0, i] = o[0, O_PITCH + i]
    if probe:
        probe_kernel(pitch_cmd, probe_amp, limit)
    for i in range(4):
        v = pitch_cmd[0, i]
        est_cmd[0, i] = v
        fdi_cmd[0, i] = v
        inputs[_U_PITCH0 + i] = v
    inputs[pl.U_OMEGA0_CMD] = 0.0 if depleted else o[0, O_W0]


@njit(cache=True)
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


#: The Earth's field at the default home (WMM-like figures for Zurich: 0.48 gauss, 63 degrees
#: inclination, 2.5 degrees declination), world ENU [gauss].
EARTH_FIELD_ENU_GAUSS = np.array([0.0094, 0.2158, -0.4240])
_ACCEL_RANGE_M_S2 = 16.0 * 9.80665  # a +-16 g accelerometer clips beyond this


def isa_static(alt_amsl_m: float) -> tuple[float, float]:
    """(pressure [Pa], temperature [degC]) of the ICAO standard atmosphere at an altitude."""
    t_k = 288.15 - 0.0065 * alt_amsl_m
    return 101325.0 * (t_k / 288.15) ** 5.25588, t_k - 273.15


class _SensorFilters:
    """Specific force from the change of velocity each reference period, its vibration (RMS of
    what a 0.1 s low-pass leaves, averaged over 1 s) and clipping counts, body FLU. Plain
    floats: it runs in the loop."""

    def __init__(self, gravity_m_s2: float) -> None:
        self.g = gravity_m_s2
        self.vel_prev: list[float] | None = None
        self.accel_flu_m_s2 = [0.0, 0.0, gravity_m_s2]
        self.lowpass = list(self.accel_flu_m_s2)
        self.vibration_var = [0.0, 0.0, 0.0]
        self.clipping = [0, 0, 0]

    def update(self, state, dt_s: float) -> None:
        vx, vy, vz, qw, qx, qy, qz = state[3:10].tolist()
        prev = self.vel_prev
        self.vel_prev = [vx, vy, vz]
        if prev is None:
            return
        fx, fy, fz = (vx - prev[0]) / dt_s, (vy - prev[1]) / dt_s, (vz - prev[2]) / dt_s + self.g
        if not math.isfinite(fx + fy + fz + qw + qx + qy + qz):
            return
        # f_body = Rᵀ f_world for the unit quaternion q (body -> world)
        bx = ((1 - 2 * (qy * qy + qz * qz)) * fx + 2 * (qx * qy + qw * qz) * fy
              + 2 * (qx * qz - qw * qy) * fz)
        by = (2 * (qx * qy - qw * qz) * fx + (1 - 2 * (qx * qx + qz * qz)) * fy
              + 2 * (qy * qz + qw * qx) * fz)
        bz = (2 * (qx * qz + qw * qy) * fx + 2 * (qy * qz - qw * qx) * fy
              + (1 - 2 * (qx * qx + qy * qy)) * fz)
        f = (bx, by, bz)
        self.accel_flu_m_s2 = list(f)
        a_lp, a_var = min(1.0, dt_s / 0.1), min(1.0, dt_s / 1.0)
        for j in range(3):
            self.lowpass[j] += a_lp * (f[j] - self.lowpass[j])
            hp = f[j] - self.lowpass[j]
            self.vibration_var[j] += a_var * (hp * hp - self.vibration_var[j])
            if abs(f[j]) > _ACCEL_RANGE_M_S2:
                self.clipping[j] += 1
