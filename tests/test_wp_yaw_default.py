"""Why WP_YAW_BEHAVIOR defaults to 0 (hold) here, where ArduCopter's default is 2 (face the next
waypoint): the propeller that faces the direction of travel is the one whose pitch moves most in
every acceleration, and a pitch frozen there (MAV_CMD_INJECT_FAILURE without an angle, README's
demo) can stick so low that the free pair's trim mg/(2 b1) − c nears α_sat at the fixed ω0 (the
ω0 interval of eq. (16) no longer holds 707.7 rad/s with a margin), and the vehicle goes down.

The square in AUTO, propeller 1 frozen as the first leg starts (the scenario of
tests/test_e2e_pymavlink.py), on the simulated vehicle: prints the frozen angle and the outcome.
"""

import pytest

from cvpp_sitl.autopilot import commands as lc
from cvpp_sitl.autopilot.commander import CommanderConfig
from cvpp_sitl.autopilot.mission import load_mission
from cvpp_sitl.autopilot.vehicle import SimVehicle
from cvpp_sitl.model import analysis
from cvpp_sitl.model.params import FaultSpec

ORIGIN = lc.Origin(link_id=0, sysid=255, compid=190)


def square_with_a_frozen_pitch(wp_yaw_behavior: int):
    v = SimVehicle(commander_config=CommanderConfig(wp_yaw_behavior=wp_yaw_behavior,
                                                    disarm_delay_s=60.0))
    v.handle(lc.MissionUploaded(items=load_mission("missions/square.plan").items, origin=ORIGIN))
    while v.prearm_failure() is not None:  # the navigation filter aligns first
        v.control_step()
    assert v.handle(lc.Arm(origin=ORIGIN)).result == 0
    assert v.handle(lc.MissionStart(origin=ORIGIN)).result == 0
    fault = None
    t0_us = v.now_us
    while v.now_us < t0_us + 90e6 and (v.commander.armed or v.now_us < t0_us + 1e6):
        v.control_step()
        if fault is None and v.plant.state[2] > 4.9 and v.commander.mission_seq >= 3:
            # the first leg (North) has just started: the vehicle accelerates
            for _ in range(60):
                v.control_step()
            fault = v.set_fault(FaultSpec(1, None))
    return fault, v


@pytest.mark.parametrize("behaviour", [0, 2])
def test_a_pitch_frozen_while_facing_the_travel_can_leave_the_fixed_omega0_no_margin(behaviour):
    fault, v = square_with_a_frozen_pitch(behaviour)
    lo, hi = analysis.omega0_interval_rad_s(v.vehicle, fault.angle_rad)
    trim = v.vehicle.weight_n / (2 * v.vehicle.b1(707.7)) - fault.angle_rad
    print(f"WP_YAW_BEHAVIOR {behaviour}: propeller 1 froze at {fault.angle_rad:.3f} rad; free "
          f"pair trim {trim:.3f} rad (alpha_sat {v.vehicle.pitch_limit_rad}); omega0 interval "
          f"{lo:.1f}..{hi:.1f} rad/s; crashed {v.plant.crashed}; mission finished "
          f"{v.commander.mission_finished}")
    if behaviour == 0:  # heading East: the legs North and South move propellers 2 and 4
        assert fault.angle_rad > 0.12
        assert v.commander.mission_finished and not v.plant.crashed
    else:  # facing North on the first leg: propeller 1 is the front one, pitched down
        assert fault.angle_rad < 0.08
        assert v.plant.crashed and not v.commander.mission_finished
