"""Pilot input: RC channels from RC_CHANNELS_OVERRIDE and MANUAL_CONTROL, read as ArduCopter does.

The vehicle has no radio receiver; its RC channels are what ground stations put on them:

- RC_CHANNELS_OVERRIDE (MAVProxy ``rc``, scripts) sets channels 1..18 to a PWM value; 0 (or
  "release") hands a channel back, "ignore" leaves it as it is (the link decodes MAVLink's
  per-channel conventions into :meth:`RcInput.override`).
- MANUAL_CONTROL (QGroundControl's virtual joystick, MAVSDK ``manual_control``) is turned into
  overrides of the four mapped stick channels as ArduPilot does: x (forward +) on the pitch
  channel reversed, y (right +) on roll, r (clockwise +) on yaw, each -1000..1000 over
  RCn_MIN..RCn_MAX; z 0..1000 on the throttle channel over RCn_MIN..RCn_MAX.

Each overridden channel holds its value for ``override_timeout_s`` (RC_OVERRIDE_TIME; < 0 never
expires, 0 ignores overrides). The input is *present* while a frame arrived within
``fs_timeout_s`` (RC_FS_TIMEOUT) and a stick channel holds a value; the commander's radio
failsafe acts when present input goes away, or when the throttle PWM drops below FS_THR_VALUE.

:meth:`RcInput.sticks` reads the four stick channels through the channel map (RCMAP_ROLL,
RCMAP_PITCH, RCMAP_THROTTLE, RCMAP_YAW) and each channel's RCn_MIN / MAX / TRIM / DZ /
REVERSED, as ArduPilot's RC_Channel: the angle channels are -1..1 around the trim with the
dead zone cut out, the throttle 0..1 above RCn_MIN + DZ (mid stick where the trim reads). Signs
are the pilot's: ``right``,
``forward`` (pitch stick pushed: low PWM on a normal channel), ``yaw_right`` (clockwise seen from
above), ``throttle``. :meth:`RcInput.mode_switch` is the position 1..6 of the FLTMODE_CH
channel by ArduCopter's PWM bands, debounced for 0.2 s.

Pure: time (``now_us``) comes in as an argument. Departure from ArduPilot: it accepts overrides
only from the ground station SYSID_MYGCS (255; MAVSDK sends from 245); this vehicle accepts them
from every sender, so that a MAVSDK or pymavlink pilot flies without changing a parameter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = [
    "NUM_CHANNELS",
    "NUM_CALIBRATED",
    "ChannelCal",
    "RcConfig",
    "Sticks",
    "RcInput",
    "mode_switch_position",
]

NUM_CHANNELS = 18  # RC_CHANNELS_OVERRIDE / RC_CHANNELS carry 18 channels
_NO_CHANNELS = (0,) * NUM_CHANNELS
NUM_CALIBRATED = 16  # RC1_* .. RC16_* parameters (ArduPilot's NUM_RC_CHANNELS)
_PWM_VALID = (800, 2200)  # a mode-switch pulse outside this is ignored (ArduPilot: 900..2200)
_SWITCH_DEBOUNCE_US = 200_000  # ArduPilot's SWITCH_DEBOUNCE_TIME_MS
# Upper PWM bounds of flight-mode switch positions 1..5 (6 above): ArduCopter's bands.
_MODE_BANDS_PWM = (1230, 1360, 1490, 1620, 1749)


@dataclass(frozen=True)
class ChannelCal:
    """One channel's calibration: RCn_MIN, RCn_MAX, RCn_TRIM, RCn_DZ [us], RCn_REVERSED."""

    min_pwm: int = 1100
    max_pwm: int = 1900
    trim_pwm: int = 1500
    dead_zone_pwm: int = 0
    reversed: bool = False

    def __post_init__(self) -> None:
        if not 800 <= self.min_pwm < self.max_pwm <= 2200:
            raise ValueError(f"RC calibration needs 800 <= MIN < MAX <= 2200 us, got "
                             f"{self.min_pwm}..{self.max_pwm}")
        if not self.min_pwm <= self.trim_pwm <= self.max_pwm:
            raise ValueError(f"RC trim {self.trim_pwm} us outside {self.min_pwm}..{self.max_pwm}")
        if not 0 <= self.dead_zone_pwm <= 200:
            raise ValueError(f"RC dead zone must be 0..200 us, got {self.dead_zone_pwm}")

    def angle(self, pwm: int) -> float:
        """-1..1 around the trim, dead zone cut out (ArduPilot's pwm_to_angle_dz_trim)."""
        p = min(max(pwm, self.min_pwm), self.max_pwm)
        high = self.trim_pwm + self.dead_zone_pwm
        low = self.trim_pwm - self.dead_zone_pwm
        if p > high and self.max_pwm > high:
            v = (p - high) / (self.max_pwm - high)
        elif p < low and low > self.min_pwm:
            v = (p - low) / (low - self.min_pwm)
        else:
            v = 0.0
        return -v if self.reversed else v

    def range(self, pwm: int) -> float:
        """0..1 above RCn_MIN + DZ (ArduPilot's pwm_to_range_dz)."""
        p = min(max(pwm, self.min_pwm), self.max_pwm)
        if self.reversed:
            p = self.max_pwm - (p - self.min_pwm)
        low = self.min_pwm + self.dead_zone_pwm
        if p > low and self.max_pwm > low:
            return (p - low) / (self.max_pwm - low)
        return 0.0

    def pwm_of(self, value: float, offset: float, scale: float) -> int:
        """ArduPilot's manual_override: MIN + (MAX - MIN) (value + offset) / scale."""
        return round(self.min_pwm + (self.max_pwm - self.min_pwm) * (value + offset) / scale)


