"""Vehicle, fault and simulation parameters as frozen dataclasses (Table 1 is the default vehicle).

Every field carries its unit in its name. Derived quantities (b1..b4 of eq. (5)) are computed
from the fields, never stored twice. Values are validated once, in ``__post_init__``; a
``ValueError`` names the field and the allowed range. Nothing here reads files or the clock,
except :func:`load_toml`, which reads the file it is given.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path


def _check_finite(obj: object) -> None:
    for f in fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{f.name} must be a finite number, got {value!r}")


def _check_positive(obj: object, *names: str) -> None:
    for name in names:
        if not getattr(obj, name) > 0.0:
            raise ValueError(f"{name} must be > 0, got {getattr(obj, name)!r}")


@dataclass(frozen=True)
class VehicleParams:
    """The CVPP quadcopter: Table 1 of the paper, plus the few things a SITL needs beyond it."""

    mass_kg: float = 1.0
    gravity_m_s2: float = 10.0
    inertia_x_kg_m2: float = 0.125
    inertia_y_kg_m2: float = 0.125
    inertia_z_kg_m2: float = 0.25
    arm_length_m: float = 1.0  # l: half the diagonal wheelbase
    k1_force: float = 2.86e-5  # f = k1 ω² α  [N / (rad/s)² / rad]
    k2_torque: float = 1e-8  # τ = k2 ω² + k3 ω² α² + k4 ω α, eq. (4)
    k3_torque: float = 6.56e-7
    k4_torque: float = 2.29e-5
    pitch_limit_rad: float = 0.3142  # α_sat
    pitch_rate_limit_rad_s: float = 11.62  # d_α
    omega_max_rad_s: float = 1047.19  # ω_max
    omega_rate_limit_rad_s2: float = 6047.0  # d_ω
    drag_linear_n_s2_m2: float = 0.01  # k_β (Table 1 writes N·s/m; the law is quadratic, eq. (1))
    drag_rotational_n_m_s2: float = 0.05  # k_γ
    # Beyond Table 1:
    servo_cutoff_hz: float = 10.0  # first-order pitch-servo lag of the paper's §5; 0 = ideal servo
    ground_friction: float = 0.6  # Coulomb friction coefficient of the landing gear on the ground
    # Crashes (ArduCopter-like limits, docs/design.md "Ground contact and crashes"): touching
    # down faster than this vertically (2x ArduCopter's WPNAV_SPEED_DN of 1.5 m/s; LAND_SPEED is
    # 0.5 m/s) ...
    crash_speed_m_s: float = 3.0
    # ... or horizontally (a skid faster than this catches a foot and flips the vehicle) ...
    crash_horizontal_speed_m_s: float = 2.0
    # ... or tilted more than this (30°: ArduCopter's default ANGLE_MAX, and the attitude error
    # its crash check disarms on) is a crash.
    crash_tilt_rad: float = 0.5236
    # The yaw row of eq. (2) (paper-notes item 2): False (default) Iz·ṙ = u4 + ..., u4 the torque
    # [N·m] of eq. (3); True the paper's printed l·u4 (an extra metre), for reproducing it.
    yaw_moment_paper_form: bool = False

    def __post_init__(self) -> None:
        _check_finite(self)
        _check_positive(
            self, "mass_kg", "gravity_m_s2", "inertia_x_kg_m2", "inertia_y_kg_m2",
            "inertia_z_kg_m2", "arm_length_m", "k1_force", "pitch_limit_rad",
            "pitch_rate_limit_rad_s", "omega_max_rad_s", "omega_rate_limit_rad_s2",
            "crash_speed_m_s", "crash_horizontal_speed_m_s", "crash_tilt_rad",
        )
        for name in ("k2_torque", "k3_torque", "k4_torque", "drag_linear_n_s2_m2",
                     "drag_rotational_n_m_s2", "servo_cutoff_hz", "ground_friction"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.pitch_limit_rad >= math.pi / 2:
            raise ValueError(f"pitch_limit_rad must be < pi/2, got {self.pitch_limit_rad!r}")
        if not isinstance(self.yaw_moment_paper_form, bool):
            raise ValueError(f"yaw_moment_paper_form must be true or false, got "
                             f"{self.yaw_moment_paper_form!r}")

    @property
    def yaw_moment_factor(self) -> float:
        """What multiplies u4 [N·m] in the yaw balance: 1, or l [m] in the paper's printed form."""
        return self.arm_length_m if self.yaw_moment_paper_form else 1.0

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2

    def b1(self, omega0_rad_s: float) -> float:
        """b1 = k1 ω0², thrust per radian of pitch [N/rad], eq. (5)."""
        return self.k1_force * omega0_rad_s**2

    def b2(self, omega0_rad_s: float) -> float:
        return self.k2_torque * omega0_rad_s**2

    def b3(self, omega0_rad_s: float) -> float:
        return self.k3_torque * omega0_rad_s**2

    def b4(self, omega0_rad_s: float) -> float:
        return self.k4_torque * omega0_rad_s

    def hover_pitch_rad(self, omega0_rad_s: float) -> float:
        """Collective pitch at which four healthy propellers carry the weight."""
        return self.weight_n / (4.0 * self.b1(omega0_rad_s))


