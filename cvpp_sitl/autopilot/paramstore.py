"""The vehicle's MAVLink parameters: a table of definitions (data) and a validated store.

:data:`PARAM_TABLE` is the complete list, in the index order clients see over the parameter
protocol. Each entry names its MAVLink type (``REAL32`` or ``INT32``), default, inclusive range,
unit and meaning; entries marked ``reboot_required`` (the vehicle's physical parameters of Table 1,
the control rate, the system id) only take effect when the vehicle is rebuilt: their
descriptions say so.

:class:`ParamStore` holds the current values: REAL32 values as Python floats (exact doubles; the
wire carries float32, and a float32 that rounds to the stored value counts as "unchanged"), INT32
values as Python ints. :meth:`ParamStore.set` refuses non-finite, out-of-range, non-integer (for
INT32) and unknown values with a :class:`ParamError` whose message is a sentence a user can act
on. Every accepted change is queued as ``(name, value)``; the runtime drains the queue with
:meth:`ParamStore.drain_changes` and applies what it can.

Persistence, as ArduPilot's (every accepted PARAM_SET is stored, as SITL stores it in
``eeprom.bin``; QGroundControl never sends MAV_CMD_PREFLIGHT_STORAGE to an ArduPilot vehicle and
MAVProxy's ``param save`` writes a local file only): :class:`ParamFile` is a plain text file,
one ``NAME VALUE`` (or ``NAME,VALUE``) per line with ``#`` comments, the format MAVProxy's
``param load`` reads. It is kept as the user wrote it: a change rewrites the value on its own
line (or appends a line) and leaves every comment, every other line and their order alone;
values the command line set for one run are never written into it. Every write is atomic and
durable (:func:`atomic_write_text`: a temporary file in the same folder, ``fsync``, ``rename``,
``fsync`` of the folder), keeps the file's mode and writes through a symlink to its target.
:func:`default_params_path` names the default file of each vehicle instance in the working
directory. :meth:`ParamStore.save` writes a whole store the same way (a snapshot, for tools).
Unknown names and invalid values in a file are an error naming the file and line.

Conventions chosen here (documented per entry too):

- ``SIM_NOISE_SNR`` is the paper's measurement-noise SNR in dB; 0 turns noise off (the physics
  default), any value in (0, 120] turns it on.
- ``SIM_STUCK_KIND`` says how the SIM_STUCK_PROP servo fails (the fault kinds of
  ``FaultSpec``); ``FDI_MODE`` chooses what the onboard side knows of it (0 detect, the
  default; 1 oracle, the paper's assumption).
- ``SIM_OMEGA0`` is the fixed ω0 (the paper's assumption); 0 means ``auto``: after a fault the
  controller retunes ω0 toward the least spin, zero when c ≥ c† (eq. (20), paper-notes item 7).
- ``SIM_WIND_DIR`` is in degrees, the direction the wind blows FROM, clockwise from North
  (ArduPilot's convention, what a MAVProxy user expects); the runtime converts it once.
- Speeds, altitudes and radii of the WPNAV/LAND/RTL family are in ArduPilot's cm and cm/s, as
  MAVProxy and QGroundControl display them; convert with the ``cm_to_m`` helper below.
"""

from __future__ import annotations

import math
import os
import stat
import struct
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, fields
from enum import IntEnum
from pathlib import Path

from cvpp_sitl.model.params import VehicleParams

from .vocabulary import CopterMode

__all__ = [
    "ParamType",
    "ParamDef",
    "ParamError",
    "ParamStore",
    "PARAM_TABLE",
    "VEHICLE_PARAM_FIELDS",
    "MAX_NAME_LEN",
    "vehicle_params",
    "float32",
    "cm_to_m",
    "FLOAT32_MAX",
    "MIN_SPEEDUP",
    "MAX_SPEEDUP",
    "check_speedup",
    "ParamFile",
    "atomic_write_text",
    "default_params_path",
    "format_value",
    "QGC_PARAMS",
]

MAX_NAME_LEN = 16  # PARAM_VALUE.param_id is char[16]
FLOAT32_MAX = 3.4028234663852886e38  # the largest finite IEEE single: what PARAM_VALUE can carry

#: The smallest non-zero SIM_SPEEDUP: one control period at the slowest control rate (50 Hz,
#: 20 ms) then lasts 1 s of wall time, the heartbeat period, so pacing never waits longer than
#: a heartbeat period for one step (0 keeps its meaning: as fast as possible).
MIN_SPEEDUP = 0.02
MAX_SPEEDUP = 1000.0


class ParamType(IntEnum):
    """The two MAV_PARAM_TYPE values this vehicle uses."""

    INT32 = 6  # MAV_PARAM_TYPE_INT32
    REAL32 = 9  # MAV_PARAM_TYPE_REAL32


def float32(value: float) -> float:
    """Round a Python float to the nearest IEEE single (what a PARAM_VALUE carries).

    Values beyond the float32 range (``|value| > FLOAT32_MAX``) become +-inf, never an error.
    """
    if abs(value) > FLOAT32_MAX:
        return math.copysign(math.inf, value) if not math.isnan(value) else value
    return struct.unpack("<f", struct.pack("<f", value))[0]


@dataclass(frozen=True)
class ParamDef:
    """One parameter: MAVLink name, type, default, inclusive range, unit and meaning."""

    name: str
    type: ParamType
    default: float
    min: float
    max: float
    unit: str
    description: str
    reboot_required: bool = False
    choices: tuple[int, ...] | None = None  # INT32 only: the allowed values, if not a range
    #: REAL32 only: values in (0, min_nonzero) are refused (0 keeps a meaning of its own)
    min_nonzero: float | None = None
    # Ground-station metadata (QGroundControl's parameter JSON, ArduPilot's apm.pdef.xml):
    # labels of enumerated values and of bitmask bits. Documentation only; ``choices``
    # restricts.
    values: tuple[tuple[int, str], ...] = ()  # (value, label)
    bitmask: tuple[tuple[int, str], ...] = ()  # (bit index, label)

    def __post_init__(self) -> None:
        if not (1 <= len(self.name) <= MAX_NAME_LEN) or not self.name.isascii():
            raise ValueError(f"parameter name {self.name!r} must be 1..{MAX_NAME_LEN} ASCII chars")
        if self.name != self.name.upper() or " " in self.name:
            raise ValueError(f"parameter name {self.name!r} must be upper case without spaces")
        for key in ("default", "min", "max"):
            if not math.isfinite(getattr(self, key)):
                raise ValueError(f"{self.name}: {key} must be finite")
        if not self.min <= self.default <= self.max:
            raise ValueError(
                f"{self.name}: default {self.default} outside [{self.min}, {self.max}]"
            )
        if self.type is ParamType.INT32:
            for key in ("default", "min", "max"):
                value = getattr(self, key)
                if value != int(value) or not -(2**31) <= value < 2**31:
                    raise ValueError(f"{self.name}: INT32 {key} must be an int32, got {value}")
            if self.choices is not None and int(self.default) not in self.choices:
                raise ValueError(f"{self.name}: default {self.default} not in {self.choices}")
        elif self.choices is not None:
            raise ValueError(f"{self.name}: choices are for INT32 parameters only")
        if self.min_nonzero is not None and not (
            self.type is ParamType.REAL32 and self.min == 0.0 < self.min_nonzero <= self.max
        ):
            raise ValueError(f"{self.name}: min_nonzero needs a REAL32 range starting at 0")
        if self.type is ParamType.REAL32 and max(abs(self.min), abs(self.max)) > FLOAT32_MAX:
            raise ValueError(f"{self.name}: the range must fit a float32")
        if (self.values or self.bitmask) and self.type is not ParamType.INT32:
            raise ValueError(f"{self.name}: value labels and bitmasks are for INT32 parameters")
        for bit, _label in self.bitmask:
            if not 0 <= bit < 31 or self.max < (1 << bit):
                raise ValueError(f"{self.name}: bit {bit} is outside the range {self.max:g}")

    @property
    def fixed(self) -> bool:
        """True for a parameter the vehicle has only one value for (min == max)."""
        return self.min == self.max

    def full_description(self) -> str:
        text = self.description
        if self.reboot_required:
            text += " (reboot required)"
        return text


