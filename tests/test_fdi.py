"""The onboard fault detector: detection, isolation and estimation of a stuck pitch (issue 9).

Flights on the nonlinear plant in simulated time: each fault kind on each propeller, with the
paper's 20 dB noise, must be found (the right propeller, c within 0.01 rad) and survived; healthy
flight must raise nothing; a fault present before take-off must fail the pre-flight sweep.
"""

import math
from pathlib import Path

import numpy as np
import pytest

from cvpp_sitl.apps.flight import FlightOptions, fly
from cvpp_sitl.autopilot.mission import load_mission
from cvpp_sitl.control.fdi import (
    PROBE_PATTERN,
    STATUS_HEALTHY,
    FaultDetector,
    FdiConfig,
    FdiNoise,
    observer_gains,
    observer_noise,
)
from cvpp_sitl.model.params import (
    ActuatorSensorParams,
    FaultSpec,
    NoiseParams,
    SimParams,
    VehicleParams,
)
from cvpp_sitl.model.sensors import NA

ROOT = Path(__file__).resolve().parent.parent
SQUARE = load_mission(ROOT / "missions" / "square.plan")
V = VehicleParams()
NOISY = SimParams(control_hz=250, noise=NoiseParams(snr_db=20.0))


@pytest.fixture(scope="module")
def gains():
    from cvpp_sitl.control.synthesis import default_gains

    return default_gains(V)


def flight(gains, fault, *, leg_s=12.0, sim=NOISY, seed=3, knowledge="detect", sensors="state",
           **kw):
    # The paper's noisy full-state sensors (20 dB) unless told: the detector's figures in
    # docs/fdi.md are measured on them; test_detection_with_the_flight_controllers_sensors flies
    # the avionics.
    return fly(SQUARE, vehicle=V, sim=sim, gains=gains,
               options=FlightOptions(fault=fault, fault_at_leg_s=leg_s, hover_s=0.0, seed=seed,
                                     fault_knowledge=knowledge, max_time_s=90.0,
                                     sensors=sensors), **kw)


# --- the thresholds come from the declared noise -------------------------------------------------

def test_observer_gains_place_a_double_pole_and_noise_follows_the_gyro_sigma():
    dt = 0.004
    kw, kd = observer_gains(8.0, dt)
    M = (np.eye(2) - np.array([[kw], [kd]]) @ np.array([[1.0, 0.0]])) @ np.array(
        [[1.0, dt], [0.0, 1.0]])
    p = math.exp(-2 * math.pi * 8.0 * dt)
    assert np.allclose(np.linalg.eigvals(M), [p, p], atol=1e-6)
    _, s1 = observer_noise(kw, kd, dt, 0.01)
    _, s2 = observer_noise(kw, kd, dt, 0.02)
    assert s2 == pytest.approx(2 * s1)  # linear in the gyro's σ


def test_thresholds_scale_with_the_declared_sensor_noise():
    quiet = FaultDetector(V, FdiNoise.of(NoiseParams(snr_db=40.0)))
    loud = FaultDetector(V, FdiNoise.of(NoiseParams(snr_db=20.0)))
    # 20 dB is ten times the gyro σ of 40 dB; the floor (model error, disturbance torques)
    # keeps 40 dB from going to 0: the residual's σ follows the gyro σ ⊕ the floor
    floor = FdiConfig().gyro_sigma_floor_rad_s
    assert loud.residual_sigma_rad_s2 / quiet.residual_sigma_rad_s2 == pytest.approx(
        math.hypot(0.02, floor) / math.hypot(0.002, floor))
    assert loud.residual_sigma_rad_s2 > 2.5 * quiet.residual_sigma_rad_s2
    sim = [FdiNoise.of(NoiseParams(snr_db=20.0), ActuatorSensorParams()).gyro_std_rad_s,
           NoiseParams(snr_db=20.0).sigma()["rate_rad_s"]]
    assert sim[0] == sim[1]


def test_probe_is_a_pure_yaw_moment():
    # Σ pattern = 0 (no thrust), 1/3 and 2/4 move together (no roll or pitch moment), and the
    # yaw moment u4 = −τ1 + τ2 − τ3 + τ4 gets every share with the same sign.
    assert PROBE_PATTERN.sum() == 0
    assert PROBE_PATTERN[0] == PROBE_PATTERN[2] and PROBE_PATTERN[1] == PROBE_PATTERN[3]
    assert np.all(PROBE_PATTERN * np.array([-1, 1, -1, 1]) > 0)


