"""Headless flights on the nonlinear plant (short forms of the paper's experiment 1), sim time."""

import math
from pathlib import Path

import numpy as np
import pytest

from cvpp_sitl.apps.flight import FlightOptions, fly, plot_flight, with_hover_hold
from cvpp_sitl.autopilot.mission import load_mission
from cvpp_sitl.model import analysis
from cvpp_sitl.model.params import FaultSpec, NoiseParams, SimParams, VehicleParams

ROOT = Path(__file__).resolve().parent.parent
SQUARE = load_mission(ROOT / "missions" / "square.plan")
V = VehicleParams()  # 10 Hz servo lag by default (the paper's §5)
EXP1 = FaultSpec(1, 0.18)
W0 = 707.7


def test_experiment_1_square_without_noise(tmp_path):
    from mcap.reader import make_reader

    from cvpp_sitl.logs.recorder import Recorder

    log = tmp_path / "exp1.mcap"
    rec = Recorder(log, {"test": "exp1"})
    res = fly(SQUARE, vehicle=V, sim=SimParams(control_hz=250),
              options=FlightOptions(omega0=W0, fault=EXP1, hover_s=0.0, sensors="state",
                                    fault_knowledge="oracle"), recorder=rec)
    rec.close()
    assert res.mission_complete and res.landed
    assert res.landing_error_m <= 0.5
    assert res.tracking_rmse_m <= 0.25
    assert res.max_tracking_error_m <= 0.75
    # Regression guards, well above what it achieves (0.010 / 0.043 m) but far below the limits.
    assert res.tracking_rmse_m <= 0.03 and res.max_tracking_error_m <= 0.1
    assert res.options["servo_cutoff_hz"] == 10.0 and res.options["noise_snr_db"] is None
    # The log: the plant state every physics step, controller output every control step.
    counts: dict[str, int] = {}
    with open(log, "rb") as f:
        for _, channel, _ in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    steps = round(res.sim_time_s * 1000)
    assert counts["/plant/state"] == steps
    assert counts["/controller/output"] == steps // 4
    assert counts["/setpoint"] == steps // 4 and counts["/estimator/state"] == steps // 4
    assert counts["/fault"] == 1 and counts["/mission/event"] >= 8
    assert counts["/mission/items"] == 1
    # Regression: log info printed 0.059 m (distance to the moving setpoint, whole log) where
    # fly printed 0.010 m (horizontal distance to the path on the legs). One definition now
    # (autopilot.tracking): log info reproduces fly's figures from the log, exactly.
    from cvpp_sitl.logs.logtools import summarize

    info = summarize(log)["tracking"]
    for key, value in info.items():
        assert value == pytest.approx(res.tracking[key], rel=1e-12, abs=1e-15), key
    assert res.tracking["tracking_rmse_3d_m"] >= res.tracking["tracking_rmse_m"]
    assert res.summary()["tracking_rmse_3d_m"] == pytest.approx(res.tracking["tracking_rmse_3d_m"],
                                                               abs=1e-6)


def test_experiment_1_square_with_20_db_noise():
    res = fly(SQUARE, vehicle=V, sim=SimParams(control_hz=250, noise=NoiseParams(snr_db=20.0)),
              options=FlightOptions(omega0=W0, fault=EXP1, hover_s=0.0, seed=5,
                                    sensors="state", fault_knowledge="oracle"))
    assert res.mission_complete and res.landed and not res.crashed
    assert res.max_path_deviation_m <= 1.5
    assert res.max_path_deviation_m <= 0.15  # regression guard (0.057 m measured)
    assert res.options["noise_snr_db"] == 20.0


def test_hover_yaw_rate_settles_at_r_star():
    # 60 s hover hold after take-off; the yaw rate is uncontrolled and settles slowly.
    res = fly(SQUARE, vehicle=V, options=FlightOptions(omega0=W0, fault=EXP1, hover_s=60.0,
                                                       sensors="state",
                                                       fault_knowledge="oracle"))
    r_star = analysis.equilibrium(V, 1, 0.18, W0).r_star_rad_s
    assert res.r_star_rad_s == pytest.approx(r_star)
    assert abs(r_star) > 0.1  # a real spin: the test can fail
    assert res.hover_yaw_rate_rad_s == pytest.approx(r_star, abs=0.05 * abs(r_star) + 0.01)
    assert res.mission_complete


