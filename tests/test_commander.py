"""Commander: flight modes, arming rules, GUIDED/AUTO/RTL/LAND references, auto-disarm, failsafe."""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from pymavlink.dialects.v20 import common as mavlink

from cvpp_sitl.autopilot import commands as lc
from cvpp_sitl.autopilot.commander import (
    ACCEPTED,
    DENIED,
    FAILED,
    GROUND_IDLE_DEPTH_M,
    Commander,
    CommanderConfig,
)
from cvpp_sitl.autopilot.mission import MissionItem, Phase, VehicleView
from cvpp_sitl.autopilot.vocabulary import CopterMode, Severity
from cvpp_sitl.model.frames import PX4_DEFAULT_HOME

ORIGIN = lc.Origin(link_id=0, sysid=255, compid=190)
GROUND = VehicleView(np.zeros(3), np.zeros(3), True)


def air(x=0.0, y=0.0, z=5.0):
    return VehicleView(np.array([x, y, z]), np.zeros(3), False)


def cmd(cls, *args, **kw):
    return cls(*args, origin=ORIGIN, **kw)


def armed_in(mode, view=GROUND, **config):
    c = Commander(PX4_DEFAULT_HOME, CommanderConfig(**config))
    c.handle(cmd(lc.SetMode, CopterMode.GUIDED), 0, view)
    assert c.handle(cmd(lc.Arm), 0, view).result == ACCEPTED
    if mode != CopterMode.GUIDED:
        c.handle(cmd(lc.SetMode, mode), 0, view)
    return c


def square_items():
    wp = [MissionItem(seq=1, command=mavlink.MAV_CMD_NAV_TAKEOFF, z=5.0)]
    for i, (lat, lon) in enumerate([(47.3978, 8.5456), (47.3978, 8.5457)], start=2):
        wp.append(MissionItem(seq=i, command=mavlink.MAV_CMD_NAV_WAYPOINT, x=lat, y=lon, z=5.0))
    wp.append(MissionItem(seq=4, command=mavlink.MAV_CMD_NAV_LAND))
    return tuple(wp)


def test_disarmed_gives_no_reference_and_arming_rules_follow_arducopter():
    c = Commander(PX4_DEFAULT_HOME)
    assert c.update(0, GROUND) is None
    c.mission = square_items()
    c.handle(cmd(lc.SetMode, CopterMode.AUTO), 0, GROUND)
    d = c.handle(cmd(lc.Arm), 0, GROUND)
    assert d.result == DENIED and "not armable" in d.text
    assert c.handle(cmd(lc.Arm, force=True), 0, GROUND).result == ACCEPTED
    c2 = Commander(PX4_DEFAULT_HOME)
    d = c2.handle(cmd(lc.Arm), 0, GROUND, prearm_failure="estimator not settled")
    assert d.result == DENIED and "PreArm: estimator not settled" == d.text
    assert not c2.armed


def test_guided_takeoff_needs_arming_and_guided():
    c = Commander(PX4_DEFAULT_HOME)
    assert c.handle(cmd(lc.Takeoff, 5.0), 0, GROUND).result == FAILED
    c = armed_in(CopterMode.LOITER)
    assert c.handle(cmd(lc.Takeoff, 5.0), 0, GROUND).result == FAILED
    c = armed_in(CopterMode.GUIDED)
    assert c.update(0, GROUND).pos_enu_m[2] == -GROUND_IDLE_DEPTH_M  # idle, pressed down
    assert c.handle(cmd(lc.Takeoff, 5.0), 0, GROUND).result == ACCEPTED
    sp = c.update(0, GROUND)
    assert sp.phase == Phase.TAKEOFF
    for t in range(1, 201):  # 2 s on the ground, 10 ms steps
        sp = c.update(t * 10_000, GROUND)
    # still on the ground: the reference waits at the vehicle, asking to climb at the takeoff
    # speed (1 m/s, reached at the legs' acceleration, 1 m/s^2)
    assert_allclose(sp.pos_enu_m, [0, 0, 0.0])
    assert_allclose(sp.vel_enu_m_s, [0, 0, 1.0])
    z = 0.0
    for t in range(201, 1001):  # off the ground: flying its reference
        sp = c.update(t * 10_000, air(z=z))
        z = sp.pos_enu_m[2]
    assert_allclose(sp.pos_enu_m, [0, 0, 5.0])
    assert_allclose(sp.vel_enu_m_s, [0, 0, 0.0])


def _guided_reference(c, view, t0_us, seconds, dt_us=10_000):
    """The references ``c`` gives at every 10 ms for ``seconds`` from ``t0_us``, the vehicle
    on its reference (after ``view`` at first)."""
    refs = []
    for k in range(round(seconds * 1e6 / dt_us)):
        sp = c.update(t0_us + k * dt_us, view)
        refs.append((sp.pos_enu_m.copy(), sp.vel_enu_m_s.copy()))
        view = VehicleView(sp.pos_enu_m, sp.vel_enu_m_s, False)
    return refs


def test_a_guided_takeoff_climbs_from_where_the_vehicle_leaves_the_ground():
    """Regression (CI, stop 17): the takeoff reference climbed at 1 m/s from the command's
    time while the vehicle still sat on the ground spooling up, and the catch-up overshot 5 m
    by 0.6 m (takeoff 0.3 s after arming). The climb starts at lift-off, however late."""
    for wait_us in (300_000, 1_500_000):
        c = armed_in(CopterMode.GUIDED)
        c.handle(cmd(lc.Takeoff, 5.0), 0, GROUND)
        for t in range(0, wait_us, 10_000):
            sp = c.update(t, GROUND)
            assert sp.pos_enu_m[2] <= 0.0, (wait_us, t)
        refs = _guided_reference(c, VehicleView(np.zeros(3), np.zeros(3), False), wait_us, 8.0)
        z = [p[2] for p, _ in refs]
        assert z[0] < 0.05 and abs(z[-1] - 5.0) < 1e-9 and max(z) <= 5.0


def test_a_guided_reference_speeds_up_and_brakes_at_the_legs_acceleration():
    """Regression (CI, stop 17): the carrot moved at full speed from the first step and stopped
    dead at the target, so the vehicle overshot a takeoff by its lag (0.45 m at 1 m/s). It
    changes speed at the mission legs' acceleration (1 m/s^2) and arrives at rest."""
    c = armed_in(CopterMode.GUIDED)
    c.handle(cmd(lc.Takeoff, 2.0), 0, GROUND)
    c.update(0, GROUND)
    here = air(z=2.0)
    c.update(10_000, here)
    target = cmd(lc.PositionTarget, (20.0, 0.0, 2.0))
    assert c.handle(target, 10_000, here).result == ACCEPTED
    refs = _guided_reference(c, here, 10_000, 16.0)
    x = np.array([p[0] for p, _ in refs])
    v = np.array([ff[0] for _, ff in refs])
    speed = np.diff(x) / 0.01
    assert np.all(np.abs(np.diff(speed)) <= 1.0 * 0.01 * 1.001 + 1e-9)  # |accel| <= 1 m/s^2
    assert max(speed) == pytest.approx(2.0)  # WPNAV_SPEED 2 m/s between
    assert x[-1] == pytest.approx(20.0) and v[-1] == 0.0 and np.all(x <= 20.0)