def test_a_quiet_healthy_hover_never_leaves_healthy():
    det = FaultDetector(V, FdiNoise.of(NoiseParams()), config=FdiConfig())
    w0 = 707.7
    a = V.hover_pitch_rad(w0)
    det.seed_servo_model(np.full((1, 4), a))
    est = np.zeros((1, 16))
    est[0, 2], est[0, 6], est[0, 13] = 5.0, 1.0, w0
    act = np.full((1, NA), np.nan)
    act[0, 0] = 4 * (V.k2_torque * w0**2 + V.k3_torque * w0**2 * a * a + V.k4_torque * w0 * a)
    cmd = np.full((1, 4), a)
    for k in range(2500):  # 10 s
        det.command(cmd)
        out = det.update(k * 4000, np.zeros((1, 3)), np.zeros(1), est, act)
        assert out["status"][0] == STATUS_HEALTHY
        cmd = det.probe(np.full((1, 4), a))
    assert abs(out["probe_rad"][0]) == FdiConfig().probe_amplitude_rad  # probing while flying


# --- faults in flight ----------------------------------------------------------------------------

@pytest.mark.parametrize("fault", [
    FaultSpec(1, 0.25, "jam-at"),
    FaultSpec(2, kind="jam"),
    FaultSpec(3, 0.08, "runaway"),
    FaultSpec(4, kind="runaway"),  # hard-over to +α_sat: beyond what the stuck law can hold
])
def test_each_kind_on_each_propeller_is_found_and_estimated(gains, fault):
    res = flight(gains, fault)
    s = res.summary()
    assert s["fault_kind"] == fault.kind and s["true_prop"] == fault.prop
    assert s["false_alarms"] == 0
    assert s["isolated_prop"] == fault.prop
    assert abs(s["angle_error_rad"]) <= 0.01
    assert s["detection_delay_s"] <= 0.25 and s["isolation_delay_s"] <= 0.3
    if fault.angle_rad is None and fault.kind == "runaway":
        assert s["true_angle_rad"] == pytest.approx(V.pitch_limit_rad)
    else:
        assert res.mission_complete and not res.crashed


def test_servo_feedback_isolates_within_a_few_updates(gains):
    sim = SimParams(control_hz=250, noise=NoiseParams(snr_db=20.0),
                    actuator_sensors=ActuatorSensorParams(servo_feedback=True))
    s = flight(gains, FaultSpec(3, 0.12, "jam-at"), sim=sim).summary()
    assert s["isolated_prop"] == 3 and s["isolation_delay_s"] <= 0.03
    assert abs(s["angle_error_rad"]) <= 0.01


def test_an_intermittent_fault_is_isolated_and_the_belief_latches(gains):
    fault = FaultSpec(2, kind="intermittent", schedule_s=((0.0, 1.5), (2.5, 4.0)))
    res = flight(gains, fault, leg_s=5.0)
    s = res.summary()
    assert s["isolated_prop"] == 2 and s["isolation_delay_s"] <= 0.5
    assert res.mission_complete and not res.crashed


def test_oracle_is_told_at_once_and_runs_no_detector(gains):
    s = flight(gains, FaultSpec(1, 0.2), knowledge="oracle").summary()
    assert s["fault_detected_s"] is None and s["false_alarms"] is None
    assert s["stuck_prop"] == 1 and s["stuck_angle_rad"] == pytest.approx(0.2)
    assert s["mission_complete"]


def test_healthy_noisy_flight_raises_nothing(gains):
    s = fly(SQUARE, vehicle=V, sim=NOISY, gains=gains,
            options=FlightOptions(hover_s=20.0, seed=11, sensors="state")).summary()
    assert s["false_alarms"] == 0 and s["fault_onset_s"] is None
    assert s["mission_complete"] and s["stuck_prop"] is None


# --- the flight controller's own sensors (the default world: IMU, GPS, baro, mag and the EKF) --
#
# The detector reads the mean of the IMU's gyro samples over each control period and the EKF's
# state; its thresholds follow from the IMU's declared noise density (FdiNoise), not from a
# figure tuned for the paper's state sensors.

AVIONICS = SimParams(control_hz=250)


