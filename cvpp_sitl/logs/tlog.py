"""MAVLink telemetry log (.tlog), the format MAVProxy writes and MAVExplorer, UAVLogViewer,
Mission Planner and pymavlink's ``mavutil``/``mavlogdump.py`` read.

The file is a plain sequence of records, each the time as a big-endian unsigned 64-bit count of
microseconds since the Unix epoch, followed by one raw MAVLink frame (v1 or v2, as sent). The
runtime writes every frame it sends and receives, beside the MCAP flight log (same name, suffix
``.tlog``). The time of a record is the Unix time of the run's start (wall clock) plus the
simulated time of the frame, so a log's times are simulated time, as in the MCAP, placed on the
calendar day of the run.

Writes are buffered and handed to the OS when 64 KB accumulate or 100 ms of simulated time
passed since the last hand-off, so a killed process loses at most that (the MCAP's bound). Any
``OSError`` stops the writer with one warning on the ``cvpp_sitl.recorder`` logger and
:attr:`TlogWriter.error` set; the vehicle keeps flying.
"""

from __future__ import annotations

import logging
import os
import struct
from pathlib import Path

__all__ = ["TlogWriter", "tlog_path_for"]

_log = logging.getLogger("cvpp_sitl.recorder")
_STAMP = struct.Struct(">Q")
_FLUSH_BYTES = 64 * 1024
_FLUSH_INTERVAL_US = 100_000


def tlog_path_for(mcap_path: str | os.PathLike) -> Path:
    """The .tlog beside an MCAP log: ``logs/run.mcap`` -> ``logs/run.tlog``."""
    return Path(mcap_path).with_suffix(".tlog")


class TlogWriter:
    """Appends (time, frame) records to a .tlog; see the module docstring."""

    def __init__(self, path: str | os.PathLike, start_unix_us: int) -> None:
        self.path = Path(path)
        self.start_unix_us = int(start_unix_us)
        self.error: str | None = None
        self.frames = 0
        self._buf = bytearray()
        self._flushed_us = 0
        self._fd: int | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # never truncate an existing file (issue 11: logs are never overwritten)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except OSError as exc:
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        self.error = f"cannot write {self.path}: {exc.strerror or exc}"
        _log.warning("telemetry log stopped: %s", self.error)
        self._buf.clear()
        if self._fd is not None:
            try:
                os.close(self._fd)
            except OSError:
                pass
            self._fd = None

    def write(self, now_us: int, frame: bytes) -> None:
        """One frame sent or received at simulated ``now_us``."""
        if self._fd is None:
            return
        self._buf += _STAMP.pack(self.start_unix_us + int(now_us))
        self._buf += frame
        self.frames += 1
        if len(self._buf) >= _FLUSH_BYTES or now_us - self._flushed_us >= _FLUSH_INTERVAL_US:
            self._flushed_us = now_us
            self.flush()

    def flush(self) -> None:
        if self._fd is None or not self._buf:
            return
        data, self._buf = bytes(self._buf), bytearray()
        try:
            while data:
                n = os.write(self._fd, data)
                data = data[n:]
        except OSError as exc:
            self._fail(exc)

    def close(self) -> None:
        self.flush()
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
