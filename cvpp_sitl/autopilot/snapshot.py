"""VehicleSnapshot: what the MAVLink endpoint needs to know about the vehicle at one instant.

The runtime builds one per telemetry poll from the plant, controller and executor. Everything is
in the paper's frame and SI units (world ENU z up around home, body FLU, radians); the endpoint
converts to NED/FRD/geodetic through :mod:`cvpp_sitl.model.frames` only. Derived values
(lat/lon/alt, ground speed, climb rate, heading) are computed from the stored fields, never stored
twice.

A snapshot of a diverged simulation may hold NaN or infinities: the telemetry encoders clamp and
sanitise, so a bad state never crashes the link.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cached_property

from cvpp_sitl.model import frames
from cvpp_sitl.model.frames import Home

from .vocabulary import CopterMode, FdiState, LandedState

__all__ = ["VehicleSnapshot", "SensorReport", "Vec3", "Vec4", "EKF_GOOD_FLAGS"]

Vec3 = tuple[float, float, float]
Vec4 = tuple[float, float, float, float]


#: EKF_STATUS_FLAGS of a healthy estimate: attitude, horizontal and vertical velocity, relative
#: and absolute horizontal position, absolute vertical position, predicted positions.
EKF_GOOD_FLAGS = 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512


@dataclass(frozen=True)
class SensorReport:
    """What the raw-sensor telemetry reports (SCALED_IMU, RAW_IMU, SCALED_PRESSURE, VIBRATION,
    EKF_STATUS_REPORT, WIND), from :meth:`cvpp_sitl.autopilot.vehicle.SimVehicle.sensor_report`.

    Body frame FLU, world ENU, SI units: ``accel_flu_m_s2`` the specific force (what an
    accelerometer reads: +g up at rest), ``gyro_flu_rad_s`` the body rates, ``mag_flu_gauss``
    the Earth field in the body, ``pressure_pa``/``temperature_c`` the static air,
    ``vibration_m_s2`` the RMS of the accelerometer's high-frequency part per axis and
    ``clipping`` the samples beyond the accelerometer's range; ``ekf_flags`` are
    EKF_STATUS_FLAGS, the ``ekf_*_ratio`` innovation test ratios (< 0.5 good, > 1 rejected);
    ``wind_enu_m_s`` the wind velocity (where the air moves to).
    """

    accel_flu_m_s2: Vec3 = (0.0, 0.0, 9.80665)
    gyro_flu_rad_s: Vec3 = (0.0, 0.0, 0.0)
    mag_flu_gauss: Vec3 = (0.216, 0.0, -0.424)
    pressure_pa: float = 101325.0
    temperature_c: float = 15.0
    vibration_m_s2: Vec3 = (0.0, 0.0, 0.0)
    clipping: tuple[int, int, int] = (0, 0, 0)
    ekf_flags: int = EKF_GOOD_FLAGS
    ekf_velocity_ratio: float = 0.0
    ekf_pos_horiz_ratio: float = 0.0
    ekf_pos_vert_ratio: float = 0.0
    ekf_compass_ratio: float = 0.0
    wind_enu_m_s: Vec3 = (0.0, 0.0, 0.0)


def _tuple(value, n: int, name: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of {n} numbers, got {value!r}") from None
    if len(out) != n:
        raise ValueError(f"{name} must have {n} elements, got {len(out)}")
    return out


@dataclass(frozen=True)
class VehicleSnapshot:
    """The vehicle at ``now_us`` (simulated time), paper frame, SI units.

    Frames: ``pos_enu_m``/``vel_enu_m_s`` world ENU around ``origin`` (the boot home; None: the
    same as ``home``), ``home`` is the current home (MAV_CMD_DO_SET_HOME moves it), at
    ``home_enu_m`` in that frame; ``euler_rad`` (roll phi,
    pitch theta, yaw psi) with R = Rz(psi) Ry(theta) Rx(phi), body FLU -> ENU;
    ``quat_wxyz`` the same attitude, scalar first; ``body_rates_flu_rad_s`` (p, q, r).
    ``pitch_rad``/``pitch_cmd_rad`` the four propellers' actual and commanded pitch, paper
    numbering; ``pitch_limit_rad`` alpha_sat (maps to PWM 1000..2000 in SERVO_OUTPUT_RAW).
    ``yaw_rate_rad_s``-style quantities are z-up (counter-clockwise positive).
    """

    now_us: int
    home: Home = frames.PX4_DEFAULT_HOME
    home_set: bool = True
    armed: bool = False
    custom_mode: CopterMode = CopterMode.STABILIZE
    failsafe: bool = False  # HEARTBEAT.system_status CRITICAL while True
    landed_state: LandedState = LandedState.ON_GROUND
    pos_enu_m: Vec3 = (0.0, 0.0, 0.0)
    vel_enu_m_s: Vec3 = (0.0, 0.0, 0.0)
    euler_rad: Vec3 = (0.0, 0.0, 0.0)
    quat_wxyz: Vec4 = (1.0, 0.0, 0.0, 0.0)
    body_rates_flu_rad_s: Vec3 = (0.0, 0.0, 0.0)
    pitch_rad: Vec4 = (0.0, 0.0, 0.0, 0.0)
    pitch_cmd_rad: Vec4 = (0.0, 0.0, 0.0, 0.0)
    pitch_limit_rad: float = 0.3142
    omega0_rad_s: float = 0.0
    omega0_target_rad_s: float = 0.0
    stuck_prop: int = 0  # the onboard belief: 0 = healthy law, 1..4 = that propeller stuck
    stuck_angle_rad: float = 0.0  # ... at this angle (the detector's estimate, or the oracle's)
    r_star_rad_s: float = 0.0  # predicted self-spin rate, eq. (14), z up
    c_dagger_rad: float = 0.0  # eq. (22)
    fault_law_active: bool = False
    zero_spin_achievable: bool = False
    omega0_auto: bool = False
    # the onboard fault detector (control/fdi.py); OFF with fault_knowledge "oracle"
    fdi_state: FdiState = FdiState.OFF
    fdi_prop: int = 0  # isolated propeller 1..4, 0 = none
    fdi_angle_rad: float = math.nan  # its estimated stuck angle
    fdi_detect_us: int = -1  # simulated time of the detection, −1 = none
    battery_voltage_v: float = 12.6
    battery_remaining_pct: float | None = 100.0  # None = unknown (no current sensor)
    battery_current_a: float | None = None
    # the battery monitor beyond the above (issue 13); None = unknown
    battery_present: bool = True  # BATT_MONITOR != 0
    battery_consumed_mah: float | None = None
    battery_energy_wh: float | None = None
    battery_time_remaining_s: float | None = None
    battery_level: int = 0  # autopilot.battery.BatteryLevel: 0 ok, 1 low, 2 critical
    # the geofence (issue 13)
    fence_enabled: bool = False
    fence_breached: bool = False
    fence_breach_count: int = 0
    fence_breach_types: int = 0  # autopilot.fence.FenceType of the last breach
    fence_breach_time_us: int = 0
    sensors: SensorReport = SensorReport()
    mission_seq: int = 0  # wire seq of the current item (1..n; 0 = none)
    mission_total: int = 0  # items 1..n on the vehicle (home excluded)
    mission_active: bool = False  # the executor is running the mission (AUTO, armed)
    mission_finished: bool = False
    prearm_ok: bool = True
    gps_ok: bool = True
    throttle_pct: float = 0.0
    time_unix_us: int = 0  # 0 = unknown (no clock in the core); SYSTEM_TIME sends it as is
    # --- sensors, estimate and simulator truth (issue 10) -----------------------------------
    # The fields above are the onboard estimate, as a flight controller reports it; the
    # simulator's truth goes out separately (SIMSTATE, as ArduPilot SITL). None = not available.
    true_pos_enu_m: Vec3 | None = None
    true_euler_rad: Vec3 | None = None
    true_body_rates_flu_rad_s: Vec3 | None = None
    true_accel_flu_m_s2: Vec3 | None = None  # specific force in the body frame [m/s²]
    wind_estimate_enu_m_s: Vec3 | None = None  # the onboard wind estimate (WIND)
    true_wind_enu_m_s: Vec3 | None = None
    imu_gyro_flu_rad_s: Vec3 | None = None  # the latest IMU sample (SCALED_IMU, RAW_IMU)
    imu_accel_flu_m_s2: Vec3 | None = None
    mag_flu_gauss: Vec3 | None = None
    baro_alt_m: float | None = None  # barometric altitude above the boot level
    ekf_aligned: bool = True
    ekf_test_ratios: Vec4 | None = None  # innovation test ratios: velocity, pos_h, pos_v, mag
    ekf_position_std_m: Vec3 | None = None
    ekf_velocity_std_m_s: Vec3 | None = None
    # --- pilot input, home and the frame of body-relative commands (issue 12) -----------------
    origin: Home | None = None  # the ENU frame's origin (None: home)
    home_enu_m: Vec3 = (0.0, 0.0, 0.0)
    rc_channels_pwm: tuple[int, ...] = ()  # channels 1..18 as received (0 = none); () = no RC
    rc_present: bool = False  # pilot input present now
    #: heading of the frame that body-relative commands (BODY_NED setpoints) fly in: the
    #: vehicle's heading, or with yaw lost the ground-fixed pilot frame (None: the heading)
    pilot_frame_yaw_rad: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.now_us, bool) or not isinstance(self.now_us, int) or self.now_us < 0:
            raise ValueError(f"now_us must be a non-negative int, got {self.now_us!r}")
        for name, n in (
            ("pos_enu_m", 3),
            ("vel_enu_m_s", 3),
            ("euler_rad", 3),
            ("body_rates_flu_rad_s", 3),
            ("quat_wxyz", 4),
            ("pitch_rad", 4),
            ("pitch_cmd_rad", 4),
        ):
            object.__setattr__(self, name, _tuple(getattr(self, name), n, name))
        if not isinstance(self.home, Home):
            raise ValueError(f"home must be a frames.Home, got {self.home!r}")
        if self.origin is not None and not isinstance(self.origin, Home):
            raise ValueError(f"origin must be a frames.Home or None, got {self.origin!r}")
        object.__setattr__(self, "home_enu_m", _tuple(self.home_enu_m, 3, "home_enu_m"))
        object.__setattr__(self, "rc_channels_pwm", tuple(int(v) for v in self.rc_channels_pwm))
        if self.stuck_prop not in (0, 1, 2, 3, 4):
            raise ValueError(f"stuck_prop must be 0..4, got {self.stuck_prop!r}")
        object.__setattr__(self, "custom_mode", CopterMode(self.custom_mode))
        object.__setattr__(self, "landed_state", LandedState(self.landed_state))
        object.__setattr__(self, "fdi_state", FdiState(self.fdi_state))
        if self.fdi_prop not in (0, 1, 2, 3, 4):
            raise ValueError(f"fdi_prop must be 0..4, got {self.fdi_prop!r}")

    @classmethod
    def trusted(cls, **values) -> VehicleSnapshot:
        """A snapshot from values already in their final types (vectors as tuples of Python
        floats, ``custom_mode`` a CopterMode, ``landed_state`` a LandedState, ``home`` a Home),
        without the checks of ``__post_init__``: the vehicle builds one per telemetry poll
        (issue 14). Fields not given take their defaults."""
        snap = object.__new__(cls)
        d = snap.__dict__
        d.update(_SNAPSHOT_DEFAULTS)
        d.update(values)
        return snap

    # --- derived quantities (frames does the geodesy) -------------------------------------
    @property
    def frame_origin(self) -> Home:
        """The origin of the ENU frame the positions are in."""
        return self.home if self.origin is None else self.origin

    @property
    def frame_yaw_rad(self) -> float:
        """Heading of the frame body-relative commands fly in (see ``pilot_frame_yaw_rad``)."""
        return self.yaw_rad if self.pilot_frame_yaw_rad is None else self.pilot_frame_yaw_rad

    @cached_property
    def geodetic(self) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_amsl_m) of ``pos_enu_m`` (NaN if not finite)."""
        if not all(math.isfinite(v) for v in self.pos_enu_m):
            return (math.nan, math.nan, math.nan)
        return frames.enu_to_geodetic(self.frame_origin, self.pos_enu_m)

    @property
    def lat_deg(self) -> float:
        return self.geodetic[0]

    @property
    def lon_deg(self) -> float:
        return self.geodetic[1]

    @property
    def alt_amsl_m(self) -> float:
        return self.geodetic[2]

    @property
    def alt_rel_m(self) -> float:
        """Altitude above home [m] (the geodetic altitude minus home's)."""
        return self.geodetic[2] - self.home.alt_amsl_m

    @property
    def groundspeed_m_s(self) -> float:
        return math.hypot(self.vel_enu_m_s[0], self.vel_enu_m_s[1])

    @property
    def climb_rate_m_s(self) -> float:
        """Vertical speed, up positive [m/s]."""
        return self.vel_enu_m_s[2]

    @property
    def on_ground(self) -> bool:
        return self.landed_state == LandedState.ON_GROUND

    @property
    def yaw_rad(self) -> float:
        """The paper's yaw psi [rad]."""
        return self.euler_rad[2]


#: field -> default of VehicleSnapshot (every field has one but ``now_us``)
_SNAPSHOT_DEFAULTS = {f.name: f.default for f in dataclasses.fields(VehicleSnapshot)
                      if f.default is not dataclasses.MISSING}