class ParamError(ValueError):
    """A parameter value or name was refused; the message says why in one sentence."""


_D = VehicleParams()  # Table 1: the defaults of the VEH_* parameters come from here, not copies

# (parameter name, VehicleParams field): the vehicle parameters that map 1:1 onto Table 1.
VEHICLE_PARAM_FIELDS: tuple[tuple[str, str], ...] = (
    ("VEH_MASS", "mass_kg"),
    ("VEH_GRAVITY", "gravity_m_s2"),
    ("VEH_IXX", "inertia_x_kg_m2"),
    ("VEH_IYY", "inertia_y_kg_m2"),
    ("VEH_IZZ", "inertia_z_kg_m2"),
    ("VEH_ARM_LEN", "arm_length_m"),
    ("VEH_K1", "k1_force"),
    ("VEH_K2", "k2_torque"),
    ("VEH_K3", "k3_torque"),
    ("VEH_K4", "k4_torque"),
    ("VEH_PITCH_LIM", "pitch_limit_rad"),
    ("VEH_PITCH_RATE", "pitch_rate_limit_rad_s"),
    ("VEH_OMEGA_MAX", "omega_max_rad_s"),
    ("VEH_OMEGA_RATE", "omega_rate_limit_rad_s2"),
    ("VEH_DRAG_LIN", "drag_linear_n_s2_m2"),
    ("VEH_DRAG_ROT", "drag_rotational_n_m_s2"),
    ("SIM_SERVO_HZ", "servo_cutoff_hz"),
    ("VEH_GND_FRIC", "ground_friction"),
)

_R, _I = ParamType.REAL32, ParamType.INT32

# ArduCopter's flight-mode numbers (FLTMODE1..6, THROW_NEXTMODE); autopilot.vocabulary owns them.
_MODE_NUMBERS = (0, 1, 2, 3, 4, 5, 6, 7, 9, 11, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24,
                 25, 26, 27, 28)
_MODE_LABELS = tuple((int(m), m.name) for m in CopterMode)
_RC_DEFAULT_DZ = {1: 20, 2: 20, 3: 30, 4: 20}  # ArduCopter's default dead zones
_SWITCH_BITS = tuple((i, f"Flight mode {i + 1}") for i in range(6))


def _rc_channel_params(n: int) -> tuple[ParamDef, ...]:
    return (
        ParamDef(f"RC{n}_MIN", _I, 1100, 800, 2200, "PWM", f"RC channel {n} minimum PWM"),
        ParamDef(f"RC{n}_MAX", _I, 1900, 800, 2200, "PWM", f"RC channel {n} maximum PWM"),
        ParamDef(f"RC{n}_TRIM", _I, 1500, 800, 2200, "PWM",
                 f"RC channel {n} trim (centre) PWM"),
        ParamDef(f"RC{n}_REVERSED", _I, 0, 0, 1, "", f"RC channel {n} reversed: 1 = yes"),
        ParamDef(f"RC{n}_DZ", _I, _RC_DEFAULT_DZ.get(n, 0), 0, 200, "PWM",
                 f"RC channel {n} dead zone around the trim (throttle: above the minimum)"),
        ParamDef(f"RC{n}_OPTION", _I, 0, 0, 0, "",
                 f"Fixed: RC channel {n} auxiliary function; none here (the flight-mode "
                 "switch is FLTMODE_CH, simple mode SIMPLE / SUPER_SIMPLE)",
                 values=((0, "Do Nothing"),)),
    )


PILOT_PARAMS: tuple[ParamDef, ...] = (
    ParamDef("FS_THR_ENABLE", _I, 1, 0, 7, "",
             "Radio failsafe when pilot input that was present stops or its throttle falls "
             "below FS_THR_VALUE (landed: disarm; FS_OPTIONS may continue): 0 off, 1 RTL, 2 "
             "continue AUTO else RTL, 3 LAND, 4 SMART_RTL else RTL, 5 SMART_RTL else LAND, 6 "
             "RTL, 7 BRAKE else LAND"),
    ParamDef("FS_THR_VALUE", _I, 975, 910, 1100, "PWM",
             "Throttle PWM below which the radio failsafe triggers"),
    ParamDef("RC_OVERRIDE_TIME", _R, 3.0, -1.0, 120.0, "s",
             "How long an RC override (RC_CHANNELS_OVERRIDE, MANUAL_CONTROL) holds a channel; "
             "-1 never expires, 0 ignores overrides"),
    ParamDef("RC_FS_TIMEOUT", _R, 1.0, 0.5, 10.0, "s",
             "Pilot input counts as lost after this long without an RC frame"),
    ParamDef("RCMAP_ROLL", _I, 1, 1, 16, "", "RC channel of the roll stick"),
    ParamDef("RCMAP_PITCH", _I, 2, 1, 16, "", "RC channel of the pitch stick"),
    ParamDef("RCMAP_THROTTLE", _I, 3, 1, 16, "", "RC channel of the throttle stick"),
    ParamDef("RCMAP_YAW", _I, 4, 1, 16, "", "RC channel of the yaw stick"),
    *(d for n in range(1, 17) for d in _rc_channel_params(n)),
    ParamDef("FLTMODE_CH", _I, 5, 0, 16, "",
             "RC channel of the flight-mode switch; 0 = none"),
    *(ParamDef(f"FLTMODE{i}", _I, 0, 0, 28, "",
               f"Flight mode of switch position {i} (ArduCopter mode number)",
               choices=_MODE_NUMBERS, values=_MODE_LABELS) for i in range(1, 7)),
    ParamDef("SIMPLE", _I, 0, 0, 63, "",
             "Simple mode per flight-mode switch position (bit 0 = position 1): the sticks fly "
             "in the frame of the heading at arming", bitmask=_SWITCH_BITS),
    ParamDef("SUPER_SIMPLE", _I, 0, 0, 63, "",
             "Super simple mode per switch position (wins over SIMPLE): forward stick flies "
             "away from home (from 10 m out; the heading at arming nearer)",
             bitmask=_SWITCH_BITS),
    ParamDef("ANGLE_MAX", _I, 3000, 1000, 8000, "cdeg",
             "Largest lean angle of the stick modes (the controller holds 57 deg at most)"),
    ParamDef("PILOT_Y_RATE", _R, 202.5, 1.0, 360.0, "deg/s",
             "Yaw rate at full yaw stick (limited to the controller's 17 deg/s heading slew)"),
    ParamDef("PILOT_SPEED_UP", _I, 250, 50, 500, "cm/s",
             "Climb rate at full throttle in ALT_HOLD, LOITER, POSHOLD (the controller "
             "climbs at 150 cm/s at most)"),
    ParamDef("PILOT_SPEED_DN", _I, 0, 0, 500, "cm/s",
             "Descent rate at zero throttle in those modes; 0 = PILOT_SPEED_UP"),
    ParamDef("THR_DZ", _I, 100, 0, 300, "",
             "Dead band of the throttle around mid stick (of 1000) in the climb-rate modes"),
    ParamDef("LOIT_SPEED", _R, 1250.0, 20.0, 3500.0, "cm/s",
             "LOITER speed at full stick (the controller flies 300 cm/s at most)"),
    ParamDef("LOIT_ACC_MAX", _R, 500.0, 100.0, 981.0, "cm/s/s",
             "LOITER acceleration toward the stick's speed (the controller's 150 at most)"),
    ParamDef("LOIT_BRK_ACCEL", _R, 250.0, 25.0, 250.0, "cm/s/s",
             "LOITER braking deceleration once the sticks are released"),
    ParamDef("LOIT_BRK_DELAY", _R, 1.0, 0.0, 2.0, "s",
             "LOITER delay after the sticks are released before braking at LOIT_BRK_ACCEL"),
    ParamDef("PHLD_BRAKE_RATE", _I, 8, 4, 12, "deg/s",
             "POSHOLD: rate at which the brake lean builds up (and its gain)"),
    ParamDef("PHLD_BRAKE_ANGLE", _I, 3000, 2000, 4500, "cdeg", "POSHOLD: largest brake lean"),
    ParamDef("ACRO_RP_RATE", _R, 360.0, 1.0, 1080.0, "deg/s",
             "ACRO and SPORT lean rate at full roll / pitch stick"),
    ParamDef("ACRO_Y_RATE", _R, 202.5, 1.0, 360.0, "deg/s",
             "ACRO and SPORT yaw rate at full yaw stick (limited as PILOT_Y_RATE)"),
    ParamDef("ACRO_TRAINER", _I, 2, 0, 2, "",
             "ACRO trainer: 0 off, 1 levels the vehicle, 2 levels and limits it to ANGLE_MAX"),
    ParamDef("ACRO_BAL_ROLL", _R, 1.0, 0.0, 3.0, "1/s", "ACRO trainer's levelling rate, roll"),
    ParamDef("ACRO_BAL_PITCH", _R, 1.0, 0.0, 3.0, "1/s", "ACRO trainer's levelling rate, pitch"),
    ParamDef("CIRCLE_RADIUS", _R, 1000.0, 0.0, 200000.0, "cm",
             "CIRCLE radius; 0 turns in place"),
    ParamDef("CIRCLE_RATE", _R, 20.0, -90.0, 90.0, "deg/s",
             "CIRCLE rate, positive clockwise (limited by WPNAV_SPEED and the controller's "
             "acceleration)"),
    ParamDef("CIRCLE_OPTIONS", _I, 1, 0, 15, "",
             "CIRCLE bits: 0 pilot changes radius and rate, 1 face the direction of travel, 2 "
             "start at the centre, 3 mount ROI (no effect: no mount)"),
    ParamDef("SRTL_ACCURACY", _R, 2.0, 0.5, 10.0, "m",
             "SMART_RTL: smallest distance between recorded points"),
    ParamDef("SRTL_POINTS", _I, 300, 0, 500, "",
             "SMART_RTL: how many points the path holds; 0 = recording off"),
    ParamDef("WP_YAW_BEHAVIOR", _I, 0, 0, 3, "",
             "Heading in AUTO, GUIDED, RTL: 0 hold (default here; ArduCopter's is 2), 1 face "
             "the next waypoint, 2 the same except RTL, 3 along the ground course"),
    ParamDef("GUID_OPTIONS", _I, 0, 0, 255, "",
             "GUIDED options; bit 3: SET_ATTITUDE_TARGET's thrust is thrust (else climb rate)"),
    ParamDef("GUID_TIMEOUT", _R, 3.0, 0.1, 5.0, "s",
             "GUIDED velocity and attitude targets expire after this long"),
    ParamDef("THROW_NEXTMODE", _I, 18, 3, 18, "",
             "Mode after a throw: 3 AUTO, 4 GUIDED, 5 LOITER, 6 RTL, 9 LAND, 17 BRAKE, 18 stay "
             "in THROW", choices=(3, 4, 5, 6, 9, 17, 18)),
    ParamDef("THROW_TYPE", _I, 0, 0, 1, "", "Throw: 0 upward, 1 drop"),
    ParamDef("THROW_MOT_START", _I, 0, 0, 1, "",
             "Throw: 0 motor stopped until the throw, 1 running (zero pitch)"),
    ParamDef("SIM_SHOVE_X", _R, 0.0, -100.0, 100.0, "m/s/s",
             "Shove acceleration North (how a simulated vehicle is thrown)"),
    ParamDef("SIM_SHOVE_Y", _R, 0.0, -100.0, 100.0, "m/s/s", "Shove acceleration East"),
    ParamDef("SIM_SHOVE_Z", _R, 0.0, -100.0, 100.0, "m/s/s", "Shove acceleration Down"),
    ParamDef("SIM_SHOVE_TIME", _I, 0, 0, 10000, "ms",
             "Setting it applies the SIM_SHOVE_* acceleration for this long (then it is 0)"),
)


