"""The ArduCopter flight modes: which ones this vehicle flies, how, and why it refuses the others.

One table, :data:`MODES`, with an entry for every ArduCopter mode number
(:class:`~cvpp_sitl.autopilot.vocabulary.CopterMode`, the list QGroundControl offers for an
ArduCopter and a few more). The commander reads it to refuse a mode with its reason (DO_SET_MODE,
SET_MODE, the RC mode switch), to know which modes read the pilot's sticks, which allow arming
and which fly the heading by ArduCopter's auto-yaw (CONDITION_YAW, DO_SET_ROI,
WP_YAW_BEHAVIOR); the telemetry reads ``position_control`` for HEARTBEAT's
GUIDED_ENABLED flag. docs/modes.md is this table in prose (a test checks they agree).
"""

from __future__ import annotations

from dataclasses import dataclass

from .vocabulary import CopterMode

__all__ = ["ModeInfo", "MODES", "mode_info", "STICK_MODES"]


@dataclass(frozen=True)
class ModeInfo:
    """What one ArduCopter mode is on this vehicle.

    ``refusal`` None: the vehicle flies it (``how`` says how); otherwise the reason it is refused
    (sent as the STATUSTEXT of the refusal). ``pilot``: reads the pilot's sticks (and so triggers
    the radio failsafe when they stop); ``armable``: ArduCopter allows arming in it;
    ``auto_yaw``: the heading follows CONDITION_YAW, DO_SET_ROI and WP_YAW_BEHAVIOR;
    ``position_control``: HEARTBEAT base_mode GUIDED_ENABLED.
    """

    mode: CopterMode
    label: str  # QGroundControl's name for it
    how: str
    refusal: str | None = None
    pilot: bool = False
    armable: bool = True
    auto_yaw: bool = False
    position_control: bool = False

    @property
    def supported(self) -> bool:
        return self.refusal is None


