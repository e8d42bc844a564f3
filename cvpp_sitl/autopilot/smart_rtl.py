"""SMART_RTL's breadcrumbs: the path flown since arming, recorded, pruned and simplified.

As ArduPilot's AP_SmartRTL: from arming, the position is saved whenever it is more than
``accuracy_m`` (SRTL_ACCURACY) from the last saved point, up to ``max_points`` (SRTL_POINTS; 0
turns recording off). A new point within ``accuracy_m`` of an older one (not its neighbours)
closes a loop, and the loop is cut out: the way home does not fly it again. When the buffer is
full the path is simplified (Ramer-Douglas-Peucker with a tolerance of half the accuracy); if it
is still full, recording stops and SMART_RTL becomes unavailable ("SmartRTL deactivated: buffer
full", as ArduPilot says). :meth:`PathRecorder.return_path` gives the way back: the recorded
points in reverse order, simplified, from the vehicle's position; the commander adds the leg to
home (the current home, which DO_SET_HOME may have moved from the arming point) and the landing.

Pure; 3-D positions in the paper's ENU frame [m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SmartRtlConfig", "PathRecorder", "simplify"]


@dataclass(frozen=True)
class SmartRtlConfig:
    accuracy_m: float = 2.0  # SRTL_ACCURACY
    max_points: int = 300  # SRTL_POINTS; 0 = off

    def __post_init__(self) -> None:
        if not (math.isfinite(self.accuracy_m) and self.accuracy_m > 0.0):
            raise ValueError(f"SmartRTL accuracy must be > 0 m, got {self.accuracy_m!r}")
        if not 0 <= self.max_points <= 500:
            raise ValueError(f"SmartRTL points must be 0..500, got {self.max_points!r}")


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    n2 = float(ab @ ab)
    t = 0.0 if n2 == 0.0 else min(1.0, max(0.0, float((p - a) @ ab) / n2))
    return float(np.linalg.norm(p - (a + t * ab)))


def simplify(points: list[np.ndarray], tolerance_m: float) -> list[np.ndarray]:
    """Ramer-Douglas-Peucker: the fewest of ``points`` (ends kept) within ``tolerance_m``."""
    if len(points) <= 2:
        return list(points)
    keep = [False] * len(points)
    keep[0] = keep[-1] = True
    stack = [(0, len(points) - 1)]
    while stack:
        i, j = stack.pop()
        worst, at = -1.0, -1
        for k in range(i + 1, j):
            d = _segment_distance(points[k], points[i], points[j])
            if d > worst:
                worst, at = d, k
        if at >= 0 and worst > tolerance_m:
            keep[at] = True
            stack += [(i, at), (at, j)]
    return [p for p, k in zip(points, keep, strict=True) if k]


def _within(p: list[float], q: np.ndarray, p_array: np.ndarray, dist_m: float) -> bool:
    """``np.linalg.norm(p_array - q) <= dist_m`` (``p`` the same point as floats), decided in
    plain floats unless the distance lies within 1e-9 of ``dist_m``, where numpy decides
    (issue 14: 50 times a second, and for every recorded point when one is added)."""
    x, y, z = q.tolist()
    d2 = (p[0] - x) ** 2 + (p[1] - y) ** 2 + (p[2] - z) ** 2
    lim2 = dist_m * dist_m
    if d2 > lim2 * (1.0 + 1e-9):
        return False
    if d2 < lim2 * (1.0 - 1e-9):
        return True
    return bool(np.linalg.norm(p_array - q) <= dist_m)


class PathRecorder:
    """The path since arming; see the module docstring."""

    def __init__(self, config: SmartRtlConfig | None = None) -> None:
        self.config = config or SmartRtlConfig()
        self.points: list[np.ndarray] = []
        self.active = False
        self.failure: str | None = None  # why the path cannot be used (None: it can)

    def start(self, pos_enu_m) -> None:
        """Arming: the path starts here (or recording is off: SRTL_POINTS 0)."""
        self.points = []
        if self.config.max_points == 0:
            self.active = False
            self.failure = "SRTL_POINTS is 0 (recording off)"
            return
        self.active = True
        self.failure = None
        self.points.append(np.array(pos_enu_m, float))

    def stop(self) -> None:
        self.active = False

    @property
    def available(self) -> bool:
        return bool(self.points) and self.failure is None

    def update(self, pos_enu_m) -> str | None:
        """Record the position if it is far enough from the last point; returns a sentence to
        announce when recording had to stop (the buffer full), else None."""
        if not self.active:
            return None
        p = np.array(pos_enu_m, float)
        xyz = p.tolist()
        if not all(map(math.isfinite, xyz)):
            return None
        acc = self.config.accuracy_m
        if _within(xyz, self.points[-1], p, acc):
            return None
        self._cut_loop(p)
        self.points.append(p)
        if len(self.points) > self.config.max_points:
            self.points = simplify(self.points, 0.5 * acc)
            if len(self.points) > self.config.max_points:
                self.active = False
                self.failure = "its buffer is full (SRTL_POINTS)"
                return "SmartRTL deactivated: buffer full"
        return None

    def _cut_loop(self, p: np.ndarray) -> None:
        """Drop the points of a loop that ``p`` closes (within the accuracy of an older point,
        not the last two)."""
        acc = self.config.accuracy_m
        xyz = p.tolist()
        for i in range(len(self.points) - 2):
            if _within(xyz, self.points[i], p, acc):
                del self.points[i + 1:]
                return

    def return_path(self, pos_enu_m) -> list[np.ndarray]:
        """The way back from ``pos_enu_m``: recorded points newest first, simplified, without
        points within the accuracy of where the vehicle is."""
        here = np.array(pos_enu_m, float)
        path = [here, *reversed(self.points)]
        path = simplify(path, 0.5 * self.config.accuracy_m)[1:]
        while path and np.linalg.norm(path[0] - here) <= self.config.accuracy_m and len(path) > 1:
            path.pop(0)
        return path