def _veh(name: str, lo: float, hi: float, unit: str, what: str) -> ParamDef:
    field = dict(VEHICLE_PARAM_FIELDS)[name]
    return ParamDef(
        name,
        _R,
        getattr(_D, field),
        lo,
        hi,
        unit,
        f"{what} (VehicleParams.{field})",
        reboot_required=True,
    )


# --- QGroundControl features (issue 13): geofence, rally, RTL, battery, failsafe options, and
# the ArduCopter parameters QGroundControl's panels read. One block, so merges stay simple. ---
def _fixed(name: str, value: float, what: str, ptype: ParamType = ParamType.INT32,
           unit: str = "", values: tuple[tuple[int, str], ...] = ()) -> ParamDef:
    """A parameter the vehicle has exactly one value for (min = max); ``what`` says why."""
    return ParamDef(name, ptype, value, value, value, unit, f"Fixed: {what}", values=values)


_BATT_FS_ACTIONS = (  # ArduCopter's BATT_FS_LOW_ACT / BATT_FS_CRT_ACT numbers
    (0, "None"), (1, "Land"), (2, "RTL"), (3, "SmartRTL or RTL"),
    (4, "SmartRTL or Land"), (5, "Terminate (motor off)"),
    (6, "Auto DO_LAND_START or RTL (RTL here)"), (7, "Brake or Land (Brake here)"),
)
_FENCE_ACTIONS = (  # ArduCopter's FENCE_ACTION numbers
    (0, "Report only"), (1, "RTL or Land"), (2, "Always Land"),
    (3, "SmartRTL or RTL or Land"), (4, "Brake or Land"),
    (5, "SmartRTL or Land"),
)
_NO_PID = ("this vehicle flies the H-infinity state-feedback law of docs/controller.md, which "
           "has no PID gains; ArduCopter's default is reported")
_SITL_COMPASS_ID, _SITL_IMU_ID = 97539, 2753028  # ArduPilot SITL's device ids