def test_a_target_while_the_takeoff_is_still_on_the_ground_replaces_it():
    """As ArduCopter's GUIDED (a target leaves the TakeOff sub mode; position control waits
    while the vehicle is landed): a "go to" sent before the vehicle has left the ground keeps
    it at ground idle, where it took off toward the target before (review of cd2da68: to 6.1 m
    with a target 0.2 s after the takeoff)."""
    c = armed_in(CopterMode.GUIDED)
    c.handle(cmd(lc.Takeoff, 5.0), 0, GROUND)
    c.update(0, GROUND)
    assert c.handle(cmd(lc.PositionTarget, (20.0, 0.0, 5.0)), 10_000, GROUND).result == ACCEPTED
    for t in range(1, 150):
        sp = c.update(t * 10_000, GROUND)
        assert sp.phase == Phase.IDLE and sp.pos_enu_m[2] < 0.0, sp
    assert any("take off first" in text for _, text in c.pop_texts())
    c.handle(cmd(lc.Takeoff, 5.0), 1_500_000, GROUND)  # a takeoff lifts it
    assert c.update(1_510_000, GROUND).phase == Phase.TAKEOFF


def test_a_touchdown_under_a_target_away_and_above_holds_at_the_vehicle_until_lift_off():
    """Review of b9ff679: a "go to" 20 m away and 5 m up from the ground slid the reference
    along the ground; the reference waits at the vehicle, pulling up, until it leaves the
    ground (here a touchdown in flight, shorter than the land detector's 1 s). Review of
    cd2da68: a climbing trajectory target (position with its velocity) there pulled the
    feed-forward down by 1 m/s every step (-386 m/s in 4 s): it keeps the climb speed."""
    for target in (cmd(lc.PositionTarget, (20.0, 0.0, 5.0)),
                   cmd(lc.PositionTarget, (0.0, 0.0, 2.0), (0.0, 0.0, 1.0))):
        c = armed_in(CopterMode.GUIDED, view=air(z=2.0))
        c.handle(target, 0, air(z=2.0))
        c.update(0, air(z=2.0))
        down = VehicleView(np.array([1.0, 2.0, 0.0]), np.zeros(3), True)
        for t in range(1, 80):  # 0.8 s on the ground
            sp = c.update(t * 10_000, down)
            assert_allclose(sp.pos_enu_m, [1.0, 2.0, 0.0])
            assert sp.vel_enu_m_s[0] == 0.0 and 0.0 <= sp.vel_enu_m_s[2] <= 1.0 + 1e-9
        assert sp.vel_enu_m_s[2] == pytest.approx(0.79)  # the pull up, at 1 m/s^2 from 0


def test_landed_again_in_guided_targets_wait_and_the_vehicle_disarms():
    """Review of cd2da68: only the first takeoff of an arming counted; landed again (a target
    at ground level, on the ground for the land detector's 1 s), a target 5 m up flew it off
    again and DISARM_DELAY never ran. As ArduCopter's land_complete: landed, the targets wait
    for a takeoff and the vehicle disarms after DISARM_DELAY, saying it landed."""
    c = armed_in(CopterMode.GUIDED, view=air(z=2.0), disarm_delay_s=5.0)
    c.handle(cmd(lc.PositionTarget, (0.0, 0.0, 0.0)), 0, air(z=2.0))
    c.update(0, air(z=2.0))
    down = VehicleView(np.zeros(3), np.zeros(3), True)
    for t in range(1, 150):  # 1.5 s on the ground
        c.update(t * 10_000, down)
    assert c.handle(cmd(lc.PositionTarget, (0.0, 0.0, 5.0)), 1_500_000, down).result == ACCEPTED
    for t in range(150, 700):
        sp = c.update(t * 10_000, down)
        if sp is None:
            break
        assert sp.phase == Phase.IDLE and sp.pos_enu_m[2] < 0.0, (t, sp)
    assert sp is None and not c.armed  # disarmed 5 s after landing
    assert any(text == "Disarming: landed" for _, text in c.pop_texts())


def test_a_takeoff_soon_after_a_touchdown_is_not_cancelled_by_the_land_detector():
    """Review of 7fcad56: the land detector kept counting from the touchdown through a
    takeoff sent 0.1-0.8 s after it, declared the vehicle landed at 1 s and dropped the
    takeoff (peak 0.0 m, then "Disarming: landed"). A takeoff starts the count again from its
    lift-off, and time asking to climb does not count. (A takeoff is taken only once landed,
    as ArduCopter's: here the first one the land detector's second allows.)"""
    c = armed_in(CopterMode.GUIDED, view=air())
    c.handle(cmd(lc.PositionTarget, (0.0, 0.0, 0.0)), 0, air())
    t = 0
    for _ in range(50):
        t += 10_000
        c.update(t, air())
    while c.handle(cmd(lc.Takeoff, 5.0), t, GROUND).result != ACCEPTED:
        t += 10_000
        c.update(t, GROUND)
    assert c.landed is False and t == 1_510_000  # 1 s after the touchdown at 0.51 s
    for k in range(300):  # 3 s spooling up on the ground: still taking off
        t += 10_000
        sp = c.update(t, GROUND)
        assert sp.phase == Phase.TAKEOFF and sp.vel_enu_m_s[2] > 0.0 or k == 0, (k, sp)
    assert c.armed and not c.landed


def test_landed_in_another_mode_guided_targets_wait_and_both_guided_modes_disarm():
    """Review of 7fcad56: the land detector ran in GUIDED only, so a vehicle landed in LOITER
    flew a GUIDED target 5 m up within its first second in GUIDED (5.41 m), and GUIDED_NOGPS
    never disarmed after landing. The detector runs in every mode (ArduCopter's
    land_complete)."""
    c = armed_in(CopterMode.GUIDED, view=air())
    c.handle(cmd(lc.SetMode, CopterMode.LOITER), 0, air())
    t = 0
    for _ in range(100):
        t += 10_000
        c.update(t, air())
    for _ in range(300):  # landed in LOITER, 3 s
        t += 10_000
        c.update(t, GROUND)
    c.handle(cmd(lc.SetMode, CopterMode.GUIDED), t, GROUND)
    c.handle(cmd(lc.PositionTarget, (0.0, 0.0, 5.0)), t, GROUND)
    sp = c.update(t + 10_000, GROUND)
    assert sp.phase == Phase.IDLE and sp.pos_enu_m[2] < 0.0
    assert any("take off first" in text for _, text in c.pop_texts())
    for mode in (CopterMode.GUIDED, CopterMode.GUIDED_NOGPS):
        c = armed_in(mode, view=air(), disarm_delay_s=5.0)
        t = 0
        for _ in range(100):
            t += 10_000
            c.update(t, air())
        for _ in range(700):  # 7 s on the ground: landed at 1 s, disarmed 5 s later
            t += 10_000
            c.update(t, GROUND)
        assert not c.armed, mode
        assert [text for _, text in c.pop_texts()][-1] == "Disarming: landed"


