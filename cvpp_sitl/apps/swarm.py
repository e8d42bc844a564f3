"""``cvpp-sitl swarm N``: N vehicles in one command, one ``cvpp-sitl run --instance i`` each.

Vehicle i is ``cvpp-sitl run --instance i`` (system id 1 + i; the ground-station link
``udpout:127.0.0.1:14550`` shared by all, so QGroundControl shows every vehicle on its one UDP
link; the API link ``udpout:127.0.0.1:14540+i`` for MAVSDK; its own parameter file and flight
log) with the run options given, its home ``spacing_m`` metres east of the previous one's so
that the vehicles do not start on top of each other. Each vehicle's output is printed with a
``[vehicle i]`` prefix, its start-up banner first (the connection strings).

One process per vehicle, not one loop for all: the loop of one vehicle is single-threaded
Python, so N vehicles in one loop share one core, while N processes use all of them.
``cvpp-sitl bench --only swarm_vehicle_s_per_s`` measures both (README, "Speed").

Stopping: SIGINT, SIGTERM or SIGHUP to the swarm stops every vehicle (one SIGINT each, then
SIGTERM, then SIGKILL to one that has not ended 10 s later, as the test harness does); a
vehicle that ends by itself (``--duration-s``) ends the swarm once all have ended. The vehicles
share the swarm's process group, so a Ctrl-C at the terminal or a kill of the group reaches
them too: a vehicle takes any number of stop signals as one stop (``cvpp-sitl run``). The exit
code is the largest of the vehicles' (128 + N for one killed by signal N).
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence
from typing import TextIO

from cvpp_sitl.model.frames import Home, enu_to_geodetic
from cvpp_sitl.sim.pacing import STOP_SIGNALS

from .process import stop_process

__all__ = ["swarm_homes", "vehicle_command", "run_swarm"]


def swarm_homes(n: int, home: Home, spacing_m: float) -> list[Home]:
    """The homes of N vehicles, ``spacing_m`` apart along east from ``home``."""
    homes = []
    for i in range(n):
        lat, lon, alt = enu_to_geodetic(home, (i * spacing_m, 0.0, 0.0))
        homes.append(Home(lat, lon, home.alt_amsl_m))
    return homes


def vehicle_command(instance: int, home: Home, run_args: Sequence[str]) -> list[str]:
    """The command line of vehicle ``instance``."""
    return [sys.executable, "-m", "cvpp_sitl", "run", "--instance", str(instance),
            "--home", f"{home.lat_deg!r},{home.lon_deg!r},{home.alt_amsl_m!r}", *run_args]


def _pump(index: int, proc: subprocess.Popen, out: TextIO, lock: threading.Lock) -> None:
    # read to the end even once the output is gone (a closed terminal): a vehicle whose pipe
    # filled up would block in a print and never stop
    for line in proc.stdout:
        with lock, contextlib.suppress(OSError, ValueError):
            out.write(f"[vehicle {index}] {line}")
            out.flush()


def run_swarm(n: int, home: Home, spacing_m: float, run_args: Sequence[str],
              out: TextIO = sys.stdout) -> int:
    """Run N vehicles until they end or the swarm is stopped; returns the largest exit code."""
    lock = threading.Lock()
    stop = threading.Event()
    procs: list[subprocess.Popen] = []
    pumps: list[threading.Thread] = []
    old = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in STOP_SIGNALS}
    try:
        with lock:
            out.write(f"cvpp-sitl swarm: {n} vehicles, system ids 1..{n}; QGroundControl "
                      "shows them all on UDP 14550 (unless --link says otherwise)\n")
            out.flush()
        for i, h in enumerate(swarm_homes(n, home, spacing_m)):
            proc = subprocess.Popen(vehicle_command(i, h, run_args), stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True, bufsize=1)
            procs.append(proc)
            t = threading.Thread(target=_pump, args=(i, proc, out, lock), daemon=True)
            t.start()
            pumps.append(t)
        while not stop.is_set() and any(p.poll() is None for p in procs):
            stop.wait(0.2)
    finally:
        # one SIGINT each, to all at once, then wait for each (tests/test_stop_signals.py)
        signalled = []
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                signalled.append(proc)
        for proc in signalled:
            stop_process(proc, sigint_sent=True)
        for t in pumps:
            t.join(timeout=5)
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return max((_exit_status(p.returncode) for p in procs), default=0)


def _exit_status(returncode: int | None) -> int:
    """A vehicle's exit code as a shell reports it: 128 + N for one killed by signal N."""
    if returncode is None:
        return 0
    return 128 - returncode if returncode < 0 else returncode
