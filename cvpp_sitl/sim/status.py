"""The live one-line status of ``cvpp-sitl run`` and its STATUSTEXT lines (what the terminal shows).

:class:`StatusLine` samples a running :class:`~cvpp_sitl.sim.runtime.Runtime` from a step hook
(the loop's thread) and, about once a second of wall time, gives the line::

    t 12.3 s  x19.8  GUIDED armed  alt 5.0 m  fault P1 stuck 0.180 rad (fault law)
    fdi isolated  r -0.24 / r* -0.24 rad/s  clients 2                     (one line)

simulated time, realtime factor over the last second, mode, armed, altitude above home, the
fault the onboard controller knows and the onboard fault detector's state (healthy, suspected,
isolated; off when the fault is given, ``FDI_MODE`` oracle), the measured yaw
rate against the predicted r*, and the ground stations heard in the last 5 s (of wall time,
scaled to simulated time by the speedup). :func:`format_text` gives the line of one STATUSTEXT
as it is sent. Writing them is the caller's (``cli/run.py``): on a terminal the status line is
rewritten in place, in a pipe it is printed every ``pipe_interval_s``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from cvpp_sitl.autopilot.vocabulary import Severity

__all__ = ["StatusLine", "format_text"]

_CLIENT_WINDOW_S = 5.0


def format_text(now_us: int, severity: int, text: str) -> str:
    """One STATUSTEXT as a terminal line: ``[   12.345 s] WARNING  text``."""
    try:
        name = Severity(severity).name
    except ValueError:
        name = str(severity)
    return f"[{now_us * 1e-6:9.3f} s] {name:<9} {text}"


class StatusLine:
    """Samples a runtime and builds its status line about every ``interval_s`` of wall time."""

    def __init__(self, interval_s: float = 1.0, clock: Callable[[], float] = time.monotonic):
        self.interval_s = interval_s
        self.clock = clock
        self._last_wall: float | None = None
        self._last_sim_us = 0
        self.text = ""

    def sample(self, runtime) -> str | None:
        """The new line when one is due (call once per control period), else None."""
        now = self.clock()
        sim_us = runtime.vehicle.now_us
        if self._last_wall is None:
            self._last_wall, self._last_sim_us = now, sim_us
            return None
        wall = now - self._last_wall
        if wall < self.interval_s:
            return None
        factor = (sim_us - self._last_sim_us) * 1e-6 / wall if wall > 0 else math.inf
        self._last_wall, self._last_sim_us = now, sim_us
        self.text = self.describe(runtime, factor)
        return self.text

    @staticmethod
    def describe(runtime, factor: float) -> str:
        v = runtime.vehicle
        c = v.commander
        s = v.plant.state
        fault = v.ctl.fault  # what the onboard controller knows
        if fault is None:
            fault_text = "fault none"
        else:
            fault_text = f"fault P{fault.prop} stuck {fault.angle_rad:.3f} rad (fault law)"
        fdi_text = f"fdi {v.fdi_state.name.lower()}"
        r_est = float(v.est.est[0, 12])  # estimated yaw rate [rad/s]
        r_star = v.fault_facts()["r_star_rad_s"]
        r_text = (f"r {r_est:+.2f} / r* {r_star:+.2f} rad/s" if math.isfinite(r_star)
                  else f"r {r_est:+.2f} / r* none rad/s")
        speedup = runtime.pacer.speedup or max(factor, 1.0)
        window_us = _CLIENT_WINDOW_S * 1e6 * max(1.0, speedup)
        clients = sum(1 for t in runtime.endpoint.gcs_heartbeats.values()
                      if v.now_us - t <= window_us)
        return (f"t {v.now_us * 1e-6:7.1f} s  x{factor:5.1f}  {c.mode.name} "
                f"{'armed' if c.armed else 'disarmed'}  alt {float(s[2]):6.1f} m  {fault_text}"
                f"  {fdi_text}  {r_text}  clients {clients}")