def test_a_new_guided_target_behind_is_reached_by_slowing_down_and_turning_back():
    """Review of b9ff679: the carrot kept its speed as a magnitude, so a target behind a
    vehicle flying at 2 m/s sent the reference back at 2 m/s on the next update (and then, as
    fixed, stopped it dead: a step of 2 m/s all the same). Its speed toward the new point
    starts from its velocity projected on the way there (-2 m/s: moving away) and changes at
    the legs' acceleration: it slows down, turns back and brakes onto the point."""
    c = armed_in(CopterMode.GUIDED)
    c.handle(cmd(lc.Takeoff, 2.0), 0, GROUND)
    c.update(0, GROUND)
    here = air(z=2.0)
    c.update(10_000, here)
    c.handle(cmd(lc.PositionTarget, (40.0, 0.0, 2.0)), 10_000, here)
    refs = _guided_reference(c, here, 10_000, 6.0)
    assert refs[-1][1][0] == pytest.approx(2.0)  # cruising at WPNAV_SPEED
    pos, vel = refs[-1]
    moving = VehicleView(pos, vel, False)
    c.handle(cmd(lc.PositionTarget, (-20.0, 0.0, 2.0)), 6_010_000, moving)
    refs = _guided_reference(c, moving, 6_020_000, 40.0)
    x = np.array([pos[0]] + [p[0] for p, _ in refs])
    v = np.array([vel[0]] + [ff[0] for _, ff in refs])
    speed = np.diff(x[1:]) / 0.01  # the reference's own speed, every 10 ms
    # |accel| <= 1 m/s^2 (within 1 %: the discrete braking's last step onto the point)
    assert np.all(np.abs(np.diff(speed)) <= 1.0 * 0.01 * 1.01)
    assert abs(v[1] - v[0]) <= 0.02 * 1.001  # (20 ms from the last cruising reference)
    assert v[1] == pytest.approx(2.0 - 0.02) and x.max() == pytest.approx(pos[0] + 2.0, abs=0.05)
    assert v.min() == pytest.approx(-2.0)  # back at WPNAV_SPEED
    assert x[-1] == pytest.approx(-20.0) and v[-1] == 0.0 and x.min() >= -20.0


@pytest.mark.parametrize("turn_deg", [45, 90, 135])
def test_a_new_guided_target_off_the_track_is_turned_to_at_the_legs_acceleration(turn_deg):
    """Review of cd2da68: the reference's velocity across the way to a new point was dropped
    in one step (a target 90 degrees off a 2 m/s track: 200 m/s^2). It slows down across the
    way at the legs' 1 m/s^2 (the speed toward the point waits its turn, unless it brakes) and
    arrives on the point at rest."""
    c = armed_in(CopterMode.GUIDED, view=air())
    c.handle(cmd(lc.PositionTarget, (200.0, 0.0, 5.0)), 0, air())
    refs = _guided_reference(c, air(), 0, 6.0)
    pos, vel = refs[-1]
    assert vel[0] == pytest.approx(2.0)
    a = math.radians(turn_deg)
    target = pos + 20.0 * np.array([math.cos(a), math.sin(a), 0.0])
    here = VehicleView(pos, vel, False)
    c.handle(cmd(lc.PositionTarget, tuple(target)), 6_000_000, here)
    refs = _guided_reference(c, here, 6_010_000, 40.0)
    p = np.array([pos] + [r for r, _ in refs])
    v = np.array([vel] + [ff for _, ff in refs])
    # (the first step: 20 ms; the last 2 cm: the discrete braking's final step onto the
    # point, at under 2 cm/s, takes up to 1.3 m/s^2 for 10 ms)
    away = np.linalg.norm(p - target, axis=1) > 0.02
    accel = np.linalg.norm(np.diff(v, axis=0), axis=1) / 0.01
    assert accel[0] <= 2.0 * 1.01 and accel[1:][away[2:]].max() <= 1.0 * 1.01, accel.max()
    step_accel = np.linalg.norm(np.diff(p[1:], 2, axis=0), axis=1) / 0.01**2
    assert step_accel[away[3:]].max() <= 1.0 * 1.01, step_accel.max()
    assert_allclose(p[-1], target, atol=1e-9)
    assert_allclose(v[-1], 0.0)
    # review of af551c7: it turned away from a target behind (y down to -1.26 m for 135
    # degrees, the target 3.5 m to the north): the velocity changes straight toward the way
    assert p[:, 1].min() >= pos[1] - 1e-9, p[:, 1].min()


def test_a_position_target_after_attitude_targets_starts_at_the_vehicle():
    """Review of b9ff679: the carrot left behind when attitude targets took over was flown
    on from where it was 30 s before (with dt = 30 s: onto the target in one step)."""
    c = armed_in(CopterMode.GUIDED)
    c.handle(cmd(lc.Takeoff, 2.0), 0, GROUND)
    c.update(0, GROUND)
    c.update(10_000, air(z=2.0))
    c.update(20_000, air(z=2.0))  # the carrot at (0, 0, 2)
    att = cmd(lc.AttitudeTarget, (0.0, 0.0), climb_rate_m_s=0.0)
    assert c.handle(att, 30_000, air(z=2.0)).result == ACCEPTED
    c.update(40_000, air(z=2.0))
    far = air(x=30.0, z=2.0)  # the vehicle flew 30 m on attitude targets
    assert c.handle(cmd(lc.PositionTarget, (40.0, 0.0, 2.0)), 30_000_000, far).result == ACCEPTED
    sp = c.update(30_010_000, far)
    assert 30.0 <= sp.pos_enu_m[0] < 30.05, sp.pos_enu_m


def test_disarm_in_the_air_needs_force():
    c = armed_in(CopterMode.GUIDED)
    assert c.handle(cmd(lc.Disarm), 0, air()).result == DENIED and c.armed
    assert c.handle(cmd(lc.Disarm, force=True), 0, air()).result == ACCEPTED and not c.armed


def test_auto_waits_on_the_ground_for_mission_start():
    c = armed_in(CopterMode.GUIDED)
    assert c.handle(cmd(lc.SetMode, CopterMode.AUTO), 0, GROUND).result == DENIED  # no mission
    c.handle(cmd(lc.MissionUploaded, items=square_items()), 0, GROUND)
    assert c.handle(cmd(lc.SetMode, CopterMode.AUTO), 0, GROUND).result == ACCEPTED
    assert c.update(10_000, GROUND).phase == Phase.IDLE
    assert c.handle(cmd(lc.MissionStart), 20_000, GROUND).result == ACCEPTED
    sp = c.update(30_000, GROUND)
    assert sp.phase == Phase.TAKEOFF and c.mission_active and c.mission_seq == 1


def test_mission_start_switches_to_auto_and_needs_arming():
    c = Commander(PX4_DEFAULT_HOME)
    c.handle(cmd(lc.MissionUploaded, items=square_items()), 0, GROUND)
    assert c.handle(cmd(lc.MissionStart), 0, GROUND).result == DENIED
    c.handle(cmd(lc.Arm), 0, GROUND)
    assert c.handle(cmd(lc.MissionStart), 0, GROUND).result == ACCEPTED
    assert c.mode == CopterMode.AUTO


