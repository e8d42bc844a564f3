"""The flight controller's sensors (model/avionics.py) and navigation filter (control/ekf.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cvpp_sitl.autopilot.vehicle import SimVehicle
from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.avionics import (
    A_GPS_AGE_S,
    A_GPS_NEW,
    A_GPS_POS,
    Avionics,
    AvionicsParams,
    GpsParams,
    ImuParams,
)
from cvpp_sitl.model.params import SimParams, VehicleParams

V = VehicleParams()


def _resting(n=1):
    s = np.zeros((n, pl.NX))
    s[:, pl.QUAT.start] = 1.0
    s[:, pl.ON_GROUND] = 1.0
    return s


def test_imu_at_rest_reads_gravity_up_and_its_noise_follows_the_density():
    imu = ImuParams(gyro_bias_turn_on_rad_s=0.0, accel_bias_turn_on_m_s2=0.0,
                    gyro_bias_walk_rad_s_rt_s=0.0, accel_bias_walk_m_s2_rt_s=0.0)
    av = Avionics(AvionicsParams(imu=imu), physics_hz=1000, control_hz=250, gravity_m_s2=10.0,
                  rng=np.random.default_rng(1))
    s = _resting()
    samples = []
    for _ in range(4000):
        av.imu_step(s, s)
        if av._k_imu == av.div:
            samples.append(av.frame(0, s)[0].copy())
    x = np.concatenate(samples)[:, 0, :]
    np.testing.assert_allclose(x.mean(axis=0), [0, 0, 0, 0, 0, 10.0], atol=3e-3)
    # white noise σ = ND · √(f_s / 2) at f_s = 1 kHz (ICM-42688-P densities)
    assert x[:, 0:3].std(axis=0) == pytest.approx([4.89e-5 * math.sqrt(500)] * 3, rel=0.05)
    assert x[:, 3:6].std(axis=0) == pytest.approx([6.9e-4 * math.sqrt(500)] * 3, rel=0.05)


def test_gps_fixes_arrive_at_their_rate_with_their_lag_and_can_be_lost():
    gps = GpsParams(rate_hz=5, lag_ms=120)
    av = Avionics(AvionicsParams(gps=gps), physics_hz=1000, control_hz=250, gravity_m_s2=10.0)
    s = _resting()
    arrivals = []
    for k in range(0, 2_000_000, 4000):
        frame = av.frame(k, s)[1]
        if frame[0, A_GPS_NEW]:
            arrivals.append((k, frame[0, A_GPS_AGE_S]))
    times = [t for t, _ in arrivals]
    assert times[0] == 120_000 and np.all(np.diff(times) == 200_000)  # 5 Hz, 120 ms late
    assert all(age == pytest.approx(0.12) for _, age in arrivals)
    av.set_fix(False)
    assert not any(av.frame(k, s)[1][0, A_GPS_NEW] for k in range(2_000_000, 3_000_000, 4000))
    av.set_fix(True)
    assert any(av.frame(k, s)[1][0, A_GPS_NEW] for k in range(3_000_000, 3_400_000, 4000))


def test_gps_error_wanders_with_its_configured_size():
    gps = GpsParams(horizontal_noise_m=0.0, vertical_noise_m=0.0)
    errs = []
    for seed in range(40):
        av = Avionics(AvionicsParams(gps=gps), n=25, physics_hz=1000, control_hz=250,
                      gravity_m_s2=10.0, rng=np.random.default_rng(seed))
        frame = None
        for k in range(0, 200_000, 4000):
            f = av.frame(k, _resting(25))[1]
            if f[0, A_GPS_NEW]:
                frame = f.copy()
        errs.append(frame[:, A_GPS_POS])
    e = np.concatenate(errs)
    # the smoothed Gauss-Markov error keeps σ² τ/(τ + τ_s) per axis
    expect = 1.7 * math.sqrt(200 / 220)
    assert e[:, 0].std() == pytest.approx(expect, rel=0.1)
    assert e[:, 2].std() == pytest.approx(3.0 * math.sqrt(200 / 220), rel=0.1)


def test_the_ekf_aligns_on_the_ground_and_then_knows_the_attitude_and_gyro_bias():
    veh = SimVehicle(V, SimParams(control_hz=250))
    k = 0
    while veh.prearm_failure() is not None:
        veh.control_step()
        k += 1
        assert k < 5 * 250, veh.prearm_failure()
    assert k * 4e-3 < 2.0  # ready within 2 s (0.5 s of gyro calibration, 1 s of GPS)
    for _ in range(5 * 250):
        veh.control_step()
    est, sen = veh.est, veh.sensors
    # attitude within the accelerometer bias's tilt (5 mg ~ 0.005 rad) and a heading error
    assert np.abs(est.euler[0, :2]).max() < 0.015
    assert abs(est.euler[0, 2]) < 0.05
    # gyro bias from the boot calibration, to a few 1e-5 rad/s (turn-on bias σ 8.7e-3)
    np.testing.assert_allclose(est.gyro_bias_rad_s[0], sen.imu_bias[0, 0:3], atol=2e-4)
    # the position is the GPS's: within its error of the truth; the height the barometer's
    assert np.linalg.norm(est.est[0, 0:2]) < 4 * 1.7
    assert abs(est.est[0, 2]) < 0.3


def test_the_snapshot_reports_the_estimate_and_the_truth_apart():
    veh = SimVehicle(V, SimParams(control_hz=250))
    for _ in range(500):
        veh.control_step()
    snap = veh.snapshot()
    np.testing.assert_allclose(snap.pos_enu_m, veh.est.est[0, 0:3])
    np.testing.assert_allclose(snap.true_pos_enu_m, veh.plant.state[0:3])
    assert snap.true_accel_flu_m_s2[2] == pytest.approx(10.0, abs=1e-6)  # at rest: +g up
    assert snap.ekf_aligned and snap.gps_ok


def test_simstate_carries_the_truth():
    from cvpp_sitl.link import telemetry
    from cvpp_sitl.link.dialect import mavlink as mav

    veh = SimVehicle(V, SimParams(control_hz=250))
    for _ in range(300):
        veh.control_step()
    snap = veh.snapshot()
    msg = telemetry.encode(mav.MAVLINK_MSG_ID_SIMSTATE, snap)
    assert msg.zacc == pytest.approx(-10.0, abs=1e-4)  # FRD: gravity's reaction is up = −z
    lat, lon, _ = snap.home.lat_deg, snap.home.lon_deg, None
    assert msg.lat == round(lat * 1e7) and msg.lng == round(lon * 1e7)


def test_the_ekf_estimates_the_wind_from_the_drag_and_wind_goes_out():
    from cvpp_sitl.autopilot import commands as lc
    from cvpp_sitl.autopilot.vocabulary import CopterMode
    from cvpp_sitl.link import telemetry
    from cvpp_sitl.link.dialect import mavlink as mav
    from cvpp_sitl.model.params import WindParams

    veh = SimVehicle(V, SimParams(control_hz=250,
                                  wind=WindParams(mean_east_m_s=-4.0, mean_north_m_s=3.0)))
    assert telemetry.encode(mav.MAVLINK_MSG_ID_WIND, veh.snapshot()).speed == 0.0  # none yet
    while veh.prearm_failure() is not None:
        veh.control_step()
    o = lc.Origin(0, 255, 190)
    for cmd in (lc.SetMode(custom_mode=CopterMode.GUIDED, origin=o), lc.Arm(origin=o),
                lc.Takeoff(alt_m=5.0, origin=o)):
        assert veh.handle(cmd).result == 0
    for _ in range(40 * 250):
        veh.control_step()
    # within the accelerometer bias's share (0.049 m/s² ~ 0.5 m/s at 5 m/s of wind)
    np.testing.assert_allclose(veh.est.wind_enu_m_s[0, :2], [-4.0, 3.0], atol=0.8)
    msg = telemetry.encode(mav.MAVLINK_MSG_ID_WIND, veh.snapshot())
    # blowing towards the north-west: it comes FROM the south-east (ArduPilot's convention)
    assert msg.speed == pytest.approx(5.0, abs=0.8)
    assert msg.direction == pytest.approx(math.degrees(math.atan2(4.0, -3.0)) % 360, abs=10)
