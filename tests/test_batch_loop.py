"""The fused batch closed loop (issue 14): the same numbers as the Python loop, bit for bit.

:mod:`cvpp_sitl.autopilot.batch_loop` runs the Monte Carlo's closed loop (plant, sensors,
estimator, detector, controller) as one compiled call per chunk of control periods, with the
plant stepped in structure of arrays (``model.plant.step_lanes_kernel``). These tests run small
batches both ways and compare every figure the Monte Carlo reports, check the lanes' step
against the scalar step, and check the onboard kernels in the fused loop get no world array.
"""

import ast
import inspect
import math

import numpy as np
import pytest

from cvpp_sitl.apps import montecarlo as mc
from cvpp_sitl.autopilot import batch_loop
from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.params import NoiseParams, SimParams, VehicleParams

V = VehicleParams()


@pytest.fixture(scope="module")
def gains():
    from cvpp_sitl.control.synthesis import default_gains

    return default_gains(V)


def _same_result(a, b):
    for name in ("success", "final_tilt_rad", "final_rate_rad_s", "final_distance_m",
                 "roll0_rad", "pitch0_rad"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.tobytes() == y.tobytes(), name
    assert a.successes == b.successes and a.sim_time_s == b.sim_time_s
    assert a.detector == b.detector  # per trial: detection, isolation, ĉ, false alarms


@pytest.mark.parametrize("knowledge, options, noise", [
    # random faults (jam, jam-at, runaway on any propeller) with onsets inside the first chunk
    # and after it (a chunk is 256 periods: 1.024 s), plant mismatch and servo bandwidths drawn
    ("detect", dict(trials=40, seed=3, random_faults=True, max_onset_s=1.5, mismatch=0.1,
                    servo_hz_range=(6.0, 12.0)), None),
    ("oracle", dict(trials=33, seed=4, random_faults=True, max_onset_s=1.5), None),
    # the paper's setting: the fault there from the start; no noise
    ("detect", dict(trials=5, seed=1), NoiseParams()),
])
def test_the_fused_loop_gives_the_python_loops_numbers(gains, knowledge, options, noise):
    opt = mc.MonteCarloOptions(**options, criterion=mc.SuccessCriterion(settle_s=2.2))
    a = mc.run(opt, gains=gains, knowledge=knowledge, noise=noise, loop="python")
    b = mc.run(opt, gains=gains, knowledge=knowledge, noise=noise, loop="fused")
    _same_result(a, b)
    if knowledge == "detect":
        assert b.detector["detected"] >= 1  # the comparison covers detections and isolations
        assert any(t["isolated_prop"] for t in b.detector["per_trial"])


def test_with_the_ground_on_the_fused_loop_steps_the_scalar_step(gains, monkeypatch):
    # the Monte Carlo flies in free air; with the ground on (the trials start at z = 0, so
    # they touch down, some crash) the fused loop steps each block by the scalar step
    def grounded(**kw):
        return SimParams(**{**kw, "ground_enabled": True})

    monkeypatch.setattr(mc, "SimParams", grounded)
    opt = mc.MonteCarloOptions(trials=10, seed=2, criterion=mc.SuccessCriterion(settle_s=1.2))
    a = mc.run(opt, gains=gains, knowledge="detect", loop="python")
    b = mc.run(opt, gains=gains, knowledge="detect", loop="fused")
    _same_result(a, b)


def test_what_the_fused_loop_does_not_cover_runs_on_the_python_loop(gains):
    windy = mc.MonteCarloOptions(trials=3, max_wind_m_s=5.0,
                                 criterion=mc.SuccessCriterion(settle_s=0.2))
    with pytest.raises(ValueError, match="wind"):
        mc.run(windy, gains=gains, loop="fused")
    a = mc.run(windy, gains=gains, loop="auto")
    b = mc.run(windy, gains=gains, loop="python")
    _same_result(a, b)
    with pytest.raises(ValueError, match="loop must be"):
        mc.run(windy, gains=gains, loop="numba")


def _random_lanes(rng, n):
    """States, inputs and parameter rows of n vehicles in free air, stuck servos of each kind."""
    sim = SimParams(ground_enabled=False)
    states = np.empty((n, pl.NX))
    params = np.empty((n, pl.NP))
    inputs = np.zeros((n, pl.NU))
    for i in range(n):
        states[i] = pl.initial_state(
            V, pos_m=rng.uniform(-5, 5, 3), vel_m_s=rng.uniform(-3, 3, 3),
            euler_rad=rng.uniform(-1.5, 1.5, 3), rates_rad_s=rng.uniform(-4, 4, 3),
            pitch_rad=rng.uniform(-0.3, 0.3, 4), omega0_rad_s=rng.uniform(600, 1100))
        veh = VehicleParams(mass_kg=rng.uniform(0.9, 1.1),
                            servo_cutoff_hz=[0.0, 5.0, 10.0][i % 3])
        params[i] = pl.pack_params(veh, sim)
    inputs[:, pl.U_PITCH_CMD] = rng.uniform(-0.5, 0.5, (n, 4))  # beyond ±α_sat too
    inputs[:, pl.U_OMEGA0_CMD] = rng.uniform(0, 1500, n)
    inputs[:, pl.U_WIND] = rng.uniform(-5, 5, (n, 3))
    inputs[:, pl.U_FORCE] = rng.uniform(-1, 1, (n, 3))
    inputs[:, pl.U_TORQUE] = rng.uniform(-0.1, 0.1, (n, 3))
    inputs[:, pl.U_STUCK] = rng.integers(-1, 4, n)
    inputs[:, pl.U_STUCK_TARGET] = np.where(rng.random(n) < 0.5, math.nan,
                                            rng.uniform(-0.5, 0.5, n))
    states[3, pl.CRASHED] = 1.0  # a wreck keeps its state
    states[3, pl.ON_GROUND] = 1.0
    return states, inputs, params


def test_the_lanes_step_is_the_scalar_step_bit_for_bit():
    rng = np.random.default_rng(11)
    n = pl.LANES
    states, inputs, params = _random_lanes(rng, n)
    dt = 0.001
    want = states.copy()
    nxt = np.empty(pl.NX)
    work = np.empty(pl.NWORK)
    s = np.ascontiguousarray(states.T).ravel()
    u = np.ascontiguousarray(inputs.T).ravel()
    p = np.ascontiguousarray(params.T).ravel()
    decay = np.empty(n)
    pl.lane_decay(p, dt, decay)
    out = np.empty_like(s)
    for _ in range(50):
        for i in range(n):
            pl.step_kernel(want[i], inputs[i], params[i], dt, nxt, work)
            want[i] = nxt
        pl.step_lanes_kernel(s, u, p, decay, dt, out)
        s, out = out, s
    got = s.reshape(pl.NX, n).T
    assert got.tobytes() == want.tobytes()
    assert np.all(np.isfinite(got))


#: what only the world may touch inside the fused kernel (the plant, its inputs and faults,
#: the truth the sensors read, their noise)
WORLD = {"states", "inputs", "pparams", "normals", "sigma", "act_normals", "act_k", "act_sig",
         "onset_us", "pending", "fault_prop", "fault_target", "injected_angle", "st", "u", "pp",
         "truth", "sa", "sb", "uin", "par", "decay", "work", "nxt", "tgt", "angle"}
ONBOARD_KERNELS = {"filter_kernel", "fdi_kernel", "control_kernel", "probe_kernel"}


def _names(node):
    return {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}


def _base(target):
    """The array (or name) an assignment writes: ``a`` of ``a[i, j] = ...``."""
    while isinstance(target, ast.Subscript):
        target = target.value
    return target.id if isinstance(target, ast.Name) else None


def test_the_onboard_kernels_in_the_fused_loop_get_no_world_array():
    tree = ast.parse(inspect.getsource(batch_loop.closed_loop_kernel.py_func))
    calls = [c for c in ast.walk(tree) if isinstance(c, ast.Call)
             and isinstance(c.func, ast.Name) and c.func.id in ONBOARD_KERNELS]
    assert {c.func.id for c in calls} == ONBOARD_KERNELS
    for c in calls:
        leaked = set().union(*(_names(a) for a in c.args)) & WORLD
        assert not leaked, f"{c.func.id} gets {leaked}"
    # the onboard side learns of a fault from the truth only in the paper's oracle setting:
    # every write of an onboard belief from the injected angle sits under `if oracle`
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and _names(node.test) == {"oracle"}:
            continue
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _names(child.test) == {"oracle"}:
                continue
            if isinstance(child, ast.Assign) and "angle" in _names(child.value):
                targets = {_base(t) for t in child.targets}
                assert targets <= WORLD, f"line {child.lineno}: {targets} from the truth"


def test_the_fused_loop_threads_default_to_every_core(monkeypatch):
    import numba

    monkeypatch.delenv("CVPP_SITL_THREADS", raising=False)
    assert batch_loop.threads() == numba.config.NUMBA_NUM_THREADS
    monkeypatch.setenv("CVPP_SITL_THREADS", "1")
    assert batch_loop.threads() == 1
    monkeypatch.setenv("CVPP_SITL_THREADS", "junk")
    assert batch_loop.threads() == numba.config.NUMBA_NUM_THREADS


def test_the_fused_kernel_runs_on_its_threads_after_the_python_first_period(gains, monkeypatch):
    # the first period runs in Python, where BatchPlant.step (N >= 64: its prange kernel) sets
    # numba's threads to its own default (1); the fused kernel must still get batch_loop.threads()
    import numba

    monkeypatch.delenv("CVPP_SITL_THREADS", raising=False)
    seen = []
    kernel = batch_loop.closed_loop_kernel

    def spy(*args):
        seen.append(numba.get_num_threads())
        return kernel(*args)

    monkeypatch.setattr(batch_loop, "closed_loop_kernel", spy)
    before = numba.get_num_threads()
    mc.run(mc.MonteCarloOptions(trials=pl.PARALLEL_MIN_VEHICLES,
                                criterion=mc.SuccessCriterion(settle_s=0.1)),
           gains=gains, knowledge="oracle", loop="fused")
    assert seen and set(seen) == {batch_loop.threads()}
    assert numba.get_num_threads() == before  # restored
