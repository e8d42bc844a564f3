"""Issue 11: the nightly-style fuzz and the long soak, each bounded in the default suite.

Fuzz: ``cvpp-sitl run`` (a subprocess, as a user runs it) flies the square mission with MAVLink 2
signing on while hostile datagrams (junk, truncated and corrupted frames, the link fuzz's hostile
messages) and crafted frames with valid CRCs (random payloads of real message ids, unsigned or
signed with a wrong key) arrive over UDP and TCP. Signing is what lets a vehicle under a flood of
well-formed commands finish its mission: without it, a valid "LAND" from the fuzz is a valid LAND
(the command decoders themselves are fuzzed without signing in test_link_fuzz.py and
test_e2e_fuzz.py). Checked afterwards, from the vehicle's own log: no crash (exit 0, complete log),
the mission completed, every state finite; and its resident memory, sampled from /proc while it
flew, flat. Bounded form: 20,000 + 2,000 at speedup 20; slow form: 1,000,000 + 100,000.

Soak: the runtime in this process, ``--speedup 0``, its flight log on, in the default world
(avionics sensors and EKF): it hovers for two thirds of the run (a LOITER_TIME; the pack sized
for it), lands, and sits on the ground for the rest, while a ground station feeds a heartbeat
every simulated second and a request every ten. Every simulated minute: RSS, log size and the
CPU time of a control step (the minimum over one-second windows; CPU time, not wall time, so the
machine's load does not count). Flat RSS and step cost, linear log size in each phase. Bounded
form: 20 simulated minutes (about 40 s of CPU: its print says); slow form: 24 hours (72
times that, and about 20 GB of log in the temporary folder while it runs: 17 MB a minute in
flight, 6 on the ground).
"""

from __future__ import annotations

import os
import random
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cvpp_sitl.link.dialect import Packer, parse_datagram
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.logs import logtools as lt

REPO = Path(__file__).resolve().parent.parent
KEY_HEX = "5e" * 32
_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc (Linux)")


def rss_mb(pid: int | str = "self") -> float:
    with open(f"/proc/{pid}/statm") as f:
        return int(f.read().split()[1]) * _PAGE / 1e6


# --- fuzz ---------------------------------------------------------------------------------------


def crafted_frame(rng: random.Random) -> bytes:
    """A MAVLink 2 frame of a real message id with a random payload and a valid CRC; one in
    four carries a signature block made with a wrong key."""
    cls = rng.choice(list(mav.mavlink_map.values()))
    payload = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, cls.unpacker.size)))
    signed = rng.random() < 0.25
    header = bytes([0xFD, len(payload), 1 if signed else 0, 0, rng.getrandbits(8),
                    rng.choice([255, 254, 1, 0]), rng.getrandbits(8)]) + struct_id(cls.id)
    crc = mav.x25crc(header[1:] + payload)
    crc.accumulate(bytes([cls.crc_extra]))
    frame = header + payload + crc.crc.to_bytes(2, "little")
    if signed:
        frame += bytes(rng.getrandbits(8) for _ in range(13))
    return frame


def struct_id(msg_id: int) -> bytes:
    return bytes([msg_id & 0xFF, (msg_id >> 8) & 0xFF, (msg_id >> 16) & 0xFF])


def hostile_pool(seed: int, n: int) -> list[bytes]:
    from test_link_fuzz import datagrams

    return list(datagrams(seed=seed, n=n))