QGC_PARAMS: tuple[ParamDef, ...] = (
    # geofence (AC_Fence): autopilot/fence.py
    ParamDef("FENCE_ENABLE", _I, 0, 0, 1, "", "Geofence on (1) or off (0); DO_FENCE_ENABLE "
             "switches it in flight", values=((0, "Disabled"), (1, "Enabled"))),
    ParamDef("FENCE_TYPE", _I, 7, 0, 15, "", "Fence types checked: bit 0 maximum altitude, "
             "1 circle of FENCE_RADIUS around home, 2 the uploaded polygons and circles, "
             "3 minimum altitude", bitmask=((0, "Max altitude"), (1, "Circle"), (2, "Polygon"),
                                            (3, "Min altitude"))),
    ParamDef("FENCE_ACTION", _I, 1, 0, 5, "", "What a breach does (while flying; on the ground "
             "it disarms): RTL, Land or Brake; farther than 100 m outside: Land",
             choices=tuple(v for v, _ in _FENCE_ACTIONS), values=_FENCE_ACTIONS),
    ParamDef("FENCE_ALT_MAX", _R, 100.0, 10.0, 1000.0, "m",
             "Maximum altitude above home; RTL climbs no higher than this minus FENCE_MARGIN"),
    ParamDef("FENCE_ALT_MIN", _R, -10.0, -100.0, 100.0, "m", "Minimum altitude above home, "
             "checked once the vehicle has climbed above it in this flight"),
    ParamDef("FENCE_RADIUS", _R, 300.0, 30.0, 10000.0, "m", "Radius of the circle fence around "
             "home"),
    ParamDef("FENCE_MARGIN", _R, 2.0, 1.0, 10.0, "m", "Distance kept from the fence: the RTL "
             "altitude limit, the rally points a return may use, and how far back inside a "
             "breach clears"),
    # rally points (AP_Rally): autopilot/rtl.py
    ParamDef("RALLY_LIMIT_KM", _R, 0.3, 0.0, 10.0, "km", "When every rally point is farther "
             "than this, RTL goes home; 0 = no limit"),
    ParamDef("RALLY_INCL_HOME", _I, 1, 0, 1, "", "1: RTL goes to home when it is nearer than "
             "every rally point; 0: always to the nearest rally point",
             values=((0, "Rally points only"), (1, "Home or the nearest rally point"))),
    # return to launch (ArduCopter mode RTL): autopilot/rtl.py
    ParamDef("RTL_ALT_FINAL", _R, 0.0, 0.0, 1000.0, "cm", "Altitude RTL ends at over its target;"
             " 0 = land and disarm"),
    ParamDef("RTL_LOIT_TIME", _I, 5000, 0, 60000, "ms", "Hover over the RTL target before the "
             "final descent"),
    ParamDef("RTL_CLIMB_MIN", _R, 0.0, 0.0, 3000.0, "cm", "RTL climbs at least this much before "
             "it flies back"),
    ParamDef("RTL_SPEED", _R, 0.0, 0.0, 2000.0, "cm/s", "Horizontal speed of the RTL return "
             "leg; 0 = WPNAV_SPEED"),
    ParamDef("RTL_CONE_SLOPE", _R, 3.0, 0.0, 10.0, "", "Near its target RTL climbs only to this "
             "slope times the distance (at least 2 m); below 0.5 = off"),
    # battery monitor (AP_BattMonitor, analog power module): autopilot/battery.py
    ParamDef("BATT_MONITOR", _I, 4, 0, 4, "", "Battery monitor: 0 off, 3 voltage only, 4 voltage "
             "and current", choices=(0, 3, 4), values=((0, "Disabled"), (3, "Analog Voltage "
             "Only"), (4, "Analog Voltage and Current")), reboot_required=True),
    ParamDef("BATT_CAPACITY", _I, 5000, 0, 1000000, "mAh", "Capacity the monitor counts the "
             "remaining charge from (the simulated pack's is SIM_BATT_CAP_AH)"),
    ParamDef("BATT_LOW_VOLT", _R, 10.5, 0.0, 100.0, "V", "Low-battery failsafe below this "
             "voltage for BATT_LOW_TIMER; 0 = off"),
    ParamDef("BATT_CRT_VOLT", _R, 0.0, 0.0, 100.0, "V", "Critical-battery failsafe below this "
             "voltage for BATT_LOW_TIMER; 0 = off"),
    ParamDef("BATT_LOW_MAH", _R, 0.0, 0.0, 1e6, "mAh", "Low-battery failsafe when less than "
             "this remains of BATT_CAPACITY; 0 = off"),
    ParamDef("BATT_CRT_MAH", _R, 0.0, 0.0, 1e6, "mAh", "Critical-battery failsafe when less "
             "than this remains; 0 = off"),
    ParamDef("BATT_FS_LOW_ACT", _I, 0, 0, 7, "", "Action of the low-battery failsafe (on the "
             "ground: disarm)", choices=tuple(v for v, _ in _BATT_FS_ACTIONS),
             values=_BATT_FS_ACTIONS),
    ParamDef("BATT_FS_CRT_ACT", _I, 0, 0, 7, "", "Action of the critical-battery failsafe",
             choices=tuple(v for v, _ in _BATT_FS_ACTIONS), values=_BATT_FS_ACTIONS),
    ParamDef("BATT_LOW_TIMER", _I, 10, 0, 120, "s", "How long the voltage must stay below a "
             "threshold before the failsafe triggers"),
    ParamDef("BATT_FS_VOLTSRC", _I, 0, 0, 1, "", "Voltage the failsafe compares: 0 as measured, "
             "1 sag-compensated (plus current times the estimated resistance)",
             values=((0, "Raw Voltage"), (1, "Sag Compensated Voltage"))),
    ParamDef("BATT_ARM_VOLT", _R, 0.0, 0.0, 100.0, "V", "Arming needs at least this voltage; "
             "0 = no check"),
    ParamDef("BATT_ARM_MAH", _I, 0, 0, 1000000, "mAh", "Arming needs at least this much "
             "remaining; 0 = no check"),
    _fixed("BATT_VOLT_PIN", 13, "the simulated power module's voltage is on analog pin 13"),
    _fixed("BATT_CURR_PIN", 12, "the simulated power module's current is on analog pin 12"),
    ParamDef("BATT_VOLT_MULT", _R, 10.1, 0.1, 100.0, "", "Volts of battery per volt on the "
             "voltage pin (the simulated module's divider is 10.1)"),
    ParamDef("BATT_AMP_PERVLT", _R, 17.0, 0.0, 1000.0, "A/V", "Amps per volt on the current pin "
             "(the simulated module's is 17.0)"),
    ParamDef("BATT_AMP_OFFSET", _R, 0.0, -5.0, 5.0, "V", "Current-pin voltage at zero current"),
    # the simulated battery pack and loads (world side): model/battery.py
    ParamDef("SIM_BATT_CAP_AH", _R, 5.0, 0.01, 100.0, "Ah", "Capacity of the simulated pack",
             reboot_required=True),
    ParamDef("SIM_BATT_CELLS", _I, 3, 1, 14, "", "Lithium-polymer cells in series",
             reboot_required=True),
    ParamDef("SIM_BATT_RES", _R, 0.045, 0.0, 1.0, "Ohm", "Internal resistance of the pack "
             "(voltage sag = current times this)"),
    ParamDef("SIM_BATT_SOC", _R, 100.0, 0.0, 100.0, "%", "State of charge of the pack at start",
             reboot_required=True),
    ParamDef("SIM_MOT_EFF", _R, 0.8, 0.1, 1.0, "", "Central motor and ESC efficiency, shaft over "
             "electrical power"),
    ParamDef("SIM_AVIONICS_W", _R, 2.5, 0.0, 100.0, "W", "Power of the flight controller, GPS "
             "and radios"),
    ParamDef("SIM_SERVO_W", _R, 0.1, 0.0, 10.0, "W", "Power of each pitch servo holding still"),
    ParamDef("SIM_SERVO_WRAD", _R, 1.0, 0.0, 100.0, "W.s/rad", "Extra servo power per rad/s of "
             "pitch slew"),
    # failsafe options and pilot limits (ArduCopter)
    ParamDef("FS_OPTIONS", _I, 16, 0, 63, "", "Failsafe exceptions: bit 1 continue the mission "
             "in AUTO on GCS failsafe, 3 continue landing on any failsafe, 4 continue in "
             "pilot-controlled modes on GCS failsafe (ArduCopter's default), 0 / 2 continue "
             "AUTO / GUIDED (with FS_GCS_ENABLE on) on RC failsafe (5: no gripper)",
             bitmask=((0, "Continue if in Auto on RC failsafe"),
                      (1, "Continue if in Auto on GCS failsafe"),
                      (2, "Continue if in Guided on RC failsafe"),
                      (3, "Continue if landing on any failsafe"),
                      (4, "Continue if in pilot controlled modes on GCS failsafe"),
                      (5, "Release Gripper"))),
    ParamDef("PILOT_TKOFF_ALT", _R, 0.0, 0.0, 1000.0, "cm", "Altitude a takeoff from the "
             "throttle stick climbs to (ArduCopter's pilot takeoff, for the stick modes); "
             "QGroundControl offers no lower takeoff altitude than this"),
    ParamDef("ATC_RATE_Y_MAX", _R, 0.0, 0.0, 1080.0, "deg/s", "Largest commanded yaw rate "
             "(GUIDED yaw-rate targets); 0 = no limit"),
    # hardware QGroundControl's setup pages read; the simulated vehicle has one of each
    _fixed("FRAME_CLASS", 1, "one central motor, four variable-pitch propellers: a quad",
           values=((1, "Quad"),)),
    _fixed("FRAME_TYPE", 0, "propellers on the body axes (the paper's plus layout)",
           values=((0, "Plus"),)),
    _fixed("AHRS_ORIENTATION", 0, "the autopilot is mounted level, facing forward",
           values=((0, "None"),)),
    _fixed("COMPASS_DEV_ID", _SITL_COMPASS_ID, "one simulated compass (ArduPilot SITL's id)"),
    _fixed("COMPASS_DEV_ID2", 0, "no second compass"),
    _fixed("COMPASS_DEV_ID3", 0, "no third compass"),
    _fixed("COMPASS_PRIO1_ID", _SITL_COMPASS_ID, "the one compass is the first"),
    _fixed("COMPASS_PRIO2_ID", 0, "no second compass"),
    _fixed("COMPASS_PRIO3_ID", 0, "no third compass"),
    _fixed("COMPASS_USE", 1, "the compass is used"),
    _fixed("COMPASS_USE2", 0, "no second compass"),
    _fixed("COMPASS_USE3", 0, "no third compass"),
    _fixed("COMPASS_EXTERNAL", 0, "the compass is internal"),
    _fixed("COMPASS_ORIENT", 0, "the compass is aligned with the body"),
    *(_fixed(f"COMPASS_OFS{n}_{a}", 0.001 if n == "" else 0.0,
             "the simulated compass needs no calibration (non-zero so that QGroundControl "
             "counts it calibrated)" if n == "" else "no such compass", _R, "mGauss")
      for n in ("", "2", "3") for a in "XYZ"),
    _fixed("COMPASS_DEC", 0.0, "the simulated field has no declination", _R, "rad"),
    *(_fixed(f"INS_ACCOFFS_{a}", 0.001, "the simulated accelerometer needs no calibration "
             "(non-zero so that QGroundControl counts it calibrated)", _R, "m/s/s")
      for a in "XYZ"),
    _fixed("INS_ACC_ID", _SITL_IMU_ID, "one simulated IMU (ArduPilot SITL's id)"),
    # QGroundControl's tuning page (basic tuning); the law is H-infinity, not PID
    _fixed("ATC_RAT_RLL_P", 0.135, _NO_PID, _R),
    _fixed("ATC_RAT_RLL_I", 0.135, _NO_PID, _R),
    _fixed("ATC_RAT_RLL_D", 0.0036, _NO_PID, _R),
    _fixed("ATC_RAT_PIT_P", 0.135, _NO_PID, _R),
    _fixed("ATC_RAT_PIT_I", 0.135, _NO_PID, _R),
    _fixed("ATC_RAT_PIT_D", 0.0036, _NO_PID, _R),
    _fixed("ATC_RAT_YAW_P", 0.18, _NO_PID, _R),
    _fixed("ATC_RAT_YAW_I", 0.018, _NO_PID, _R),
    _fixed("ATC_INPUT_TC", 0.15, _NO_PID, _R, "s"),
    _fixed("PSC_ACCZ_P", 0.5, _NO_PID, _R),
    _fixed("PSC_ACCZ_I", 1.0, _NO_PID, _R),
    _fixed("MOT_SPIN_ARM", 0.1, "the central motor holds its commanded speed from arming on; "
           "ArduCopter's default is reported", _R),
    _fixed("MOT_SPIN_MIN", 0.15, "thrust comes from the pitch servos, not from motor speed; "
           "ArduCopter's default is reported", _R),
    _fixed("AUTOTUNE_AXES", 7, "no autotune: " + _NO_PID,
           values=((7, "Roll, pitch and yaw"),)),
)