@pytest.mark.parametrize("angle", [0.25, None])
def test_fault_injected_mid_flight_at_5_m(angle):
    # Healthy take-off, hold at 5 m, propeller 3 sticks at t = 8 s (at 0.25 rad, or frozen where
    # it is): the controller switches law, loses < 1 m and flies on.
    opt = FlightOptions(omega0=W0, fault=FaultSpec(3, angle), fault_at_s=8.0, hover_s=10.0,
                        sensors="state", fault_knowledge="oracle")
    res = fly(SQUARE, vehicle=V, options=opt)
    assert res.trace["pos_enu_m"][np.searchsorted(res.trace["t_s"], 8.0), 2] == pytest.approx(
        5.0, abs=0.1)
    assert res.fault_altitude_loss_m is not None and res.fault_altitude_loss_m <= 1.0
    assert res.mission_complete and res.landed
    assert res.max_tracking_error_m <= 0.75
    assert res.options["stuck_prop"] == 3
    if angle is not None:
        assert res.options["stuck_angle_rad"] == angle


def test_auto_omega0_brings_the_hover_spin_to_zero():
    c = 0.18
    assert c >= analysis.c_dagger_rad(V)
    res = fly(SQUARE, vehicle=V, options=FlightOptions(omega0="auto", fault=FaultSpec(1, c),
                                                       hover_s=60.0, fault_knowledge="oracle"))
    assert res.options["omega0_rad_s"] == pytest.approx(analysis.omega0_zero_spin_rad_s(V, c))
    assert res.r_star_rad_s == pytest.approx(0.0, abs=1e-9)
    assert abs(res.hover_yaw_rate_rad_s) <= 0.01
    assert res.mission_complete and res.landed


def test_healthy_square_and_plot(tmp_path):
    res = fly(SQUARE, vehicle=V, options=FlightOptions(omega0=W0, hover_s=0.0, sensors="state"))
    assert res.mission_complete and res.landed and res.tracking_rmse_m <= 0.25
    assert res.r_star_rad_s is None and res.options["stuck_prop"] is None
    png = tmp_path / "fly.png"
    plot_flight(res, str(png))
    assert png.stat().st_size > 10_000
    s = res.summary()
    for key in ("mission_complete", "landed", "sim_time_s", "wall_time_s", "realtime_factor",
                "tracking_rmse_m", "max_tracking_error_m", "hover_yaw_rate_rad_s",
                "r_star_rad_s", "noise_snr_db", "servo_cutoff_hz", "omega0", "stuck_prop"):
        assert key in s
    assert all(not isinstance(v, float) or math.isfinite(v) for v in s.values())


def test_hover_hold_is_inserted_after_takeoff():
    items, seq = with_hover_hold(SQUARE.items, 30.0)
    assert seq == 2 and len(items) == len(SQUARE.items) + 1
    assert [i.seq for i in items] == list(range(1, len(items) + 1))
    assert items[1].command == 19 and items[1].param1 == 30.0  # NAV_LOITER_TIME
    assert with_hover_hold(SQUARE.items, 0.0) == (SQUARE.items, None)


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="stuck-angle"):
        FlightOptions(fault=FaultSpec(1, None))
    with pytest.raises(ValueError, match="hover_s"):
        FlightOptions(hover_s=-1.0)
    with pytest.raises(ValueError, match="stuck angle"):
        fly(SQUARE, options=FlightOptions(fault=FaultSpec(1, 0.5)))


def cli(argv: list[str]) -> int:
    """Run one of this module's subcommands through argparse, as ``cvpp-sitl`` does."""
    import importlib

    from cvpp_sitl.cli import _Parser

    parser = _Parser(prog="cvpp-sitl")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    importlib.import_module(f"cvpp_sitl.cli.{argv[0]}").add_parser(sub)
    args = parser.parse_args(argv)
    return args.func(args)