def test_guided_velocity_target_integrates_and_times_out():
    """A velocity target is flown as ArduCopter's GUIDED velocity control: the reference's
    velocity changes toward it at WPNAV_ACCEL (1 m/s^2) and, once the target is 3 s old
    (GUID_TIMEOUT), toward rest; its position integrates the velocity. Regression: the
    reference's velocity stepped to the target's, and the timeout stopped it dead at where
    the target would have led (a step of 1 m/s in one control period)."""
    c = armed_in(CopterMode.GUIDED, view=air())
    c.handle(cmd(lc.PositionTarget, vel_enu_m_s=(1.0, 0.0, 0.0)), 0, air())
    view, refs = air(), []
    for k in range(501):  # 5 s, 10 ms steps, the vehicle on its reference
        sp = c.update(k * 10_000, view)
        refs.append((sp.pos_enu_m.copy(), sp.vel_enu_m_s.copy()))
        view = VehicleView(sp.pos_enu_m, sp.vel_enu_m_s, False)
    vx = np.array([v[0] for _, v in refs])
    assert vx[100] == pytest.approx(1.0) and refs[100][0][0] == pytest.approx(0.5)
    assert np.all(np.abs(np.diff(vx)) <= 0.01 + 1e-12)  # 1 m/s^2 at every step
    assert vx[300] == pytest.approx(1.0) and vx[400] == pytest.approx(0.0, abs=1e-12)
    # on at 1 m/s to 3 s (2.5 m), then 1 s slowing down (0.5 m): at rest at 3 m
    assert_allclose(refs[-1][0], [3.0, 0.0, 5.0], atol=0.006)
    assert_allclose(refs[-1][1], 0.0)
    assert any("timed out" in t for _, t in c.pop_texts())


def test_a_velocity_target_is_limited_to_what_the_vehicle_flies_and_leashed_to_it():
    """Review of cfc4ebb: the shaped reference integrated any target velocity (the link takes
    up to 50 m/s) however far the vehicle fell behind: 5 m/s for 10 s put it 13 m ahead of a
    vehicle flying the controller's 3 m/s, and after a stop the vehicle flew on that far; a
    descending target at touchdown put it 5.5 m underground. The target's speed is limited
    to the controller's (3 m/s across, the climb and descent speeds within its 1.5 m/s) and
    the reference kept within the stopping distance from it of the vehicle (4.5 m across at
    1 m/s^2, 0.5 m up and down at the default 1 m/s), as ArduCopter limits its position
    error."""
    c = armed_in(CopterMode.GUIDED, view=air())
    x, t = 0.0, 0
    for k in range(1000):  # 10 s of 5 m/s east; the vehicle, in a headwind, makes 1 m/s
        t = k * 10_000
        view = VehicleView(np.array([x, 0.0, 5.0]), np.array([1.0, 0.0, 0.0]), False)
        if k % 5 == 0:
            c.handle(cmd(lc.PositionTarget, vel_enu_m_s=(5.0, 0.0, 0.0)), t, view)
        sp = c.update(t, view)
        assert sp.vel_enu_m_s[0] <= 3.0 + 1e-12
        assert sp.pos_enu_m[0] - x <= 4.5 + 1e-9
        x += 0.01
    assert sp.vel_enu_m_s[0] == pytest.approx(3.0)
    down = armed_in(CopterMode.GUIDED, view=air(z=1.0))
    down.handle(cmd(lc.PositionTarget, vel_enu_m_s=(0.0, 0.0, -3.0)), 0, air(z=1.0))
    for k in range(300):  # 3 s on the ground under a descending target (landed after 1 s)
        sp = down.update(k * 10_000, GROUND)
        if sp.phase != Phase.IDLE:
            assert sp.vel_enu_m_s[2] >= -1.0 - 1e-12 and sp.pos_enu_m[2] >= -0.5 - 1e-9
    assert down.landed and sp.phase == Phase.IDLE


def test_a_velocity_target_after_a_position_target_starts_where_the_reference_is():
    """Review of cd2da68: a zero-velocity "stop" while flying toward a position target 100 m
    away put the reference on that target (from 2 m along the way to 100 m in one step). A
    velocity target continues from the reference as it is (10 ms on from the last
    reference at 1.99 s: 2 cm at 2 m/s), and slows down at WPNAV_ACCEL."""
    c = armed_in(CopterMode.GUIDED, view=air())
    c.handle(cmd(lc.PositionTarget, (100.0, 0.0, 5.0)), 0, air())
    refs = _guided_reference(c, air(), 0, 2.0)
    pos, vel = refs[-1]
    here = VehicleView(pos, vel, False)
    c.handle(cmd(lc.PositionTarget, vel_enu_m_s=(0.0, 0.0, 0.0)), 2_000_000, here)
    sp = c.update(2_000_000, here)
    assert_allclose(sp.pos_enu_m, pos + 0.01 * (vel - [0.005, 0.0, 0.0]))
    assert_allclose(sp.vel_enu_m_s, vel - [0.01, 0.0, 0.0])


def test_setpoints_outside_guided_are_refused():
    c = armed_in(CopterMode.LOITER, view=air())
    assert c.handle(cmd(lc.PositionTarget, pos_enu_m=(1, 2, 3)), 0, air()).result == DENIED
    assert_allclose(c.update(0, air(0, 0, 5)).pos_enu_m, [0, 0, 5])


def test_rtl_and_land_use_the_executor():
    c = armed_in(CopterMode.GUIDED, view=air(20, 0, 5))
    c.handle(cmd(lc.ReturnToLaunch), 0, air(20, 0, 5))
    assert c.mode == CopterMode.RTL
    c.update(1_000_000, air(20, 0, 5))  # the executor starts from where the vehicle is
    sp = c.update(3_000_000, air(20, 0, 5))
    assert sp.phase == Phase.RTL and sp.pos_enu_m[2] > 5.0  # climbing to RTL_ALT first
    c.handle(cmd(lc.Land), 2_000_000, air(20, 0, 5))
    sp = c.update(3_000_000, air(20, 0, 5))
    assert sp.phase == Phase.LAND
    assert_allclose(sp.pos_enu_m[:2], [20, 0], atol=1e-6)


def test_landing_disarms_and_idle_arming_times_out():
    c = armed_in(CopterMode.LAND, view=air(0, 0, 0.2))
    t = 0
    for _ in range(400):
        t += 20_000
        if c.update(t, GROUND) is None:
            break
    assert not c.armed
    c = armed_in(CopterMode.GUIDED, disarm_delay_s=2.0)
    assert c.update(1_000_000, GROUND) is not None
    assert c.update(2_100_000, GROUND) is None and not c.armed


def test_a_takeoff_is_taken_only_from_landed_and_never_downwards():
    """ArduCopter's do_user_takeoff refuses a takeoff unless landed (land_complete: "can't
    takeoff again") and one below the vehicle ("can't takeoff downwards"). One in the air
    was accepted here (and climbed to the altitude if higher), one 0.5 s after a touchdown
    took off from the ground again, and one below a vehicle landed above it aimed the
    reference into the ground under it. A repeat while the first is still on the ground is
    taken (GUIDED's takeoff keeps land_complete until the rotor has run up; review of
    bf45348, which refused it)."""
    c = armed_in(CopterMode.GUIDED, view=air(z=3.0))  # armed in the air: flying
    c.update(0, air(z=3.0))
    d = c.handle(cmd(lc.Takeoff, 10.0), 10_000, air(z=3.0))
    assert d.result == FAILED and "can't take off again" in d.text
    c = armed_in(CopterMode.GUIDED)
    c.update(0, GROUND)
    assert c.handle(cmd(lc.Takeoff, 5.0), 10_000, GROUND).result == ACCEPTED
    c.update(20_000, GROUND)
    assert c.handle(cmd(lc.Takeoff, 8.0), 30_000, GROUND).result == ACCEPTED  # spooling up
    view, t = GROUND, 30_000
    for target in (None, (0.0, 0.0, 10.0)):  # up to 8 m, then onto a roof 10 m above home
        if target is not None:
            c.handle(cmd(lc.PositionTarget, target), t, view)
        for _ in range(2000):  # the vehicle on its reference
            t += 10_000
            sp = c.update(t, view)
            view = VehicleView(sp.pos_enu_m, sp.vel_enu_m_s, False)
    assert_allclose(view.pos_enu_m, [0.0, 0.0, 10.0])
    roof = VehicleView(np.array([0.0, 0.0, 10.0]), np.zeros(3), True)
    for _ in range(50):  # 0.5 s on the roof: not landed yet
        t += 10_000
        c.update(t, roof)
    assert c.handle(cmd(lc.Takeoff, 15.0), t, roof).result == FAILED
    for _ in range(60):  # landed
        t += 10_000
        c.update(t, roof)
    assert c.landed
    d = c.handle(cmd(lc.Takeoff, 5.0), t, roof)
    assert d.result == FAILED and "already at or above 5 m" in d.text
    assert c.handle(cmd(lc.Takeoff, 15.0), t, roof).result == ACCEPTED
    assert c.update(t + 10_000, roof).phase == Phase.TAKEOFF


