"""The onboard battery monitor: ArduPilot's AP_BattMonitor (analog power module) and failsafe.

The monitor sees what a flight controller sees: the two analog pins of the power module (volts
on the voltage pin and on the current pin, :func:`cvpp_sitl.model.battery.power_module_pins`),
never the pack's state of charge. From them, each control period:

- voltage = pin volts x ``BATT_VOLT_MULT``; current = (pin volts - ``BATT_AMP_OFFSET``) x
  ``BATT_AMP_PERVLT`` (``BATT_MONITOR`` 4; with 3 there is no current, so no consumption);
- consumed charge [mAh] and energy [Wh]: the current and the power integrated over time;
- remaining = 100 % x (1 - consumed / ``BATT_CAPACITY``), and the time remaining at the recent
  (filtered) current;
- the pack's internal resistance, estimated as AP_BattMonitor does from the voltage change
  that comes with a change of current (against 0.5 s low-passed voltage and current, weighted
  by how large the change is, and never more than the drop below the highest voltage seen per
  amp above its current), and the resting voltage = voltage + current x resistance
  (``BATT_FS_VOLTSRC`` 1 compares that one);
- failsafe levels, as AP_BattMonitor: LOW when the voltage stays below ``BATT_LOW_VOLT`` for
  ``BATT_LOW_TIMER`` seconds or less than ``BATT_LOW_MAH`` remains; CRITICAL likewise with
  ``BATT_CRT_*``. A level only rises; it clears with a reboot. What a failsafe does
  (``BATT_FS_LOW_ACT`` / ``BATT_FS_CRT_ACT``) is the commander's
  (:mod:`cvpp_sitl.autopilot.safety`).

Pure: time comes in as ``now_us``; units SI except mAh, Wh and %, the units of the parameters
and of BATTERY_STATUS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

__all__ = ["BatteryConfig", "BatteryLevel", "BatteryMonitor", "MONITOR_OFF", "MONITOR_VOLTAGE",
           "MONITOR_VOLTAGE_CURRENT"]

MONITOR_OFF, MONITOR_VOLTAGE, MONITOR_VOLTAGE_CURRENT = 0, 3, 4  # BATT_MONITOR values
_CURRENT_FILTER_S = 10.0  # time constant of the current used for the time remaining
_SAG_FILTER_S = 0.5  # time constant of the voltage and current the sag is measured against
_SAG_GAIN = 0.1  # weight of one estimate per unit of current change over the largest current
_MAX_GAP_US = 1_000_000  # readings farther apart are not integrated (a restart, not a flight)


class BatteryLevel(IntEnum):
    """Battery failsafe level (AP_BattMonitor::Failsafe)."""

    NONE = 0
    LOW = 1
    CRITICAL = 2


@dataclass(frozen=True)
class BatteryConfig:
    """The BATT_* parameters (V, mAh, s)."""

    monitor: int = MONITOR_VOLTAGE_CURRENT  # BATT_MONITOR
    capacity_mah: float = 5000.0  # BATT_CAPACITY
    low_volt: float = 10.5  # BATT_LOW_VOLT; 0 = off
    critical_volt: float = 0.0  # BATT_CRT_VOLT
    low_mah: float = 0.0  # BATT_LOW_MAH; remaining below this
    critical_mah: float = 0.0  # BATT_CRT_MAH
    low_timer_s: float = 10.0  # BATT_LOW_TIMER
    sag_compensated: bool = False  # BATT_FS_VOLTSRC 1
    arm_volt: float = 0.0  # BATT_ARM_VOLT
    arm_mah: float = 0.0  # BATT_ARM_MAH
    volt_mult: float = 10.1  # BATT_VOLT_MULT
    amp_per_volt: float = 17.0  # BATT_AMP_PERVLT
    amp_offset_v: float = 0.0  # BATT_AMP_OFFSET
    low_action: int = 0  # BATT_FS_LOW_ACT (the commander maps the number)
    critical_action: int = 0  # BATT_FS_CRT_ACT

    def __post_init__(self) -> None:
        if self.monitor not in (MONITOR_OFF, MONITOR_VOLTAGE, MONITOR_VOLTAGE_CURRENT):
            raise ValueError(f"BATT_MONITOR must be 0, 3 or 4, got {self.monitor!r}")
        for name in ("capacity_mah", "low_volt", "critical_volt", "low_mah", "critical_mah",
                     "low_timer_s", "arm_volt", "arm_mah", "volt_mult", "amp_per_volt"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"battery {name} must be a finite number >= 0, got {v!r}")
        if not math.isfinite(self.amp_offset_v):
            raise ValueError("BATT_AMP_OFFSET must be finite")

    @property
    def has_current(self) -> bool:
        return self.monitor == MONITOR_VOLTAGE_CURRENT


class BatteryMonitor:
    """One battery monitor instance (ArduPilot's BATT_); see the module docstring."""

    def __init__(self, config: BatteryConfig | None = None) -> None:
        self.config = config or BatteryConfig()
        self.voltage_v = 0.0
        self.current_a: float | None = None
        self.consumed_mah = 0.0
        self.consumed_wh = 0.0
        self.resistance_ohm = 0.0
        self.level = BatteryLevel.NONE
        self.healthy = False  # a measurement has arrived
        self._last_us: int | None = None
        self._current_filt_a = 0.0
        self._v_ref, self._i_ref = -math.inf, 0.0  # highest voltage seen and its current
        self._v_filt: float | None = None
        self._i_filt = 0.0
        self._i_max = 0.0
        self._low_since_us: int | None = None
        self._crit_since_us: int | None = None
        self._new_level: BatteryLevel | None = None
        self.reason = ""  # "voltage" or "capacity": what raised the level

    @property
    def enabled(self) -> bool:
        return self.config.monitor != MONITOR_OFF

    # --- measurements ------------------------------------------------------------------------
    def measure(self, now_us: int, volt_pin_v: float, curr_pin_v: float) -> None:
        """One reading of the power module's pins at simulated ``now_us``."""
        cfg = self.config
        if not self.enabled:
            return
        v = volt_pin_v * cfg.volt_mult
        i = (curr_pin_v - cfg.amp_offset_v) * cfg.amp_per_volt if cfg.has_current else None
        if not math.isfinite(v) or (i is not None and not math.isfinite(i)):
            return
        if self._last_us is not None and 0 < now_us - self._last_us <= _MAX_GAP_US:
            dt_s = (now_us - self._last_us) * 1e-6
            if i is not None and self.current_a is not None:
                i_mean = 0.5 * (i + self.current_a)
                self.consumed_mah += i_mean * dt_s / 3.6  # A*s -> mAh
                self.consumed_wh += 0.5 * (i * v + self.current_a * self.voltage_v) * dt_s / 3600
                a = min(1.0, dt_s / _CURRENT_FILTER_S)
                self._current_filt_a += a * (i - self._current_filt_a)
                self._update_resistance(v, i, dt_s)
        elif i is not None:
            self._current_filt_a = i
        self._last_us = now_us
        self.voltage_v, self.current_a, self.healthy = v, i, True
        self._check_failsafe(now_us)

    def _update_resistance(self, v: float, i: float, dt_s: float) -> None:
        """Internal resistance from the sag (the module docstring's estimate)."""
        if self._v_filt is None:
            self._v_filt, self._i_filt = v, i
        self._i_max = max(self._i_max, i)
        if v > self._v_ref:
            self._v_ref, self._i_ref = v, i
        delta_i = i - self._i_filt
        if delta_i != 0.0 and self._i_max > 0.0:
            estimate = -(v - self._v_filt) / delta_i
            weight = min(1.0, _SAG_GAIN * abs(delta_i) / self._i_max)
            if estimate > 0.0:
                self.resistance_ohm += weight * (estimate - self.resistance_ohm)
            if self._v_ref > v and i > self._i_ref:
                self.resistance_ohm = min(self.resistance_ohm,
                                          (self._v_ref - v) / (i - self._i_ref))
        a = min(0.5, dt_s / (dt_s + _SAG_FILTER_S))
        self._v_filt += a * (v - self._v_filt)
        self._i_filt += a * (i - self._i_filt)

    # --- derived values ----------------------------------------------------------------------
    @property
    def resting_voltage_v(self) -> float:
        """The voltage without sag: measured + current x estimated resistance."""
        return self.voltage_v + (self.current_a or 0.0) * self.resistance_ohm

    @property
    def remaining_pct(self) -> float | None:
        """Charge remaining of BATT_CAPACITY [%], None without a current sensor or capacity."""
        if not self.config.has_current or self.config.capacity_mah <= 0.0:
            return None
        return min(100.0, max(0.0, 100.0 * (1.0 - self.consumed_mah / self.config.capacity_mah)))

    @property
    def remaining_mah(self) -> float | None:
        if not self.config.has_current or self.config.capacity_mah <= 0.0:
            return None
        return self.config.capacity_mah - self.consumed_mah

    @property
    def time_remaining_s(self) -> float | None:
        """Seconds left at the recent current, None if unknown."""
        left = self.remaining_mah
        if left is None or self._current_filt_a <= 0.1:
            return None
        return max(0.0, left) * 3.6 / self._current_filt_a

    # --- failsafe ----------------------------------------------------------------------------
    def _check_failsafe(self, now_us: int) -> None:
        cfg = self.config
        v = self.resting_voltage_v if cfg.sag_compensated else self.voltage_v
        left = self.remaining_mah
        timer_us = round(cfg.low_timer_s * 1e6)

        def below(threshold: float, since: int | None) -> tuple[bool, int | None]:
            if threshold <= 0.0 or v >= threshold:
                return False, None
            since = now_us if since is None else since
            return now_us - since >= timer_us, since

        crit_v, self._crit_since_us = below(cfg.critical_volt, self._crit_since_us)
        low_v, self._low_since_us = below(cfg.low_volt, self._low_since_us)
        crit_mah = cfg.critical_mah > 0.0 and left is not None and left < cfg.critical_mah
        low_mah = cfg.low_mah > 0.0 and left is not None and left < cfg.low_mah
        level = (BatteryLevel.CRITICAL if crit_v or crit_mah
                 else BatteryLevel.LOW if low_v or low_mah else BatteryLevel.NONE)
        if level > self.level:
            self.level = level
            self._new_level = level
            self.reason = "voltage" if (crit_v if level == BatteryLevel.CRITICAL
                                        else low_v) else "capacity"

    def pop_new_level(self) -> BatteryLevel | None:
        """The failsafe level reached since the last call (None if it did not rise)."""
        level, self._new_level = self._new_level, None
        return level

    def prearm_failure(self) -> str | None:
        """ArduPilot's battery arming checks, or None."""
        cfg = self.config
        if not self.enabled:
            return None
        if not self.healthy:
            return "Battery 1 unhealthy"
        if self.level != BatteryLevel.NONE:
            return f"Battery 1 {self.level.name.lower()} failsafe"
        if cfg.arm_volt > 0.0 and self.voltage_v < cfg.arm_volt:
            return (f"Battery 1 below minimum arming voltage ({self.voltage_v:.2f} V < "
                    f"{cfg.arm_volt:.2f} V)")
        left = self.remaining_mah
        if cfg.arm_mah > 0.0 and left is not None and left < cfg.arm_mah:
            return f"Battery 1 below minimum arming capacity ({left:.0f} mAh < {cfg.arm_mah:.0f})"
        return None

    def announcement(self) -> str:
        """ArduPilot's failsafe sentence: "Battery 1 is low 10.40V used 2300 mAh"."""
        return (f"Battery 1 is {self.level.name.lower()} {self.voltage_v:.2f}V used "
                f"{self.consumed_mah:.0f} mAh")
