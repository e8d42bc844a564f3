"""Issue 14's invariant: speeding up the loop must not change what the vehicle computes.

A short seeded `cvpp-sitl run` (a preloaded mission started at 1 s; the default avionics
sensors and EKF in calm air and in wind with gusts and turbulence, and the paper's noisy
full-state sensors) is recorded, and the SHA-256
of each state topic (every message's log time and bytes, in order) is compared with the digest
the code without issue 14's changes produced: main at f54a43d, the last main this branch
merged (at each earlier merge, 413d435, f5e6eed and 7abeb30, the merged branch matched that
main likewise), on the machine named below. The fault detector's /fdi/residual and /fdi/event
(issue 9) are digested too.

Floating point may differ on another CPU, NumPy or numba build (tests/test_determinism.py says
so too), so the pinned digests apply where they were recorded: on another platform the test
checks only that two runs agree.
"""

import hashlib
import json
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from test_determinism import write_mission

from cvpp_sitl.cli import build_parser
from cvpp_sitl.cli.run import build_runtime
from cvpp_sitl.logs import replay as rp

SIM_S = 3.0
#: the "jam" flight of the tests below: prop 3's servo jammed at 4 s of 7
JAM_S, JAM_AT_US = 7.0, 4_000_000

#: digests recorded with main at f54a43d (without issue 14's changes), on the platform below
PINNED_PLATFORM = {"machine": "x86_64", "numpy": "2.4.6", "numba": "0.68.1",
                   "python": "3.11.7", "avx512f": True}
PINNED = {
    # /fdi/residual re-pinned by issue 9's fix of the detector's gyro timing (its σ per axis
    # joined the topic, its residuals in the avionics worlds changed) and its 0.007 rad/s
    # floor; nothing else moved
    "wind": {
        "/analysis/r_star": "30:1db7c6103692656295fca8db17bc251d",
        "/controller/output": "750:acd7464f29ac7679626b81b136eb638a",
        "/estimator/state": "750:4e39ab5be35aa9fbee6f275fb05dc10f",
        "/fdi/event": "1:b1492ce21a1ce7885c1a661e34f1449f",
        "/fdi/residual": "750:5462159478096eb134e7786fff3cc34a",
        "/gps": "15:1fe1402f456503d5d1f2419015aa3172",
        "/plant/state": "3000:0d71f573ea0536da91173802595f10da",
        "/pose": "150:1ee4a8e11d7890be8f472c04c3bedb7d",
        "/setpoint": "750:a2ac5891e1a3e6303dc20f66d8b7a832",
        "/tf": "150:a7ecef937356460bbc09c765a8abec2b",
    },
    "calm": {
        "/analysis/r_star": "30:1db7c6103692656295fca8db17bc251d",
        "/controller/output": "750:beddbdda59acad70f342d4970b6cf6b9",
        "/estimator/state": "750:c2663d4fd95ae05a62b6872fe4100d65",
        "/fdi/event": "1:b1492ce21a1ce7885c1a661e34f1449f",
        "/fdi/residual": "750:5462159478096eb134e7786fff3cc34a",
        "/gps": "15:4ac4352dabffb1fc63d801a6b244d96c",
        "/plant/state": "3000:d527b8e6096b2c9b29eecbd0684a5d24",
        "/pose": "150:853bfe0110b3def6ff7ba991e3abc686",
        "/setpoint": "750:c778011fecbf4d42afc8a2e0be6ad1df",
        "/tf": "150:d22f93c2eadf5564ffbfcaae40c596b8",
    },
    "paper": {
        "/analysis/r_star": "30:65d95eeeba6b0d4d1b9489388f670e1a",
        "/controller/output": "750:e7f8b6a4e32c3cbce8309aaf88635469",
        "/estimator/state": "750:6e36c3fffea34ae47bb60bfbee62cc49",
        "/fdi/event": "1:06356f2d90fe10fe42e24384ae854a3c",
        "/fdi/residual": "750:d4abc2a2eacfa145298bc87a516b7114",
        "/gps": "15:469e460152abae0598d181195b1beb28",
        "/plant/state": "3000:eb17f6a36610bc690a3cf9b22b2c5fa7",
        "/pose": "150:5907fa29868159d4f027fa9f943abcab",
        "/setpoint": "750:0017c9a21b63881a3de369d52a128daf",
        "/tf": "150:94d30dc0e5ce46b0da324a66d31beffe",
    },
}


def _platform() -> dict:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            avx512 = " avx512f" in f.read()
    except OSError:
        avx512 = None
    return {"machine": platform.machine(), "numpy": np.__version__,
            "numba": metadata.version("numba"),
            "python": platform.python_version(), "avx512f": avx512}


#: the state topics, and the fault detector's (issue 9)
DIGESTED = frozenset({*rp.STATE_TOPICS, "/fdi/residual", "/fdi/event"})