def _lose_the_gcs(c, view, t_us=5_100_000):
    """The commander ``c`` (FS_GCS_TIMEOUT 5 s, the GCS's last heartbeat at 0) at ``t_us``."""
    return c.update(t_us, view, last_gcs_heartbeat_us=0)


def test_the_gcs_failsafe_disarms_a_landed_vehicle_and_acts_whether_flying_or_not():
    """As ArduCopter's failsafe_gcs_on_event: disarm at once where should_disarm_on_failsafe
    says (landed, a GUIDED takeoff still on the ground, STABILIZE or ACRO with the throttle at
    the bottom, AUTO before its mission started), else RTL (or LAND) whether flying or not.
    Here a landed vehicle only heard "GCS failsafe" and stayed armed; and a vehicle neither
    landed nor above 0.3 m (a takeoff or a mission spooling up, a hover below 0.3 m, the
    second after a touchdown) got no action at all, and the failsafe, latched, never acted
    after: it climbed to its altitude and hovered there without a ground station (review of
    bf45348)."""
    gcs = {"fs_gcs_enable": 1, "fs_gcs_timeout_s": 5.0}
    c = armed_in(CopterMode.GUIDED, **gcs)
    assert c.update(4_000_000, GROUND, last_gcs_heartbeat_us=0) is not None
    assert _lose_the_gcs(c, GROUND) is None and not c.armed and c.failsafe
    assert (Severity.CRITICAL, "GCS failsafe: disarming") in c.pop_texts()
    c = armed_in(CopterMode.GUIDED, **gcs)  # a takeoff spooling up
    c.update(0, GROUND)
    c.handle(cmd(lc.Takeoff, 5.0), 4_900_000, GROUND)
    assert _lose_the_gcs(c, GROUND) is None and not c.armed
    auto = armed_in(CopterMode.GUIDED, **gcs)  # a mission spooling up: home
    auto.mission = square_items()
    auto.handle(cmd(lc.SetMode, CopterMode.AUTO), 0, GROUND)
    assert auto.handle(cmd(lc.MissionStart, 0, 0), 0, GROUND).result == ACCEPTED
    _lose_the_gcs(auto, GROUND)
    assert auto.armed and auto.mode == CopterMode.RTL
    low = armed_in(CopterMode.GUIDED, **gcs)  # after a flight, hovering below 0.3 m
    low.handle(cmd(lc.Takeoff, 5.0), 0, GROUND)
    low.update(1_000_000, air(z=5.0))
    low.handle(cmd(lc.PositionTarget, (0.0, 0.0, 0.2)), 1_000_000, air(z=5.0))
    low.update(5_000_000, air(z=0.2))
    _lose_the_gcs(low, air(z=0.2))
    assert low.armed and low.mode == CopterMode.RTL
    stab = armed_in(CopterMode.STABILIZE, view=air(), **gcs)  # the throttle at the bottom
    stab.rc.override([1500, 1500, 1000, 1500], 5_000_000)
    assert _lose_the_gcs(stab, air()) is None and not stab.armed


def test_the_radio_and_gcs_failsafes_decide_alike_and_rtl_on_the_ground_stays_there():
    """Review of 64eb1a4: the radio failsafe disarmed below 0.3 m in the air and an AUTO
    mission spooling up, and did not disarm STABILIZE with the throttle at the bottom, where
    the GCS failsafe (and ArduCopter's should_disarm_on_failsafe, which both use) decide the
    other way; and the RTL a failsafe picks on the ground took off (to 2.2 m, home, landed),
    where ArduCopter's RTL holds a landed vehicle at ground idle until DISARM_DELAY."""
    from cvpp_sitl.autopilot.safety import FailsafeOptions

    def radio_lost(c, view, t_us=2_000_000):
        c.handle(cmd(lc.RcOverride, (1500, 1500, 1300, 1500) + (None,) * 14), 0, view)
        c.update(10_000, view)
        c.update(t_us, view)  # RC_FS_TIMEOUT (1 s) later

    low = armed_in(CopterMode.GUIDED)  # after a flight, hovering at 0.2 m in LOITER
    low.handle(cmd(lc.Takeoff, 5.0), 0, GROUND)
    low.update(1_000, air(z=5.0))
    low.handle(cmd(lc.SetMode, CopterMode.LOITER), 2_000, air(z=0.2))
    radio_lost(low, air(z=0.2))
    assert low.armed and low.mode == CopterMode.RTL
    stab = armed_in(CopterMode.STABILIZE, view=air())
    stab.handle(cmd(lc.RcOverride, (1500, 1500, 1000, 1500) + (None,) * 14), 0, air())
    stab.update(10_000, air())
    stab.update(2_000_000, air())  # the stick at the bottom, then no input
    assert not stab.armed
    for options, mode in ((int(FailsafeOptions.CONTINUE_AUTO_ON_RC), CopterMode.AUTO),
                          (0, CopterMode.RTL)):
        auto = armed_in(CopterMode.GUIDED, disarm_delay_s=10.0)  # a mission spooling up
        auto.safety.configure(options=options)
        auto.mission = square_items()
        auto.handle(cmd(lc.SetMode, CopterMode.AUTO), 0, GROUND)
        auto.handle(cmd(lc.MissionStart, 0, 0), 0, GROUND)
        radio_lost(auto, GROUND)
        assert auto.armed and auto.mode == mode
    t = 2_000_000
    while auto.armed and t < 20_000_000:  # RTL on the ground: ground idle, then disarmed
        t += 10_000
        sp = auto.update(t, GROUND)
        assert sp is None or (sp.phase == Phase.IDLE and sp.pos_enu_m[2] < 0.0), sp
    assert not auto.armed and t == pytest.approx(12_000_000, abs=20_000)