PARAM_TABLE: tuple[ParamDef, ...] = (
    # --- system ---------------------------------------------------------------------------
    ParamDef(
        "SYSID_THISMAV",
        _I,
        1,
        1,
        255,
        "",
        "MAVLink system id of this vehicle",
        reboot_required=True,
    ),
    ParamDef(
        "SYS_FAILURE_EN",
        _I,
        0,
        0,
        1,
        "",
        "1 allows failure injection by MAV_CMD_INJECT_FAILURE (as PX4); 0 refuses it",
    ),
    ParamDef(
        "ARMING_CHECK",
        _I,
        1,
        0,
        65535,
        "",
        "Pre-arm checks: 0 skips them, any other value runs all of them (ArduPilot); the "
        "'Logging failed' check runs with bit 0 (all) or bit 1024 (logging) set",
    ),
    ParamDef(
        "FS_GCS_ENABLE",
        _I,
        0,
        0,
        5,
        "",
        "Ground-station loss failsafe: 0 off, 1 RTL, 5 LAND (other values act as 1)",
        values=((0, "Disabled"), (1, "RTL"), (2, "RTL (ArduCopter: or continue in Auto)"),
                (3, "RTL (ArduCopter: SmartRTL or RTL)"), (4, "RTL (ArduCopter: SmartRTL or "
                "Land)"), (5, "Land")),  # labels for ground stations (issue 13)
    ),
    ParamDef(
        "FS_GCS_TIMEOUT",
        _R,
        5.0,
        2.0,
        120.0,
        "s",
        "Time without a ground-station HEARTBEAT before the GCS failsafe triggers",
    ),
    ParamDef(
        "DISARM_DELAY",
        _I,
        10,
        0,
        127,
        "s",
        "Auto-disarm after this long landed while armed; 0 disables auto-disarm",
    ),
    # --- navigation (ArduPilot units: cm, cm/s) --------------------------------------------
    ParamDef("WPNAV_SPEED", _R, 200.0, 20.0, 2000.0, "cm/s", "Horizontal speed between waypoints"),
    ParamDef("WPNAV_SPEED_UP", _R, 250.0, 10.0, 1000.0, "cm/s", "Climb speed in missions/guided"),
    ParamDef("WPNAV_SPEED_DN", _R, 150.0, 10.0, 500.0, "cm/s", "Descent speed in missions/guided"),
    ParamDef(
        "WPNAV_ACCEL",
        _R,
        100.0,
        50.0,
        500.0,
        "cm/s/s",
        "Acceleration and braking of the reference on mission legs and toward GUIDED targets",
    ),
    ParamDef(
        "WPNAV_RADIUS",
        _R,
        100.0,
        5.0,
        1000.0,
        "cm",
        "Distance at which a waypoint counts as reached",
    ),
    ParamDef("LAND_SPEED", _R, 50.0, 30.0, 200.0, "cm/s", "Descent speed of the final landing"),
    ParamDef(
        "RTL_ALT",
        _R,
        1500.0,
        0.0,
        30000.0,
        "cm",
        "Altitude above home for the return leg of RTL; 0 returns at the current altitude",
    ),
    # --- simulation (ArduPilot SIM_* style) ------------------------------------------------
    ParamDef(
        "SIM_STUCK_PROP",
        _I,
        0,
        0,
        4,
        "",
        "Propeller whose pitch servo is stuck, 1..4 (paper numbering); 0 = none",
    ),
    ParamDef(
        "SIM_STUCK_ANGLE",
        _R,
        0.0,
        -_D.pitch_limit_rad,
        _D.pitch_limit_rad,
        "rad",
        "Pitch angle c at which the stuck propeller is held, within +-alpha_sat",
    ),
    ParamDef(
        "SIM_OMEGA0",
        _R,
        707.7,
        0.0,
        _D.omega_max_rad_s,
        "rad/s",
        "Common propeller spin rate omega0, held fixed as in the paper (default: experiment "
        "1's 707.7); 0 = auto: with a stuck propeller, move omega0 toward the least spin "
        "(zero spin, eq. (20), when c >= c_dagger)",
    ),
    ParamDef(
        "SIM_NOISE_SNR",
        _R,
        0.0,
        0.0,
        120.0,
        "dB",
        "Measurement noise as signal-to-noise ratio (paper: 20 dB); 0 = noise off",
    ),
    ParamDef("SIM_WIND_SPD", _R, 0.0, 0.0, 30.0, "m/s", "Mean horizontal wind speed"),
    ParamDef(
        "SIM_WIND_DIR",
        _R,
        0.0,
        0.0,
        360.0,
        "deg",
        "Direction the mean wind blows FROM, clockwise from North (ArduPilot convention)",
    ),
    ParamDef(
        "SIM_GUST_STD",
        _R,
        0.0,
        0.0,
        20.0,
        "m/s",
        "Standard deviation of gusts per world axis (Gauss-Markov); 0 = no gusts",
    ),
    ParamDef("SIM_GUST_TAU", _R, 2.0, 0.1, 60.0, "s", "Correlation time of the gusts"),
    ParamDef(
        "SIM_SPEEDUP",
        _R,
        1.0,
        0.0,
        MAX_SPEEDUP,
        "",
        "Simulated seconds per wall-clock second; 0 = as fast as possible; at least 0.02 "
        "otherwise (one 20 ms control period in at most a 1 s heartbeat period of wall time); "
        "above what the machine can run, the loop runs as fast as it can",
        min_nonzero=MIN_SPEEDUP,
    ),
    _veh("SIM_SERVO_HZ", 0.0, 1000.0, "Hz", "Pitch-servo first-order cutoff; 0 = ideal servo"),
    ParamDef(
        "SIM_GROUND",
        _I,
        1,
        0,
        1,
        "",
        "1 = ground contact at z = 0; 0 = no ground",
        reboot_required=True,
    ),
    # --- fault kinds and onboard fault detection (issue 9) --------------------------------
    ParamDef(
        "SIM_STUCK_KIND",
        _I,
        0,
        0,
        3,
        "",
        "How the SIM_STUCK_PROP servo fails: 0 jam-at (slews to SIM_STUCK_ANGLE at its rate "
        "limit and stays), 1 jam (frozen where it is), 2 runaway (drives to SIM_STUCK_ANGLE), "
        "3 intermittent (sticks and frees again on a seeded schedule)",
        choices=(0, 1, 2, 3),
    ),
    ParamDef(
        "FDI_MODE",
        _I,
        0,
        0,
        1,
        "",
        "Fault knowledge: 0 detect (the onboard detector finds a stuck servo; injecting a fault "
        "changes only the plant), 1 oracle (the controller is told at once, as in the paper)",
        reboot_required=True,
    ),
    ParamDef(
        "FDI_SERVO_FB",
        _I,
        0,
        0,
        1,
        "",
        "1: the pitch servos report their position and the fault detector uses it",
        reboot_required=True,
    ),
    ParamDef(
        "FDI_PREARM",
        _I,
        1,
        0,
        1,
        "",
        "1: after arming on the ground, sweep each pitch servo with the rotor spinning and "
        "refuse to fly if one does not follow (detect mode)",
        reboot_required=True,
    ),
    # --- the world of issue 10: sensors and wind (docs/sensors.md) ------------------------
    ParamDef("SIM_SENSORS", _I, 0, 0, 1, "",
             "What the flight controller measures: 0 = IMU, GPS, baro and magnetometer with the "
             "onboard EKF; 1 = the paper's full-state measurement (noise SIM_NOISE_SNR)",
             reboot_required=True),
    ParamDef("SIM_GPS_DISABLE", _I, 0, 0, 1, "", "1 = the GPS loses its fix (no fixes until 0)"),
    ParamDef("SIM_GPS_HZ", _I, 5, 1, 20, "Hz", "GPS fix rate (must divide 1000)",
             reboot_required=True, choices=(1, 2, 4, 5, 8, 10, 20)),
    ParamDef("SIM_GPS_LAG_MS", _I, 120, 0, 500, "ms", "GPS fix latency", reboot_required=True),
    ParamDef("SIM_GPS_ERR_H", _R, 1.7, 0.0, 20.0, "m",
             "GPS wandering horizontal error, sigma per axis (Gauss-Markov)",
             reboot_required=True),
    ParamDef("SIM_GPS_ERR_TAU", _R, 200.0, 1.0, 3600.0, "s",
             "Correlation time of the GPS wandering error", reboot_required=True),
    ParamDef("SIM_GPS_NOISE", _R, 0.1, 0.0, 10.0, "m", "GPS white horizontal noise per fix",
             reboot_required=True),
    ParamDef("SIM_BARO_RND", _R, 0.1, 0.0, 5.0, "m", "Barometer white noise",
             reboot_required=True),
    ParamDef("SIM_BARO_DRIFT", _R, 0.01, 0.0, 1.0, "m/sqrt(s)", "Barometer random-walk drift",
             reboot_required=True),
    ParamDef("SIM_MAG_RND", _R, 0.002, 0.0, 0.1, "G", "Magnetometer white noise",
             reboot_required=True),
    ParamDef("SIM_GYR_RND", _R, 4.89e-5, 0.0, 0.01, "rad/s/sqrt(Hz)", "Gyro noise density",
             reboot_required=True),
    ParamDef("SIM_ACC_RND", _R, 6.9e-4, 0.0, 0.1, "m/s/s/sqrt(Hz)",
             "Accelerometer noise density", reboot_required=True),
    ParamDef("SIM_GYR_BIAS", _R, 8.7e-3, 0.0, 0.2, "rad/s", "Gyro turn-on bias, sigma per axis",
             reboot_required=True),
    ParamDef("SIM_ACC_BIAS", _R, 0.049, 0.0, 2.0, "m/s/s",
             "Accelerometer bias left after calibration, sigma per axis", reboot_required=True),
    ParamDef("SIM_WIND_TURB", _R, 0.0, 0.0, 40.0, "m/s",
             "Dryden turbulence intensity as MIL-F-8785C's W20 (light 7.7, moderate 15.4, "
             "severe 23.2); 0 = none"),
    ParamDef("SIM_WIND_GUST", _R, 0.0, -30.0, 30.0, "m/s",
             "Peak of 1-cosine gusts along the mean wind; 0 = none"),
    ParamDef("SIM_WIND_GUST_S", _R, 2.0, 0.1, 60.0, "s", "Duration of each gust"),
    ParamDef("SIM_WIND_GUST_T", _R, 0.0, 0.0, 600.0, "s",
             "Gust period (0 = one gust, at 10 s of simulated time)"),
    # --- hardening: links, peers and their limits (issue 11) ----------------------------------
    ParamDef(
        "NET_PEER_MAX",
        _I,
        16,
        1,
        256,
        "",
        "Peers per udpin socket; a newcomer beyond it makes room only if a peer has been "
        "silent for 2 s, else it is refused (logged once)",
    ),
    ParamDef(
        "NET_PEER_TIMEOUT",
        _R,
        60.0,
        5.0,
        3600.0,
        "s",
        "A udpin peer silent this long (wall-clock time) is forgotten and gets no more telemetry",
    ),
    ParamDef(
        "NET_TCP_MAX",
        _I,
        8,
        1,
        64,
        "",
        "TCP clients per tcpin socket; one more is accepted and closed at once (logged once)",
    ),
    # --- controller ------------------------------------------------------------------------
    ParamDef(
        "CTL_RATE_HZ",
        _I,
        250,
        50,
        1000,
        "Hz",
        "Onboard controller rate; must divide the physics rate",
        reboot_required=True,
        choices=(50, 100, 200, 250, 500, 1000),  # divisors of 1000 Hz that 50 Hz divides
    ),
    # --- issue 14: the flight log's rate (ArduPilot's LOG_FILE_RATEMAX) ---------------------
    ParamDef("LOG_FILE_RATEMAX", _R, 0.0, 0.0, 1000.0, "Hz",
             "Maximum rate of the flight log's state topics (plant state, controller output, "
             "estimate, setpoint, pose); 0 = every step (full rate, the default); "
             "below 1 Hz: 1 Hz"),
    # --- vehicle (Table 1) -----------------------------------------------------------------
    _veh("VEH_MASS", 0.05, 100.0, "kg", "Vehicle mass m"),
    _veh("VEH_GRAVITY", 1.0, 20.0, "m/s/s", "Gravitational acceleration g"),
    _veh("VEH_IXX", 1e-5, 100.0, "kg.m.m", "Moment of inertia about body x"),
    _veh("VEH_IYY", 1e-5, 100.0, "kg.m.m", "Moment of inertia about body y"),
    _veh("VEH_IZZ", 1e-5, 100.0, "kg.m.m", "Moment of inertia about body z"),
    _veh("VEH_ARM_LEN", 0.01, 10.0, "m", "Arm length l (centre to propeller)"),
    _veh("VEH_K1", 1e-9, 1e-2, "N/(rad/s)^2/rad", "Thrust coefficient k1"),
    _veh("VEH_K2", 0.0, 1e-3, "N.m/(rad/s)^2", "Torque coefficient k2"),
    _veh("VEH_K3", 0.0, 1e-3, "N.m/(rad/s)^2/rad^2", "Torque coefficient k3"),
    _veh("VEH_K4", 0.0, 1e-1, "N.m/(rad/s)/rad", "Torque coefficient k4"),
    _veh("VEH_PITCH_LIM", 0.01, 1.5, "rad", "Propeller pitch limit alpha_sat"),
    _veh("VEH_PITCH_RATE", 0.1, 1000.0, "rad/s", "Propeller pitch rate limit d_alpha"),
    _veh("VEH_OMEGA_MAX", 10.0, 10000.0, "rad/s", "Maximum spin rate omega_max"),
    _veh("VEH_OMEGA_RATE", 1.0, 1e6, "rad/s/s", "Spin acceleration limit d_omega"),
    _veh("VEH_DRAG_LIN", 0.0, 10.0, "N.s^2/m^2", "Translational drag coefficient k_beta"),
    _veh("VEH_DRAG_ROT", 0.0, 10.0, "N.m.s^2", "Rotational drag coefficient k_gamma"),
    _veh("VEH_GND_FRIC", 0.0, 2.0, "", "Coulomb friction coefficient of the landing gear"),
    *QGC_PARAMS,  # issue 13: fence, rally, RTL, battery, QGroundControl panels
    # --- pilot input, flight modes, heading (issue 12; ArduCopter's names and units) -------
    *PILOT_PARAMS,
)


