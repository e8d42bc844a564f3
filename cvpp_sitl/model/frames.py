"""Frame conversions: the paper's z-up world (ENU, body FLU) <-> MAVLink NED/FRD and WGS-84.

This is the only module that knows both conventions. Everything else in the package speaks the
paper's frame:

- world frame ``enu``: x East, y North, z Up, origin at home (the local tangent plane);
- body frame ``flu``: x forward, y left, z up;
- Euler angles (phi roll, theta pitch, psi yaw) with ``R_enu_flu = Rz(psi) Ry(theta) Rx(phi)``
  (eq. (1) of the paper), so psi = 0 points the nose East and psi grows counter-clockwise seen
  from above.

MAVLink speaks:

- world frame ``ned``: x North, y East, z Down (LOCAL_POSITION_NED has its origin at home here);
- body frame ``frd``: x forward, y right, z down;
- Euler angles (roll, pitch, yaw) with ``R_ned_frd = Rz(yaw) Ry(pitch) Rx(roll)``, yaw = 0 nose
  North, growing clockwise seen from above (compass heading);
- geodetic positions: latitude/longitude in degrees (1e7-scaled int32 on the wire), altitude in
  metres (millimetres on the wire).

The two rotations are related by ``R_ned_frd = P @ R_enu_flu @ F`` with ``P`` the ENU -> NED
axis permutation (``P = [[0,1,0],[1,0,0],[0,0,-1]]``) and ``F = diag(1, -1, -1)`` (FRD -> FLU).
Since ``P @ F = Rz(pi/2)`` and ``Rx(pi) Rz(a) Ry(b) Rx(c) Rx(pi) = Rz(-a) Ry(-b) Rx(c)``,
``R_ned_frd = Rz(pi/2 - psi) Ry(-theta) Rx(phi)``: roll unchanged, pitch negated,
yaw_ned = pi/2 - psi. The tests check this against the matrices.

Geodesy: one local frame around :class:`Home`, as ArduPilot's: a local tangent plane whose
horizontal axes are North and East at home, scaled by the WGS-84 radii of curvature there
(north = dlat * M(lat_home); east = dlon * N(lat_home) * cos(mean latitude), ArduPilot's
``longitude_scale`` at the mean latitude), and whose z is the altitude above home exactly
(``z = alt_amsl - home.alt_amsl_m``), the way ArduPilot measures altitude. So the ground
(z = 0, home's altitude) never rises above a target far away: on a true tangent plane a point
20 km away at home's altitude lies 31 m below it (d^2 / 2R), and a DO_REPOSITION there at +5 m
once sent the vehicle into the ground. Horizontal distances stay within 0.32 m of the WGS-84
geodesic at 20 km and 7.9 m at 100 km (:data:`MAX_LOCAL_DISTANCE_M`, the farthest a target may
lie; ``tests/test_frames.py`` checks it against Vincenty's formula). Both directions are exact
inverses of each other. Longitudes wrap at +-180; the east scale is held at 1/100 of the
equator's near the poles, as ArduPilot does.

Array shapes: vector functions accept ``(3,)`` or ``(N, 3)`` (quaternions ``(4,)`` or ``(N, 4)``,
scalar-first ``(w, x, y, z)``), angle functions accept floats or arrays of any shape.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Home",
    "PX4_DEFAULT_HOME",
    "parse_home",
    "wrap_pi",
    "enu_to_ned",
    "ned_to_enu",
    "flu_to_frd",
    "frd_to_flu",
    "body_rates_flu_to_frd",
    "body_rates_frd_to_flu",
    "psi_to_yaw_ned",
    "yaw_ned_to_psi",
    "psi_rate_to_yaw_rate_ned",
    "yaw_rate_ned_to_psi_rate",
    "euler_paper_to_mavlink",
    "euler_mavlink_to_paper",
    "euler_to_matrix",
    "matrix_to_euler",
    "quat_multiply",
    "quat_conjugate",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_paper_to_mavlink",
    "quat_mavlink_to_paper",
    "ENU_TO_NED",
    "FRD_TO_FLU",
    "enu_to_geodetic",
    "geodetic_to_enu",
    "MAX_LOCAL_DISTANCE_M",
    "MAX_LOCAL_ALTITUDE_M",
    "deg_to_e7",
    "e7_to_deg",
    "m_to_mm",
    "mm_to_m",
    "heading_deg",
    "heading_cdeg",
    "vfr_hud_heading_deg",
    "heading_deg_to_psi",
]

# ENU -> NED axis permutation P (symmetric, its own inverse) and FRD <-> FLU flip F.
ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])

_INT32_MIN = -(2**31)
_INT32_MAX = 2**31 - 1


# --------------------------------------------------------------------------------------------
# Home
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Home:
    """Origin of the local ENU frame: WGS-84 latitude/longitude [deg] and altitude AMSL [m]."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_amsl_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"home {name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"home {name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"home lat_deg must be in [-90, 90], got {self.lat_deg!r}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"home lon_deg must be in [-180, 180], got {self.lon_deg!r}")
        if not -1000.0 <= self.alt_amsl_m <= 10000.0:
            raise ValueError(
                f"home alt_amsl_m must be in [-1000, 10000] m, got {self.alt_amsl_m!r}"
            )


