"""Where RTL goes and how high: rally points (AP_Rally) and ArduCopter's return target (pure).

:class:`RallyPoints` holds the rally points uploaded with the mission protocol (mission_type 2,
MAV_CMD_NAV_RALLY_POINT items: latitude, longitude, altitude) and converts them to the local
ENU frame around home. :func:`plan_return` is ArduCopter's ``ModeRTL::compute_return_target``
in our frame:

1. the target is the nearest rally point, or home when ``RALLY_INCL_HOME`` is set and home is
   nearer, or when every rally point is farther than ``RALLY_LIMIT_KM`` (AP_Rally's code); a
   rally point outside the geofence (or within FENCE_MARGIN of it) is never used;
2. the return altitude is the highest of the target's altitude (a rally point's, home's 0), the
   ``RTL_ALT`` parameter and the current altitude plus ``RTL_CLIMB_MIN`` (at least 2 m), then
   lowered near the target to ``RTL_CONE_SLOPE`` times the distance (never below the current
   altitude plus the climb), never below the current altitude (RTL does not descend to fly
   back), and never above FENCE_ALT_MAX - FENCE_MARGIN when the altitude fence is on;
3. at the target the vehicle hovers ``RTL_LOIT_TIME``, then lands, or, with ``RTL_ALT_FINAL``
   above 0, descends to that altitude and holds there.

The mission executor flies the plan (``MissionExecutor(return_planner=...)``); the commander
gives it :meth:`cvpp_sitl.autopilot.safety.Safety.return_plan`. Frames: ENU around home [m].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cvpp_sitl.model.frames import Home, geodetic_to_enu

from .fence import FenceType, Geofence
from .vocabulary import MavNumbers as mav

__all__ = ["RallyItem", "RallyPoints", "ReturnConfig", "ReturnPlan", "plan_return",
           "RTL_ALT_MIN_M", "RALLY_COMMAND"]

RALLY_COMMAND = mav.MAV_CMD_NAV_RALLY_POINT  # 5100
#: ArduCopter's lowest return altitude (RTL_ALT_MIN, 200 cm).
RTL_ALT_MIN_M = 2.0
_MIN_CONE_SLOPE = 0.5  # below this RTL_CONE_SLOPE is off (ArduCopter's RTL_MIN_CONE_SLOPE)


@dataclass(frozen=True)
class RallyItem:
    """One rally point as uploaded: wire ``seq``, latitude/longitude [deg], altitude above
    home [m] (the link converts AMSL frames)."""

    seq: int
    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"rally point {self.seq}: {name} must be finite")
        if not -90.0 <= self.lat_deg <= 90.0 or not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"rally point {self.seq}: latitude/longitude out of range "
                             f"({self.lat_deg}, {self.lon_deg})")


class RallyPoints:
    """The uploaded rally points, and the same in ENU around home (``enu_m``, shape (N, 3))."""

    def __init__(self) -> None:
        self.items: tuple[RallyItem, ...] = ()
        self.enu_m = np.zeros((0, 3))

    def set_items(self, items: Sequence[RallyItem], home: Home) -> None:
        self.items = tuple(items)
        self.set_home(home)

    def set_home(self, home: Home) -> None:
        rows = []
        for r in self.items:
            p = geodetic_to_enu(home, r.lat_deg, r.lon_deg, home.alt_amsl_m)
            rows.append((p[0], p[1], r.alt_m))
        self.enu_m = np.array(rows, float).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.items)


@dataclass(frozen=True)
class ReturnConfig:
    """The RTL_* and RALLY_* parameters, in SI units (the runtime converts cm and ms)."""

    climb_min_m: float = 0.0  # RTL_CLIMB_MIN
    final_alt_m: float = 0.0  # RTL_ALT_FINAL; 0 = land
    loiter_s: float = 5.0  # RTL_LOIT_TIME
    speed_m_s: float | None = None  # RTL_SPEED; None = the cruise speed (WPNAV_SPEED)
    cone_slope: float = 3.0  # RTL_CONE_SLOPE; < 0.5 = off
    rally_limit_m: float = 300.0  # RALLY_LIMIT_KM; 0 = no limit
    rally_incl_home: bool = True  # RALLY_INCL_HOME

    def __post_init__(self) -> None:
        for name in ("climb_min_m", "final_alt_m", "loiter_s", "cone_slope", "rally_limit_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"RTL {name} must be a finite number >= 0, got {v!r}")
        if self.speed_m_s is not None and not (math.isfinite(self.speed_m_s)
                                               and self.speed_m_s > 0.0):
            raise ValueError(f"RTL speed must be > 0 m/s (or None), got {self.speed_m_s!r}")


@dataclass(frozen=True)
class ReturnPlan:
    """Where an RTL flies: ``target_en_m`` (east, north) [m] at ``alt_m`` (ENU z: above home
    when home is the frame's origin), hovers ``loiter_s``, then lands (``final_alt_m`` 0) or
    holds at ``final_alt_m`` (ENU z); ``speed_m_s`` None = cruise speed. ``rally_seq`` is the
    rally point's wire seq, None for home."""

    target_en_m: tuple[float, float]
    alt_m: float
    loiter_s: float = 0.0
    final_alt_m: float = 0.0
    speed_m_s: float | None = None
    rally_seq: int | None = None

    @staticmethod
    def home(pos_enu_m, rtl_alt_m: float, home_enu_m=(0.0, 0.0, 0.0)) -> ReturnPlan:
        """The plain plan: home (at ``home_enu_m`` in the frame, where DO_SET_HOME put it) at
        the higher of RTL_ALT above home and the current altitude, land."""
        h = np.asarray(home_enu_m, float)
        return ReturnPlan((float(h[0]), float(h[1])), max(float(pos_enu_m[2]), h[2] + rtl_alt_m))


def _choose_target(pos_en: np.ndarray, rally: RallyPoints, config: ReturnConfig,
                   fence: Geofence | None, home_en: np.ndarray | None = None
                   ) -> tuple[np.ndarray, float, int | None]:
    """(target EN, target altitude above home, rally seq or None) per AP_Rally; home is at
    ``home_en`` in the frame (the origin unless DO_SET_HOME moved it)."""
    home_en = np.zeros(2) if home_en is None else np.asarray(home_en, float)
    home_dist = float(np.hypot(*(pos_en - home_en)))
    best, best_dist = None, math.inf
    for i, p in enumerate(rally.enu_m):
        if fence is not None and fence.active_types and not fence.allows(
                p, margin_m=fence.config.margin_m):
            continue  # a rally point outside the fence is no refuge
        d = float(np.hypot(*(p[:2] - pos_en)))
        if d < best_dist:
            best, best_dist = i, d
    if best is None:
        return home_en.copy(), 0.0, None
    if config.rally_limit_m > 0.0 and best_dist > config.rally_limit_m:
        return home_en.copy(), 0.0, None  # every rally point beyond the limit: home
    if config.rally_incl_home and home_dist < best_dist:
        return home_en.copy(), 0.0, None
    p = rally.enu_m[best]
    return p[:2].copy(), float(p[2]), rally.items[best].seq


def plan_return(pos_enu_m, rtl_alt_m: float, config: ReturnConfig, rally: RallyPoints,
                fence: Geofence | None = None, home_enu_m=(0.0, 0.0, 0.0)) -> ReturnPlan:
    """ArduCopter's return target and altitude for a vehicle at ``pos_enu_m`` (module
    docstring). ``rtl_alt_m`` is RTL_ALT [m]; ``home_enu_m`` home in the frame (DO_SET_HOME
    moves it from the origin): the altitudes are above it, the plan's ``alt_m`` is ENU z."""
    home = np.asarray(home_enu_m, float)
    pos = np.asarray(pos_enu_m, float)
    target, target_alt, seq = _choose_target(pos[:2], rally, config, fence, home[:2])
    curr_alt = float(pos[2]) - home[2]  # above home
    min_alt = max(RTL_ALT_MIN_M, curr_alt + config.climb_min_m)
    alt = max(target_alt, rtl_alt_m, min_alt)
    if config.cone_slope >= _MIN_CONE_SLOPE:
        distance = float(np.hypot(*(target - pos[:2])))
        alt = min(alt, max(distance * config.cone_slope, min_alt))
    alt = max(alt, curr_alt)
    if fence is not None and fence.active_types & FenceType.ALT_MAX:
        safe = fence.config.safe_alt_max_m
        if alt > safe:
            alt = max(curr_alt, safe)
    final = config.final_alt_m + home[2] if config.final_alt_m > 0.0 else 0.0
    return ReturnPlan((float(target[0]), float(target[1])), alt + home[2], config.loiter_s,
                      final, config.speed_m_s, seq)
