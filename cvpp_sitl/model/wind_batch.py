"""Wind for N vehicles at once, each from its own random streams: mean, Gauss-Markov gusts,
Dryden turbulence and 1-cosine gusts.

The processes are :class:`cvpp_sitl.model.disturbance.WindField`'s, per vehicle:

* Gauss-Markov gusts per world axis: gust[k+1] = a·gust[k] + σ·sqrt(1 − a²)·n[k],
  a = exp(−dt/T), stationary with standard deviation σ and correlation time T.
* Dryden turbulence (MIL-F-8785C low altitude, intensity from W20): the same compiled shaping
  filters (:func:`cvpp_sitl.model.disturbance.dryden_kernel`), driven by each vehicle's own
  unit normals. One W20 for the batch (the kernel takes one).
* A 1-cosine gust along each vehicle's mean wind (east without one), peak A, duration T, start
  t0: A/2 (1 − cos(2π (t − t0)/T)) for t0 <= t <= t0 + T (as ``discrete_gust_m_s``).

Vehicle i draws its normals from its own generators alone (``rngs[i]`` for the gusts,
``turbulence_rngs[i]`` for the turbulence), in blocks, so its wind does not depend on which
other vehicles share the batch (a campaign chunk). Pure: randomness comes in as generators,
time advances by :meth:`step`.
"""

from __future__ import annotations

import math

import numpy as np

from .disturbance import dryden_kernel


class BatchWindModel:
    """Wind velocity (N, 3) [m/s], world z-up, sampled once per physics step."""

    def __init__(self, mean_m_s: np.ndarray, gust_std_m_s: np.ndarray,
                 gust_time_constant_s: np.ndarray, dt_s: float,
                 rngs: list[np.random.Generator], block: int = 1000, *,
                 turbulence_w20_m_s: float = 0.0,
                 turbulence_rngs: list[np.random.Generator] | None = None,
                 gust_peak_m_s: np.ndarray | float = 0.0,
                 gust_start_s: np.ndarray | float = 1.0,
                 gust_duration_s: np.ndarray | float = 1.0):
        self.mean_m_s = np.array(mean_m_s, dtype=float).reshape(-1, 3)
        n = self.mean_m_s.shape[0]
        std = np.broadcast_to(np.asarray(gust_std_m_s, dtype=float), (n,))
        tau = np.broadcast_to(np.asarray(gust_time_constant_s, dtype=float), (n,))
        if np.any(std < 0.0) or np.any(~np.isfinite(std)):
            raise ValueError("gust_std_m_s must be finite and >= 0")
        if np.any(tau <= 0.0) or np.any(~np.isfinite(tau)):
            raise ValueError("gust_time_constant_s must be finite and > 0")
        if len(rngs) != n:
            raise ValueError(f"need one generator per vehicle ({n}), got {len(rngs)}")
        self.dt_s = dt_s
        self._a = np.exp(-dt_s / tau)[:, None]
        self._b = (std * np.sqrt(1.0 - np.exp(-dt_s / tau) ** 2))[:, None]
        self._gusty = np.flatnonzero(std > 0.0)
        self._rngs = [rngs[i] for i in self._gusty]
        self.gust_m_s = np.zeros((n, 3))
        self.wind_m_s = self.mean_m_s.copy()
        self._block = block
        self._normals = np.zeros((block, len(self._gusty), 3))
        self._k = block
        # Dryden turbulence
        w20 = float(turbulence_w20_m_s)
        if not (math.isfinite(w20) and w20 >= 0.0):
            raise ValueError(f"turbulence_w20_m_s must be finite and >= 0, got {w20!r}")
        self.turbulence_w20_m_s = w20
        self.turbulence_m_s = np.zeros((n, 3))
        if w20 > 0.0:
            if turbulence_rngs is None or len(turbulence_rngs) != n:
                raise ValueError(f"turbulence needs one generator per vehicle ({n})")
            self._trngs = list(turbulence_rngs)
            self._dryden = np.zeros((n, 5))
            self._tnormals = np.zeros((block, n, 3))
            self._tk = block
        # 1-cosine gusts
        peak = np.broadcast_to(np.asarray(gust_peak_m_s, dtype=float), (n,)).copy()
        start = np.broadcast_to(np.asarray(gust_start_s, dtype=float), (n,)).copy()
        dur = np.broadcast_to(np.asarray(gust_duration_s, dtype=float), (n,)).copy()
        if np.any(~np.isfinite(peak)) or np.any(~np.isfinite(start)) or np.any(start < 0.0):
            raise ValueError("gust_peak_m_s must be finite, gust_start_s finite and >= 0")
        if np.any(~(dur > 0.0)) or np.any(~np.isfinite(dur)):
            raise ValueError("gust_duration_s must be finite and > 0")
        self._peak, self._start, self._dur = peak, start, dur
        self._cosine = bool(np.any(peak != 0.0))
        mh = np.hypot(self.mean_m_s[:, 0], self.mean_m_s[:, 1])
        norm = np.maximum(np.linalg.norm(self.mean_m_s, axis=1, keepdims=True), 1e-12)
        east = np.tile([1.0, 0.0, 0.0], (n, 1))
        self._gust_dir = np.where(mh[:, None] > 1e-6, self.mean_m_s / norm, east)
        self._now_us = 0
        self._dt_us = round(dt_s * 1e6)

    @property
    def gusty(self) -> bool:
        return len(self._gusty) > 0

    @property
    def turbulent(self) -> bool:
        return self.turbulence_w20_m_s > 0.0

    def step(self, pos_enu_m: np.ndarray | None = None,
             vel_enu_m_s: np.ndarray | None = None) -> np.ndarray:
        """Advance one physics step; returns the wind (N, 3) [m/s] (a view, overwritten).

        The turbulence needs the vehicles' positions and velocities (N, 3) (its scales depend on
        the height and the airspeed); without turbulence they may be left out."""
        if self.gusty:
            if self._k >= self._block:
                for j, r in enumerate(self._rngs):
                    self._normals[:, j, :] = r.standard_normal((self._block, 3))
                self._k = 0
            g = self._gusty
            self.gust_m_s[g] = self._a[g] * self.gust_m_s[g] + self._b[g] * self._normals[self._k]
            self._k += 1
        np.add(self.mean_m_s, self.gust_m_s, out=self.wind_m_s)
        if self.turbulent:
            if pos_enu_m is None or vel_enu_m_s is None:
                raise ValueError("turbulence needs the vehicles' positions and velocities")
            if self._tk >= self._block:
                for i, r in enumerate(self._trngs):
                    self._tnormals[:, i, :] = r.standard_normal((self._block, 3))
                self._tk = 0
            dryden_kernel(self._dryden, pos_enu_m, vel_enu_m_s, self.mean_m_s,
                          self.turbulence_w20_m_s, self.dt_s, self._tnormals[self._tk],
                          self.turbulence_m_s)
            self._tk += 1
            self.wind_m_s += self.turbulence_m_s
        if self._cosine:
            t = self._now_us * 1e-6 - self._start
            on = (t >= 0.0) & (t <= self._dur)
            if np.any(on):
                g = np.where(on, 0.5 * self._peak * (1.0 - np.cos(2.0 * math.pi * t / self._dur)),
                             0.0)
                self.wind_m_s += g[:, None] * self._gust_dir
        self._now_us += self._dt_us
        return self.wind_m_s