def _default_channels() -> tuple[ChannelCal, ...]:
    # ArduCopter's default dead zones: 20 us on roll, pitch and yaw, 30 us on the throttle.
    dz = {0: 20, 1: 20, 2: 30, 3: 20}
    return tuple(ChannelCal(dead_zone_pwm=dz.get(i, 0)) for i in range(NUM_CALIBRATED))


@dataclass(frozen=True)
class RcConfig:
    """Channel map, calibration and timeouts (the RCMAP_*, RCn_*, RC_* and FLTMODE_CH parameters).

    Channels are numbered from 1 as on the wire. ``override_timeout_s`` < 0: overrides never
    expire; 0: overrides are ignored. ``mode_channel`` 0: no flight-mode switch.
    """

    channels: tuple[ChannelCal, ...] = field(default_factory=_default_channels)
    roll_channel: int = 1
    pitch_channel: int = 2
    throttle_channel: int = 3
    yaw_channel: int = 4
    override_timeout_s: float = 3.0  # RC_OVERRIDE_TIME
    fs_timeout_s: float = 1.0  # RC_FS_TIMEOUT
    mode_channel: int = 5  # FLTMODE_CH
    fs_throttle_pwm: int = 975  # FS_THR_VALUE

    def __post_init__(self) -> None:
        if len(self.channels) != NUM_CALIBRATED:
            raise ValueError(f"RcConfig needs {NUM_CALIBRATED} channel calibrations")
        sticks = (self.roll_channel, self.pitch_channel, self.throttle_channel, self.yaw_channel)
        for ch in sticks:
            if not 1 <= ch <= NUM_CALIBRATED:
                raise ValueError(f"RCMAP channels must be 1..{NUM_CALIBRATED}, got {ch}")
        if len(set(sticks)) != 4:
            raise ValueError(f"RCMAP_ROLL, _PITCH, _THROTTLE and _YAW must be four different "
                             f"channels, got {sticks}")
        if not 0 <= self.mode_channel <= NUM_CALIBRATED:
            raise ValueError(f"FLTMODE_CH must be 0..{NUM_CALIBRATED}, got {self.mode_channel}")
        if not (math.isfinite(self.override_timeout_s) and math.isfinite(self.fs_timeout_s)
                and self.fs_timeout_s > 0.0):
            raise ValueError("RC_OVERRIDE_TIME must be finite and RC_FS_TIMEOUT > 0")

    def cal(self, channel: int) -> ChannelCal:
        """Calibration of channel 1..18 (17 and 18 have none of their own: the defaults)."""
        return self.channels[channel - 1] if channel <= NUM_CALIBRATED else ChannelCal()


@dataclass(frozen=True)
class Sticks:
    """The pilot's sticks: ``right``, ``forward``, ``yaw_right`` in -1..1, ``throttle`` 0..1.

    ``throttle_mid`` is where the throttle reads at the channel's trim (RC3_TRIM, through its
    dead zone): mid stick, the hover of STABILIZE and the centre of ALT_HOLD's dead band, as
    ArduCopter's get_throttle_mid().
    """

    right: float = 0.0
    forward: float = 0.0
    yaw_right: float = 0.0
    throttle: float = 0.5
    throttle_mid: float = 0.5

    @property
    def centred(self) -> bool:
        """Roll and pitch sticks in their dead zones."""
        return self.right == 0.0 and self.forward == 0.0


def mode_switch_position(pwm: int) -> int | None:
    """Flight-mode switch position 1..6 of a PWM value (None if the pulse is not valid)."""
    if not _PWM_VALID[0] <= pwm <= _PWM_VALID[1]:
        return None
    for position, top in enumerate(_MODE_BANDS_PWM, start=1):
        if pwm <= top:
            return position
    return 6


