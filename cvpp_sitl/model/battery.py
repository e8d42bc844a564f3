"""The battery pack and what draws on it: the central motor, the pitch servos, the avionics.

World side: the pack's true state of charge lives here; the flight controller sees only the
power module's two analog pins (:func:`power_module_pins`), as ArduPilot's analog monitor does.

Load, per control period:

- the central motor's shaft power P_shaft = ω0 · Σ τ_i, with τ_i = k2 ω0² + k3 ω0² α_i² + k4 ω0 α_i
  the drag torque of propeller i (eq. (4); each τ_i clamped at >= 0, a propeller never drives
  the motor), drawn from the pack through the motor and ESC at ``motor_efficiency``
  (P_elec = P_shaft / η). The rotor inertia is not modelled (Table 1 has none), so changing ω0
  costs no extra power;
- each pitch servo: ``servo_hold_w`` plus ``servo_w_per_rad_s`` per rad/s of slew;
- the avionics (flight controller, GPS, radios): ``avionics_w``.

Pack: ``cells`` lithium-polymer cells in series with the open-circuit voltage per cell a function
of the state of charge (:data:`LIPO_OCV_V`, a typical low-rate discharge curve of a LiPo cell) and
an internal resistance R. For a load power P the current solves P = (V_oc − I R) I, the smaller
root I = (V_oc − sqrt(V_oc² − 4 R P)) / (2 R); the terminal voltage sags to V_oc − I R. A pack
that cannot deliver P (V_oc² < 4 R P), or whose cells fall below ``cutoff_cell_v`` under load,
or that is empty, is *depleted*: the ESC cuts out and the central motor stops (the caller
commands ω0 = 0), as a real vehicle falls when its battery dies.

Defaults: a 3S 5000 mAh pack, 45 mΩ (15 mΩ a cell, a common figure for such packs), an 80 %
motor and ESC, 2.5 W of avionics (a flight controller, GPS and telemetry radio at 5 V, 0.5 A),
0.1 W per servo at rest and 1 W per rad/s of slew (digital micro servos at 5 V). They are
assumptions from common hardware, not measurements of the paper's vehicle (the paper has no
power figures). At hover on experiment 1's ω0 = 707.7 rad/s the shaft power is about 51 W
(`tests/test_battery.py` checks eq. (4) against it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .params import VehicleParams

__all__ = ["LIPO_OCV_V", "BatteryParams", "PowerParams", "BatteryPack", "shaft_torque_nm",
           "shaft_power_w", "electrical_power_w", "power_module_pins",
           "POWER_MODULE_VOLT_DIVIDER", "POWER_MODULE_AMPS_PER_VOLT"]

#: Open-circuit voltage of one LiPo cell [V] against state of charge [%] (typical curve).
LIPO_OCV_V = np.array([
    (0.0, 3.27), (5.0, 3.50), (10.0, 3.62), (20.0, 3.70), (30.0, 3.75), (40.0, 3.79),
    (50.0, 3.83), (60.0, 3.87), (70.0, 3.92), (80.0, 3.97), (90.0, 4.07), (100.0, 4.20),
])
#: The simulated power module: battery volts per pin volt, amps per pin volt (a "Power
#: Module 90A", the hardware behind ArduPilot's BATT_VOLT_MULT and BATT_AMP_PERVLT defaults).
POWER_MODULE_VOLT_DIVIDER = 10.1
POWER_MODULE_AMPS_PER_VOLT = 17.0


@dataclass(frozen=True)
class BatteryParams:
    """The pack: cells in series, capacity [Ah], internal resistance [Ω], initial charge."""

    cells: int = 3
    capacity_ah: float = 5.0
    internal_resistance_ohm: float = 0.045
    initial_soc_pct: float = 100.0
    cutoff_cell_v: float = 3.0  # the ESC cuts out below this per cell under load

    def __post_init__(self) -> None:
        if not (isinstance(self.cells, int) and 1 <= self.cells <= 14):
            raise ValueError(f"battery cells must be 1..14, got {self.cells!r}")
        if not (math.isfinite(self.capacity_ah) and self.capacity_ah > 0.0):
            raise ValueError(f"battery capacity must be > 0 Ah, got {self.capacity_ah!r}")
        if not (math.isfinite(self.internal_resistance_ohm)
                and self.internal_resistance_ohm >= 0.0):
            raise ValueError("battery internal resistance must be >= 0 ohm, got "
                             f"{self.internal_resistance_ohm!r}")
        if not 0.0 <= self.initial_soc_pct <= 100.0:
            raise ValueError(f"initial state of charge must be 0..100 %, got "
                             f"{self.initial_soc_pct!r}")
        if not 0.0 < self.cutoff_cell_v < LIPO_OCV_V[-1, 1]:
            raise ValueError(f"cutoff voltage must be in (0, 4.2) V, got {self.cutoff_cell_v!r}")


@dataclass(frozen=True)
class PowerParams:
    """What draws on the pack besides the shaft: motor efficiency, servos, avionics."""

    motor_efficiency: float = 0.8  # shaft over electrical power of motor and ESC
    avionics_w: float = 2.5
    servo_hold_w: float = 0.1  # each of the four pitch servos at rest
    servo_w_per_rad_s: float = 1.0  # each servo, per rad/s of slew

    def __post_init__(self) -> None:
        if not 0.0 < self.motor_efficiency <= 1.0:
            raise ValueError(f"motor efficiency must be in (0, 1], got {self.motor_efficiency!r}")
        for name in ("avionics_w", "servo_hold_w", "servo_w_per_rad_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")


def shaft_torque_nm(vehicle: VehicleParams, pitch_rad, omega0_rad_s: float) -> float:
    """Σ τ_i of eq. (4) [N·m]: the torque the central motor delivers to the four rotors."""
    w = float(omega0_rad_s)
    b2, b3, b4 = vehicle.b2(w), vehicle.b3(w), vehicle.b4(w)  # eq. (5)
    return sum(max(0.0, b2 + b3 * a * a + b4 * a) for a in map(float, pitch_rad))


def shaft_power_w(vehicle: VehicleParams, pitch_rad, omega0_rad_s: float) -> float:
    """The central motor's shaft power ω0 · Σ τ_i [W] (ω0 >= 0)."""
    w = max(0.0, float(omega0_rad_s))
    return w * shaft_torque_nm(vehicle, pitch_rad, w)


