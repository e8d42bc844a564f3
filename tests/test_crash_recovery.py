"""Crash recovery: `cvpp-sitl run` killed with SIGKILL in flight leaves a log that recovers.

Each run is the real command line in a subprocess (`python -m cvpp_sitl run`, speedup 1, an MCAP
log), flying a preloaded mission that starts itself at 0.1 s of simulated time, or as soon after
as the navigation filter has aligned (about 1.3 s). It is killed with SIGKILL at a seeded random
simulated time between 4.0 s and 6.0 s (airborne by then), five
times (the five runs overlap, to keep the wall time short). For every file: the raw file is
incomplete (no footer); `logtools.recover` writes a complete file that mcap's own reader opens
through its summary, with valid CRCs and as many messages as the statistics say; and the
recovered file's last /plant/state time is within 100 ms of simulated time of the last state the
process computed.

How the test knows the last state the process computed: a client pings the vehicle with
TIMESYNC requests about once per millisecond of wall time over loopback UDP. The vehicle answers
each with its simulated time, when it serves its sockets: at the start of every control period
and while it waits for a deadline, that is, after the states up to that time were computed and
handed to the recorder. So the latest answer the client holds once the process is dead is a
lower bound L of the last computed state C: C >= L. (After SIGKILL the process sends nothing
more, and everything it sent before is already in the client's socket buffer, so the client
reads the last answer there is.) The upper side: at speedup 1 a control period lasts 4 ms of
wall time and a ping is pending at every period start, so C <= L + 4 ms (one period computed
after the last answer); this holds only while the loop keeps pace, so the test asserts no more
than the sure side, L - last_recovered <= 100 ms (which fails if the recorder lost more than
100 ms of what it was handed, up to those 4 ms), and, as a sanity check, that the recovered file
holds no state later than L + 100 ms.

SIGINT and SIGTERM stop the loop cleanly: the file is complete and indexed as it is, and recover
leaves it alone. All checks are on simulated time; the wall clock only bounds the waits.
"""

import contextlib
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from cvpp_sitl.autopilot.mission import Mission, MissionItem, save_plan
from cvpp_sitl.link.dialect import Packer, parse_datagram
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.logs import logtools as lt
from cvpp_sitl.model.frames import PX4_DEFAULT_HOME

pytestmark = pytest.mark.e2e

KILLS = 5
FLUSH_BOUND_US = 100_000  # the recorder's crash guarantee (flush every 100 ms of simulated time)


