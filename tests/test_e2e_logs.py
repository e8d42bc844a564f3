"""The flight log of a real `run` flight: mcap's own reader reads it, every message validates.

A pymavlink client flies GUIDED (arm, takeoff, setpoint, fault, land) over UDP; the log must be
complete and indexed, the `mcap` package's reader must iterate it through its summary with CRC
checks, every JSON message must match its topic's JSON Schema and every CDR message must decode
to its schema's fields. The `mcap` command-line tool checks the file too when it is installed.
"""

import shutil
import subprocess
import time

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from test_e2e_pymavlink import arm, command, connect

from cvpp_sitl.logs import logtools
from cvpp_sitl.logs import recorder as recmod
from cvpp_sitl.testing import sitl, wait_until

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def flight_log(tmp_path_factory):
    log = tmp_path_factory.mktemp("logs") / "flight.mcap"
    with sitl(speedup=20, log_path=log, args=["--param", "SYS_FAILURE_EN=1"]) as vehicle:
        gcs = connect(vehicle)
        rt = vehicle.runtime
        assert command(gcs, 176, 1, 4) == 0
        assert arm(gcs) == 0
        assert command(gcs, 22, 0, 0, 0, 0, 0, 0, 4.0) == 0
        assert wait_until(lambda: rt.vehicle.plant.state[2] > 3.8, 30)
        assert command(gcs, 420, 102, 2, 2, 0.12) == 0  # propeller 2 stuck at 0.12 rad
        for _ in range(10):
            gcs.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0x0FF8, 2.0, 0.0, -4.0,
                                                       0, 0, 0, 0, 0, 0, 0, 0)
            time.sleep(0.05)
        assert command(gcs, 21) == 0
        assert wait_until(lambda: not rt.vehicle.commander.armed, 60)
    return log


def test_mcap_reader_reads_the_whole_log_through_its_summary(flight_log):
    with open(flight_log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 10_000
        counted = sum(1 for _ in reader.iter_messages())
    assert counted == summary.statistics.message_count
    with open(flight_log, "rb") as f:  # every record, CRCs validated
        records = sum(1 for _ in StreamReader(f, validate_crcs=True).records)
    assert records > counted
    info = logtools.summarize(flight_log)
    assert info["complete"] and not info["needs_recovery"]


def test_every_message_matches_its_schema(flight_log):
    seen = {}
    for msg in logtools.read_log(flight_log):
        spec = recmod.CATALOGUE[msg.topic]
        if spec.encoding == "json":
            problems = recmod.check_message(spec, msg.data)
        else:
            values = msg.data
            problems = [] if set(values) == {f.name for f in spec.fields} else ["fields"]
        assert problems == [], (msg.topic, problems, msg.data)
        seen[msg.topic] = seen.get(msg.topic, 0) + 1
    for topic in ("/plant/state", "/controller/output", "/estimator/state", "/setpoint",
                  "/mavlink/in", "/mavlink/out", "/fault", "/params", "/loop/timing", "/tf",
                  "/pose", "/gps", "/analysis/r_star"):
        assert seen.get(topic), topic
    faults = [m.data for m in logtools.read_log(flight_log, topics=["/fault"])]
    assert any(f["event"] == "inject" and f["prop"] == 2 for f in faults)


def test_mcap_cli_doctor_when_available(flight_log):
    tool = shutil.which("mcap")
    if tool is None:
        pytest.skip("the mcap command-line tool is not installed (optional check)")
    out = subprocess.run([tool, "doctor", str(flight_log)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
