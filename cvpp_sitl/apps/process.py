"""A ``cvpp-sitl run`` vehicle as a subprocess on a free loopback port: start, find, stop.

Used by ``bench`` (what a user launches is what it measures) and by the test harness
(:func:`cvpp_sitl.testing.sitl` with ``subprocess_mode=True``). The vehicle listens on
``udpin:127.0.0.1:0``; its start-up banner names the port the kernel gave it. Stopping sends
SIGINT, then SIGTERM, then SIGKILL, so a caller never leaves a process behind.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field


@dataclass
class VehicleProcess:
    """A running ``cvpp-sitl run`` subprocess and the loopback port it listens on."""

    port: int
    process: subprocess.Popen
    output: list[str] = field(default_factory=list)  # its stdout lines so far


@contextlib.contextmanager
def vehicle_process(args: Sequence[str], startup_timeout_s: float = 30.0
                    ) -> Iterator[VehicleProcess]:
    """Run ``python -m cvpp_sitl run ARGS --link udpin:127.0.0.1:0`` for the ``with`` block.

    ``args`` must not name links of their own. Raises RuntimeError (with the process's output)
    if the banner with the port does not appear within ``startup_timeout_s`` of wall time.
    """
    cmd = [sys.executable, "-m", "cvpp_sitl", "run", "--link", "udpin:127.0.0.1:0", *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            bufsize=1, cwd=os.getcwd())
    lines: list[str] = []
    port_box: list[int] = []
    ready = threading.Event()

    def reader() -> None:
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))
            m = re.search(r"udpin:127\.0\.0\.1:(\d+)", line)
            if m and not port_box:
                port_box.append(int(m.group(1)))
                ready.set()
        ready.set()

    threading.Thread(target=reader, daemon=True).start()
    try:
        if not ready.wait(startup_timeout_s) or not port_box:
            raise RuntimeError("cvpp-sitl run did not start:\n" + "\n".join(lines))
        yield VehicleProcess(port_box[0], proc, lines)
    finally:
        stop_process(proc)


def stop_process(proc: subprocess.Popen, grace_s: float = 10.0, *,
                 sigint_sent: bool = False) -> int:
    """Stop a vehicle subprocess: SIGINT, then SIGTERM, then SIGKILL, each after ``grace_s``
    without an exit; returns its exit code. ``sigint_sent``: the caller has sent the SIGINT
    already (to many processes at once), only the wait and the escalation remain."""
    signals = [signal.SIGINT, signal.SIGTERM, signal.SIGKILL]
    if sigint_sent:
        signals.pop(0)
        _exited_within(proc, grace_s)
    for sig in signals:
        if proc.poll() is not None:
            break
        proc.send_signal(sig)
        _exited_within(proc, grace_s)
    return proc.wait()


def _exited_within(proc: subprocess.Popen, timeout_s: float) -> bool:
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return False
    return True