def test_the_gcs_failsafe_switches_rtl_to_land_and_land_to_rtl_as_fs_gcs_enable_says():
    """ArduCopter's failsafe_gcs_on_event has no "already going home or down" exception: with
    FS_GCS_ENABLE 5 an RTL becomes LAND, with 1 a LAND becomes RTL unless FS_OPTIONS bit 3
    continues a landing (review of 64eb1a4: both carried on). FS_OPTIONS bit 4 continues the
    modes whose is_autopilot() is false (BRAKE too, not CIRCLE)."""
    from cvpp_sitl.autopilot.safety import FailsafeOptions

    for enable, start, end, options in (
            (5, CopterMode.RTL, CopterMode.LAND, 0), (1, CopterMode.LAND, CopterMode.RTL, 0),
            (1, CopterMode.LAND, CopterMode.LAND, int(FailsafeOptions.CONTINUE_LANDING)),
            (1, CopterMode.BRAKE, CopterMode.BRAKE, int(FailsafeOptions.CONTINUE_PILOT_ON_GCS)),
            (1, CopterMode.CIRCLE, CopterMode.RTL, int(FailsafeOptions.CONTINUE_PILOT_ON_GCS))):
        c = armed_in(CopterMode.GUIDED, view=air(), fs_gcs_enable=enable, fs_gcs_timeout_s=5.0)
        c.safety.configure(options=options)
        c.update(0, air(), last_gcs_heartbeat_us=0)
        assert c.handle(cmd(lc.SetMode, start), 0, air()).result == ACCEPTED
        _lose_the_gcs(c, air())
        assert c.mode == end, (enable, start, options)


def test_a_landing_goes_on_through_the_radio_and_gcs_failsafes_as_arducopter_says():
    """Review of ea67412: a LAND forced by a critical battery (BATT_FS_CRT_ACT 1) became an RTL
    when the radio or the GCS failsafe followed (climbing to RTL_ALT and home on a critical
    pack); ArduCopter keeps landing then, whatever FS_OPTIONS says. FS_OPTIONS bit 3 keeps a
    landing too, in LAND (ArduCopter's action: an RTL's landing becomes LAND)."""
    from cvpp_sitl.autopilot.battery import BatteryConfig
    from cvpp_sitl.autopilot.safety import FailsafeOptions
    from cvpp_sitl.model.battery import power_module_pins

    high = air(x=30.0, z=10.0)
    for which in ("radio", "gcs"):
        c = armed_in(CopterMode.GUIDED, view=high, fs_gcs_enable=1, fs_gcs_timeout_s=5.0)
        c.safety.battery.config = BatteryConfig(critical_volt=10.5, low_timer_s=0.0,
                                                critical_action=1)
        c.safety.battery.measure(0, *power_module_pins(12.4, 1.0))
        c.handle(cmd(lc.RcOverride, (1500, 1500, 1500, 1500) + (None,) * 14), 0, high)
        c.update(10_000, high, last_gcs_heartbeat_us=10_000)
        c.safety.battery.measure(20_000, *power_module_pins(10.0, 6.0))
        c.update(20_000, high, last_gcs_heartbeat_us=20_000)
        assert c.mode == CopterMode.LAND
        t = 20_000
        while t < 7_000_000:  # the radio's input stops, or the GCS's heartbeats
            t += 20_000
            if which == "gcs":
                c.handle(cmd(lc.RcOverride, (1500, 1500, 1500, 1500) + (None,) * 14), t, high)
            c.update(t, high, last_gcs_heartbeat_us=20_000 if which == "gcs" else t)
        assert c.failsafe and c.mode == CopterMode.LAND, which
        assert any("continuing to land" in text for _, text in c.pop_texts())
    auto = armed_in(CopterMode.GUIDED, view=high, fs_gcs_enable=1, fs_gcs_timeout_s=5.0)
    auto.safety.configure(options=int(FailsafeOptions.CONTINUE_LANDING))
    auto.mission = (MissionItem(seq=1, command=mavlink.MAV_CMD_NAV_LAND),)
    auto.handle(cmd(lc.SetMode, CopterMode.AUTO), 0, high)  # in the air: its landing starts
    assert auto.update(0, high, last_gcs_heartbeat_us=0).phase == Phase.LAND
    _lose_the_gcs(auto, high)
    assert auto.mode == CopterMode.LAND  # (not AUTO's landing carried on, nor RTL)


def test_the_leg_to_a_land_points_position_is_not_a_landing_for_the_failsafes():
    """Review of 3a01b45: a NAV_LAND with a location first flies to it (in the LAND phase), and
    a failsafe on that leg with FS_OPTIONS bit 3 landed the vehicle where it was, 76 m short
    of the point. ArduCopter's is_landing() is the descent only: on the leg, AUTO carries on
    with bit 1 and else RTLs."""
    from cvpp_sitl.autopilot.safety import FailsafeOptions

    far = MissionItem(seq=1, command=mavlink.MAV_CMD_NAV_LAND, x=47.3985, y=8.5456, z=0.0)
    high = air(z=10.0)
    for options, mode in ((int(FailsafeOptions.CONTINUE_LANDING), CopterMode.RTL),
                          (int(FailsafeOptions.CONTINUE_LANDING
                               | FailsafeOptions.CONTINUE_AUTO_ON_GCS), CopterMode.AUTO)):
        c = armed_in(CopterMode.GUIDED, view=high, fs_gcs_enable=1, fs_gcs_timeout_s=5.0)
        c.safety.configure(options=options)
        c.mission = (far,)
        c.handle(cmd(lc.SetMode, CopterMode.AUTO), 0, high)
        assert c.update(0, high, last_gcs_heartbeat_us=0).phase == Phase.LAND  # (the leg)
        _lose_the_gcs(c, high)
        assert c.mode == mode, options


def test_a_battery_failsafe_keeps_to_the_highest_priority_action_taken():
    """Review of 3a01b45: BATT_FS_LOW_ACT 1 (LAND) and BATT_FS_CRT_ACT 2 (RTL): the low level
    landed the vehicle and the critical one then flew it up and home. ArduCopter takes a later
    level's action only if its priority is as high or higher (terminate, land, RTL, SmartRTL
    or land, SmartRTL, none), and what a radio or GCS failsafe lets go on is the action taken,
    not the parameters as they are now."""
    from cvpp_sitl.autopilot.battery import BatteryConfig
    from cvpp_sitl.model.battery import power_module_pins

    high = air(x=30.0, z=10.0)
    c = armed_in(CopterMode.GUIDED, view=high)
    c.safety.battery.config = BatteryConfig(low_volt=11.0, critical_volt=10.5, low_timer_s=0.0,
                                            low_action=1, critical_action=2)
    c.safety.battery.measure(0, *power_module_pins(12.4, 1.0))
    c.update(0, high)
    c.safety.battery.measure(10_000, *power_module_pins(10.8, 6.0))  # low: LAND
    c.update(10_000, high)
    assert c.mode == CopterMode.LAND
    c.safety.battery.measure(20_000, *power_module_pins(10.2, 6.0))  # critical: RTL's lower
    c.update(20_000, high)
    assert c.mode == CopterMode.LAND
    assert any("critical" in text for _, text in c.pop_texts())
    c.safety.battery.config = BatteryConfig(low_action=2, critical_action=2)
    assert c.safety.battery_forces_landing()  # the LAND taken, whatever the numbers now


