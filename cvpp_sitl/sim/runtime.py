"""The real-time emulator loop: vehicle, MAVLink endpoint, sockets and recorder in lockstep.

One loop in simulated time (``now_us``), one control period (``SimParams.control_hz``) per
iteration:

1. serve the network: every datagram that arrived goes through the sans-I/O endpoint; the
   commands it yields are decided by the vehicle (or here, for faults, parameters, storage and
   reboot) and completed, so each COMMAND_LONG gets its one COMMAND_ACK at once;
2. one control period of the vehicle (estimator, commander, controller, physics steps);
3. parameter changes, mission events and announcements go to the endpoint;
4. telemetry at ``telemetry_hz`` of simulated time (streams, retries), plus a HEARTBEAT at least
   once a second of wall time whatever the speedup (clients drop a silent vehicle);
5. pacing: wait for the next period's absolute deadline at ``speedup`` (0 = as fast as
   possible), serving the network while waiting, so that replies never wait for a deadline.

Every protocol timer runs on simulated time inside the endpoint and the commander; the wall
clock appears only in pacing, in the wall-clock heartbeat (which also keeps MAVLink signing
timestamps up with it), in peer expiry (the transport), in the recorder's metadata and in
SYSTEM_TIME's Unix time (the wall clock at start plus the simulated time since).
SIGINT, SIGTERM and SIGHUP end the loop cleanly: the recorder finishes a complete, indexed file.
"""

from __future__ import annotations

import collections
import logging
import math
import select
import signal
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from cvpp_sitl import __version__
from cvpp_sitl.autopilot import commands as lc
from cvpp_sitl.autopilot.battery import BatteryConfig
from cvpp_sitl.autopilot.circle import CircleConfig
from cvpp_sitl.autopilot.commander import ACCEPTED, DENIED, FAILED, CommanderConfig, Decision
from cvpp_sitl.autopilot.fence import FenceConfig
from cvpp_sitl.autopilot.mission import (
    EventKind,
    ExecutorConfig,
    Mission,
    MissionItem,
    load_mission,
)
from cvpp_sitl.autopilot.paramstore import (
    ParamFile,
    ParamStore,
    check_speedup,
    cm_to_m,
    format_value,
    vehicle_params,
)
from cvpp_sitl.autopilot.pilot import PilotConfig
from cvpp_sitl.autopilot.rc import NUM_CALIBRATED, ChannelCal, RcConfig
from cvpp_sitl.autopilot.rtl import ReturnConfig
from cvpp_sitl.autopilot.smart_rtl import SmartRtlConfig
from cvpp_sitl.autopilot.throw import ThrowConfig
from cvpp_sitl.autopilot.vehicle import SimVehicle, VehicleOptions
from cvpp_sitl.autopilot.vocabulary import Severity
from cvpp_sitl.link import MavlinkEndpoint
from cvpp_sitl.link.dialect import MavResult, Packer, parse_datagram
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.link.signing import Signing, timestamp_of_unix
from cvpp_sitl.model.avionics import AvionicsParams
from cvpp_sitl.model.battery import BatteryParams, PowerParams
from cvpp_sitl.model.frames import PX4_DEFAULT_HOME, Home
from cvpp_sitl.model.params import (
    ActuatorSensorParams,
    FaultSpec,
    ModelMismatch,
    NoiseParams,
    SimParams,
    WindParams,
)

from .boot import boot_sysid  # noqa: F401 - re-exported (it lived here)
from .pacing import STOP_SIGNALS, Pacer
from .transport import DEFAULT_LINKS, Transport

log = logging.getLogger(__name__)

_ARMING_CHECK_ALL, _ARMING_CHECK_LOGGING = 1, 1024  # ArduPilot's ARMING_CHECK bits

#: Longest simulated time an option may name [s] (about 31 years): far beyond any flight, and
#: microsecond counts stay exact integers.
MAX_SIM_TIME_S = 1e9
_TELEMETRY_RATES = (1, 2, 5, 10, 25, 50)  # divide every CTL_RATE_HZ choice



@dataclass(frozen=True)
class RunConfig:
    """Options of ``cvpp-sitl run`` (the command-line contract), validated."""

    links: tuple[str, ...] = DEFAULT_LINKS
    # simulated seconds per wall second; 0 = as fast as possible; None: SIM_SPEEDUP decides
    # (the parameter file's, else 1)
    speedup: float | None = 1.0
    seed: int = 0
    home: Home = PX4_DEFAULT_HOME
    fault: FaultSpec | None = None
    omega0: float | str | None = None  # None: the SIM_OMEGA0 parameter decides
    fault_knowledge: str | None = None  # "detect" / "oracle"; None: the FDI_MODE parameter
    duration_s: float | None = None  # stop after this much simulated time
    # parameter file: read at start; every accepted PARAM_SET is written to it (None: none)
    params_file: str | None = None
    params_create: bool = False  # a missing params_file is created, not an error
    sysid: int | None = 1  # None: SYSID_THISMAV decides (the parameter file's, else 1)
    telemetry_hz: int = 50
    command_line: tuple[str, ...] = ()
    params: dict = field(default_factory=dict)  # name -> value overrides
    # Inputs fixed in simulated time (replay --resimulate and determinism tests, like ArduPilot
    # SITL scripts): a mission preloaded at start as if uploaded, and an automatic arm + mission
    # start at a simulated time. See Runtime._preload_mission and Runtime._auto_start.
    mission: str | None = None  # mission file (QGC .plan or WPL 110), --mission
    auto_start_s: float | None = None  # simulated time of arm + MISSION_START, --auto-start-s
    # MAVLink 2 signing key (32 bytes, --signing-key): never in a log, a parameter or a repr
    signing_key: bytes | None = field(default=None, repr=False)
    mismatch: ModelMismatch = ModelMismatch()  # the simulated vehicle / the nominal, --mismatch

    def __post_init__(self) -> None:
        if self.signing_key is not None and (
                not isinstance(self.signing_key, bytes) or len(self.signing_key) != 32):
            raise ValueError("a signing key is 32 bytes")
        if self.auto_start_s is not None:
            if not (math.isfinite(self.auto_start_s) and self.auto_start_s >= 0.0):
                raise ValueError(f"--auto-start-s must be a finite number >= 0, got "
                                 f"{self.auto_start_s!r}")
            if self.mission is None:
                raise ValueError("--auto-start-s starts the preloaded mission: give --mission FILE")
        if self.speedup is not None:
            check_speedup(self.speedup)
        if self.duration_s is not None and not (math.isfinite(self.duration_s)
                                                and 0.0 < self.duration_s <= MAX_SIM_TIME_S):
            raise ValueError(f"--duration-s must be in (0, {MAX_SIM_TIME_S:g}] s, got "
                             f"{self.duration_s!r}")
        if self.auto_start_s is not None and self.auto_start_s > MAX_SIM_TIME_S:
            raise ValueError(f"--auto-start-s must be at most {MAX_SIM_TIME_S:g} s, got "
                             f"{self.auto_start_s!r}")
        if self.telemetry_hz not in _TELEMETRY_RATES:
            raise ValueError(f"telemetry_hz must be one of {_TELEMETRY_RATES}, got "
                             f"{self.telemetry_hz!r}")
        if self.sysid is not None and (isinstance(self.sysid, bool) or not isinstance(
                self.sysid, int) or not 1 <= self.sysid <= 255):
            raise ValueError(f"--sysid must be 1..255, got {self.sysid!r}")
        if not self.links:
            raise ValueError("at least one --link is needed")
        if self.fault_knowledge not in (None, "detect", "oracle"):
            raise ValueError(f"--fault-knowledge must be detect or oracle, got "
                             f"{self.fault_knowledge!r}")