class Fuzzer:
    """Sends ``hostile`` datagrams and ``crafted`` frames: 3/4 over UDP from four source ports,
    1/4 over one TCP connection; counts what the kernel accepted."""

    def __init__(self, udp_port: int, tcp_port: int, hostile: int, crafted: int, seed: int,
                 spread_s: float = 0.0):
        self.udp_addr, self.tcp_port = ("127.0.0.1", udp_port), tcp_port
        self.hostile, self.crafted = hostile, crafted
        self.seed = seed
        self.spread_s = spread_s  # send at a pace that takes about this long (0: flat out)
        self._t0 = time.monotonic()
        self.sent = {"udp_hostile": 0, "udp_crafted": 0, "tcp_hostile": 0, "tcp_crafted": 0}
        self.stop = threading.Event()

    def _udp(self, share_hostile: int, share_crafted: int, seed: int) -> None:
        rng = random.Random(seed)
        pool = hostile_pool(seed, 5000)
        socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(4)]
        try:
            for s in socks:
                s.setblocking(False)
            h = c = 0
            while (h < share_hostile or c < share_crafted) and not self.stop.is_set():
                crafted = c < share_crafted and (h >= share_hostile or rng.random() < 0.1)
                data = crafted_frame(rng) if crafted else pool[h % len(pool)]
                try:
                    rng.choice(socks).sendto(data, self.udp_addr)
                except (BlockingIOError, OSError):
                    time.sleep(0.0005)  # the kernel's buffer is full: the vehicle reads slower
                    continue
                if crafted:
                    c += 1
                else:
                    h += 1
                if (h + c) % 500 == 0:
                    self._pace((h + c) / (share_hostile + share_crafted))
            self.sent["udp_hostile"] += h
            self.sent["udp_crafted"] += c
        finally:
            for s in socks:
                s.close()

    def _tcp(self, share_hostile: int, share_crafted: int, seed: int) -> None:
        rng = random.Random(seed)
        pool = hostile_pool(seed, 2000)
        conn = socket.create_connection(("127.0.0.1", self.tcp_port), timeout=30)
        h = c = 0
        try:
            while (h < share_hostile or c < share_crafted) and not self.stop.is_set():
                batch = []
                for _ in range(50):
                    if c < share_crafted and (h >= share_hostile or rng.random() < 0.1):
                        batch.append(crafted_frame(rng))
                        c += 1
                    elif h < share_hostile:
                        batch.append(pool[h % len(pool)])
                        h += 1
                conn.sendall(b"".join(batch))  # blocks while the vehicle reads its budget
                self._pace((h + c) / max(1, share_hostile + share_crafted))
        except OSError:
            pass  # the vehicle dropped us (a client that floods): counted as far as it got
        finally:
            conn.close()
            self.sent["tcp_hostile"] += h
            self.sent["tcp_crafted"] += c

    def _pace(self, done: float) -> None:
        """Sleep so that the fraction ``done`` is sent at ``done * spread_s`` (and always let
        the vehicle's loop have the CPU now and then)."""
        ahead = done * self.spread_s - (time.monotonic() - self._t0)
        time.sleep(max(0.001, ahead))

    def run(self) -> None:
        self._t0 = time.monotonic()
        hu, cu = self.hostile * 3 // 4, self.crafted * 3 // 4
        threads = [threading.Thread(target=self._udp, args=(hu, cu, self.seed), daemon=True),
                   threading.Thread(target=self._tcp, args=(self.hostile - hu, self.crafted - cu,
                                                            self.seed + 1), daemon=True)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()


def fuzz_flight(tmp_path: Path, hostile: int, crafted: int, speedup: float,
                duration_s: float, spread_s: float) -> dict:
    from cvpp_sitl.apps.process import stop_process

    log = tmp_path / "fuzz.mcap"
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    tcp_port = probe.getsockname()[1]
    probe.close()
    cmd = [sys.executable, "-m", "cvpp_sitl", "run", "--link", "udpin:127.0.0.1:0",
           "--link", f"tcpin:127.0.0.1:{tcp_port}", "--speedup", repr(speedup),
           "--duration-s", repr(duration_s), "--log", str(log), "--params", "none",
           "--mission", str(REPO / "missions" / "square.plan"), "--auto-start-s", "1",
           "--param", "FS_GCS_ENABLE=0", "--signing-key", KEY_HEX]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=tmp_path)
    lines: list[str] = []
    udp_port = None
    try:
        for line in proc.stdout:
            lines.append(line)
            if "udpin:127.0.0.1:" in line and udp_port is None:
                udp_port = int(line.split("udpin:127.0.0.1:")[1].split(",")[0].split()[0])
            if "flight log" in line:
                break
        assert udp_port is not None, "".join(lines)
        reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
        reader.start()
        rss: list[tuple[float, float]] = []
        sampling = threading.Event()

        def sample() -> None:
            while not sampling.is_set() and proc.poll() is None:
                try:
                    rss.append((time.monotonic(), rss_mb(proc.pid)))
                except OSError:
                    return
                time.sleep(0.2)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        fuzzer = Fuzzer(udp_port, tcp_port, hostile, crafted, seed=20240611, spread_s=spread_s)
        t0 = time.monotonic()
        fuzzer.run()
        fuzz_wall_s = time.monotonic() - t0
        code = proc.wait(timeout=duration_s / max(speedup, 1.0) + 600)
        sampling.set()
    finally:
        stop_process(proc)
    return {"code": code, "log": log, "rss": rss, "sent": fuzzer.sent, "output": "".join(lines),
            "fuzz_wall_s": fuzz_wall_s}