def test_a_battery_failsafe_with_fs_options_bit_3_lands_a_descent_in_land():
    """Review of 3a01b45: a battery failsafe during a mission's (or an RTL's) descent with
    FS_OPTIONS bit 3 stayed in that mode; ArduCopter's action is LAND (handle_battery_failsafe),
    as its radio and GCS failsafes do."""
    from cvpp_sitl.autopilot.battery import BatteryConfig
    from cvpp_sitl.autopilot.safety import FailsafeOptions
    from cvpp_sitl.model.battery import power_module_pins

    high = air(z=10.0)
    c = armed_in(CopterMode.GUIDED, view=high)
    c.safety.configure(options=int(FailsafeOptions.CONTINUE_LANDING))
    c.safety.battery.config = BatteryConfig(low_volt=11.0, low_timer_s=0.0, low_action=2)
    c.safety.battery.measure(0, *power_module_pins(12.4, 1.0))
    c.mission = (MissionItem(seq=1, command=mavlink.MAV_CMD_NAV_LAND),)
    c.handle(cmd(lc.SetMode, CopterMode.AUTO), 0, high)  # its descent, at once
    c.update(0, high)
    c.safety.battery.measure(10_000, *power_module_pins(10.8, 6.0))
    c.update(10_000, high)
    assert c.mode == CopterMode.LAND
    assert any("continuing to land" in text for _, text in c.pop_texts())


def test_the_battery_failsafe_disarms_when_landed_only_and_acts_once_armed():
    """Review of c40fd93, as ArduCopter's handle_battery_failsafe and check_failsafes: the
    battery failsafe disarmed whenever the vehicle was below 0.3 m (in the air, at 0.25 m in a
    LAND), where ArduCopter's should_disarm_on_failsafe (landed) decides, as the radio and GCS
    failsafes here; with action 0 on the ground it did not disarm; and a level reached while
    disarmed was only announced, so a forced arm flew on a low pack with no failsafe at all
    (ArduCopter checks the battery only while armed: the level acts at arming)."""
    from cvpp_sitl.autopilot.battery import BatteryConfig
    from cvpp_sitl.model.battery import power_module_pins

    def low_pack(c, action, t_us=10_000, view=GROUND):
        c.safety.battery.config = BatteryConfig(low_volt=11.0, low_timer_s=0.0,
                                                low_action=action)
        c.safety.battery.measure(0, *power_module_pins(12.4, 1.0))
        c.update(0, view)
        c.safety.battery.measure(t_us, *power_module_pins(10.8, 6.0))
        return c.update(t_us, view)

    low = armed_in(CopterMode.GUIDED)  # a flight, then LAND at 0.25 m
    low.handle(cmd(lc.Takeoff, 5.0), 0, GROUND)
    low.update(1_000, air(z=5.0))
    low.handle(cmd(lc.SetMode, CopterMode.LAND), 2_000, air(z=0.25))
    low_pack(low, 2, view=air(z=0.25))
    assert low.armed and low.mode == CopterMode.RTL
    ground = armed_in(CopterMode.GUIDED)
    low_pack(ground, 0)  # report only, but landed: disarm
    assert not ground.armed
    forced = Commander(PX4_DEFAULT_HOME)
    forced.handle(cmd(lc.SetMode, CopterMode.GUIDED), 0, air())
    low_pack(forced, 2, view=air())  # disarmed: the level waits
    assert forced.handle(cmd(lc.Arm, force=True), 20_000, air()).result == ACCEPTED
    forced.update(30_000, air())
    assert forced.armed and forced.mode == CopterMode.RTL


def test_land_complete_for_the_landed_state_holds_through_a_spool_up_and_not_after_lift_off():
    """Review of 86a00d8 (the landed state from the onboard side): a GUIDED takeoff said
    TAKEOFF (MAVSDK: in the air) for the 1.6 s it sat spooling up on the ground, and an AUTO
    takeoff said ON_GROUND for 0.65 s in the air, up to the land detector's 0.3 m. ArduCopter's
    land_complete holds until the rotor has run up and the takeoff starts."""
    c = armed_in(CopterMode.GUIDED)
    c.update(0, GROUND)
    assert c.land_complete(GROUND)
    c.handle(cmd(lc.Takeoff, 5.0), 10_000, GROUND)
    for k in range(2, 170):  # 1.7 s spooling up
        c.update(k * 10_000, GROUND)
        assert c.land_complete(GROUND)
    auto = armed_in(CopterMode.GUIDED)
    auto.mission = square_items()
    auto.handle(cmd(lc.SetMode, CopterMode.AUTO), 0, GROUND)
    auto.handle(cmd(lc.MissionStart, 0, 0), 0, GROUND)
    auto.update(10_000, GROUND)
    assert auto.land_complete(GROUND)
    just_off = VehicleView(np.array([0.0, 0.0, 0.1]), np.array([0.0, 0.0, 0.5]), False)
    auto.update(20_000, just_off)
    assert auto.landed and not auto.land_complete(just_off)  # (detector: not yet 0.3 m)


def test_fs_options_defaults_to_arducopters_continue_in_pilot_modes():
    """ArduCopter's FS_OPTIONS default is 16 (continue in pilot controlled modes on a GCS
    failsafe): a pilot flying LOITER keeps it when the ground station goes; it was 0 here, and
    since ea67412 (bit 4 acted) the vehicle switched to RTL under the pilot."""
    from cvpp_sitl.autopilot.paramstore import ParamStore

    c = armed_in(CopterMode.LOITER, view=air(), fs_gcs_enable=1, fs_gcs_timeout_s=5.0)
    c.update(0, air(), last_gcs_heartbeat_us=0)
    _lose_the_gcs(c, air())
    assert c.failsafe and c.mode == CopterMode.LOITER
    assert ParamStore().get("FS_OPTIONS") == 16


def test_an_rtl_held_on_the_ground_stays_held_when_the_land_detector_clears():
    """Review of ea67412: an RTL entered landed held ground idle only while ``landed`` held; a
    bounce that cleared it left RTL flying a LOITER hold at the ground point, with no return.
    The hold lasts until the next mode (or DISARM_DELAY), as ArduCopter's ground handling."""
    c = armed_in(CopterMode.GUIDED, disarm_delay_s=10.0)
    c.mission = square_items()
    c.handle(cmd(lc.SetMode, CopterMode.AUTO), 0, GROUND)
    c.handle(cmd(lc.MissionStart, 0, 0), 0, GROUND)
    c.update(0, GROUND)
    assert c.handle(cmd(lc.SetMode, CopterMode.RTL), 10_000, GROUND).result == ACCEPTED
    c.update(20_000, air(z=0.8))  # a bounce: flying for the land detector
    for k in range(3, 300):
        sp = c.update(k * 10_000, GROUND)
        assert sp.phase == Phase.IDLE and sp.pos_enu_m[2] < 0.0, (k, sp)


def test_no_arming_while_the_gcs_failsafe_is_on():
    """ArduCopter's arming check "GCS failsafe on": here a failsafe latched while disarmed
    let the vehicle arm and fly, and it never acted (review of bf45348)."""
    c = Commander(PX4_DEFAULT_HOME, CommanderConfig(fs_gcs_enable=1, fs_gcs_timeout_s=5.0))
    c.handle(cmd(lc.SetMode, CopterMode.GUIDED), 0, GROUND)
    _lose_the_gcs(c, GROUND)
    d = c.handle(cmd(lc.Arm), 5_200_000, GROUND)
    assert d.result == DENIED and d.text == "PreArm: GCS failsafe on"
    c.update(5_300_000, GROUND, last_gcs_heartbeat_us=5_250_000)  # heartbeats again
    assert c.handle(cmd(lc.Arm), 5_300_000, GROUND).result == ACCEPTED


