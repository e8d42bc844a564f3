"""The battery: the pack and its load (eq. (4)), the onboard monitor, the failsafe.

The load's closed forms come from eqs (4)-(5) with Table 1; the pack from P = (V_oc - I R) I;
the monitor and failsafe from ArduPilot's AP_BattMonitor behaviour (pins, mAh, timers).
"""

import math

import numpy as np
import pytest

from cvpp_sitl.autopilot import commands as lc
from cvpp_sitl.autopilot.battery import BatteryConfig, BatteryLevel, BatteryMonitor
from cvpp_sitl.autopilot.commander import ACCEPTED, Commander
from cvpp_sitl.autopilot.mission import VehicleView
from cvpp_sitl.autopilot.vehicle import SimVehicle
from cvpp_sitl.autopilot.vocabulary import CopterMode
from cvpp_sitl.model.battery import (
    LIPO_OCV_V,
    BatteryPack,
    BatteryParams,
    PowerParams,
    electrical_power_w,
    power_module_pins,
    shaft_power_w,
)
from cvpp_sitl.model.frames import PX4_DEFAULT_HOME
from cvpp_sitl.model.params import VehicleParams

V = VehicleParams()
W0 = 707.7  # experiment 1's omega0 [rad/s]


def test_shaft_power_is_omega0_times_the_drag_torques_of_eq_4():
    a = V.hover_pitch_rad(W0)  # 0.1745 rad: four propellers carry m g
    tau = V.k2_torque * W0**2 + V.k3_torque * W0**2 * a * a + V.k4_torque * W0 * a  # eq. (4)
    assert shaft_power_w(V, [a] * 4, W0) == pytest.approx(4 * tau * W0, rel=1e-12)
    assert shaft_power_w(V, [a] * 4, W0) == pytest.approx(50.5, abs=0.1)  # the docstring's
    assert shaft_power_w(V, [0.0] * 4, 0.0) == 0.0
    p = PowerParams()
    assert electrical_power_w(V, p, [a] * 4, [0.0] * 4, W0) == pytest.approx(
        50.516 / 0.8 + 4 * 0.1 + 2.5, abs=0.01)
    assert electrical_power_w(V, p, [a] * 4, [1.0, -1.0, 0, 0], W0) == pytest.approx(
        electrical_power_w(V, p, [a] * 4, [0.0] * 4, W0) + 2.0)


def test_pack_current_voltage_sag_and_depletion():
    pack = BatteryPack(BatteryParams(cells=3, capacity_ah=5.0, internal_resistance_ohm=0.05))
    v_oc = pack.open_circuit_v
    assert v_oc == pytest.approx(3 * 4.20)
    volts, amps = pack.step(100.0, 1.0)
    assert volts * amps == pytest.approx(100.0)
    assert volts == pytest.approx(v_oc - amps * 0.05)  # sag = I R
    assert pack.used_ah == pytest.approx(amps / 3600.0)
    # more than V_oc^2 / 4R: the pack cannot deliver it; the ESC cuts out
    pack.step(v_oc**2 / (4 * 0.05) + 1.0, 0.01)
    assert pack.depleted and pack.step(10.0, 1.0) == (pytest.approx(pack.open_circuit_v), 0.0)


def test_an_empty_pack_is_depleted_and_the_curve_is_monotonic():
    assert np.all(np.diff(LIPO_OCV_V[:, 1]) > 0)
    pack = BatteryPack(BatteryParams(capacity_ah=0.01, initial_soc_pct=1.0))
    for _ in range(100):
        pack.step(50.0, 1.0)
    assert pack.depleted and pack.soc_pct < 1.0


def monitor(**cfg):
    m = BatteryMonitor(BatteryConfig(**cfg))
    return m


def test_monitor_scales_the_pins_and_counts_charge():
    m = monitor(volt_mult=10.1, amp_per_volt=17.0, capacity_mah=1000.0)
    for k in range(3601):  # one hour at 10 A, 10 Hz readings
        m.measure(k * 1_000_000, *power_module_pins(11.1, 10.0))
    assert m.voltage_v == pytest.approx(11.1) and m.current_a == pytest.approx(10.0)
    assert m.consumed_mah == pytest.approx(10_000.0, rel=1e-9)
    assert m.consumed_wh == pytest.approx(111.0, rel=1e-9)
    assert m.remaining_pct == 0.0
    wrong = monitor(volt_mult=5.05)  # a miscalibrated divider reads half the voltage
    wrong.measure(0, *power_module_pins(12.0, 1.0))
    assert wrong.voltage_v == pytest.approx(6.0)
    voltage_only = monitor(monitor=3)
    voltage_only.measure(0, *power_module_pins(12.0, 1.0))
    assert voltage_only.current_a is None and voltage_only.remaining_pct is None


