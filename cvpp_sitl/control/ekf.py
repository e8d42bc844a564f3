"""The onboard navigation filter on the flight controller's sensors: an error-state Kalman filter.

Sees only what the flight controller's drivers deliver (:mod:`cvpp_sitl.model.avionics`: IMU
samples, GPS fixes with their age, barometer, magnetometer, the motor's RPM, the landing-gear
switch), its own pitch commands, and the declared figures of its sensors (for its noise model);
never the plant's state, the true biases or the noise. Its output has the estimator's layout
(``E_*`` of :mod:`cvpp_sitl.control.estimator`), so the controller and the fault detector fly on
it unchanged.

Filter (the structure of PX4's EKF2 and ArduPilot's EKF3, smaller):

* nominal state: position, velocity (world ENU), attitude quaternion (body FLU → world), gyro
  bias, accelerometer bias, barometer offset; 16 error states (δp, δv, δθ body-frame, δb_g, δb_a,
  δb_baro) with their covariance;
* prediction: every IMU sample integrates the nominal state (bias-corrected rates and specific
  force, gravity); the covariance is propagated once per control period with the mean rate and
  specific force;
* corrections, one scalar at a time with a 5-σ innovation gate (as EK3_*_I_GATE): GPS position and
  velocity against the estimate at the fix's time of validity (a buffer of past estimates covers
  the receiver's lag), barometric altitude (the height source, as ArduPilot's default; GPS
  altitude only with ``gps_height``), magnetic heading (the field
  levelled with the estimated tilt against the declination of the home's field);
* alignment, still on the ground at boot: the IMU averaged over ``align_imu_s`` gives the gyro
  bias (a flight controller's gyro calibration) and roll and pitch, the magnetometer the heading;
  position and velocity are held near their start (ArduPilot's "constant position" mode) until
  the first GPS fix, which resets them; the filter reports ``aligned`` (a pre-arm check) once
  GPS has been fused for ``align_gps_s`` and the position and heading uncertainties are below
  their limits;
* body rates for the controller: the period's mean gyro minus the estimated bias;
* the wind, from the drag the accelerometer feels across the thrust axis (low-passed, inverted
  through eq. (1)'s quadratic drag), for WIND.

A copy of the servo model (lag, rate limit, saturation, the stuck propeller held at c) runs on
the pitch commands, as in the paper-model estimator, for ``E_SERVO_LIMITED`` (anti-windup).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from cvpp_sitl._kernels import njit
from cvpp_sitl.model.avionics import (
    A_BARO_ALT,
    A_BARO_NEW,
    A_GPS_AGE_S,
    A_GPS_FIX,
    A_GPS_NEW,
    A_MAG,
    A_MAG_NEW,
    A_OMEGA0,
    A_ON_GROUND,
    AvionicsParams,
)
from cvpp_sitl.model.params import FaultSpec, VehicleParams
from cvpp_sitl.model.quaternion import qexp, qmul

from .estimator import E_OMEGA0, E_ON_GROUND, E_SERVO_LIMITED, NE

# Nominal state per vehicle.
X_P, X_V, X_Q, X_BG, X_BA, X_BB = 0, 3, 6, 10, 13, 16
NXN = 17
# Error state.
D_P, D_V, D_TH, D_BG, D_BA, D_BB = 0, 3, 6, 9, 12, 15
ND = 16
# Innovation test ratios (innovation² / (gate² · its variance)), per vehicle.
T_VEL, T_POS_H, T_POS_V, T_MAG = range(4)
NT = 4
# Status per vehicle.
S_PHASE = 0  # 0 booting, 1 attitude aligned (no GPS yet), 2 GPS fused
S_GPS_TIME = 1  # seconds of GPS fusion
S_FUSED_GPS = 2  # 1.0 if a GPS fix was fused this period
S_FORCE = 3  # (3) the period's mean specific force, bias-corrected, body FLU [m/s²]
NS = 6


@dataclass(frozen=True)
class EkfConfig:
    """Tuning: margins over the declared sensor figures, gates, alignment limits."""

    noise_margin: float = 3.0  # process noise = this x the IMU's declared densities
    gate_sigma: float = 5.0  # innovations beyond this many σ are rejected (EK3_*_I_GATE)
    constant_position_m: float = 0.5  # σ of the pseudo-measurement before the first GPS fix
    align_gps_s: float = 1.0  # GPS fused this long before the filter counts as aligned
    align_position_std_m: float = 5.0  # ... and horizontal position σ below this
    align_heading_std_rad: float = 0.1  # ... and heading σ below this
    heading_noise_margin: float = 2.0  # magnetic heading variance margin (tilt, offsets)
    align_imu_s: float = 0.5  # IMU averaged at boot, still on the ground (gyro bias, level)
    wind_filter_s: float = 5.0  # low-pass of the drag the wind estimate is inverted from
    gps_height: bool = False  # fuse GPS altitude too (ArduPilot's default height is the baro)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool):
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"ekf {f.name} must be a finite number > 0, got {v!r}")


@njit(cache=True)
def _rot(q0, q1, q2, q3, R):
    R[0, 0] = 1 - 2 * (q2 * q2 + q3 * q3)
    R[0, 1] = 2 * (q1 * q2 - q0 * q3)
    R[0, 2] = 2 * (q1 * q3 + q0 * q2)
    R[1, 0] = 2 * (q1 * q2 + q0 * q3)
    R[1, 1] = 1 - 2 * (q1 * q1 + q3 * q3)
    R[1, 2] = 2 * (q2 * q3 - q0 * q1)
    R[2, 0] = 2 * (q1 * q3 - q0 * q2)
    R[2, 1] = 2 * (q2 * q3 + q0 * q1)
    R[2, 2] = 1 - 2 * (q1 * q1 + q2 * q2)


@njit(cache=True)
def _inject(x, dx):
    """Add the error state dx (16,) to the nominal state x (17,) (ESKF reset)."""
    for j in range(3):
        x[X_P + j] += dx[D_P + j]
        x[X_V + j] += dx[D_V + j]
        x[X_BG + j] += dx[D_BG + j]
        x[X_BA + j] += dx[D_BA + j]
    x[X_BB] += dx[D_BB]
    e0, e1, e2, e3 = qexp(dx[D_TH], dx[D_TH + 1], dx[D_TH + 2])
    a0, a1, a2, a3 = qmul(x[6], x[7], x[8], x[9], e0, e1, e2, e3)
    qn = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
    x[6] = a0 / qn
    x[7] = a1 / qn
    x[8] = a2 / qn
    x[9] = a3 / qn


@njit(cache=True)
def _scalar_update(x, P, h, y, r, gate, ph, dx):
    """Fuse one scalar measurement: innovation y, row h (16,), variance r. Returns the test ratio
    y²/(gate² s); the update is skipped when it exceeds 1."""
    s = r
    for i in range(ND):
        acc = 0.0
        for j in range(ND):
            acc += P[i, j] * h[j]
        ph[i] = acc
    for i in range(ND):
        s += h[i] * ph[i]
    ratio = y * y / (gate * gate * s)
    if ratio > 1.0:
        return ratio
    for i in range(ND):
        dx[i] = ph[i] / s * y
    for i in range(ND):
        ki = ph[i] / s
        for j in range(ND):
            P[i, j] -= ki * ph[j]
    # keep P symmetric
    for i in range(ND):
        for j in range(i + 1, ND):
            v = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = v
            P[j, i] = v
    _inject(x, dx)
    return ratio


@njit(cache=True)
def _clip(v, lo, hi):
    return lo if v < lo else (hi if v > hi else v)


@njit(cache=True)
def ekf_kernel(imu, frame, xs, Ps, hist_p, hist_v, k_hist, dt_imu, cfg, qd, mag_ref,
               status, ratios, rates, scratch, align):
    """One control update for N vehicles: predict with the IMU samples (k, N, 6), correct with
    the frame (N, NA). xs (N, 17), Ps (N, 16, 16), hist_p / hist_v (N, H, 3) past estimates
    (k_hist the ring index of the newest), cfg (10,) see Ekf._cfg, qd (16,) process noise
    densities² per error state, mag_ref (3,) Earth field (world), status (N, NS), ratios (N, NT),
    rates (N, 3) output body rates, scratch (N, 16, 51), align (N, 7) boot IMU sums and count."""
    g = cfg[0]
    gate = cfg[1]
    r_pos_h = cfg[2]
    r_pos_v = cfg[3]
    r_vel = cfg[4]
    r_baro = cfg[5]
    r_mag = cfg[6]
    r_const = cfg[7]
    dt_ctl = cfg[8]
    nk = imu.shape[0]
    H = hist_p.shape[1]
    ref_ang = math.atan2(mag_ref[1], mag_ref[0])
    for n in range(xs.shape[0]):
        x = xs[n]
        P = Ps[n]
        st = status[n]
        sc = scratch[n]
        R = sc[:, 0:3][0:3]
        F = sc[:, 3:19]
        FP = sc[:, 19:35]
        h = sc[0, 35:51]
        ph = sc[1, 35:51]
        dx = sc[2, 35:51]
        z = frame[n]
        st[S_FUSED_GPS] = 0.0
        # -- boot: the vehicle is still; average the IMU for the gyro bias (the gyro calibration
        # of a flight controller at boot) and the level, then the heading from the magnetometer
        if st[S_PHASE] == 0.0:
            acc = align[n]
            for i in range(nk):
                for j in range(6):
                    acc[j] += imu[i, n, j]
                acc[6] += 1.0
            if acc[6] < cfg[14] or nk == 0:
                continue
            cnt = acc[6]
            ax = acc[3] / cnt
            ay = acc[4] / cnt
            az = acc[5] / cnt
            roll = math.atan2(ay, az)
            pitch = math.atan2(-ax, math.sqrt(ay * ay + az * az))
            cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
            cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
            x[6] = cr * cp
            x[7] = sr * cp
            x[8] = cr * sp
            x[9] = -sr * sp
            _rot(x[6], x[7], x[8], x[9], R)
            m0 = R[0, 0] * z[A_MAG.start] + R[0, 1] * z[A_MAG.start + 1] + R[0, 2] * z[
                A_MAG.start + 2]
            m1 = R[1, 0] * z[A_MAG.start] + R[1, 1] * z[A_MAG.start + 1] + R[1, 2] * z[
                A_MAG.start + 2]
            yaw = ref_ang - math.atan2(m1, m0)
            c0, c1, c2, c3 = math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)
            q0, q1, q2, q3 = qmul(c0, c1, c2, c3, x[6], x[7], x[8], x[9])
            x[6], x[7], x[8], x[9] = q0, q1, q2, q3
            for j in range(3):
                x[X_P + j] = 0.0
                x[X_V + j] = 0.0
                x[X_BG + j] = acc[j] / cnt  # still: the mean rate is the bias
                x[X_BA + j] = 0.0
            x[X_P + 2] = z[A_BARO_ALT]
            x[X_BB] = 0.0
            for i in range(ND):
                for j in range(ND):
                    P[i, j] = 0.0
            for j in range(3):
                P[D_P + j, D_P + j] = cfg[9] ** 2
                P[D_V + j, D_V + j] = 0.5 ** 2
                # levelled by the accelerometer: its bias is the tilt's uncertainty
                P[D_TH + j, D_TH + j] = (cfg[11] / g) ** 2 + 1e-6
                P[D_BG + j, D_BG + j] = cfg[10] ** 2 / cnt + 1e-10
                P[D_BA + j, D_BA + j] = cfg[11] ** 2
            P[D_TH + 2, D_TH + 2] = 0.05 ** 2
            P[D_BB, D_BB] = 0.0  # height from the barometer (the offset is not observed)
            st[S_PHASE] = 1.0
            for i in range(H):
                for j in range(3):
                    hist_p[n, i, j] = x[X_P + j]
                    hist_v[n, i, j] = x[X_V + j]
            rates[n, 0] = 0.0
            rates[n, 1] = 0.0
            rates[n, 2] = 0.0
            continue
        # -- prediction: integrate every IMU sample
        wx = 0.0
        wy = 0.0
        wz = 0.0
        fx = 0.0
        fy = 0.0
        fz = 0.0
        for i in range(nk):
            gx = imu[i, n, 0] - x[X_BG]
            gy = imu[i, n, 1] - x[X_BG + 1]
            gz = imu[i, n, 2] - x[X_BG + 2]
            bx = imu[i, n, 3] - x[X_BA]
            by = imu[i, n, 4] - x[X_BA + 1]
            bz = imu[i, n, 5] - x[X_BA + 2]
            wx += gx
            wy += gy
            wz += gz
            fx += bx
            fy += by
            fz += bz
            # attitude at mid-sample for the specific force
            d0, d1, d2, d3 = qexp(0.5 * gx * dt_imu, 0.5 * gy * dt_imu, 0.5 * gz * dt_imu)
            m0, m1, m2, m3 = qmul(x[6], x[7], x[8], x[9], d0, d1, d2, d3)
            _rot(m0, m1, m2, m3, R)
            awx = R[0, 0] * bx + R[0, 1] * by + R[0, 2] * bz
            awy = R[1, 0] * bx + R[1, 1] * by + R[1, 2] * bz
            awz = R[2, 0] * bx + R[2, 1] * by + R[2, 2] * bz - g
            x[X_P] += x[X_V] * dt_imu + 0.5 * awx * dt_imu * dt_imu
            x[X_P + 1] += x[X_V + 1] * dt_imu + 0.5 * awy * dt_imu * dt_imu
            x[X_P + 2] += x[X_V + 2] * dt_imu + 0.5 * awz * dt_imu * dt_imu
            x[X_V] += awx * dt_imu
            x[X_V + 1] += awy * dt_imu
            x[X_V + 2] += awz * dt_imu
            d0, d1, d2, d3 = qexp(gx * dt_imu, gy * dt_imu, gz * dt_imu)
            a0, a1, a2, a3 = qmul(x[6], x[7], x[8], x[9], d0, d1, d2, d3)
            qn = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
            x[6] = a0 / qn
            x[7] = a1 / qn
            x[8] = a2 / qn
            x[9] = a3 / qn
        if nk > 0:
            wx /= nk
            wy /= nk
            wz /= nk
            fx /= nk
            fy /= nk
            fz /= nk
        rates[n, 0] = wx
        rates[n, 1] = wy
        rates[n, 2] = wz
        st[S_FORCE] = fx
        st[S_FORCE + 1] = fy
        st[S_FORCE + 2] = fz
        T = nk * dt_imu
        _rot(x[6], x[7], x[8], x[9], R)
        # F = I + A T (first order)
        for i in range(ND):
            for j in range(ND):
                F[i, j] = 1.0 if i == j else 0.0
        for j in range(3):
            F[D_P + j, D_V + j] = T
            F[D_TH + j, D_BG + j] = -T
            for i in range(3):
                F[D_V + i, D_BA + j] = -R[i, j] * T
        # −R [f]× : column k of [f]× ...
        for i in range(3):
            # (R [f]×)[i, :] = R[i, :] x-product form
            c0 = R[i, 1] * fz - R[i, 2] * fy
            c1 = R[i, 2] * fx - R[i, 0] * fz
            c2 = R[i, 0] * fy - R[i, 1] * fx
            F[D_V + i, D_TH] = -c0 * T
            F[D_V + i, D_TH + 1] = -c1 * T
            F[D_V + i, D_TH + 2] = -c2 * T
        # −[ω]× on δθ
        F[D_TH, D_TH + 1] += wz * T
        F[D_TH, D_TH + 2] += -wy * T
        F[D_TH + 1, D_TH] += -wz * T
        F[D_TH + 1, D_TH + 2] += wx * T
        F[D_TH + 2, D_TH] += wy * T
        F[D_TH + 2, D_TH + 1] += -wx * T
        # P = F P Fᵀ + Q
        for i in range(ND):
            for j in range(ND):
                acc = 0.0
                for k in range(ND):
                    acc += F[i, k] * P[k, j]
                FP[i, j] = acc
        for i in range(ND):
            for j in range(i, ND):
                acc = 0.0
                for k in range(ND):
                    acc += FP[i, k] * F[j, k]
                P[i, j] = acc
                P[j, i] = acc
        for i in range(ND):
            P[i, i] += qd[i] * T
        # history (estimates at control times) for the GPS lag
        kh = (k_hist + 1) % H
        for j in range(3):
            hist_p[n, kh, j] = x[X_P + j]
            hist_v[n, kh, j] = x[X_V + j]
        # -- corrections
        for i in range(ND):
            h[i] = 0.0
        if z[A_GPS_NEW] > 0.5 and z[A_GPS_FIX] > 0.5:
            back = int(round(z[A_GPS_AGE_S] / dt_ctl))
            if back > H - 1:
                back = H - 1
            kb = (kh - back) % H
            if st[S_PHASE] == 1.0:
                # first fix: reset position and velocity to it
                for j in range(3):
                    x[X_P + j] += z[1 + j] - hist_p[n, kb, j]
                    x[X_V + j] += z[4 + j] - hist_v[n, kb, j]
                    for i in range(ND):
                        P[D_P + j, i] = 0.0
                        P[i, D_P + j] = 0.0
                        P[D_V + j, i] = 0.0
                        P[i, D_V + j] = 0.0
                if cfg[15] == 0.0:
                    x[X_P + 2] -= z[3] - hist_p[n, kb, 2]  # keep the barometric height
                P[D_P, D_P] = r_pos_h
                P[D_P + 1, D_P + 1] = r_pos_h
                P[D_P + 2, D_P + 2] = r_pos_v if cfg[15] != 0.0 else r_baro
                for j in range(3):
                    P[D_V + j, D_V + j] = r_vel
                st[S_PHASE] = 2.0
            else:
                worst = 0.0
                for j in range(3):
                    # velocity (against the estimate when the fix was valid)
                    h[D_V + j] = 1.0
                    innov = z[4 + j] - hist_v[n, kb, j]
                    ratio = _scalar_update(x, P, h, innov, r_vel, gate, ph, dx)
                    h[D_V + j] = 0.0
                    worst = max(worst, ratio)
                ratios[n, T_VEL] = worst
                worst = 0.0
                for j in range(3):
                    h[D_P + j] = 1.0
                    innov = z[1 + j] - hist_p[n, kb, j]
                    if j == 2 and cfg[15] == 0.0:
                        h[D_P + j] = 0.0
                        continue  # height from the barometer (EK3_SRC1_POSZ = baro)
                    ratio = _scalar_update(x, P, h, innov, r_pos_v if j == 2 else r_pos_h, gate,
                                           ph, dx)
                    h[D_P + j] = 0.0
                    if j < 2:
                        worst = max(worst, ratio)
                ratios[n, T_POS_H] = worst
            st[S_GPS_TIME] += z[A_GPS_AGE_S] * 0.0 + 1.0 / cfg[13]
            st[S_FUSED_GPS] = 1.0
        elif st[S_PHASE] == 1.0:
            # constant position (and, on the ground, zero velocity) until the first fix
            for j in range(2):
                h[D_P + j] = 1.0
                _scalar_update(x, P, h, -x[X_P + j], r_const, 1e6, ph, dx)
                h[D_P + j] = 0.0
            if z[A_ON_GROUND] > 0.5:
                for j in range(3):
                    h[D_V + j] = 1.0
                    _scalar_update(x, P, h, -x[X_V + j], 0.05, 1e6, ph, dx)
                    h[D_V + j] = 0.0
        if z[A_BARO_NEW] > 0.5:
            h[D_P + 2] = 1.0
            h[D_BB] = 1.0
            innov = z[A_BARO_ALT] - (x[X_P + 2] + x[X_BB])
            ratios[n, T_POS_V] = _scalar_update(x, P, h, innov, r_baro, gate, ph, dx)
            h[D_P + 2] = 0.0
            h[D_BB] = 0.0
        if z[A_MAG_NEW] > 0.5:
            _rot(x[6], x[7], x[8], x[9], R)
            mb0 = z[A_MAG.start]
            mb1 = z[A_MAG.start + 1]
            mb2 = z[A_MAG.start + 2]
            m0 = R[0, 0] * mb0 + R[0, 1] * mb1 + R[0, 2] * mb2
            m1 = R[1, 0] * mb0 + R[1, 1] * mb1 + R[1, 2] * mb2
            innov = ref_ang - math.atan2(m1, m0)
            innov = (innov + math.pi) % (2.0 * math.pi) - math.pi
            for j in range(3):
                h[D_TH + j] = R[2, j]
            ratios[n, T_MAG] = _scalar_update(x, P, h, innov, r_mag, gate, ph, dx)
            for j in range(3):
                h[D_TH + j] = 0.0
        # the history entry of now is the corrected estimate
        for j in range(3):
            hist_p[n, kh, j] = x[X_P + j]
            hist_v[n, kh, j] = x[X_V + j]


#: alignment_kernel's verdicts (0 = aligned)
_ALIGNMENT_TEXT = ("", "waiting for the IMU", "waiting for a GPS fix", "fusing GPS",
                   "position uncertain ({:.1f} m)", "heading uncertain ({:.2f} rad)",
                   "not finite")


@njit(cache=True)
def alignment_kernel(status, P, xs, gps_s, pos_std_max, head_std_max):
    """The first failed alignment check over every vehicle, as Ekf._alignment_failure_numpy
    makes it: (code into _ALIGNMENT_TEXT, the worst σ for codes 4 and 5). One compiled call:
    telemetry asks each poll (issue 14)."""
    n = status.shape[0]
    for i in range(n):
        if status[i, S_PHASE] < 1.0:
            return 1, 0.0
    for i in range(n):
        if status[i, S_PHASE] < 2.0:
            return 2, 0.0
    for i in range(n):
        if status[i, S_GPS_TIME] < gps_s:
            return 3, 0.0
    worst, bad = -np.inf, False
    for i in range(n):
        v = np.sqrt(max(P[i, D_P, D_P], P[i, D_P + 1, D_P + 1]))
        bad |= v > pos_std_max
        worst = max(worst, v)
    if bad:
        return 4, worst
    R = np.empty((3, 3))
    worst, bad = -np.inf, False
    for i in range(n):
        _rot(xs[i, X_Q], xs[i, X_Q + 1], xs[i, X_Q + 2], xs[i, X_Q + 3], R)
        h = R[2]
        ph = np.zeros(3)
        for a in range(3):
            for b in range(3):
                ph[b] += h[a] * P[i, D_TH + a, D_TH + b]
        v = math.sqrt(max(0.0, ph[0] * h[0] + ph[1] * h[1] + ph[2] * h[2]))
        bad |= v > head_std_max
        worst = max(worst, v)
    if bad:
        return 5, worst
    for i in range(n):
        for j in range(xs.shape[1]):
            if not np.isfinite(xs[i, j]):
                return 6, 0.0
    return 0, 0.0


@njit(cache=True)
def servo_kernel(cmd, pitch, asat, decay, dmax, stuck, c_stuck, limited):
    """The onboard servo model over one period: pitch (N, 4) updated in place; limited (N,).

    stuck (N,) the believed stuck propeller per vehicle (0-based, −1 none), c_stuck (N,) [rad].
    """
    for n in range(cmd.shape[0]):
        lim = 0.0
        for i in range(4):
            if i == stuck[n]:
                pitch[n, i] = c_stuck[n]
                continue
            target = _clip(cmd[n, i], -asat, asat)
            lagged = target + (pitch[n, i] - target) * decay
            if abs(lagged - pitch[n, i]) > dmax:
                lim = 1.0
            pitch[n, i] += _clip(lagged - pitch[n, i], -dmax, dmax)
        limited[n] = lim


@njit(cache=True)
def output_kernel(xs, rates, frame, limited, est, euler):
    """The estimate in the estimator's layout (E_*) and its Euler angles (logs, telemetry)."""
    for n in range(xs.shape[0]):
        x = xs[n]
        e = est[n]
        for j in range(10):
            e[j] = x[j]
        for j in range(3):
            e[10 + j] = rates[n, j]
        e[E_OMEGA0] = frame[n, A_OMEGA0]
        e[E_ON_GROUND] = frame[n, A_ON_GROUND]
        e[E_SERVO_LIMITED] = limited[n]
        qw, qx, qy, qz = x[6], x[7], x[8], x[9]
        euler[n, 0] = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
        euler[n, 1] = math.asin(_clip(2.0 * (qw * qy - qz * qx), -1.0, 1.0))
        euler[n, 2] = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