def state_digests(path) -> dict[str, str]:
    """SHA-256 of each state topic's (log_time, bytes) sequence, and its message count."""
    hashes, counts = {}, {}
    with open(path, "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic in DIGESTED:
                h = hashes.setdefault(channel.topic, hashlib.sha256())
                h.update(msg.log_time.to_bytes(8, "little"))
                h.update(len(msg.data).to_bytes(4, "little"))
                h.update(msg.data)
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return {t: f"{counts[t]}:{h.hexdigest()[:32]}" for t, h in sorted(hashes.items())}


#: the two worlds: wind with gusts and turbulence (the physics steps one by one, the wind model
#: between them), and calm air (one compiled call per control period)
WORLDS = {
    "wind": ["--param", "SIM_WIND_SPD=2", "--param", "SIM_GUST_STD=0.5", "--turbulence", "light"],
    "calm": [],
    # the paper's full-state sensors with 20 dB noise (no IMU in the compiled period)
    "paper": ["--sensors", "state", "--noise"],
}


def seeded_run(tmp_path, name: str, world: str = "wind") -> dict[str, str]:
    mission = tmp_path / "hop.plan"
    write_mission(mission)
    log = tmp_path / f"{name}.mcap"
    args = build_parser().parse_args([
        "run", "--seed", "7", "--mission", str(mission), "--auto-start-s", "1.0",
        "--duration-s", repr(JAM_S if world == "jam" else SIM_S), "--param", "FS_GCS_ENABLE=0",
        *WORLDS.get(world, []),
        "--speedup", "0", "--link", "udpin:127.0.0.1:0", "--log", str(log), "--quiet",
    ])  # fmt: skip
    rt = build_runtime(args)
    if world == "jam":
        from cvpp_sitl.model.params import FaultSpec

        done: list = []

        def jam(rt):  # prop 3 jammed at JAM_AT_US, once
            if not done and rt.vehicle.now_us >= JAM_AT_US:
                done.append(rt.vehicle.set_fault(FaultSpec(2, 0.08), "test"))

        rt.step_hooks.append(jam)
    rt.run(install_signals=False)
    return state_digests(log)


@pytest.mark.parametrize("world", sorted(WORLDS))
def test_state_topics_match_the_code_before_the_speed_work(tmp_path, world):
    digests = seeded_run(tmp_path, "a", world)
    assert digests["/plant/state"].startswith(f"{round(SIM_S * 1000)}:")
    assert seeded_run(tmp_path, "b", world) == digests  # two runs agree, anywhere
    if _platform() != PINNED_PLATFORM:
        pytest.skip(f"digests pinned on {PINNED_PLATFORM}, this is {_platform()}")
    assert digests == PINNED[world]


#: a child process flying :func:`seeded_run` in the given worlds (argv[2:]; "jam": calm air
#: with prop 3 jammed, see JAM_S), printing the digests, how the kernels served and whether
#: numba or SciPy was imported
CHILD = """
import json, sys
from pathlib import Path
sys.path.insert(0, {tests!r})
import test_speed_invariants as t
from cvpp_sitl import _kernels
out = {{w: t.seeded_run(Path(sys.argv[1]), w, w) for w in sys.argv[2:]}}
print(json.dumps({{"digests": out, "kernels": _kernels.status(),
                  "imported": sorted(m for m in ("numba", "scipy") if m in sys.modules)}}))
"""


def _child_run(tmp_path, worlds, aot: bool) -> dict:
    env = {**os.environ, "CVPP_SITL_AOT": "1" if aot else "0"}
    tmp_path.mkdir(parents=True, exist_ok=True)
    out = subprocess.run([sys.executable, "-c", CHILD.format(tests=str(Path(__file__).parent)),
                          str(tmp_path), *worlds], capture_output=True, text=True, env=env,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_state_topics_with_the_kernels_built_ahead_of_time(tmp_path, kernels_built):
    """The same digests from the kernels built ahead of time (numba.pycc, behind the type
    guard), in a process that never imports numba, in every world."""
    built = _child_run(tmp_path, sorted(WORLDS), aot=True)
    assert built["kernels"].startswith("built ahead of time"), built["kernels"]
    assert built["imported"] == []
    if _platform() == PINNED_PLATFORM:
        assert built["digests"] == PINNED
    else:
        assert built["digests"] == {w: seeded_run(tmp_path, w, w) for w in sorted(WORLDS)}


def test_the_built_kernels_and_numbas_jit_give_the_same_bytes(tmp_path, kernels_built):
    """A jammed servo (the detector's suspicion, isolation and the fault law: kernels the
    healthy flights do not reach) flown on the build and on numba's JIT: every state topic and
    /fdi/* byte for byte the same."""
    built = _child_run(tmp_path / "aot", ["jam"], aot=True)
    jit = _child_run(tmp_path / "jit", ["jam"], aot=False)
    assert built["kernels"].startswith("built ahead of time") and jit["kernels"].startswith("JIT")
    assert "numba" in jit["imported"]
    assert built["digests"] == jit["digests"]
    assert int(built["digests"]["jam"]["/fdi/event"].split(":")[0]) >= 3  # suspected, isolated


def test_decimated_log_holds_the_full_rate_rows_and_resimulates(tmp_path):
    """LOG_FILE_RATEMAX=10 (the decimated profile of long runs): /plant/state and the control
    topics at 10 Hz, each message byte for byte the full-rate log's at that time (decimating
    the log does not change the flight), and `replay --resimulate` of it confirms."""
    from cvpp_sitl.logs import logtools as lt

    mission = tmp_path / "hop.plan"
    write_mission(mission)

    def run(name, *extra):
        log = tmp_path / f"{name}.mcap"
        args = build_parser().parse_args([
            "run", "--seed", "7", "--mission", str(mission), "--auto-start-s", "1.0",
            "--duration-s", repr(SIM_S), "--param", "FS_GCS_ENABLE=0", *extra,
            "--speedup", "0", "--link", "udpin:127.0.0.1:0", "--log", str(log), "--quiet",
        ])  # fmt: skip
        build_runtime(args).run(install_signals=False)
        return log

    full = run("full")
    deci = run("deci", "--param", "LOG_FILE_RATEMAX=10")
    decimated = ["/plant/state", "/controller/output", "/estimator/state", "/setpoint", "/pose",
                 "/fdi/residual"]  # (the detector's residuals: issue 9)
    a = lt.open_log(full, decimated)
    b = lt.open_log(deci, decimated)
    for topic in decimated:
        if topic not in a.scan.topic_channels():
            continue
        rows_a = dict(a.rows(a.scan.topic_channels()[topic]))
        rows_b = b.rows(b.scan.topic_channels()[topic])
        assert len(rows_b) == round(SIM_S * 10), topic
        assert all(rows_a[t] == d for t, d in rows_b), topic
    assert deci.stat().st_size < full.stat().st_size / 4  # 3 s: schemas, parameters, mission
    result = rp.resimulate(deci, topics=rp.STATE_TOPICS)
    assert result.identical, result.describe()


def test_the_mean_gyro_and_the_detector_row_are_numpys_to_the_bit():
    """Issue 14's plain-float shortcuts in the vehicle's period: the mean of the period's gyro
    samples equals numpy's ``mean(axis=0)`` bit for bit (signed zeros, tiny and huge values
    included), and the /fdi/residual row read through a float64 view is the row read field by
    field."""
    from cvpp_sitl.autopilot.vehicle import fdi_offsets, mean_gyro
    from cvpp_sitl.control.fdi import OUT_DTYPE

    rng = np.random.default_rng(3)
    for k in range(1, 9):
        for scale in (1e-300, 1e-3, 1.0, 1e300):
            imu = rng.standard_normal((k, 2, 6)) * scale
            imu[0, 0, 1] = -0.0
            if k > 1:
                imu[1, 0, 1] = -0.0
            want = imu[:, 0, 0:3].mean(axis=0).tolist()
            got = mean_gyro(imu)
            assert [v.hex() for v in got] == [v.hex() for v in want], (k, scale)
    out = np.zeros(1, dtype=OUT_DTYPE)
    for name in OUT_DTYPE.names:
        if out[name].dtype.kind == "f":
            out[name] = rng.standard_normal(out[name].shape)
    out["c_hat_rad"] = np.nan
    o = out[0]
    by_field = [float(o["c_hat_rad"]), *o["residual_rad_s2"].tolist(),
                *o["residual_sigma_rad_s2"].tolist(), *o["llr"].tolist(),
                *o["onset_llr"].tolist(), *o["onset_llr_torque"].tolist(),
                float(o["load_residual_n_m"]), *o["c_est_rad"].tolist(),
                *o["servo_residual"].tolist(), float(o["probe_rad"])]
    out["status"], out["prop"], out["t_detect_us"] = 2, 3, 123_456_789
    f, i, at = out.view(np.float64).tolist(), out.view(np.int64).tolist(), fdi_offsets(OUT_DTYPE)
    by_view = [f[at.c_hat], *f[at.residual:at.residual + 3], *f[at.sigma:at.sigma + 2],
               *f[at.llr:at.llr + 10], f[at.load],
               *f[at.c_est:at.c_est + 4], *f[at.servo:at.servo + 4], f[at.probe]]
    assert [v.hex() for v in by_view] == [v.hex() for v in by_field]
    assert (i[at.status], i[at.prop], i[at.t_detect]) == (2, 3, 123_456_789)