class RcInput:
    """The RC channels as the ground stations set them; see the module docstring."""

    def __init__(self, config: RcConfig | None = None) -> None:
        self.config = config or RcConfig()
        self._pwm = [0] * NUM_CHANNELS  # 0 = no value
        self._set_us: list[int | None] = [None] * NUM_CHANNELS
        self._last_frame_us: int | None = None
        self.ever_present = False  # a stick input was ever present (arms the radio failsafe)
        self._switch_raw: int | None = None
        self._switch_since_us = 0

    # --- input -------------------------------------------------------------------------------
    def override(self, channels, now_us: int) -> None:
        """RC_CHANNELS_OVERRIDE: per channel 1..18 None (leave it), 0 (release) or a PWM [us]."""
        if self.config.override_timeout_s == 0.0:
            return  # RC_OVERRIDE_TIME 0: overrides disabled
        self._last_frame_us = now_us
        for i, value in enumerate(channels[:NUM_CHANNELS]):
            if value is None:
                continue
            self._pwm[i] = int(value)
            self._set_us[i] = now_us if value else None
        self._note_presence(now_us)

    def manual_control(self, x: int | None, y: int | None, z: int | None, r: int | None,
                       now_us: int) -> None:
        """MANUAL_CONTROL axes (None = axis not used: its channel is released), ArduPilot's map."""
        cfg = self.config
        chans: list[int | None] = [None] * NUM_CHANNELS

        def put(channel: int, value: int | None, offset: float, scale: float, rev: bool) -> None:
            if value is None:
                chans[channel - 1] = 0
                return
            cal = cfg.cal(channel)
            chans[channel - 1] = cal.pwm_of(-value if rev else value, offset, scale)

        put(cfg.roll_channel, y, 1000.0, 2000.0, False)
        put(cfg.pitch_channel, x, 1000.0, 2000.0, True)
        put(cfg.throttle_channel, z, 0.0, 1000.0, False)
        put(cfg.yaw_channel, r, 1000.0, 2000.0, False)
        self.override(chans, now_us)

    def _note_presence(self, now_us: int) -> None:
        if self.present(now_us):
            self.ever_present = True

    # --- reading -----------------------------------------------------------------------------
    def pwm(self, channel: int, now_us: int) -> int | None:
        """The value in force on channel 1..18, or None (never set, released or expired)."""
        i = channel - 1
        t = self._set_us[i]
        if t is None:
            return None
        timeout = self.config.override_timeout_s
        if timeout > 0.0 and now_us - t > timeout * 1e6:
            self._set_us[i] = None
            self._pwm[i] = 0
            return None
        return self._pwm[i]

    def channels_pwm(self, now_us: int) -> tuple[int, ...]:
        """Channels 1..18 as RC_CHANNELS reports them: the PWM in force, 0 where none."""
        if self._set_us.count(None) == NUM_CHANNELS:  # no value anywhere (issue 14: 50 Hz)
            return _NO_CHANNELS
        return tuple(self.pwm(ch, now_us) or 0 for ch in range(1, NUM_CHANNELS + 1))

    def _stick_channels(self) -> tuple[int, int, int, int]:
        c = self.config
        return (c.roll_channel, c.pitch_channel, c.throttle_channel, c.yaw_channel)

    def present(self, now_us: int) -> bool:
        """Pilot input present: a frame within RC_FS_TIMEOUT and a stick channel holding a value."""
        if self._last_frame_us is None:
            return False
        if now_us - self._last_frame_us > self.config.fs_timeout_s * 1e6:
            return False
        return any(self.pwm(ch, now_us) is not None for ch in self._stick_channels())

    def throttle_pwm(self, now_us: int) -> int | None:
        return self.pwm(self.config.throttle_channel, now_us)

    def sticks(self, now_us: int) -> Sticks | None:
        """The pilot's sticks, or None when no input is present. A stick channel without a
        value reads centred (the throttle at mid stick)."""
        if not self.present(now_us):
            return None
        c = self.config
        roll = self.pwm(c.roll_channel, now_us)
        pitch = self.pwm(c.pitch_channel, now_us)
        yaw = self.pwm(c.yaw_channel, now_us)
        thr = self.pwm(c.throttle_channel, now_us)
        thr_cal = c.cal(c.throttle_channel)
        mid = min(max(thr_cal.range(thr_cal.trim_pwm), 0.05), 0.95)
        return Sticks(
            right=0.0 if roll is None else c.cal(c.roll_channel).angle(roll),
            # pitch stick forward is a low PWM on a normal channel: nose down
            forward=0.0 if pitch is None else -c.cal(c.pitch_channel).angle(pitch),
            yaw_right=0.0 if yaw is None else c.cal(c.yaw_channel).angle(yaw),
            throttle=mid if thr is None else thr_cal.range(thr),
            throttle_mid=mid,
        )

    def mode_switch(self, now_us: int) -> int | None:
        """The flight-mode switch position 1..6, once stable for 0.2 s (None: no valid pulse)."""
        ch = self.config.mode_channel
        if not ch:
            return None
        pwm = self.pwm(ch, now_us)
        raw = None if pwm is None else mode_switch_position(pwm)
        if raw != self._switch_raw:
            self._switch_raw = raw
            self._switch_since_us = now_us
        if raw is None or now_us - self._switch_since_us < _SWITCH_DEBOUNCE_US:
            return None
        return raw
