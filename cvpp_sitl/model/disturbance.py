"""Disturbances for the plant: mean wind with Gauss-Markov gusts, and scheduled force/torque kicks.

Pure: randomness comes in as a ``numpy.random.Generator``, time as ``now_us``. Wind is a world
(z-up) velocity; the plant's quadratic drag acts on the air-relative velocity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .params import WindParams


class WindModel:
    """Mean wind plus a first-order Gauss-Markov gust per axis, sampled once per physics step.

    gust[k+1] = a·gust[k] + σ·sqrt(1 − a²)·n[k], a = exp(−dt/T): a stationary process with
    standard deviation σ (``gust_std_m_s``) and correlation time T (``gust_time_constant_s``).
    """

    def __init__(self, params: WindParams, dt_s: float):
        self.params = params
        self.mean_m_s = np.array([params.mean_east_m_s, params.mean_north_m_s, params.mean_up_m_s])
        self._a = math.exp(-dt_s / params.gust_time_constant_s)
        self._b = params.gust_std_m_s * math.sqrt(1.0 - self._a**2)
        self.gust_m_s = np.zeros(3)

    def step(self, rng: np.random.Generator) -> np.ndarray:
        """Advance one step; returns the wind velocity (3,) [m/s], world frame."""
        if self._b > 0.0:
            self.gust_m_s = self._a * self.gust_m_s + self._b * rng.standard_normal(3)
        return self.mean_m_s + self.gust_m_s


@dataclass(frozen=True)
class Kick:
    """A rectangular pulse: force (world, N), torque (body, N·m), over [start, start+duration)."""

    start_us: int
    duration_us: int
    force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_n_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.duration_us <= 0:
            raise ValueError(f"kick duration must be > 0 us, got {self.duration_us}")
        if not all(math.isfinite(v) for v in (*self.force_n, *self.torque_n_m)):
            raise ValueError("kick force and torque must be finite")

    def active(self, now_us: int) -> bool:
        return self.start_us <= now_us < self.start_us + self.duration_us


def kicks_at(kicks: list[Kick], now_us: int) -> tuple[np.ndarray, np.ndarray]:
    """Sum of the kicks active at ``now_us``: (force world (3,), torque body (3,))."""
    force = np.zeros(3)
    torque = np.zeros(3)
    for kick in kicks:
        if kick.active(now_us):
            force += kick.force_n
            torque += kick.torque_n_m
    return force, torque