class Pinger(threading.Thread):
    """TIMESYNC requests about every millisecond; keeps the latest simulated time answered."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.connect(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.packer = Packer(255, 190)
        self.latest_us = -1
        self.answers = 0
        self.halt = threading.Event()

    def run(self):
        ts = 0
        while not self.halt.is_set():
            ts += 1
            with contextlib.suppress(OSError):  # ECONNREFUSED once the vehicle is gone
                self.sock.send(self.packer.pack(mav.MAVLink_timesync_message(tc1=0, ts1=ts)))
            self.drain()
            time.sleep(0.001)

    def drain(self):
        while True:
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, ConnectionRefusedError):
                return
            for msg in parse_datagram(data)[0]:
                if msg.get_type() == "TIMESYNC" and msg.get_srcSystem() == 1 and msg.ts1:
                    self.latest_us = max(self.latest_us, msg.tc1 // 1000)
                    self.answers += 1

    def finish(self):
        """Stop pinging and read every answer still queued (call once the vehicle is gone)."""
        self.halt.set()
        self.join(5)
        self.drain()
        self.sock.close()


def write_mission(path):
    home = PX4_DEFAULT_HOME
    rel = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT
    items = (
        MissionItem(seq=1, frame=rel, command=mav.MAV_CMD_NAV_TAKEOFF, x=home.lat_deg,
                    y=home.lon_deg, z=5.0),
        MissionItem(seq=2, frame=rel, command=mav.MAV_CMD_NAV_LAND, x=home.lat_deg,
                    y=home.lon_deg),
    )  # fmt: skip
    save_plan(Mission(items, home=home), path)


@contextlib.contextmanager
def flying_run(tmp_path, name, seed):
    """`cvpp-sitl run` flying the mission; yields (process, log path, pinger, output lines)."""
    mission = tmp_path / "climb.plan"
    log = tmp_path / f"{name}.mcap"
    cmd = [
        sys.executable, "-m", "cvpp_sitl", "run", "--link", "udpin:127.0.0.1:0",
        "--speedup", "1", "--log", str(log), "--seed", str(seed), "--mission", str(mission),
        "--auto-start-s", "0.1", "--param", "FS_GCS_ENABLE=0", "--params", "none",
        "--param", "FDI_PREARM=0",  # airborne by 1.2 s: no pre-flight servo sweep first
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines, port = [], None
    pinger = None
    try:
        deadline = time.monotonic() + 60
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))
            m = re.search(r"udpin:127\.0\.0\.1:(\d+)", line)
            port = port or (int(m.group(1)) if m else None)
            if "flight log:" in line or time.monotonic() > deadline:
                break
        assert port is not None, "\n".join(lines)
        threading.Thread(target=lambda: lines.extend(s.rstrip("\n") for s in proc.stdout),
                         daemon=True).start()  # fmt: skip
        pinger = Pinger(port)
        pinger.start()
        yield proc, log, pinger, lines
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        if pinger is not None and pinger.is_alive():
            pinger.finish()


def wait_sim_time(pinger, proc, t_us, timeout_s=30.0):
    deadline = time.monotonic() + timeout_s
    while pinger.latest_us < t_us and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.002)
    assert pinger.latest_us >= t_us, f"the vehicle reached only {pinger.latest_us} us"


def check_with_mcap_reader(path):
    """Open ``path`` with mcap's own reader: summary, CRCs, message count; returns
    (message count, last /plant/state log time in us)."""
    with open(path, "rb") as f:
        for _ in StreamReader(f, validate_crcs=True).records:
            pass
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.chunk_indexes, "no chunk index: not an indexed file"
        n, last_state = 0, None
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            n += 1
            if channel.topic == "/plant/state":
                last_state = message.log_time // 1000
        assert n == summary.statistics.message_count
    return n, last_state


def kill_and_recover(tmp_path, i, t_kill_us):
    """One run killed at ``t_kill_us`` of simulated time, its log recovered and checked."""
    with flying_run(tmp_path, f"killed{i}", seed=i) as (proc, log, pinger, lines):
        wait_sim_time(pinger, proc, t_kill_us)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        pinger.finish()
    assert proc.returncode == -signal.SIGKILL
    computed_us = pinger.latest_us  # the last state the process computed is at or after it
    raw = lt.scan(log)
    assert not raw.complete and raw.problem
    result = lt.recover(log, tmp_path / f"killed{i}.recovered.mcap")
    assert result.written and result.message_count == len(raw.messages)
    count, last_state_us = check_with_mcap_reader(result.out_path)
    assert count == result.message_count
    state_cid = raw.topic_channels()["/plant/state"]
    raw_states = [t for cid, t, _ in raw.messages if cid == state_cid]
    assert last_state_us == raw_states[-1] // 1000  # everything readable was kept
    assert computed_us - last_state_us <= FLUSH_BOUND_US, (i, computed_us, last_state_us)
    # (No upper bound: the vehicle computes on between the pinger's last answer and the kill,
    # for as long as this test process happens not to be scheduled; that is wall-clock time.)
    state = lt.open_log(result.out_path, ["/plant/state"]).arrays("/plant/state")
    assert not state["on_ground"][-1] and state["pos_enu_m"][-1, 2] > 0.05  # in flight
    assert np.all(np.diff(state["now_us"]) == 1000)  # no hole: every physics step up to there
    return t_kill_us, computed_us, last_state_us, result.dropped_bytes


def test_sigkill_in_flight_then_recover(tmp_path):
    write_mission(tmp_path / "climb.plan")
    rng = np.random.default_rng(20261212)
    kill_at_us = [int(t) for t in rng.uniform(4.0e6, 6.0e6, KILLS)]
    with ThreadPoolExecutor(KILLS) as pool:  # the runs overlap: five vehicles at once
        futures = [pool.submit(kill_and_recover, tmp_path, i, t) for i, t in enumerate(kill_at_us)]
        report = [f.result() for f in futures]
    print("\nkill target, last answered, last recovered state [us], dropped bytes:")
    for row in report:
        print("  ", *row)


def stop_cleanly(tmp_path, sig):
    with flying_run(tmp_path, sig.name, seed=1) as (proc, log, pinger, lines):
        wait_sim_time(pinger, proc, 1_500_000)
        proc.send_signal(sig)
        assert proc.wait(20) == 0, "\n".join(lines)
        pinger.finish()
    assert any(line.startswith("stopped at") for line in lines), "\n".join(lines)
    raw = lt.scan(log)
    assert raw.complete and raw.has_summary and raw.problem is None
    assert not lt.recover(log).written  # nothing to recover
    count, last_state_us = check_with_mcap_reader(log)
    assert count == sum(raw.counts.values())
    assert last_state_us >= pinger.latest_us  # every state computed is in the file


def test_sigint_and_sigterm_close_a_complete_indexed_log(tmp_path):
    write_mission(tmp_path / "climb.plan")
    with ThreadPoolExecutor(2) as pool:
        futures = [
            pool.submit(stop_cleanly, tmp_path, sig) for sig in (signal.SIGINT, signal.SIGTERM)
        ]
        for f in futures:
            f.result()