_M = CopterMode
_TABLE = (
    ModeInfo(_M.STABILIZE, "Stabilize",
             "sticks to lean angles (ANGLE_MAX) and yaw rate, throttle to collective "
             "(mid stick = hover thrust)", pilot=True),
    ModeInfo(_M.ACRO, "Acro",
             "sticks to roll, pitch and yaw rates (ACRO_RP_RATE, ACRO_Y_RATE); released, the "
             "lean is held (ACRO_TRAINER 0) or levelled (1, 2; 2 also limits it to ANGLE_MAX); "
             "throttle to collective", pilot=True),
    ModeInfo(_M.ALT_HOLD, "Altitude Hold",
             "sticks to lean angles and yaw rate, throttle to climb rate (THR_DZ, PILOT_SPEED_UP,"
             " PILOT_SPEED_DN); altitude held at mid stick", pilot=True),
    ModeInfo(_M.AUTO, "Auto",
             "flies the uploaded mission (heading by WP_YAW_BEHAVIOR, mission CONDITION_YAW and "
             "DO_SET_ROI); on the ground waits for MISSION_START",
             armable=False, auto_yaw=True, position_control=True),
    ModeInfo(_M.GUIDED, "Guided",
             "takeoff, position / velocity / yaw targets, attitude targets "
             "(SET_ATTITUDE_TARGET), DO_REPOSITION; heading by WP_YAW_BEHAVIOR, CONDITION_YAW, "
             "DO_SET_ROI",
             auto_yaw=True, position_control=True),
    ModeInfo(_M.LOITER, "Loiter",
             "position held; sticks to horizontal velocity (LOIT_SPEED, LOIT_ACC_MAX, "
             "LOIT_BRK_ACCEL), throttle to climb rate, yaw stick to yaw rate",
             pilot=True, position_control=True),
    ModeInfo(_M.RTL, "RTL",
             "climbs to RTL_ALT above home, returns to home (DO_SET_HOME moves it) and lands",
             armable=False, auto_yaw=True, position_control=True),
    ModeInfo(_M.CIRCLE, "Circle",
             "circles a centre CIRCLE_RADIUS ahead of the vehicle at CIRCLE_RATE, facing the "
             "centre; pitch stick changes the radius, roll stick the rate, throttle the climb "
             "rate", pilot=True, armable=False, position_control=True),
    ModeInfo(_M.LAND, "Land", "descends at LAND_SPEED where it is and disarms on the ground",
             armable=False),
    ModeInfo(_M.DRIFT, "Drift", "",
             refusal="steers by yawing into turns; this vehicle yaws through small "
                     "pitch-torque differences (17 deg/s at most) and not at all with a "
                     "stuck pitch. Use LOITER or POSHOLD"),
    ModeInfo(_M.SPORT, "Sport",
             "sticks to roll, pitch and yaw rates as ACRO (levelled at ACRO_BAL_*, limited "
             "to ANGLE_MAX), throttle to climb rate as ALT_HOLD", pilot=True),
    ModeInfo(_M.FLIP, "Flip", "",
             refusal="rolls through 360 deg; the law holds the tilt within 57 deg "
                     "(lean_limit_rad) and the collective to 60 deg"),
    ModeInfo(_M.AUTOTUNE, "Autotune", "",
             refusal="the gains are the offline H-infinity design (cvpp-sitl design); "
                     "nothing is tuned in flight"),
    ModeInfo(_M.POSHOLD, "Position Hold",
             "sticks to lean angles; on release brakes (PHLD_BRAKE_RATE, PHLD_BRAKE_ANGLE) and "
             "then holds the position; throttle to climb rate", pilot=True,
             position_control=True),
    ModeInfo(_M.BRAKE, "Brake", "stops at the controller's deceleration and holds where it "
             "stopped", armable=False,
             position_control=True),
    ModeInfo(_M.THROW, "Throw",
             "armed with the motor stopped; a throw (SIM_SHOVE_*) is detected by the fall, the "
             "motor starts, the vehicle levels, holds its height and switches to "
             "THROW_NEXTMODE"),
    ModeInfo(_M.AVOID_ADSB, "Avoid ADSB", "",
             refusal="entered only by ADS-B avoidance; this vehicle has no ADS-B receiver",
             armable=False),
    ModeInfo(_M.GUIDED_NOGPS, "Guided No GPS",
             "SET_ATTITUDE_TARGET only: attitude and climb rate (or thrust, GUID_OPTIONS bit 3)"),
    ModeInfo(_M.SMART_RTL, "Smart RTL",
             "retraces the path flown since arming (SRTL_ACCURACY, SRTL_POINTS), flies to home "
             "(DO_SET_HOME moves it) and lands", armable=False, auto_yaw=True,
             position_control=True),
    ModeInfo(_M.FLOWHOLD, "Flow Hold", "",
             refusal="needs an optical-flow sensor; this vehicle has none (LOITER and POSHOLD "
                     "hold position with GPS)"),
    ModeInfo(_M.FOLLOW, "Follow", "",
             refusal="needs a target vehicle to follow (FOLL_*); not built here"),
    ModeInfo(_M.ZIGZAG, "ZigZag", "",
             refusal="needs points A and B saved from an RC switch (RCx_OPTION 61); not built "
                     "here"),
    ModeInfo(_M.SYSTEMID, "System ID", "",
             refusal="injects chirps for system identification; the model is known (Table 1 "
                     "of the paper)"),
    ModeInfo(_M.AUTOROTATE, "Autorotate", "",
             refusal="helicopters only: it glides down on a freewheeling main rotor",
             armable=False),
    ModeInfo(_M.AUTO_RTL, "Auto RTL", "",
             refusal="entered by a mission's DO_LAND_START, which missions here cannot hold; "
                     "use RTL or SMART_RTL", armable=False),
    ModeInfo(_M.TURTLE, "Turtle", "",
             refusal="flips a crashed vehicle with reversed motors; the one central motor "
                     "here does not reverse"),
)

#: Every ArduCopter mode, by number.
MODES: dict[CopterMode, ModeInfo] = {info.mode: info for info in _TABLE}
assert set(MODES) == set(CopterMode), "every ArduCopter mode needs an entry"

#: Modes that read the pilot's sticks.
STICK_MODES = frozenset(m for m, info in MODES.items() if info.pilot)


def mode_info(mode: CopterMode) -> ModeInfo:
    return MODES[CopterMode(mode)]


def markdown_table() -> str:
    """The mode table of docs/modes.md (scripts/gen_modes_doc.py writes it there)."""
    rows = ["| # | mode | QGroundControl | sticks | arms | on this vehicle |",
            "| ---: | --- | --- | :---: | :---: | --- |"]
    for mode in sorted(MODES):
        info = MODES[mode]
        what = f"flown: {info.how}" if info.supported else f"**refused**: {info.refusal}"
        arms = ("yes" if info.armable else "no") if info.supported else ""
        rows.append(f"| {int(mode)} | {mode.name} | {info.label} | "
                    f"{'yes' if info.pilot else ''} | {arms} | {what} |")
    return "\n".join(rows) + "\n"