# PX4 SITL's default home (Zurich Irchel park), also the home of the missions in missions/.
PX4_DEFAULT_HOME = Home(lat_deg=47.397742, lon_deg=8.545594, alt_amsl_m=488.0)


def parse_home(text: str) -> Home:
    """Parse ``"LAT,LON,ALT_M"`` (degrees, degrees, metres AMSL), as given to ``--home``."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise ValueError(f"home must be LAT,LON,ALT_M (three numbers, commas), got {text!r}")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"home must be LAT,LON,ALT_M with numbers, got {text!r}") from None
    return Home(lat, lon, alt)


# --------------------------------------------------------------------------------------------
# Angles
# --------------------------------------------------------------------------------------------


def wrap_pi(angle_rad):
    """Wrap an angle [rad] (float or array) to the interval (-pi, pi]."""
    wrapped = math.pi - np.mod(math.pi - np.asarray(angle_rad, dtype=float), 2.0 * math.pi)
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def psi_to_yaw_ned(psi_rad):
    """Paper yaw psi (0 = East, counter-clockwise) -> NED yaw (0 = North, clockwise), (-pi, pi]."""
    return wrap_pi(math.pi / 2 - np.asarray(psi_rad, dtype=float))


def yaw_ned_to_psi(yaw_ned_rad):
    """NED yaw (0 = North, clockwise) -> paper yaw psi (0 = East, counter-clockwise), (-pi, pi]."""
    return wrap_pi(math.pi / 2 - np.asarray(yaw_ned_rad, dtype=float))


def psi_rate_to_yaw_rate_ned(psi_rate_rad_s):
    """World-frame yaw rate: d(psi)/dt [rad/s] -> d(yaw_ned)/dt [rad/s] (sign flips)."""
    return -psi_rate_rad_s


def yaw_rate_ned_to_psi_rate(yaw_rate_ned_rad_s):
    """World-frame yaw rate: d(yaw_ned)/dt [rad/s] -> d(psi)/dt [rad/s] (sign flips)."""
    return -yaw_rate_ned_rad_s


def euler_paper_to_mavlink(roll_rad, pitch_rad, yaw_rad):
    """Paper Euler angles (FLU body w.r.t. ENU) -> MAVLink (FRD body w.r.t. NED).

    Returns ``(roll, pitch, yaw)`` [rad]: roll unchanged, pitch negated, yaw = pi/2 - psi wrapped
    to (-pi, pi]. Floats or arrays of the same shape.
    """
    return roll_rad, -pitch_rad, psi_to_yaw_ned(yaw_rad)


def euler_mavlink_to_paper(roll_rad, pitch_rad, yaw_rad):
    """MAVLink Euler angles (FRD w.r.t. NED) -> paper (FLU w.r.t. ENU): (phi, theta, psi) [rad]."""
    return roll_rad, -pitch_rad, yaw_ned_to_psi(yaw_rad)


def euler_to_matrix(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Rotation matrix ``Rz(yaw) Ry(pitch) Rx(roll)`` (body -> world), shape (3, 3).

    The same Z-Y-X convention serves both frame pairs: paper (FLU -> ENU, eq. (1)) and
    MAVLink (FRD -> NED).
    """
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_to_euler(rot: np.ndarray) -> tuple[float, float, float]:
    """Z-Y-X Euler angles ``(roll, pitch, yaw)`` [rad] of a rotation matrix (3, 3).

    Pitch in [-pi/2, pi/2], roll and yaw in (-pi, pi]. Ill-conditioned at pitch = +-pi/2.
    """
    rot = np.asarray(rot, dtype=float)
    pitch = -math.asin(max(-1.0, min(1.0, rot[2, 0])))
    roll = math.atan2(rot[2, 1], rot[2, 2])
    yaw = math.atan2(rot[1, 0], rot[0, 0])
    return wrap_pi(roll), pitch, wrap_pi(yaw)


