"""Issue 14's invariant: speeding up the loop must not change what the vehicle computes.

A short seeded `cvpp-sitl run` (a preloaded mission started at 1 s; the default avionics
sensors and EKF in calm air and in wind with gusts and turbulence, and the paper's noisy
full-state sensors) is recorded, and the SHA-256
of each state topic (every message's log time and bytes, in order) is compared with the digest
the code before issue 14's changes produced (main at 413d435, on the machine named below;
/controller/output and /setpoint re-pinned from main at f5e6eed, where issue 12 added fields to
them: the other digests are 413d435's, unchanged by that merge).

Floating point may differ on another CPU, NumPy or numba build (tests/test_determinism.py says
so too), so the pinned digests apply where they were recorded: on another platform the test
checks only that two runs agree. ``/gps`` (the 5 Hz geodetic position for Foxglove's map) is
pinned from main at 7abeb30, where issue 11 replaced the geodesy with ArduPilot's local frame.
"""

import hashlib
import platform

import numba
import numpy as np
import pytest
from mcap.reader import make_reader
from test_determinism import write_mission

from cvpp_sitl.cli import build_parser
from cvpp_sitl.cli.run import build_runtime
from cvpp_sitl.logs import replay as rp

SIM_S = 3.0

#: digests recorded with main at 413d435 / f5e6eed (before issue 14), on the platform below
PINNED_PLATFORM = {"machine": "x86_64", "numpy": "2.4.6", "numba": "0.68.1",
                   "python": "3.11.7", "avx512f": True}
PINNED = {
    "wind": {
        "/analysis/r_star": "30:5498ec42d9cd43e3e68a55c32ea4c10d",
        "/controller/output": "750:bbecc67ecf94c85bc8b2445db0999db2",
        "/estimator/state": "750:91d41ea01f661860a04e2195fba0cc4e",
        "/gps": "15:a6ec446fe0f26132ea7321177db89a5a",  # main at 7abeb30
        "/plant/state": "3000:5a3f1be345155101f06ba7b560b47d03",
        "/pose": "150:4846a06b46e9f3d9290865225a016194",
        "/setpoint": "750:a2ac5891e1a3e6303dc20f66d8b7a832",
        "/tf": "150:3841bdc67126e16a22485d37d4feaefd",
    },
    "calm": {
        "/analysis/r_star": "30:ce27f61e849155bf4baa69adcd8ca687",
        "/controller/output": "750:ac735507fa7bb12eb14daacaa724bc67",
        "/estimator/state": "750:4fe2850b01d0d97142da4afe9561062e",
        "/gps": "15:960db4c02459fe223039428b857849a3",  # main at 7abeb30
        "/plant/state": "3000:880215278a97abd3b9c5d075288baa80",
        "/pose": "150:434b0640eac9db4c3b3f7928c80d6762",
        "/setpoint": "750:c778011fecbf4d42afc8a2e0be6ad1df",
        "/tf": "150:ab19e78f95b524c86fee90f157217481",
    },
    "paper": {  # from main at f5e6eed
        "/analysis/r_star": "30:ba1cbacbb43718986e9b0ee84a31d5b4",
        "/controller/output": "750:2313c1d1a20ecb9cd1a1151135765ff0",
        "/estimator/state": "750:201c5675753f382f1772121bb9fa1538",
        "/gps": "15:776d831278c126f6c392720be7548828",  # main at 7abeb30
        "/plant/state": "3000:30e9c30cadeed9cc1f8a8352f5f6f151",
        "/pose": "150:458d51ed6b6969ea6ccd7e5e5082eabd",
        "/setpoint": "750:0017c9a21b63881a3de369d52a128daf",
        "/tf": "150:af18a219be83f30955f9c9650c6c67ae",
    },
}


def _platform() -> dict:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            avx512 = " avx512f" in f.read()
    except OSError:
        avx512 = None
    return {"machine": platform.machine(), "numpy": np.__version__, "numba": numba.__version__,
            "python": platform.python_version(), "avx512f": avx512}


def state_digests(path) -> dict[str, str]:
    """SHA-256 of each state topic's (log_time, bytes) sequence, and its message count."""
    hashes, counts = {}, {}
    with open(path, "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic in rp.STATE_TOPICS:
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
        "--duration-s", repr(SIM_S), "--param", "FS_GCS_ENABLE=0", *WORLDS[world],
        "--speedup", "0", "--link", "udpin:127.0.0.1:0", "--log", str(log), "--quiet",
    ])  # fmt: skip
    build_runtime(args).run(install_signals=False)
    return state_digests(log)


@pytest.mark.parametrize("world", sorted(WORLDS))
def test_state_topics_match_the_code_before_the_speed_work(tmp_path, world):
    digests = seeded_run(tmp_path, "a", world)
    assert digests["/plant/state"].startswith(f"{round(SIM_S * 1000)}:")
    assert seeded_run(tmp_path, "b", world) == digests  # two runs agree, anywhere
    if _platform() != PINNED_PLATFORM:
        pytest.skip(f"digests pinned on {PINNED_PLATFORM}, this is {_platform()}")
    assert digests == PINNED[world]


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
