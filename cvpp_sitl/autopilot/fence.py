"""Geofence: ArduCopter's AC_Fence in the paper's local frame (a pure state machine).

What is fenced (``FENCE_TYPE``, ArduPilot's bits, :class:`FenceType`):

- ``ALT_MAX``: altitude above home at or above ``FENCE_ALT_MAX``;
- ``CIRCLE``: horizontal distance from home at or beyond ``FENCE_RADIUS``;
- ``POLYGON``: the zones uploaded with the mission protocol (mission_type 1): outside any
  inclusion polygon or inclusion circle, or inside any exclusion polygon or exclusion circle
  (ArduPilot: the vehicle must be inside every inclusion zone at once);
- ``ALT_MIN``: altitude below ``FENCE_ALT_MIN``, checked only once the vehicle has climbed above
  it while armed (so that it can take off and land); DO_FENCE_ENABLE 2 switches it off.

:meth:`Geofence.check` runs every reference update, armed or not (a breach on the ground is the
pre-arm failure "vehicle outside fence"), and returns the fence types *newly* breached. As in
ArduPilot, a breach is announced once until it clears (back inside by ``FENCE_MARGIN``, so that
it does not flap at the fence line), except that flying 20 m beyond an
altitude or circle breach (the "backup fence") counts as a new breach, so that its action runs
again; for ``MANUAL_RECOVERY_US`` after the pilot changes mode during a breach new breaches are
ignored (the pilot is recovering). What a breach does is the commander's
(:mod:`cvpp_sitl.autopilot.safety`).

Zones come in as :class:`FenceItem` (the mission items, latitude/longitude in degrees) and are
converted once to the local ENU frame around home (:func:`cvpp_sitl.model.frames.geodetic_to_enu`);
:meth:`Geofence.set_home` converts them again for a new home. Frames: ENU around home, metres.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from enum import IntFlag

import numpy as np

from cvpp_sitl.model.frames import Home, geodetic_to_enu

from .vocabulary import MavNumbers as mav

__all__ = [
    "FenceType",
    "FenceConfig",
    "FenceItem",
    "FenceZone",
    "FENCE_COMMANDS",
    "zones_from_items",
    "point_in_polygon",
    "Geofence",
    "MANUAL_RECOVERY_US",
    "BACKUP_DISTANCE_M",
    "GIVE_UP_DISTANCE_M",
]

#: After a pilot's mode change during a breach, breaches are ignored this long (AC_Fence).
MANUAL_RECOVERY_US = 10_000_000
#: Flying this far beyond an altitude or circle breach counts as a new breach (AC_Fence).
BACKUP_DISTANCE_M = 20.0
#: Farther than this outside the fence, the action is LAND whatever FENCE_ACTION says.
GIVE_UP_DISTANCE_M = 100.0

_POLY_INCL = mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION  # 5001
_POLY_EXCL = mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION  # 5002
_CIRCLE_INCL = mav.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION  # 5003
_CIRCLE_EXCL = mav.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION  # 5004
_RETURN_POINT = mav.MAV_CMD_NAV_FENCE_RETURN_POINT  # 5000
#: Mission commands a fence upload may hold.
FENCE_COMMANDS = frozenset({_POLY_INCL, _POLY_EXCL, _CIRCLE_INCL, _CIRCLE_EXCL, _RETURN_POINT})
_MAX_VERTICES = 100


class FenceType(IntFlag):
    """FENCE_TYPE bits (ArduPilot's AC_FENCE_TYPE_*)."""

    ALT_MAX = 1
    CIRCLE = 2
    POLYGON = 4
    ALT_MIN = 8


@dataclass(frozen=True)
class FenceConfig:
    """The FENCE_* parameters: on/off, types, action number, limits [m]."""

    enabled: bool = False  # FENCE_ENABLE
    types: int = int(FenceType.ALT_MAX | FenceType.CIRCLE | FenceType.POLYGON)  # FENCE_TYPE
    action: int = 1  # FENCE_ACTION (ArduCopter numbers; the commander maps them)
    alt_max_m: float = 100.0  # FENCE_ALT_MAX, above home
    alt_min_m: float = -10.0  # FENCE_ALT_MIN, above home
    radius_m: float = 300.0  # FENCE_RADIUS, around home
    margin_m: float = 2.0  # FENCE_MARGIN

    def __post_init__(self) -> None:
        for name in ("alt_max_m", "alt_min_m", "radius_m", "margin_m"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"fence {name} must be finite, got {getattr(self, name)!r}")
        if self.radius_m <= 0.0 or self.margin_m < 0.0:
            raise ValueError(f"fence radius must be > 0 and margin >= 0, got {self.radius_m}, "
                             f"{self.margin_m}")
        if not 0 <= self.types <= 15:
            raise ValueError(f"FENCE_TYPE must be a bitmask of 0..15, got {self.types}")

    @property
    def enabled_types(self) -> FenceType:
        """The fence types in force (none while disabled)."""
        return FenceType(self.types) if self.enabled else FenceType(0)

    @property
    def safe_alt_max_m(self) -> float:
        """The highest altitude the vehicle should aim for: FENCE_ALT_MAX - FENCE_MARGIN."""
        return self.alt_max_m - self.margin_m


@dataclass(frozen=True)
class FenceItem:
    """One fence mission item: ``command`` (5000..5004), ``param1`` (vertex count or radius
    [m]), ``lat_deg``/``lon_deg`` (vertex, centre or return point), wire ``seq``."""

    seq: int
    command: int
    param1: float
    lat_deg: float
    lon_deg: float

    def __post_init__(self) -> None:
        if self.command not in FENCE_COMMANDS:
            raise ValueError(f"fence item {self.seq}: command {self.command} is not a fence "
                             f"command (5000..5004)")
        for name in ("param1", "lat_deg", "lon_deg"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"fence item {self.seq}: {name} must be finite")
        if not -90.0 <= self.lat_deg <= 90.0 or not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"fence item {self.seq}: latitude/longitude out of range "
                             f"({self.lat_deg}, {self.lon_deg})")


