"""Stick modes, CIRCLE, SMART_RTL's path, auto-yaw and THROW as pure reference generators."""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from cvpp_sitl.autopilot.circle import OPT_FACE_TRAVEL, CircleConfig, CircleNav
from cvpp_sitl.autopilot.mission import VehicleView
from cvpp_sitl.autopilot.pilot import (
    GROUND_IDLE_DEPTH_M,
    Acro,
    AltHold,
    Loiter,
    PilotConfig,
    PilotContext,
    PosHold,
    PosHoldState,
    Stabilize,
    climb_rate_m_s,
    collective,
    stick_lean,
    to_world,
)
from cvpp_sitl.autopilot.rc import Sticks
from cvpp_sitl.autopilot.smart_rtl import PathRecorder, SmartRtlConfig, simplify
from cvpp_sitl.autopilot.throw import ThrowConfig, ThrowMode, ThrowStage
from cvpp_sitl.autopilot.vocabulary import CopterMode
from cvpp_sitl.autopilot.yaw import AutoYaw

CFG = PilotConfig()
DT = 0.02


def view(x=0.0, y=0.0, z=5.0, vx=0.0, vy=0.0, vz=0.0, ground=False):
    return VehicleView(np.array([x, y, z]), np.array([vx, vy, vz]), ground)


CENTRED = Sticks()


def ctx(sticks=CENTRED, v=None, yaw=0.0, frame=None, controllable=True, t_us=0):
    return PilotContext(t_us, DT, v or view(), sticks, yaw, yaw if frame is None else frame,
                        controllable)


def test_throttle_curves_and_lean_limits():
    assert climb_rate_m_s(0.5, CFG) == 0.0 and climb_rate_m_s(0.59, CFG) == 0.0  # THR_DZ
    assert climb_rate_m_s(1.0, CFG) == pytest.approx(1.5)  # PILOT_SPEED_UP, clipped to 1.5
    assert climb_rate_m_s(0.0, CFG) == pytest.approx(-1.5)
    assert climb_rate_m_s(0.8, CFG) == pytest.approx(1.5 * 0.2 / 0.4)
    assert collective(0.0, CFG) == 0.0 and collective(0.5, CFG) == 1.0  # mid stick = hover
    assert collective(1.0, CFG) == pytest.approx(CFG.max_thrust_to_weight)
    fwd, right = stick_lean(Sticks(right=1.0, forward=1.0), math.radians(30))
    assert math.hypot(fwd, right) == pytest.approx(math.radians(30))  # circular limit
    # the pilot frame: forward at heading East is +x, right is -y (South)
    assert_allclose(to_world(1.0, 0.0, 0.0), [1, 0], atol=1e-12)
    assert_allclose(to_world(0.0, 1.0, 0.0), [0, -1], atol=1e-12)
    assert_allclose(to_world(1.0, 0.0, math.pi / 2), [0, 1], atol=1e-12)


def test_stabilize_flies_lean_and_collective_and_rests_on_the_ground():
    m = Stabilize(CFG)
    sp = m.update(ctx(Sticks(forward=0.5, throttle=0.75), yaw=math.pi / 2))
    assert_allclose(sp.lean_enu_rad, [0, 0.5 * CFG.angle_max_rad], atol=1e-12)  # north
    assert sp.thrust_to_weight == pytest.approx(collective(0.75, CFG))
    sp = m.update(ctx(Sticks(forward=0.5, throttle=0.2), v=view(z=0, ground=True)))
    assert_allclose(sp.lean_enu_rad, 0.0)  # landed: level, whatever the sticks say
    # with the yaw lost the lean follows the fixed pilot frame, not the spinning heading
    sp = m.update(ctx(Sticks(forward=0.5), yaw=2.0, frame=0.0, controllable=False))
    assert_allclose(sp.lean_enu_rad, [0.5 * CFG.angle_max_rad, 0], atol=1e-12)
    assert sp.yaw_rad is None


def test_yaw_stick_turns_the_heading_target_at_the_pilot_rate():
    m = AltHold(CFG)
    yaws = [m.update(ctx(Sticks(yaw_right=1.0), yaw=0.0)).yaw_rad for _ in range(10)]
    rate = min(CFG.yaw_rate_rad_s, CFG.yaw_rate_limit_rad_s)
    assert yaws[-1] == pytest.approx(-10 * DT * rate)  # clockwise: psi decreases
    held = m.update(ctx(Sticks(), yaw=yaws[-1])).yaw_rad
    assert held == pytest.approx(yaws[-1])


