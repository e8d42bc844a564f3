"""Experiment 2: recovery from random attitudes, all trials through the batch plant at once."""

import numpy as np
import pytest

from cvpp_sitl.apps import montecarlo as mc
from cvpp_sitl.model.params import NoiseParams


@pytest.fixture(scope="module")
def result():
    return mc.run(mc.MonteCarloOptions(trials=100, seed=0))


def test_experiment_2_success_rate(result):
    # The paper reports 95 % over 100 trials; the criterion is numeric (paper-notes item 6).
    assert result.trials == 100
    assert result.success_rate >= 0.95
    o = result.options
    assert (o.prop, o.stuck_angle_rad, o.omega0_rad_s, o.max_angle_rad) == (1, 0.05, 996.9, 1.57)
    assert result.sim_time_s == pytest.approx(o.criterion.settle_s)


def test_initial_attitudes_cover_the_range(result):
    for a in (result.roll0_rad, result.pitch0_rad):
        assert np.all(np.abs(a) <= 1.57)
        assert a.min() < -1.2 and a.max() > 1.2  # large angles of both signs are tried


def test_defaults_are_harder_than_the_paper(result):
    # 20 dB noise, the estimator from its first measurement, rates and velocities drawn too
    s = result.summary()
    assert s["noise_snr_db"] == 20.0 and s["estimator_start"] == "first measurement"
    assert s["max_rate_rad_s"] > 0 and s["max_speed_m_s"] > 0


def test_the_success_rate_has_its_confidence_interval(result):
    from scipy.stats import binomtest

    s = result.summary()
    lo, hi = s["success_rate_ci95_wilson"]
    assert lo <= s["success_rate"] <= hi
    # against an independent value: 95/100 -> Wilson [0.888, 0.978] (closed form)
    ci = binomtest(95, 100).proportion_ci(method="wilson")
    z = 1.959964
    p, n = 0.95, 100
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert (ci.low, ci.high) == pytest.approx((centre - half, centre + half), abs=1e-9)
    lo, hi = s["success_rate_ci95_clopper_pearson"]
    assert lo <= s["success_rate"] <= hi


def test_a_steady_wind_tilt_is_not_a_failure():
    # Hovering in a 15 m/s wind the thrust leans 13 degrees into the drag: the criterion measures
    # the tilt from that trim, so the raw tilt (above a 0.02 rad bound) does not fail the trials.
    crit = mc.SuccessCriterion(tilt_rad=0.02)
    res = mc.run(mc.MonteCarloOptions(trials=20, seed=5, max_angle_rad=0.3, max_rate_rad_s=0.0,
                                      max_speed_m_s=0.0, max_wind_m_s=15.0, criterion=crit),
                 noise=NoiseParams())
    windy = res.draws["wind_speed_m_s"] > 12.0
    assert windy.any()
    assert res.success[windy].all()
    trim = np.arctan(0.01 * res.draws["wind_speed_m_s"] ** 2 / 10.0)  # k_β w² / (m g)
    assert trim[windy].min() > 0.02  # a criterion on the raw tilt would have failed them


def test_draws_perturb_the_plant_only():
    res = mc.run(mc.MonteCarloOptions(trials=10, seed=2, mismatch=0.1, servo_hz_range=(5, 10)))
    f = res.draws["mismatch"]
    assert np.all(np.abs(f["mass"] - 1) <= 0.1) and np.std(f["k1"]) > 0
    assert np.all((res.draws["servo_cutoff_hz"] >= 5) & (res.draws["servo_cutoff_hz"] <= 10))


def test_summary_prints_the_criterion(result):
    s = result.summary()
    assert s["criterion"]["tilt_rad"] == 0.05 and "t = 5 s" in s["criterion"]["text"]
    assert {"trials", "successes", "success_rate", "wall_time_s"} <= set(s)
    assert len(s["failures"]) == result.trials - result.successes


def test_same_seed_same_result(result):
    again = mc.run(mc.MonteCarloOptions(trials=100, seed=0))
    assert np.array_equal(again.roll0_rad, result.roll0_rad)
    assert np.array_equal(again.success, result.success)
    assert np.array_equal(again.final_distance_m, result.final_distance_m)


def test_criterion_can_fail():
    # An impossibly tight criterion fails every trial: the check is not a tautology.
    tight = mc.SuccessCriterion(settle_s=0.5, tilt_rad=1e-4, rate_rad_s=1e-4, position_m=1e-4)
    res = mc.run(mc.MonteCarloOptions(trials=20, seed=1, criterion=tight))
    assert res.successes == 0


def test_without_noise_the_paper_setting_recovers_every_trial():
    res = mc.run(mc.MonteCarloOptions(trials=50, seed=2, max_rate_rad_s=0.0, max_speed_m_s=0.0),
                 noise=NoiseParams())
    assert res.success_rate == 1.0
    assert res.noise_snr_db is None


def test_bad_options():
    with pytest.raises(ValueError, match="trials"):
        mc.MonteCarloOptions(trials=0)
    with pytest.raises(ValueError, match="tilt_rad"):
        mc.SuccessCriterion(tilt_rad=0.0)
    with pytest.raises(ValueError, match="propeller"):
        mc.MonteCarloOptions(prop=5)


def test_fig7_plot(result, tmp_path):
    png = tmp_path / "fig7.png"
    mc.plot(result, str(png))
    assert png.stat().st_size > 10_000


def test_montecarlo_cli_json(capsys):
    import json

    from test_flight import cli

    assert cli(["montecarlo", "--trials", "20", "--seed", "4", "--position-bound", "0.3",
                "--fault-knowledge", "oracle", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["trials"] == 20 and out["success_rate"] == out["successes"] / 20 >= 0.95
    assert out["criterion"]["position_m"] == 0.3
    assert {"successes", "wall_time_s", "criterion"} <= set(out)


def test_montecarlo_log_holds_every_trial_and_the_criterion(tmp_path, capsys):
    from mcap.reader import make_reader

    from cvpp_sitl.cli import main
    from cvpp_sitl.logs.logtools import read_log

    log = tmp_path / "mc.mcap"
    assert main(["montecarlo", "--trials", "8", "--seed", "3", "--log", str(log), "--json"]) == 0
    trials = [m.data for m in read_log(log, topics=["/montecarlo/trial"])]
    assert [t["trial"] for t in trials] == list(range(8))
    assert all(abs(t["roll0_rad"]) <= 1.57 and abs(t["pitch0_rad"]) <= 1.57 for t in trials)
    with open(log, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert "tilt" in meta["montecarlo"]["criterion"]


def test_a_gust_along_the_wind_reaches_the_trials():
    calm = mc.run(mc.MonteCarloOptions(trials=6, seed=4, max_wind_m_s=5.0))
    gusty = mc.run(mc.MonteCarloOptions(trials=6, seed=4, max_wind_m_s=5.0, gust_m_s=6.0,
                                        gust_s=1.0, gust_start_s=3.0))
    assert gusty.summary()["gust"]["peak_m_s"] == 6.0
    assert not np.array_equal(calm.final_distance_m, gusty.final_distance_m)
