"""Disturbances for the plant: wind (mean, Dryden turbulence, gusts) and force/torque kicks.

Pure: randomness comes in as a ``numpy.random.Generator``, time as ``now_us``. Wind is a world
(z-up) velocity; the plant's quadratic drag acts on the air-relative velocity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cvpp_sitl._kernels import njit

from .params import WindParams

FT = 0.3048  # m per ft


@njit(cache=True)
def dryden_kernel(state, pos, vel, mean, w20, dt, noise, out):
    """Advance the Dryden turbulence of N vehicles one step; writes the gust velocity (N, 3).

    MIL-F-8785C low-altitude model (10 ft <= h <= 1000 ft; h clamped there): with h in ft,
    L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2, σ_w = 0.1 W20,
    σ_u = σ_v = σ_w / (0.177 + 0.000823 h)^0.4; the spectra as shaping filters in time with
    τ = L/V (Taylor's frozen turbulence, V the airspeed against the mean wind, at least 1 m/s):
    u = σ_u √(2τ) / (1 + τ s), v and w = σ √τ (1 + √3 τ s) / (1 + τ s)², each of variance σ².
    u is along the mean wind (world x without wind), v across it, w up; ``mean`` (N, 3) the mean
    wind of each vehicle. ``state`` (N, 5):
    u, then (x1, x2) of v and of w; ``noise`` (N, 3) unit normals.
    """
    sigma_w = 0.1 * w20
    sq = math.sqrt(dt)
    for n in range(pos.shape[0]):
        mx, my = mean[n, 0], mean[n, 1]
        mh = math.sqrt(mx * mx + my * my)
        cx, cy = (mx / mh, my / mh) if mh > 1e-6 else (1.0, 0.0)
        h = pos[n, 2] / FT
        h = 10.0 if h < 10.0 else (1000.0 if h > 1000.0 else h)
        k = 0.177 + 0.000823 * h
        lw = h * FT
        lu = h / k**1.2 * FT
        su = sigma_w / k**0.4
        ax = vel[n, 0] - mean[n, 0]
        ay = vel[n, 1] - mean[n, 1]
        az = vel[n, 2] - mean[n, 2]
        v_air = max(math.sqrt(ax * ax + ay * ay + az * az), 1.0)
        s = state[n]
        # u: first order, exact
        tu = lu / v_air
        a = math.exp(-dt / tu)
        s[0] = a * s[0] + su * math.sqrt(1.0 - a * a) * noise[n, 0]
        # v and w: (1 + √3 τ s)/(1 + τ s)² driven by unit white noise, Euler-Maruyama
        vals = (0.0, 0.0)
        for c in range(2):
            tau = lu / v_air if c == 0 else lw / v_air
            sig = su if c == 0 else sigma_w
            i = 1 + 2 * c
            inv = 1.0 / tau
            x1 = s[i]
            x2 = s[i + 1]
            x2 += (-inv * inv * x1 - 2.0 * inv * x2) * dt + sq * noise[n, 1 + c]
            x1 += x2 * dt
            s[i] = x1
            s[i + 1] = x2
            y = sig * math.sqrt(tau) / (tau * tau) * (x1 + math.sqrt(3.0) * tau * x2)
            vals = (y, vals[1]) if c == 0 else (vals[0], y)
        out[n, 0] = cx * s[0] - cy * vals[0]
        out[n, 1] = cy * s[0] + cx * vals[0]
        out[n, 2] = vals[1]


def discrete_gust_m_s(params: WindParams, now_us: int) -> float:
    """The 1-cosine gust speed at ``now_us`` (MIL-F-8785C's discrete gust shape, in time):
    A/2 (1 − cos(2π t/T)) over each gust's duration T, 0 between gusts."""
    amp = params.discrete_gust_m_s
    if amp == 0.0:
        return 0.0
    t = now_us * 1e-6 - params.discrete_gust_start_s
    if t < 0.0:
        return 0.0
    if params.discrete_gust_period_s > 0.0:
        t %= params.discrete_gust_period_s
    dur = params.discrete_gust_s
    if t > dur:
        return 0.0
    return 0.5 * amp * (1.0 - math.cos(2.0 * math.pi * t / dur))


class WindField:
    """The wind at N vehicles, sampled once per physics step (see :class:`WindParams`):
    mean + Dryden turbulence + discrete gusts + Gauss-Markov gusts, world ENU [m/s].

    Gauss-Markov gusts: gust[k+1] = a·gust[k] + σ·sqrt(1 − a²)·n[k], a = exp(−dt/T), a stationary
    process with standard deviation σ (``gust_std_m_s``) and correlation time T.
    """

    def __init__(self, params: WindParams, dt_s: float, n: int = 1):
        self.params = params
        self.n = n
        self.dt_s = dt_s
        self.mean_m_s = np.tile(np.array(params.mean_enu_m_s, dtype=float), (n, 1))  # (N, 3)
        self._a = math.exp(-dt_s / params.gust_time_constant_s)
        self._b = params.gust_std_m_s * math.sqrt(1.0 - self._a**2)
        self.gust_m_s = np.zeros((n, 3))
        self.turbulence_m_s = np.zeros((n, 3))
        self._dryden = np.zeros((n, 5))
        self._noise = np.zeros((n, 3))
        mean = np.array(params.mean_enu_m_s, dtype=float)
        self._gust_dir = (mean / np.linalg.norm(mean) if math.hypot(*mean[:2]) > 1e-6
                          else np.array([1.0, 0.0, 0.0]))
        self.out = np.zeros((n, 3))
        if params.turbulence_w20_m_s > 0.0:
            dryden_kernel(np.zeros((1, 5)), np.zeros((1, 3)), np.zeros((1, 3)),
                          self.mean_m_s[:1], 1.0, dt_s, np.zeros((1, 3)), np.zeros((1, 3)))

    def step(self, rng: np.random.Generator, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray,
             now_us: int) -> np.ndarray:
        """Advance one step at the vehicles' positions and velocities (N, 3); returns (N, 3)."""
        out = self.out
        out[:] = self.mean_m_s
        if self._b > 0.0:
            self.gust_m_s *= self._a
            self.gust_m_s += self._b * rng.standard_normal((self.n, 3))
            out += self.gust_m_s
        p = self.params
        if p.turbulence_w20_m_s > 0.0:
            rng.standard_normal(out=self._noise)
            dryden_kernel(self._dryden, np.atleast_2d(pos_enu_m), np.atleast_2d(vel_enu_m_s),
                          self.mean_m_s, p.turbulence_w20_m_s, self.dt_s, self._noise,
                          self.turbulence_m_s)
            out += self.turbulence_m_s
        g = discrete_gust_m_s(p, now_us)
        if g != 0.0:
            # along each vehicle's mean wind (east without one)
            mh = np.hypot(self.mean_m_s[:, 0], self.mean_m_s[:, 1])
            d = np.where(mh[:, None] > 1e-6, self.mean_m_s / np.maximum(
                np.linalg.norm(self.mean_m_s, axis=1, keepdims=True), 1e-12), self._gust_dir)
            out += g * d
        return out


class WindModel(WindField):
    """One vehicle's wind (a :class:`WindField` with N = 1); ``step`` returns (3,)."""

    def __init__(self, params: WindParams, dt_s: float):
        super().__init__(params, dt_s, n=1)

    def step(self, rng: np.random.Generator, pos_enu_m=(0.0, 0.0, 0.0),
             vel_enu_m_s=(0.0, 0.0, 0.0), now_us: int = 0) -> np.ndarray:
        return super().step(rng, np.asarray(pos_enu_m, float).reshape(1, 3),
                            np.asarray(vel_enu_m_s, float).reshape(1, 3), now_us)[0].copy()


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
