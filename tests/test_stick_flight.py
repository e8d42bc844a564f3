"""Stick modes flown on the simulated vehicle (plant, estimator, controller, commander), checked on
the true track in simulated time: a box by the sticks, healthy and with the pitch stuck mid-flight.

The pilot is a script of MANUAL_CONTROL inputs at 10 Hz, as QGroundControl's joystick sends them.
With the stuck propeller the body spins, yet the legs of the box go the same way on the ground:
the sticks fly the pilot frame held since the fault (simple mode, through the law's T(psi)).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from cvpp_sitl.autopilot import commands as lc
from cvpp_sitl.autopilot.vehicle import SimVehicle, VehicleOptions
from cvpp_sitl.autopilot.vocabulary import CopterMode
from cvpp_sitl.control.controller import REF_LEAN, REF_THRUST
from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.avionics import AvionicsParams, GpsParams
from cvpp_sitl.model.frames import quat_to_matrix
from cvpp_sitl.model.params import FaultSpec

ORIGIN = lc.Origin(link_id=0, sysid=255, compid=190)
FAULT_AT_S = 9.0


def heading(state) -> float:
    qw, qx, qy, qz = state[pl.QUAT]
    return math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))


#: The flight controller's sensors and EKF (the default world) with the GPS's slowly wandering
#: error off: the tracks are checked on the truth to decimetres (the EKF follows the GPS).
EXACT_GPS = AvionicsParams(gps=GpsParams(horizontal_error_m=0.0))


def ready_vehicle(**kw) -> SimVehicle:
    """A vehicle whose pre-arm checks pass (the navigation filter has aligned), as a pilot
    waits before arming."""
    v = SimVehicle(avionics=EXACT_GPS, **kw)
    while v.prearm_failure() is not None:
        assert v.now_us < 30e6, v.prearm_failure()
        v.control_step()
    return v


def fly(mode: CopterMode, script, duration_s: float, fault: bool = False):
    """Fly ``script(t, true state) -> (x, y, z, r)`` at 10 Hz: a pilot who watches the vehicle,
    t from arming. Returns (t, true state) every 0.1 s, and the STATUSTEXTs."""
    v = ready_vehicle()
    assert v.handle(lc.SetMode(custom_mode=mode, origin=ORIGIN)).result == 0
    samples, texts = [], []
    armed = False
    t0_us, k0 = v.now_us, v._k
    while v.now_us - t0_us < duration_s * 1e6:
        t = (v.now_us - t0_us) * 1e-6
        if (v._k - k0) % 25 == 0:  # 10 Hz at CTL_RATE_HZ 250
            x, y, z, r = script(t, v.plant.state)
            v.handle(lc.ManualControl(x, y, z, r, origin=ORIGIN))
            if not armed:
                assert v.handle(lc.Arm(origin=ORIGIN)).result == 0
                armed = True
            samples.append((t, v.plant.state.copy()))
        if fault and v._k - k0 == round(FAULT_AT_S * 250):
            v.set_fault(FaultSpec(1, 0.18))
        v.control_step()
        texts += [text for _, text in v.pop_texts()]
    return samples, texts


def at(samples, t_s):
    return min(samples, key=lambda s: abs(s[0] - t_s))[1]


# The box's legs: (start, end, world velocity East, North the pilot wants) [s, m/s].
LEGS = ((10, 15, (2.0, 0.0)), (18, 23, (0.0, -2.0)), (26, 31, (-2.0, 0.0)), (34, 39, (0.0, 2.0)))


def box(mode: CopterMode):
    """Climb, then East, South, West, North. The vehicle starts heading East (psi 0), so the
    pilot's forward is East and right is South, and stays so after the fault (simple mode).
    LOITER takes the wanted speed from the stick; in ALT_HOLD and POSHOLD the stick is a lean,
    and the pilot closes the loop on the speed he sees (and brakes between legs)."""

    def script(t, s):
        if 2 <= t < 6:
            return 0, 0, 850, 0
        want = np.zeros(2)
        for t0, t1, vel in LEGS:
            if t0 <= t < t1:
                want = np.array(vel)
        fwd, right = want[0], -want[1]
        if mode == CopterMode.LOITER:
            x, y = fwd / 3.0, right / 3.0  # full stick = 3 m/s (the controller's limit)
        else:
            x = 0.4 * (fwd - s[3])
            y = 0.4 * (right + s[4])
        return (int(1000 * np.clip(x, -1, 1)), int(1000 * np.clip(y, -1, 1)), 500, 0)

    return script


@functools.cache
def box_flight(mode: CopterMode, fault: bool):
    """The box of :func:`box` flown once per module run (two tests read each healthy flight)."""
    return fly(mode, box(mode), 44.0, fault)


@pytest.mark.parametrize("fault", [False, True])
@pytest.mark.parametrize("mode", [CopterMode.ALT_HOLD, CopterMode.LOITER, CopterMode.POSHOLD])
def test_a_box_by_the_sticks_goes_the_same_way_on_the_ground_with_the_pitch_stuck(mode, fault):
    samples, texts = box_flight(mode, fault)
    z_cruise = at(samples, 9.0)[2]
    assert 1.5 < z_cruise < 4.5, z_cruise  # climbed at the pilot's climb rate, then held
    corners = [at(samples, t)[:2] for t in (9.5, 17.5, 25.5, 33.5, 43.5)]
    east, south, west, north = (np.diff(corners, axis=0)).tolist()
    assert east[0] > 7.0 and abs(east[1]) < 0.15 * east[0], corners
    assert south[1] < -7.0 and abs(south[0]) < 0.15 * -south[1], corners
    assert west[0] < -7.0 and abs(west[1]) < 0.15 * -west[0], corners
    assert north[1] > 7.0 and abs(north[0]) < 0.15 * north[1], corners
    assert np.linalg.norm(corners[-1] - corners[0]) < 3.0  # back where it started
    after = [s for t, s in samples if t > 9.0]
    assert max(abs(s[2] - z_cruise) for s in after) < 0.3  # the altitude held over the box
    headings = np.unwrap([heading(s) for s in after])
    spin = np.ptp(headings)
    if fault:
        assert spin > 3.0  # the body spun (r* = -0.239 rad/s), the box did not
        assert any("Yaw lost (propeller 1 stuck)" in t for t in texts), texts
    else:
        assert spin < 0.05


def test_loiter_stops_where_the_sticks_are_released_and_holds():
    def script(t, s):
        return (1000 if 10 <= t < 15 else 0), 0, (850 if 2 <= t < 6 else 500), 0

    samples, _ = fly(CopterMode.LOITER, script, 30.0)
    stopped = at(samples, 20.0)
    drift = np.linalg.norm(at(samples, 29.5)[:2] - stopped[:2])
    speeds = [np.linalg.norm(s[3:5]) for t, s in samples if t >= 20.0]
    print(f"LOITER after release: drift {drift:.3f} m over 9.5 s, speed <= {max(speeds):.3f} m/s")
    assert drift < 0.1
    assert max(speeds) < 0.15  # stopped (what is left: the EKF's jitter on the sensors)
    assert at(samples, 14.9)[3] == pytest.approx(3.0, abs=0.15)  # full stick: 3 m/s (limit)


def test_stabilize_flies_collective_and_yaw_rate():
    # A pilot holding the climb rate at zero with the throttle (there is no altitude loop);
    # mid stick is exactly the hover thrust.
    def script(t, s):
        thr = 0.75 if 2 <= t < 4 else 0.5 - 0.1 * s[5]
        yaw = 1000 if 8 <= t < 12 else 0  # full yaw right: clockwise
        return 0, 0, int(1000 * np.clip(thr, 0, 1)), yaw

    samples, _ = fly(CopterMode.STABILIZE, script, 16.0)
    z = [s[2] for t, s in samples if t > 7.0]
    assert z[0] > 2.0 and max(z) - min(z) < 0.5
    assert abs(at(samples, 15.9)[5]) < 0.1
    turned = heading(at(samples, 13.0)) - heading(at(samples, 7.5))
    assert turned == pytest.approx(-4.0 * 0.3, abs=0.25)  # 17 deg/s, the controller's slew


@pytest.mark.parametrize("fault", [None, FaultSpec(1, 0.18)])
def test_the_controller_holds_a_lean_given_on_the_ground_in_both_laws(fault):
    # The law's REF_LEAN: a world lean of 0.1 rad toward North at hover collective; with the
    # fault the body spins and the thrust axis must still lean North (T(psi)).
    # the law alone on the paper's full-state measurement (noise-free: the truth), told the
    # fault at once (oracle: no detector runs here, the controller is driven directly)
    v = SimVehicle(options=VehicleOptions(sensors="state", fault_knowledge="oracle"))
    v.plant.state[2] = 5.0
    v.plant.state[pl.OMEGA0] = 707.7
    v.est.reset()  # starts from its next (exact) measurement of the lifted state
    if fault is not None:
        v.set_fault(fault)
    pos, vel, yaw = np.array([[0.0, 0.0, 5.0]]), np.zeros((1, 3)), np.full(1, math.nan)
    mode = np.array([REF_LEAN | REF_THRUST])
    lean, thrust, armed = np.array([[0.0, 0.1]]), np.ones(1), np.ones(1, dtype=bool)
    axes, headings = [], []
    for k in range(250 * 15):
        e = v.est.update(v.now_us, v.sensors.sample(v.plant.state.reshape(1, pl.NX)))
        o = v.ctl.update(v.now_us, e, pos, vel, yaw, armed, ref_mode=mode, lean_ref=lean,
                         thrust_ref=thrust)[0]
        v.est.command(o[0:4])
        v.plant.command(o[0:4], o[4])
        for _ in range(v.sim.control_divider):
            v.plant.step()
        if k > 250 * 2:
            axis = quat_to_matrix(v.plant.state[pl.QUAT])[:, 2]
            axes.append(axis[:2] / axis[2])
            headings.append(heading(v.plant.state))
    tan_lean = np.mean(axes, axis=0)
    assert tan_lean[1] == pytest.approx(math.tan(0.1), abs=0.005)  # North, 0.1 rad
    assert abs(tan_lean[0]) < 0.005
    assert np.max(np.abs(np.array(axes) - tan_lean)) < 0.01  # steady, while spinning
    spun = max(headings) - min(headings)
    assert (spun > 0.5) if fault else (spun < 0.01), spun


def test_the_attitude_block_of_the_gains_is_stable_alone():
    # REF_LEAN zeroes the translational states: the roll/pitch rows act through the attitude
    # block only, which must be a stable loop on its own (design model, both laws).
    from cvpp_sitl.control.synthesis import DesignWeights, default_gains, design_model
    from cvpp_sitl.model.params import VehicleParams

    vehicle = VehicleParams()
    gains = default_gains(vehicle)
    for healthy, k in ((True, gains.k_healthy), (False, gains.k_fault)):
        m = design_model(vehicle, DesignWeights(), healthy=healthy)
        att = [m.state_names.index(n) for n in ("phi", "theta", "p", "q")]
        poles = np.linalg.eigvals(m.A[np.ix_(att, att)] - m.B2[att, :] @ k[:, att])
        print(f"{'healthy' if healthy else 'fault'} attitude poles: {np.round(poles, 2)}")
        assert np.all(poles.real < -10.0)
        assert np.allclose(sorted(poles.real), -15.94, atol=0.05)
        assert np.allclose(sorted(abs(poles.imag)), 6.58, atol=0.05)


@pytest.mark.parametrize("mode", [CopterMode.ALT_HOLD, CopterMode.LOITER, CopterMode.POSHOLD])
def test_a_healthy_box_by_the_sticks_raises_no_fault_suspicion(mode):
    """Found after issues 9 and 12 met on main: POSHOLD, ALT_HOLD and LOITER boxes at 2 m/s
    each said "FDI: fault detected" several times (0.004-0.016 s after a first residual) and
    cleared it; a jam injected during one was isolated on propeller 3 instead of 1 (MAVSDK).
    The cause: the detector took the mean of the IMU's gyro samples over a control period for
    the rate at the period's end, 2 ms late, so each commanded change of angular acceleration
    (up to 1000 rad/s³ at a lean step) left a residual of 24σ (tests/test_fdi_manoeuvres.py)."""
    _, texts = box_flight(mode, False)
    assert not [t for t in texts if t.startswith("FDI: fault detected")], texts
