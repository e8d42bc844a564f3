"""Where the time of ``cvpp-sitl run`` goes: CPU time per simulated millisecond, and a profile.

Builds the vehicle exactly as ``cvpp-sitl run`` does (the CLI's own parser and build_runtime)
with the 10 m square preloaded and started at 1 s, then steps the loop as fast as possible for
``--sim-s`` simulated seconds (no pacing waits) and prints the process CPU time per simulated
millisecond (time.process_time: less disturbed by other processes' load than wall time).

    .venv/bin/python scripts/profile_run.py                # log on (MCAP + .tlog)
    .venv/bin/python scripts/profile_run.py --log none     # no log
    .venv/bin/python scripts/profile_run.py --profile out.prof   # cProfile of the timed part
    .venv/bin/python scripts/profile_run.py --client        # a client asks for the streams
    valgrind --tool=callgrind --instr-atstart=no .venv/bin/python scripts/profile_run.py \
        --callgrind --sim-s 2     # instructions of the timed loop only (repeatable under load)

The client (``--client``) is a socket in this process that sends a GCS heartbeat once per
simulated second and reads every datagram (no decoding): the vehicle then sends its default
streams to it, as to a ground station.
"""

from __future__ import annotations

import argparse
import gc
import socket
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-s", type=float, default=30.0)
    ap.add_argument("--log", default=None, help="'none', or a path (default: a temporary file)")
    ap.add_argument("--profile", default=None, help="write a cProfile of the timed loop here")
    ap.add_argument("--client", action="store_true", help="a socket client reading the streams")
    ap.add_argument("--breakdown", action="store_true",
                    help="print the share of the loop's time per part (from a cProfile; the "
                         "profiler's own overhead inflates the many small calls)")
    ap.add_argument("--callgrind", action="store_true",
                    help="instrument only the timed loop (run under valgrind --tool=callgrind "
                         "--instr-atstart=no); needs gcc and valgrind's callgrind.h")
    ap.add_argument("--warm-s", type=float, default=2.0, help="simulated seconds before timing")
    opt = ap.parse_args()

    from cvpp_sitl.cli import build_parser
    from cvpp_sitl.cli.run import build_runtime

    tmp = tempfile.TemporaryDirectory()
    log = opt.log or str(Path(tmp.name) / "profile.mcap")
    argv = ["run", "--speedup", "0", "--link", "udpin:127.0.0.1:0", "--log", log,
            "--mission", str(ROOT / "missions" / "square.plan"), "--auto-start-s", "1", "--quiet"]
    args = build_parser(only="run").parse_args(argv)
    t0 = time.perf_counter()
    rt = build_runtime(args)
    rt.open()
    build_s = time.perf_counter() - t0
    if opt.callgrind:
        # Under valgrind the loop runs ~50x slower than natively, below real time: the runtime
        # would then send a HEARTBEAT per wall second and the transport expire the client
        # after 60 wall seconds of silence, and how many of each would depend on the machine's
        # load. A clock that follows simulated time at 30x (what the loop runs at natively)
        # keeps the instruction count the native loop's, and the same from run to run.
        def clock() -> float:
            return rt.vehicle.now_us * 1e-6 / 30.0

        rt.clock = clock
        if rt.transport is not None:
            rt.transport.clock = clock
    client = None
    if opt.client:
        from cvpp_sitl.link.dialect import Packer
        from cvpp_sitl.link.dialect import mavlink as mav

        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.bind(("127.0.0.1", 0))
        client.setblocking(False)
        port = int(rt.bound_links()[0].rsplit(":", 1)[1])
        hb = Packer(255, 190).pack(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))

    def run_until(end_us: int) -> int:
        got = 0
        next_hb = rt.vehicle.now_us
        while rt.vehicle.now_us < end_us:
            if client is not None:
                if rt.vehicle.now_us >= next_hb:
                    client.sendto(hb, ("127.0.0.1", port))
                    next_hb += 1_000_000
                while True:
                    try:
                        got += len(client.recv(65535))
                    except BlockingIOError:
                        break
            rt.step()
        return got

    run_until(round(opt.warm_s * 1e6))
    gc.collect()  # start-up's garbage (numba's compilations) is not the loop's to collect
    start_us = rt.vehicle.now_us
    end_us = start_us + round(opt.sim_s * 1e6)
    prof = None
    if opt.profile or opt.breakdown:
        import cProfile

        prof = cProfile.Profile()
        prof.enable()
    grind = _callgrind_switch() if opt.callgrind else None
    if grind is not None:
        grind.start()
    c0, w0 = time.process_time(), time.perf_counter()
    got = run_until(end_us)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    if grind is not None:
        grind.stop()
    if prof is not None:
        prof.disable()
        if opt.profile:
            prof.dump_stats(opt.profile)
        if opt.breakdown:
            _breakdown(prof)
    rt.close()
    sim_ms = (rt.vehicle.now_us - start_us) / 1000
    print(f"build {build_s:.2f} s wall; {sim_ms / 1000:.1f} s simulated: "
          f"{cpu / sim_ms * 1e6:.2f} us CPU per simulated ms (x{sim_ms / 1000 / cpu:.1f} "
          f"realtime on CPU time; wall x{sim_ms / 1000 / wall:.1f})"
          + (f"; client read {got / 1e6:.2f} MB" if client is not None else ""))
    if log != "none" and Path(log).exists():
        print(f"log {Path(log).stat().st_size / 1e6:.1f} MB")
    tmp.cleanup()
    return 0