def test_low_voltage_failsafe_after_the_timer_and_critical_capacity():
    m = monitor(low_volt=10.5, low_timer_s=10.0, critical_mah=500.0, capacity_mah=1000.0)
    for k in range(100):  # 9.9 s below 10.5 V: not yet
        m.measure(k * 100_000, *power_module_pins(10.4, 1.0))
    assert m.level == BatteryLevel.NONE
    m.measure(10_000_000, *power_module_pins(10.4, 1.0))
    assert m.level == BatteryLevel.LOW and m.pop_new_level() == BatteryLevel.LOW
    assert m.announcement().startswith("Battery 1 is low 10.40V used")
    t = 10_000_000
    while m.level != BatteryLevel.CRITICAL:  # 1 A: 500 mAh after 30 minutes
        t += 1_000_000
        m.measure(t, *power_module_pins(10.4, 1.0))
    assert m.remaining_mah < 500.0 and m.pop_new_level() == BatteryLevel.CRITICAL
    m.measure(t + 1_000_000, *power_module_pins(12.6, 0.0))
    assert m.level == BatteryLevel.CRITICAL  # a failsafe never clears by itself


def test_resistance_estimate_and_sag_compensated_voltage():
    pack = BatteryPack(BatteryParams(internal_resistance_ohm=0.05))
    m = monitor(low_volt=0.0)
    t = 0
    for k in range(600):  # 60 s at 10 Hz of a load stepping between 50 and 200 W every 2 s
        load = 200.0 if (k // 20) % 2 else 50.0
        m.measure(t, *power_module_pins(*pack.step(load, 0.1)))
        t += 100_000
    assert m.resistance_ohm == pytest.approx(0.05, rel=0.05)
    assert m.resting_voltage_v == pytest.approx(pack.open_circuit_v, abs=0.05)


def test_vehicle_hover_draws_the_modelled_power_from_its_pack():
    v = SimVehicle()
    while v.prearm_failure() is not None:  # the navigation filter aligns first (1.3 s)
        v.control_step()
    view = v.view()
    v.handle(lc.SetMode(CopterMode.GUIDED, origin=lc.Origin(0, 255, 190)))
    assert v.handle(lc.Arm(origin=lc.Origin(0, 255, 190))).result == ACCEPTED
    v.handle(lc.Takeoff(3.0, origin=lc.Origin(0, 255, 190)))
    while v.now_us < 8_000_000:
        v.control_step()
    del view
    mon = v.commander.safety.battery
    power = v._electrical_power_w
    assert 55.0 < power < 80.0  # hover: ~51 W shaft / 0.8 + servos + avionics
    assert mon.voltage_v * mon.current_a == pytest.approx(power, rel=0.02)
    assert mon.consumed_mah > 0.0 and mon.remaining_pct < 100.0
    snap = v.snapshot()
    assert snap.battery_voltage_v < 12.6 and snap.battery_consumed_mah == mon.consumed_mah


@pytest.mark.parametrize("action, mode", [(1, CopterMode.LAND), (2, CopterMode.RTL),
                                          (7, CopterMode.BRAKE)])
def test_battery_failsafe_actions_in_flight(action, mode):
    c = Commander(PX4_DEFAULT_HOME)
    c.safety.battery.config = BatteryConfig(low_volt=11.0, low_timer_s=0.0, low_action=action)
    ground = VehicleView(np.zeros(3), np.zeros(3), True)
    air = VehicleView(np.array([0.0, 0.0, 10.0]), np.zeros(3), False)
    o = lc.Origin(0, 255, 190)
    c.safety.battery.measure(0, *power_module_pins(12.4, 1.0))
    c.handle(lc.SetMode(CopterMode.GUIDED, origin=o), 0, ground)
    assert c.handle(lc.Arm(origin=o), 0, ground).result == ACCEPTED
    c.handle(lc.Takeoff(10.0, origin=o), 0, ground)
    c.update(10_000, air)
    c.safety.battery.measure(20_000, *power_module_pins(10.9, 6.0))
    c.update(20_000, air)
    assert c.mode == mode and c.armed
    assert any(t.startswith("Battery 1 is low") for _, t in c.pop_texts())


def test_battery_failsafe_on_the_ground_disarms_and_terminate_stops_the_motor():
    o = lc.Origin(0, 255, 190)
    for on_ground, action in ((True, 2), (False, 5)):
        c = Commander(PX4_DEFAULT_HOME)
        c.safety.battery.config = BatteryConfig(low_volt=11.0, low_timer_s=0.0, low_action=action)
        c.safety.battery.measure(0, *power_module_pins(12.4, 1.0))
        where = VehicleView(np.array([0.0, 0.0, 0.0 if on_ground else 10.0]), np.zeros(3),
                            on_ground)
        c.handle(lc.SetMode(CopterMode.GUIDED, origin=o), 0, where)
        assert c.handle(lc.Arm(origin=o), 0, where).result == ACCEPTED
        c.safety.battery.measure(20_000, *power_module_pins(10.9, 6.0))
        c.update(20_000, where)
        assert not c.armed


def test_prearm_battery_checks():
    c = Commander(PX4_DEFAULT_HOME)
    c.safety.battery.config = BatteryConfig(arm_volt=12.0)
    c.safety.battery.measure(0, *power_module_pins(11.5, 0.0))
    ground = VehicleView(np.zeros(3), np.zeros(3), True)
    d = c.handle(lc.Arm(origin=lc.Origin(0, 255, 190)), 0, ground)
    assert d.text.startswith("PreArm: Battery 1 below minimum arming voltage")
    assert math.isclose(c.safety.battery.voltage_v, 11.5)