def test_alt_hold_takes_off_climbs_holds_and_lands_to_ground_idle():
    m = AltHold(CFG)
    sp = m.update(ctx(Sticks(throttle=0.5), v=view(z=0, ground=True)))
    assert sp.pos_enu_m[2] == -GROUND_IDLE_DEPTH_M  # pressed down until the pilot climbs
    z = 0.0
    for _ in range(50):  # 1 s at full throttle
        sp = m.update(ctx(Sticks(throttle=1.0), v=view(z=z, ground=z == 0.0)))
        z = float(sp.pos_enu_m[2])
    assert z == pytest.approx(1.5 * 50 * DT) and sp.vel_enu_m_s[2] == pytest.approx(1.5)
    assert m.update(ctx(Sticks(throttle=0.5), v=view(z=z))).pos_enu_m[2] == pytest.approx(z)


def test_loiter_flies_the_stick_velocity_and_brakes_to_a_stop():
    m = Loiter(CFG, view())
    for _ in range(200):  # 4 s of full forward stick, heading North
        sp = m.update(ctx(Sticks(forward=1.0), yaw=math.pi / 2))
    assert_allclose(sp.vel_enu_m_s[:2], [0, CFG.max_speed_xy_m_s], atol=1e-9)
    y_release = sp.pos_enu_m[1]
    for _ in range(300):
        sp = m.update(ctx(Sticks(), v=view(y=sp.pos_enu_m[1]), yaw=math.pi / 2))
    assert_allclose(sp.vel_enu_m_s, 0.0, atol=1e-9)
    stop = sp.pos_enu_m[1] - y_release
    assert 3.0 < stop < 6.0  # 1 s of drag-decel, then LOIT_BRK_ACCEL clipped to 1.5 m/s/s
    # pushed 20 m away, the target follows to within the 2 m leash (ArduCopter's limit too)
    assert m.update(ctx(Sticks(), v=view(y=20))).pos_enu_m[1] == pytest.approx(18.0)


def test_poshold_pilot_brake_loiter():
    m = PosHold(CFG, view())
    assert m.state == PosHoldState.PILOT
    sp = m.update(ctx(Sticks(forward=1.0)))
    assert sp.lean_enu_rad[0] == pytest.approx(CFG.angle_max_rad)
    # released while moving East at 5 m/s: brake lean against the velocity, slewed
    v = view(vx=5.0)
    leans = []
    for _ in range(100):
        sp = m.update(ctx(Sticks(), v=v))
        if sp.lean_enu_rad is not None:
            leans.append(sp.lean_enu_rad[0])
    assert m.state == PosHoldState.BRAKE
    assert min(leans) < -math.radians(10) and min(leans) >= -CFG.poshold_brake_angle_rad - 1e-9
    assert max(np.diff(np.abs(leans[5:]))) <= CFG.poshold_brake_rate_rad_s * DT + 1e-9
    for _ in range(200):  # stopped: after the brake time, hold the position
        sp = m.update(ctx(Sticks(), v=view(x=12.0)))
    assert m.state == PosHoldState.LOITER and sp.lean_enu_rad is None
    assert_allclose(sp.pos_enu_m[:2], [12, 0])
    m.update(ctx(Sticks(right=0.3)))
    assert m.state == PosHoldState.PILOT


def test_acro_integrates_rates_and_the_trainer_levels():
    m = Acro(CFG)  # ACRO_TRAINER 2
    for _ in range(5):
        sp = m.update(ctx(Sticks(right=0.1, throttle=0.5)))
    assert -sp.lean_enu_rad[1] == pytest.approx(0.1 * CFG.acro_rate_rad_s * 5 * DT, rel=0.05)
    lean0 = -sp.lean_enu_rad[1]
    for _ in range(50):  # released: levels at ACRO_BAL (1/s)
        sp = m.update(ctx(Sticks(throttle=0.5)))
    assert -sp.lean_enu_rad[1] == pytest.approx(lean0 * (1 - DT) ** 50, rel=1e-6)
    for _ in range(100):  # limited to ANGLE_MAX
        sp = m.update(ctx(Sticks(right=1.0, throttle=0.5)))
    assert np.linalg.norm(sp.lean_enu_rad) <= CFG.angle_max_rad + 1e-9
    sport = Acro(CFG, sport=True)
    assert sport.update(ctx(Sticks(throttle=0.5))).thrust_to_weight is None  # climb-rate mode