@pytest.mark.parametrize("fault", [
    FaultSpec(2, 0.15, "jam-at"),
    FaultSpec(3, kind="jam"),
    FaultSpec(4, 0.06, "runaway"),
])
def test_detection_with_the_flight_controllers_sensors(gains, fault):
    res = flight(gains, fault, sim=AVIONICS, sensors="avionics")
    s = res.summary()
    assert s["sensors"] == "avionics" and s["false_alarms"] == 0
    assert s["isolated_prop"] == fault.prop
    assert abs(s["angle_error_rad"]) <= 0.01
    assert s["detection_delay_s"] <= 0.25 and s["isolation_delay_s"] <= 0.3
    assert res.mission_complete and not res.crashed


def test_the_avionics_thresholds_follow_the_imu_noise_density(gains):
    from dataclasses import replace

    from cvpp_sitl.autopilot.vehicle import SimVehicle, VehicleOptions
    from cvpp_sitl.model.avionics import AvionicsParams

    def detector(scale):
        imu = AvionicsParams().imu
        av = AvionicsParams(imu=replace(imu, gyro_noise_density_rad_s_rt_hz=scale
                                        * imu.gyro_noise_density_rad_s_rt_hz))
        veh = SimVehicle(V, AVIONICS, gains=gains, avionics=av,
                         options=VehicleOptions(sensors="avionics"))
        return veh.fdi

    one, noisy = detector(1.0), detector(40.0)
    # the declared density over the IMU's bandwidth, averaged over the 4 samples of a period
    density = AvionicsParams().imu.gyro_noise_density_rad_s_rt_hz
    assert one.noise.gyro_std_rad_s == pytest.approx(density * math.sqrt(1000 / 2) / 2)
    assert noisy.noise.gyro_std_rad_s == pytest.approx(40.0 * one.noise.gyro_std_rad_s)
    # below the model-error floor the floor sets the thresholds; above it the noise does
    floor = FdiConfig().gyro_sigma_floor_rad_s
    assert one.noise.gyro_std_rad_s < floor < noisy.noise.gyro_std_rad_s
    assert noisy.residual_sigma_rad_s2 / one.residual_sigma_rad_s2 == pytest.approx(
        math.hypot(noisy.noise.gyro_std_rad_s, floor)
        / math.hypot(one.noise.gyro_std_rad_s, floor))


def test_healthy_default_flight_in_turbulence_raises_nothing(gains):
    from cvpp_sitl.model.params import TURBULENCE_W20_M_S, WindParams

    sim = SimParams(control_hz=250, wind=WindParams(
        mean_east_m_s=4.0, turbulence_w20_m_s=TURBULENCE_W20_M_S["moderate"]))
    s = fly(SQUARE, vehicle=V, sim=sim, gains=gains,
            options=FlightOptions(hover_s=10.0, seed=5)).summary()
    assert s["sensors"] == "avionics"
    assert s["false_alarms"] == 0 and s["fault_onset_s"] is None
    assert s["mission_complete"] and s["stuck_prop"] is None


# --- before flight -------------------------------------------------------------------------------

def aligned(veh):
    """Step a vehicle on the ground until its estimator has aligned (it arms only then)."""
    for _ in range(5 * veh.sim.control_hz):
        if veh.est.aligned:
            return veh
        veh.control_step()
    raise AssertionError("the estimator did not align in 5 s")


@pytest.mark.parametrize("feedback", [False, True])
def test_a_servo_stuck_before_take_off_fails_the_preflight_sweep(gains, feedback):
    sim = SimParams(control_hz=250, noise=NoiseParams(snr_db=20.0),
                    actuator_sensors=ActuatorSensorParams(servo_feedback=feedback))
    with pytest.raises(ValueError, match="PreArm: propeller 3 pitch servo does not follow"):
        fly(SQUARE, vehicle=V, sim=sim, gains=gains,
            options=FlightOptions(fault=FaultSpec(3, 0.1), hover_s=0.0, sensors="state"))


