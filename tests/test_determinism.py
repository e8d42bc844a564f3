"""Determinism: the same seeded mission at speedup 0 and at speedup 20 with a reading client.

Two `cvpp-sitl run`s of one seeded mission (the default IMU, GPS, baro and magnetometer noise,
wind gusts and Dryden turbulence, all drawn from the seeded generator) whose only inputs are
fixed in simulated time: the mission is preloaded (`--mission`) and armed and started at 1.0 s of
simulated time or as soon after as the pre-arm checks pass (`--auto-start-s`: the navigation
filter aligns at 1.324 s), as ArduPilot SITL scripts do. Run A goes as fast as possible with no
client; run B is paced at 20x while a scripted pymavlink client reads over loopback UDP: heartbeats,
the whole parameter list, the mission download and the telemetry streams, through the flight.
Their state topics (:data:`cvpp_sitl.logs.replay.STATE_TOPICS`: plant, controller, estimator,
setpoint, r*, mission events, faults, poses) must be byte-identical, and `replay --resimulate`
of log B must reproduce it from the log.

What this shows: the vehicle's computation is a function of the seed, the run options, the
parameters and the inputs in simulated time only. Pacing (speedup, waits, overruns), the
machine's load, the wall-clock heartbeat, the sockets, and a client that reads parameters,
missions and telemetry do not leak into the state; and a log holds everything needed to
recompute it.

What it does not show: that two runs commanded over UDP agree. A command's arrival time in
simulated time depends on the wall clock (when the client sent it, how far the loop was), so
two such flights differ; that case is covered by `replay --resimulate`, which feeds the
recorded arrival times (tests/test_replay.py). The GCS failsafe is off in both runs
(`FS_GCS_ENABLE=0`): with it on, the arrival times of the client's heartbeats would be an input
too. Nor does it compare /mavlink/out (run B answers its client; sequence numbers and the
wall-clock heartbeat depend on the wall clock), /params (run B's client asks for values) or
/loop/timing (wall time), nor runs on another machine or build (floating point may differ with
another CPU, numba or NumPy).
"""

import time

import pytest
from pymavlink import mavutil

from cvpp_sitl.autopilot.mission import Mission, MissionItem, save_plan
from cvpp_sitl.cli import build_parser
from cvpp_sitl.cli.run import build_runtime
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.logs import logtools as lt
from cvpp_sitl.logs import replay as rp
from cvpp_sitl.model.frames import PX4_DEFAULT_HOME, enu_to_geodetic
from cvpp_sitl.testing import sitl

pytestmark = pytest.mark.e2e

DURATION_S = 16.0
START_S = 1.0


def write_mission(path):
    """Take off to 2 m, fly 3 m north, land (the home of PX4 SITL)."""
    lat, lon, _ = enu_to_geodetic(PX4_DEFAULT_HOME, (0.0, 3.0, 0.0))
    home = PX4_DEFAULT_HOME
    rel = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT
    items = (
        MissionItem(
            seq=1, frame=rel, command=mav.MAV_CMD_NAV_TAKEOFF, x=home.lat_deg, y=home.lon_deg, z=2.0
        ),
        MissionItem(
            seq=2, frame=rel, command=mav.MAV_CMD_NAV_WAYPOINT, x=float(lat), y=float(lon), z=2.0
        ),
        MissionItem(seq=3, frame=rel, command=mav.MAV_CMD_NAV_LAND, x=float(lat), y=float(lon)),
    )
    save_plan(Mission(items, home=home), path)


def run_args(mission):
    return [
        "--seed", "7", "--mission", str(mission), "--auto-start-s", repr(START_S),
        "--duration-s", repr(DURATION_S), "--param", "FS_GCS_ENABLE=0", "--params", "none",
        "--param", "SIM_WIND_SPD=2", "--param", "SIM_GUST_STD=0.5", "--turbulence", "light",
        "--param", "SIM_GPS_ERR_H=0",  # the end point is checked on the true track
    ]  # fmt: skip  (the default sensors: every IMU, GPS, baro and mag sample is random too)


def run_unpaced(mission, log):
    """Run A: speedup 0 (as fast as possible), no client, in this thread."""
    args = build_parser().parse_args(
        ["run", *run_args(mission), "--speedup", "0", "--link", "udpin:127.0.0.1:0",
         "--log", str(log)]
    )  # fmt: skip
    runtime = build_runtime(args)
    summary = runtime.run(install_signals=False)
    assert summary["sim_time_s"] == pytest.approx(DURATION_S)


