"""Shared pieces of the pilot end-to-end tests: the true track, the box a pilot flies, its checks.

A pilot flies a box with the sticks (or with velocity setpoints): East, North, West, South, each
leg at about 2 m/s for ``LEG_S`` of simulated time, stopping in between. The vehicle starts
facing East (ψ = 0), so the pilot's "forward" is East and "right" is South, and with a stuck
propeller they stay so (the pilot frame is fixed on the ground when the fault law takes over).
The checks look at the true track (the plant's state, sampled in the loop's thread by a step
hook) at the simulated times the pilot started and ended each leg.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from cvpp_sitl.model import plant as pl

__all__ = ["TrackProbe", "BOX", "LEG_S", "PAUSE_S", "check_box", "heading", "spin_rad",
           "watch_suspicions"]

LEG_S = 4.0  # simulated seconds per leg
PAUSE_S = 2.0  # stop between legs
# (name, unit direction East, North) of the four legs
BOX = (("east", (1.0, 0.0)), ("north", (0.0, 1.0)), ("west", (-1.0, 0.0)),
       ("south", (0.0, -1.0)))


def heading(state) -> float:
    qw, qx, qy, qz = state[pl.QUAT]
    return math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))


class TrackProbe:
    """The true state every ``sample_us`` of simulated time, from the runtime's thread."""

    def __init__(self, runtime, sample_us: int = 50_000) -> None:
        self.runtime = runtime
        self.sample_us = sample_us
        self.samples: list[tuple[int, np.ndarray]] = []
        self._next = 0
        self._lock = threading.Lock()
        runtime.step_hooks.append(self._hook)

    def _hook(self, rt) -> None:
        v = rt.vehicle
        if v.now_us >= self._next:
            with self._lock:
                self.samples.append((v.now_us, v.plant.state.copy()))
            self._next = v.now_us + self.sample_us

    def latest(self) -> tuple[int, np.ndarray]:
        with self._lock:
            return self.samples[-1] if self.samples else (0, self.runtime.vehicle.plant.state)

    def at(self, t_us: int) -> np.ndarray:
        with self._lock:
            return min(self.samples, key=lambda s: abs(s[0] - t_us))[1]

    def between(self, t0_us: int, t1_us: int) -> list[np.ndarray]:
        with self._lock:
            return [s for t, s in self.samples if t0_us <= t <= t1_us]


def watch_suspicions(runtime) -> list[int]:
    """The simulated times [us] of every "FDI: fault detected" the vehicle says, from now on (a
    list the loop's thread fills): healthy flight must leave it empty (issue 9: false alarms)."""
    times: list[int] = []

    def listen(now_us: int, severity: int, text: str) -> None:
        if text.startswith("FDI: fault detected"):
            times.append(now_us)

    runtime.text_listeners.append(listen)
    return times


def spin_rad(states) -> float:
    """How far the heading turned over the states [rad] (unwrapped)."""
    return float(np.ptp(np.unwrap([heading(s) for s in states])))


def check_box(probe: TrackProbe, legs: list[tuple[str, int, int]], *, min_leg_m: float = 5.0,
              across: float = 0.3, z_band_m: float = 0.6) -> str:
    """Each leg (name, start us, end us) went its way on the ground, the altitude held; returns
    a one-line summary for the test's output."""
    directions = dict(BOX)
    report = []
    z0 = probe.at(legs[0][1])[2]
    for name, t0, t1 in legs:
        d = probe.at(t1)[:2] - probe.at(t0)[:2]
        u = np.array(directions[name])
        along = float(d @ u)
        side = abs(float(d[0] * u[1] - d[1] * u[0]))
        report.append(f"{name} {along:.1f} m (off {side:.1f} m)")
        assert along > min_leg_m, f"{name} leg went {d} (wanted {u}): " + "; ".join(report)
        assert side < across * along, f"{name} leg went {d} (wanted {u}): " + "; ".join(report)
    states = probe.between(legs[0][1], legs[-1][2])
    zs = [s[2] for s in states]
    assert max(abs(z - z0) for z in zs) < z_band_m, f"altitude {min(zs):.2f}..{max(zs):.2f} m"
    return "; ".join(report) + f"; z {min(zs):.2f}..{max(zs):.2f} m"