def test_the_sweep_passes_a_healthy_vehicle_and_holds_it_on_the_ground(gains):
    from cvpp_sitl.autopilot import commands as lc
    from cvpp_sitl.autopilot.vehicle import SimVehicle, VehicleOptions

    veh = aligned(SimVehicle(V, NOISY, gains=gains, options=VehicleOptions(sensors="state")))
    origin = lc.Origin(link_id=0, sysid=255, compid=190)
    assert veh.handle(lc.Arm(origin=origin)).result == 0
    assert veh.sweep.active
    z_max, swept = 0.0, set()
    for _ in range(2 * veh.sweep.steps + 250):
        veh.control_step()
        z_max = max(z_max, float(veh.plant.state[2]))
        swept |= {int(i) for i in np.flatnonzero(np.abs(veh._pitch_cmd[0]) > 0.05)}
    assert not veh.sweep.active and veh.sweep.failure is None
    assert veh.preflight_failure is None and veh.commander.armed
    assert swept == {0, 1, 2, 3} and z_max == 0.0  # every servo moved; it never lifted off
    texts = [t for _, t in veh.pop_texts()]
    assert "FDI: pre-flight servo sweep passed" in texts


def test_a_failed_sweep_refuses_the_next_arming_at_once_naming_the_propeller(gains):
    from cvpp_sitl.autopilot import commands as lc
    from cvpp_sitl.autopilot.vehicle import SimVehicle, VehicleOptions

    veh = aligned(SimVehicle(V, NOISY, gains=gains, options=VehicleOptions(sensors="state")))
    veh.set_fault(FaultSpec(4, kind="jam"), settle=True)
    origin = lc.Origin(link_id=0, sysid=255, compid=190)
    assert veh.handle(lc.Arm(origin=origin)).result == 0  # accepted: the sweep runs armed
    for _ in range(2 * veh.sweep.steps + 250):
        veh.control_step()
    assert not veh.commander.armed
    texts = [t for _, t in veh.pop_texts()]
    assert "PreArm: propeller 4 servo fails the sweep" in texts
    assert all(len(t) <= 50 for t in texts if not t.startswith("FDI: propeller 4 pitch servo"))
    again = veh.handle(lc.Arm(origin=origin))
    assert again.result != 0 and "propeller 4" in again.text
    assert veh.snapshot().prearm_ok is False


# --- false alarms -------------------------------------------------------------------------------

def soak(hours, segment_s):
    from cvpp_sitl.apps import fdi_soak

    return fdi_soak.run(fdi_soak.SoakOptions(hours=hours, segment_s=segment_s, jobs=1, seed=7))


def test_healthy_gusty_kicked_aggressive_flight_raises_no_alarm_bounded():
    s = soak(hours=120.0 / 3600.0, segment_s=120.0)
    assert s["false_alarms"] == 0 and s["false_isolations"] == 0 and s["crashes"] == 0
    assert s["kicks"] > 5 and s["flying_hours"] > 0.025
    assert s["max_residual_sigma"] < s["detect_sigma"]


@pytest.mark.slow
def test_ten_hours_of_healthy_flight_raise_no_alarm():
    # the figure: 0 false alarms in 10 simulated hours (cvpp-sitl montecarlo
    # --healthy-hours 10 --noise runs the same on 2 processes)
    s = soak(hours=10.0, segment_s=600.0)
    assert s["flying_hours"] >= 9.9
    assert s["false_alarms"] == 0 and s["false_isolations"] == 0


# --- the tools: fly --json, montecarlo batch and mission campaigns ------------------------------