def test_fly_cli_json_and_log(tmp_path, capsys):
    import json

    from mcap.reader import make_reader

    log = tmp_path / "run.mcap"
    rc = cli(["fly", str(ROOT / "missions" / "square.waypoints"), "--stuck-prop", "1",
              "--stuck-angle", "0.18", "--omega0", "707.7", "--hover-s", "0", "--log", str(log),
              "--fault-knowledge", "oracle", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("mission_complete", "landed", "sim_time_s", "wall_time_s", "realtime_factor",
                "tracking_rmse_m", "max_tracking_error_m", "hover_yaw_rate_rad_s",
                "r_star_rad_s", "noise_snr_db", "servo_cutoff_hz", "omega0", "stuck_prop",
                "stuck_angle_rad"):
        assert key in out
    assert out["mission_complete"] and out["landed"] and out["log_path"] == str(log)
    with open(log, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = [a.name for a in reader.iter_attachments()]
    assert json.loads(meta["cvpp_sitl"]["options"])["fault"] == {"prop": 1, "angle_rad": 0.18,
                                                                "kind": "jam-at"}
    assert meta["cvpp_sitl"]["command"] == "fly"
    assert attachments == ["square.waypoints"]


def test_fly_cli_refuses_bad_input():
    from cvpp_sitl.cli import UsageError

    with pytest.raises(UsageError, match="stuck-prop"):
        cli(["fly", str(ROOT / "missions" / "square.plan"), "--stuck-angle", "0.1", "--no-log"])
    with pytest.raises(ValueError, match="pitch limit"):
        cli(["fly", str(ROOT / "missions" / "square.plan"), "--stuck-prop", "2",
             "--stuck-angle", "0.5", "--no-log"])
    with pytest.raises(ValueError, match="cannot read"):
        cli(["fly", "no-such-mission.plan", "--no-log"])


def test_a_flight_that_ends_in_the_ground_is_reported_as_a_crash():
    # Propeller 1 stuck at 0.05 rad at ω0 = 707.7 rad/s puts the free pair's trim 0.015 rad from
    # α_sat: no thrust margin, it flies into the ground (docs/controller.md, "Where it fails").
    from cvpp_sitl.autopilot.mission import load_mission

    result = fly(load_mission("missions/square.plan"), sim=SimParams(control_hz=250),
                 options=FlightOptions(fault=FaultSpec(1, 0.05), omega0=707.7, hover_s=0.0,
                                       sensors="state", fault_knowledge="oracle"))
    assert result.crashed
    assert not result.landed and not result.mission_complete
    assert result.impact["down_speed_m_s"] > 3.0  # reported with how it hit the ground


def test_the_square_the_tools_fly_is_the_repository_mission():
    # bench and square_realtime_factor fly SQUARE_PLAN: it must be missions/square.plan (a
    # package move once pointed it at a folder that does not exist).
    from cvpp_sitl.apps.flight import SQUARE_PLAN

    assert SQUARE_PLAN == ROOT / "missions" / "square.plan"
    assert SQUARE_PLAN.is_file()


def test_a_hover_hold_shorter_than_the_spin_up_warns(capsys):
    # Experiment 1 spins up with τ = Iz/(k_γ |r*|) = 0.25/(0.05 · 0.2393) = 20.9 s: a 15 s hold
    # measures r long before it reaches r*; fly must say so instead of printing it beside r*.
    assert cli(["fly", str(ROOT / "missions" / "square.plan"), "--stuck-prop", "1",
                "--stuck-angle", "0.18", "--hover-s", "15", "--fault-knowledge", "oracle",
                "--no-log", "--json"]) == 0
    out = capsys.readouterr()
    import json

    s = json.loads(out.out)
    assert s["spin_up_time_constant_s"] == pytest.approx(20.9, abs=0.05)
    assert s["hover_yaw_rate_converged"] is False
    assert s["hover_s_needed"] > 45
    assert "has not converged" in out.err and "--hover-s" in out.err


def test_the_square_with_the_fault_in_wind_and_light_turbulence_on_the_default_sensors():
    # How issue 10 is judged: the flight controller's sensors and EKF (the default), Dryden
    # turbulence at light intensity, a 5 m/s mean wind, propeller 1 stuck at 0.18 rad.
    from cvpp_sitl.model.params import TURBULENCE_W20_M_S, WindParams

    wind = WindParams(mean_east_m_s=5.0, turbulence_w20_m_s=TURBULENCE_W20_M_S["light"])
    res = fly(SQUARE, vehicle=V, sim=SimParams(control_hz=250, wind=wind),
              options=FlightOptions(omega0=W0, fault=EXP1, hover_s=0.0, seed=1,
                                    fault_knowledge="oracle"))  # from the start: the paper's
    assert res.options["sensors"] == "avionics"
    assert res.mission_complete and res.landed and not res.crashed
    t = res.tracking
    assert t["tracking_rmse_3d_m"] >= t["tracking_rmse_m"] > 0.0
    # the controller tracks its own estimate closely; the rest is the GPS's wandering error
    assert t["estimate_tracking_rmse_3d_m"] < 0.15
    assert t["tracking_rmse_3d_m"] < t["navigation_error_rms_m"] + 0.3


def test_model_mismatch_perturbs_the_plant_and_not_the_onboard_model():
    from cvpp_sitl.autopilot.vehicle import SimVehicle
    from cvpp_sitl.model.params import ModelMismatch

    veh = SimVehicle(V, SimParams(control_hz=250),
                     mismatch=ModelMismatch(mass=1.2, inertia_z=0.8, k1=0.9))
    assert veh.plant.vehicle.mass_kg == pytest.approx(1.2 * V.mass_kg)
    assert veh.plant.vehicle.k1_force == pytest.approx(0.9 * V.k1_force)
    assert veh.est.vehicle == V and veh.ctl.vehicle == V  # onboard: nominal
    res = fly(SQUARE, vehicle=V, options=FlightOptions(
        omega0=W0, fault=EXP1, hover_s=0.0, sensors="state", fault_knowledge="oracle",
        mismatch=ModelMismatch(mass=1.1, inertia_x=1.2, inertia_y=1.2, k3=1.2)))
    assert res.mission_complete and res.landed
    assert res.options["mismatch"]["mass"] == 1.1