@dataclass(frozen=True)
class FenceZone:
    """A polygon (``vertices_en_m``, shape (N, 2)) or a circle (``center_en_m``, ``radius_m``),
    inclusion or exclusion, in local ENU metres (east, north)."""

    inclusion: bool
    vertices_en_m: np.ndarray | None = None
    center_en_m: np.ndarray | None = None
    radius_m: float = 0.0

    @property
    def is_circle(self) -> bool:
        return self.vertices_en_m is None

    def contains(self, p_en_m: np.ndarray, margin_m: float = 0.0) -> bool:
        """True if the point lies inside the zone, at least ``margin_m`` from its edge."""
        if self.is_circle:
            return float(np.hypot(*(p_en_m - self.center_en_m))) < self.radius_m - margin_m
        inside = point_in_polygon(p_en_m, self.vertices_en_m)
        if margin_m <= 0.0 or not inside:
            return inside
        return _distance_to_polygon_edges(p_en_m, self.vertices_en_m) >= margin_m

    def excludes(self, p_en_m: np.ndarray, margin_m: float = 0.0) -> bool:
        """True if the point is forbidden by this zone (outside an inclusion zone, or inside
        an exclusion zone), ``margin_m`` counting as forbidden."""
        if self.inclusion:
            return not self.contains(p_en_m, margin_m)
        if self.is_circle:
            return float(np.hypot(*(p_en_m - self.center_en_m))) < self.radius_m + margin_m
        return (point_in_polygon(p_en_m, self.vertices_en_m)
                or _distance_to_polygon_edges(p_en_m, self.vertices_en_m) < margin_m)


def point_in_polygon(p_en_m, vertices_en_m) -> bool:
    """Ray casting: True if the point (2,) is inside the simple polygon (N, 2)."""
    x, y = float(p_en_m[0]), float(p_en_m[1])
    inside = False
    n = len(vertices_en_m)
    for i in range(n):
        x1, y1 = vertices_en_m[i]
        x2, y2 = vertices_en_m[(i + 1) % n]
        if (y1 > y) != (y2 > y):
            x_cross = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            if x < x_cross:
                inside = not inside
    return inside


def _distance_to_polygon_edges(p_en_m, vertices_en_m) -> float:
    a = np.asarray(vertices_en_m, float)
    b = np.roll(a, -1, axis=0)
    d = b - a
    length2 = np.einsum("ij,ij->i", d, d)
    t = np.clip(np.einsum("ij,ij->i", p_en_m - a, d) / np.where(length2 > 0, length2, 1.0), 0, 1)
    nearest = a + t[:, None] * d
    return float(np.min(np.hypot(*(p_en_m - nearest).T)))


