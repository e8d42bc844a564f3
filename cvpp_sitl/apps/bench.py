"""Benchmarks: every speed and latency figure the project quotes, measured side by side in one run.

Each measurement is a function returning plain numbers; :func:`run_all` collects them under the
stable keys of docs/design.md's command-line contract, with the machine and options they ran with.
Tests never assert these figures (wall-clock time is not reproducible on a shared VM); the
README quotes them from ``cvpp-sitl bench``.
"""

from __future__ import annotations

import math
import os
import platform
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

from cvpp_sitl import _kernels
from cvpp_sitl.model import plant as pl
from cvpp_sitl.model.params import FaultSpec, SimParams, VehicleParams

# Targets from the issues, printed beside the measurements.
TARGETS = {
    "plant_step_us": ("<=", 12.0),
    "batch_vehicle_s_per_s.1000": (">=", 1500.0),
    "fly_realtime_factor": (">=", 50.0),
    "recorder_us_per_msg": ("<=", 10.0),
    "first_heartbeat_s": ("<=", 1.0),
    "command_ack_p99_ms": ("<=", 10.0),
    "square_speedup20_wall_fraction": ("<=", 1.0 / 15.0),
    "fdi_us_per_vehicle_update.healthy": ("<=", 1.0),  # "well under a microsecond" (issue 9)
    # issue 14
    "run_realtime_factor": (">=", 100.0),
    "ready_heartbeat_s": ("<", 1.0),
    "batch_closed_loop_vehicle_s_per_s.1000": (">=", 10_000.0),
    "run_rss_mb": ("<=", 150.0),
}


def _best_of(repeats: int, fn: Callable[[], float]) -> float:
    """Smallest of ``repeats`` timings: the VM's clock stalls add time, never subtract it."""
    return min(fn() for _ in range(repeats))


def _best_rate(repeats: int, fn: Callable[[], float]) -> float:
    """Largest of ``repeats`` rates (the same reasoning as :func:`_best_of`)."""
    return max(fn() for _ in range(repeats))


def _spinning_state(vehicle: VehicleParams, omega0: float, c: float) -> np.ndarray:
    a = vehicle.weight_n / (2 * vehicle.b1(omega0)) - c
    return pl.initial_state(vehicle, pos_m=(0, 0, 10), pitch_rad=[c, a, c, a],
                            omega0_rad_s=omega0)


def plant_step_us(steps: int = 100_000, repeats: int = 5) -> float:
    """Wall time of one scalar plant step (RK4 at 1 kHz, Python call included) [µs]."""
    vehicle = VehicleParams()
    sim = SimParams(ground_enabled=False)
    p = pl.Plant(vehicle, sim, _spinning_state(vehicle, 707.7, 0.18))
    p.set_fault(FaultSpec(1, 0.18))
    p.command(p.state[pl.PITCH].copy(), 707.7)
    p.step()  # compile / load the cached kernel outside the timing

    def once() -> float:
        t0 = time.perf_counter()
        for _ in range(steps):
            p.step()
        return (time.perf_counter() - t0) / steps * 1e6

    return _best_of(repeats, once)


