"""Guard: the onboard side never reads the plant's truth or the injected fault (issue 9).

Structural: nothing reachable from the estimator, controller, detector, sweep or commander is
the plant, its state or input arrays, the sensors (and their noise, biases and errors) or the
plant's FaultSpec. Behavioural: two identical vehicles, one of them given a fault and a
perturbed true state while its sensors return the other's readings, must make exactly the same
onboard decisions; a deliberate leak (the pre-arm facts read from the plant, as they once were)
is caught by the same comparison. Both sensor worlds: the paper's state sensors and the default
avionics with the EKF.
"""

import dataclasses
import types

import numpy as np
import pytest

from cvpp_sitl.autopilot import commands as lc
from cvpp_sitl.autopilot.mission import load_mission
from cvpp_sitl.autopilot.vehicle import SimVehicle, VehicleOptions
from cvpp_sitl.model.params import FaultSpec, NoiseParams, SimParams, VehicleParams

V = VehicleParams()
SIM = SimParams(control_hz=250, noise=NoiseParams(snr_db=20.0))
ORIGIN = lc.Origin(link_id=0, sysid=255, compid=190)


@pytest.fixture(scope="module")
def gains():
    from cvpp_sitl.control.synthesis import default_gains

    return default_gains(V)


def vehicle(gains, knowledge="detect", sensors="state"):
    """Armed and starting the square: on the paper's 20 dB state sensors, or on the default
    avionics (IMU, GPS, baro, mag) with the EKF, aligned on the ground first."""
    veh = SimVehicle(V, SIM if sensors == "state" else SimParams(control_hz=250), gains=gains,
                     options=VehicleOptions(seed=4, sensors=sensors, fault_knowledge=knowledge))
    veh.handle(lc.MissionUploaded(items=load_mission("missions/square.plan").items,
                                  origin=ORIGIN))
    for _ in range(5 * 250):
        if veh.est.aligned:
            break
        veh.control_step()
    for cmd in (lc.Arm(origin=ORIGIN), lc.MissionStart(origin=ORIGIN)):
        assert veh.handle(cmd).result == 0
    return veh


def onboard(veh):
    return {"est": veh.est, "ctl": veh.ctl, "fdi": veh.fdi, "sweep": veh.sweep,
            "commander": veh.commander}


def reachable(root, limit=20000):
    """Every object reachable from ``root`` through attributes and containers."""
    seen, stack, out = set(), [root], []
    while stack and len(out) < limit:
        obj = stack.pop()
        if id(obj) in seen or isinstance(obj, (type, types.ModuleType, types.FunctionType,
                                                types.BuiltinFunctionType, str, bytes, int,
                                                float, bool, np.dtype)) or obj is None:
            continue
        seen.add(id(obj))
        out.append(obj)
        if isinstance(obj, dict):
            stack.extend(obj.keys())
            stack.extend(obj.values())
        elif isinstance(obj, (list, tuple, set, frozenset)):
            stack.extend(obj)
        elif isinstance(obj, np.ndarray):
            if obj.base is not None:
                stack.append(obj.base)
        else:
            if dataclasses.is_dataclass(obj):
                stack.extend(getattr(obj, f.name) for f in dataclasses.fields(obj))
            for name in getattr(obj, "__slots__", ()):
                stack.append(getattr(obj, name, None))
            stack.extend(getattr(obj, "__dict__", {}).values())
    return out


@pytest.mark.parametrize("sensors", ["state", "avionics"])
def test_onboard_objects_hold_no_reference_to_the_plant_or_its_fault(gains, sensors):
    veh = vehicle(gains, sensors=sensors)
    for _ in range(2000):
        veh.control_step()
    veh.set_fault(FaultSpec(2, 0.1))
    for _ in range(10):
        veh.control_step()
    p = veh.plant
    forbidden = {id(o): name for name, o in (
        ("plant", p), ("plant.state", p.state), ("plant._next", p._next),
        ("plant.inputs", p.inputs), ("plant.fault", p.fault), ("sensors", veh.sensors),
        ("actuator sensors", veh.actuators), ("wind", veh.wind), *(
            (f"sensors.{name}", getattr(veh.sensors, name)) for name in (
                "_normals", "imu_bias", "_imu_noise", "_gps_err", "_mag_offset")
            if hasattr(veh.sensors, name)))}
    for name, root in onboard(veh).items():
        for obj in reachable(root):
            assert id(obj) not in forbidden, f"{name} reaches {forbidden[id(obj)]}"
            assert not isinstance(obj, FaultSpec) or name == "ctl", (
                f"{name} holds a FaultSpec before any isolation: {obj}")