class Reader:
    """A ground station that only reads: heartbeats, parameters, mission, telemetry."""

    def __init__(self, connection):
        self.gcs = mavutil.mavlink_connection(connection, source_system=255,
                                              source_component=190)  # fmt: skip
        self.seen = {}
        self.texts = []
        self.max_alt_mm = 0
        self._hb_at = 0.0

    def heartbeat(self):
        if time.monotonic() - self._hb_at > 0.2:
            self.gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self._hb_at = time.monotonic()

    def recv(self, timeout_s=0.2):
        self.heartbeat()
        msg = self.gcs.recv_match(blocking=True, timeout=timeout_s)
        if msg is None or msg.get_srcSystem() != 1:
            return None
        kind = msg.get_type()
        self.seen[kind] = self.seen.get(kind, 0) + 1
        if kind == "STATUSTEXT":
            self.texts.append(msg.text)
        elif kind == "GLOBAL_POSITION_INT":
            self.max_alt_mm = max(self.max_alt_mm, msg.relative_alt)
        return msg

    def wait_for(self, kind, timeout_s=10.0, pred=lambda m: True):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv()
            if msg is not None and msg.get_type() == kind and pred(msg):
                return msg
        raise AssertionError(f"no {kind} within {timeout_s} s")

    def read_params(self):
        self.gcs.mav.param_request_list_send(1, 1)
        names, count = set(), None
        deadline = time.monotonic() + 10
        while (count is None or len(names) < count) and time.monotonic() < deadline:
            msg = self.recv()
            if msg is not None and msg.get_type() == "PARAM_VALUE":
                names.add(msg.param_id)
                count = msg.param_count
        return names, count

    def download_mission(self):
        self.gcs.mav.mission_request_list_send(1, 1, mav.MAV_MISSION_TYPE_MISSION)
        count = self.wait_for("MISSION_COUNT").count
        items = []
        for seq in range(count):
            self.gcs.mav.mission_request_int_send(1, 1, seq, mav.MAV_MISSION_TYPE_MISSION)
            items.append(self.wait_for("MISSION_ITEM_INT", pred=lambda m, s=seq: m.seq == s))
        self.gcs.mav.mission_ack_send(1, 1, mav.MAV_MISSION_ACCEPTED, mav.MAV_MISSION_TYPE_MISSION)
        return items


def run_paced_with_reader(mission, log):
    """Run B: speedup 20 (in-process harness) with a reading client; returns the reader."""
    with sitl(speedup=20, args=run_args(mission), log_path=log) as vehicle:
        reader = Reader(vehicle.connection)
        reader.wait_for("HEARTBEAT")
        names, count = reader.read_params()
        assert count and len(names) == count
        items = reader.download_mission()
        assert [m.command for m in items[1:]] == [22, 16, 21]  # seq 0 is home
        recorder = vehicle.runtime.recorder
        deadline = time.monotonic() + 60
        while recorder.ok and time.monotonic() < deadline:  # until --duration-s closed the log
            reader.recv()
        assert not recorder.ok
        reader.gcs.close()
    return reader


def test_same_seeded_mission_unpaced_and_at_speedup_20_is_byte_identical(tmp_path):
    mission = tmp_path / "hop.plan"
    write_mission(mission)
    log_a, log_b = tmp_path / "a_speedup0.mcap", tmp_path / "b_speedup20.mcap"
    run_unpaced(mission, log_a)
    reader = run_paced_with_reader(mission, log_b)

    # the client really was there: it read the parameters, the mission and the telemetry
    # (the navigation filter aligns at 1.324 s, after the requested 1.0 s)
    assert any(t.startswith("Auto start: mission started at 1.32") for t in reader.texts)
    assert reader.seen.get("ATTITUDE", 0) > 50 and reader.max_alt_mm > 1500
    inbound = lt.open_log(log_b, ["/mavlink/in"]).json_messages("/mavlink/in")
    assert {"HEARTBEAT", "PARAM_REQUEST_LIST", "MISSION_REQUEST_LIST",
            "MISSION_REQUEST_INT"} <= {v["name"] for _, v in inbound}  # fmt: skip
    assert lt.open_log(log_a, ["/mavlink/in"]).json_messages("/mavlink/in") == []

    # the flight is the mission, seeded noise and gusts included
    a = lt.open_log(log_a, rp.STATE_TOPICS)
    state = a.arrays("/plant/state")
    assert len(state["now_us"]) == round(DURATION_S * 1000)
    assert state["pos_enu_m"][:, 2].max() > 1.7 and state["pos_enu_m"][-1, 1] > 2.5
    events = [v["event"] for _, v in a.json_messages("/mission/event")]
    assert "mission_complete" in events and "landed" in events
    est = a.arrays("/estimator/state")
    assert (est["pos_enu_m"][:, 2] != state["pos_enu_m"][::4, 2]).any()  # noisy estimate

    comparisons = rp.compare_logs(a, log_b, rp.STATE_TOPICS)
    for c in comparisons:
        assert c.identical, c.describe(("speedup 0", "speedup 20"))
    assert comparisons[0].original_count == round(DURATION_S * 1000)

    result = rp.resimulate(log_b, topics=rp.STATE_TOPICS)
    assert result.identical, result.describe()
    assert result.inbound_messages == len(inbound) and result.late_inbound == 0
