"""A trajectory streamed as GUIDED position targets with their velocity (MAVSDK offboard's
``set_position_velocity_ned``, a pymavlink script's SET_POSITION_TARGET_LOCAL_NED with both):
the full runtime in simulated time flies it, the vehicle close behind the moving point.
tests/test_commander.py checks the reference itself."""

import math

from cvpp_sitl.autopilot import commands as lc
from cvpp_sitl.autopilot.vocabulary import CopterMode
from cvpp_sitl.cli import build_parser
from cvpp_sitl.cli.run import build_runtime

ORIGIN = lc.Origin(link_id=0, sysid=255, compid=190)
SPEED_M_S = 2.0


def test_a_streamed_trajectory_is_flown_close_behind_its_point():
    """Take off to 5 m, then 20 s of targets at 10 Hz moving east at 2 m/s (seed 1); the true
    position's distance to the point from 8 s on. Regression: the targets' velocity was
    ignored and the reference braked toward each one, so the vehicle trailed by 2.4-2.6 m;
    now 1.0 m (the controller's own lag at 2 m/s)."""
    args = build_parser().parse_args([
        "run", "--seed", "1", "--duration-s", "37", "--param", "FS_GCS_ENABLE=0",
        "--speedup", "0", "--link", "udpin:127.0.0.1:0", "--log", "none", "--quiet",
    ])  # fmt: skip
    rt = build_runtime(args)
    seen = {"step": 0, "errors": []}

    def pilot(rt):
        v = rt.vehicle
        t, s = v.now_us, v.plant.state
        if seen["step"] == 0 and t >= 3_000_000:
            for command in (lc.SetMode(CopterMode.GUIDED, origin=ORIGIN), lc.Arm(origin=ORIGIN),
                            lc.Takeoff(5.0, origin=ORIGIN)):
                assert v.handle(command).result == 0
            seen["step"] = 1
        elif seen["step"] == 1 and t >= 15_000_000:
            seen.update(step=2, t0=t, x0=float(s[0]), y0=float(s[1]))
        if seen["step"] == 2 and (t - seen["t0"]) % 100_000 == 0:
            tau = (t - seen["t0"]) * 1e-6
            if tau <= 20.0:
                x = seen["x0"] + SPEED_M_S * tau
                v.handle(lc.PositionTarget(pos_enu_m=(x, seen["y0"], 5.0),
                                           vel_enu_m_s=(SPEED_M_S, 0.0, 0.0), origin=ORIGIN))
                if tau >= 8.0:
                    seen["errors"].append(math.hypot(s[0] - x, s[1] - seen["y0"]))

    rt.step_hooks.append(pilot)
    rt.run(install_signals=False)
    errors = seen["errors"]
    assert len(errors) == 121
    assert max(errors) < 1.5, (min(errors), max(errors))