def _sim_params(store: ParamStore, base: SimParams | None = None) -> SimParams:
    """SimParams from the SIM_* / CTL_* parameters."""
    base = base or SimParams()
    snr = float(store.get("SIM_NOISE_SNR"))
    speed = float(store.get("SIM_WIND_SPD"))
    from_rad = math.radians(float(store.get("SIM_WIND_DIR")))  # blowing FROM, cw from North
    wind = WindParams(mean_east_m_s=-speed * math.sin(from_rad),
                      mean_north_m_s=-speed * math.cos(from_rad),
                      gust_std_m_s=float(store.get("SIM_GUST_STD")),
                      gust_time_constant_s=float(store.get("SIM_GUST_TAU")),
                      turbulence_w20_m_s=float(store.get("SIM_WIND_TURB")),
                      discrete_gust_m_s=float(store.get("SIM_WIND_GUST")),
                      discrete_gust_s=float(store.get("SIM_WIND_GUST_S")),
                      discrete_gust_period_s=max(float(store.get("SIM_WIND_GUST_T")),
                                                 float(store.get("SIM_WIND_GUST_S")))
                      if float(store.get("SIM_WIND_GUST_T")) > 0 else 0.0)
    return replace(base, control_hz=int(store.get("CTL_RATE_HZ")),
                   ground_enabled=bool(store.get("SIM_GROUND")),
                   noise=NoiseParams(snr_db=snr if snr > 0.0 else math.inf), wind=wind,
                   actuator_sensors=ActuatorSensorParams(
                       servo_feedback=bool(store.get("FDI_SERVO_FB"))))


# --- fault kinds and fault knowledge (issue 9) ---------------------------------------------
#: SIM_STUCK_KIND values -> FaultSpec kinds (0 keeps the meaning SIM_STUCK_* had before kinds).
STUCK_KIND_PARAM = {0: "jam-at", 1: "jam", 2: "runaway", 3: "intermittent"}


def _fault_from_params(store: ParamStore) -> FaultSpec | None:
    prop = int(store.get("SIM_STUCK_PROP"))
    if prop == 0:
        return None
    kind = STUCK_KIND_PARAM[int(store.get("SIM_STUCK_KIND"))]
    angle = float(store.get("SIM_STUCK_ANGLE")) if kind in ("jam-at", "runaway") else None
    return FaultSpec(prop, angle, kind)


def _knowledge(store: ParamStore) -> str:
    return "oracle" if int(store.get("FDI_MODE")) == 1 else "detect"


def _same_fault(a: FaultSpec | None, b: FaultSpec | None) -> bool:
    """The parameters describe the fault the plant has (a jam's resolved angle aside)."""
    if a is None or b is None:
        return a is b
    same_angle = a.angle_rad is None or a.angle_rad == b.angle_rad
    return a.prop == b.prop and a.kind == b.kind and same_angle


def _sensor_setup(store: ParamStore) -> tuple[str, AvionicsParams]:
    """(sensor model, avionics figures) from SIM_SENSORS and the SIM_GPS/BARO/MAG/GYR/ACC_*."""
    from dataclasses import replace as dc_replace

    base = AvionicsParams()
    g = store.get
    av = AvionicsParams(
        imu=dc_replace(base.imu, gyro_noise_density_rad_s_rt_hz=float(g("SIM_GYR_RND")),
                       accel_noise_density_m_s2_rt_hz=float(g("SIM_ACC_RND")),
                       gyro_bias_turn_on_rad_s=float(g("SIM_GYR_BIAS")),
                       accel_bias_turn_on_m_s2=float(g("SIM_ACC_BIAS"))),
        gps=dc_replace(base.gps, rate_hz=int(g("SIM_GPS_HZ")), lag_ms=int(g("SIM_GPS_LAG_MS")),
                       horizontal_error_m=float(g("SIM_GPS_ERR_H")),
                       error_time_constant_s=float(g("SIM_GPS_ERR_TAU")),
                       horizontal_noise_m=float(g("SIM_GPS_NOISE"))),
        baro=dc_replace(base.baro, noise_m=float(g("SIM_BARO_RND")),
                        drift_m_rt_s=float(g("SIM_BARO_DRIFT"))),
        mag=dc_replace(base.mag, noise_gauss=float(g("SIM_MAG_RND"))),
    )
    return ("state" if int(g("SIM_SENSORS")) == 1 else "avionics"), av


def _omega0_setting(store: ParamStore) -> float | str:
    w = float(store.get("SIM_OMEGA0"))
    return "auto" if w == 0.0 else w


def _executor_config(store: ParamStore) -> ExecutorConfig:
    return ExecutorConfig(
        cruise_speed_m_s=cm_to_m(store.get("WPNAV_SPEED")),
        climb_speed_m_s=cm_to_m(store.get("WPNAV_SPEED_UP")),
        descent_speed_m_s=cm_to_m(store.get("WPNAV_SPEED_DN")),
        accel_m_s2=cm_to_m(store.get("WPNAV_ACCEL")),
        land_speed_m_s=cm_to_m(store.get("LAND_SPEED")),
        acceptance_radius_m=cm_to_m(store.get("WPNAV_RADIUS")),
        rtl_altitude_m=cm_to_m(store.get("RTL_ALT")),
    )


def _commander_config(store: ParamStore) -> CommanderConfig:
    return CommanderConfig(
        disarm_delay_s=float(store.get("DISARM_DELAY")),
        fs_gcs_enable=int(store.get("FS_GCS_ENABLE")) if store.get("FS_GCS_ENABLE") in (0, 1, 5)
        else 1,
        fs_gcs_timeout_s=float(store.get("FS_GCS_TIMEOUT")),
        guided_timeout_s=float(store.get("GUID_TIMEOUT")),
        fs_thr_enable=int(store.get("FS_THR_ENABLE")),
        wp_yaw_behavior=int(store.get("WP_YAW_BEHAVIOR")),
        flight_modes=tuple(int(store.get(f"FLTMODE{i}")) for i in range(1, 7)),
        guided_options=int(store.get("GUID_OPTIONS")),
        yaw_rate_max_rad_s=math.radians(float(store.get("ATC_RATE_Y_MAX"))),
        simple_modes=int(store.get("SIMPLE")),
        super_simple=int(store.get("SUPER_SIMPLE")),
    )


# --- pilot input and the stick modes (issue 12) ---------------------------------------------
#: Parameters that only the pilot-input configurations read (applied live when changed).
_PILOT_PARAM_PREFIXES = ("RC", "ANGLE_MAX", "PILOT_", "THR_DZ", "LOIT_", "PHLD_", "ACRO_",
                         "CIRCLE_", "SRTL_", "THROW_", "FS_THR_VALUE", "WPNAV_SPEED")


def _rc_config(store: ParamStore) -> RcConfig:
    def cal(n: int) -> ChannelCal:
        return ChannelCal(min_pwm=int(store.get(f"RC{n}_MIN")),
                          max_pwm=int(store.get(f"RC{n}_MAX")),
                          trim_pwm=int(store.get(f"RC{n}_TRIM")),
                          dead_zone_pwm=int(store.get(f"RC{n}_DZ")),
                          reversed=bool(store.get(f"RC{n}_REVERSED")))

    return RcConfig(
        channels=tuple(cal(n) for n in range(1, NUM_CALIBRATED + 1)),
        roll_channel=int(store.get("RCMAP_ROLL")), pitch_channel=int(store.get("RCMAP_PITCH")),
        throttle_channel=int(store.get("RCMAP_THROTTLE")), yaw_channel=int(store.get("RCMAP_YAW")),
        override_timeout_s=float(store.get("RC_OVERRIDE_TIME")),
        fs_timeout_s=float(store.get("RC_FS_TIMEOUT")),
        mode_channel=int(store.get("FLTMODE_CH")),
        fs_throttle_pwm=int(store.get("FS_THR_VALUE")),
    )


