"""Mean wind plus Gauss-Markov gusts for N vehicles at once, each from its own random stream.

The process is the scalar :class:`cvpp_sitl.model.disturbance.WindModel`'s, per vehicle and per
world axis: gust[k+1] = a·gust[k] + σ·sqrt(1 − a²)·n[k], a = exp(−dt/T), stationary with standard
deviation σ and correlation time T. Vehicle i draws its normals from ``rngs[i]`` alone, in blocks,
so its wind does not depend on which other vehicles share the batch (a campaign chunk). Pure:
randomness comes in as generators, time advances by :meth:`step`.
"""

from __future__ import annotations

import numpy as np


class BatchWindModel:
    """Wind velocity (N, 3) [m/s], world z-up, sampled once per physics step."""

    def __init__(self, mean_m_s: np.ndarray, gust_std_m_s: np.ndarray,
                 gust_time_constant_s: np.ndarray, dt_s: float,
                 rngs: list[np.random.Generator], block: int = 1000):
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
        self._a = np.exp(-dt_s / tau)[:, None]
        self._b = (std * np.sqrt(1.0 - np.exp(-dt_s / tau) ** 2))[:, None]
        self._gusty = np.flatnonzero(std > 0.0)
        self._rngs = [rngs[i] for i in self._gusty]
        self.gust_m_s = np.zeros((n, 3))
        self.wind_m_s = self.mean_m_s.copy()
        self._block = block
        self._normals = np.zeros((block, len(self._gusty), 3))
        self._k = block

    @property
    def gusty(self) -> bool:
        return len(self._gusty) > 0

    def step(self) -> np.ndarray:
        """Advance one physics step; returns the wind (N, 3) [m/s] (a view, overwritten)."""
        if self.gusty:
            if self._k >= self._block:
                for j, r in enumerate(self._rngs):
                    self._normals[:, j, :] = r.standard_normal((self._block, 3))
                self._k = 0
            g = self._gusty
            self.gust_m_s[g] = self._a[g] * self.gust_m_s[g] + self._b[g] * self._normals[self._k]
            self._k += 1
            np.add(self.mean_m_s, self.gust_m_s, out=self.wind_m_s)
        return self.wind_m_s