# --------------------------------------------------------------------------------------------
# Vectors
# --------------------------------------------------------------------------------------------


def _vec3(v) -> np.ndarray:
    arr = np.asarray(v, dtype=float)
    if arr.shape[-1:] != (3,) or arr.ndim > 2:
        raise ValueError(f"expected a vector of shape (3,) or (N, 3), got shape {arr.shape}")
    return arr


def enu_to_ned(v_enu) -> np.ndarray:
    """World vector (position, velocity, acceleration) ENU -> NED; shape (3,) or (N, 3)."""
    v = _vec3(v_enu)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(v_ned) -> np.ndarray:
    """World vector NED -> ENU; shape (3,) or (N, 3). (The permutation is its own inverse.)"""
    v = _vec3(v_ned)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def flu_to_frd(v_flu) -> np.ndarray:
    """Body vector FLU -> FRD (y and z flip); shape (3,) or (N, 3)."""
    return _vec3(v_flu) * np.array([1.0, -1.0, -1.0])


def frd_to_flu(v_frd) -> np.ndarray:
    """Body vector FRD -> FLU (y and z flip); shape (3,) or (N, 3)."""
    return _vec3(v_frd) * np.array([1.0, -1.0, -1.0])


def body_rates_flu_to_frd(rates_flu_rad_s) -> np.ndarray:
    """Body rates (p, q, r) FLU [rad/s] -> MAVLink (rollspeed, pitchspeed, yawspeed) FRD."""
    return flu_to_frd(rates_flu_rad_s)


def body_rates_frd_to_flu(rates_frd_rad_s) -> np.ndarray:
    """MAVLink body rates FRD [rad/s] -> paper (p, q, r) FLU."""
    return frd_to_flu(rates_frd_rad_s)


# --------------------------------------------------------------------------------------------
# Quaternions, scalar first (w, x, y, z), Hamilton product, active rotation body -> world
# --------------------------------------------------------------------------------------------


def _quat(q) -> np.ndarray:
    arr = np.asarray(q, dtype=float)
    if arr.shape[-1:] != (4,) or arr.ndim > 2:
        raise ValueError(f"expected a quaternion of shape (4,) or (N, 4), got shape {arr.shape}")
    return arr


def quat_multiply(a, b) -> np.ndarray:
    """Hamilton product ``a * b`` of (w, x, y, z) quaternions, shapes (4,) or (N, 4)."""
    a, b = _quat(a), _quat(b)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion), shape (4,) or (N, 4)."""
    return _quat(q) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix (3, 3) of a (w, x, y, z) quaternion (normalised first)."""
    q = _quat(q)
    if q.ndim != 1:
        raise ValueError("quat_to_matrix takes a single quaternion of shape (4,)")
    norm = float(np.linalg.norm(q))
    if not norm > 0.0 or not math.isfinite(norm):
        raise ValueError(f"quaternion must be finite and non-zero, got {q!r}")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(rot) -> np.ndarray:
    """Unit (w, x, y, z) quaternion with w >= 0 of a rotation matrix (3, 3) (Shepperd's method)."""
    m = np.asarray(rot, dtype=float)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] >= m[1, 1] and m[0, 0] >= m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] >= m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0.0 else q


