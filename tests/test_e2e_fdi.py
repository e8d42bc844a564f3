"""End to end: a pymavlink script sees the onboard detector find a fault injected over MAVLink.

The script arms, flies the 10 m square in AUTO, injects a stuck or a runaway pitch servo at a
random moment of the legs (MAV_CMD_INJECT_FAILURE, the default fault knowledge ``detect``), and
reads STATUSTEXT and CVPP_STATUS: it must see the right propeller isolated at a plausible angle,
and the mission completed. Two worlds: the default (the flight controller's IMU, GPS, baro and
magnetometer with the EKF) and the paper's 20 dB full-state noise (the issue's figures).
"""

import re
import time

import numpy as np
import pytest
from pymavlink import mavutil
from test_e2e_pymavlink import arm, command, connect, upload

from cvpp_sitl.autopilot.mission import load_mission
from cvpp_sitl.link.dialect import mavlink as cvpp_mavlink
from cvpp_sitl.testing import sitl, wait_until

pytestmark = pytest.mark.e2e


@pytest.mark.parametrize("seed,world", [(1, "state"), (2, "state"), (3, "default")])
def test_a_ground_script_sees_the_fault_isolated_and_the_mission_completed(seed, world):
    rng = np.random.default_rng(seed)
    prop = int(rng.integers(1, 5))
    failure = (mavutil.mavlink.FAILURE_TYPE_WRONG if rng.integers(2)
               else mavutil.mavlink.FAILURE_TYPE_STUCK)  # runaway, or jam-at with an angle
    angle = float(rng.uniform(0.08, 0.26))
    legs_s = float(rng.uniform(1.0, 20.0))  # simulated seconds into the legs
    args = ["--param", "SYS_FAILURE_EN=1", "--param", "DISARM_DELAY=60"]
    if world == "state":
        args += ["--param", "SIM_NOISE_SNR=20", "--param", "SIM_SENSORS=1"]
    with sitl(speedup=20, args=args) as vehicle:
        gcs = connect(vehicle)
        gcs.mav = cvpp_mavlink.MAVLink(gcs, srcSystem=255, srcComponent=190)  # CVPP_STATUS too
        gcs.mav.robust_parsing = True
        rt = vehicle.runtime
        assert upload(gcs, load_mission("missions/square.plan").to_wire_items()) == 0
        assert arm(gcs) == 0  # once aligned; the pre-flight sweep then runs on the ground
        assert command(gcs, 300) == 0  # MISSION_START
        assert wait_until(lambda: rt.vehicle.commander.mission_seq >= 3, 60)
        t0 = rt.vehicle.now_us
        assert wait_until(lambda: rt.vehicle.now_us - t0 >= legs_s * 1e6, 60)
        assert command(gcs, 420, 102, failure, prop, angle) == 0
        texts, status = [], None
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            msg = gcs.recv_match(type=["STATUSTEXT", "CVPP_STATUS", "HEARTBEAT"], blocking=True,
                                 timeout=0.5)
            if msg is None:
                continue
            if msg.get_type() == "STATUSTEXT":
                texts.append(msg.text)
            elif msg.get_type() == "CVPP_STATUS" and msg.fdi_state == 2:
                status = msg
            elif (msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 1
                  and not msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
                  and rt.vehicle.commander.mission_finished):
                break
    iso = [re.match(r"FDI: propeller (\d) pitch stuck at (-?[\d.]+) rad", t) for t in texts]
    iso = [m for m in iso if m]
    assert iso, texts
    assert int(iso[0].group(1)) == prop
    assert abs(float(iso[0].group(2)) - angle) <= 0.03  # at isolation; refined after
    assert any(t.startswith("FDI: stuck law on") for t in texts)
    assert status is not None and status.fdi_prop == prop and status.stuck_prop == prop
    assert abs(status.fdi_angle_rad - angle) <= 0.01  # refined
    assert rt.vehicle.commander.mission_finished and not rt.vehicle.plant.crashed
    assert rt.vehicle.plant.on_ground
