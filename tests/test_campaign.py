"""Campaigns: spec validation, per-trial determinism, Parquet chunks and resume, Dask, report.

The rows of a campaign must depend only on the spec and the trial index: the same with any
chunking, in this process, on a local Dask cluster, or on a scheduler and workers started with
Dask's own commands (the loopback test at the end).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from cvpp_sitl.apps.campaign import report as rp
from cvpp_sitl.apps.campaign.results import ResultsDir, chunk_name, plan_chunks
from cvpp_sitl.apps.campaign.runner import Campaign
from cvpp_sitl.apps.campaign.spec import SpecError, load_spec, parse_spec, trial_inputs
from cvpp_sitl.apps.campaign.trials import run_chunk
from cvpp_sitl.cli import main
from cvpp_sitl.model import analysis
from cvpp_sitl.model.disturbance import WindModel
from cvpp_sitl.model.params import ModelMismatch, NoiseParams, VehicleParams, WindParams
from cvpp_sitl.model.sensors import StateSensors, measure_kernel
from cvpp_sitl.model.wind_batch import BatchWindModel


def small(**campaign) -> dict:
    """A short hover campaign: 2 propellers x 2 angles, random attitudes, noise and gusts."""
    return {
        "campaign": {"scenario": "hover", "trials_per_cell": 5, "seed": 7, "chunk_trials": 5,
                     **campaign},
        "factors": {"prop": [1, 2], "c_rad": [0.05, 0.2],
                    "roll0_rad": {"uniform": [-1.2, 1.2]}, "pitch0_rad": {"uniform": [-1.2, 1.2]},
                    "r0_rad_s": {"normal": [0.0, 0.2]}, "snr_db": 20,
                    "gust_std_m_s": {"uniform": [0.0, 1.0]}},
        "hover": {"duration_s": 1.0, "r_window_s": 0.5},
        "criterion": {"settle_s": 1.0},
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> pa.Table:
    """The small campaign run in this process, in chunks of 5 (one per cell)."""
    out = tmp_path_factory.mktemp("ref")
    Campaign(parse_spec(small()), out).run(in_process=True, progress=False)
    return ResultsDir(out).read()


def assert_same_rows(a: pa.Table, b: pa.Table) -> None:
    """Same columns, same values bit for bit (nan included: Arrow's equals says nan != nan)."""
    assert a.schema == b.schema and a.num_rows == b.num_rows
    for name in a.column_names:
        x = a.column(name).to_numpy(zero_copy_only=False)
        y = b.column(name).to_numpy(zero_copy_only=False)
        if x.dtype == np.float64:
            x, y = x.view(np.int64), y.view(np.int64)
        assert np.array_equal(x, y), name


# --- the spec ----------------------------------------------------------------------------------

def test_cells_and_trial_layout():
    spec = parse_spec(small())
    assert spec.grid_names == ("prop", "c_rad") and spec.n_cells == 4 and spec.trials == 20
    assert spec.cell_values(0) == {"prop": 1, "c_rad": 0.05}
    assert spec.cell_values(3) == {"prop": 2, "c_rad": 0.2}
    t = trial_inputs(spec, 13)
    assert (t["cell"], t["rep"], t["prop"], t["c_rad"]) == (2, 3, 2, 0.05)
    assert t == trial_inputs(spec, 13)  # a function of (spec, index) alone
    assert t["roll0_rad"] != trial_inputs(spec, 12)["roll0_rad"]
    # a linspace grid and a total trial count
    spec = parse_spec({"campaign": {"trials": 12}, "factors": {
        "omega0": {"linspace": [800, 1000, 3]}, "prop": [1, 3]}})
    assert spec.trials_per_cell == 2 and spec.factors["omega0"].values == (800.0, 900.0, 1000.0)
    assert parse_spec({"campaign": {"trials": 2}, "factors": {"omega0": [900, "auto"]}}
                      ).factors["omega0"].values == (900.0, "auto")


@pytest.mark.parametrize("patch, message", [
    ({"factors": {"c_rad": {"uniform": [0.0, 0.1]}}}, "shares c_rad"),
    ({"factors": {"wind_speed": 3}}, "unknown factor"),
    ({"factors": {"c_rad": 0.5}}, "outside ±0.3142"),
    ({"factors": {"omega0": 2000}}, "ω_max"),
    ({"factors": {"fault_onset_s": 1.0}}, "fault_onset_s: the fault must appear before"),
    ({"factors": {"vel0_up_m_s": 1.0}, "campaign": {"scenario": "square"}},
     "does not apply to scenario 'square'"),
    ({"factors": {"fault_kind": "wobble"}}, "fault_kind must be one of"),
    ({"factors": {"fault_knowledge": {"choice": ["oracle", "detect"]}}},
     "shares fault_knowledge"),
    ({"factors": {"turbulence_w20_m_s": "gale"}}, "none, light, moderate, severe"),
    ({"factors": {"turbulence_w20_m_s": {"choice": ["light", "severe"]}}},
     "shares turbulence_w20_m_s"),
    ({"factors": {"sensors": "fc"}}, "'avionics' cannot fly the hover-recovery batch"),
    ({"factors": {"sensors": "gps"}}, "must be one of \\['state', 'avionics'\\]"),
    ({"factors": {"mismatch_mass_frac": [-1.0, 0.1]}}, "must be > -1"),
    ({"factors": {"mismatch_k4_frac": {"normal": [0.0, 0.1]}}}, "use uniform or choice"),
    ({"factors": {"gust_duration_s": 0.0}}, "gust_duration_s: must be > 0"),
    ({"campaign": {"metrics": ["survived", "detecton_delay_s"]}}, "'detecton_delay_s' is not a"),
    ({"campaign": {"metrics": ["tracking_rmse_m"]}}, "not a metric of scenario 'hover'"),
    ({"campaign": {"trials": 7, "trials_per_cell": None}}, "not a multiple of the 4 grid"),
    ({"hover": {"duration_s": 0.5}}, "shorter than criterion.settle_s"),
    ({"hover": {"durations": 0.5}}, "unknown key"),
])
def test_bad_specs_are_refused_naming_the_key(patch, message):
    data = small()
    for table, values in patch.items():
        for k, v in values.items():
            if v is None:
                data[table].pop(k, None)
            else:
                data[table][k] = v
    if "trials" in data["campaign"]:
        data["campaign"].pop("trials_per_cell", None)
    with pytest.raises(SpecError, match=message):
        parse_spec(data)


def test_an_intermittent_fault_in_a_flight_needs_an_onset():
    data = {"campaign": {"scenario": "square", "trials_per_cell": 1},
            "factors": {"fault_kind": "intermittent"}}
    with pytest.raises(SpecError, match="intermittent fault in a flight starts at its onset"):
        parse_spec(data)
    data["factors"]["fault_onset_s"] = {"uniform": [0.0, 5.0]}
    with pytest.raises(SpecError, match="give fault_onset_s > 0"):
        parse_spec(data)
    data["factors"]["fault_onset_s"] = {"uniform": [1.0, 5.0]}
    assert parse_spec(data).factors["fault_kind"].value == "intermittent"


def test_pending_factors_at_todays_value_are_accepted():
    """fault_knowledge = 'oracle' is what this build does: accepted, not silently ignored."""
    data = small()
    data["factors"]["fault_knowledge"] = "oracle"
    data["factors"]["sensors"] = "state"
    assert parse_spec(data).factors["fault_knowledge"].value == "oracle"


def test_the_specs_the_docs_name_are_in_the_tree_and_parse():
    """README and docs/campaign.md point at docs/campaigns/*.toml: each exists, parses, and is
    not git-ignored (a `campaigns/` pattern once hid them all from the repository)."""
    import re
    import shutil

    root = Path(__file__).resolve().parents[1]
    named = set()
    for doc in ("README.md", "docs/campaign.md"):
        named |= set(re.findall(r"docs/campaigns/[\w.-]+\.toml", (root / doc).read_text()))
    assert {"docs/campaigns/envelope-100k.toml", "docs/campaigns/faults-hover.toml"} <= named
    for name in sorted(named):
        assert load_spec(root / name).trials > 0, name
    if shutil.which("git") and (root / ".git").exists():
        ignored = subprocess.run(["git", "-C", str(root), "check-ignore", *sorted(named)],
                                 capture_output=True, text=True)
        assert ignored.stdout == "", f"git-ignored: {ignored.stdout}"


def test_yaml_and_toml_specs_are_the_same_campaign(tmp_path):
    toml = tmp_path / "a.toml"
    toml.write_text('[campaign]\nname = "x"\ntrials_per_cell = 3\n[factors]\nprop = [1, 2]\n'
                    'roll0_rad = { uniform = [-1, 1] }\nsnr_db = "inf"\n')
    yaml = tmp_path / "a.yaml"
    yaml.write_text("campaign: {name: x, trials_per_cell: 3}\nfactors:\n  prop: [1, 2]\n"
                    "  roll0_rad: {uniform: [-1, 1]}\n  snr_db: inf\n")
    assert load_spec(toml).digest() == load_spec(yaml).digest()
    assert load_spec(toml).digest() != parse_spec({"campaign": {"trials_per_cell": 3}}).digest()


# --- determinism -------------------------------------------------------------------------------

def test_rows_do_not_depend_on_chunking(reference):
    """Noise, gusts and draws per trial: trials 10..14 in pieces of 2, 1, 2 equal the reference."""
    spec = parse_spec(small())
    pieces = [run_chunk(spec, t) for t in ([10, 11], [12], [13, 14])]
    assert_same_rows(pa.concat_tables(pieces), reference.slice(10, 5))
    ref = reference.to_pydict()
    assert len(set(ref["max_deviation_m"])) == 20  # the trials differ from each other
    assert all(0.0 < s <= 1.0 for s in ref["gust_std_m_s"])


def test_plan_chunks_cuts_at_cells_and_skips_done():
    spec = parse_spec(small(chunk_trials=3))
    assert plan_chunks(spec, []) == [(0, 3), (3, 5), (5, 8), (8, 10), (10, 13), (13, 15),
                                     (15, 18), (18, 20)]
    assert plan_chunks(spec, [(0, 5), (12, 20)]) == [(5, 8), (8, 10), (10, 12)]
    assert plan_chunks(spec, [(0, 20)]) == []


def test_interrupted_campaign_resumes_without_redoing_chunks(tmp_path, reference):
    spec = parse_spec(small())
    calls = []

    def stop_after_two(a, b):
        calls.append((a, b))
        if len(calls) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        Campaign(spec, tmp_path).run(in_process=True, progress=False, on_chunk=stop_after_two)
    assert ResultsDir(tmp_path).done() == [(0, 5), (5, 10)]
    (tmp_path / "chunks" / ".tmp-abandoned-trials.parquet").write_bytes(b"half a file")
    resumed = []
    # resume with another chunk size: only the missing trials run, the rows are the same
    summary = Campaign(parse_spec(small(chunk_trials=2)), tmp_path).run(
        in_process=True, progress=False, on_chunk=lambda a, b: resumed.append((a, b)))
    assert resumed == [(10, 12), (12, 14), (14, 15), (15, 17), (17, 19), (19, 20)]
    assert summary["resumed"] and summary["complete"] and summary["trials_this_run"] == 10
    assert_same_rows(ResultsDir(tmp_path).read(), reference)
    assert not list((tmp_path / "chunks").glob(".tmp-*"))
    # another campaign in the same folder is refused
    with pytest.raises(SpecError, match="holds another campaign"):
        Campaign(parse_spec(small(seed=8)), tmp_path).run(in_process=True, progress=False)


def test_local_dask_cluster_gives_identical_rows(tmp_path, reference):
    summary = Campaign(parse_spec(small(chunk_trials=3)), tmp_path).run(workers=2,
                                                                       progress=False)
    assert summary["executor"] == "local-cluster" and summary["workers"] == 2
    assert_same_rows(ResultsDir(tmp_path).read(), reference)


def test_tasks_the_cluster_drops_end_the_run_cleanly_and_resume(tmp_path, reference):
    """A scheduler that loses the client (starved of CPU past its timeouts) cancels its tasks:
    the run stops with ClusterLost (not a crash on the cancelled task's exception), the chunks
    already written stay, and the same campaign resumes to the same rows."""
    from distributed import Client, Future, LocalCluster

    from cvpp_sitl.apps.campaign.runner import ClusterLost

    spec = parse_spec(small())
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        def drop_the_rest(a, b):  # after the first chunk, the scheduler forgets everything
            client.cancel([Future(k, client) for k in list(client.futures)])

        with pytest.raises(ClusterLost, match="dropped the task of trials"):
            Campaign(spec, tmp_path).run(client=client, progress=False, on_chunk=drop_the_rest)
    assert 1 <= len(ResultsDir(tmp_path).done()) < 4
    summary = Campaign(spec, tmp_path).run(in_process=True, progress=False)
    assert summary["resumed"] and summary["complete"]
    assert_same_rows(ResultsDir(tmp_path).read(), reference)



def test_cli_says_how_to_resume_after_the_cluster_dropped_tasks(tmp_path, capsys, monkeypatch):
    from cvpp_sitl.apps.campaign import runner

    def lost(self, **kwargs):
        raise runner.ClusterLost("the Dask scheduler dropped the task of trials 5..9")

    monkeypatch.setattr(runner.Campaign, "run", lost)
    spec = tmp_path / "s.toml"
    spec.write_text("[campaign]\ntrials_per_cell = 2\n")
    assert main(["campaign", str(spec), "--out", str(tmp_path / "res")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "dropped the task of trials 5..9" in err
    assert "run the same command again to resume" in err


# --- the hover scenario against the theory -----------------------------------------------------

def test_hover_rows_agree_with_the_theory(reference):
    rows = reference.to_pydict()
    v = VehicleParams()
    for i in range(20):
        w = rows["omega0_rad_s"][i]
        assert w == 996.9 and rows["admissible"][i]
        r_star = analysis.equilibrium(v, rows["prop"][i], rows["c_rad"][i], w).r_star_rad_s
        assert rows["r_star_rad_s"][i] == pytest.approx(r_star, rel=1e-12)
    assert rows["final_omega0_rad_s"][0] == pytest.approx(996.9, abs=1e-6)


def test_inadmissible_cell_fails_and_spin_balance_matches_r_star():
    """c below c_min (eq. (17)) has no equilibrium: no trial survives; an admissible cell's
    measured yaw-moment balance is r* of eq. (14)."""
    v = VehicleParams()
    spec = parse_spec({"campaign": {"trials_per_cell": 2, "seed": 1},
                       "factors": {"c_rad": [-0.25, 0.2]}, "hover": {"duration_s": 3.0},
                       "criterion": {"settle_s": 3.0}})
    assert -0.25 < analysis.c_min_rad(v)
    rows = run_chunk(spec, [0, 1]).to_pydict()
    assert not any(rows["admissible"]) and not any(rows["survived"])
    assert all(math.isnan(r) for r in rows["r_star_rad_s"])
    rows = run_chunk(spec, [2, 3]).to_pydict()
    assert all(rows["survived"])
    r_star = analysis.equilibrium(v, 1, 0.2, 996.9).r_star_rad_s
    for rb in rows["spin_balance_r_rad_s"]:
        assert rb == pytest.approx(r_star, abs=0.02)


def test_square_flight_trials(tmp_path):
    spec = parse_spec({"campaign": {"scenario": "square", "trials_per_cell": 1, "seed": 2},
                       "factors": {"c_rad": [0.18], "omega0": 707.7,
                                   "wind_east_m_s": {"uniform": [0.0, 1.0]}},
                       "flight": {"hover_s": 0.0}})
    rows = run_chunk(spec, [0]).to_pydict()
    assert rows["survived"] == [True] and rows["crashed"] == [False]
    assert 0.0 < rows["tracking_rmse_m"][0] < 0.5
    assert rows["r_star_rad_s"][0] == pytest.approx(-0.239, abs=1e-3)


# --- the world of issue 10: turbulence, 1-cosine gusts, the sensor suite, mismatch -------------

def world(**campaign) -> dict:
    """Every issue-10 factor at once: Dryden turbulence (a grid: the batch shares W20), a
    1-cosine gust, a mean wind and mismatch drawn per trial, the paper's 20 dB noise."""
    return {
        "campaign": {"scenario": "hover", "trials_per_cell": 4, "seed": 11, **campaign},
        "factors": {"prop": 2, "c_rad": 0.1, "turbulence_w20_m_s": ["light", "severe"],
                    "roll0_rad": {"uniform": [-0.8, 0.8]}, "snr_db": 20,
                    "wind_east_m_s": {"uniform": [0.0, 5.0]},
                    "gust_peak_m_s": {"uniform": [0.0, 3.0]}, "gust_start_s": 0.2,
                    "gust_duration_s": 0.5,
                    "mismatch_mass_frac": {"uniform": [-0.1, 0.1]},
                    "mismatch_inertia_frac": {"choice": [-0.05, 0.05]},
                    "mismatch_k1_frac": {"uniform": [-0.1, 0.1]},
                    "mismatch_k4_frac": {"uniform": [-0.2, 0.2]}},
        "hover": {"duration_s": 1.0, "r_window_s": 0.5},
        "criterion": {"settle_s": 1.0},
    }


def run_cells(spec, pieces=None) -> pa.Table:
    """All trials, one chunk per cell (or the given pieces)."""
    per = spec.trials_per_cell
    pieces = pieces or [list(range(c * per, (c + 1) * per)) for c in range(spec.n_cells)]
    return pa.concat_tables([run_chunk(spec, p) for p in pieces])


def test_world_factors_are_per_trial_and_do_not_depend_on_chunking():
    spec = parse_spec(world())
    ref = run_cells(spec)
    assert_same_rows(run_cells(spec, [[0, 1], [2], [3], [4], [5, 6, 7]]), ref)
    assert_same_rows(run_cells(parse_spec(world())), ref)  # a seed gives the same rows
    rows = ref.to_pydict()
    assert rows["turbulence_w20_m_s"] == [7.717] * 4 + [23.15] * 4  # MIL-F-8785C W20 by name
    assert len(set(rows["mismatch_mass_frac"])) == 8 and len(set(rows["max_deviation_m"])) == 8
    assert set(rows["mismatch_inertia_frac"]) == {-0.05, 0.05}
    other = run_cells(parse_spec(world(seed=12))).to_pydict()
    assert other["max_deviation_m"] != rows["max_deviation_m"]
    # the theory columns are the simulated (mismatched) vehicle's, not the nominal one's
    for i in range(8):
        plant = ModelMismatch(mass=1 + rows["mismatch_mass_frac"][i],
                              k1=1 + rows["mismatch_k1_frac"][i],
                              k4=1 + rows["mismatch_k4_frac"][i],
                              **{f"inertia_{a}": 1 + rows["mismatch_inertia_frac"][i]
                                 for a in "xyz"}).apply(VehicleParams())
        r_star = analysis.equilibrium(plant, 2, 0.1, 996.9).r_star_rad_s
        assert rows["r_star_rad_s"][i] == pytest.approx(r_star, rel=1e-12)


def test_batch_dryden_and_cosine_gust_are_the_wind_fields():
    """BatchWindModel's turbulence and 1-cosine gust are issue 10's WindField, bit for bit, and
    one vehicle's wind does not depend on the others in the batch."""
    dt = 1e-3
    alone = WindModel(WindParams(mean_east_m_s=3.0, turbulence_w20_m_s=15.433,
                                 discrete_gust_m_s=4.0, discrete_gust_s=1.0,
                                 discrete_gust_start_s=0.5), dt)
    rng = np.random.default_rng(5)
    batch = BatchWindModel(np.array([[3.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), 0.0, 2.0, dt,
                           [None, None], turbulence_w20_m_s=15.433,
                           turbulence_rngs=[np.random.default_rng(5), np.random.default_rng(6)],
                           gust_peak_m_s=4.0, gust_start_s=0.5, gust_duration_s=1.0)
    pos = np.array([[0.0, 0.0, 20.0], [0.0, 0.0, 5.0]])
    vel = np.array([[0.3, 0.0, 0.0], [0.0, 0.0, 0.0]])
    for k in range(3000):
        a = alone.step(rng, pos[0], vel[0], k * 1000)
        np.testing.assert_array_equal(batch.step(pos, vel)[0], a)
    with pytest.raises(ValueError, match="positions and velocities"):
        batch.step()


def test_turbulence_widens_the_deviation_and_narrows_survival():
    """From the vehicle's trim at rest (no noise): calm air keeps it exactly at the target;
    light, moderate, severe Dryden turbulence push it away more and more."""
    spec = parse_spec({"campaign": {"trials_per_cell": 6, "seed": 1},
                       "factors": {"c_rad": 0.05, "turbulence_w20_m_s": [
                           "none", "light", "moderate", "severe"]},
                       "hover": {"duration_s": 5.0}})
    rows = run_cells(spec).to_pydict()
    dev = np.array(rows["max_deviation_m"]).reshape(4, 6)
    ok = np.array(rows["survived"]).reshape(4, 6)
    assert np.all(dev[0] == 0.0) and ok[0].all()
    med = np.median(dev, axis=1)
    assert med[0] < med[1] < med[2] < med[3]
    assert ok.sum(axis=1)[3] <= ok.sum(axis=1)[1]


def test_mismatch_moves_spin_and_boundary_where_the_theory_says():
    """The onboard side keeps the nominal vehicle; the simulated one is scaled. The measured
    spin balance follows r* of eq. (14) for the simulated vehicle; ω0 'auto' (the zero-spin ω0*
    of eq. (20), ω0*² = m g / (4 k1 c): mass and k1 only) spins when m/k1 is off and does not
    when both are off alike; a heavier plant moves the lower ω0 bound of eq. (16) past ω0."""
    v = VehicleParams()
    # k3, k4 at a fixed ω0: r* moves with the plant's torque coefficients
    spec = parse_spec({"campaign": {"trials_per_cell": 1, "seed": 1},
                       "factors": {"c_rad": 0.2, "mismatch_k3_frac": [0.0, 0.3],
                                   "mismatch_k4_frac": [0.0, 0.3]},
                       "hover": {"duration_s": 3.0}, "criterion": {"settle_s": 3.0}})
    rows = run_cells(spec).to_pydict()
    nominal = analysis.equilibrium(v, 1, 0.2, 996.9).r_star_rad_s
    for i in range(4):
        plant = ModelMismatch(k3=1 + rows["mismatch_k3_frac"][i],
                              k4=1 + rows["mismatch_k4_frac"][i]).apply(v)
        r_star = analysis.equilibrium(plant, 1, 0.2, 996.9).r_star_rad_s
        assert rows["survived"][i] and rows["r_star_rad_s"][i] == pytest.approx(r_star)
        assert rows["spin_balance_r_rad_s"][i] == pytest.approx(r_star, abs=2e-3)
        if i:
            assert abs(r_star - nominal) > 0.02
    # ω0 auto: residual spin of the sign of the m/k1 error, none when m and k1 move together
    spec = parse_spec({"campaign": {"trials_per_cell": 1, "seed": 1},
                       "factors": {"c_rad": 0.2, "omega0": "auto",
                                   "mismatch_mass_frac": [-0.1, 0.0, 0.1],
                                   "mismatch_k1_frac": [0.0, 0.1]},
                       "hover": {"duration_s": 3.0}, "criterion": {"settle_s": 3.0}})
    rows = run_cells(spec).to_pydict()
    w0 = analysis.omega0_zero_spin_rad_s(v, 0.2)
    spin = {}
    for i in range(6):
        m, k1 = rows["mismatch_mass_frac"][i], rows["mismatch_k1_frac"][i]
        plant = ModelMismatch(mass=1 + m, k1=1 + k1).apply(v)
        r_star = analysis.equilibrium(plant, 1, 0.2, w0).r_star_rad_s
        assert rows["omega0_rad_s"][i] == pytest.approx(w0) and rows["survived"][i]
        assert rows["spin_balance_r_rad_s"][i] == pytest.approx(r_star, abs=2e-3)
        spin[(m, k1)] = r_star
    assert spin[(0.0, 0.0)] == spin[(0.1, 0.1)] == pytest.approx(0.0, abs=1e-9)
    assert spin[(0.1, 0.0)] > 0.3 and spin[(-0.1, 0.0)] < -0.3 and spin[(0.0, 0.1)] < -0.3
    # the admissible interval: lower bound ∝ √m (eq. (16)); ω0 = 700 rad/s at c = 0.1
    spec = parse_spec({"campaign": {"trials_per_cell": 2, "seed": 1},
                       "factors": {"c_rad": 0.1, "omega0": 700.0, "snr_db": 20,
                                   "mismatch_mass_frac": [0.0, 0.1, 0.3]}})
    rows = run_cells(spec).to_pydict()
    for i, m in enumerate((0.0, 0.0, 0.1, 0.1, 0.3, 0.3)):
        lo, _ = analysis.omega0_interval_rad_s(ModelMismatch(mass=1 + m).apply(v), 0.1)
        assert rows["admissible"][i] == (lo < 700.0)
        assert rows["survived"][i] == (lo < 700.0), (m, lo)
    assert analysis.omega0_interval_rad_s(v, 0.1)[0] < 700.0  # nominally inside


def test_steady_wind_tilt_is_measured_from_the_trim():
    """In a steady wind the thrust leans into the drag (8 m/s: 0.064 rad, more than the 0.05
    rad bound): the trials hold the target and are counted as survivors."""
    spec = parse_spec({"campaign": {"trials_per_cell": 1, "seed": 1},
                       "factors": {"c_rad": 0.05, "wind_east_m_s": [8.0, 15.0]}})
    rows = run_cells(spec).to_pydict()
    assert rows["survived"] == [True, True]
    assert max(rows["final_tilt_rad"]) < 1e-3 and max(rows["final_distance_m"]) < 0.5


SHORT_HOP = """QGC WPL 110
0\t1\t0\t16\t0\t0\t0\t0\t47.397742\t8.545594\t488.0\t1
1\t0\t3\t22\t0\t0\t0\t0\t47.397742\t8.545594\t3.0\t1
2\t0\t3\t16\t0\t0\t0\t0\t47.397778\t8.545594\t3.0\t1
3\t0\t3\t21\t0\t0\t0\t0\t47.397778\t8.545594\t0.0\t1
"""


def test_a_mission_on_the_avionics_sensors_in_turbulence_with_mismatch(tmp_path):
    """The flight scenarios fly the flight controller's sensors and EKF ('fc' = 'avionics'),
    Dryden turbulence and a plant unlike the onboard model (a 4 m hop, to keep it short)."""
    (tmp_path / "hop.waypoints").write_text(SHORT_HOP)
    spec = load_spec_text(tmp_path, {
        "campaign": {"scenario": "mission", "trials_per_cell": 1, "seed": 2},
        "factors": {"c_rad": 0.18, "omega0": 707.7, "sensors": "fc",
                    "turbulence_w20_m_s": "light", "wind_east_m_s": 3.0,
                    "mismatch_mass_frac": 0.05},
        "flight": {"mission": "hop.waypoints", "hover_s": 0.0}})
    rows = run_chunk(spec, [0]).to_pydict()
    assert rows["sensors"] == ["avionics"] and rows["turbulence_w20_m_s"] == [7.717]
    assert rows["survived"] == [True] and rows["crashed"] == [False]
    assert 0.0 < rows["tracking_rmse_m"][0] < 3.0
    plant = ModelMismatch(mass=1.05).apply(VehicleParams())
    assert rows["r_star_rad_s"][0] == pytest.approx(
        analysis.equilibrium(plant, 1, 0.18, 707.7).r_star_rad_s, rel=1e-12)


def load_spec_text(folder: Path, data: dict):
    return parse_spec(data, source=str(folder / "spec.toml"), base_dir=folder)


# --- the faults of issue 9: kinds, onset, the onboard detector ---------------------------------

def test_fault_kinds_onsets_and_the_detector_in_the_hover_batch():
    """jam-at, jam and runaway from a random onset, the law told at once (oracle) or finding it
    itself (detect, control/fdi.py) with the paper's 20 dB noise: the detector's figures per row;
    a jam freezes where the servo was at the onset and the vehicle spins at r* of that angle."""
    spec = parse_spec({"campaign": {"trials_per_cell": 3, "seed": 5},
                       "factors": {"c_rad": 0.2, "snr_db": 20,
                                   "fault_knowledge": ["oracle", "detect"],
                                   "fault_kind": ["jam-at", "jam", "runaway"],
                                   "fault_onset_s": {"uniform": [0.2, 0.8]}},
                       "hover": {"duration_s": 3.0}, "criterion": {"settle_s": 3.0}})
    ref = run_cells(spec)
    rows = ref.to_pydict()
    v = VehicleParams()
    for i in range(18):
        detect = rows["fault_knowledge"][i] == "detect"
        assert rows["survived"][i] and rows["false_alarms"][i] == 0
        if detect:  # found within half a second, the right propeller, its angle to 0.01 rad
            assert 0.0 < rows["detection_delay_s"][i] <= rows["isolation_delay_s"][i] < 0.5
            assert rows["isolated_prop"][i] == 1 and abs(rows["angle_error_rad"][i]) < 0.01
        else:
            assert math.isnan(rows["detection_delay_s"][i]) and rows["isolated_prop"][i] == 0
        if rows["fault_kind"][i] == "jam":  # frozen near the healthy trim (0.088 rad), not at c
            r_star = rows["r_star_rad_s"][i]
            assert abs(r_star - analysis.equilibrium(v, 1, 0.2, 996.9).r_star_rad_s) > 0.05
        else:
            r_star = analysis.equilibrium(v, 1, 0.2, 996.9).r_star_rad_s
            assert rows["r_star_rad_s"][i] == pytest.approx(r_star, rel=1e-12)
        assert rows["spin_balance_r_rad_s"][i] == pytest.approx(r_star, abs=0.02)
    # the detector's rows do not depend on the chunking either
    assert_same_rows(run_cells(spec, [[9], [10, 11], [12, 13, 14]]), ref.slice(9, 6))


def test_a_mission_with_a_mid_flight_fault_the_detector_finds(tmp_path):
    """Flights take the fault kind, the onset and fault_knowledge = detect (the default
    avionics sensors here): the detector isolates the jammed propeller 4 s into the hop."""
    (tmp_path / "hop.waypoints").write_text(SHORT_HOP)
    spec = load_spec_text(tmp_path, {
        "campaign": {"scenario": "mission", "trials_per_cell": 1, "seed": 2},
        "factors": {"c_rad": 0.18, "omega0": 707.7, "sensors": "avionics",
                    "fault_knowledge": "detect", "fault_kind": "jam", "fault_onset_s": 4.0},
        "flight": {"mission": "hop.waypoints", "hover_s": 0.0}})
    rows = run_chunk(spec, [0]).to_pydict()
    assert rows["survived"] == [True] and rows["false_alarms"] == [0]
    assert 0.0 < rows["detection_delay_s"][0] < 0.5 and rows["isolated_prop"] == [1]
    assert abs(rows["angle_error_rad"][0]) < 0.01


def test_actuator_sensors_per_vehicle_streams_do_not_depend_on_the_batch():
    from cvpp_sitl.model.sensors import ActuatorSensors

    v = VehicleParams()
    truth = np.zeros((3, 20))
    truth[:, 6] = 1.0
    truth[:, 13:17] = 0.1
    truth[:, 17] = 900.0
    batch = ActuatorSensors(v, noise_on=True, n=3, rngs=[np.random.default_rng(i)
                                                         for i in range(3)])
    alone = [ActuatorSensors(v, noise_on=True, n=1, rngs=[np.random.default_rng(i)])
             for i in range(3)]
    for _ in range(300):
        m = batch.sample(truth).copy()
        for i in range(3):
            np.testing.assert_array_equal(m[i], alone[i].sample(truth[i:i + 1])[0])
    assert np.std(m[:, 0]) > 0.0
    # the single-stream path (rng=) draws as before: one block (256, N, 5) from it
    one = ActuatorSensors(v, noise_on=True, n=2, rng=np.random.default_rng(4))
    ref = np.random.default_rng(4).standard_normal((256, 2, 5))
    quiet = ActuatorSensors(v, noise_on=False, n=2).sample(truth[:2]).copy()
    load = one.sample(truth[:2])[:, 0] - quiet[:, 0]
    np.testing.assert_allclose(load, one.params.motor_load_std_n_m * ref[0, :, 0], rtol=1e-6)
    with pytest.raises(ValueError, match="one generator per vehicle"):
        ActuatorSensors(v, n=2, rngs=[np.random.default_rng(0)])


# --- the pieces it adds below apps/ ------------------------------------------------------------

def test_state_sensors_single_stream_unchanged():
    """Existing callers (one rng for all vehicles) draw exactly as before the rngs option."""
    noise = NoiseParams(snr_db=20.0)
    truth = np.zeros((3, 20))
    truth[:, 6] = 1.0
    s = StateSensors(noise, n=3, rng=np.random.default_rng(5), block=4)
    normals = np.random.default_rng(5).standard_normal((8, 3, 12))
    expected = np.zeros((3, 15))
    for k in range(8):
        measure_kernel(truth, normals[k], s._sigma, expected)
        np.testing.assert_array_equal(s.sample(truth), expected)


def test_state_sensors_per_vehicle_streams_do_not_depend_on_the_batch():
    noise = NoiseParams(snr_db=20.0)
    truth = np.zeros((3, 20))
    truth[:, 6] = 1.0
    batch = StateSensors(noise, n=3, rngs=[np.random.default_rng(i) for i in range(3)], block=4)
    alone = [StateSensors(noise, n=1, rngs=[np.random.default_rng(i)], block=4)
             for i in range(3)]
    for _ in range(9):
        m = batch.sample(truth)
        for i in range(3):
            np.testing.assert_array_equal(m[i], alone[i].sample(truth[i:i + 1])[0])
    with pytest.raises(ValueError, match="one per vehicle"):
        StateSensors(noise, n=2, rngs=[np.random.default_rng(0)])


def test_batch_wind_is_stationary_and_per_vehicle():
    dt = 1e-3
    w = BatchWindModel(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]), np.array([0.0, 0.8]),
                       np.array([2.0, 0.05]), dt, [np.random.default_rng(i) for i in range(2)])
    alone = BatchWindModel(np.zeros((1, 3)), np.array([0.8]), np.array([0.05]), dt,
                           [np.random.default_rng(1)])
    samples = np.empty((40_000, 3))
    for k in range(40_000):
        out = w.step()
        a = alone.step()[0]
        assert out[1, 0] == a[0] and out[1, 2] == a[2]
        samples[k] = out[1]
    np.testing.assert_array_equal(out[0], [1.0, 0.0, 0.0])  # no gusts: the mean wind
    # 40 s over a 0.05 s correlation time: the sample std is within a few % of σ
    assert np.std(samples[1000:]) == pytest.approx(0.8, rel=0.1)


# --- the report ---------------------------------------------------------------------------------

def test_report_theory_curves_are_the_analysis():
    v = VehicleParams()
    th = {"weight_n": v.weight_n, "k1_force": v.k1_force, "alpha_sat_rad": v.pitch_limit_rad}
    for c in (-0.1, 0.05, 0.2):
        lo, _ = analysis.omega0_interval_rad_s(v, c)
        assert rp.omega0_lower_rad_s(th, np.array([c]))[0] == pytest.approx(lo, rel=1e-12)
        if c > 0:
            assert rp.omega0_zero_spin_rad_s(th, np.array([c]))[0] == pytest.approx(
                analysis.omega0_zero_spin_rad_s(v, c), rel=1e-12)


def test_report_writes_a_self_contained_page(tmp_path, reference, capsys):
    out = tmp_path / "res"
    spec = parse_spec({"campaign": {"trials_per_cell": 2, "seed": 3, "chunk_trials": 10},
                       "factors": {"c_rad": [-0.25, 0.05, 0.3], "omega0": [700, 996.9],
                                   "roll0_rad": {"uniform": [-1, 1]},
                                   "pitch0_rad": {"uniform": [-1, 1]}},
                       "hover": {"duration_s": 1.0}, "criterion": {"settle_s": 1.0}})
    Campaign(spec, out).run(in_process=True, progress=False)
    assert main(["campaign", "report", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert {Path(p).name for p in info["png"]} >= {"envelope.png", "r_vs_rstar.png"}
    page = Path(info["html"]).read_text()
    assert page.count("data:image/png;base64,") == len(info["png"])
    assert "src='{" not in page and "http" not in page.replace("http-equiv", "")
    assert any("outside it" in line for line in info["findings"])


# --- the command line ----------------------------------------------------------------------------

def test_cli_errors_are_one_line(tmp_path, capsys):
    spec = tmp_path / "bad.toml"
    spec.write_text('[campaign]\ntrials_per_cell = 2\n[factors]\nturbulence = "light"\n')
    assert main(["campaign", str(spec), "--in-process"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "factors.turbulence: unknown factor" in err
    assert main(["campaign", "report"]) == 2
    assert "needs the results folder" in capsys.readouterr().err
    assert main(["campaign", str(spec), "--scheduler", "localhost:1"]) == 2
    assert "tcp://HOST:PORT" in capsys.readouterr().err


SPEC_TEXT = """\
[campaign]
name = "loopback"
trials_per_cell = 4
seed = 11
chunk_trials = 2

[factors]
prop = [1, 3]
c_rad = [0.1]
omega0 = [850.0, "auto"]
roll0_rad = { uniform = [-1.0, 1.0] }
pitch0_rad = { uniform = [-1.0, 1.0] }
snr_db = 20

[hover]
duration_s = 1.0
r_window_s = 0.5

[criterion]
settle_s = 1.0
"""


def _dask(*args: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "dask", *args], stdout=log.open("wb"),
                            stderr=subprocess.STDOUT, start_new_session=True)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.mark.e2e
def test_dask_scheduler_and_two_workers_on_loopback(tmp_path):
    """`dask scheduler` and two `dask worker` processes on 127.0.0.1 (free ports, via a
    scheduler file): the campaign through --scheduler gives the rows of an in-process run."""
    spec = tmp_path / "loopback.toml"
    spec.write_text(SPEC_TEXT)
    sched_file = tmp_path / "scheduler.json"
    procs = [_dask("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                   "--scheduler-file", str(sched_file), log=tmp_path / "scheduler.log")]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert sched_file.exists(), (tmp_path / "scheduler.log").read_text()
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for i in range(2):
            procs.append(_dask("worker", "--scheduler-file", str(sched_file), "--host",
                               "127.0.0.1", "--nworkers", "1", "--nthreads", "1",
                               "--no-dashboard", "--name", f"w{i}",
                               log=tmp_path / f"worker{i}.log"))
        from distributed import Client

        # both workers registered before the campaign counts them (it waits for one: a
        # campaign that starts quickly, without python-control's import, met only one)
        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=120)
        out = subprocess.run(
            [sys.executable, "-m", "cvpp_sitl", "campaign", str(spec), "--scheduler", address,
             "--out", str(tmp_path / "cluster"), "--json", "--no-progress"],
            capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        summary = json.loads(out.stdout)
        assert summary["executor"] == address and summary["workers"] == 2
        assert summary["complete"] and summary["trials"] == 16
    finally:
        for p in reversed(procs):
            _stop(p)
    Campaign(load_spec(spec), tmp_path / "here").run(in_process=True, progress=False)
    cluster = ResultsDir(tmp_path / "cluster")
    assert cluster.done() == [(a, a + 2) for a in range(0, 16, 2)]
    assert_same_rows(cluster.read(), ResultsDir(tmp_path / "here").read())
    assert cluster.differing_columns(ResultsDir(tmp_path / "here")) == []


def _sigint_default() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


# no slow marker: a plain pytest leaves slow tests out, and this is the only Ctrl-C test
def test_sigint_interrupts_the_cli_and_the_same_command_resumes(tmp_path):
    """Ctrl-C (SIGINT) on `cvpp-sitl campaign` on a local cluster: exit 130 with the finished
    chunks kept; the same command finishes the rest; rows equal an uninterrupted run."""
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC_TEXT.replace("trials_per_cell = 4", "trials_per_cell = 12")
                    .replace('name = "loopback"', 'name = "sigint"'))
    out = tmp_path / "res"
    cmd = [sys.executable, "-m", "cvpp_sitl", "campaign", str(spec), "--out", str(out),
           "--workers", "2", "--no-progress", "--json"]
    # A shell starts background jobs with SIGINT ignored, and children inherit that (pytest run
    # as `pytest &` would send its Ctrl-C to a CLI that cannot hear it): the CLI gets the
    # default disposition, as in a terminal.
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_sigint_default)
    chunks = out / "chunks"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if chunks.exists() and len(list(chunks.glob("trials-*"))) >= 3:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "run the same command again to resume" in err
    done = ResultsDir(out).done()
    assert 3 <= len(done) < 24
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["resumed"] and summary["complete"]
    assert summary["trials_this_run"] == 48 - sum(b - a for a, b in done)
    assert chunk_name(0, 2) in {p.name for p in chunks.iterdir()}
    Campaign(load_spec(spec), tmp_path / "ref").run(in_process=True, progress=False)
    assert_same_rows(ResultsDir(out).read(), ResultsDir(tmp_path / "ref").read())


def test_bench_reports_campaign_throughput_under_its_keys():
    from cvpp_sitl.apps import bench

    fake = {"trials_per_s": {"1": 100.0, "2": 180.0}, "scaling_efficiency": 0.9}
    report = bench.run_all([("campaign_throughput", lambda: fake)])
    assert report["campaign_trials_per_s"] == {"1": 100.0, "2": 180.0}
    assert report["campaign_scaling_efficiency"] == 0.9
    assert "campaign_throughput" not in report
    assert "campaign_throughput" in dict(bench.default_sections())
