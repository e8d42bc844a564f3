"""End to end: MAVSDK 4 (native binding) as the pilot. ``manual_control`` in position control
(MAVSDK asks an ArduPilot vehicle for POSHOLD) flies a box with the sticks, then the failure
plugin sticks propeller 1 and the box is flown again; ``offboard`` (GUIDED) flies a box with NED
velocities and, after a stuck pitch at 0.18 rad set through MAVSDK's param plugin mid-flight, a
box with body-frame velocities that keeps its directions on the ground while the body spins.

Manual inputs go out at 10 Hz of the vehicle's simulated time from a thread (MAVSDK wants them
"regularly"); the pilot watches the vehicle (the true state) and closes the loop on its speed,
since POSHOLD's sticks are leans. Checks on the true track (tests/e2e_pilot.py).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from e2e_pilot import BOX, LEG_S, PAUSE_S, TrackProbe, check_box, spin_rad, watch_suspicions

try:  # the native binding (MAVSDK >= 4)
    from mavsdk.plugins.failure import FailureType, FailureUnit
    from mavsdk.plugins.manual_control import ManualControl
    from mavsdk.plugins.offboard import Offboard, VelocityBodyYawspeed, VelocityNedYaw
    from test_e2e_mavsdk import ground_station, wait_landed, wait_ready
except Exception as exc:  # noqa: BLE001 - ImportError, or the C library failing to load
    pytest.skip(f"MAVSDK 4 native binding not importable: {exc!r}", allow_module_level=True)

from cvpp_sitl.autopilot.vocabulary import CopterMode
from cvpp_sitl.control.fdi import STATUS_HEALTHY
from cvpp_sitl.testing import sitl, wait_until

pytestmark = pytest.mark.e2e
WALL_S = 60.0
# RC_FS_TIMEOUT 10 s (its maximum): the sticks thread may starve 1.25 s of wall time at speedup 8
# on a loaded machine before the radio failsafe trips (nothing here tests the failsafe)
ARGS = ["--param", "SYS_FAILURE_EN=1", "--param", "DISARM_DELAY=0", "--param", "RC_FS_TIMEOUT=10"]


class Sticks:
    """A thread sending MANUAL_CONTROL (MAVSDK set_manual_control_input) every 100 ms of the
    vehicle's time; ``law(state) -> (x, y, z, r)`` (MAVSDK's ranges: z 0..1) is the pilot."""

    def __init__(self, manual: ManualControl, rt, probe: TrackProbe) -> None:
        self.manual, self.rt, self.probe = manual, rt, probe
        self.law = lambda s: (0.0, 0.0, 0.5, 0.0)
        self._stop = threading.Event()
        self.sent = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_us = self.rt.vehicle.now_us
        while not self._stop.is_set():
            if self.rt.vehicle.now_us >= next_us:
                x, y, z, r = self.law(self.probe.latest()[1])
                self.manual.set_manual_control_input(float(x), float(y), float(z), float(r))
                self.sent += 1
                next_us = self.rt.vehicle.now_us + 100_000
            self._stop.wait(0.002)

    def fly(self, seconds: float, law) -> tuple[int, int]:
        self.law = law
        t0 = self.rt.vehicle.now_us
        assert wait_until(lambda: self.rt.vehicle.now_us >= t0 + seconds * 1e6, WALL_S)
        return t0, self.rt.vehicle.now_us

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def lean_toward(v_en, z_want: float):
    """POSHOLD's sticks toward a ground speed (forward = East, right = South) and an altitude
    (the throttle is a climb rate: mid stick holds)."""
    def law(s):
        x = np.clip(0.4 * (v_en[0] - s[3]), -0.6, 0.6)
        y = np.clip(0.4 * (-v_en[1] + s[4]), -0.6, 0.6)
        z = 0.5 + np.clip(0.3 * (z_want - s[2]), -0.3, 0.3)
        return x, y, z, 0.0
    return law


def stick_box(sticks: Sticks, z_want: float) -> list[tuple[str, int, int]]:
    legs = []
    for name, (e, n) in BOX:
        t0, t1 = sticks.fly(LEG_S, lean_toward((2.0 * e, 2.0 * n), z_want))
        legs.append((name, t0, t1))
        sticks.fly(PAUSE_S, lean_toward((0.0, 0.0), z_want))
    return legs


def test_mavsdk_manual_control_position_control_flies_a_box_with_and_without_the_fault():
    with sitl(speedup=8, args=ARGS) as vehicle, ground_station(vehicle) as gcs:
        rt = vehicle.runtime
        probe = TrackProbe(rt)
        suspected = watch_suspicions(rt)
        manual = ManualControl(gcs.system)
        sticks = Sticks(manual, rt, probe)
        try:
            wait_ready(gcs)
            sticks.fly(1.0, lambda s: (0.0, 0.0, 0.5, 0.0))  # as MAVSDK's own example
            gcs.action.arm()
            manual.start_position_control()
            assert rt.vehicle.commander.mode == CopterMode.POSHOLD
            sticks.fly(8.0, lambda s: (0.0, 0.0, 0.8 if s[2] < 3.8 else 0.5, 0.0))
            assert 3.5 < probe.latest()[1][2] < 4.8
            healthy = stick_box(sticks, 4.0)
            # the healthy box raised no suspicion (a jam that once landed in a false one was
            # isolated on the wrong propeller): the jam goes in mid-flight, whenever
            assert not suspected and rt.vehicle.fdi.out["status"][0] == STATUS_HEALTHY
            gcs.failure.inject(FailureUnit.SYSTEM_SERVO, FailureType.STUCK, 1)
            # the onboard detector (the default, detect) finds the jam while the sticks hold
            sticks.fly(1.5, lambda s: (0.0, 0.0, 0.5, 0.0))
            assert rt.vehicle.ctl.fault is not None and rt.vehicle.ctl.fault.prop == 1
            sticks.fly(2.0, lean_toward((0.0, 0.0), 4.0))
            faulted = stick_box(sticks, 4.0)
            sticks.fly(15.0, lambda s: (0.0, 0.0, 0.0 if s[2] < 0.1 else 0.3, 0.0))  # descend
            assert rt.vehicle.plant.on_ground
            gcs.action.disarm()
            wait_landed(gcs, rt)
        finally:
            sticks.stop()
        summaries = (check_box(probe, healthy), check_box(probe, faulted))
        sent = sticks.sent
    print(f"healthy: {summaries[0]}\nstuck: {summaries[1]}\nMANUAL_CONTROL sent: {sent}")


def velocity_box(offboard: Offboard, rt, *, body: bool) -> list[tuple[str, int, int]]:
    legs = []

    def hold(seconds: float) -> tuple[int, int]:
        t0 = rt.vehicle.now_us
        assert wait_until(lambda: rt.vehicle.now_us >= t0 + seconds * 1e6, WALL_S)
        return t0, rt.vehicle.now_us

    for name, (e, n) in BOX:
        if body:  # forward = East, right = South (the pilot frame, fixed since the fault)
            offboard.set_velocity_body(VelocityBodyYawspeed(2.0 * e, -2.0 * n, 0.0, 0.0))
        else:
            offboard.set_velocity_ned(VelocityNedYaw(2.0 * n, 2.0 * e, 0.0, 90.0))
        t0, t1 = hold(LEG_S)
        legs.append((name, t0, t1))
        if body:
            offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        else:
            offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 90.0))
        hold(PAUSE_S)
    return legs


def test_mavsdk_offboard_flies_ned_and_body_velocity_boxes_the_second_with_the_pitch_stuck():
    with sitl(speedup=8, args=ARGS) as vehicle, ground_station(vehicle) as gcs:
        rt = vehicle.runtime
        probe = TrackProbe(rt)
        suspected = watch_suspicions(rt)
        offboard = Offboard(gcs.system)
        wait_ready(gcs)
        gcs.action.set_takeoff_altitude(4.0)
        gcs.action.arm()
        gcs.action.takeoff()
        assert wait_until(lambda: abs(probe.latest()[1][2] - 4.0) < 0.2, WALL_S)
        offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 90.0))  # heading East
        offboard.start()
        assert rt.vehicle.commander.mode == CopterMode.GUIDED
        ned = velocity_box(offboard, rt, body=False)
        # as in the stick box: no suspicion in the healthy box, the jam goes in whenever
        assert not suspected and rt.vehicle.fdi.out["status"][0] == STATUS_HEALTHY
        gcs.param.set_param_float("SIM_STUCK_ANGLE", 0.18)
        gcs.param.set_param_int("SIM_STUCK_PROP", 1)  # the pitch sticks at 0.18 rad, mid-flight
        assert wait_until(lambda: rt.vehicle.ctl.fault is not None, WALL_S)
        assert rt.vehicle.ctl.fault.prop == 1  # isolated on the right propeller
        body = velocity_box(offboard, rt, body=True)
        offboard.stop()  # MAVSDK's "hold": BRAKE (MAVSDK 4.1) or LOITER on an ArduCopter
        assert rt.vehicle.commander.mode in (CopterMode.BRAKE, CopterMode.LOITER)
        gcs.action.land()
        wait_landed(gcs, rt)
        summaries = (check_box(probe, ned), check_box(probe, body))
        spin = spin_rad(probe.between(body[0][1], body[-1][2]))
        spin_healthy = spin_rad(probe.between(ned[0][1], ned[-1][2]))
    print(f"NED: {summaries[0]}; turned {spin_healthy:.3f} rad\nbody, stuck: {summaries[1]}; "
          f"spun {spin:.1f} rad")
    assert spin_healthy < 0.1
    assert spin > 1.0  # r* = -0.239 rad/s, from rest at the fault (healthy: < 0.1)