def check_flight_log(log: Path) -> dict:
    """From the vehicle's log: complete, the mission completed, every state finite."""
    stream = lt.LogStream(log, ["/plant/state", "/mission/event"], attachment_data=False)
    events, states, bad = [], 0, set()
    decoders: dict = {}
    for batch in stream:
        if len(decoders) != len(stream.scan.channels):
            decoders = lt.Log(stream.scan).decoders_snapshot()
        names = {cid: ch.topic for cid, ch in stream.scan.channels.items()}
        rows = [(t, d) for cid, t, d in batch if names[cid] == "/plant/state"]
        state_cid = next((c for c, n in names.items() if n == "/plant/state"), None)
        cols = lt._Columns(decoders, state_cid)(rows)
        if cols is not None:
            states += len(cols["now_us"])
            bad |= {k for k, v in cols.items() if v.dtype.kind == "f"
                    and k != "stuck_angle_rad"  # NaN: no propeller is stuck
                    and not np.all(np.isfinite(v))}
        for cid, _t, d in batch:
            if names[cid] == "/mission/event":
                events.append(lt._json_value(decoders, cid, d))
    return {"complete": stream.scan.complete, "events": events, "states": states,
            "not_finite": sorted(bad)}


def _assert_fuzzed_flight(result: dict, hostile: int, crafted: int) -> None:
    assert result["code"] == 0, result["output"][-3000:]
    sent = result["sent"]
    assert sent["udp_hostile"] + sent["tcp_hostile"] >= hostile * 0.99, sent
    assert sent["udp_crafted"] + sent["tcp_crafted"] >= crafted * 0.99, sent
    flight = check_flight_log(result["log"])
    assert flight["complete"]
    kinds = [e.get("event") for e in flight["events"] if isinstance(e, dict)]
    assert "mission_complete" in kinds, kinds
    assert flight["not_finite"] == [] and flight["states"] > 50_000, flight["not_finite"]
    rss = [m for _, m in result["rss"]]
    assert len(rss) >= 10, rss
    third = len(rss) // 3
    early, late = statistics.median(rss[third:2 * third]), statistics.median(rss[2 * third:])
    assert late - early < 15.0, (early, late)  # MB
    print(f"fuzz: sent {sent}, {flight['states']} states, RSS {early:.1f} -> {late:.1f} MB, "
          f"fuzz wall {result['fuzz_wall_s']:.1f} s")


@linux_only
@pytest.mark.e2e
def test_fuzz_bounded_20000_hostile_and_2000_crafted_while_flying(tmp_path):
    # the square flies from 1 s to ~85 s simulated: 4 s of wall time at speedup 20
    result = fuzz_flight(tmp_path, hostile=20_000, crafted=2_000, speedup=20.0, duration_s=110.0,
                         spread_s=3.5)
    _assert_fuzzed_flight(result, 20_000, 2_000)


@linux_only
@pytest.mark.e2e
@pytest.mark.slow
def test_fuzz_nightly_1000000_hostile_and_100000_crafted_while_flying(tmp_path):
    result = fuzz_flight(tmp_path, hostile=1_000_000, crafted=100_000, speedup=2.0,
                         duration_s=110.0, spread_s=40.0)
    _assert_fuzzed_flight(result, 1_000_000, 100_000)


# --- soak ---------------------------------------------------------------------------------------


def _hover_mission(path: Path, hover_s: float) -> None:
    """Take off to 10 m, hold there ``hover_s`` (LOITER_TIME), land."""
    from cvpp_sitl.autopilot.mission import Mission, MissionItem, save_plan
    from cvpp_sitl.model.frames import PX4_DEFAULT_HOME as home

    at = {"x": home.lat_deg, "y": home.lon_deg}
    save_plan(Mission(items=(
        MissionItem(seq=1, command=mav.MAV_CMD_NAV_TAKEOFF, z=10.0, **at),
        MissionItem(seq=2, command=mav.MAV_CMD_NAV_LOITER_TIME, param1=hover_s, z=10.0, **at),
        MissionItem(seq=3, command=mav.MAV_CMD_NAV_LAND, z=0.0, **at),
    ), home=home), path)


