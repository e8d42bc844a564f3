"""Fault kinds in the plant: jam, jam-at, runaway, intermittent, at any moment."""

import math

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.params import FAULT_KINDS, FaultSpec, SimParams, VehicleParams

V = VehicleParams()
FREE_AIR = SimParams(ground_enabled=False)
W0 = 707.7
A = V.hover_pitch_rad(W0)


def hovering(state_pitch=A):
    s = pl.initial_state(V, pos_m=(0, 0, 10), pitch_rad=[state_pitch] * 4, omega0_rad_s=W0)
    p = pl.Plant(V, FREE_AIR, s)
    p.command([state_pitch] * 4, W0)
    return p


def trace(p, steps, prop, commands=None):
    out = []
    for k in range(steps):
        if commands is not None:
            p.command(commands(k), W0)
        p.step()
        out.append(p.state[13 + prop - 1])
    return np.array(out)


def test_kind_is_inferred_as_before_kinds_existed():
    assert FaultSpec(1, 0.18).kind == "jam-at"
    assert FaultSpec(1).kind == "jam"
    assert FaultSpec(1, 0.18) == FaultSpec(1, 0.18, "jam-at")
    assert set(FAULT_KINDS) == {"jam", "jam-at", "runaway", "intermittent"}
    with pytest.raises(ValueError, match="jam-at fault needs its angle"):
        FaultSpec(2, kind="jam-at")
    with pytest.raises(ValueError, match="fault kind must be one of"):
        FaultSpec(2, kind="stuck")
    with pytest.raises(ValueError, match="schedule_s"):
        FaultSpec(2, kind="intermittent", schedule_s=((1.0, 0.5),))


def test_jam_at_slews_at_the_rate_limit_and_never_teleports():
    p = hovering()
    p.set_fault(FaultSpec(3, -0.2))
    a = trace(p, 100, 3, commands=lambda k: [A] * 4)
    steps = np.diff(np.concatenate([[A], a]))
    assert np.max(np.abs(steps)) <= V.pitch_rate_limit_rad_s * p.dt_s * (1 + 1e-12)
    n_slew = math.ceil((A + 0.2) / (V.pitch_rate_limit_rad_s * p.dt_s))
    assert a[n_slew - 2] > -0.2 and a[n_slew - 1] == pytest.approx(-0.2)
    assert np.all(a[n_slew:] == -0.2)
    assert p.fault == FaultSpec(3, -0.2, "jam-at")


def test_settle_puts_the_servo_there_at_once_for_a_fault_present_from_power_up():
    p = hovering()
    p.set_fault(FaultSpec(1, 0.05), settle=True)
    assert p.state[13] == 0.05


def test_jam_freezes_where_the_servo_is_whatever_the_command():
    p = hovering()
    p.command([0.3] * 4, W0)
    for _ in range(5):
        p.step()
    frozen = float(p.state[14])
    assert A < frozen < 0.3  # caught while moving
    p.set_fault(FaultSpec(2, kind="jam"))
    assert p.fault.angle_rad == frozen and p.fault.kind == "jam"
    a = trace(p, 200, 2, commands=lambda k: [-0.3] * 4)
    assert np.all(a == frozen)


def test_runaway_is_a_hard_over_to_the_end_stop_by_default():
    p = hovering()
    p.set_fault(FaultSpec(4, kind="runaway"))
    assert p.fault.angle_rad == V.pitch_limit_rad
    a = trace(p, 100, 4, commands=lambda k: [0.0] * 4)
    assert a[-1] == V.pitch_limit_rad
    assert np.max(np.diff(a)) <= V.pitch_rate_limit_rad_s * p.dt_s * (1 + 1e-12)
    p2 = hovering()
    p2.set_fault(FaultSpec(4, -0.25, kind="runaway"))
    assert trace(p2, 100, 4)[-1] == -0.25


def test_intermittent_sticks_and_frees_on_the_given_schedule():
    p = hovering()
    p.now_us = 2_000_000
    f = FaultSpec(1, kind="intermittent", schedule_s=((0.0, 0.1), (0.3, 0.4)))
    p.set_fault(f)
    assert p.servo_stuck and p.fault.angle_rad == pytest.approx(A)
    a = trace(p, 500, 1, commands=lambda k: [0.1 if k < 150 else 0.25] + [A] * 3)
    assert np.all(a[:99] == pytest.approx(A))  # stuck over [0, 0.1 s)
    assert a[149] == pytest.approx(0.1, abs=5e-3)  # free: follows its command
    assert a[298] == pytest.approx(0.25, abs=1e-4)
    assert np.all(a[299:399] == a[299])  # stuck again at 0.3 s, where it was then
    assert p.fault.angle_rad == a[299]  # the latest episode's angle
    assert not p.servo_stuck  # the schedule ran out: free


def test_intermittent_seeded_schedule_is_reproducible_and_alternates():
    f = FaultSpec(2, kind="intermittent", stuck_mean_s=0.2, free_mean_s=0.1, seed=5)
    a = list(zip(range(6), f.stuck_intervals_us(1_000_000), strict=False))
    b = list(zip(range(6), f.stuck_intervals_us(1_000_000), strict=False))
    assert a == b
    ivs = [iv for _, iv in a]
    assert ivs[0][0] == 1_000_000  # starts stuck at the injection
    for (s0, e0), (s1, _) in zip(ivs, ivs[1:], strict=False):
        assert s0 < e0 < s1


def test_batch_per_vehicle_faults_agree_with_the_scalar_plant():
    faults = [None, FaultSpec(1, 0.25), FaultSpec(2, kind="jam"), FaultSpec(3, kind="runaway"),
              FaultSpec(4, kind="intermittent", schedule_s=((0.05, 0.15),))]
    rng = np.random.default_rng(3)
    s0 = pl.initial_state(V, pos_m=(0, 0, 10), pitch_rad=[A] * 4, omega0_rad_s=W0)
    batch = pl.BatchPlant(np.tile(s0, (len(faults), 1)), V, FREE_AIR)
    scalars = [pl.Plant(V, FREE_AIR, s0) for _ in faults]
    for k in range(400):
        cmd = A + rng.uniform(-0.05, 0.05, 4)
        if k == 100:
            for n, f in enumerate(faults):
                batch.set_fault_at(n, f)
                scalars[n].set_fault(f)
        for n, p in enumerate(scalars):
            p.command(cmd, W0)
            batch.inputs[n, pl.U_PITCH_CMD] = cmd
            batch.inputs[n, pl.U_OMEGA0_CMD] = W0
            p.step()
        batch.step()
        for n, p in enumerate(scalars):
            assert_array_equal(batch.states[n], p.state)
    assert batch.faults[1:4] == [p.fault for p in scalars[1:4]]
