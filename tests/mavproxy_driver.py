"""Drive a headless MAVProxy 1.8 through its stdin and watch its stdout (for end-to-end tests).

MAVProxy's ``--daemon`` and ``--non-interactive`` ignore stdin, so this starts a normal
``mavproxy.py --master=URL --source-system=255 --nodtr --no-state`` with stdin and stdout as
pipes: commands are lines written to stdin, and what MAVProxy prints is collected line by line
(prompts such as ``GUIDED> `` stay at the front of the line, so match with ``re.search``).
MAVProxy runs in ``workdir`` with HOME pointing into it, so neither a user's ``~/.mavinit.scr``
nor ``~/.mavproxy`` is read or written and nothing lands in the repository::

    with MavProxy.start("udpout:127.0.0.1:14550", tmp_path) as mp:
        mp.wait_for(r"Received \\d+ parameters", timeout_s=30)
        mp.send("mode GUIDED")
        mp.wait_for(r"Got COMMAND_ACK: DO_SET_MODE: \\w+", timeout_s=10)

Leaving the block closes stdin (MAVProxy stops on EOF), then sends SIGTERM, then SIGKILL, so no
MAVProxy outlives a test.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = ["MavProxy", "find_mavproxy"]


def find_mavproxy() -> str | None:
    """Path of ``mavproxy.py``: beside the running interpreter (a venv), else on PATH."""
    beside = Path(sys.executable).parent / "mavproxy.py"
    if beside.is_file():
        return str(beside)
    return shutil.which("mavproxy.py")


class MavProxy:
    """A running MAVProxy process: ``send`` commands, ``wait_for`` output, ``lines`` so far."""

    def __init__(self, proc: subprocess.Popen, workdir: Path) -> None:
        self.proc = proc
        self.workdir = workdir
        self.lines: list[str] = []  # every stdout/stderr line so far, without the newline
        self.sent: list[str] = []
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._reader = threading.Thread(target=self._read, name="mavproxy-stdout", daemon=True)
        self._reader.start()

    @classmethod
    def start(
        cls,
        master: str,
        workdir: os.PathLike,
        *,
        extra: Sequence[str] = (),
        executable: str | None = None,
    ) -> MavProxy:
        """Start MAVProxy on ``master`` (a pymavlink URL) in ``workdir`` (created if missing).

        The process runs with cwd ``workdir/run`` and HOME ``workdir/home``. RuntimeError if
        ``mavproxy.py`` cannot be found.
        """
        exe = executable or find_mavproxy()
        if exe is None:
            raise RuntimeError("mavproxy.py is not installed")
        workdir = Path(workdir)
        (workdir / "run").mkdir(parents=True, exist_ok=True)
        (workdir / "home").mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, HOME=str(workdir / "home"), PYTHONUNBUFFERED="1")
        env.pop("DISPLAY", None)  # never open a window, whatever the modules think
        cmd = [exe, f"--master={master}", "--source-system=255", "--nodtr", "--no-state", *extra]
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            cwd=workdir / "run",
            env=env,
        )
        return cls(proc, workdir)

    def __enter__(self) -> MavProxy:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._lock:
                self.lines.append(line.rstrip("\n"))

    def elapsed_s(self) -> float:
        """Wall time since start (for messages only, never for assertions)."""
        return time.monotonic() - self._t0

    def send(self, command: str) -> None:
        """Write one command line to MAVProxy's stdin."""
        assert self.proc.stdin is not None
        self.sent.append(command)
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def snapshot(self) -> list[str]:
        """A copy of the output lines so far."""
        with self._lock:
            return list(self.lines)

    def matches(self, pattern: str, start: int = 0) -> list[re.Match]:
        """Every match of ``pattern`` in the output lines from index ``start`` on."""
        rx = re.compile(pattern)
        return [m for line in self.snapshot()[start:] if (m := rx.search(line))]

    def wait_for(self, pattern: str, timeout_s: float, start: int = 0) -> re.Match:
        """Wait for a line (from index ``start`` on) matching ``pattern``; its match.

        AssertionError with the tail of the output after ``timeout_s`` of wall time, or if
        MAVProxy exits first.
        """
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        seen = start
        while True:
            lines = self.snapshot()
            for line in lines[seen:]:
                m = rx.search(line)
                if m:
                    return m
            seen = max(seen, len(lines))
            if time.monotonic() >= deadline or self.proc.poll() is not None:
                break
            time.sleep(0.02)
        state = "exited" if self.proc.poll() is not None else "still running"
        raise AssertionError(
            f"MAVProxy ({state}) printed no line matching {pattern!r} within "
            f"{timeout_s:g} s; last output:\n" + self.tail()
        )

    def tail(self, n: int = 40) -> str:
        return "\n".join(self.snapshot()[-n:])

    def stop(self, grace_s: float = 5.0) -> int:
        """Close stdin (MAVProxy stops on EOF), then SIGTERM, then SIGKILL; the exit code."""
        proc = self.proc
        try:
            if proc.stdin is not None and not proc.stdin.closed:
                proc.stdin.close()
        except OSError:
            pass  # already gone: the pipe is broken
        for action in (None, proc.terminate, proc.kill):
            if proc.poll() is not None:
                break
            if action is not None:
                action()
            try:
                proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                continue
        code = proc.wait()
        self._reader.join(timeout=grace_s)
        return code