def batch_vehicle_s_per_s(sizes=(1, 100, 1000), sim_s: float = 0.5, repeats: int = 3) -> dict:
    """Batch throughput: simulated vehicle-seconds per wall second, keyed by N (as str)."""
    vehicle = VehicleParams()
    sim = SimParams(ground_enabled=False)
    s = _spinning_state(vehicle, 707.7, 0.18)
    result = {}
    for n in sizes:
        b = pl.BatchPlant(np.tile(s, (n, 1)), vehicle, sim)
        b.set_fault(FaultSpec(1, 0.18))
        b.inputs[:, pl.U_PITCH_CMD] = s[pl.PITCH]
        b.inputs[:, pl.U_OMEGA0_CMD] = 707.7
        b.step()
        steps = max(round(sim_s / sim.dt_s), 100_000 // n)  # enough work to time small N

        def once(b=b, steps=steps) -> float:
            t0 = time.perf_counter()
            for _ in range(steps):
                b.step()
            return time.perf_counter() - t0

        wall = _best_of(repeats, once)
        result[str(n)] = n * steps * sim.dt_s / wall
    return result


def recorder_us_per_msg() -> float:
    """Flight recorder cost per message, a realistic topic mix, open and close included [µs]."""
    from cvpp_sitl.logs.recorder import bench_recorder

    return _best_of(3, lambda: bench_recorder(n=50_000))


def fly_realtime_factor(recorder: bool = True) -> float:
    """Realtime factor of the headless square mission (experiment 1), recorder on or off."""
    from .flight import square_realtime_factor

    square_realtime_factor(recorder)  # first flight of the process loads numba's cache
    return _best_rate(3, lambda: square_realtime_factor(recorder))


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def heartbeat_after_launch_s(repeats: int = 3) -> dict:
    """Wall time from launching ``cvpp-sitl run`` (a new process) to its first HEARTBEAT [s].

    ``first``: the first HEARTBEAT of any kind (the boot heartbeat, system_status BOOT);
    ``ready``: the first one from the running loop (STANDBY), i.e. when commands are served.
    Medians of ``repeats`` launches; each listens where the vehicle's udpout link points.
    """
    from cvpp_sitl.link.dialect import mavlink as mav
    from cvpp_sitl.link.dialect import parse_datagram

    from .process import stop_process

    first, ready = [], []
    for _ in range(repeats):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("127.0.0.1", 0))
            sock.settimeout(0.05)
            port = sock.getsockname()[1]
            t0 = time.perf_counter()
            proc = subprocess.Popen(
                [sys.executable, "-m", "cvpp_sitl", "run", "--link", f"udpout:127.0.0.1:{port}",
                 "--log", "none", "--params", "none"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            t_first = t_ready = math.inf
            try:
                while t_ready == math.inf and time.perf_counter() - t0 < 60:
                    try:
                        data = sock.recv(65535)
                    except TimeoutError:
                        continue
                    msgs, _ = parse_datagram(data)
                    for m in msgs:
                        if m.get_type() != "HEARTBEAT":
                            continue
                        now = time.perf_counter() - t0
                        t_first = min(t_first, now)
                        if m.system_status != mav.MAV_STATE_BOOT:
                            t_ready = min(t_ready, now)
            finally:
                stop_process(proc)
            first.append(t_first)
            ready.append(t_ready)
    return {"first": statistics.median(first), "ready": statistics.median(ready)}


def command_ack_latency_ms(n: int = 300) -> dict:
    """COMMAND_LONG -> COMMAND_ACK wall latency on loopback at speedup 1 [ms]: p50, p99.

    The vehicle runs as a ``cvpp-sitl run`` subprocess; the client sends one command at a time
    (MAV_CMD_GET_MESSAGE_INTERVAL, answered by the endpoint) and waits for its ACK.
    """
    from cvpp_sitl.link.dialect import Packer, parse_datagram
    from cvpp_sitl.link.dialect import mavlink as mav

    from .process import vehicle_process

    lat = []
    with vehicle_process(["--speedup", "1.0", "--log", "none"]) as vehicle, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(0.5)
        addr = ("127.0.0.1", vehicle.port)
        packer = Packer(255, 190)
        sock.sendto(packer.pack(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)), addr)
        time.sleep(0.5)
        for _ in range(n):
            frame = packer.pack(mav.MAVLink_command_long_message(
                1, 1, mav.MAV_CMD_GET_MESSAGE_INTERVAL, 0, mav.MAVLINK_MSG_ID_ATTITUDE,
                0, 0, 0, 0, 0, 0))
            t0 = time.perf_counter()
            sock.sendto(frame, addr)
            while time.perf_counter() - t0 < 2.0:
                try:
                    data = sock.recv(65535)
                except TimeoutError:
                    continue
                msgs, _ = parse_datagram(data)
                if any(m.get_type() == "COMMAND_ACK" for m in msgs):
                    lat.append((time.perf_counter() - t0) * 1e3)
                    break
            time.sleep(0.005)
    lat.sort()
    lost = n - len(lat)

    def pct(p: float) -> float:
        return lat[min(len(lat) - 1, int(p / 100 * len(lat)))] if lat else math.inf

    return {"p50": pct(50), "p99": pct(99), "n": n, "lost": lost}


def square_speedup20_wall_fraction() -> float:
    """Wall time over simulated time of the 10 m square flown over MAVLink at --speedup 20.

    A pymavlink client uploads missions/square.plan to a ``cvpp-sitl run`` subprocess, arms and
    starts it, and waits for the disarm after landing; simulated time from SYSTEM_TIME's
    time_boot_ms. Target: at most 1/15.
    """
    from pymavlink import mavutil

    from cvpp_sitl.autopilot.mission import load_mission
    from cvpp_sitl.link.dialect import mavlink as mav

    from .flight import SQUARE_PLAN
    from .process import vehicle_process

    mission = load_mission(SQUARE_PLAN)
    with vehicle_process(["--speedup", "20.0", "--log", "none"]) as vehicle:
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{vehicle.port}", source_system=255,
                                         source_component=190)
        for _ in range(100):
            gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
            if gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2):
                break
        wire = mission.to_wire_items()
        gcs.mav.mission_count_send(1, 1, len(wire), 0)
        while True:
            msg = gcs.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"],
                                 blocking=True, timeout=5)
            if msg is None or msg.get_type() == "MISSION_ACK":
                break
            it = wire[msg.seq]
            gcs.mav.send(mav.MAVLink_mission_item_int_message(
                1, 1, it.seq, it.frame, it.command, 0, 1, it.param1, it.param2, it.param3,
                it.param4, round(it.x * 1e7), round(it.y * 1e7), it.z, 0))

        def boot_ms() -> int:
            m = gcs.recv_match(type="SYSTEM_TIME", blocking=True, timeout=5)
            return m.time_boot_ms

        gcs.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        gcs.mav.command_long_send(1, 1, mav.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
        t0_wall, t0_sim = time.perf_counter(), boot_ms()
        armed_seen = False
        while time.perf_counter() - t0_wall < 120:
            hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
            if hb is None or hb.get_srcSystem() != 1:
                continue
            armed = bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            armed_seen |= armed
            if armed_seen and not armed:
                break
        wall, sim_s = time.perf_counter() - t0_wall, (boot_ms() - t0_sim) * 1e-3
    return wall / sim_s if sim_s > 0 else math.inf


# --- onboard fault detection (issue 9) ---------------------------------------------------------

def fdi_us_per_vehicle_update(n: int = 1000, updates: int = 500, repeats: int = 3) -> dict:
    """Wall time of the fault detector per vehicle per control update [µs], N vehicles hovering
    with the 20 dB noise: ``healthy`` (monitoring) and ``suspected`` (the onset regression runs
    too, for every vehicle: the worst case)."""
    from cvpp_sitl.control.fdi import FaultDetector, FdiNoise
    from cvpp_sitl.model.params import NoiseParams
    from cvpp_sitl.model.sensors import NA

    vehicle = VehicleParams()
    noise = NoiseParams(snr_db=20.0)
    w0 = 707.7
    a = vehicle.hover_pitch_rad(w0)
    rng = np.random.default_rng(0)
    est = np.zeros((n, 16))
    est[:, 2], est[:, 6], est[:, 13] = 5.0, 1.0, w0
    act = np.full((n, NA), np.nan)
    act[:, 0] = 4 * (vehicle.k2_torque * w0**2 + vehicle.k3_torque * w0**2 * a * a
                     + vehicle.k4_torque * w0 * a)
    gyro = rng.normal(0.0, 0.02, (updates, n, 3))
    vz = rng.normal(0.0, 0.1, (updates, n))
    out = {}
    for case in ("healthy", "suspected"):
        det = FaultDetector(vehicle, FdiNoise.of(noise), n=n)
        det.seed_servo_model(np.full((n, 4), a))
        det.command(np.full((n, 4), a))

        def once(det=det, case=case) -> float:
            t0 = time.perf_counter()
            for k in range(updates):
                if case == "suspected":
                    det.state["status"] = 1
                det.update(1_000_000 + k * 4000, gyro[k], vz[k], est, act)
            return (time.perf_counter() - t0) / (updates * n) * 1e6

        out[case] = _best_of(repeats, once)
    return out


def batch_onboard_vehicle_s_per_s(n: int = 1000, sim_s: float = 0.5, repeats: int = 2) -> float:
    """Plant, sensors, estimator, controller and fault detector for N vehicles in one batch
    (experiment 2's loop with ``detect``): simulated vehicle-seconds per wall second."""
    from .montecarlo import MonteCarloOptions, SuccessCriterion
    from .montecarlo import run as mc_run

    opt = MonteCarloOptions(trials=n, criterion=SuccessCriterion(settle_s=sim_s))
    mc_run(MonteCarloOptions(trials=2, criterion=SuccessCriterion(settle_s=0.1)),
           knowledge="detect")  # kernels loaded
    return _best_rate(repeats, lambda: n * sim_s / mc_run(opt, knowledge="detect").wall_time_s)


# --- issue 13: many vehicles, one loop or one process each -----------------------------------
def _swarm_runtime(instance: int):
    from cvpp_sitl.sim.runtime import RunConfig, Runtime

    return Runtime(RunConfig(speedup=0.0, links=("udpin:127.0.0.1:0",), sysid=1 + instance))


def _swarm_child(instance: int, sim_s: float, ready, start, results) -> None:
    rt = _swarm_runtime(instance)  # no sockets: the loop's own work only
    end_us = round(sim_s * 1e6)
    ready.put(instance)
    start.wait()
    t0 = time.perf_counter()
    while rt.vehicle.now_us < end_us:
        rt.step()
    results.put(time.perf_counter() - t0)


def swarm_vehicle_s_per_s(n: int = 2, sim_s: float = 20.0) -> dict:
    """N vehicles (idle on the ground, no sockets): simulated vehicle-seconds per wall second
    when one loop steps them all in turn, and when each runs in its own process (as
    ``cvpp-sitl swarm`` does), side by side. Set-up (the H∞ design, compiling) not timed."""
    import multiprocessing as mp

    runtimes = [_swarm_runtime(i) for i in range(n)]
    end_us = round(sim_s * 1e6)
    t0 = time.perf_counter()
    while runtimes[-1].vehicle.now_us < end_us:
        for rt in runtimes:
            rt.step()
    one_loop = n * sim_s / (time.perf_counter() - t0)
    ctx = mp.get_context("fork")
    ready, start, results = ctx.Queue(), ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=_swarm_child, args=(i, sim_s, ready, start, results))
             for i in range(n)]
    for p in procs:
        p.start()
    for _ in procs:  # every child has built its vehicle
        ready.get(timeout=600)
    start.set()
    walls = [results.get(timeout=600) for _ in procs]
    for p in procs:
        p.join()
    return {"n": n, "one_loop": one_loop, "processes": n * sim_s / max(walls)}