def _decisions(veh):
    s = veh.snapshot()
    return (veh.est.est.copy(), veh.ctl.out.copy(), veh.fdi.out.copy(),
            veh._pitch_cmd.copy(), veh.ctl.fault, s.stuck_prop, s.stuck_angle_rad,
            s.r_star_rad_s, s.prearm_ok, s.fdi_state, s.fdi_prop, s.fdi_angle_rad,
            veh.commander.mode, veh.commander.armed)


def _same(a, b):
    for x, y in zip(a, b, strict=True):
        if isinstance(x, np.ndarray):
            if x.dtype.names:
                if x.tobytes() != y.tobytes():
                    return False
            elif not np.array_equal(x, y, equal_nan=True):
                return False
        elif x != y and not (isinstance(x, float) and np.isnan(x) and np.isnan(y)):
            return False
    return True


def twin_run(gains, steps=400, sensors="state"):
    """A flies healthy; B gets a fault and a perturbed true state but A's readings."""
    a, b = vehicle(gains, sensors=sensors), vehicle(gains, sensors=sensors)
    for _ in range(2500):  # 10 s: airborne, on the first leg
        a.control_step()
        b.control_step()
    assert _same(_decisions(a), _decisions(b))
    b.set_fault(FaultSpec(1, 0.3, "runaway"))
    b.plant.state[3:6] += (0.5, -0.3, 0.2)  # the truth moves, the readings do not
    b.plant.state[10:13] += (0.1, 0.0, -0.1)
    if sensors == "state":
        b.sensors.sample = lambda states: a.sensors.meas.copy()
    else:  # B's IMU takes no samples of its own; its frames are A's, copied as A reads them
        frames = []
        a_frame = a.sensors.frame

        def record(now_us, states):
            imu, frame = a_frame(now_us, states)
            frames.append((imu.copy(), frame.copy()))
            return imu, frame

        a.sensors.frame = record
        b.sensors.imu_step = lambda prev, nxt: None
        b.sensors.frame = lambda now_us, states: frames.pop()
    b.actuators.sample = lambda states: a.actuators.meas.copy()
    differ = compared = 0
    for _ in range(steps):
        a.control_step()
        b.control_step()
        if b.plant.crashed:  # the wreck: the simulation ends that flight (not an onboard choice)
            break
        differ += not _same(_decisions(a), _decisions(b))
        compared += 1
    assert compared >= min(steps, 250)
    return differ, a, b


@pytest.mark.parametrize("sensors", ["state", "avionics"])
def test_perturbing_the_truth_without_the_readings_changes_no_onboard_output(gains, sensors):
    differ, a, b = twin_run(gains, sensors=sensors)
    assert differ == 0
    assert b.plant.fault is not None and a.plant.fault is None
    assert not np.allclose(a.plant.state, b.plant.state)  # the truths did part


def test_the_behavioural_guard_catches_a_leak(gains, monkeypatch):
    # The pre-arm facts once read the plant's fault; put that back and the twins part.
    original = SimVehicle._fault_facts

    def leaky(self):
        belief = self.ctl.fault
        self.ctl.faults  # noqa: B018 - untouched
        facts = original(self)
        if self.plant.fault is not None and belief is None:
            facts = {**facts, "prearm": "leak"}
        return facts

    monkeypatch.setattr(SimVehicle, "_fault_facts", leaky)
    differ, _, _ = twin_run(gains, steps=20)
    assert differ > 0