def _pilot_config(store: ParamStore) -> PilotConfig:
    rad = math.radians
    return PilotConfig(
        angle_max_rad=rad(store.get("ANGLE_MAX") / 100.0),
        yaw_rate_rad_s=rad(store.get("PILOT_Y_RATE")),
        speed_up_m_s=cm_to_m(store.get("PILOT_SPEED_UP")),
        speed_dn_m_s=cm_to_m(store.get("PILOT_SPEED_DN")),
        throttle_deadzone=store.get("THR_DZ") / 1000.0,
        loiter_speed_m_s=cm_to_m(store.get("LOIT_SPEED")),
        loiter_accel_m_s2=cm_to_m(store.get("LOIT_ACC_MAX")),
        loiter_brake_accel_m_s2=cm_to_m(store.get("LOIT_BRK_ACCEL")),
        loiter_brake_delay_s=float(store.get("LOIT_BRK_DELAY")),
        poshold_brake_rate_rad_s=rad(store.get("PHLD_BRAKE_RATE")),
        poshold_brake_angle_rad=rad(store.get("PHLD_BRAKE_ANGLE") / 100.0),
        acro_rate_rad_s=rad(store.get("ACRO_RP_RATE")),
        acro_yaw_rate_rad_s=rad(store.get("ACRO_Y_RATE")),
        acro_trainer=int(store.get("ACRO_TRAINER")),
        acro_balance_roll_1_s=float(store.get("ACRO_BAL_ROLL")),
        acro_balance_pitch_1_s=float(store.get("ACRO_BAL_PITCH")),
        takeoff_alt_m=cm_to_m(store.get("PILOT_TKOFF_ALT")),
    )


def _circle_config(store: ParamStore) -> CircleConfig:
    return CircleConfig(radius_m=cm_to_m(store.get("CIRCLE_RADIUS")),
                        rate_cw_rad_s=math.radians(store.get("CIRCLE_RATE")),
                        options=int(store.get("CIRCLE_OPTIONS")),
                        speed_m_s=cm_to_m(store.get("WPNAV_SPEED")))


def _smart_rtl_config(store: ParamStore) -> SmartRtlConfig:
    return SmartRtlConfig(accuracy_m=float(store.get("SRTL_ACCURACY")),
                          max_points=int(store.get("SRTL_POINTS")))


def _throw_config(store: ParamStore) -> ThrowConfig:
    return ThrowConfig(next_mode=int(store.get("THROW_NEXTMODE")),
                       throw_type=int(store.get("THROW_TYPE")),
                       motor_start=int(store.get("THROW_MOT_START")))


def initial_params(config: RunConfig) -> tuple[ParamStore, ParamFile | None]:
    """The parameters a run starts with, and its parameter file (None without one).

    The file's values first (ValueError naming the file and line for a bad one; a missing file
    is an error unless ``config.params_create``), then what the command line sets for this run:
    ``--param``, the fault, ``--omega0``, ``--sysid`` and ``--speedup`` (SYSID_THISMAV and
    SIM_SPEEDUP: what clients read is what runs). No change is queued.
    """
    store = ParamStore()
    pfile = None
    if config.params_file:
        pfile = ParamFile.open(config.params_file, create=config.params_create)
        store.apply_file(pfile)
    for name, value in config.params.items():
        store.set(name, value)
    if config.fault is not None:
        store.set("SIM_STUCK_PROP", config.fault.prop)
        kinds = {k: v for v, k in STUCK_KIND_PARAM.items()}
        store.set("SIM_STUCK_KIND", kinds[config.fault.kind])
        if config.fault.angle_rad is not None:
            store.set("SIM_STUCK_ANGLE", config.fault.angle_rad)
        elif config.fault.kind == "runaway":  # a hard-over: to the + end stop
            store.set("SIM_STUCK_ANGLE", vehicle_params(store).pitch_limit_rad)
    if config.fault_knowledge is not None:
        store.set("FDI_MODE", 1 if config.fault_knowledge == "oracle" else 0)
    if config.omega0 is not None:
        store.set("SIM_OMEGA0", 0.0 if config.omega0 == "auto" else config.omega0)
    if config.sysid is not None:
        store.set("SYSID_THISMAV", config.sysid)
    if config.speedup is not None:
        store.set("SIM_SPEEDUP", config.speedup)
    store.drain_changes()  # start-up values, not changes
    return store, pfile


# --- issue 13: geofence, rally/RTL, battery parameters -> their configurations ---------------
FENCE_PARAMS = frozenset({"FENCE_ENABLE", "FENCE_TYPE", "FENCE_ACTION", "FENCE_ALT_MAX",
                          "FENCE_ALT_MIN", "FENCE_RADIUS", "FENCE_MARGIN"})
RETURN_PARAMS = frozenset({"RTL_CLIMB_MIN", "RTL_ALT_FINAL", "RTL_LOIT_TIME", "RTL_SPEED",
                           "RTL_CONE_SLOPE", "RALLY_LIMIT_KM", "RALLY_INCL_HOME"})
POWER_PARAMS = frozenset({"SIM_MOT_EFF", "SIM_AVIONICS_W", "SIM_SERVO_W", "SIM_SERVO_WRAD"})


def _fence_config(store: ParamStore) -> FenceConfig:
    return FenceConfig(
        enabled=bool(store.get("FENCE_ENABLE")), types=int(store.get("FENCE_TYPE")),
        action=int(store.get("FENCE_ACTION")), alt_max_m=float(store.get("FENCE_ALT_MAX")),
        alt_min_m=float(store.get("FENCE_ALT_MIN")), radius_m=float(store.get("FENCE_RADIUS")),
        margin_m=float(store.get("FENCE_MARGIN")))


def _return_config(store: ParamStore) -> ReturnConfig:
    speed = cm_to_m(float(store.get("RTL_SPEED")))
    return ReturnConfig(
        climb_min_m=cm_to_m(float(store.get("RTL_CLIMB_MIN"))),
        final_alt_m=cm_to_m(float(store.get("RTL_ALT_FINAL"))),
        loiter_s=int(store.get("RTL_LOIT_TIME")) / 1000.0,
        speed_m_s=speed if speed > 0.0 else None,
        cone_slope=float(store.get("RTL_CONE_SLOPE")),
        rally_limit_m=1000.0 * float(store.get("RALLY_LIMIT_KM")),
        rally_incl_home=bool(store.get("RALLY_INCL_HOME")))


def _battery_config(store: ParamStore, monitor: int | None = None) -> BatteryConfig:
    """BatteryConfig from BATT_*; ``monitor`` keeps the running monitor type (a reboot
    parameter) when given."""
    return BatteryConfig(
        monitor=int(store.get("BATT_MONITOR")) if monitor is None else monitor,
        capacity_mah=float(store.get("BATT_CAPACITY")),
        low_volt=float(store.get("BATT_LOW_VOLT")),
        critical_volt=float(store.get("BATT_CRT_VOLT")),
        low_mah=float(store.get("BATT_LOW_MAH")),
        critical_mah=float(store.get("BATT_CRT_MAH")),
        low_timer_s=float(store.get("BATT_LOW_TIMER")),
        sag_compensated=bool(store.get("BATT_FS_VOLTSRC")),
        arm_volt=float(store.get("BATT_ARM_VOLT")),
        arm_mah=float(store.get("BATT_ARM_MAH")),
        volt_mult=float(store.get("BATT_VOLT_MULT")),
        amp_per_volt=float(store.get("BATT_AMP_PERVLT")),
        amp_offset_v=float(store.get("BATT_AMP_OFFSET")),
        low_action=int(store.get("BATT_FS_LOW_ACT")),
        critical_action=int(store.get("BATT_FS_CRT_ACT")))