def zones_from_items(items: Sequence[FenceItem], home: Home) -> tuple[FenceZone, ...]:
    """The zones a fence upload describes, in ENU around ``home``; ValueError naming the item.

    A polygon is a run of consecutive vertex items of one kind whose param1 all give the vertex
    count N (3..100) and which holds exactly N items. A circle is one item, param1 the radius
    (> 0 m). Return points (5000) are accepted and ignored (ArduPilot uses them for planes).
    """
    zones: list[FenceZone] = []
    i = 0
    while i < len(items):
        item = items[i]
        if item.command in (_CIRCLE_INCL, _CIRCLE_EXCL):
            if not item.param1 > 0.0:
                raise ValueError(f"fence item {item.seq}: circle radius must be > 0 m, got "
                                 f"{item.param1:g}")
            center = _en(home, item)
            zones.append(FenceZone(item.command == _CIRCLE_INCL, center_en_m=center,
                                   radius_m=float(item.param1)))
            i += 1
        elif item.command in (_POLY_INCL, _POLY_EXCL):
            n = item.param1
            if n != int(n) or not 3 <= n <= _MAX_VERTICES:
                raise ValueError(f"fence item {item.seq}: a polygon needs a vertex count of 3.."
                                 f"{_MAX_VERTICES} in param1, got {n:g}")
            n = int(n)
            run = items[i:i + n]
            if len(run) < n or any(r.command != item.command or r.param1 != n for r in run):
                raise ValueError(f"fence item {item.seq}: the polygon of {n} vertices that "
                                 f"starts here has only {_run_length(items, i)} consecutive "
                                 "vertex items")
            vertices = np.array([_en(home, r) for r in run])
            if abs(_signed_area(vertices)) < 1e-6:
                raise ValueError(f"fence item {item.seq}: the polygon has no area")
            zones.append(FenceZone(item.command == _POLY_INCL, vertices_en_m=vertices))
            i += n
        else:  # a return point
            i += 1
    return tuple(zones)


def _run_length(items: Sequence[FenceItem], i: int) -> int:
    first = items[i]
    n = 0
    while i + n < len(items) and items[i + n].command == first.command and (
            items[i + n].param1 == first.param1):
        n += 1
    return n


