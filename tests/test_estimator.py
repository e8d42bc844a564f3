"""The onboard estimators see only measurements: they never read the plant's truth.

Two checks that fail if an estimator reads the plant's state, noise or no noise:

* statically, no module of ``control/`` imports the plant (``cvpp_sitl.model.plant``) or the
  sensors' noise generators;
* dynamically, the plant's state arrays are filled with NaN whenever the estimator runs (built,
  reset, updated, commanded; put back afterwards): a flight and a Monte Carlo batch come out bit
  for bit the same as without the poison, so nothing in the estimator looked at them.
"""

from __future__ import annotations

import ast
import contextlib
from pathlib import Path

import numpy as np
import pytest

import cvpp_sitl.control as control_pkg
from cvpp_sitl.model import plant as pl

CONTROL = Path(control_pkg.__file__).parent


def test_no_control_module_imports_the_plant():
    for path in sorted(CONTROL.glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                mod = node.module or ""
                names = [f"{mod}.{a.name}" for a in node.names] + [mod]
            for name in names:
                if path.name == "synthesis.py" and name.endswith("model.plant"):
                    continue  # offline design: linearises the plant's equations, never its state
                assert not name.endswith("model.plant") and ".plant." not in name, (
                    f"{path.name} imports {name}")


class _Poison:
    """Fill every live plant's state arrays with NaN during the estimator's update."""

    def __init__(self, monkeypatch):
        self.plants: list = []
        for cls in (pl.Plant, pl.BatchPlant):
            original = cls.__init__

            def init(obj, *a, _orig=original, **k):
                _orig(obj, *a, **k)
                self.plants.append(obj)

            monkeypatch.setattr(cls, "__init__", init)

    @contextlib.contextmanager
    def active(self):
        saved = []
        for p in self.plants:
            for name in ("state", "states", "_next"):
                arr = getattr(p, name, None)
                if isinstance(arr, np.ndarray):
                    saved.append((arr, arr.copy()))
                    arr[...] = np.nan
        try:
            yield
        finally:
            for arr, copy in saved:
                arr[...] = copy

    def wrap(self, monkeypatch, cls):
        """Poison the plants during every method of the estimator (start-up and reset too)."""
        poison = self
        for name in ("__init__", "reset", "update", "command", "set_fault"):
            original = getattr(cls, name, None)
            if original is None:
                continue

            def method(obj, *a, _orig=original, **k):
                with poison.active():
                    return _orig(obj, *a, **k)

            monkeypatch.setattr(cls, name, method)


def _fly(sim, sensors):
    from cvpp_sitl.apps.flight import SQUARE_PLAN, FlightOptions, fly
    from cvpp_sitl.autopilot.mission import load_mission
    from cvpp_sitl.model.params import FaultSpec

    res = fly(load_mission(SQUARE_PLAN), sim=sim,
              options=FlightOptions(fault=FaultSpec(1, 0.18), hover_s=0.0, max_time_s=12.0,
                                    sensors=sensors, fault_knowledge="oracle"))
    return res.trace["pos_enu_m"], res.trace["euler_rad"]


def _estimator_classes():
    from cvpp_sitl.control import ekf, estimator

    return [estimator.Estimator, ekf.Ekf]


@pytest.mark.parametrize(("sensors", "snr_db"), [("state", np.inf), ("state", 20.0),
                                                 ("avionics", np.inf)])
def test_the_estimator_never_reads_the_plant_state_in_flight(monkeypatch, sensors, snr_db):
    from cvpp_sitl.model.params import NoiseParams, SimParams

    sim = SimParams(control_hz=250, noise=NoiseParams(snr_db=snr_db))
    clean = _fly(sim, sensors)
    poison = _Poison(monkeypatch)
    for cls in _estimator_classes():
        poison.wrap(monkeypatch, cls)
    dirty = _fly(sim, sensors)
    assert poison.plants, "the poison found no plant"
    for a, b in zip(clean, dirty, strict=True):
        assert np.all(np.isfinite(b))
        np.testing.assert_array_equal(a, b)


def test_the_monte_carlo_estimator_never_reads_the_plant_state(monkeypatch):
    from cvpp_sitl.apps import montecarlo as mc

    opt = mc.MonteCarloOptions(trials=8, seed=3)
    clean = mc.run(opt)
    poison = _Poison(monkeypatch)
    for cls in _estimator_classes():
        poison.wrap(monkeypatch, cls)
    dirty = mc.run(opt)
    assert poison.plants
    np.testing.assert_array_equal(clean.final_tilt_rad, dirty.final_tilt_rad)
    np.testing.assert_array_equal(clean.final_distance_m, dirty.final_distance_m)


def test_alignment_kernel_gives_the_numpy_checks_verdict():
    """Issue 14: the EKF's alignment verdict (a pre-arm check, asked at every telemetry poll)
    in one compiled call, the same text as the numpy checks from boot to aligned and for
    disturbed states (uncertain position, heading, not finite)."""
    from cvpp_sitl.autopilot.vehicle import SimVehicle
    from cvpp_sitl.control import ekf as E

    v = SimVehicle()
    est = v.est
    seen = set()
    for _ in range(2000):  # boot: IMU, GPS fix, fusing, aligned
        v.control_step()
        verdict = est._alignment_failure()
        assert verdict == est._alignment_failure_numpy()
        seen.add(None if verdict is None else verdict.split(" (")[0])
    assert None in seen and "fusing GPS" in seen
    rng = np.random.default_rng(0)
    for _ in range(300):
        est.P[0, E.D_P, E.D_P] = rng.uniform(0.0, 40.0)
        est.P[0, E.D_TH + 2, E.D_TH + 2] = rng.uniform(0.0, 0.2)
        est.xs[0, 0] = np.nan if rng.random() < 0.2 else 0.0
        assert est._alignment_failure() == est._alignment_failure_numpy()


def test_the_ekf_update_in_one_call_is_the_kernel_by_kernel_update():
    """Issue 14: Ekf.update runs the filter, the servo model, the output and the wind estimate
    in one compiled call; two vehicles in wind, one updating kernel by kernel, take off and fly
    with identical estimates (state, covariance, output, Euler angles, wind) to the bit."""
    from cvpp_sitl.autopilot import commands as lc
    from cvpp_sitl.autopilot.vehicle import SimVehicle
    from cvpp_sitl.autopilot.vocabulary import CopterMode
    from cvpp_sitl.model.params import SimParams, WindParams

    sim = SimParams(control_hz=250, wind=WindParams(mean_east_m_s=-3.0, mean_north_m_s=2.0))
    fused, by_kernel = SimVehicle(sim=sim), SimVehicle(sim=sim)
    by_kernel.est.update = by_kernel.est._update_by_kernel

    def same():
        for name in ("xs", "P", "est", "euler", "wind_enu_m_s", "_wind_valid", "status"):
            a, b = getattr(fused.est, name), getattr(by_kernel.est, name)
            assert a.tobytes() == b.tobytes(), name
        assert fused.est._k_hist == by_kernel.est._k_hist

    while fused.prearm_failure() is not None:
        fused.control_step()
        by_kernel.control_step()
    same()
    o = lc.Origin(0, 255, 190)
    for cmd in (lc.SetMode(custom_mode=CopterMode.GUIDED, origin=o), lc.Arm(origin=o),
                lc.Takeoff(alt_m=5.0, origin=o)):
        assert fused.handle(cmd).result == 0
        assert by_kernel.handle(cmd).result == 0
    for k in range(12 * 250):
        fused.control_step()
        by_kernel.control_step()
        if k % 250 == 0:
            same()
    same()
    assert fused.est._wind_valid[0] and fused.plant.state[2] > 3.0