def _battery_params(store: ParamStore) -> BatteryParams:
    return BatteryParams(cells=int(store.get("SIM_BATT_CELLS")),
                         capacity_ah=float(store.get("SIM_BATT_CAP_AH")),
                         internal_resistance_ohm=float(store.get("SIM_BATT_RES")),
                         initial_soc_pct=float(store.get("SIM_BATT_SOC")))


def _power_params(store: ParamStore) -> PowerParams:
    return PowerParams(motor_efficiency=float(store.get("SIM_MOT_EFF")),
                       avionics_w=float(store.get("SIM_AVIONICS_W")),
                       servo_hold_w=float(store.get("SIM_SERVO_W")),
                       servo_w_per_rad_s=float(store.get("SIM_SERVO_WRAD")))


def config_metadata(config: RunConfig, mission_text: str = "") -> dict[str, str]:
    """The run's options as MCAP metadata (strings), enough to rebuild it for --resimulate.

    ``mission_text`` is the content of ``config.mission`` as loaded (the file may change later).
    """
    fault = config.fault
    return {
        "links": ",".join(config.links),
        "speedup": repr(config.speedup),
        "seed": str(config.seed),
        "home": f"{config.home.lat_deg!r},{config.home.lon_deg!r},{config.home.alt_amsl_m!r}",
        "stuck_prop": "" if fault is None else str(fault.prop),
        "stuck_angle_rad": "" if fault is None or fault.angle_rad is None
        else repr(fault.angle_rad),
        "omega0": "" if config.omega0 is None else str(config.omega0),
        "fault_kind": "" if fault is None else str(fault.kind),
        "fault_knowledge": config.fault_knowledge or "",
        "duration_s": "" if config.duration_s is None else repr(config.duration_s),
        "sysid": str(config.sysid),
        "telemetry_hz": str(config.telemetry_hz),
        "params_file": config.params_file or "",
        "command_line": " ".join(config.command_line),
        "mission": config.mission or "",
        "mission_text": mission_text,
        "auto_start_s": "" if config.auto_start_s is None else repr(config.auto_start_s),
        "mismatch": "" if config.mismatch.is_nominal else ",".join(
            f"{k}={v!r}" for k, v in asdict(config.mismatch).items() if v != 1.0),
    }


