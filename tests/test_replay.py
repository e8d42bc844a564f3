"""`cvpp-sitl replay`: telemetry re-sent to a pymavlink listener, and --resimulate of real logs.

The log is real: a scripted pymavlink client flies `cvpp-sitl run` (in-process harness, speedup
20) over loopback UDP: GUIDED, arm, takeoff, a position setpoint, land, until it disarms. Its
commands reach the vehicle at wall-clock-dependent simulated times; the resimulation feeds them
at the recorded times and must reproduce /plant/state byte for byte. A copy of the log whose
takeoff command asks for another altitude must diverge, and the report must say when and where.
Everything is checked in simulated time; the wall clock only bounds the waits.
"""

import base64
import contextlib
import io
import json
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
from pymavlink import mavutil
from test_e2e_pymavlink import arm, command, connect

from cvpp_sitl.cli import main
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.logs import logtools as lt
from cvpp_sitl.logs import recorder as rec
from cvpp_sitl.logs import replay as rp
from cvpp_sitl.testing import sitl, wait_until

pytestmark = pytest.mark.e2e

TAKEOFF_ALT_M = 3.0


# --- a scripted flight (the pymavlink client helpers of the end-to-end tests) ---------------


def fly_guided(log_path):
    """GUIDED, arm, takeoff, setpoint 2 m north, land; returns when the vehicle disarmed."""
    # SIM_GPS_ERR_H=0: the flight is checked on the true track to 0.2 m; the GPS's wandering
    # error (1.7 m by default, docs/sensors.md) would move it whole
    with sitl(speedup=20, log_path=log_path, args=["--param", "SIM_GPS_ERR_H=0"]) as vehicle:
        gcs = connect(vehicle)
        rt = vehicle.runtime
        assert command(gcs, mav.MAV_CMD_DO_SET_MODE, 1, 4) == 0  # GUIDED
        assert arm(gcs) == 0
        sweep = rt.vehicle.sweep  # the pre-flight servo sweep holds the vehicle on the ground
        assert wait_until(lambda: sweep is None or not sweep.active, 30)
        assert command(gcs, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, TAKEOFF_ALT_M) == 0
        # the take-off reaches its altitude before the setpoint: a tampered take-off altitude must
        # matter (test_resimulate_of_a_tampered_command_diverges_where_it_should)
        assert wait_until(lambda: rt.vehicle.plant.state[2] > TAKEOFF_ALT_M - 0.05, 30)
        reached_us = rt.vehicle.now_us  # and one simulated second more: its reference is done
        assert wait_until(lambda: rt.vehicle.now_us > reached_us + 1_000_000, 30)
        mask = 0b0000_1111_1111_1000  # position only
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and abs(rt.vehicle.plant.state[1] - 2.0) > 0.2:
            gcs.mav.set_position_target_local_ned_send(
                0,
                1,
                1,
                mav.MAV_FRAME_LOCAL_NED,
                mask,
                2.0,
                0.0,
                -TAKEOFF_ALT_M,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
            gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            time.sleep(0.05)
        assert abs(rt.vehicle.plant.state[1] - 2.0) <= 0.2
        assert command(gcs, mav.MAV_CMD_NAV_LAND) == 0
        assert wait_until(lambda: not rt.vehicle.commander.armed, 60)
        gcs.close()


@pytest.fixture(scope="module")
def flown_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "guided.mcap"
    fly_guided(path)
    assert lt.scan(path).complete
    return path


def run_cli(*argv):
    """``cvpp-sitl ARGV`` in this process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


# --- telemetry replay -------------------------------------------------------------------------
def listener():
    """A pymavlink listener on a free loopback port, with room for a burst."""
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=254)
    conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    return conn, conn.port.getsockname()[1]


def test_replay_reaches_a_pymavlink_listener_in_order(flown_log):
    expected = rp.outbound_messages(flown_log)
    assert {m.link for m in expected} == {"all"}  # replies to the client are left out
    names = {mav.mavlink_map[m.msg_id].msgname for m in expected if m.msg_id in mav.mavlink_map}
    assert {"HEARTBEAT", "ATTITUDE", "GLOBAL_POSITION_INT", "STATUSTEXT"} <= names
    every = rp.outbound_messages(flown_log, include_replies=True)
    assert "COMMAND_ACK" in {mav.mavlink_map[m.msg_id].msgname for m in every}

    conn, port = listener()
    player = rp.TelemetryReplay(expected, [f"udpout:127.0.0.1:{port}"], speedup=50)
    stats_box = []
    thread = threading.Thread(target=lambda: stats_box.append(player.run(install_signals=False)))
    thread.start()
    got = []
    deadline = time.monotonic() + 60
    while len(got) < len(expected) and time.monotonic() < deadline:
        msg = conn.recv_match(blocking=True, timeout=0.5)
        if msg is not None:
            got.append(msg)
        elif not thread.is_alive():
            break
    thread.join(30)
    conn.close()
    stats = stats_box[0]
    assert not stats.stopped and stats.sent == len(expected) + stats.heartbeats_added
    assert stats.heartbeats_added == 0  # 50x: the recorded 1 Hz heartbeat is plenty
    # every frame, in order: the recorded bytes with a fresh contiguous sequence number
    assert [bytes(m.get_msgbuf()) for m in got] == [
        rp.with_sequence(m.raw, i % 256) for i, m in enumerate(expected)
    ]
    assert [bytes(m.get_msgbuf())[4] for m in got[:300]] == list(range(256)) + list(range(44))
    times = [m.time_boot_ms for m in got if m.get_type() == "ATTITUDE"]
    assert times == sorted(times) and times[-1] > 5000  # the whole flight, in simulated order


def test_with_sequence_keeps_the_frame_valid():
    packer = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    raw = bytes(mav.MAVLink_attitude_message(1234, 0.1, -0.2, 0.3, 0, 0, 0).pack(packer))
    again = rp.with_sequence(raw, 77)
    assert again != raw and again[4] == 77
    parser = mav.MAVLink(None)
    msg = parser.parse_char(again)
    assert msg.get_type() == "ATTITUDE" and msg.time_boot_ms == 1234 and msg.get_seq() == 77
    assert rp.with_sequence(b"\x01\x02junk", 5) == b"\x01\x02junk"


def test_slow_replay_keeps_heartbeats_per_wall_second_and_stops_on_sigint(flown_log):
    """At 0.02x the recorded 1 Hz heartbeat would come every 50 s of wall time; the replay
    repeats the latest one meanwhile. Checked in simulated time: two HEARTBEATs more than the
    log holds in its first simulated second arrive while the replayed stream is still in it."""
    messages = rp.outbound_messages(flown_log)
    t0_us = messages[0].now_us
    recorded = sum(1 for m in messages if m.msg_id == 0 and m.now_us - t0_us < 1_000_000)
    assert recorded >= 1  # the boot heartbeat (and the first 1 Hz one, 4 ms later)
    conn, port = listener()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cvpp_sitl",
            "replay",
            str(flown_log),
            "--link",
            f"udpout:127.0.0.1:{port}",
            "--speedup",
            "0.02",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        heartbeats, max_boot_ms = 0, 0
        deadline = time.monotonic() + 120  # a liveness bound only: start-up is slow under load
        while heartbeats < recorded + 2 and time.monotonic() < deadline:
            msg = conn.recv_match(blocking=True, timeout=0.5)
            if msg is None:
                continue
            if msg.get_type() == "HEARTBEAT":
                heartbeats += 1
            max_boot_ms = max(max_boot_ms, getattr(msg, "time_boot_ms", 0))
        assert heartbeats >= recorded + 2
        assert max_boot_ms < 1000  # still in the first simulated second of the log
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        conn.close()
    assert proc.returncode == 0, err
    assert "stopped: sent" in out and "repeated heartbeats" in out
    assert int(out.split("(")[-1].split()[0]) >= 2  # at least two were repeats


# --- resimulation -----------------------------------------------------------------------------
def test_resimulate_reproduces_a_scripted_udp_flight(flown_log):
    code, out, err = run_cli("replay", flown_log, "--resimulate", "--topic", "state", "--json")
    assert code == 0, out + err
    result = json.loads(out)
    assert result["identical"] is True
    assert result["divergence"] is None
    assert result["late_inbound_messages"] == 0
    inbound = lt.open_log(flown_log, ["/mavlink/in"]).json_messages("/mavlink/in")
    assert result["inbound_messages"] == len(inbound)
    commands = [v["fields"]["command"] for _, v in inbound if v["name"] == "COMMAND_LONG"]
    assert {176, 400, 22, 21} <= set(commands)  # mode, arm, takeoff, land
    assert "SET_POSITION_TARGET_LOCAL_NED" in {v["name"] for _, v in inbound}
    for topic in rp.STATE_TOPICS:
        assert result["topics"][topic]["identical"], topic
    n = result["messages"]
    # the compared stream is the real flight: it took off and came back down
    state = lt.open_log(flown_log, ["/plant/state"]).arrays("/plant/state")
    assert n == len(state["now_us"]) > 5000
    assert state["pos_enu_m"][:, 2].max() > TAKEOFF_ALT_M - 0.3
    assert state["on_ground"][-1]


def copy_log(src, dst, edit):
    """Copy an MCAP log record by record; ``edit(topic, log_time_ns, data)`` -> new data."""
    s = lt.scan(src)
    f = rec.McapFile(dst)
    for sc in s.schemas.values():
        f.add_schema(sc.id, sc.name, sc.encoding, sc.data)
    topics = {}
    for ch in s.channels.values():
        f.add_channel(ch.id, ch.schema_id, ch.topic, ch.message_encoding, ch.metadata)
        topics[ch.id] = ch.topic
    for name, data in s.metadata:
        f.add_metadata(name, data)
    for cid, t, data in s.messages:
        f.add_message(cid, t, edit(topics[cid], t, data))
    f.finish()


def test_resimulate_of_a_tampered_command_diverges_where_it_should(flown_log, tmp_path):
    """The takeoff COMMAND_LONG asks for 4 m instead of 3 m in the copy (re-packed, valid CRC):
    the vehicle's state must diverge right after the command's simulated time."""
    edited = []

    def edit(topic, t_ns, data):
        if topic != "/mavlink/in":
            return data
        value = json.loads(data)
        if value["name"] != "COMMAND_LONG" or value["fields"]["command"] != 22 or edited:
            return data
        parser = mav.MAVLink(None)
        msg = parser.parse_char(base64.b64decode(value["raw"]))
        packer = mav.MAVLink(
            None, srcSystem=msg.get_srcSystem(), srcComponent=msg.get_srcComponent()
        )
        packer.seq = msg.get_seq()
        msg.param7 = TAKEOFF_ALT_M + 1.0
        raw = bytes(msg.pack(packer))
        value["raw"], value["fields"]["param7"] = base64.b64encode(raw).decode(), msg.param7
        edited.append(t_ns // 1000)
        return json.dumps(value).encode()

    tampered = tmp_path / "tampered.mcap"
    copy_log(flown_log, tampered, edit)
    assert len(edited) == 1
    t_cmd_us = edited[0]
    code, out, err = run_cli("replay", tampered, "--resimulate", "--topic", "/setpoint", "--json")
    assert code == 1, out + err
    result = json.loads(out)
    assert result["identical"] is False
    # GUIDED climbs with a reference point at the takeoff speed (1 m/s): both references rise
    # alike until the original one brakes to stop at its altitude (at 1 m/s^2, the mission
    # legs' acceleration: from v^2 / 2a = 0.5 m below it), where they part: in its position
    # or its velocity feed-forward, whichever a message shows first (or the phase, where the
    # take-off ends in that same update: /setpoint.phase)
    sp = result["topics"]["/setpoint"]["divergence"]
    assert sp["field"] in ("pos_enu_m[2]", "vel_ff_enu_m_s[2]", "phase")
    if sp["field"] == "pos_enu_m[2]":
        assert sp["original"] == pytest.approx(TAKEOFF_ALT_M - 0.5, abs=0.05)
        assert sp["other"] >= sp["original"]
    elif sp["field"] == "vel_ff_enu_m_s[2]":  # the first braking update
        assert sp["original"] < sp["other"] == pytest.approx(1.0)
    # after the command: lift-off (the reference waits for it: spool-up, up to ~2 s), the
    # speed-up (0.5 s) and the climb to the braking point (2.5 s)
    assert t_cmd_us <= sp["now_us"] < t_cmd_us + round((TAKEOFF_ALT_M + 2.0) * 1e6)
    # the vehicle's state parts right after its references do (within a control period or two)
    d = result["divergence"]
    assert d == result["topics"]["/plant/state"]["divergence"]
    assert d["field"] in rec.CATALOGUE["/plant/state"].flat_names
    assert d["original"] != d["other"]
    assert sp["now_us"] < d["now_us"] < sp["now_us"] + 1_000_000
    code, text, _ = run_cli("replay", tampered, "--resimulate")
    assert code == 1
    assert f"diverges at message {d['index']}, t = {d['now_us'] * 1e-6:.6f} s" in text
    assert d["field"] in text and "(original)" in text and "(resimulated)" in text


def test_bad_input_is_one_line_and_exit_2(tmp_path, flown_log):
    missing = tmp_path / "missing.mcap"
    code, out, err = run_cli("replay", missing, "--resimulate")
    assert code == 2 and err.count("\n") == 1 and "no such file" in err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    code, _, err = run_cli("replay", junk)
    assert code == 2 and err.count("\n") == 1 and "not an MCAP file" in err
    bare = tmp_path / "bare.mcap"  # a recorder log without run_config nor MAVLink
    with rec.Recorder(bare) as r:
        r.write(r.topic("/plant/state"), 1000, [0.0] * 23 + [0])
    code, _, err = run_cli("replay", bare, "--resimulate")
    assert code == 2 and err.count("\n") == 1 and "run_config" in err
    code, _, err = run_cli("replay", bare)
    assert code == 2 and err.count("\n") == 1 and "/mavlink/out" in err
    code, _, err = run_cli("replay", flown_log, "--link", "udpout:nowhere")
    assert code == 2 and err.count("\n") == 1
    code, _, err = run_cli("replay", flown_log, "--resimulate", "--link", "udpin:127.0.0.1:0")
    assert code == 2 and err.count("\n") == 1
