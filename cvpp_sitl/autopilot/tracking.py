"""Tracking figures of a flight: the true track against the planned path, horizontal and 3-D.

One definition, used by ``fly`` (:mod:`cvpp_sitl.apps.flight`) and by ``log info``
(:mod:`cvpp_sitl.logs.logtools`), so both print the same number for the same flight:

* the samples are the vehicle's true position at the start of every control period, with the
  executor's phase of that period (the /setpoint topic carries it);
* ``tracking_rmse_m`` / ``max_tracking_error_m``: horizontal distance to the planned path over
  the samples where the executor flies a WAYPOINT leg; ``tracking_rmse_3d_m`` /
  ``max_tracking_error_3d_m``: the same with the altitude error (3-D distance to the path);
* ``max_path_deviation_m`` / ``max_path_deviation_3d_m``: over every sample above
  ``AIRBORNE_ALTITUDE_M``.

The planned path is :func:`cvpp_sitl.autopilot.mission.planned_path_enu_m`, which the vehicle
computes when a mission is accepted (and records with the items).
"""

from __future__ import annotations

import math

import numpy as np

from .mission import Phase, path_distance_m

#: Phase codes as recorded on /setpoint (index into this tuple); 255 = no setpoint.
PHASE_CODES: tuple[Phase, ...] = tuple(Phase)
NO_PHASE = 255
AIRBORNE_ALTITUDE_M = 0.3


def phase_code(phase: Phase | None) -> int:
    return NO_PHASE if phase is None else PHASE_CODES.index(phase)


def path_distance_3d_m(points, polyline) -> np.ndarray:
    """3-D distance [m] of each point (N, 3) to the nearest segment of a polyline (M, 3)."""
    p = np.atleast_2d(np.asarray(points, dtype=float))
    poly = np.atleast_2d(np.asarray(polyline, dtype=float))
    if poly.shape[0] == 1:
        return np.linalg.norm(p - poly[0], axis=1)
    a, d = poly[:-1], np.diff(poly, axis=0)
    length2 = np.einsum("sk,sk->s", d, d)
    ap = p[:, None, :] - a[None, :, :]  # (N, S, 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(length2 > 0, np.einsum("nsk,sk->ns", ap, d) / length2, 0.0)
    t = np.clip(t, 0.0, 1.0)
    nearest = a[None, :, :] + t[:, :, None] * d[None, :, :]
    return np.min(np.linalg.norm(p[:, None, :] - nearest, axis=2), axis=1)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def _max(x: np.ndarray) -> float:
    return float(np.max(x)) if x.size else math.nan


def tracking_figures(pos_enu_m: np.ndarray, phase_codes: np.ndarray,
                     path_enu_m: np.ndarray) -> dict[str, float | int]:
    """The figures of the module docstring from samples (N, 3), phase codes (N,), path (M, 3)."""
    pos = np.asarray(pos_enu_m, dtype=float).reshape(-1, 3)
    codes = np.asarray(phase_codes)
    finite = np.all(np.isfinite(pos), axis=1)
    legs = (codes == PHASE_CODES.index(Phase.WAYPOINT)) & finite
    airborne = (pos[:, 2] > AIRBORNE_ALTITUDE_M) & finite
    d2 = np.full(len(pos), np.nan)
    d3 = np.full(len(pos), np.nan)
    if finite.any():
        d2[finite] = path_distance_m(pos[finite], path_enu_m)
        d3[finite] = path_distance_3d_m(pos[finite], path_enu_m)
    return {
        "tracking_samples": int(legs.sum()),
        "tracking_rmse_m": _rms(d2[legs]),
        "max_tracking_error_m": _max(d2[legs]),
        "tracking_rmse_3d_m": _rms(d3[legs]),
        "max_tracking_error_3d_m": _max(d3[legs]),
        "max_path_deviation_m": _max(d2[airborne]),
        "max_path_deviation_3d_m": _max(d3[airborne]),
    }