class Runtime:
    """One emulated vehicle on its MAVLink links. ``run()`` until stopped or ``duration_s``."""

    def __init__(self, config: RunConfig, *, recorder=None, transport: Transport | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.clock = clock
        self.params, self.param_file = initial_params(config)
        # the command line's values for this run (never written to the parameter file)
        config = replace(config, sysid=int(self.params.get("SYSID_THISMAV")),
                         speedup=float(self.params.get("SIM_SPEEDUP")))
        self.config = config
        self._param_save_error: str | None = None
        self._log_failure_announced = False
        self.recorder = recorder
        self.stop_requested = False
        #: called as hook(runtime) after every control period, in the loop's thread: where a
        #: test samples a consistent true state (``runtime.vehicle.plant.state.copy()``)
        self.step_hooks: list[Callable[[Runtime], None]] = []
        self.endpoint = MavlinkEndpoint(
            self.params, sysid=config.sysid, compid=1,
            on_message=self._on_message if recorder else None,
            signing=Signing(config.signing_key, timestamp_of_unix(time.time())))
        self.endpoint.on_text = self._on_text
        #: called as listener(now_us, severity, text) for every STATUSTEXT the vehicle sends
        #: (the terminal of `cvpp-sitl run` prints them)
        self.text_listeners: list[Callable[[int, int, str], None]] = []
        self._log_records: collections.deque = collections.deque(maxlen=1000)
        self._log_handler: logging.Handler | None = None
        if recorder is not None:  # the vehicle's own warnings go to /log too
            self._log_handler = _QueueHandler(self._log_records)
            logging.getLogger("cvpp_sitl").addHandler(self._log_handler)
        self.vehicle = self._build_vehicle()
        self.transport: Transport | None = transport
        self._apply_net_limits()
        self.pacer = Pacer(config.speedup, clock=clock)
        self._poll_div = max(1, self.vehicle.sim.control_hz // config.telemetry_hz)
        self._k = 0
        self._last_wall_heartbeat = -math.inf
        self._sim_at_wall_heartbeat_us = 0
        self.stats = {"commands": 0, "datagrams": 0}
        self._timing_div = max(1, self.vehicle.sim.control_hz)  # loop timing once per sim second
        self._timing_wall0 = self.clock()
        self._step_wall_s = 0.0  # wall time spent in step() since the last /loop/timing
        self._timing_sim0_us = 0
        self._unix_start_us = time.time_ns() // 1000  # SYSTEM_TIME: wall clock at start
        mission, mission_text = None, ""
        if config.mission is not None:
            mission = load_mission(config.mission)  # ValueError with a sentence
            mission_text = Path(config.mission).read_text(encoding="utf-8")
        self._auto_start_us = (None if config.auto_start_s is None
                               else round(config.auto_start_s * 1e6))
        self._auto_start_deadline_us = (0 if self._auto_start_us is None
                                        else self._auto_start_us + 60_000_000)
        if recorder is not None:
            self._t_params = recorder.topic("/params")
            self._t_timing = recorder.topic("/loop/timing")
            recorder.add_metadata("run_config", config_metadata(config, mission_text))
            recorder.write(self._t_params, 0, {"event": "initial",
                                               "values": self.params.as_dict()})
        if mission is not None:
            self._preload_mission(mission, config.mission, mission_text)

    # --- construction ------------------------------------------------------------------------
    def _build_vehicle(self, start_us: int = 0) -> SimVehicle:
        """The vehicle the parameters describe, its clock starting at ``start_us``."""
        p = self.params
        sensors, avionics = _sensor_setup(p)
        sim = _sim_params(p)
        if sensors == "avionics" and sim.noise.enabled:
            raise ValueError("SIM_NOISE_SNR is the paper's full-state noise: set SIM_SENSORS 1 "
                             "(or run with --noise)")
        vehicle = SimVehicle(
            vehicle_params(p), sim, home=self.config.home,
            options=VehicleOptions(omega0=_omega0_setting(p), seed=self.config.seed,
                                   sensors=sensors, fault_knowledge=_knowledge(p),
                                   preflight_sweep=bool(p.get("FDI_PREARM"))
                                   and bool(p.get("ARMING_CHECK"))),
            commander_config=_commander_config(p), executor_config=_executor_config(p),
            pilot_config=_pilot_config(p), rc_config=_rc_config(p),
            circle_config=_circle_config(p), smart_rtl_config=_smart_rtl_config(p),
            throw_config=_throw_config(p),
            recorder=self.recorder, avionics=avionics, mismatch=self.config.mismatch,
            battery=_battery_params(p), power=_power_params(p),
            battery_config=_battery_config(p),
        )
        vehicle.commander.safety.configure(fence=_fence_config(p),
                                           return_config=_return_config(p),
                                           options=int(p.get("FS_OPTIONS")))
        if sensors == "avionics" and int(p.get("SIM_GPS_DISABLE")):
            vehicle.sensors.set_fix(False)
        vehicle.plant.now_us = start_us
        vehicle.set_log_rate(float(p.get("LOG_FILE_RATEMAX")))  # issue 14: decimated log
        vehicle.extra_prearm_checks.append(self._logging_prearm)
        fault = _fault_from_params(p)
        if fault is not None:  # present from power-up: the servo is there already
            vehicle.set_fault(fault, source="params", settle=True)
        return vehicle

    def connection_help(self) -> str:
        """The connection strings for the usual clients, for the start-up banner.

        After :meth:`open` the ports are the bound ones (a URL may give port 0).
        """
        urls = self.bound_links()
        lines = [f"cvpp-sitl {__version__}: vehicle sysid {self.config.sysid} on "
                 + ", ".join(urls)]
        for url in urls:
            kind, host, port = url.split(":")
            if kind == "udpout":
                qgc = ("QGroundControl listens here by default; " if port == "14550"
                       else f"QGroundControl: add a UDP link on port {port}; ")
                lines.append(f"  {url}: {qgc}"
                             f"MAVProxy: mavproxy.py --master=udpin:{host}:{port}; "
                             f"MAVSDK: udpin://{host}:{port}; "
                             f"pymavlink: mavutil.mavlink_connection('udpin:{host}:{port}')")
            elif kind in ("udpin", "udp"):
                lines.append(f"  {url}: clients send to it: mavproxy.py --master=udpout:{host}:"
                             f"{port}; MAVSDK: udpout://{host}:{port}; "
                             f"pymavlink: mavutil.mavlink_connection('udpout:{host}:{port}')")
            else:
                lines.append(f"  {url}: mavproxy.py --master=tcp:{host}:{port}; "
                             f"MAVSDK: tcpout://{host}:{port}; "
                             f"pymavlink: mavutil.mavlink_connection('tcp:{host}:{port}')")
        return "\n".join(lines)

    def bound_links(self) -> list[str]:
        """The link URLs with the ports actually bound (after :meth:`open`)."""
        return list(self.config.links) if self.transport is None else self.transport.bound_urls()

    # --- the loop ----------------------------------------------------------------------------
    def open(self) -> None:
        """Open the sockets of the configured links (unless given at construction)."""
        if self.transport is None:
            self.transport = Transport(self.config.links)
            self._apply_net_limits()

    def _apply_net_limits(self) -> None:
        """The transport's peer and client limits from NET_PEER_MAX, NET_PEER_TIMEOUT and
        NET_TCP_MAX."""
        t = self.transport
        if t is None:
            return
        t.max_peers = int(self.params.get("NET_PEER_MAX"))
        t.peer_timeout_s = float(self.params.get("NET_PEER_TIMEOUT"))
        t.max_tcp_clients = int(self.params.get("NET_TCP_MAX"))

    def close(self) -> None:
        self._save_params()
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        if self._log_handler is not None:
            logging.getLogger("cvpp_sitl").removeHandler(self._log_handler)
            self._log_handler = None
            self._drain_log_records()
        if self.recorder is not None:
            self.recorder.close()

    def request_stop(self, *_args) -> None:
        self.stop_requested = True

    def run(self, install_signals: bool = True) -> dict:
        """Run until a stop signal (:data:`STOP_SIGNALS`), :meth:`request_stop` or the
        configured duration."""
        if self.transport is None:
            self.open()
        old = {}
        if install_signals:
            for sig in STOP_SIGNALS:
                old[sig] = signal.signal(sig, self.request_stop)
        try:
            self.endpoint.heartbeat()
            self._send(self.endpoint.flush())
            self._last_wall_heartbeat = self.clock()
            end_us = (None if self.config.duration_s is None
                      else round(self.config.duration_s * 1e6))
            self.pacer.start(self.vehicle.now_us)
            while not self.stop_requested:
                if end_us is not None and self.vehicle.now_us >= end_us:
                    break
                self.step()
                pacer = self.pacer
                # a PARAM_SET SIM_SPEEDUP replaces the pacer: the wait for the old deadline
                # ends at once (a vehicle slowed down by mistake is never stuck in it)
                pacer.wait(self.vehicle.now_us, self._serve_while_waiting,
                           stop=lambda p=pacer: self.stop_requested or self.pacer is not p)
        finally:
            try:
                self.close()  # a stop asked for again meanwhile is the same stop: the log closes
            finally:
                for sig, handler in old.items():
                    signal.signal(sig, handler)
        return self.summary()

    def step(self) -> None:
        """One control period of everything (also usable without sockets, in tests)."""
        t0 = self.clock()
        self._serve_network()
        if self._auto_start_us is not None and self.vehicle.now_us >= self._auto_start_us:
            self._auto_start()
        v = self.vehicle
        v.last_gcs_heartbeat_us = self.endpoint.last_gcs_heartbeat_us
        v.control_step()
        self._apply_param_changes()
        ep = self.endpoint
        ep.invalidate_snapshot()  # the vehicle moved on: its events below see it as it is
        for event in v.pop_events():
            if event.kind == EventKind.ITEM_REACHED and event.seq is not None:
                ep.mission_item_reached(event.seq)
            elif event.kind == EventKind.CURRENT_CHANGED and event.seq is not None:
                ep.set_mission_current(event.seq)
        for severity, text in v.pop_texts():
            ep.statustext(severity, text)
        if self._k % self._poll_div == 0:
            self._send(ep.poll(self._snapshot, v.now_us))  # built if something needs it
        else:
            self._send(ep.flush())
        self._wall_heartbeat()
        if (self.recorder is not None and self.recorder.error
                and not self._log_failure_announced):
            self._announce_log_failure()
        if self._log_records:
            self._drain_log_records()
        self._k += 1
        self._step_wall_s += self.clock() - t0
        if self.recorder is not None and self._k % self._timing_div == 0:
            self._record_timing()
        for hook in self.step_hooks:
            hook(self)

    def _snapshot(self):
        """The vehicle now, as the endpoint sees it (its source: built on demand)."""
        v = self.vehicle
        return v.snapshot(time_unix_us=self._unix_start_us + v.now_us)

    def _record_timing(self) -> None:
        """/loop/timing once per simulated second: the mean wall cost of one control period's
        work (pacing waits excluded), the lag behind the deadline, the realtime factor."""
        now = self.clock()
        wall = now - self._timing_wall0
        sim_s = (self.vehicle.now_us - self._timing_sim0_us) * 1e-6
        lag_us = 0.0
        if self.pacer.speedup > 0.0:
            lag_us = max(0.0, (now - self.pacer.deadline(self.vehicle.now_us)) * 1e6)
        self.recorder.write(self._t_timing, self.vehicle.now_us, (
            self._step_wall_s / self._timing_div * 1e6, lag_us,
            sim_s / wall if wall > 0 else math.inf, self.pacer.stats.overruns))
        self._timing_wall0 = now
        self._timing_sim0_us = self.vehicle.now_us
        self._step_wall_s = 0.0

    def _wall_heartbeat(self) -> None:
        """A HEARTBEAT per wall second when simulated time runs slower than the wall clock."""
        now = self.clock()
        if now - self._last_wall_heartbeat < 1.0:
            return
        if self.endpoint.signing.enabled:  # signing timestamps never fall behind the wall clock
            self.endpoint.signing.observe_wall_clock(time.time())
        sim_elapsed_us = self.vehicle.now_us - self._sim_at_wall_heartbeat_us
        if sim_elapsed_us < 1_000_000:  # the 1 Hz (simulated) stream did not cover it
            self.endpoint.heartbeat()
            self._send(self.endpoint.flush())
        self._last_wall_heartbeat = now
        self._sim_at_wall_heartbeat_us = self.vehicle.now_us

    def _serve_while_waiting(self, timeout_s: float) -> None:
        if self.transport is None:
            time.sleep(timeout_s)
            return
        fds = self.transport.fileno_list()
        if self.transport.pending_input():  # read earlier beyond a link's budget: no waiting
            timeout_s = 0.0
        try:
            readable, _, _ = select.select(fds, [], [], max(0.0, timeout_s))
        except InterruptedError:
            return
        if readable or self.transport.pending_input():
            self._serve_network()
        self._wall_heartbeat()  # a long wait (a small speedup) still heartbeats each wall second

    def _serve_network(self) -> None:
        if self.transport is None:
            return
        for link_id, data in self.transport.recv_all():
            self.feed(data, link_id, save=False)
        self._save_params()  # once per batch: a burst of PARAM_SETs costs one write

    def feed(self, datagram: bytes, link_id: int, save: bool = True) -> None:
        """Handle one datagram from ``link_id`` now and send what it causes (``save``: write
        the parameter file now if a PARAM_SET changed it)."""
        self.stats["datagrams"] += 1
        ep = self.endpoint
        for cmd in ep.receive(datagram, link_id, self.vehicle.now_us):
            self.stats["commands"] += 1
            try:
                decision = self._decide(cmd)
            except Exception as exc:  # noqa: BLE001 - a bug must not take the vehicle down
                self.stats["command_errors"] = self.stats.get("command_errors", 0) + 1
                log.exception("deciding on %s failed", type(cmd).__name__)
                decision = Decision(FAILED, f"{type(cmd).__name__} failed: {exc}")
            ep.invalidate_snapshot()  # the next datagram's checks see what this one changed
            if cmd.needs_completion:
                if decision is None:
                    decision = Decision(MavResult.UNSUPPORTED)
                ep.complete(cmd, int(decision.result), decision.text)
            elif decision is not None and decision.text:
                ep.statustext(Severity.WARNING, decision.text, link_id)
        if ep.last_datagram_valid and self.transport is not None:
            self.transport.confirm(link_id)  # a MAVLink peer: it gets telemetry from now on
        for severity, text in self.vehicle.pop_texts():
            ep.statustext(severity, text)
        self._apply_param_changes()
        if save:
            self._save_params()
        self._send(ep.flush())

    def _send(self, out) -> None:
        if self.transport is None:
            return
        for link_id, data in out:
            self.transport.send(link_id, data)

    # --- inputs fixed in simulated time (--mission, --auto-start-s) ---------------------------
    def _preload_mission(self, mission: Mission, source: str, text: str) -> None:
        """``--mission``: store ``mission`` as if a ground station had uploaded it at start.

        The upload runs through the endpoint's own mission protocol (the same item checks, and
        ground stations download it as usual) from a local sender on no link (link id -1). Those
        messages never cross a link: they are neither sent nor logged on /mavlink/*, so a
        resimulation, which preloads the same mission text, does not see them twice. The mission
        goes on /mission/items and, as a file, into the log as an attachment.
        """
        ep = self.endpoint
        ep.observe(self.vehicle.snapshot())  # its home: items are checked against it
        items = mission.to_wire_items()
        target = (self.config.sysid, 1)
        packer = Packer(255, 190)
        queue = [mav.MAVLink_mission_count_message(*target, len(items),
                                                   mav.MAV_MISSION_TYPE_MISSION)]
        commands, texts = [], []
        hook, ep.on_message = ep.on_message, None
        try:
            while queue:
                commands += ep.receive(packer.pack(queue.pop(0)), -1, self.vehicle.now_us)
                for _link, data in ep.flush():
                    for msg in parse_datagram(data)[0]:
                        kind = msg.get_type()
                        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and (
                                msg.seq < len(items)):
                            queue.append(_mission_item_int(items[msg.seq], target))
                        elif kind == "STATUSTEXT":
                            texts.append(msg.text)
        finally:
            ep.on_message = hook
        uploaded = [c for c in commands if isinstance(c, lc.MissionUploaded)]
        if not uploaded:
            raise ValueError(f"{source}: the vehicle refused the mission"
                             + (f": {'; '.join(texts)}" if texts else ""))
        self.vehicle.handle(uploaded[-1], source=source)
        if self.recorder is not None:
            self.recorder.attach(Path(source).name, text.encode(), "application/json"
                                 if text.lstrip().startswith("{") else "text/plain")

    def _auto_start(self) -> None:
        """``--auto-start-s``: arm and start the preloaded mission, as a script would.

        Decided by the vehicle's commander like MAV_CMD_COMPONENT_ARM_DISARM and
        MAV_CMD_MISSION_START from a ground station, before this period's control step; the
        outcome goes out as a STATUSTEXT. Nothing crosses a link, so nothing is on /mavlink/in.
        While the pre-arm checks fail (the navigation filter aligning after boot) it waits and
        tries again every control period, for up to a minute, as a script waits for "EKF ready".
        """
        failure = self.vehicle.prearm_failure()
        if failure is not None and self.vehicle.now_us < self._auto_start_deadline_us:
            return  # try again next period
        self._auto_start_us = None
        now_us = self.vehicle.now_us
        origin = lc.Origin(link_id=-1, sysid=self.config.sysid, compid=1, now_us=now_us)
        for cmd in (lc.Arm(origin=origin), lc.MissionStart(origin=origin)):
            decision = self.vehicle.handle(cmd)
            if decision is None or decision.result != ACCEPTED:
                reason = (decision.text if decision is not None else "") or "refused"
                self.endpoint.statustext(Severity.WARNING, f"Auto start: {reason}")
                return
        self.endpoint.statustext(Severity.INFO, f"Auto start: mission started at "
                                                f"{now_us * 1e-6:.3f} s")

    # --- decisions outside the commander -----------------------------------------------------
    def _decide(self, cmd: lc.Command) -> Decision | None:
        if isinstance(cmd, lc.InjectFault):
            return self._inject(cmd)
        if isinstance(cmd, lc.ClearFault):
            return self._clear(cmd)
        if isinstance(cmd, lc.ParamStorage):
            return self._storage(cmd)
        if isinstance(cmd, lc.FenceEnable) and cmd.action != lc.FenceEnableAction.DISABLE_FLOOR:
            self.params.set("FENCE_ENABLE", int(cmd.action))  # ArduPilot: the value in use
            self.endpoint.announce_param("FENCE_ENABLE")
            self._apply_param_changes()
            return Decision(ACCEPTED, f"Fence {'enabled' if cmd.action else 'disabled'}")
        if isinstance(cmd, lc.Reboot):
            if self.vehicle.commander.armed:
                return Decision(DENIED, "Reboot: disarm first")
            old = self.vehicle
            try:  # simulated (and log) time runs on across the reboot
                self.vehicle = self._build_vehicle(start_us=old.now_us)
            except ValueError as err:
                return Decision(FAILED, f"Reboot: {err}")
            # The mission is stored on the vehicle, as in ArduPilot (the endpoint still has it).
            self.vehicle.commander.mission = old.commander.mission
            self.vehicle.commander.mission_seq = old.commander.mission_seq
            safety, old_safety = self.vehicle.commander.safety, old.commander.safety
            safety.set_fence_items(old_safety.fence.items)  # so are the fence and rally points
            safety.set_rally_items(old_safety.rally.items)
            return Decision(ACCEPTED, "Rebooted: vehicle state reset")
        if isinstance(cmd, lc.ParamChanged):
            if self.recorder is not None:
                self.recorder.write(self._t_params, self.vehicle.now_us,
                                    {"event": "set", "name": cmd.name, "value": cmd.value,
                                     "link": cmd.origin.link_id})
            if self.param_file is not None:  # every accepted PARAM_SET is stored (ArduPilot)
                self.param_file.set(cmd.name, format_value(self.params.definition(cmd.name),
                                                           self.params.get(cmd.name)))
            return None
        decision = self.vehicle.handle(cmd)
        if isinstance(cmd, lc.SetHome) and decision is not None and decision.result == ACCEPTED:
            self.endpoint.send_home_position()  # clients see the new home at once
        return decision

    def _inject(self, cmd: lc.InjectFault) -> Decision:
        try:
            fault = self.vehicle.set_fault(FaultSpec(cmd.prop, cmd.angle_rad, cmd.kind),
                                           source="mavlink")
        except ValueError as err:
            return Decision(DENIED, f"Fault: {err}")
        self._sync_fault_params(fault)
        self._announce_fault(fault)
        return Decision(ACCEPTED)

    def _announce_fault(self, fault: FaultSpec | None, cleared_prop: int | None = None) -> None:
        """The simulator acknowledges an injection. With ``oracle`` the vehicle knows the fault
        (as before); with ``detect`` this is the simulation speaking ("SIM:"), and what the
        vehicle believes comes from its detector ("FDI: ...")."""
        oracle = self.vehicle.options.fault_knowledge == "oracle"
        if fault is None:
            which = "" if cleared_prop is None else f": propeller {cleared_prop}"
            self.endpoint.statustext(Severity.INFO, f"{'' if oracle else 'SIM: '}Fault cleared"
                                                    f"{which}")
        elif oracle:
            self.endpoint.statustext(Severity.CRITICAL, f"Fault: propeller {fault.prop} pitch "
                                     f"stuck at {fault.angle_rad:.3f} rad")
        else:
            self.endpoint.statustext(Severity.NOTICE, f"SIM: injected {fault.kind} on "
                                     f"propeller {fault.prop}'s pitch servo")

    def _clear(self, cmd: lc.ClearFault) -> Decision:
        current = self.vehicle.plant.fault
        if current is None or (cmd.prop is not None and cmd.prop != current.prop):
            return Decision(ACCEPTED)
        self.vehicle.set_fault(None, source="mavlink")
        self._sync_fault_params(None)
        self._announce_fault(None, cleared_prop=current.prop)
        return Decision(ACCEPTED)

    def _sync_fault_params(self, fault: FaultSpec | None) -> None:
        """Keep SIM_STUCK_PROP / _ANGLE / _KIND equal to the fault in force (in the plant)."""
        self.params.set("SIM_STUCK_PROP", 0 if fault is None else fault.prop)
        if fault is not None:
            self.params.set("SIM_STUCK_ANGLE", float(np.clip(
                fault.angle_rad, -self.vehicle.vehicle.pitch_limit_rad,
                self.vehicle.vehicle.pitch_limit_rad)))
            self.params.set("SIM_STUCK_KIND",
                            {k: v for v, k in STUCK_KIND_PARAM.items()}[fault.kind])
        for name in ("SIM_STUCK_PROP", "SIM_STUCK_ANGLE", "SIM_STUCK_KIND"):
            self.endpoint.announce_param(name)
        self._apply_param_changes(from_fault=True)

    def _storage(self, cmd: lc.ParamStorage) -> Decision:
        """MAV_CMD_PREFLIGHT_STORAGE. Every accepted PARAM_SET is already stored (as in
        ArduPilot), so WRITE only makes sure the file is up to date; READ applies the file
        again; RESET sets every parameter to its default and removes the values from the file
        (its comments stay)."""
        pfile = self.param_file
        if cmd.action == lc.StorageAction.RESET:
            self.params.reset_defaults()
            if pfile is not None:
                pfile.clear_values()
                if not self._save_params():
                    return Decision(FAILED, f"Parameters reset, not saved: "
                                            f"{self._param_save_error}")
            return Decision(ACCEPTED, "Parameters reset to defaults")
        if pfile is None:
            return Decision(FAILED, "No parameter file: parameters are not stored "
                                    "(started with --params none)")
        if cmd.action == lc.StorageAction.WRITE:
            if not self._save_params():
                return Decision(FAILED, f"Parameter storage: {self._param_save_error}")
            return Decision(ACCEPTED, f"Parameters saved to {pfile.path}")
        try:
            fresh = ParamFile.open(pfile.path, create=True)
            self.params.apply_file(fresh)
        except ValueError as err:
            return Decision(FAILED, f"Parameter storage: {err}")
        self.param_file = fresh
        return Decision(ACCEPTED, f"Parameters loaded from {pfile.path}")

    def _save_params(self) -> bool:
        """Write the parameter file if a PARAM_SET changed it; False (and one STATUSTEXT per
        new reason) if it cannot be written: the values still apply, for this run."""
        if self.param_file is None:
            return True
        try:
            self.param_file.save()
        except OSError as err:
            reason = f"cannot write {self.param_file.path}: {err.strerror or err}"
            if reason != self._param_save_error:
                self.endpoint.statustext(Severity.WARNING, f"Parameters not saved: {reason}")
            self._param_save_error = reason
            return False
        self._param_save_error = None
        return True

    # --- parameters --------------------------------------------------------------------------
    def _apply_param_changes(self, from_fault: bool = False) -> None:
        changes = self.params.drain_changes()
        if not changes:
            return
        names = {name for name, _ in changes}
        v = self.vehicle
        if self.recorder is not None:
            for name, value in changes:
                self.recorder.write(self._t_params, v.now_us,
                                    {"event": "change", "name": name, "value": value})
        if not from_fault and names & {"SIM_STUCK_PROP", "SIM_STUCK_ANGLE", "SIM_STUCK_KIND"}:
            try:
                fault = _fault_from_params(self.params)
                if not _same_fault(fault, v.plant.fault):  # e.g. SIM_STUCK_ANGLE while healthy
                    v.set_fault(fault, source="params")
                    self._announce_fault(fault)
            except ValueError as err:
                self.endpoint.statustext(Severity.WARNING, f"Fault not applied: {err}")
        if "SIM_OMEGA0" in names:
            v.set_omega0(_omega0_setting(self.params))
        if names & {"WPNAV_SPEED", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN", "WPNAV_ACCEL",
                    "LAND_SPEED", "WPNAV_RADIUS", "RTL_ALT"}:
            v.commander.default_executor_config = v.commander.executor_config = _executor_config(
                self.params)
        if names & {"DISARM_DELAY", "FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "GUID_TIMEOUT",
                    "FS_THR_ENABLE", "WP_YAW_BEHAVIOR", "GUID_OPTIONS", "ATC_RATE_Y_MAX",
                    "SIMPLE", "SUPER_SIMPLE"} or any(
                        n.startswith("FLTMODE") and n != "FLTMODE_CH" for n in names):
            v.commander.config = _commander_config(self.params)
            v.commander.autoyaw.wp_yaw_behavior = v.commander.config.wp_yaw_behavior
        if any(n.startswith(_PILOT_PARAM_PREFIXES) or n == "FLTMODE_CH" for n in names):
            self._apply_pilot_params()
        if "SIM_SHOVE_TIME" in names and self.params.get("SIM_SHOVE_TIME") > 0:
            self._shove()
        self._apply_safety_params(names)
        if "SIM_GPS_DISABLE" in names and v.sensor_model == "avionics":
            v.sensors.set_fix(not int(self.params.get("SIM_GPS_DISABLE")))
        if names & {"SIM_WIND_SPD", "SIM_WIND_DIR", "SIM_GUST_STD", "SIM_GUST_TAU",
                    "SIM_WIND_TURB", "SIM_WIND_GUST", "SIM_WIND_GUST_S", "SIM_WIND_GUST_T"}:
            v.set_wind(_sim_params(self.params).wind)
        if "LOG_FILE_RATEMAX" in names:  # issue 14
            v.set_log_rate(float(self.params.get("LOG_FILE_RATEMAX")))
        if names & {"NET_PEER_MAX", "NET_PEER_TIMEOUT", "NET_TCP_MAX"}:
            self._apply_net_limits()
        if "SIM_SPEEDUP" in names:
            speedup = float(self.params.get("SIM_SPEEDUP"))
            self.pacer = Pacer(speedup, clock=self.clock)
            self.pacer.start(v.now_us)
        reboot = [n for n in names if self.params.definition(n).reboot_required]
        if reboot:
            self.endpoint.statustext(Severity.NOTICE,
                                     f"{', '.join(sorted(reboot))}: takes effect after reboot")

    def _apply_pilot_params(self) -> None:
        """RC, stick-mode, CIRCLE, SMART_RTL and THROW parameters changed: new configurations
        (a value the configuration refuses is announced and the old one kept)."""
        c = self.vehicle.commander
        try:
            rc, pilot = _rc_config(self.params), _pilot_config(self.params)
            circle, srtl = _circle_config(self.params), _smart_rtl_config(self.params)
            throw = _throw_config(self.params)
        except ValueError as err:
            self.endpoint.statustext(Severity.WARNING, f"RC / pilot parameters not applied: {err}")
            return
        c.rc.config = rc
        self.vehicle.set_pilot_config(pilot)
        c.circle_config, c.throw_config = circle, throw
        c.path.config = srtl

    def _shove(self) -> None:
        """SIM_SHOVE_TIME set: push the vehicle with SIM_SHOVE_X/Y/Z (NED), then reset it."""
        p = self.params
        accel_enu = (p.get("SIM_SHOVE_Y"), p.get("SIM_SHOVE_X"), -p.get("SIM_SHOVE_Z"))
        self.vehicle.shove(accel_enu, int(p.get("SIM_SHOVE_TIME")) * 1000)
        p.set("SIM_SHOVE_TIME", 0)
        self.endpoint.announce_param("SIM_SHOVE_TIME")

    def _apply_safety_params(self, names: set[str]) -> None:
        """Issue 13: fence, RTL/rally, battery monitor, simulated pack and loads."""
        v, p = self.vehicle, self.params
        safety = v.commander.safety
        if names & FENCE_PARAMS:
            safety.configure(fence=_fence_config(p))
        if names & RETURN_PARAMS:
            safety.configure(return_config=_return_config(p))
        if "FS_OPTIONS" in names:
            safety.configure(options=int(p.get("FS_OPTIONS")))
        if any(n.startswith("BATT_") for n in names):  # BATT_MONITOR waits for a reboot
            safety.configure(battery=_battery_config(p, monitor=safety.battery.config.monitor))
        if "SIM_BATT_RES" in names:
            v.battery.set_resistance(float(p.get("SIM_BATT_RES")))
        if names & POWER_PARAMS:
            v.power = _power_params(p)

    # --- recorder ----------------------------------------------------------------------------
    def _logging_prearm(self) -> str | None:
        """ArduPilot's pre-arm check "Logging failed": the flight log cannot be written.
        Waived by ARMING_CHECK 0, or by clearing both bit 0 (all) and bit 1024 (logging)."""
        if self.recorder is None or not self.recorder.error:
            return None
        checks = int(self.params.get("ARMING_CHECK"))
        if checks == 0 or not checks & (_ARMING_CHECK_ALL | _ARMING_CHECK_LOGGING):
            return None
        return "Logging failed"

    def _announce_log_failure(self) -> None:
        """Tell every ground station, once: the vehicle flies on, what was written stays
        (``cvpp-sitl log recover`` repairs it), arming is refused (see _logging_prearm)."""
        self._log_failure_announced = True
        self.endpoint.statustext(Severity.CRITICAL, f"Logging failed: {self.recorder.error}")
        self._send(self.endpoint.flush())

    def _on_message(self, direction, link_id, now_us, raw, msg) -> None:
        link = "all" if link_id is None else str(link_id)
        if direction == "out":  # the bytes only: the log tools decode them (issue 14)
            self.recorder.write_raw_mavlink(direction, link, now_us, raw, name=msg.get_type())
            return
        try:
            decoded = msg.to_dict()
        except Exception:  # noqa: BLE001 - a message pymavlink cannot render is still logged
            decoded = None
        self.recorder.write_raw_mavlink(direction, link, now_us, raw, decoded)
        if direction == "in" and decoded is not None and decoded.get("mavpackettype") == (
                "STATUSTEXT"):  # a ground station's text goes to /log too
            text = str(decoded.get("text", ""))
            self.recorder.log_text(now_us, text, _log_level(int(decoded.get("severity", 6))),
                                   name=f"mavlink {msg.get_srcSystem()}/{msg.get_srcComponent()}")

    def _on_text(self, link_id, severity, text: str) -> None:
        """Every STATUSTEXT the vehicle sends: /log, and the terminal's listeners."""
        now_us = self.vehicle.now_us if hasattr(self, "vehicle") else 0
        if self.recorder is not None:
            self.recorder.log_text(now_us, text, _log_level(int(severity)), name="vehicle")
        for listener in self.text_listeners:
            listener(now_us, int(severity), text)

    def _drain_log_records(self) -> None:
        now_us = self.vehicle.now_us
        while self._log_records:
            level, name, message = self._log_records.popleft()
            if self.recorder is not None:
                self.recorder.log_text(now_us, message, level, name=name)

    def summary(self) -> dict:
        return {
            "sim_time_s": self.vehicle.now_us * 1e-6,
            "overruns": self.pacer.stats.overruns,
            "reanchors": self.pacer.stats.reanchors,
            "max_lag_s": self.pacer.stats.max_lag_s,
            **self.stats,
        }


def _log_level(severity: int) -> str:
    """MAV_SEVERITY -> foxglove.Log level name."""
    if severity <= Severity.ALERT:
        return "fatal"
    if severity <= Severity.ERROR:
        return "error"
    if severity == Severity.WARNING:
        return "warning"
    return "debug" if severity >= Severity.DEBUG else "info"


class _QueueHandler(logging.Handler):
    """Queues the package's log records (WARNING and above) for /log; the loop writes them."""

    def __init__(self, queue: collections.deque) -> None:
        super().__init__(logging.WARNING)
        self._queue = queue

    def emit(self, record: logging.LogRecord) -> None:
        level = "error" if record.levelno >= logging.ERROR else "warning"
        try:
            self._queue.append((level, record.name, record.getMessage()))
        except Exception:  # noqa: BLE001 - logging must never raise into the caller
            self.handleError(record)


_GLOBAL_FRAMES = frozenset({mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                            mav.MAV_FRAME_GLOBAL_INT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                            mav.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                            mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})


def _mission_item_int(item: MissionItem, target: tuple[int, int]) -> mav.MAVLink_message:
    """MISSION_ITEM_INT of a mission item, as a ground station uploads it (1e7 degrees)."""
    scale = 1e7 if item.frame in _GLOBAL_FRAMES else 1.0
    return mav.MAVLink_mission_item_int_message(
        *target, item.seq, item.frame, item.command, int(item.current), int(item.autocontinue),
        item.param1, item.param2, item.param3, item.param4, round(item.x * scale),
        round(item.y * scale), item.z, mav.MAV_MISSION_TYPE_MISSION)