# --- issue 14: the full stack as `cvpp-sitl run` runs it ------------------------------------
def _rss_kb(pid: int) -> tuple[int, int]:
    """(VmRSS, VmHWM) of a process [kB], (0, 0) if unreadable (not Linux, already gone)."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            text = f.read()
    except OSError:
        return 0, 0
    fields = dict(line.split(":", 1) for line in text.splitlines() if ":" in line)

    def kb(name: str) -> int:
        return int(fields.get(name, "0 kB").split()[0])

    return kb("VmRSS"), kb("VmHWM")


def run_full_stack(log: bool = True, clients: int = 1, sim_s: float = 60.0,
                   start_s: float = 3.0) -> dict:
    """``cvpp-sitl run --speedup 0`` (a new process) flying the 10 m square (``--mission``,
    ``--auto-start-s 1``) for ``sim_s`` simulated seconds with the MCAP log (and .tlog) on or
    off, while ``clients`` ground stations on loopback UDP heartbeat (20 Hz of wall time) and
    read every datagram the vehicle sends them (its default streams; the first client decodes
    them). Returns ``realtime_factor`` (simulated over wall time between the first SYSTEM_TIME
    after ``start_s`` of simulated time and the last one, from the vehicle's own
    time_boot_ms), ``rss_mb`` (the process's peak resident memory while flying),
    ``log_bytes`` and ``log_mb_per_sim_hour`` (the .mcap file), ``bytes_read`` by the clients.

    The GCS failsafe is off (a wall-clock heartbeat is seconds of simulated time apart at this
    speed); up to 16 clients share one udpin link, so 20 get two.
    """
    import re
    import select as _select
    import tempfile
    import threading

    from cvpp_sitl.link.dialect import Packer, parse_datagram
    from cvpp_sitl.link.dialect import mavlink as mav

    from .flight import SQUARE_PLAN
    from .process import stop_process

    links = max(1, math.ceil(clients / 16))
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "bench.mcap")
        cmd = [sys.executable, "-m", "cvpp_sitl", "run", "--speedup", "0", "--quiet",
               "--log", path if log else "none", "--mission", str(SQUARE_PLAN),
               "--auto-start-s", "1", "--duration-s", repr(float(sim_s)),
               "--param", "FS_GCS_ENABLE=0"]
        for _ in range(links):
            cmd += ["--link", "udpin:127.0.0.1:0"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, bufsize=1)
        ports: list[int] = []
        try:
            for line in proc.stdout:  # the banner names the bound ports
                ports += [int(p) for p in re.findall(r"^  udpin:127\.0\.0\.1:(\d+):", line)]
                if len(ports) == links:
                    break
            if len(ports) < links:
                raise RuntimeError("cvpp-sitl run did not start")
            threading.Thread(target=proc.stdout.read, daemon=True).start()  # drain
            socks = []
            for i in range(clients):
                sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sk.bind(("127.0.0.1", 0))
                sk.setblocking(False)
                socks.append((sk, ("127.0.0.1", ports[i // 16])))
            hb = Packer(255, 190).pack(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
            samples: list[tuple[float, int]] = []  # (wall, time_boot_ms)
            got, rss, hwm = 0, 0, 0
            next_hb = 0.0
            while proc.poll() is None:
                now = time.perf_counter()
                if now >= next_hb:
                    for sk, addr in socks:
                        sk.sendto(hb, addr)
                    next_hb = now + 0.05
                    r, h = _rss_kb(proc.pid)
                    rss, hwm = max(rss, r), max(hwm, h)
                ready, _, _ = _select.select([sk for sk, _ in socks], [], [], 0.05)
                for sk in ready:
                    while True:
                        try:
                            data = sk.recv(65535)
                        except (BlockingIOError, ConnectionRefusedError):
                            break
                        got += len(data)
                        if sk is socks[0][0]:
                            t = time.perf_counter()
                            for m in parse_datagram(data)[0]:
                                if m.get_type() == "SYSTEM_TIME":
                                    samples.append((t, m.time_boot_ms))
            for sk, _ in socks:
                sk.close()
            log_bytes = os.path.getsize(path) if log and os.path.exists(path) else 0
        finally:
            stop_process(proc)
    window = [(t, ms) for t, ms in samples if ms >= start_s * 1000]
    if len(window) < 2 or window[-1][0] <= window[0][0]:
        factor = math.nan
    else:
        factor = (window[-1][1] - window[0][1]) * 1e-3 / (window[-1][0] - window[0][0])
    return {"realtime_factor": factor, "rss_mb": max(rss, hwm) / 1024.0, "log_bytes": log_bytes,
            "log_mb_per_sim_hour": log_bytes / 1e6 * 3600.0 / sim_s, "bytes_read": got,
            "clients": clients, "sim_s": sim_s}


def run_realtime_factor(log: bool = True, repeats: int = 3) -> float:
    """Largest realtime factor of :func:`run_full_stack` with one client over ``repeats``."""
    return _best_rate(repeats, lambda: run_full_stack(log=log)["realtime_factor"])


def run_rss_mb() -> float:
    """Peak resident memory of ``cvpp-sitl run`` flying with the log and one client [MB]."""
    return run_full_stack(log=True)["rss_mb"]


def run_client_scaling(counts=(1, 5, 20)) -> dict:
    """Realtime factor of the full stack with the log on and 1, 5, 20 reading clients."""
    return {str(n): run_full_stack(log=True, clients=n)["realtime_factor"] for n in counts}


def run_log_size_mb_per_hour(sim_s: float = 60.0) -> dict:
    """MCAP log size per hour [MB]: ``flying`` (the square mission, airborne from about 1.3 s
    of the ``sim_s``) and ``simulated`` (the vehicle idle on the ground, no mission), at the
    default full rate."""
    import tempfile

    flying = run_full_stack(log=True, sim_s=sim_s)["log_mb_per_sim_hour"]
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "idle.mcap")
        subprocess.run([sys.executable, "-m", "cvpp_sitl", "run", "--speedup", "0", "--quiet",
                        "--log", path, "--link", "udpin:127.0.0.1:0",
                        "--duration-s", repr(float(sim_s))], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        idle = os.path.getsize(path) / 1e6 * 3600.0 / sim_s
    return {"flying": flying, "simulated": idle}


def batch_closed_loop_vehicle_s_per_s(sizes=(100, 1000), repeats: int = 2,
                                      threads: int | None = None) -> dict:
    """The batch closed loop (``montecarlo``: plant, sensors, estimator, controller and, where
    the montecarlo has it (issue 9), the fault detector of every vehicle, the hover-recovery
    trials of 5 s) in simulated vehicle-seconds per wall second, keyed by N (as str); set-up
    (gains, kernels) not timed. It runs as the montecarlo does, the fused loop of
    :mod:`cvpp_sitl.autopilot.batch_loop`. ``threads``: of that loop ($CVPP_SITL_THREADS for
    the measurement; None = as set, by default every core: see ``batch_loop.threads``)."""
    from .montecarlo import MonteCarloOptions
    from .montecarlo import run as mc_run

    old = os.environ.get("CVPP_SITL_THREADS")
    if threads is not None:
        os.environ["CVPP_SITL_THREADS"] = str(threads)
    try:
        out = {}
        for n in sizes:
            def once(n=n) -> float:
                r = mc_run(MonteCarloOptions(trials=n), knowledge="detect")
                return n * r.sim_time_s / r.wall_time_s

            out[str(n)] = _best_rate(repeats, once)
    finally:
        if threads is not None:
            if old is None:
                os.environ.pop("CVPP_SITL_THREADS", None)
            else:
                os.environ["CVPP_SITL_THREADS"] = old
    return out


#: the figures issue 14 is judged on (``cvpp-sitl bench --judged``)
JUDGED = ("run_realtime_factor", "run_realtime_factor_no_log", "ready_heartbeat_s",
          "batch_closed_loop_vehicle_s_per_s", "run_rss_mb")


def judged_sections() -> list[tuple[str, Callable[[], object]]]:
    """Only what issue 14 is judged on, side by side."""
    return [
        ("run_realtime_factor", run_realtime_factor),
        ("run_realtime_factor_no_log", lambda: run_realtime_factor(log=False)),
        ("heartbeat_after_launch_s", heartbeat_after_launch_s),
        ("batch_closed_loop_vehicle_s_per_s", batch_closed_loop_vehicle_s_per_s),
        ("batch_closed_loop_vehicle_s_per_s_2_threads",
         lambda: batch_closed_loop_vehicle_s_per_s(sizes=(1000,), threads=2)),
        ("batch_closed_loop_vehicle_s_per_s_1_thread",
         lambda: batch_closed_loop_vehicle_s_per_s(sizes=(1000,), threads=1)),
        ("run_rss_mb", run_rss_mb),
    ]


# --- campaign throughput (issue 15) ---------------------------------------------------------

#: The bench campaign: hover recovery, experiment 2's conditions, 16 cells of 50 trials.
BENCH_CAMPAIGN = {
    "campaign": {"name": "bench", "scenario": "hover", "trials_per_cell": 50, "seed": 0,
                 "chunk_trials": 50},
    "factors": {"prop": [1, 2, 3, 4], "c_rad": [0.05, 0.1, 0.15, 0.2],
                "roll0_rad": {"uniform": [-1.57, 1.57]}, "pitch0_rad": {"uniform": [-1.57, 1.57]},
                "snr_db": 20},
    "hover": {"duration_s": 5.0},
}


def _warm_worker(spec, gains) -> None:
    """Load the kernels (numba cache) and run a 1-trial chunk, outside the timing."""
    from .campaign.trials import run_chunk

    run_chunk(spec, [0], gains)


def campaign_throughput(workers=(1, 2)) -> dict:
    """Hover-recovery trials per wall second on a local Dask cluster of 1 and 2 processes.

    800 trials of 5 s (16 cells x 50) per measurement; the cluster's start and each worker's
    first chunk (kernel loading) are outside the timing. ``scaling_efficiency`` is
    rate(2) / (2 rate(1)).
    """
    import logging
    import tempfile

    from distributed import Client, LocalCluster

    from .campaign.runner import Campaign
    from .campaign.spec import parse_spec
    from .campaign.trials import design_gains

    spec = parse_spec(BENCH_CAMPAIGN)
    gains = design_gains(spec)
    rates = {}
    for n in workers:
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address="127.0.0.1:0",
                          silence_logs=logging.ERROR) as cluster, \
                Client(cluster) as client, tempfile.TemporaryDirectory() as tmp:
            client.run(_warm_worker, spec, gains)
            summary = Campaign(spec, tmp).run(client=client, progress=False)
            rates[str(n)] = summary["trials"] / summary["wall_time_s"]
    out = {"trials_per_s": rates}
    if "1" in rates and "2" in rates:
        out["scaling_efficiency"] = rates["2"] / (2.0 * rates["1"])
    return out


def machine() -> dict:
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "numpy": np.__version__,
        "kernels": _kernels.status(),  # built ahead of time, or numba's JIT (issue 14)
    }


def check_targets(report: dict) -> dict:
    """{key: {"value", "target", "met"}} for each figure the issues give a target for."""
    out = {}
    for key, (op, target) in TARGETS.items():
        value = report
        for part in key.split("."):
            value = value.get(part) if isinstance(value, dict) else None
        if value is None:
            continue
        met = {"<=": value <= target, ">=": value >= target, "<": value < target}[op]
        out[key] = {"value": value, "target": f"{op} {target:g}", "met": bool(met)}
    return out


def run_all(sections: list[tuple[str, Callable[[], object]]] | None = None) -> dict:
    """Run every benchmark; returns the report dict (keys per docs/design.md)."""
    sections = sections or default_sections()
    report: dict = {}
    for key, fn in sections:
        report[key] = fn()
    if "heartbeat_after_launch_s" in report:  # the contract's flat keys
        hb = report.pop("heartbeat_after_launch_s")
        report["first_heartbeat_s"], report["ready_heartbeat_s"] = hb["first"], hb["ready"]
    if "command_ack_ms" in report:
        ack = report.pop("command_ack_ms")
        report["command_ack_p50_ms"], report["command_ack_p99_ms"] = ack["p50"], ack["p99"]
        report["command_ack_samples"], report["command_ack_lost"] = ack["n"], ack["lost"]
    if "campaign_throughput" in report:  # issue 15's keys
        ct = report.pop("campaign_throughput")
        report["campaign_trials_per_s"] = ct["trials_per_s"]
        if "scaling_efficiency" in ct:
            report["campaign_scaling_efficiency"] = ct["scaling_efficiency"]
    report["targets"] = check_targets(report)
    report["machine"] = machine()
    return report


def default_sections() -> list[tuple[str, Callable[[], object]]]:
    return [
        ("plant_step_us", plant_step_us),
        ("batch_vehicle_s_per_s", batch_vehicle_s_per_s),
        ("recorder_us_per_msg", recorder_us_per_msg),
        ("fly_realtime_factor", fly_realtime_factor),
        ("fly_realtime_factor_no_recorder", lambda: fly_realtime_factor(recorder=False)),
        ("heartbeat_after_launch_s", heartbeat_after_launch_s),
        ("command_ack_ms", command_ack_latency_ms),
        ("square_speedup20_wall_fraction", square_speedup20_wall_fraction),
        ("fdi_us_per_vehicle_update", fdi_us_per_vehicle_update),
        ("batch_onboard_vehicle_s_per_s", batch_onboard_vehicle_s_per_s),
        ("swarm_vehicle_s_per_s", swarm_vehicle_s_per_s),
        ("campaign_throughput", campaign_throughput),  # issue 15
        # issue 14: the full stack of `run`, the batch closed loop
        ("run_realtime_factor", run_realtime_factor),
        ("run_realtime_factor_no_log", lambda: run_realtime_factor(log=False)),
        ("run_rss_mb", run_rss_mb),
        ("run_realtime_factor_by_clients", run_client_scaling),
        ("run_log_mb_per_hour", run_log_size_mb_per_hour),
        ("batch_closed_loop_vehicle_s_per_s", batch_closed_loop_vehicle_s_per_s),
        ("batch_closed_loop_vehicle_s_per_s_2_threads",
         lambda: batch_closed_loop_vehicle_s_per_s(sizes=(1000,), threads=2)),
        ("batch_closed_loop_vehicle_s_per_s_1_thread",
         lambda: batch_closed_loop_vehicle_s_per_s(sizes=(1000,), threads=1)),
    ]
