"""Pacing of simulated time against a monotonic wall clock, with absolute deadlines.

Simulated time ``sim_us`` is due at wall time ``t0 + sim_us / (1e6 · speedup)``. Deadlines are
absolute, so a late step does not push every later one back (no drift); a step that finishes
after its deadline by more than ``overrun_tolerance_s`` counts as an overrun. After a stall longer
than ``reanchor_after_s`` (a suspended process, a VM clock stall) the schedule is re-anchored
instead of racing to catch up. ``speedup = 0`` means as fast as possible: never wait.

The clock and the wait are arguments, so tests can drive a Pacer with a fake clock. However
far the deadline (a tiny speedup), the waiter is never asked to wait longer than
``MAX_WAIT_S`` at a time, and a ``stop`` predicate ends the wait: the loop keeps serving its
links, heartbeating and answering Ctrl-C. :data:`STOP_SIGNALS` are what end a paced loop
(the vehicle's, a replay's) cleanly.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from dataclasses import dataclass

#: The longest single wait handed to the waiter [s]: well under the 1 s wall-clock heartbeat.
MAX_WAIT_S = 0.25
#: what stops a vehicle or a replay cleanly: Ctrl-C, kill, the terminal closed
STOP_SIGNALS = tuple(s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None))
                     if s is not None)  # (no SIGHUP on Windows)


@dataclass
class PacingStats:
    overruns: int = 0  # steps that ended later than their deadline + tolerance
    reanchors: int = 0  # stalls after which the schedule was moved
    max_lag_s: float = 0.0  # worst lateness seen [s]


class Pacer:
    def __init__(
        self,
        speedup: float,
        clock: Callable[[], float] = time.monotonic,
        overrun_tolerance_s: float = 0.005,
        reanchor_after_s: float = 0.5,
    ):
        if not (speedup >= 0.0 and speedup < float("inf")):
            raise ValueError(f"speedup must be a finite number >= 0 (0 = as fast as possible), "
                             f"got {speedup!r}")
        self.speedup = speedup
        self.clock = clock
        self.overrun_tolerance_s = overrun_tolerance_s
        self.reanchor_after_s = reanchor_after_s
        self.stats = PacingStats()
        self._t0 = clock()
        self._sim0_us = 0

    def start(self, sim_us: int) -> None:
        """Anchor: ``sim_us`` is due now."""
        self._t0 = self.clock()
        self._sim0_us = sim_us

    def deadline(self, sim_us: int) -> float:
        """Wall time at which ``sim_us`` is due (monotonic clock seconds)."""
        return self._t0 + (sim_us - self._sim0_us) * 1e-6 / self.speedup

    def wait(self, sim_us: int, waiter: Callable[[float], None],
             stop: Callable[[], bool] = lambda: False) -> None:
        """Return once ``sim_us`` is due (or ``stop()`` is true), calling ``waiter(timeout_s)``
        to spend the time, at most ``MAX_WAIT_S`` per call.

        ``waiter`` may return early (a socket became readable); it is then called again with
        the remaining time, so the caller can serve the network while waiting.
        """
        if self.speedup == 0.0:
            return
        due = self.deadline(sim_us)
        now = self.clock()
        lag = now - due
        if lag > 0.0:
            self.stats.max_lag_s = max(self.stats.max_lag_s, lag)
            if lag > self.overrun_tolerance_s:
                self.stats.overruns += 1
            if lag > self.reanchor_after_s:
                self.stats.reanchors += 1
                self.start(sim_us)
            return
        while now < due and not stop():
            waiter(min(due - now, MAX_WAIT_S))
            now = self.clock()