#: (label, (file suffix, function name)) of the parts of one loop iteration, inclusive times
PARTS = (
    ("the loop (Runtime.step)", ("sim/runtime.py", "step")),
    ("  vehicle control period (SimVehicle.control_step)", ("autopilot/vehicle.py",
                                                           "control_step")),
    ("    sensors sampled + estimator (EKF)", ("autopilot/vehicle.py", "_estimate")),
    ("    fault detector + its /fdi/residual row", ("autopilot/vehicle.py", "_fdi_step")),
    ("    physics steps, IMU, /plant/state rows", ("autopilot/vehicle.py", "_physics")),
    ("    control-rate log topics", ("autopilot/vehicle.py", "_record_control")),
    ("    commander and mission (reference rate)", ("autopilot/commander.py", "update")),
    ("    battery (reference rate)", ("autopilot/vehicle.py", "_battery_step")),
    ("    controller", ("control/controller.py", "update")),
    ("  telemetry snapshot (SimVehicle.snapshot)", ("autopilot/vehicle.py", "snapshot")),
    ("  telemetry streams (MavlinkEndpoint.poll)", ("link/endpoint.py", "poll")),
    ("    MAVLink to the log (bytes)", ("logs/recorder.py", "write_raw_mavlink")),
    ("  network receive", ("sim/runtime.py", "_serve_network")),
    ("recorder: chunk flush (compress, index, write)", ("logs/recorder.py", "flush_chunk")),
    ("recorder: every CDR/JSON write", ("logs/recorder.py", "write")),
    ("recorder: the period's /plant/state records, packed by the kernel",
     ("logs/recorder.py", "write_records")),
    ("recorder: /plant/state rows at once (with wind: step by step)",
     ("logs/recorder.py", "write_rows")),
)


def _breakdown(prof) -> None:
    import pstats

    stats = pstats.Stats(prof).stats
    total = sum(tt for (_, _, tt, _, _) in stats.values())

    def inclusive(suffix: str, name: str) -> float:
        return sum(ct for (f, _, fn), (_, _, _, ct, _) in stats.items()
                   if fn == name and f.endswith(suffix))

    print(f"share of the profiled loop ({total:.2f} s of profiled CPU time):")
    for label, (suffix, name) in PARTS:
        print(f"  {100 * inclusive(suffix, name) / total:5.1f} %  {label}")


_CALLGRIND_C = r"""
#include <valgrind/callgrind.h>
void start(void) { CALLGRIND_START_INSTRUMENTATION; CALLGRIND_ZERO_STATS; }
void stop(void) { CALLGRIND_DUMP_STATS_AT("timed loop"); CALLGRIND_STOP_INSTRUMENTATION; }
"""


def _callgrind_switch():
    """start()/stop() of callgrind's instrumentation from Python (a tiny C library, built now)."""
    import ctypes
    import subprocess

    d = Path(tempfile.mkdtemp())
    (d / "cg.c").write_text(_CALLGRIND_C)
    subprocess.run(["gcc", "-shared", "-fPIC", "-O1", "-o", str(d / "cg.so"), str(d / "cg.c")],
                   check=True)
    return ctypes.CDLL(str(d / "cg.so"))


if __name__ == "__main__":
    sys.exit(main())
