"""The detector's probe finds a jam where the servo already is (issue 9's delay tail).

A servo that freezes where it is makes no residual until its command moves. The pure-yaw probe
moves it all the time; it grows (×3) from the first residual of an episode (3σ, Λ ≥ 8, or a
2σ servo residual on a vehicle with servo feedback) instead of only at a suspicion, and on a
vehicle with servo feedback it is 0.02 rad (its 20 ms half period leaves a 10 Hz servo only
about half of δ of swing). The faults below are trials of the square campaign (`cvpp-sitl
montecarlo --mission missions/square.plan --noise`, seed 0: the trial's fault, onset into the
legs and noise seed), the slowest of its first 40 before the change.
"""

from __future__ import annotations

import functools

import pytest

from cvpp_sitl.apps.flight import SQUARE_PLAN, FlightOptions, fly
from cvpp_sitl.autopilot.mission import load_mission
from cvpp_sitl.control.fdi import FdiConfig
from cvpp_sitl.model.params import ActuatorSensorParams, FaultSpec, NoiseParams, SimParams

SQUARE = load_mission(SQUARE_PLAN)


@functools.cache
def gains():
    from cvpp_sitl.control.synthesis import default_gains
    from cvpp_sitl.model.params import VehicleParams

    return default_gains(VehicleParams())


def campaign_trial(prop, fault_seed, leg_s, seed, *, servo_feedback=False):
    sim = SimParams(control_hz=250, noise=NoiseParams(snr_db=20.0),
                    actuator_sensors=ActuatorSensorParams(servo_feedback=servo_feedback))
    res = fly(SQUARE, sim=sim, gains=gains(), options=FlightOptions(
        fault=FaultSpec(prop, None, "jam", seed=fault_seed), fault_at_leg_s=leg_s, hover_s=0.0,
        seed=seed, sensors="state", max_time_s=150.0))
    s = res.summary()
    assert s["isolated_prop"] == prop and abs(s["angle_error_rad"]) <= 0.01, s
    assert s["false_alarms"] == 0 and res.mission_complete and not res.crashed
    return s


def test_a_jam_where_the_servo_is_is_found_within_the_delay_target():
    # trial 35: propeller 4 frozen 6.78 s into the legs; before: 0.276 s (target p99 0.25 s)
    s = campaign_trial(4, 1207383687, 6.776587023205432, 35)
    assert s["detection_delay_s"] <= 0.25, s


@pytest.mark.parametrize(("prop", "fault_seed", "leg_s", "seed"), [
    (4, 487817217, 2.3557902340500703, 13),  # before: 0.148 s
    (4, 1073518085, 17.390785194511192, 21),  # before: 0.048 s
])
def test_with_servo_feedback_a_jam_where_the_servo_is_is_found_within_30_ms(prop, fault_seed,
                                                                            leg_s, seed):
    s = campaign_trial(prop, fault_seed, leg_s, seed, servo_feedback=True)
    assert s["detection_delay_s"] <= 0.03, s


def test_the_feedback_thresholds_are_ordered():
    with pytest.raises(ValueError, match="feedback_first_sigma"):
        FdiConfig(feedback_first_sigma=5.0, feedback_sigma=4.0)