@njit(cache=True)
def wind_kernel(xs, status, frame, mass, kb, k, drag_lp, wind, valid):
    """The onboard wind estimate of N vehicles (see :meth:`Ekf._estimate_wind`)."""
    R = np.empty((3, 3))
    for n in range(xs.shape[0]):
        if frame[n, A_ON_GROUND] > 0.5 or status[n, S_PHASE] < 2.0:
            continue
        x = xs[n]
        _rot(x[6], x[7], x[8], x[9], R)
        fx = status[n, S_FORCE]
        fy = status[n, S_FORCE + 1]
        for j in range(2):
            d = mass * (R[j, 0] * fx + R[j, 1] * fy)  # drag, world axis j (thrust axis left out)
            drag_lp[n, j] += k * (d - drag_lp[n, j])
            a = -math.copysign(math.sqrt(abs(drag_lp[n, j]) / kb), drag_lp[n, j])
            wind[n, j] = x[X_V + j] - a
        wind[n, 2] = 0.0
        valid[n] = True


@njit(cache=True)
def update_kernel(imu, frame, k_hist, k_wind, xs, Ps, hist_p, hist_v, dt_imu, cfg, qd, mag_ref,
                  status, ratios, rates, scratch, align, cmd, pitch, asat, decay, dmax, stuck,
                  c_stuck, limited, est, euler, wind_on, mass, kb, drag_lp, wind, valid):
    """One :meth:`Ekf.update` in one call: ekf_kernel, the history ring's index (returned),
    servo_kernel, output_kernel and (``wind_on``) wind_kernel with gain ``k_wind``."""
    ekf_kernel(imu, frame, xs, Ps, hist_p, hist_v, k_hist, dt_imu, cfg, qd, mag_ref, status,
               ratios, rates, scratch, align)
    if imu.shape[0] > 0:  # the ring of past estimates advances once per period
        k_hist = (k_hist + 1) % hist_p.shape[1]
    servo_kernel(cmd, pitch, asat, decay, dmax, stuck, c_stuck, limited)
    output_kernel(xs, rates, frame, limited, est, euler)
    if wind_on:
        wind_kernel(xs, status, frame, mass, kb, k_wind, drag_lp, wind, valid)
    return k_hist