# Quaternion of P @ F = Rz(pi/2): the rotation taking the ENU/FLU pair to NED/FRD.
_Q_RZ_90 = np.array([math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)])
# Conjugation by Rx(pi) = F keeps w and x and flips y and z.
_FLIP_YZ = np.array([1.0, 1.0, -1.0, -1.0])


def quat_paper_to_mavlink(q_enu_flu) -> np.ndarray:
    """Attitude quaternion body FLU -> world ENU  ->  MAVLink ATTITUDE_QUATERNION (FRD -> NED).

    ``R_ned_frd = (P F) (F R_enu_flu F)`` with ``P F = Rz(pi/2)``, so
    ``q_ned_frd = q_rz90 * (w, x, -y, -z)``. Shapes (4,) or (N, 4); the sign is not normalised
    (q and -q are the same attitude), so a continuous input stays continuous.
    """
    return quat_multiply(_Q_RZ_90, _quat(q_enu_flu) * _FLIP_YZ)


def quat_mavlink_to_paper(q_ned_frd) -> np.ndarray:
    """MAVLink attitude quaternion (FRD -> NED) -> paper (FLU -> ENU); inverse of the above."""
    return quat_multiply(quat_conjugate(_Q_RZ_90), _quat(q_ned_frd)) * _FLIP_YZ


# --------------------------------------------------------------------------------------------
# Geodesy: local tangent plane around home
# --------------------------------------------------------------------------------------------


#: The farthest from home [m] a target, waypoint or setpoint may lie: where the local frame's
#: horizontal distances are still within 8 m of the WGS-84 geodesic (0.32 m at 20 km).
MAX_LOCAL_DISTANCE_M = 100_000.0
#: The largest |altitude above home| [m] of a target, waypoint or setpoint.
MAX_LOCAL_ALTITUDE_M = 10_000.0

_WGS84_A = 6378137.0  # semi-major axis [m]
_WGS84_F = 1.0 / 298.257223563
_WGS84_E2 = _WGS84_F * (2.0 - _WGS84_F)  # first eccentricity squared
_MIN_LON_SCALE = 0.01  # cos(latitude) floor near the poles (ArduPilot's longitude_scale)


@functools.lru_cache(maxsize=64)
def _radii_m(lat_deg: float) -> tuple[float, float]:
    """WGS-84 meridian radius M and prime-vertical radius N [m] at ``lat_deg``."""
    s = math.sin(math.radians(lat_deg))
    w = math.sqrt(1.0 - _WGS84_E2 * s * s)
    return _WGS84_A * (1.0 - _WGS84_E2) / w**3, _WGS84_A / w


def _wrap180(angle_deg):
    """Wrap degrees to [-180, 180)."""
    return (np.asarray(angle_deg, dtype=float) + 180.0) % 360.0 - 180.0


def _lon_scale(lat0_deg: float, lat_deg):
    """cos of the mean latitude, held at _MIN_LON_SCALE near the poles."""
    mean = np.radians((lat0_deg + np.asarray(lat_deg, dtype=float)) / 2.0)
    return np.maximum(np.cos(mean), _MIN_LON_SCALE)


