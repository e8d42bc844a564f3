"""Logs the standard tools open: the .tlog beside the MCAP, and the /log topic for Foxglove.

The .tlog is read back by pymavlink's ``mavutil`` and by the ``mavlogdump.py`` command-line tool
(what MAVExplorer and MAVProxy users run); /log holds every STATUSTEXT the vehicle sent and
received (the Foxglove layout's Log panel shows it).
"""

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from cvpp_sitl.link.dialect import Packer
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.logs.logtools import read_log
from cvpp_sitl.logs.tlog import TlogWriter, tlog_path_for
from cvpp_sitl.testing import sitl, wait_until

LAYOUT = Path(__file__).resolve().parents[1] / "foxglove" / "cvpp-sitl.layout.json"


def test_tlog_records_are_big_endian_microseconds_and_raw_frames(tmp_path):
    path = tmp_path / "a.tlog"
    start = 1_700_000_000_000_000
    w = TlogWriter(path, start)
    packer = Packer(1, 1)
    frames = [packer.pack(mav.MAVLink_heartbeat_message(2, 3, 81, 0, 3, 3)),
              packer.pack(mav.MAVLink_statustext_message(6, b"hello"))]
    w.write(0, frames[0])
    w.write(250_000, frames[1])
    w.close()
    data = path.read_bytes()
    assert data[:8] == start.to_bytes(8, "big") and data[8:8 + len(frames[0])] == frames[0]
    log = mavutil.mavlink_connection(str(path))
    hb = log.recv_match(type="HEARTBEAT")
    text = log.recv_match(type="STATUSTEXT")
    assert hb.autopilot == 3 and text.text == "hello"
    assert text._timestamp - hb._timestamp == pytest.approx(0.25)
    assert hb._timestamp == pytest.approx(start / 1e6)
    assert tlog_path_for("logs/run.mcap") == Path("logs/run.tlog")


@pytest.mark.e2e
def test_a_run_leaves_a_tlog_that_mavlogdump_reads_and_a_log_topic(tmp_path):
    log = tmp_path / "run.mcap"
    with sitl(speedup=20, log_path=log) as vehicle:
        gcs = mavutil.mavlink_connection(vehicle.connection, source_system=255,
                                         source_component=190)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
            if gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5) is not None:
                break
        gcs.mav.statustext_send(mav.MAV_SEVERITY_NOTICE, b"hello from the ground")
        gcs.mav.command_long_send(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0)  # GUIDED
        rt = vehicle.runtime
        # arm once the pre-arm checks pass (the navigation filter aligns in 1.3 s)
        assert wait_until(lambda: rt.vehicle.prearm_failure() is None, 10)
        gcs.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)  # arm
        assert wait_until(lambda: rt.vehicle.commander.armed, 10)
        time.sleep(0.3)
    tlog = tlog_path_for(log)
    assert tlog.exists()
    reader = mavutil.mavlink_connection(str(tlog))
    types, stamps = set(), []
    while (msg := reader.recv_match()) is not None:
        types.add(msg.get_type())
        stamps.append(msg._timestamp)
    assert {"HEARTBEAT", "ATTITUDE", "GLOBAL_POSITION_INT", "COMMAND_LONG", "COMMAND_ACK",
            "STATUSTEXT", "BATTERY_STATUS"} <= types
    assert stamps == sorted(stamps) and stamps[-1] - stamps[0] > 1.0  # simulated seconds
    assert abs(stamps[0] - time.time()) < 3600  # placed on the day of the run
    dump = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types",
                           "HEARTBEAT,STATUSTEXT", str(tlog)],
                          capture_output=True, text=True, timeout=120)
    assert dump.returncode == 0, dump.stderr
    assert "HEARTBEAT" in dump.stdout and "Arming motors" in dump.stdout
    entries = [m.data for m in read_log(log, topics=["/log"])]
    by_text = {e["message"]: e for e in entries}
    assert by_text["Arming motors"]["name"] == "vehicle" and by_text["Arming motors"]["level"] == 2
    assert by_text["hello from the ground"]["name"] == "mavlink 255/190"


def test_the_layouts_log_panel_shows_the_log_topic():
    layout = json.loads(LAYOUT.read_text())
    panels = [v for k, v in layout["configById"].items() if k.startswith("RosOut")]
    assert panels and all(p.get("topicToRender") == "/log" for p in panels)