def _check_table(table: tuple[ParamDef, ...]) -> None:
    names = [d.name for d in table]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ValueError(f"duplicate parameter names {dupes}")


_check_table(PARAM_TABLE)


class ParamStore:
    """Current values of a parameter table, validated, with a change queue and persistence.

    ``overrides`` (name -> value) replace defaults at construction; they are validated like
    :meth:`set` but queue no change notification. Iteration yields the names in index order.
    """

    def __init__(
        self,
        table: Iterable[ParamDef] = PARAM_TABLE,
        overrides: Mapping[str, float] | None = None,
    ) -> None:
        self._defs: tuple[ParamDef, ...] = tuple(table)
        _check_table(self._defs)
        self._index = {d.name: i for i, d in enumerate(self._defs)}
        self._values: list[float | int] = [self._coerce_default(d) for d in self._defs]
        self._changes: list[tuple[str, float | int]] = []
        for name, value in (overrides or {}).items():
            self._values[self._index_or_raise(name)] = self.validate(name, value)

    @staticmethod
    def _coerce_default(d: ParamDef) -> float | int:
        return int(d.default) if d.type is ParamType.INT32 else float(d.default)

    # --- lookup ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._defs)

    def __iter__(self) -> Iterator[str]:
        return (d.name for d in self._defs)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def _index_or_raise(self, name: str) -> int:
        try:
            return self._index[name]
        except (KeyError, TypeError):
            raise ParamError(f"unknown parameter {name!r}") from None

    def index_of(self, name: str) -> int:
        """Index of ``name`` in the table (the PARAM_VALUE.param_index); ParamError if unknown."""
        return self._index_or_raise(name)

    def definition(self, name_or_index: str | int) -> ParamDef:
        """The definition by name or by index; ParamError if there is none."""
        if isinstance(name_or_index, int):
            if not 0 <= name_or_index < len(self._defs):
                raise ParamError(f"no parameter with index {name_or_index}")
            return self._defs[name_or_index]
        return self._defs[self._index_or_raise(name_or_index)]

    @property
    def definitions(self) -> tuple[ParamDef, ...]:
        return self._defs

    def get(self, name: str) -> float | int:
        """Current value: int for INT32, float for REAL32. ParamError if unknown."""
        return self._values[self._index_or_raise(name)]

    def wire_value(self, name: str) -> float:
        """The value as a PARAM_VALUE float: INT32 as a plain C cast (ArduPilot style)."""
        return float32(float(self.get(name)))

    def as_dict(self) -> dict[str, float | int]:
        return {d.name: v for d, v in zip(self._defs, self._values, strict=True)}

    # --- validation and change ------------------------------------------------------------
    def validate(self, name: str, value: object) -> float | int:
        """The value ``name`` would hold after ``set(name, value)``; ParamError if refused."""
        d = self.definition(name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ParamError(f"{name} needs a number, got {value!r}")
        if not math.isfinite(value):
            raise ParamError(f"{name} must be a finite number, got {value!r}")
        unit = f" {d.unit}" if d.unit else ""
        if d.fixed:  # a float32 echo of the value is the value
            if float32(float(value)) != float32(d.min):
                why = d.description.removeprefix("Fixed: ")
                raise ParamError(f"{name} is fixed at {d.min:g}{unit} on this vehicle: {why}")
            return self._coerce_default(d)
        if d.type is ParamType.INT32:
            if value != int(value):
                raise ParamError(f"{name} is an integer parameter, got {value!r}")
            ivalue = int(value)
            if d.choices is not None and ivalue not in d.choices:
                allowed = ", ".join(str(c) for c in d.choices)
                raise ParamError(f"{name} must be one of {allowed}, got {ivalue}")
            if not d.min <= ivalue <= d.max:
                raise ParamError(
                    f"{name} must be in [{int(d.min)}, {int(d.max)}]{unit}, got {ivalue}"
                )
            return ivalue
        fvalue = float(value)
        if abs(fvalue) > FLOAT32_MAX:
            raise ParamError(
                f"{name} must be in [{d.min:g}, {d.max:g}]{unit}, got {fvalue:g} (beyond float32)"
            )
        # A float32 on the wire that rounds to a bound counts as that bound.
        for bound in (d.min, d.max, d.min_nonzero):
            if bound is not None and fvalue != bound and float32(fvalue) == float32(bound):
                fvalue = bound
        if not d.min <= fvalue <= d.max:
            raise ParamError(f"{name} must be in [{d.min:g}, {d.max:g}]{unit}, got {fvalue:g}")
        if d.min_nonzero is not None and 0.0 < fvalue < d.min_nonzero:
            raise ParamError(
                f"{name} must be 0 or in [{d.min_nonzero:g}, {d.max:g}]{unit}, got {fvalue:g}"
            )
        return fvalue

    def set(self, name: str, value: object) -> bool:
        """Validate and store; queue ``(name, value)`` if the value changed.

        Returns True if the stored value changed. A REAL32 value that equals the current one in
        float32 (a GCS echoing what it read) is no change and keeps the exact stored value.
        Raises :class:`ParamError` (a ValueError) with the reason if refused.
        """
        i = self._index_or_raise(name)
        new = self.validate(name, value)
        old = self._values[i]
        if new == old:
            return False
        if self._defs[i].type is ParamType.REAL32 and float32(new) == float32(old):
            return False
        self._values[i] = new
        self._changes.append((name, new))
        return True

    def drain_changes(self) -> list[tuple[str, float | int]]:
        """All accepted changes since the last call, oldest first, and clear the queue."""
        changes, self._changes = self._changes, []
        return changes

    def reset_defaults(self) -> list[str]:
        """Set every parameter back to its default (queueing changes); returns changed names."""
        changed = []
        for d in self._defs:
            if self.set(d.name, self._coerce_default(d)):
                changed.append(d.name)
        return changed

    def non_default(self) -> dict[str, float | int]:
        """The parameters whose value differs from the default."""
        return {
            d.name: v
            for d, v in zip(self._defs, self._values, strict=True)
            if v != self._coerce_default(d)
        }

    # --- persistence ----------------------------------------------------------------------
    def save(self, path: str | os.PathLike, *, only_changed: bool = False) -> None:
        """Write ``NAME VALUE`` lines (all parameters, or only non-defaults), atomically
        (:func:`atomic_write_text`). OSError if the file cannot be written."""
        values = self.non_default() if only_changed else self.as_dict()
        lines = ["# cvpp-sitl parameters: NAME VALUE per line (MAVProxy param format)"]
        for name, value in values.items():
            lines.append(f"{name} {format_value(self.definition(name), value)}")
        atomic_write_text(path, "\n".join(lines) + "\n")

    @staticmethod
    def read_file(path: str | os.PathLike) -> dict[str, float]:
        """Parse a parameter file into name -> value without applying it (ValueError if bad)."""
        return ParamFile.open(path).values()

    def load(self, path: str | os.PathLike) -> list[str]:
        """Apply a parameter file; all or nothing. Returns the names whose value changed.

        Raises ValueError naming the file and parameter for unknown names or refused values
        (nothing is applied then).
        """
        return self.apply_file(ParamFile.open(path))

    def apply_file(self, pfile: ParamFile) -> list[str]:
        """Apply the values of ``pfile``; all or nothing (ValueError naming file and line)."""
        checked = {}
        for name, (value, lineno) in pfile.entries().items():
            where = f"{pfile.path}:{lineno}"
            if name not in self._index:
                raise ValueError(f"{where}: unknown parameter {name}")
            try:
                checked[name] = self.validate(name, value)
            except ParamError as err:
                raise ValueError(f"{where}: {err}") from None
        return [name for name, value in checked.items() if self.set(name, value)]


def format_value(d: ParamDef, value: float | int) -> str:
    """A value as a parameter file holds it: INT32 as an integer; REAL32 as the shortest text
    that reads back to the same number (to the same float32 when the value came from the wire,
    so 0.3 stays "0.3" and not "0.30000001192092896")."""
    if d.type is ParamType.INT32:
        return str(int(value))
    value = float(value)
    if float32(value) == value:
        import numpy as np  # shortest round trip of a float32 (already loaded by the vehicle)

        text = np.format_float_positional(np.float32(value), unique=True, trim="-")
        if float32(float(text)) == value:
            return text
    return repr(value)


def default_params_path(instance: int = 0, directory: str | os.PathLike = ".") -> Path:
    """The default parameter file of vehicle instance ``instance`` (``cvpp-sitl-N.parm`` in
    ``directory``, the working directory by default), as ArduPilot SITL keeps ``eeprom.bin``
    in its working directory: each instance of a swarm gets its own."""
    if isinstance(instance, bool) or not isinstance(instance, int) or instance < 0:
        raise ValueError(f"instance must be an integer >= 0, got {instance!r}")
    return Path(directory) / f"cvpp-sitl-{instance}.parm"


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Replace the file at ``path`` with ``text``, atomically and durably; returns the path
    written (the target of a symlink).

    A temporary file in the target's folder gets the text, the mode of the file it replaces
    (or 0666 less the umask for a new file), ``fsync``; then ``os.replace`` swaps it in and the
    folder is ``fsync``-ed, so a crash leaves either the old file or the new one, never a
    mixture or nothing. A symlink is followed: its target is replaced and the link stays.
    OSError if the folder is not writable (the original file is then untouched).
    """
    target = Path(os.path.realpath(os.fspath(path)))
    try:
        mode = stat.S_IMODE(os.stat(target).st_mode)
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        mode = 0o666 & ~umask
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fchmod(f.fileno(), mode)
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    try:
        dir_fd = os.open(target.parent, os.O_RDONLY)
    except OSError:
        return target
    try:
        os.fsync(dir_fd)
    except OSError:
        pass  # some file systems cannot fsync a folder; the rename is still atomic
    finally:
        os.close(dir_fd)
    return target


class ParamFile:
    """A parameter file as its user wrote it: lines, comments, order and the values it sets.

    :meth:`open` reads it (ValueError with a sentence for a missing file, a folder, an
    unreadable or malformed one; ``create=True`` accepts a missing file, created at the first
    :meth:`save`). :meth:`set` changes a value on its own line(s), keeping the separator,
    indentation and trailing comment, or appends ``NAME VALUE``; :meth:`clear_values` drops
    every value line and keeps the comments; :meth:`save` writes atomically
    (:func:`atomic_write_text`) if anything changed.
    """

    def __init__(self, path: Path, lines: list[str], exists: bool) -> None:
        self.path = path
        self._lines = lines
        self.exists = exists
        self.dirty = False

    @classmethod
    def open(cls, path: str | os.PathLike, create: bool = False) -> ParamFile:
        p = Path(path)
        if p.is_dir():
            raise ValueError(f"parameter file {p} is a directory; name a file")
        try:
            raw = p.read_bytes()
        except FileNotFoundError:
            if create:
                if not p.parent.is_dir():
                    raise ValueError(f"cannot create parameter file {p}: no folder "
                                     f"{p.parent}") from None
                return cls(p, [], exists=False)
            raise ValueError(f"parameter file {p} does not exist (a typo? --params-create "
                             "starts a new one)") from None
        except OSError as err:
            raise ValueError(f"cannot read parameter file {p}: {err.strerror or err}") from None
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise ValueError(f"parameter file {p} is not a text file") from None
        pf = cls(p, text.splitlines(), exists=True)
        pf.entries()  # syntax errors now, with the line
        return pf

    @staticmethod
    def _parse(line: str) -> tuple[str, str] | None:
        """(NAME, value text) of a value line, None for blank and comment lines."""
        body = line.split("#", 1)[0].strip()
        if not body:
            return None
        parts = body.replace(",", " ").split()
        if len(parts) != 2:
            raise ValueError("expected 'NAME VALUE'")
        return parts[0].upper(), parts[1]

    def entries(self) -> dict[str, tuple[float, int]]:
        """NAME -> (value, line number), in file order (the last line of a name wins)."""
        out: dict[str, tuple[float, int]] = {}
        for lineno, line in enumerate(self._lines, start=1):
            try:
                parsed = self._parse(line)
            except ValueError:
                raise ValueError(f"{self.path}:{lineno}: expected 'NAME VALUE', got "
                                 f"{line.strip()!r}") from None
            if parsed is None:
                continue
            name, text = parsed
            try:
                value = float(text)
            except ValueError:
                raise ValueError(f"{self.path}:{lineno}: {text!r} is not a number") from None
            out.pop(name, None)
            out[name] = (value, lineno)
        return out

    def values(self) -> dict[str, float]:
        """NAME -> value of every value line (the last line of a name wins)."""
        return {name: value for name, (value, _) in self.entries().items()}

    def set(self, name: str, text: str) -> bool:
        """Set ``name`` to the value ``text`` (see :func:`format_value`); True if the file
        changes."""
        changed, found = False, False
        for i, line in enumerate(self._lines):
            parsed = self._parse(line)
            if parsed is None or parsed[0] != name:
                continue
            found = True
            if parsed[1] == text:
                continue
            body, hash_, comment = line.partition("#")
            indent = body[: len(body) - len(body.lstrip())]
            sep = "," if "," in body else " "
            tail = body[len(body.rstrip()):]
            key = body.strip().replace(",", " ").split()[0]
            self._lines[i] = f"{indent}{key}{sep}{text}{tail}{hash_}{comment}"
            changed = True
        if not found:
            self._lines.append(f"{name} {text}")
            changed = True
        self.dirty |= changed
        return changed

    def clear_values(self) -> None:
        """Drop every value line, keep comments and blank lines (a reset to defaults)."""
        kept = [line for line in self._lines if self._parse(line) is None]
        if kept != self._lines:
            self._lines = kept
            self.dirty = True

    def text(self) -> str:
        return "\n".join(self._lines) + ("\n" if self._lines else "")

    def save(self) -> bool:
        """Write the file if it changed (atomically); True if written. OSError if it cannot."""
        if not self.dirty:
            return False
        atomic_write_text(self.path, self.text())
        self.dirty = False
        self.exists = True
        return True


def vehicle_params(store: ParamStore, base: VehicleParams | None = None) -> VehicleParams:
    """The VehicleParams the VEH_* (and SIM_SERVO_HZ) parameters describe (ValueError if bad)."""
    base = base or VehicleParams()
    values = {f.name: getattr(base, f.name) for f in fields(base)}
    for pname, field in VEHICLE_PARAM_FIELDS:
        if pname in store:
            values[field] = float(store.get(pname))
    return VehicleParams(**values)


def check_speedup(speedup: float, what: str = "--speedup") -> float:
    """``speedup`` if it is 0 or within [MIN_SPEEDUP, MAX_SPEEDUP], else ValueError naming
    ``what`` (the SIM_SPEEDUP rule, for command-line options and the run configuration)."""
    if isinstance(speedup, bool) or not isinstance(speedup, int | float) or not (
        speedup == 0.0 or MIN_SPEEDUP <= speedup <= MAX_SPEEDUP
    ):
        raise ValueError(
            f"{what} must be 0 (as fast as possible) or in [{MIN_SPEEDUP:g}, {MAX_SPEEDUP:g}], "
            f"got {speedup!r}"
        )
    return float(speedup)


def cm_to_m(value_cm: float) -> float:
    """ArduPilot cm (or cm/s) parameter -> m (or m/s)."""
    return value_cm / 100.0