#: The fault kinds of a pitch servo (``FaultSpec.kind``); see :class:`FaultSpec`.
FAULT_KINDS = ("jam", "jam-at", "runaway", "intermittent")


@dataclass(frozen=True)
class FaultSpec:
    """One propeller's pitch servo stops following its command, from the moment it is injected.

    ``prop`` is 1..4 (the paper's numbering, "plus" layout). ``kind`` says what the servo does:

    * ``"jam"``: it freezes where it is (``angle_rad`` None when injected; the plant fills in
      the angle it froze at);
    * ``"jam-at"``: it slews at its rate limit d_α to ``angle_rad`` (required) and stays there,
      whatever the command: the stuck pitch c of the paper, reached without teleporting;
    * ``"runaway"``: it drives at d_α to ``angle_rad`` and stays; ``None`` is a hard-over to the
      positive end stop +α_sat (the plant fills it in);
    * ``"intermittent"``: it freezes where it is, frees again (follows its command), freezes
      again wherever it is then, and so on: stuck during the intervals of ``schedule_s``
      (seconds after the injection, half-open [start, end)), or, when that is None, for
      exponentially distributed durations of mean ``stuck_mean_s`` stuck and ``free_mean_s``
      free, drawn from ``seed``, starting stuck.

    ``kind`` None is inferred: ``"jam-at"`` with an angle, ``"jam"`` without (what a stuck
    fault meant before kinds existed: ``FaultSpec(1, 0.18)`` is propeller 1 stuck at 0.18 rad).
    """

    prop: int
    angle_rad: float | None = None
    kind: str | None = None
    schedule_s: tuple[tuple[float, float], ...] | None = None
    stuck_mean_s: float = 1.0
    free_mean_s: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.prop, int) or isinstance(self.prop, bool) or not 1 <= self.prop <= 4:
            raise ValueError(f"stuck propeller must be 1, 2, 3 or 4, got {self.prop!r}")
        if self.angle_rad is not None and not math.isfinite(self.angle_rad):
            raise ValueError(f"stuck angle must be a finite number, got {self.angle_rad!r}")
        kind = self.kind
        if kind is None:
            kind = "jam" if self.angle_rad is None else "jam-at"
            object.__setattr__(self, "kind", kind)
        if kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {', '.join(FAULT_KINDS)}, got {kind!r}")
        if kind == "jam-at" and self.angle_rad is None:
            raise ValueError("a jam-at fault needs its angle (the pitch the servo jams at)")
        for name in ("stuck_mean_s", "free_mean_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if self.schedule_s is not None:
            intervals = tuple((float(a), float(b)) for a, b in self.schedule_s)
            last = -math.inf
            for a, b in intervals:
                if not (math.isfinite(a) and math.isfinite(b) and last <= a < b and a >= 0.0):
                    raise ValueError(
                        "schedule_s must be increasing, non-overlapping [start, end) intervals "
                        f"of seconds >= 0 after the injection, got {self.schedule_s!r}")
                last = b
            object.__setattr__(self, "schedule_s", intervals)

    def check_angle(self, vehicle: VehicleParams) -> None:
        """Raise ValueError unless the stuck angle lies within ±α_sat."""
        lim = vehicle.pitch_limit_rad
        if self.angle_rad is not None and not -lim <= self.angle_rad <= lim:
            raise ValueError(
                f"stuck angle must lie within ±{lim:g} rad (the pitch limit α_sat), "
                f"got {self.angle_rad:g}"
            )

    def as_dict(self) -> dict:
        """JSON-ready: prop, angle_rad and kind (and the schedule of an intermittent fault)."""
        d = {"prop": self.prop, "angle_rad": self.angle_rad, "kind": self.kind}
        if self.kind == "intermittent":
            d.update(schedule_s=None if self.schedule_s is None else [list(i) for i in
                                                                       self.schedule_s],
                     stuck_mean_s=self.stuck_mean_s, free_mean_s=self.free_mean_s,
                     seed=self.seed)
        return d

    def stuck_intervals_us(self, onset_us: int):
        """The stuck intervals [start_us, end_us) of an intermittent fault injected at
        ``onset_us``, as a generator (endless for a seeded schedule). Other kinds: one interval
        from the onset on."""
        if self.kind != "intermittent":
            yield onset_us, 2**62
            return
        if self.schedule_s is not None:
            for a, b in self.schedule_s:
                yield onset_us + round(a * 1e6), onset_us + round(b * 1e6)
            return
        import numpy as np  # the seeded schedule only

        rng = np.random.default_rng(self.seed)
        t = onset_us
        while True:
            end = t + max(1, round(rng.exponential(self.stuck_mean_s) * 1e6))
            yield t, end
            t = end + max(1, round(rng.exponential(self.free_mean_s) * 1e6))


@dataclass(frozen=True)
class NoiseParams:
    """Measurement noise on the state the controller sees (paper-notes item 6).

    The paper's "20 dB SNR on all states" is made numeric as follows: each state channel gets
    white Gaussian noise of standard deviation ``σ = A · 10^(−snr_db/20)``, where A is the
    reference RMS amplitude of that channel's signal, a documented constant per state group
    (below). At 20 dB, σ = A/10: 0.1 m on position, 0.1 m/s on velocity, 0.01 rad on attitude
    angles, 0.02 rad/s on body rates. ``snr_db = inf`` (the default) turns noise off.
    """

    snr_db: float = math.inf
    position_ref_rms_m: float = 1.0
    velocity_ref_rms_m_s: float = 1.0
    angle_ref_rms_rad: float = 0.1
    rate_ref_rms_rad_s: float = 0.2

    def __post_init__(self) -> None:
        if math.isnan(self.snr_db) or self.snr_db <= -60.0:
            raise ValueError(f"snr_db must be a number above -60 dB or inf, got {self.snr_db!r}")
        for f in fields(self):
            if f.name != "snr_db":
                v = getattr(self, f.name)
                if not (math.isfinite(v) and v >= 0.0):
                    raise ValueError(f"{f.name} must be a finite number >= 0, got {v!r}")

    @property
    def enabled(self) -> bool:
        return math.isfinite(self.snr_db)

    @property
    def scale(self) -> float:
        """10^(−SNR/20): the ratio of noise std to the reference amplitude (0 when off)."""
        return 0.0 if not self.enabled else 10.0 ** (-self.snr_db / 20.0)

    def sigma(self) -> dict[str, float]:
        """The noise standard deviation per state group (printed with every noisy result)."""
        sc = self.scale
        return {
            "pos_m": self.position_ref_rms_m * sc,
            "vel_m_s": self.velocity_ref_rms_m_s * sc,
            "angle_rad": self.angle_ref_rms_rad * sc,
            "rate_rad_s": self.rate_ref_rms_rad_s * sc,
        }


#: MIL-F-8785C low-altitude turbulence intensities: the wind speed at 20 ft, W20 [m/s]
#: (light 15 kt, moderate 30 kt, severe 45 kt).
TURBULENCE_W20_M_S = {"light": 7.717, "moderate": 15.433, "severe": 23.150}


@dataclass(frozen=True)
class ActuatorSensorParams:
    """What the flight controller measures of its actuators (``model/sensors.py``).

    The central motor's ESC reports its shaft load torque (the sum of the four propellers' drag
    torques of eq. (4); real ESCs report current, which is proportional to it); pitch servos
    report their position only if the vehicle has servos with feedback (``servo_feedback``, off
    by default: hobby servos do not). The noise figures apply when measurement noise is on
    (``NoiseParams.enabled``); with noise off these sensors are exact too.
    """

    motor_load_std_n_m: float = 5e-4  # 1σ of the load torque reading [N·m] (~1 % of hover load)
    servo_feedback: bool = False
    servo_feedback_std_rad: float = 0.002  # 1σ of a servo position reading [rad] (0.11°)

    def __post_init__(self) -> None:
        for name in ("motor_load_std_n_m", "servo_feedback_std_rad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not isinstance(self.servo_feedback, bool):
            raise ValueError(f"servo_feedback must be True or False, got {self.servo_feedback!r}")


@dataclass(frozen=True)
class WindParams:
    """The wind at the vehicle, z-up world (``model/disturbance.py`` says how each part is made).

    Mean wind; Dryden turbulence (MIL-F-8785C low-altitude form: intensity from W20, the wind
    speed at 20 ft, and the vehicle's altitude); discrete 1-cosine gusts along the mean wind;
    and the older Gauss-Markov gusts per world axis.
    """

    mean_east_m_s: float = 0.0  # world x
    mean_north_m_s: float = 0.0  # world y
    mean_up_m_s: float = 0.0  # world z
    gust_std_m_s: float = 0.0  # Gauss-Markov gusts per axis: σ ...
    gust_time_constant_s: float = 2.0  # ... and correlation time
    turbulence_w20_m_s: float = 0.0  # Dryden intensity (TURBULENCE_W20_M_S); 0 = none
    discrete_gust_m_s: float = 0.0  # 1-cosine gust peak speed along the mean wind; 0 = none
    discrete_gust_s: float = 2.0  # its duration (0 → peak → 0)
    discrete_gust_start_s: float = 10.0  # the first one starts at this simulated time
    discrete_gust_period_s: float = 0.0  # and repeats every this long (0 = once)

    def __post_init__(self) -> None:
        _check_finite(self)
        for name in ("gust_std_m_s", "turbulence_w20_m_s", "discrete_gust_start_s",
                     "discrete_gust_period_s"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        _check_positive(self, "gust_time_constant_s", "discrete_gust_s")
        if 0.0 < self.discrete_gust_period_s < self.discrete_gust_s:
            raise ValueError("discrete_gust_period_s must be 0 (once) or at least "
                             "discrete_gust_s")

    @property
    def mean_enu_m_s(self) -> tuple[float, float, float]:
        return (self.mean_east_m_s, self.mean_north_m_s, self.mean_up_m_s)

    @property
    def enabled(self) -> bool:
        return (self.gust_std_m_s > 0.0 or self.turbulence_w20_m_s > 0.0
                or self.discrete_gust_m_s != 0.0 or any(v != 0.0 for v in self.mean_enu_m_s))


@dataclass(frozen=True)
class SimParams:
    """Simulation settings: rates as integer dividers of the physics rate, ground, realism."""

    physics_hz: int = 1000
    control_hz: int = 500
    ground_enabled: bool = True
    noise: NoiseParams = field(default_factory=NoiseParams)
    wind: WindParams = field(default_factory=WindParams)
    actuator_sensors: ActuatorSensorParams = field(default_factory=ActuatorSensorParams)

    def __post_init__(self) -> None:
        hz = self.physics_hz
        if not isinstance(hz, int) or hz <= 0 or 1_000_000 % hz:
            raise ValueError(
                f"physics_hz must be a positive integer dividing 1000000, got {self.physics_hz!r}"
            )
        ctl = self.control_hz
        if not isinstance(ctl, int) or ctl <= 0 or self.physics_hz % ctl:
            raise ValueError(
                f"control_hz must be a positive integer dividing physics_hz={self.physics_hz}, "
                f"got {self.control_hz!r}"
            )

    @property
    def dt_us(self) -> int:
        return 1_000_000 // self.physics_hz

    @property
    def dt_s(self) -> float:
        return self.dt_us * 1e-6

    @property
    def control_divider(self) -> int:
        return self.physics_hz // self.control_hz


@dataclass(frozen=True)
class ModelMismatch:
    """The plant's parameters as factors of the nominal ones the onboard side keeps (1 = same).

    Only the simulated vehicle changes: the estimator, the controller and its synthesis keep the
    nominal :class:`VehicleParams` (a real vehicle differs from its model).
    """

    mass: float = 1.0
    inertia_x: float = 1.0
    inertia_y: float = 1.0
    inertia_z: float = 1.0
    k1: float = 1.0
    k2: float = 1.0
    k3: float = 1.0
    k4: float = 1.0
    servo_cutoff: float = 1.0

    _FIELDS = {"mass": "mass_kg", "inertia_x": "inertia_x_kg_m2", "inertia_y": "inertia_y_kg_m2",
               "inertia_z": "inertia_z_kg_m2", "k1": "k1_force", "k2": "k2_torque",
               "k3": "k3_torque", "k4": "k4_torque", "servo_cutoff": "servo_cutoff_hz"}

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"mismatch factor {f.name} must be a finite number > 0, "
                                 f"got {v!r}")

    @property
    def is_nominal(self) -> bool:
        return all(getattr(self, f.name) == 1.0 for f in fields(self))

    def apply(self, vehicle: VehicleParams) -> VehicleParams:
        """The perturbed plant."""
        return replace(vehicle, **{field_name: getattr(vehicle, field_name) * getattr(self, name)
                                   for name, field_name in self._FIELDS.items()})


def replace(obj, **changes):
    """dataclasses.replace, re-validated (frozen dataclasses validate in __post_init__)."""
    return dataclasses.replace(obj, **changes)


def load_toml(path: str | Path) -> VehicleParams:
    """Read a vehicle override file: a ``[vehicle]`` table of VehicleParams fields.

    Unknown keys are an error, so a typo cannot silently fall back to a default.
    """
    data = tomllib.loads(Path(path).read_text())
    unknown_tables = set(data) - {"vehicle"}
    if unknown_tables:
        raise ValueError(f"{path}: unknown table(s) {sorted(unknown_tables)}; expected [vehicle]")
    table = data.get("vehicle", {})
    names = {f.name for f in fields(VehicleParams)}
    unknown = set(table) - names
    if unknown:
        raise ValueError(f"{path}: unknown vehicle key(s) {sorted(unknown)}")
    bools = {f.name for f in fields(VehicleParams) if f.type in ("bool", bool)}
    for k in bools & set(table):
        if not isinstance(table[k], bool):
            raise ValueError(f"{path}: vehicle key {k} must be true or false")
    return VehicleParams(**{k: (v if k in bools else float(v)) for k, v in table.items()})