class Ekf:
    """The navigation filter for N vehicles (same interface as :class:`Estimator`).

    Per control update: :meth:`update` with the IMU samples since the last one (k, N, 6) and the
    sensor frame (N, NA) of :class:`cvpp_sitl.model.avionics.Avionics`; then :meth:`command`
    with the pitch commands sent. ``sensors`` is what the flight controller knows of its
    sensors (their declared figures), not the sensors themselves.
    """

    def __init__(self, vehicle: VehicleParams, sensors: AvionicsParams | None = None, *,
                 n: int = 1, physics_hz: int = 1000, control_hz: int = 250,
                 config: EkfConfig | None = None):
        self.vehicle = vehicle
        self.sensors = sp = sensors or AvionicsParams()
        self.config = c = config or EkfConfig()
        self.n = n
        self.dt_s = 1.0 / control_hz
        self.dt_imu_s = 1.0 / physics_hz
        imu, gps = sp.imu, sp.gps
        m = c.noise_margin
        qd = np.zeros(ND)
        qd[D_V:D_V + 3] = (m * imu.accel_noise_density_m_s2_rt_hz) ** 2
        qd[D_TH:D_TH + 3] = (m * imu.gyro_noise_density_rad_s_rt_hz) ** 2
        qd[D_BG:D_BG + 3] = (m * imu.gyro_bias_walk_rad_s_rt_s) ** 2
        qd[D_BA:D_BA + 3] = (m * imu.accel_bias_walk_m_s2_rt_s) ** 2
        qd[D_BB] = (m * sp.baro.drift_m_rt_s) ** 2 + 1e-6
        # model errors the IMU does not see (thrust, drag, none of it used here): none; the
        # margin covers the discretisation
        self._qd = qd
        h_std, v_std = gps.declared_position_std_m
        field_h = sp.mag.field_gauss * math.cos(math.radians(sp.mag.inclination_deg))
        mag_std = c.heading_noise_margin * math.hypot(sp.mag.noise_gauss,
                                                      sp.mag.offset_gauss) / field_h
        self._cfg = np.array([
            vehicle.gravity_m_s2, c.gate_sigma, h_std**2, v_std**2,
            max(gps.velocity_noise_m_s, 0.02) ** 2, max(sp.baro.noise_m, 0.02) ** 2,
            max(mag_std, 0.005) ** 2, c.constant_position_m**2, self.dt_s,
            1.0,  # initial position σ [m] (alignment)
            # the boot calibration's accuracy per sample: the gyro's white σ at the IMU rate
            max(imu.gyro_noise_density_rad_s_rt_hz * math.sqrt(physics_hz / 2), 1e-6),
            max(imu.accel_bias_turn_on_m_s2, 1e-3),
            max(v_std, 1.0),  # (unused: initial baro offset σ [m])
            float(gps.rate_hz),
            max(1.0, round(c.align_imu_s * physics_hz)),  # IMU samples averaged at boot
            1.0 if c.gps_height else 0.0,
        ])
        self._mag_ref = sp.mag.field_enu_gauss
        hist = max(4, int(math.ceil(gps.lag_ms * 1e-3 / self.dt_s)) + 4)
        self.xs = np.zeros((n, NXN))
        self.xs[:, X_Q] = 1.0
        self.P = np.zeros((n, ND, ND))
        self._hist_p = np.zeros((n, hist, 3))
        self._hist_v = np.zeros((n, hist, 3))
        self._k_hist = 0
        self.status = np.zeros((n, NS))
        self._updates = 0  # update() and reset() calls (the alignment verdict's key)
        self._alignment_key: tuple | None = None
        self._alignment: str | None = None
        self.ratios = np.zeros((n, NT))
        self.rates = np.zeros((n, 3))
        self._scratch = np.zeros((n, ND, 51))
        self._align = np.zeros((n, 7))
        self._drag_lp = np.zeros((n, 3))
        #: the onboard wind estimate, world ENU [m/s] (horizontal), valid once airborne
        self.wind_enu_m_s = np.zeros((n, 3))
        self._wind_valid = np.zeros(n, dtype=bool)
        self.est = np.zeros((n, NE))
        self.est[:, 6] = 1.0
        self.euler = np.zeros((n, 3))
        self._pitch = np.zeros((n, 4))
        self._cmd = np.zeros((n, 4))
        self._limited = np.zeros(n)
        v = vehicle
        self._decay = (math.exp(-2.0 * math.pi * v.servo_cutoff_hz * self.dt_s)
                       if v.servo_cutoff_hz > 0 else 0.0)
        self._asat = v.pitch_limit_rad
        self._dmax = v.pitch_rate_limit_rad_s * self.dt_s
        self._stuck = np.full(n, -1, dtype=np.int64)  # the servo model's belief per vehicle
        self._c = np.zeros(n)
        # update()'s arguments of update_kernel after (imu, frame, k_hist, k_wind): the arrays
        # are only ever changed in place (issue 14: one compiled call per update, its
        # arguments not looked up one by one)
        self._update_args = (
            self.xs, self.P, self._hist_p, self._hist_v, self.dt_imu_s, self._cfg, self._qd,
            self._mag_ref, self.status, self.ratios, self.rates, self._scratch, self._align,
            self._cmd, self._pitch, self._asat, self._decay, self._dmax, self._stuck, self._c,
            self._limited, self.est, self.euler, v.drag_linear_n_s2_m2 > 0.0, v.mass_kg,
            v.drag_linear_n_s2_m2, self._drag_lp, self.wind_enu_m_s, self._wind_valid)
        self._warm_up()

    def _warm_up(self) -> None:
        from cvpp_sitl.model.avionics import NA

        xs = np.zeros((1, NXN))
        xs[0, X_Q] = 1.0
        frame = np.zeros((1, NA))
        for k in range(2):
            ekf_kernel(np.zeros((k, 1, 6)) + np.array([0, 0, 0, 0, 0, 10.0]), frame, xs,
                       np.zeros((1, ND, ND)), np.zeros((1, 8, 3)), np.zeros((1, 8, 3)), 0,
                       1e-3, self._cfg, self._qd, self._mag_ref, np.zeros((1, NS)),
                       np.zeros((1, NT)), np.zeros((1, 3)), np.zeros((1, ND, 51)),
                       np.zeros((1, 7)))
        wind_kernel(np.zeros((1, NXN)) + np.eye(1, NXN, X_Q), np.zeros((1, NS)), frame, 1.0,
                    0.01, 0.1, np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1, dtype=np.bool_))
        servo_kernel(np.zeros((1, 4)), np.zeros((1, 4)), 0.3, 0.5, 0.1,
                     np.full(1, -1, dtype=np.int64), np.zeros(1), np.zeros(1))
        for k in range(2):  # update_kernel on copies (this filter's state stays as it is)
            a = tuple(x.copy() if isinstance(x, np.ndarray) else x for x in self._update_args)
            imu = np.zeros((k, self.n, 6)) + np.array([0, 0, 0, 0, 0, 10.0])
            update_kernel(imu, np.zeros((self.n, NA)), 0, 0.1, *a)

    # --- the estimator's interface ---------------------------------------------------------
    def set_fault(self, fault: FaultSpec | None, index: int | None = None) -> None:
        """The servo model of vehicle ``index`` (all when None) holds the stuck propeller at its
        angle: the onboard belief (known, as in the paper, or a fault detector's)."""
        if fault is not None and fault.angle_rad is None:
            raise ValueError("the estimator needs the stuck angle (FaultSpec.angle_rad)")
        sel = slice(None) if index is None else index
        self._stuck[sel] = -1 if fault is None else fault.prop - 1
        self._c[sel] = 0.0 if fault is None else float(fault.angle_rad)

    def set_beliefs(self, props: np.ndarray, angles_rad: np.ndarray) -> None:
        """Every vehicle's servo-model belief at once: ``props`` (N,) 0 = none or 1..4,
        ``angles_rad`` (N,) the stuck angles."""
        self._stuck[:] = np.asarray(props, dtype=np.int64) - 1
        self._c[:] = np.where(self._stuck >= 0, angles_rad, 0.0)

    def reset(self) -> None:
        """Forget the estimate: the next updates align again from the sensors."""
        self.status[:] = 0.0
        self._align[:] = 0.0
        self._updates += 1

    def command(self, pitch_cmd_rad: np.ndarray) -> None:
        self._cmd[:] = pitch_cmd_rad

    @property
    def aligned(self) -> bool:
        """True once every vehicle's filter has fused GPS long enough and its position and
        heading are known well enough (a pre-arm check, as ArduPilot's "EKF not ready")."""
        return self.alignment_failure() is None

    def alignment_failure(self) -> str | None:
        # The verdict changes only with update() and reset(): telemetry asks several times per
        # period (issue 14), so it is remembered until the next one.
        key = self._alignment_key
        if key is None or key[0] != self._updates or key[1] is not self.config:
            self._alignment = self._alignment_failure()
            self._alignment_key = (self._updates, self.config)
        return self._alignment

    def _alignment_failure(self) -> str | None:
        c = self.config
        code, worst = alignment_kernel(self.status, self.P, self.xs, c.align_gps_s,
                                       c.align_position_std_m, c.align_heading_std_rad)
        return _ALIGNMENT_TEXT[code].format(worst) if code else None

    def _alignment_failure_numpy(self) -> str | None:
        """:meth:`_alignment_failure` in numpy, the reference its kernel is tested against."""
        c = self.config
        if np.any(self.status[:, S_PHASE] < 1.0):
            return "waiting for the IMU"
        if np.any(self.status[:, S_PHASE] < 2.0):
            return "waiting for a GPS fix"
        if np.any(self.status[:, S_GPS_TIME] < c.align_gps_s):
            return "fusing GPS"
        pos_std = np.sqrt(np.maximum(self.P[:, D_P, D_P], self.P[:, D_P + 1, D_P + 1]))
        if np.any(pos_std > c.align_position_std_m):
            return f"position uncertain ({float(pos_std.max()):.1f} m)"
        head = self._heading_std()
        if np.any(head > c.align_heading_std_rad):
            return f"heading uncertain ({float(head.max()):.2f} rad)"
        if not np.all(np.isfinite(self.xs)):
            return "not finite"
        return None

    def _heading_std(self) -> np.ndarray:
        out = np.empty(self.n)
        R = np.empty((3, 3))
        for n in range(self.n):
            q = self.xs[n, X_Q:X_Q + 4]
            _rot(q[0], q[1], q[2], q[3], R)
            h = R[2]
            out[n] = math.sqrt(max(0.0, h @ self.P[n, D_TH:D_TH + 3, D_TH:D_TH + 3] @ h))
        return out

    def update(self, now_us: int, imu: np.ndarray, frame: np.ndarray) -> np.ndarray:
        """Filter the IMU samples (k, N, 6) and the frame (N, NA); returns est (N, NE).

        One compiled call (issue 14): the filter (ekf_kernel), the ring of past estimates, the
        servo model (servo_kernel), the output (output_kernel) and the wind estimate
        (wind_kernel, see :meth:`_estimate_wind`), as :meth:`_update_by_kernel` calls them."""
        self._updates += 1
        self._k_hist = update_kernel(imu, frame, self._k_hist,
                                     min(1.0, self.dt_s / self.config.wind_filter_s),
                                     *self._update_args)
        return self.est

    def _update_by_kernel(self, now_us: int, imu: np.ndarray, frame: np.ndarray) -> np.ndarray:
        """:meth:`update` kernel by kernel (the reference tests/test_estimator.py compares)."""
        self._updates += 1
        ekf_kernel(imu, frame, self.xs, self.P, self._hist_p, self._hist_v, self._k_hist,
                   self.dt_imu_s, self._cfg, self._qd, self._mag_ref, self.status, self.ratios,
                   self.rates, self._scratch, self._align)
        if imu.shape[0] > 0:  # the ring of past estimates advances once per period
            self._k_hist = (self._k_hist + 1) % self._hist_p.shape[1]
        servo_kernel(self._cmd, self._pitch, self._asat, self._decay, self._dmax, self._stuck,
                     self._c, self._limited)
        output_kernel(self.xs, self.rates, frame, self._limited, self.est, self.euler)
        self._estimate_wind(frame)
        return self.est

    def _estimate_wind(self, frame: np.ndarray) -> None:
        """The wind from the drag the accelerometer feels (ArduPilot's multicopter drag method).

        The thrust acts along body z only, so the body-x/y specific force is the drag of eq. (1)
        over m: D = −k_β a|a| per world axis with a = v − w the air-relative velocity. Low-passed
        (``wind_filter_s``) in the world frame, inverted for a, and w = v − a. Only while
        airborne and aligned (on the ground the gear's reaction is in the accelerometer too).
        """
        v = self.vehicle
        if v.drag_linear_n_s2_m2 <= 0.0:
            return
        wind_kernel(self.xs, self.status, frame, v.mass_kg, v.drag_linear_n_s2_m2,
                    min(1.0, self.dt_s / self.config.wind_filter_s), self._drag_lp,
                    self.wind_enu_m_s, self._wind_valid)

    # --- what telemetry reads (EKF_STATUS_REPORT, logs) ------------------------------------
    @property
    def gyro_bias_rad_s(self) -> np.ndarray:
        return self.xs[:, X_BG:X_BG + 3]

    @property
    def accel_bias_m_s2(self) -> np.ndarray:
        return self.xs[:, X_BA:X_BA + 3]

    def position_std_m(self) -> np.ndarray:
        """(N, 3) σ of the position estimate."""
        return np.sqrt(np.maximum(np.diagonal(self.P, axis1=1, axis2=2)[:, D_P:D_P + 3], 0.0))

    def velocity_std_m_s(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diagonal(self.P, axis1=1, axis2=2)[:, D_V:D_V + 3], 0.0))