def electrical_power_w(vehicle: VehicleParams, power: PowerParams, pitch_rad, pitch_rate_rad_s,
                       omega0_rad_s: float, shaft_w: float | None = None) -> float:
    """Everything the pack supplies [W]: motor (through its efficiency), servos, avionics.
    ``shaft_w``: the shaft power if already computed."""
    servo = sum(power.servo_hold_w + power.servo_w_per_rad_s * abs(float(r))
                for r in pitch_rate_rad_s)
    if shaft_w is None:
        shaft_w = shaft_power_w(vehicle, pitch_rad, omega0_rad_s)
    return shaft_w / power.motor_efficiency + servo + power.avionics_w


def power_module_pins(voltage_v: float, current_a: float) -> tuple[float, float]:
    """The analog power module: (voltage-pin volts, current-pin volts) for the pack's
    terminal voltage and current."""
    return voltage_v / POWER_MODULE_VOLT_DIVIDER, current_a / POWER_MODULE_AMPS_PER_VOLT


class BatteryPack:
    """The pack's state: charge drawn, and the last terminal voltage and current."""

    def __init__(self, params: BatteryParams | None = None) -> None:
        self.params = params or BatteryParams()
        p = self.params
        self.used_ah = p.capacity_ah * (1.0 - p.initial_soc_pct / 100.0)
        self.current_a = 0.0
        self.voltage_v = self.open_circuit_v
        self.depleted = self.soc_pct <= 0.0

    def set_resistance(self, resistance_ohm: float) -> None:
        """SIM_BATT_RES changed in flight."""
        p = self.params
        self.params = BatteryParams(p.cells, p.capacity_ah, float(resistance_ohm),
                                    p.initial_soc_pct, p.cutoff_cell_v)

    @property
    def soc_pct(self) -> float:
        """True state of charge [%]."""
        p = self.params
        return max(0.0, 100.0 * (1.0 - self.used_ah / p.capacity_ah))

    @property
    def open_circuit_v(self) -> float:
        soc = self.soc_pct
        return self.params.cells * float(np.interp(soc, LIPO_OCV_V[:, 0], LIPO_OCV_V[:, 1]))

    def step(self, power_w: float, dt_s: float) -> tuple[float, float]:
        """Supply ``power_w`` for ``dt_s``; returns (terminal voltage [V], current [A])."""
        p = self.params
        if self.depleted:
            self.current_a, self.voltage_v = 0.0, self.open_circuit_v
            return self.voltage_v, 0.0
        v_oc = self.open_circuit_v
        r = p.internal_resistance_ohm
        power_w = max(0.0, float(power_w))
        if r == 0.0:
            current = power_w / v_oc
        else:
            disc = v_oc * v_oc - 4.0 * r * power_w
            if disc < 0.0:  # more than the pack can give (its maximum is V_oc² / 4R)
                self._deplete(v_oc)
                return self.voltage_v, 0.0
            current = (v_oc - math.sqrt(disc)) / (2.0 * r)
        voltage = v_oc - current * r
        self.used_ah += current * dt_s / 3600.0
        self.current_a, self.voltage_v = current, voltage
        if self.soc_pct <= 0.0 or voltage < p.cells * p.cutoff_cell_v:
            self._deplete(self.open_circuit_v)
        return self.voltage_v, self.current_a

    def _deplete(self, v_oc: float) -> None:
        self.depleted = True
        self.current_a, self.voltage_v = 0.0, v_oc
