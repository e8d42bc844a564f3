"""GUIDED takeoff as a ground station asks for it (GUIDED, arm, then "takeoff 5", handed to
the vehicle directly; tests/test_e2e_mavproxy.py flies the same through MAVProxy): the full
runtime in simulated time, whatever the wait between arming and the takeoff command."""

import pytest

from cvpp_sitl.autopilot import commands as lc
from cvpp_sitl.autopilot.vocabulary import CopterMode
from cvpp_sitl.cli import build_parser
from cvpp_sitl.cli.run import build_runtime

ORIGIN = lc.Origin(link_id=0, sysid=255, compid=190)
ARM_AT_US = 3_000_000


def _takeoff(wait_s: float) -> tuple[float, float, float]:
    """Arm in GUIDED at 3 s, "takeoff 5" ``wait_s`` later; returns the true altitude above
    home at its highest and at the end, and home's."""
    args = build_parser().parse_args([
        "run", "--seed", "1", "--duration-s", repr(3.0 + wait_s + 14.0),
        "--param", "FS_GCS_ENABLE=0", "--speedup", "0", "--link", "udpin:127.0.0.1:0",
        "--log", "none", "--quiet",
    ])  # fmt: skip
    rt = build_runtime(args)
    home_z = float(rt.vehicle.plant.state[2])
    takeoff_us = ARM_AT_US + round(wait_s * 1e6)
    seen = {"peak": -1.0, "step": 0}

    def pilot(rt):
        v = rt.vehicle
        if seen["step"] == 0 and v.now_us >= ARM_AT_US:
            assert v.handle(lc.SetMode(CopterMode.GUIDED, origin=ORIGIN)).result == 0
            assert v.handle(lc.Arm(origin=ORIGIN)).result == 0
            seen["step"] = 1
        elif seen["step"] == 1 and v.now_us >= takeoff_us:
            assert v.handle(lc.Takeoff(5.0, origin=ORIGIN)).result == 0
            seen["step"] = 2
        seen["peak"] = max(seen["peak"], float(v.plant.state[2]) - home_z)

    rt.step_hooks.append(pilot)
    rt.run(install_signals=False)
    assert seen["step"] == 2
    return seen["peak"], float(rt.vehicle.plant.state[2]) - home_z, home_z


@pytest.mark.parametrize("wait_s", [0.3, 3.0])
def test_a_takeoff_to_5_m_overshoots_by_decimetres_at_most(wait_s):
    """Regression (CI, stop 17, MAVProxy's "takeoff 5" reached 5.60 m): 0.3 s after arming
    the vehicle climbed to 5.51 m (the reference left while the vehicle sat spooling up, then
    stopped dead at 5 m), 5.46 m after 3 s. Now 5.13 and 5.18 m (seed 1)."""
    peak, end, _ = _takeoff(wait_s)
    assert peak < 5.25, peak
    assert abs(end - 5.0) < 0.25, end  # the estimate's (barometer's) error, not the climb's


@pytest.mark.parametrize("target", [
    lc.PositionTarget(pos_enu_m=(3.0, 4.0, 6.0), origin=ORIGIN),  # SET_POSITION_TARGET_*
    lc.PositionTarget(vel_enu_m_s=(0.0, 0.0, 1.0), origin=ORIGIN),  # a climb, velocity only
    lc.Reposition(0.0, 0.0, 6.0, (3.0, 4.0, 6.0), origin=ORIGIN),  # DO_REPOSITION, "fly to"
], ids=["position", "velocity", "reposition"])
def test_a_target_on_the_ground_waits_for_the_takeoff(target):
    """Like ArduCopter's GUIDED (a position, velocity or reposition target while landed keeps
    the motors at ground idle until a takeoff: ModeGuided's pos/vel control runs only once the
    vehicle has taken off), the target is accepted and the vehicle stays down, saying why once;
    the takeoff then flies. Regression: these targets lifted the vehicle off by themselves (to
    6 m, or climbing at 1 m/s)."""
    args = build_parser().parse_args([
        "run", "--seed", "1", "--duration-s", "16", "--param", "FS_GCS_ENABLE=0",
        "--param", "DISARM_DELAY=0", "--speedup", "0", "--link", "udpin:127.0.0.1:0",
        "--log", "none", "--quiet",
    ])  # fmt: skip
    rt = build_runtime(args)
    home_z = float(rt.vehicle.plant.state[2])
    seen = {"step": 0, "grounded_peak": -1.0, "peak": -1.0, "texts": []}
    rt.text_listeners.append(lambda _now_us, _severity, text: seen["texts"].append(text))

    def pilot(rt):
        v = rt.vehicle
        alt = float(v.plant.state[2]) - home_z
        if seen["step"] == 0 and v.now_us >= ARM_AT_US:
            assert v.handle(lc.SetMode(CopterMode.GUIDED, origin=ORIGIN)).result == 0
            assert v.handle(lc.Arm(origin=ORIGIN)).result == 0
            seen["step"] = 1
        elif seen["step"] == 1 and v.now_us >= ARM_AT_US + 500_000:
            decision = v.handle(target)
            assert decision is None or decision.result == 0  # accepted, as ArduCopter does
            seen["step"] = 2
        elif seen["step"] == 2:
            seen["grounded_peak"] = max(seen["grounded_peak"], alt)
            if v.now_us >= ARM_AT_US + 6_000_000:
                assert v.handle(lc.Takeoff(5.0, origin=ORIGIN)).result == 0
                seen["step"] = 3
        elif seen["step"] == 3:
            seen["peak"] = max(seen["peak"], alt)

    rt.step_hooks.append(pilot)
    rt.run(install_signals=False)
    assert seen["step"] == 3
    assert seen["grounded_peak"] < 0.05, seen["grounded_peak"]  # on its legs for 5.5 s
    assert rt.vehicle.commander.armed  # not disarmed meanwhile (DISARM_DELAY=0)
    assert sum("take off first" in t for t in seen["texts"]) == 1, seen["texts"]
    assert seen["peak"] > 4.5, seen["peak"]  # the takeoff flew