def _signed_area(vertices: np.ndarray) -> float:
    x, y = vertices[:, 0], vertices[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _en(home: Home, item: FenceItem) -> np.ndarray:
    return geodetic_to_enu(home, item.lat_deg, item.lon_deg, home.alt_amsl_m)[:2]


class Geofence:
    """Fence state: configuration, zones, current breaches. See the module docstring."""

    def __init__(self, config: FenceConfig | None = None, home: Home | None = None) -> None:
        self.config = config or FenceConfig()
        self.home = home
        #: home in the ENU frame of the positions (DO_SET_HOME and arming move it from the
        #: origin): the altitude fences and the circle are around it, as AC_Fence's
        self.home_enu_m = np.zeros(3)
        self.items: tuple[FenceItem, ...] = ()
        self.zones: tuple[FenceZone, ...] = ()
        self.breaches = FenceType(0)
        self.breach_count = 0
        self.breach_time_us = 0  # when the current breach began (0 = never)
        self.last_breach = FenceType(0)  # types of the most recent breach (FENCE_STATUS)
        self.floor_enabled = False  # ALT_MIN armed: the vehicle has climbed above it
        self.floor_disabled_by_command = False  # DO_FENCE_ENABLE 2
        self._backup_alt_m = 0.0
        self._backup_radius_m = 0.0
        self._alt_breach_m = 0.0
        self._circle_breach_m = 0.0
        self._recovery_until_us: int | None = None

    # --- configuration -----------------------------------------------------------------------
    def configure(self, config: FenceConfig) -> None:
        """New FENCE_* values; breaches of fence types no longer in force are cleared."""
        self.config = config
        self.breaches &= config.enabled_types

    def set_items(self, items: Sequence[FenceItem], home: Home) -> None:
        """Replace the uploaded zones (ValueError, nothing changed, if they are invalid)."""
        zones = zones_from_items(items, home)
        self.items, self.zones, self.home = tuple(items), zones, home
        self.breaches &= ~FenceType.POLYGON

    def set_home(self, home: Home) -> None:
        """Home moved: the zones (stored as latitude/longitude) are converted again."""
        self.home = home
        self.zones = zones_from_items(self.items, home)

    def enable(self, on: bool) -> None:
        """DO_FENCE_ENABLE 0/1 (the caller keeps FENCE_ENABLE in step)."""
        self.configure(replace(self.config, enabled=bool(on)))
        if on:
            self.floor_disabled_by_command = False

    def disable_floor(self) -> None:
        """DO_FENCE_ENABLE 2: stop checking the minimum altitude."""
        self.floor_disabled_by_command = True
        self.floor_enabled = False
        self.breaches &= ~FenceType.ALT_MIN

    def manual_recovery_start(self, now_us: int) -> None:
        """The pilot changed mode during a breach: ignore new breaches for a while."""
        if self.breaches:
            self._recovery_until_us = now_us + MANUAL_RECOVERY_US

    def reset_flight(self) -> None:
        """Disarmed: the floor waits for the next climb."""
        self.floor_enabled = False
        self.breaches &= ~FenceType.ALT_MIN

    # --- queries -----------------------------------------------------------------------------
    @property
    def active_types(self) -> FenceType:
        return self.config.enabled_types

    def _polygon_breached(self, p_en: np.ndarray, margin_m: float = 0.0) -> bool:
        return any(z.excludes(p_en, margin_m) for z in self.zones)

    def violations(self, pos_enu_m, margin_m: float = 0.0) -> FenceType:
        """The fence types ``pos_enu_m`` violates now (the floor only if it is armed)."""
        types = self.active_types
        p = np.asarray(pos_enu_m, float)
        h = p - self.home_enu_m  # the altitude and circle fences are around home
        out = FenceType(0)
        if types & FenceType.ALT_MAX and h[2] >= self.config.alt_max_m - margin_m:
            out |= FenceType.ALT_MAX
        if types & FenceType.CIRCLE and math.hypot(h[0], h[1]) >= self.config.radius_m - margin_m:
            out |= FenceType.CIRCLE
        if types & FenceType.POLYGON and self.zones and self._polygon_breached(p[:2], margin_m):
            out |= FenceType.POLYGON
        if (types & FenceType.ALT_MIN and self.floor_enabled
                and h[2] <= self.config.alt_min_m + margin_m):
            out |= FenceType.ALT_MIN
        return out

    def allows(self, pos_enu_m, margin_m: float = 0.0) -> bool:
        """True if a destination lies within every fence in force (rally points, targets);
        the floor is not checked (destinations are flown to, not hovered below)."""
        p = np.asarray(pos_enu_m, float)
        v = self.violations(p, margin_m) & ~FenceType.ALT_MIN
        return not v

    def breach_distance_m(self, types: FenceType) -> float:
        """How far beyond the altitude and circle fences of ``types`` the vehicle is [m]
        (0 for polygons, as in ArduPilot)."""
        d = 0.0
        if types & FenceType.ALT_MAX:
            d = max(d, self._alt_breach_m)
        if types & FenceType.CIRCLE:
            d = max(d, self._circle_breach_m)
        return d

    def prearm_failure(self, pos_enu_m) -> str | None:
        """"vehicle outside fence" when breached now (checked disarmed too), else None."""
        if not self.active_types:
            return None
        if self.violations(pos_enu_m):
            return "vehicle outside fence"
        return None

    # --- the check ---------------------------------------------------------------------------
    def check(self, now_us: int, pos_enu_m, armed: bool) -> FenceType:
        """Update the breaches for the vehicle at ``pos_enu_m``; returns the new ones."""
        types = self.active_types
        if not types:
            self.breaches = FenceType(0)
            return FenceType(0)
        p = np.asarray(pos_enu_m, float)
        if not np.all(np.isfinite(p)):
            return FenceType(0)  # no position: nothing can be said
        h = p - self.home_enu_m  # around home (altitudes, circle)
        if not armed:
            self.reset_flight()
        elif (types & FenceType.ALT_MIN and not self.floor_disabled_by_command
              and h[2] > self.config.alt_min_m):
            self.floor_enabled = True
        if self._recovery_until_us is not None:
            if now_us < self._recovery_until_us:
                return FenceType(0)
            self._recovery_until_us = None
        now_breached = self.violations(p)
        # a breach clears only once the vehicle is back inside by FENCE_MARGIN (no flapping at
        # the fence line while it turns back)
        within_margin = self.violations(p, self.config.margin_m)
        now_breached |= within_margin & self.breaches
        self._alt_breach_m = max(0.0, h[2] - self.config.alt_max_m)
        self._circle_breach_m = max(0.0, math.hypot(h[0], h[1]) - self.config.radius_m)
        new = FenceType(0)
        for kind in FenceType:
            if not now_breached & kind:
                if self.breaches & kind:
                    self.breaches &= ~kind
                    if kind is FenceType.ALT_MAX:
                        self._backup_alt_m = 0.0
                    elif kind is FenceType.CIRCLE:
                        self._backup_radius_m = 0.0
                continue
            fresh = not self.breaches & kind
            if kind is FenceType.ALT_MAX:
                fresh = fresh or (self._backup_alt_m > 0.0 and h[2] >= self._backup_alt_m)
                if fresh:
                    self._backup_alt_m = h[2] + BACKUP_DISTANCE_M
            elif kind is FenceType.CIRCLE:
                dist = math.hypot(h[0], h[1])
                fresh = fresh or (self._backup_radius_m > 0.0 and dist >= self._backup_radius_m)
                if fresh:
                    self._backup_radius_m = dist + BACKUP_DISTANCE_M
            if fresh:
                new |= kind
        if new:
            if not self.breaches:
                self.breach_time_us = now_us
            self.breaches |= new
            self.breach_count = min(self.breach_count + 1, 65535)
            self.last_breach = new
        return new
