"""The onboard fault detector in commanded manoeuvres with the flight controller's sensors (the
default world: IMU, GPS, barometer, magnetometer, EKF), in simulated time.

Healthy stick flight and GUIDED setpoint steps raised suspicions ("FDI: fault detected", then
cleared) and once let a jam be isolated on the wrong propeller. The cause, measured here: the
detector's gyro reading is the mean of the IMU's four 1 kHz samples over a control period, which
the detector took for the rate at the period's end. That is 2 ms late, so each commanded change
of angular acceleration (a lean step of the sticks reaches 1000 rad/s³) left a residual of τ·ȧ,
up to 24σ. The detector now predicts the reading it gets (a window mean: ``FdiNoise.
gyro_window_s``), and the rest of its model error grows with the angular accelerations it
predicts (``FdiConfig.moment_model_error``). The box flights by the sticks in each mode are in
tests/test_stick_flight.py.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_stick_flight import ORIGIN, box, ready_vehicle

from cvpp_sitl.autopilot import commands as lc
from cvpp_sitl.autopilot.vehicle import SimVehicle, VehicleOptions
from cvpp_sitl.autopilot.vocabulary import CopterMode
from cvpp_sitl.control.fdi import STATUS_HEALTHY, FaultDetector, FdiConfig
from cvpp_sitl.model.params import FaultSpec

CTL_HZ = 250


def test_the_detector_is_told_how_each_world_reads_the_gyro():
    # the IMU's samples averaged over a control period: a window of one period, half of the
    # previous interval's moments in the change between readings; the paper's state sensors
    # sample the rate at the update's time
    imu = SimVehicle().fdi
    assert imu.noise.gyro_window_s == pytest.approx(1.0 / CTL_HZ)
    assert imu.params.gyro_lag == pytest.approx(0.5)
    state = SimVehicle(options=VehicleOptions(sensors="state")).fdi
    assert state.noise.gyro_window_s == 0.0 and state.params.gyro_lag == 0.0
    with pytest.raises(ValueError, match="gyro_window_s"):
        replace(imu.noise, gyro_window_s=-1.0)
    with pytest.raises(ValueError, match="moment_model_error"):
        FdiConfig(moment_model_error=float("nan"))


def stick_flight(mode, duration_s, *, fault=None, fault_at_s=None, gyro_window_s=None):
    """The box of test_stick_flight by the sticks, recording the largest residual of p and q in
    units of the σ the detector decides with. ``gyro_window_s`` overrides what the detector is
    told about its gyro reading (0: the old code's point sample)."""
    v = ready_vehicle()
    if gyro_window_s is not None:
        v.fdi = FaultDetector(v.vehicle, replace(v.fdi.noise, gyro_window_s=gyro_window_s),
                              control_hz=CTL_HZ)
    assert v.handle(lc.SetMode(custom_mode=mode, origin=ORIGIN)).result == 0
    script = box(mode)
    t0_us, k0 = v.now_us, v._k
    texts, worst = [], 0.0
    while v.now_us - t0_us < duration_s * 1e6:
        t = (v.now_us - t0_us) * 1e-6
        if (v._k - k0) % 25 == 0:
            v.handle(lc.ManualControl(*script(t, v.plant.state), origin=ORIGIN))
            if v._k == k0:
                assert v.handle(lc.Arm(origin=ORIGIN)).result == 0
        if fault is not None and v._k - k0 == round(fault_at_s * CTL_HZ):
            v.set_fault(fault)
        v.control_step()
        o = v.fdi.out[0]
        if t > 3.0 and fault is None:
            worst = max(worst, float(np.max(np.abs(o["residual_rad_s2"][:2])
                                            / o["residual_sigma_rad_s2"])))
        texts += [text for _, text in v.pop_texts()]
    return v, texts, worst


def test_a_lean_step_by_the_sticks_stays_within_the_residual_noise():
    # climb, the East leg at full lean from 10 s and the brake at 15 s (POSHOLD: the stick is
    # a lean, the sharpest of the pilot modes)
    cfg = FdiConfig()
    _, texts, worst = stick_flight(CopterMode.POSHOLD, 17.0)
    print(f"largest residual {worst:.2f} sigma")
    assert worst < cfg.first_sigma  # measured: 1.36σ (suspicion at 7σ)
    assert not [t for t in texts if t.startswith("FDI: fault detected")], texts
    # the cause: told its reading is a sample at the update's time, the same flight's residual
    # passes the suspicion threshold at the lean steps (measured: 24σ)
    _, texts, late = stick_flight(CopterMode.POSHOLD, 17.0, gyro_window_s=0.0)
    print(f"... taken for a point sample: {late:.2f} sigma")
    assert late > cfg.detect_sigma
    assert [t for t in texts if t.startswith("FDI: fault detected")]


def guided_steps(seed: int, *, fault=None, fault_at_s=None, steps=6, hold_s=5.0):
    """GUIDED: take off to 5 m, then every ``hold_s`` a new setpoint, alternately a position
    within ±12 m and 3-10 m up and a velocity within ±3 m/s (±1 m/s vertically), drawn from
    ``seed``. Returns the vehicle and its STATUSTEXTs."""
    rng = np.random.default_rng(seed)
    plan = []
    for k in range(steps):
        if k % 2 == 0:
            plan.append(lc.PositionTarget(
                pos_enu_m=tuple(rng.uniform([-12, -12, 3], [12, 12, 10])), origin=ORIGIN))
        else:
            plan.append(lc.PositionTarget(
                vel_enu_m_s=tuple(rng.uniform([-3, -3, -1], [3, 3, 1])), origin=ORIGIN))
    v = ready_vehicle()
    for cmd in (lc.SetMode(custom_mode=CopterMode.GUIDED, origin=ORIGIN), lc.Arm(origin=ORIGIN),
                lc.Takeoff(alt_m=5.0, origin=ORIGIN)):
        assert v.handle(cmd).result == 0, cmd
    start, every = 12 * CTL_HZ, round(hold_s * CTL_HZ)
    texts = []
    for k in range(start + steps * every):
        if k >= start and (k - start) % every == 0:
            v.handle(plan[(k - start) // every])
        if fault is not None and k == round(fault_at_s * CTL_HZ):
            v.set_fault(fault)
        v.control_step()
        texts += [text for _, text in v.pop_texts()]
    return v, texts


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_guided_setpoint_steps_raise_no_fault_suspicion(seed):
    # before the fix each of these said "FDI: fault detected" at the first step (12.03 s) and
    # again at most later ones
    v, texts = guided_steps(seed)
    assert not [t for t in texts if t.startswith("FDI: fault detected")], texts
    assert v.fdi.out["status"][0] == STATUS_HEALTHY and not v.plant.crashed


def check_isolated(v, texts, prop):
    iso = v.fdi.isolated()
    assert iso is not None, texts
    assert iso[0] == prop, (iso, texts)
    assert abs(iso[1] - v.plant.fault.angle_rad) <= 0.01, (iso, v.plant.fault)
    assert not v.plant.crashed, texts


@pytest.mark.parametrize("at_s", [10.02, 15.5])
@pytest.mark.parametrize("prop", [1, 2, 3, 4])
def test_a_jam_mid_manoeuvre_is_isolated_on_its_propeller(prop, at_s):
    # POSHOLD box: 10.02 s is 20 ms into the East leg's full-lean step, 15.5 s in the brake
    # after it. Before the fix the detector was in a (false) suspicion at 15.5 s and isolated
    # the jam on propeller 3 as propeller 1 at -0.314 rad, and the vehicle crashed.
    v, texts, _ = stick_flight(CopterMode.POSHOLD, at_s + 3.0, fault=FaultSpec(prop, kind="jam"),
                               fault_at_s=at_s)
    check_isolated(v, texts, prop)


@pytest.mark.parametrize("prop", [1, 2, 3, 4])
def test_a_jam_during_a_guided_step_is_isolated_on_its_propeller(prop):
    # 0.1 s after the first setpoint step, while the vehicle leans into it (earlier, at 60 ms,
    # propellers 2 and 4 freeze at 0.026 rad, below the admissible range: the vehicle is lost
    # with the oracle's knowledge too)
    v, texts = guided_steps(1, fault=FaultSpec(prop, kind="jam"), fault_at_s=12.1, steps=2)
    check_isolated(v, texts, prop)


@pytest.mark.parametrize("torque", [(0.0, 0.05, 0.0), (-0.05, 0.0, 0.0)])
def test_a_kick_of_the_soaks_largest_torque_raises_no_suspicion(torque):
    # The false-alarm soak's kicks reach 0.05 N·m (0.4 rad/s² on roll or pitch): a torque the
    # detector must not take for a fault. With the 0.005 rad/s floor two such kicks in an hour
    # of the default world's soak reached 7.1σ (cvpp-sitl montecarlo --healthy-hours 1
    # --sensors avionics); at 0.007 rad/s the soak peaks at 5.3σ.
    from cvpp_sitl.model.disturbance import Kick

    v = ready_vehicle(kicks=(Kick(round(20e6), round(0.15e6), (0.0, 0.0, 0.0), torque),))
    for cmd in (lc.SetMode(custom_mode=CopterMode.GUIDED, origin=ORIGIN), lc.Arm(origin=ORIGIN),
                lc.Takeoff(alt_m=5.0, origin=ORIGIN)):
        assert v.handle(cmd).result == 0, cmd
    texts, worst = [], 0.0
    while v.now_us < 23e6:
        v.control_step()
        o = v.fdi.out[0]
        if v.now_us > 19e6:
            worst = max(worst, float(np.max(np.abs(o["residual_rad_s2"][:2])
                                            / o["residual_sigma_rad_s2"])))
        texts += [text for _, text in v.pop_texts()]
    print(f"largest residual around the kick {worst:.2f} sigma")
    assert not [t for t in texts if t.startswith("FDI: fault detected")], texts
    assert worst < FdiConfig().detect_sigma - 1.0