def enu_to_geodetic(home: Home, pos_enu_m):
    """Local ENU position [m] around ``home`` -> (lat_deg, lon_deg, alt_amsl_m).

    ``pos_enu_m`` of shape (3,) gives three floats; (N, 3) gives three arrays of shape (N,).
    The local frame is the module docstring's: z is the altitude above home.
    """
    p = _vec3(pos_enu_m)
    m0, n0 = _radii_m(home.lat_deg)
    lat = home.lat_deg + np.degrees(p[..., 1] / m0)
    lon = home.lon_deg + np.degrees(p[..., 0] / (n0 * _lon_scale(home.lat_deg, lat)))
    lon = np.where((lon >= -180.0) & (lon <= 180.0), lon, _wrap180(lon))
    alt = home.alt_amsl_m + p[..., 2]
    if p.ndim == 1:
        return float(lat), float(lon), float(alt)
    return np.asarray(lat, dtype=float), np.asarray(lon, dtype=float), np.asarray(alt, dtype=float)


def geodetic_to_enu(home: Home, lat_deg, lon_deg, alt_amsl_m) -> np.ndarray:
    """(lat_deg, lon_deg, alt_amsl_m) -> local ENU position [m] around ``home``.

    Scalars give shape (3,); arrays of shape (N,) give (N, 3). The inverse of
    :func:`enu_to_geodetic`; z is the altitude above home.
    """
    lat = np.asarray(lat_deg, dtype=float)
    m0, n0 = _radii_m(home.lat_deg)
    north = np.radians(lat - home.lat_deg) * m0
    east = (np.radians(_wrap180(np.asarray(lon_deg, dtype=float) - home.lon_deg)) * n0
            * _lon_scale(home.lat_deg, lat))
    up = np.asarray(alt_amsl_m, dtype=float) - home.alt_amsl_m
    return np.stack([np.asarray(east, float), np.asarray(north, float), np.asarray(up, float)],
                    axis=-1)


# --------------------------------------------------------------------------------------------
# MAVLink integer encodings and headings (only at the MAVLink edge)
# --------------------------------------------------------------------------------------------


def deg_to_e7(angle_deg: float) -> int:
    """Degrees -> MAVLink 1e7-scaled int32 (rounded to nearest). ValueError if out of range."""
    if not math.isfinite(angle_deg):
        raise ValueError(f"latitude/longitude must be finite, got {angle_deg!r}")
    value = round(angle_deg * 1e7)
    if not _INT32_MIN <= value <= _INT32_MAX:
        raise ValueError(f"{angle_deg!r} deg does not fit a 1e7-scaled int32")
    return int(value)


def e7_to_deg(angle_e7: int) -> float:
    """MAVLink 1e7-scaled int -> degrees."""
    return angle_e7 / 1e7


def m_to_mm(length_m: float) -> int:
    """Metres -> millimetres as int (rounded), for GLOBAL_POSITION_INT / GPS_RAW_INT altitudes."""
    if not math.isfinite(length_m):
        raise ValueError(f"length must be finite, got {length_m!r}")
    value = round(length_m * 1000.0)
    if not _INT32_MIN <= value <= _INT32_MAX:
        raise ValueError(f"{length_m!r} m does not fit an int32 in millimetres")
    return int(value)


def mm_to_m(length_mm: int) -> float:
    """Millimetres -> metres."""
    return length_mm / 1000.0


def heading_deg(psi_rad: float) -> float:
    """Compass heading [deg] in [0, 360) (0 = North, clockwise) of the paper yaw psi."""
    hdg = (90.0 - math.degrees(psi_rad)) % 360.0
    return 0.0 if hdg >= 360.0 else hdg  # % can round up to exactly 360.0


def heading_cdeg(psi_rad: float) -> int:
    """GLOBAL_POSITION_INT.hdg: compass heading in centidegrees, 0..35999."""
    return round(heading_deg(psi_rad) * 100.0) % 36000


def vfr_hud_heading_deg(psi_rad: float) -> int:
    """VFR_HUD.heading: compass heading in whole degrees, 0..359."""
    return round(heading_deg(psi_rad)) % 360


def heading_deg_to_psi(heading_deg_: float) -> float:
    """Compass heading [deg] (0 = North, clockwise) -> paper yaw psi [rad] in (-pi, pi]."""
    return wrap_pi(math.pi / 2 - math.radians(heading_deg_))