def test_fly_json_reports_the_detector_figures(capsys):
    import json

    from test_flight import cli

    assert cli(["fly", str(ROOT / "missions" / "square.plan"), "--stuck-prop", "4",
                "--fault-kind", "runaway", "--stuck-angle", "0.1", "--fault-at-s", "14",
                "--noise", "--hover-s", "0", "--no-log", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("fault_onset_s", "fault_detected_s", "detection_delay_s", "isolated_prop",
                "estimated_angle_rad", "false_alarms", "fault_knowledge"):
        assert key in out
    assert out["fault_onset_s"] == pytest.approx(14.0, abs=0.005)
    assert out["isolated_prop"] == 4 and abs(out["estimated_angle_rad"] - 0.1) <= 0.01
    assert out["detection_delay_s"] == pytest.approx(out["fault_detected_s"]
                                                     - out["fault_onset_s"], abs=1e-6)
    assert out["fault_knowledge"] == "detect" and out["false_alarms"] == 0


def test_fault_options_that_do_not_go_together_are_one_line_errors():
    from test_flight import cli

    from cvpp_sitl.cli import UsageError

    plan = str(ROOT / "missions" / "square.plan")
    with pytest.raises(UsageError, match="freezes the servo where it is"):
        cli(["fly", plan, "--stuck-prop", "1", "--fault-kind", "jam", "--stuck-angle", "0.1",
             "--fault-at-s", "5", "--no-log"])
    with pytest.raises(UsageError, match="need --stuck-prop"):
        cli(["fly", plan, "--fault-kind", "runaway", "--no-log"])
    with pytest.raises(SystemExit):
        cli(["fly", plan, "--stuck-prop", "1", "--fault-kind", "stuck", "--no-log"])


def test_batch_detector_on_experiment_2_side_by_side_with_oracle():
    from cvpp_sitl.apps import montecarlo as mc

    # the paper's set-up (no initial rates or speeds): the harder default of issue 10 is
    # measured in docs/fdi.md
    opt = mc.MonteCarloOptions(trials=24, seed=5, random_faults=True, max_onset_s=2.0,
                               max_rate_rad_s=0.0, max_speed_m_s=0.0)
    res = mc.run(opt, noise=NoiseParams(snr_db=20.0), knowledge="detect", compare=True)
    s = res.summary()
    d = s["detector"]
    assert s["fault_knowledge"] == "detect" and s["oracle"]["successes"] >= 22
    assert d["detected"] == 24 and d["isolation_accuracy"] >= 23 / 24
    assert d["false_alarms"] == 0 and d["angle_error_p99_rad"] <= 0.01
    assert s["successes"] >= s["oracle"]["successes"] - 1
    kinds = {f.kind for f, _ in res.faults}
    assert kinds == {"jam", "jam-at", "runaway"} and len({f.prop for f, _ in res.faults}) == 4


def test_recoveries_from_near_inverted_attitudes_raise_few_false_alarms():
    # issue 10's harder experiment 2 (tilts up to 1.57 rad, initial rates and speeds), random
    # faults in the first 2 s: the windowed ratios started 0.5 s into the recovery, while the
    # slow observer still carried half of its start-up error, and 12 of these 200 recoveries
    # raised a suspicion before their fault (all of them at 0.50-0.56 s, all by a ratio), and
    # isolation was right in 97 %. Started at 1 s: 2 (measured) and 99 %.
    from cvpp_sitl.apps import montecarlo as mc

    res = mc.run(mc.MonteCarloOptions(trials=200, random_faults=True),
                 noise=NoiseParams(snr_db=20.0), knowledge="detect")
    d = res.summary()["detector"]
    assert d["false_alarms"] <= 3 and d["isolation_accuracy"] >= 0.98, d
    assert res.successes >= 188


def test_experiment_2_with_oracle_is_the_paper_setting_unchanged():
    from cvpp_sitl.apps import montecarlo as mc

    oracle = mc.run(mc.MonteCarloOptions(trials=30, seed=0))
    detect = mc.run(mc.MonteCarloOptions(trials=30, seed=0), knowledge="detect")
    assert oracle.knowledge == "oracle" and oracle.successes == 30
    assert np.array_equal(oracle.roll0_rad, detect.roll0_rad)  # the same trials
    assert detect.detector["isolation_accuracy"] == 1.0


def test_mission_campaign_draws_admissible_faults_and_flies_both_knowledges():
    from cvpp_sitl.apps import fault_campaign as fc

    lo, hi = fc.admissible_angles_rad(V, 707.7)
    assert lo == pytest.approx(V.weight_n / (2 * V.b1(707.7)) - V.pitch_limit_rad)
    assert hi == V.pitch_limit_rad
    trials = fc.draw_trials(fc.CampaignOptions(trials=200, seed=1), V, legs_s=28.0)
    assert {t.fault.kind for t in trials} == {"jam", "jam-at", "runaway"}
    assert {t.fault.prop for t in trials} == {1, 2, 3, 4}
    assert all(lo <= t.fault.angle_rad <= hi for t in trials if t.fault.angle_rad is not None)
    assert all(0.0 <= t.leg_s < 28.0 for t in trials)
    res = fc.run(fc.CampaignOptions(trials=2, seed=1, jobs=1))
    s = res.summary()
    assert s["trials"] == 2 and {"detect_survival", "oracle_survival", "detect"} <= set(s)
    assert s["detect"]["isolation_accuracy"] == 1.0 and s["detect"]["false_alarms"] == 0