def soak(tmp_path: Path, minutes: int) -> tuple[list[dict], int]:
    """``minutes`` simulated minutes: a hover of two thirds of them (the pack sized for it),
    the landing, the rest on the ground. One sample per simulated minute; returns (samples,
    minutes spent airborne)."""
    from cvpp_sitl.cli import build_parser
    from cvpp_sitl.cli.run import build_runtime

    mission = tmp_path / "hover.plan"
    hover_min = minutes * 2 // 3
    _hover_mission(mission, hover_min * 60.0)
    # the default 5 Ah pack hovers ~55 min; 100 Ah ~18 h
    pack = [] if hover_min < 40 else ["--param", "SIM_BATT_CAP_AH=100",
                                      "--param", "BATT_CAPACITY=100000"]
    log = tmp_path / "soak.mcap"
    args = build_parser().parse_args(
        ["run", "--link", "udpin:127.0.0.1:0", "--speedup", "0", "--log", str(log),
         "--params", "none", "--mission", str(mission), "--auto-start-s", "1",
         "--param", "FS_GCS_ENABLE=0", *pack])
    rt = build_runtime(args)
    rt._send = lambda out: None  # no sockets: what the vehicle sends is dropped
    gcs = Packer(255, 190)
    heartbeat = gcs.pack(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    requests = [gcs.pack(m) for m in (
        mav.MAVLink_param_request_read_message(1, 1, b"WPNAV_SPEED", -1),
        mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                         mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0),
        mav.MAVLink_mission_request_list_message(1, 1, 0),
    )]
    hz = rt.vehicle.sim.control_hz
    samples, airborne, k = [], 0, 0
    cpu0 = time.process_time()
    try:
        for minute in range(minutes):
            window_costs, up = [], False
            for _second in range(60):
                rt.feed(heartbeat, 0)
                if k % 10 == 0:
                    rt.feed(requests[(k // 10) % len(requests)], 0)
                k += 1
                t0 = time.process_time()
                for _ in range(hz):
                    rt.step()
                window_costs.append((time.process_time() - t0) / hz)
                up |= rt.vehicle.plant.state[2] > 5.0
            assert np.all(np.isfinite(rt.vehicle.plant.state))
            assert not rt.vehicle.plant.crashed
            airborne += up
            samples.append({"minute": minute + 1, "rss_mb": rss_mb(),
                            "log_bytes": rt.recorder.bytes_written,
                            "step_us": min(window_costs) * 1e6, "airborne": up,
                            "cpu_s": time.process_time() - cpu0})
        assert not rt.vehicle.commander.armed and rt.vehicle.plant.on_ground  # landed
    finally:
        rt.close()
    assert lt.LogStream(log, []).run().complete
    log.unlink()  # ~11 MB a simulated minute: do not keep it in pytest's temporary folders
    return samples, airborne


def _assert_soak(samples: list[dict], airborne: int) -> None:
    warm = max(2, len(samples) // 10)  # after the first minutes (imports, caches, JIT)
    rss0, rss1 = samples[warm]["rss_mb"], samples[-1]["rss_mb"]
    minutes = samples[-1]["minute"] - samples[warm]["minute"]
    assert rss1 - rss0 < max(5.0, 0.02 * minutes), (rss0, rss1)  # was ~0.6 MB a minute
    # linear: as many bytes a minute, in flight and on the ground (which compresses better)
    rates: dict[bool, list[int]] = {True: [], False: []}
    run = samples[warm:]
    for a, b, c in zip(run, run[1:], run[2:], strict=False):  # not the minutes of the landing
        if a["airborne"] == b["airborne"] == c["airborne"]:
            rates[b["airborne"]].append(b["log_bytes"] - a["log_bytes"])
    for phase, r in rates.items():
        if len(r) >= 3:
            assert (max(r) - min(r)) / statistics.mean(r) < 0.1, (phase, r)
    first, second = (statistics.mean(rates[True] or [0]), statistics.mean(rates[False] or [0]))
    steps = [s["step_us"] for s in samples[warm:]]
    q = max(1, len(steps) // 4)
    early, late = statistics.median(steps[:q]), statistics.median(steps[-q:])
    assert late < 2.0 * early, (early, late, steps)  # per-step CPU flat (robust to the load)
    assert airborne >= samples[-1]["minute"] * 2 // 3, airborne  # it hovered, then landed
    print(f"soak: {samples[-1]['minute']} min in {samples[-1]['cpu_s']:.0f} s of CPU, "
          f"{airborne} airborne, RSS {rss0:.1f} -> "
          f"{rss1:.1f} MB, {first / 1e6:.3f} MB of log a minute in flight, {second / 1e6:.3f} "
          f"on the ground, step {early:.0f} -> {late:.0f} us")


@linux_only
def test_soak_bounded_20_simulated_minutes(tmp_path):
    _assert_soak(*soak(tmp_path, 20))


@linux_only
@pytest.mark.slow
def test_soak_24_simulated_hours(tmp_path):
    _assert_soak(*soak(tmp_path, 24 * 60))


def test_crafted_frames_have_valid_crcs():
    from cvpp_sitl.link.dialect import _crc_ok

    rng = random.Random(1)
    frames = [crafted_frame(rng) for _ in range(500)]
    assert all(_crc_ok(f) for f in frames)
    decoded = sum(1 for f in frames if parse_datagram(f)[0])
    assert decoded > 250, decoded  # most decode into a message with random field values