def test_gcs_failsafe_switches_to_rtl_in_simulated_time():
    c = armed_in(CopterMode.GUIDED, view=air(), fs_gcs_enable=1, fs_gcs_timeout_s=5.0)
    c.update(4_000_000, air(), last_gcs_heartbeat_us=0)
    assert c.mode == CopterMode.GUIDED and not c.failsafe
    c.update(5_100_000, air(), last_gcs_heartbeat_us=0)
    assert c.mode == CopterMode.RTL and c.failsafe
    c.update(5_200_000, air(), last_gcs_heartbeat_us=5_150_000)
    assert not c.failsafe
    off = armed_in(CopterMode.GUIDED, view=air())  # default: off, as ArduPilot
    off.update(100_000_000, air(), last_gcs_heartbeat_us=0)
    assert off.mode == CopterMode.GUIDED and not off.failsafe
    with pytest.raises(ValueError, match="fs_gcs_enable"):
        CommanderConfig(fs_gcs_enable=3)


def test_streamed_velocity_targets_keep_moving_the_reference():
    # MAVSDK offboard and MAVProxy `velocity` stream velocity targets at 20 Hz.
    c = armed_in(CopterMode.GUIDED, view=air())
    view, t = air(), 0
    for k in range(1500):  # 10 s streaming 1 m/s north at 20 Hz, then "stop" for 5 s
        if k % 5 == 0:
            c.handle(cmd(lc.PositionTarget, vel_enu_m_s=(0.0, 1.0 if k < 1000 else 0.0, 0.0)),
                     t, view)
        sp = c.update(t, view)
        view = VehicleView(sp.pos_enu_m, sp.vel_enu_m_s, False)
        t += 10_000
        if k == 999:  # at 9.99 s: 1 s speeding up (0.5 m), 8.99 s at 1 m/s
            assert sp.pos_enu_m[1] == pytest.approx(9.49, abs=1e-6)
            assert sp.vel_enu_m_s[1] == pytest.approx(1.0)
    assert sp.pos_enu_m[1] == pytest.approx(10.0, abs=0.02)  # 1 s slowing down (0.5 m)
    assert_allclose(sp.vel_enu_m_s, 0.0)


def test_streamed_position_and_velocity_targets_are_flown_as_a_trajectory():
    """MAVSDK offboard's ``set_position_velocity_ned``, a script streaming a trajectory: a
    position target with a velocity is a moving point, as ArduCopter's GUIDED flies it (the
    position advanced along the velocity, the velocity fed forward to the controller).
    Regression: the velocity was ignored and the reference braked toward each target in turn,
    trailing a 2 m/s stream by u^2 / 2a = 2 m at 10 Hz."""
    c = armed_in(CopterMode.GUIDED, view=air())
    view, t = air(), 0
    refs = []
    for _ in range(200):  # 20 s at 10 Hz: 2 m/s east along y = 0, z = 5, from x = 0
        c.handle(cmd(lc.PositionTarget, (2.0 * t * 1e-6, 0.0, 5.0), (2.0, 0.0, 0.0)), t, view)
        for _ in range(10):
            sp = c.update(t, view)
            refs.append((t, sp.pos_enu_m.copy(), sp.vel_enu_m_s.copy()))
            view = VehicleView(sp.pos_enu_m, sp.vel_enu_m_s, False)
            t += 10_000
    late = [(t, p, v) for t, p, v in refs if t >= 8_000_000]  # caught up by then
    assert max(abs(p[0] - 2.0 * t * 1e-6) for t, p, _ in late) < 0.02
    assert all(v[0] == pytest.approx(2.0) and abs(p[1]) < 1e-9 for _, p, v in late)
    x = np.array([p[0] for _, p, _ in refs])
    # the catch-up from rest at the legs' 1 m/s^2: no jump in the feed-forward at the first
    # update (at the target's time: review of cd2da68, it read 2 m/s there), and no faster
    # after (within 6 %: the discrete braking's last 10 ms step onto the point)
    assert [v[0] for _, _, v in refs[:3]] == pytest.approx([0.0, 0.01, 0.02])
    accel = np.diff(np.diff(x)) / 0.01**2
    assert np.all(np.abs(accel) <= 1.0 * 1.06), np.abs(accel).max()
    assert max(p[0] - 2.0 * t * 1e-6 for t, p, _ in refs) < 0.02  # no overshoot of the point
    # the stream stops: the point stops where the last target's velocity led it, 3 s on
    # (GUID_TIMEOUT), and the reference comes to rest there
    last_x = 2.0 * (t - 10_000) * 1e-6 - 0.18  # the last target: 0.18 s before the end
    for _ in range(1000):
        sp = c.update(t, view)
        view = VehicleView(sp.pos_enu_m, sp.vel_enu_m_s, False)
        t += 10_000
    assert sp.pos_enu_m[0] == pytest.approx(last_x + 2.0 * 3.0, abs=0.02)
    assert_allclose(sp.vel_enu_m_s, 0.0)


def test_selecting_the_mode_in_force_does_not_restart_it():
    c = armed_in(CopterMode.GUIDED)
    c.handle(cmd(lc.Takeoff, 5.0), 0, GROUND)
    c.update(0, GROUND)
    z = c.update(1_200_000, air(z=1.2)).pos_enu_m[2]
    assert c.handle(cmd(lc.SetMode, CopterMode.GUIDED), 1_200_000, air(z=1.2)).result == ACCEPTED
    sp = c.update(2_200_000, air(z=2.2))
    assert sp.pos_enu_m[2] == pytest.approx(z + 1.0) and sp.phase == Phase.TAKEOFF  # climbing


def test_a_finished_mission_starts_again_from_its_first_item():
    c = armed_in(CopterMode.GUIDED, view=air())
    c.handle(cmd(lc.MissionUploaded, items=square_items()), 0, air())
    c.mission_seq, c.mission_finished = 4, True  # as after the LAND item completed
    c.handle(cmd(lc.MissionStart), 0, air())
    c.update(10_000, air())
    assert c.mission_seq <= 2  # from item 1 (its TAKEOFF completes at once in the air)


def test_setpoints_outside_guided_warn_once_per_mode():
    c = armed_in(CopterMode.LOITER, view=air())
    for k in range(20):
        c.handle(cmd(lc.PositionTarget, pos_enu_m=(1, 2, 3)), k * 50_000, air())
    assert len([t for _, t in c.pop_texts() if "Setpoint ignored" in t]) == 1


def test_change_speed_lasts_until_the_mode_changes_and_minus_2_restores_the_default():
    c = armed_in(CopterMode.GUIDED, view=air())
    default = c.executor_config.cruise_speed_m_s
    c.handle(cmd(lc.ChangeSpeed, lc.SpeedType.GROUNDSPEED, 5.0), 0, air())
    assert c.executor_config.cruise_speed_m_s == 5.0
    c.handle(cmd(lc.ChangeSpeed, lc.SpeedType.GROUNDSPEED, None), 0, air())
    assert c.executor_config.cruise_speed_m_s == default
    c.handle(cmd(lc.ChangeSpeed, lc.SpeedType.GROUNDSPEED, 5.0), 0, air())
    c.handle(cmd(lc.SetMode, CopterMode.LOITER), 0, air())
    assert c.executor_config.cruise_speed_m_s == default