def test_circle_starts_ahead_and_flies_within_the_speed_limit():
    cfg = CircleConfig(radius_m=10.0, rate_cw_rad_s=math.radians(20.0), speed_m_s=2.0)
    nav = CircleNav(cfg, CFG, view(), frame_yaw_rad=math.pi / 2)  # heading North
    assert_allclose(nav.centre_enu_m, [0, 10], atol=1e-9)
    sps = [nav.update(ctx(yaw=math.pi / 2, t_us=k * 20_000)) for k in range(2000)]
    pos = np.array([sp.pos_enu_m for sp in sps])
    assert_allclose(np.linalg.norm(pos[:, :2] - [0, 10], axis=1), 10.0, atol=1e-9)
    speed = np.array([np.linalg.norm(sp.vel_enu_m_s[:2]) for sp in sps])
    assert speed.max() == pytest.approx(2.0)  # 20 deg/s x 10 m = 3.5 m/s > WPNAV_SPEED
    assert pos[50, 0] < 0.0  # clockwise from the bottom of the circle: toward the West first
    sp = sps[-1]  # facing the centre
    to_centre = math.atan2(10 - sp.pos_enu_m[1], -sp.pos_enu_m[0])
    assert math.remainder(sp.yaw_rad - to_centre, 2 * math.pi) == pytest.approx(0, abs=1e-9)
    travel = CircleNav(CircleConfig(options=OPT_FACE_TRAVEL), CFG, view(), 0.0)
    sp = [travel.update(ctx(t_us=k * 20_000)) for k in range(500)][-1]
    heading = math.atan2(sp.vel_enu_m_s[1], sp.vel_enu_m_s[0])
    assert math.remainder(sp.yaw_rad - heading, 2 * math.pi) == pytest.approx(0, abs=1e-6)
    # the pitch stick (back) grows the radius
    nav.update(ctx(Sticks(forward=-1.0)))
    assert nav.radius_m > 10.0


def test_smart_rtl_records_prunes_loops_and_simplifies():
    rec = PathRecorder(SmartRtlConfig(accuracy_m=2.0, max_points=300))
    rec.start((0, 0, 0))
    for x in np.arange(0.0, 20.1, 0.5):  # a straight 20 m leg: collinear points
        rec.update((x, 0, 5))
    assert len(rec.points) > 5
    back = rec.return_path((20, 0, 5))
    assert len(back) <= 3  # simplified to the ends
    # a loop: out and back to a point flown before is cut out
    for p in [(20, 10, 5), (10, 10, 5), (10, 0.5, 5)]:
        for t in np.linspace(0, 1, 20):
            rec.update(np.array(rec.points[-1]) * (1 - t) + np.array(p) * t)
    assert not any(np.linalg.norm(np.array(p)[:2] - [20, 10]) < 1 for p in rec.points)
    assert_allclose(simplify([np.zeros(3), np.array([1.0, 0.05, 0]), np.array([2.0, 0, 0])],
                             0.1), [[0, 0, 0], [2, 0, 0]])
    full = PathRecorder(SmartRtlConfig(accuracy_m=1.0, max_points=5))
    full.start((0, 0, 0))
    msgs = [full.update((3.0 * k, 3.0 * (k % 2), 5)) for k in range(1, 20)]
    assert "SmartRTL deactivated: buffer full" in msgs and not full.available
    off = PathRecorder(SmartRtlConfig(max_points=0))
    off.start((0, 0, 0))
    assert not off.available and "SRTL_POINTS" in off.failure


def test_auto_yaw_fixed_turns_the_way_asked_and_roi_faces_the_point():
    y = AutoYaw(wp_yaw_behavior=2, default_rate_rad_s=0.3)
    y.set_fixed(0.0, yaw_rad=math.pi / 2, direction=-1)  # North, clockwise: the long way
    out = [y.update(0.1, (0, 0, 5), (0, 0, 0)) for _ in range(200)]
    assert out[1] < out[0] < 0.0  # turning clockwise, psi decreasing
    assert out[-1] == pytest.approx(math.pi / 2)
    assert sum(abs(math.remainder(b - a, 2 * math.pi))
               for a, b in zip(out, out[1:], strict=False)) == pytest.approx(1.5 * math.pi, abs=0.1)
    y.set_fixed(out[-1], offset_rad=-0.3)  # relative
    assert [y.update(0.1, (0, 0, 5), (0, 0, 0)) for _ in range(20)][-1] == pytest.approx(
        math.pi / 2 - 0.3)
    y.set_roi((10, 10, 0))
    assert y.update(0.1, (0, 0, 5), (0, 0, 0)) == pytest.approx(math.pi / 4)
    y.set_roi(None)
    assert y.update(0.1, (0, 0, 5), (0, 0, 0), destination_enu_m=(0, -10, 5)) == pytest.approx(
        -math.pi / 2)  # default: face the next waypoint
    assert y.update(0.1, (0, 0, 5), (0, 0, 0), (0, -10, 5), rtl=True) == pytest.approx(
        -math.pi / 2)  # RTL (behaviour 2): hold the last heading
    course = AutoYaw(wp_yaw_behavior=3)
    assert course.update(0.1, (0, 0, 5), (0, 2, 0)) == pytest.approx(math.pi / 2)
    assert AutoYaw(wp_yaw_behavior=0).update(0.1, (0, 0, 5), (0, 2, 0), (9, 9, 9)) is None


def test_throw_waits_with_the_motor_stopped_then_catches_itself():
    t = ThrowMode(ThrowConfig(next_mode=int(CopterMode.LOITER)))
    sp = t.update(0, view(z=0, ground=True), DT)
    assert sp.motors_stopped
    # thrown up: rising at 6 m/s, then in free fall (-g) 0.3 s later
    assert t.update(100_000, view(z=1, vz=6.0), DT).motors_stopped
    sp = t.update(400_000, view(z=2.5, vz=6.0 - 9.8 * 0.3), DT)
    assert t.stage == ThrowStage.UPRIGHTING and not sp.motors_stopped
    assert sp.thrust_to_weight == pytest.approx(0.0)  # still rising at 3 m/s: no thrust
    sp = t.update(700_000, view(z=3.0, vz=0.2), DT, tilt_rad=0.1)
    assert t.stage == ThrowStage.STABILISING and sp.lean_enu_rad is None
    for k in range(60):
        t.update(800_000 + k * 20_000, view(z=3.0), DT)
    assert t.stage == ThrowStage.DONE and t.next_mode == CopterMode.LOITER


def test_pilot_takeoff_climbs_to_pilot_tkoff_alt_then_the_stick_has_the_altitude():
    cfg = PilotConfig(takeoff_alt_m=2.0)
    m = AltHold(cfg)
    z, on_ground = 0.0, True
    for _ in range(150):  # 3 s: throttle just above the dead band, mid stick once airborne
        sp = m.update(ctx(Sticks(throttle=0.65), v=view(z=z, ground=on_ground)))
        z, on_ground = float(sp.pos_enu_m[2]), False
    assert z == pytest.approx(2.0 + 1.5 * 0.05 / 0.4 * (150 * DT - 2.0 / 1.5), abs=0.05)
    m = AltHold(cfg)  # the takeoff at the largest climb rate, whatever the stick adds
    sp = m.update(ctx(Sticks(throttle=0.65), v=view(z=0, ground=True)))
    assert sp.vel_enu_m_s[2] == pytest.approx(cfg.climb_max_m_s)
    for _ in range(200):
        sp = m.update(ctx(Sticks(throttle=0.5), v=view(z=float(sp.pos_enu_m[2]))))
    assert sp.pos_enu_m[2] == pytest.approx(2.0) and m.alt.takeoff_to_m is None


def test_smart_rtl_distance_checks_decide_as_numpy():
    """Issue 14: the breadcrumb recorder's distance checks (50 Hz, and one per recorded point
    when a point is added) in plain floats, numpy deciding within 1e-9 of the limit: the same
    verdict as ``np.linalg.norm(p - q) <= d`` everywhere, on the boundary too."""
    import numpy as np

    from cvpp_sitl.autopilot.smart_rtl import _within

    rng = np.random.default_rng(11)
    for _ in range(20_000):
        q = rng.normal(0.0, 50.0, 3)
        u = rng.normal(size=3)
        d = float(rng.uniform(0.1, 5.0))
        r = d * (1.0 + float(rng.choice([0.0, 1e-16, -1e-16, 1e-10, -1e-10, 1e-3, -0.5])))
        p = q + u / np.linalg.norm(u) * r
        assert _within(p.tolist(), q, p, d) == bool(np.linalg.norm(p - q) <= d)
    p = np.array([np.nan, 0.0, 0.0])
    assert _within(p.tolist(), np.zeros(3), p, 1.0) is False
