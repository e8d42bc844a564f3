"""Geofence and rally points: geometry, breach logic, the return target, the mission protocol.

ArduPilot's semantics (AC_Fence, AP_Rally, ArduCopter's ModeRTL) in the local ENU frame; the
link layer through the in-memory ground station (mission_type 1 and 2 as QGroundControl and
MAVProxy upload them). World frame: x East, y North, z Up [m] around home.
"""

import math

import numpy as np
import pytest

from cvpp_sitl.autopilot import commands as lc
from cvpp_sitl.autopilot.commander import ACCEPTED, DENIED, Commander
from cvpp_sitl.autopilot.fence import (
    BACKUP_DISTANCE_M,
    MANUAL_RECOVERY_US,
    FenceConfig,
    FenceItem,
    FenceType,
    Geofence,
    point_in_polygon,
    zones_from_items,
)
from cvpp_sitl.autopilot.mission import VehicleView
from cvpp_sitl.autopilot.paramstore import ParamStore
from cvpp_sitl.autopilot.rtl import RallyItem, RallyPoints, ReturnConfig, plan_return
from cvpp_sitl.autopilot.vocabulary import CopterMode
from cvpp_sitl.link.dialect import MissionResult
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.link.endpoint import MavlinkEndpoint
from cvpp_sitl.model.frames import PX4_DEFAULT_HOME, enu_to_geodetic
from cvpp_sitl.testing.fake_gcs import FakeGcs

HOME = PX4_DEFAULT_HOME
FENCE, RALLY = mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY
POLY_IN = mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
POLY_EX = mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
CIRCLE_IN = mav.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
CIRCLE_EX = mav.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION


def ll(east_m, north_m):
    lat, lon, _ = enu_to_geodetic(HOME, (east_m, north_m, 0.0))
    return float(lat), float(lon)


def fence_item(seq, command, param1, east_m, north_m):
    return FenceItem(seq, command, param1, *ll(east_m, north_m))


def square(command, half_m, seq0=0, center=(0.0, 0.0)):
    cx, cy = center
    corners = [(-half_m, -half_m), (half_m, -half_m), (half_m, half_m), (-half_m, half_m)]
    return [fence_item(seq0 + i, command, 4, cx + x, cy + y) for i, (x, y) in enumerate(corners)]


def view(x, y, z, on_ground=False):
    return VehicleView(np.array([x, y, z], float), np.zeros(3), on_ground)


# --- geometry --------------------------------------------------------------------------------
def test_point_in_polygon_and_zones_from_items():
    tri = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    assert point_in_polygon((1.0, 1.0), tri) and not point_in_polygon((6.0, 6.0), tri)
    zones = zones_from_items(square(POLY_IN, 50.0) + [fence_item(4, CIRCLE_EX, 5.0, 20.0, 0.0)],
                             HOME)
    assert len(zones) == 2 and zones[0].inclusion and not zones[1].inclusion
    np.testing.assert_allclose(zones[0].vertices_en_m[2], (50.0, 50.0), atol=1e-6)
    np.testing.assert_allclose(zones[1].center_en_m, (20.0, 0.0), atol=1e-6)
    assert zones[1].radius_m == 5.0


@pytest.mark.parametrize("items, message", [
    (square(POLY_IN, 10.0)[:3], "has only 3 consecutive vertex items"),
    ([fence_item(0, POLY_IN, 2, 0, 0), fence_item(1, POLY_IN, 2, 1, 0)], "vertex count"),
    ([fence_item(0, CIRCLE_IN, 0.0, 0, 0)], "radius must be > 0"),
    ([fence_item(i, POLY_IN, 3, float(i), 0.0) for i in range(3)], "no area"),
])
def test_bad_fences_are_refused_naming_the_item(items, message):
    with pytest.raises(ValueError, match=message):
        zones_from_items(items, HOME)


# --- breaches --------------------------------------------------------------------------------
def test_circle_and_altitude_breaches_are_new_once_then_again_beyond_the_backup_fence():
    f = Geofence(FenceConfig(enabled=True, types=int(FenceType.CIRCLE | FenceType.ALT_MAX),
                             radius_m=50.0, alt_max_m=30.0))
    assert f.check(0, (10.0, 0.0, 5.0), armed=True) == FenceType(0)
    assert f.check(1, (50.0, 0.0, 5.0), armed=True) == FenceType.CIRCLE  # at the radius
    assert f.check(2, (60.0, 0.0, 5.0), armed=True) == FenceType(0)  # still the same breach
    assert f.breach_distance_m(FenceType.CIRCLE) == pytest.approx(10.0)
    assert f.check(3, (50.0 + BACKUP_DISTANCE_M + 1.0, 0, 5), armed=True) == FenceType.CIRCLE
    assert f.check(4, (0.0, 0.0, 31.0), armed=True) == FenceType.ALT_MAX
    assert f.breaches == FenceType.ALT_MAX  # the circle breach cleared back inside
    assert f.breach_count == 3 and f.last_breach == FenceType.ALT_MAX
    assert f.check(5, (0.0, 0.0, 10.0), armed=True) == FenceType(0) and not f.breaches


def test_polygon_inclusion_and_exclusion_zones():
    f = Geofence(FenceConfig(enabled=True, types=int(FenceType.POLYGON)))
    f.set_items(square(POLY_IN, 40.0) + [fence_item(4, CIRCLE_EX, 5.0, 20.0, 0.0)], HOME)
    assert not f.violations((0.0, 0.0, 10.0))
    assert f.violations((45.0, 0.0, 10.0)) == FenceType.POLYGON  # outside the inclusion
    assert f.violations((21.0, 0.0, 10.0)) == FenceType.POLYGON  # inside the exclusion
    assert not f.allows((0.0, 38.5, 10.0), margin_m=2.0) and f.allows((0.0, 37.0, 10.0), 2.0)
    assert f.prearm_failure((45.0, 0.0, 0.0)) == "vehicle outside fence"
    assert f.prearm_failure((0.0, 0.0, 0.0)) is None


def test_floor_counts_only_after_climbing_above_it_and_can_be_disabled():
    f = Geofence(FenceConfig(enabled=True, types=int(FenceType.ALT_MIN), alt_min_m=5.0))
    assert f.check(0, (0, 0, 0.0), armed=True) == FenceType(0)  # on the ground, not armed yet
    f.check(1, (0, 0, 6.0), armed=True)
    assert f.floor_enabled
    assert f.check(2, (0, 0, 4.0), armed=True) == FenceType.ALT_MIN
    f.disable_floor()
    assert f.check(3, (0, 0, 3.0), armed=True) == FenceType(0) and not f.breaches


def test_manual_recovery_ignores_breaches_for_ten_seconds():
    f = Geofence(FenceConfig(enabled=True, types=int(FenceType.CIRCLE), radius_m=30.0))
    assert f.check(0, (31.0, 0, 5), armed=True)
    f.manual_recovery_start(1_000_000)
    far = (31.0 + BACKUP_DISTANCE_M + 5.0, 0, 5)
    assert f.check(1_000_000 + MANUAL_RECOVERY_US - 1, far, armed=True) == FenceType(0)
    assert f.check(1_000_000 + MANUAL_RECOVERY_US, far, armed=True) == FenceType.CIRCLE


# --- rally points and the return target --------------------------------------------------------
def rally(*points_enu):
    r = RallyPoints()
    r.set_items([RallyItem(i, *ll(e, n), alt) for i, (e, n, alt) in enumerate(points_enu)], HOME)
    return r


def test_rtl_goes_to_the_nearest_rally_point_or_home():
    r = rally((100.0, 0.0, 20.0), (0.0, 80.0, 10.0))
    cfg = ReturnConfig(rally_limit_m=0.0, rally_incl_home=True, cone_slope=0.0)
    plan = plan_return((90.0, 10.0, 5.0), 15.0, cfg, r)
    assert plan.rally_seq == 0 and plan.target_en_m == pytest.approx((100.0, 0.0), abs=1e-6)
    assert plan.alt_m == pytest.approx(20.0)  # the rally point's altitude is above RTL_ALT
    assert plan_return((0.0, 60.0, 5.0), 15.0, cfg, r).rally_seq == 1
    assert plan_return((5.0, 5.0, 5.0), 15.0, cfg, r).rally_seq is None  # home is nearer
    only_rally = ReturnConfig(rally_incl_home=False, rally_limit_m=0.0, cone_slope=0.0)
    assert plan_return((5.0, 5.0, 5.0), 15.0, only_rally, r).rally_seq == 1


def test_rally_limit_and_fence_validity():
    r = rally((500.0, 0.0, 10.0))
    near_home = ReturnConfig(rally_limit_m=300.0, rally_incl_home=False)
    assert plan_return((150.0, 0.0, 5.0), 15.0, near_home, r).rally_seq is None  # beyond 300 m
    assert plan_return((250.0, 0.0, 5.0), 15.0, near_home, r).rally_seq == 0  # within it
    fence = Geofence(FenceConfig(enabled=True, types=int(FenceType.CIRCLE), radius_m=400.0))
    no_limit = ReturnConfig(rally_limit_m=0.0, rally_incl_home=False)
    assert plan_return((350.0, 0.0, 5.0), 15.0, no_limit, r, fence).rally_seq is None


def test_return_altitude_rules_of_arducopter():
    r = RallyPoints()
    cfg = ReturnConfig(cone_slope=0.0)
    assert plan_return((50.0, 0.0, 5.0), 15.0, cfg, r).alt_m == 15.0  # climbs to RTL_ALT
    assert plan_return((50.0, 0.0, 25.0), 15.0, cfg, r).alt_m == 25.0  # never descends
    climb = ReturnConfig(cone_slope=0.0, climb_min_m=4.0)
    assert plan_return((50.0, 0.0, 14.0), 15.0, climb, r).alt_m == 18.0  # RTL_CLIMB_MIN
    cone = ReturnConfig(cone_slope=3.0)
    assert plan_return((2.0, 0.0, 1.0), 15.0, cone, r).alt_m == pytest.approx(6.0)  # 3 x 2 m
    fence = Geofence(FenceConfig(enabled=True, types=int(FenceType.ALT_MAX), alt_max_m=12.0,
                                 margin_m=2.0))
    assert plan_return((50.0, 0.0, 5.0), 15.0, cfg, r, fence).alt_m == 10.0  # under the fence


# --- the commander's fence actions ---------------------------------------------------------------
def cmd(cls, *args, **kw):
    return cls(*args, origin=lc.Origin(0, 255, 190), **kw)


def flying_commander(**fence):
    c = Commander(HOME)
    c.safety.configure(fence=FenceConfig(enabled=True, types=int(FenceType.CIRCLE), **fence))
    ground = view(0, 0, 0, on_ground=True)
    c.handle(cmd(lc.SetMode, CopterMode.GUIDED), 0, ground)
    assert c.handle(cmd(lc.Arm), 0, ground).result == ACCEPTED
    c.handle(cmd(lc.Takeoff, 10.0), 0, ground)
    c.update(10_000, view(0, 0, 10.0))
    return c


def test_a_breach_in_flight_switches_to_rtl_and_says_so():
    c = flying_commander(radius_m=30.0, action=1)
    c.pop_texts()
    c.update(20_000, view(31.0, 0.0, 10.0))
    assert c.mode == CopterMode.RTL
    assert any("Fence breached: circle; RTL" in t for _, t in c.pop_texts())
    c.update(30_000, view(10.0, 0.0, 10.0))
    assert any(t == "Fence breach cleared" for _, t in c.pop_texts())


@pytest.mark.parametrize("action, mode", [(0, CopterMode.GUIDED), (2, CopterMode.LAND),
                                          (4, CopterMode.BRAKE), (5, CopterMode.SMART_RTL),
                                          (3, CopterMode.SMART_RTL)])
def test_fence_actions(action, mode):
    c = flying_commander(radius_m=30.0, action=action)
    c.update(20_000, view(31.0, 0.0, 10.0))
    assert c.mode == mode and c.armed


@pytest.mark.parametrize("action, mode", [(3, CopterMode.RTL), (5, CopterMode.LAND)])
def test_smartrtl_fence_actions_without_a_path_fall_back(action, mode):
    c = flying_commander(radius_m=30.0, action=action)
    c.path.failure = "SmartRTL deactivated: buffer full"  # no path to retrace
    c.pop_texts()
    c.update(20_000, view(31.0, 0.0, 10.0))
    assert c.mode == mode and c.armed
    assert any(t == f"Fence breached: circle; {mode.name}" for _, t in c.pop_texts())


def test_far_outside_the_fence_the_action_is_land():
    c = flying_commander(radius_m=30.0, action=1)
    c.update(20_000, view(131.0, 0.0, 10.0))  # 101 m beyond
    assert c.mode == CopterMode.LAND


def test_prearm_refuses_outside_the_fence_and_do_fence_enable():
    c = Commander(HOME)
    c.safety.configure(fence=FenceConfig(enabled=True, types=int(FenceType.CIRCLE), radius_m=30))
    outside = view(40.0, 0.0, 0.0, on_ground=True)
    c.update(0, outside)
    c.handle(cmd(lc.SetMode, CopterMode.GUIDED), 0, outside)
    d = c.handle(cmd(lc.Arm), 0, outside)
    assert d.result == DENIED and d.text == "PreArm: vehicle outside fence"
    d = c.handle(cmd(lc.FenceEnable, lc.FenceEnableAction.DISABLE), 0, outside)
    assert d.result == ACCEPTED and d.text == "Fence disabled"
    assert c.handle(cmd(lc.Arm), 0, outside).result == ACCEPTED


# --- the mission protocol, mission_type 1 and 2 ------------------------------------------------
def make():
    ep = MavlinkEndpoint(ParamStore())
    gcs = FakeGcs(ep)
    gcs.poll()
    gcs.clear()
    return ep, gcs


def wire_fence(items):
    return [mav.MAVLink_mission_item_int_message(
        1, 1, it.seq, mav.MAV_FRAME_GLOBAL, it.command, 0, 1, it.param1, 0.0, 0.0, 0.0,
        round(it.lat_deg * 1e7), round(it.lon_deg * 1e7), 0.0, FENCE) for it in items]


def test_fence_upload_download_and_clear():
    ep, gcs = make()
    items = square(POLY_IN, 40.0) + [fence_item(4, CIRCLE_EX, 5.0, 20.0, 0.0)]
    ack = gcs.upload(wire_fence(items), mission_type=FENCE)
    assert ack.type == MissionResult.ACCEPTED and ack.mission_type == FENCE
    (uploaded,) = [c for c in gcs.commands if isinstance(c, lc.FenceUploaded)]
    assert [i.command for i in uploaded.items] == [POLY_IN] * 4 + [CIRCLE_EX]
    assert uploaded.items[4].param1 == 5.0
    down = gcs.download(mission_type=FENCE)
    assert [(m.seq, m.command, m.mission_type) for m in down] == [
        (i, it.command, FENCE) for i, it in enumerate(items)]
    assert gcs.download()[0].seq == 0 and len(gcs.download()) == 1  # the mission is untouched
    gcs.commands.clear()
    gcs.send(mav.MAVLink_mission_clear_all_message(1, 1, FENCE))
    assert gcs.take("MISSION_ACK")[-1].type == MissionResult.ACCEPTED
    assert [type(c) for c in gcs.commands] == [lc.FenceUploaded]
    assert gcs.commands[0].items == () and gcs.download(mission_type=FENCE) == []


def test_an_incomplete_polygon_is_refused_and_the_previous_fence_kept():
    ep, gcs = make()
    good = [fence_item(0, CIRCLE_IN, 100.0, 0.0, 0.0)]
    assert gcs.upload(wire_fence(good), mission_type=FENCE).type == MissionResult.ACCEPTED
    bad = square(POLY_IN, 10.0)[:3] + [fence_item(3, CIRCLE_EX, 5.0, 0.0, 0.0)]
    assert gcs.upload(wire_fence(bad), mission_type=FENCE).type == MissionResult.INVALID
    assert any("previous fence kept" in t for t in gcs.texts())
    assert [m.command for m in gcs.download(mission_type=FENCE)] == [CIRCLE_IN]


def test_rally_upload_and_download_in_both_altitude_frames():
    ep, gcs = make()
    gcs.poll()
    lat, lon = ll(30.0, 40.0)
    items = [
        mav.MAVLink_mission_item_int_message(1, 1, 0, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                             mav.MAV_CMD_NAV_RALLY_POINT, 0, 1, 0, 0, 0, 0,
                                             round(lat * 1e7), round(lon * 1e7), 12.0, RALLY),
        mav.MAVLink_mission_item_message(1, 1, 1, mav.MAV_FRAME_GLOBAL,
                                         mav.MAV_CMD_NAV_RALLY_POINT, 0, 1, 0, 0, 0, 0,
                                         lat, lon, HOME.alt_amsl_m + 7.0, RALLY),
    ]
    assert gcs.upload(items, mission_type=RALLY).type == MissionResult.ACCEPTED
    (up,) = [c for c in gcs.commands if isinstance(c, lc.RallyUploaded)]
    assert [p.alt_m for p in up.items] == pytest.approx([12.0, 7.0])
    assert len(gcs.download(mission_type=RALLY)) == 2


@pytest.mark.parametrize("mission_type, command, ack", [
    (FENCE, mav.MAV_CMD_NAV_WAYPOINT, MissionResult.UNSUPPORTED),
    (RALLY, POLY_IN, MissionResult.UNSUPPORTED),
])
def test_items_of_the_wrong_kind_are_refused(mission_type, command, ack):
    ep, gcs = make()
    item = mav.MAVLink_mission_item_int_message(1, 1, 0, mav.MAV_FRAME_GLOBAL, command, 0, 1, 4,
                                                0, 0, 0, 473977420, 85455940, 0.0, mission_type)
    assert gcs.upload([item], mission_type=mission_type).type == ack


def test_fence_type_circle_of_fence_radius_needs_no_upload():
    f = Geofence(FenceConfig(enabled=True, types=int(FenceType.CIRCLE), radius_m=300.0))
    assert f.allows((0.0, 299.0, 10.0)) and not f.allows((0.0, 301.0, 10.0))
    assert math.isclose(f.config.safe_alt_max_m, 98.0)


# --- RTL's settings, failsafe options, the yaw-rate limit --------------------------------------
def test_rtl_hovers_rtl_loit_time_then_holds_at_rtl_alt_final():
    from cvpp_sitl.autopilot.mission import ExecutorConfig, MissionExecutor, MissionItem, Phase

    plan = ReturnConfig(loiter_s=2.0, final_alt_m=3.0, cone_slope=0.0)
    ex = MissionExecutor(
        (MissionItem(seq=1, command=mav.MAV_CMD_NAV_RETURN_TO_LAUNCH),), HOME,
        ExecutorConfig(rtl_altitude_m=8.0),
        return_planner=lambda p, alt: plan_return(p, alt, plan, RallyPoints()))
    t, sp, phases = 0, None, []
    pos = np.array([6.0, 0.0, 5.0])
    while t < 60_000_000:
        sp = ex.update(t, VehicleView(pos, np.zeros(3), False))
        pos = sp.pos_enu_m.copy()  # a perfect tracker
        phases.append((t, sp.phase, float(pos[2])))
        t += 20_000
    assert np.allclose(sp.pos_enu_m, (0.0, 0.0, 3.0)) and sp.phase == Phase.LOITER
    at_top = [t for t, ph, z in phases if ph == Phase.RTL and abs(z - 8.0) < 1e-9]
    assert at_top and (at_top[-1] - at_top[0]) >= 2_000_000 - 20_000  # the RTL_LOIT_TIME hover
    assert not sp.landed_request_disarm  # holds at RTL_ALT_FINAL, does not land


def test_gcs_failsafe_continues_the_mission_with_fs_options_bit_1():
    from cvpp_sitl.autopilot.commander import CommanderConfig
    from cvpp_sitl.autopilot.mission import MissionItem
    from cvpp_sitl.autopilot.safety import FailsafeOptions

    air = view(0.0, 0.0, 5.0)
    for options, mode in ((0, CopterMode.RTL),
                          (int(FailsafeOptions.CONTINUE_AUTO_ON_GCS), CopterMode.AUTO)):
        c = Commander(HOME, CommanderConfig(fs_gcs_enable=1, fs_gcs_timeout_s=5.0))
        c.safety.configure(options=options)
        c.handle(cmd(lc.MissionUploaded, items=(
            MissionItem(seq=1, command=mav.MAV_CMD_NAV_LOITER_UNLIM, x=HOME.lat_deg,
                        y=HOME.lon_deg, z=5.0),)), 0, air)
        c.handle(cmd(lc.SetMode, CopterMode.GUIDED), 0, air)
        assert c.handle(cmd(lc.Arm), 0, air).result == ACCEPTED
        c.handle(cmd(lc.SetMode, CopterMode.AUTO), 0, air)
        c.update(6_000_000, air, last_gcs_heartbeat_us=0)
        assert c.failsafe and c.mode == mode


def test_atc_rate_y_max_limits_guided_yaw_rate_targets():
    from cvpp_sitl.autopilot.commander import CommanderConfig

    air = view(0.0, 0.0, 5.0)
    c = Commander(HOME, CommanderConfig(yaw_rate_max_rad_s=math.radians(30.0)))
    c.handle(cmd(lc.SetMode, CopterMode.GUIDED), 0, air)
    assert c.handle(cmd(lc.Arm), 0, air).result == ACCEPTED
    c.handle(cmd(lc.PositionTarget, pos_enu_m=(0.0, 0.0, 5.0), yaw_rate_rad_s=2.0), 0, air)
    assert c._guided.yaw_rate_rad_s == pytest.approx(math.radians(30.0))


def test_the_circle_and_altitude_fences_are_around_home_when_home_moves():
    # AC_Fence: FENCE_RADIUS and FENCE_ALT_MAX are from home, which arming and DO_SET_HOME move
    # away from the frame's origin (issue 12); they stayed at the origin after the merge
    c = Commander(HOME)
    both = int(FenceType.CIRCLE | FenceType.ALT_MAX)
    c.safety.configure(fence=FenceConfig(enabled=True, types=both, radius_m=30.0,
                                         alt_max_m=20.0, action=1))
    ground = view(100.0, 0.0, 5.0, on_ground=True)  # landed on a 5 m roof 100 m East
    assert c.handle(cmd(lc.SetHome, current=True), 0, ground).result == ACCEPTED
    assert c.safety.prearm_failure(ground) is None  # at home: inside its circle
    c.handle(cmd(lc.SetMode, CopterMode.GUIDED), 0, ground)
    assert c.handle(cmd(lc.Arm), 0, ground).result == ACCEPTED
    c.handle(cmd(lc.Takeoff, 10.0), 0, ground)
    c.update(10_000, view(110.0, 0.0, 22.0))  # 17 m above home, 10 m out: inside both
    assert c.mode == CopterMode.GUIDED
    c.update(20_000, view(110.0, 0.0, 26.0))  # 21 m above home
    assert c.mode == CopterMode.RTL
    assert any("Fence breached: max altitude" in t for _, t in c.pop_texts())
    c2 = Commander(HOME)
    c2.safety.configure(fence=FenceConfig(enabled=True, types=int(FenceType.CIRCLE),
                                          radius_m=30.0, action=1))
    start = view(20.0, 0.0, 0.0, on_ground=True)  # arms 20 m from the origin: home is there
    c2.handle(cmd(lc.SetMode, CopterMode.GUIDED), 0, start)
    assert c2.handle(cmd(lc.Arm), 0, start).result == ACCEPTED
    c2.handle(cmd(lc.Takeoff, 10.0), 0, start)
    c2.update(10_000, view(45.0, 0.0, 10.0))  # 25 m from home (45 m from the origin)
    assert c2.mode == CopterMode.GUIDED
    c2.update(20_000, view(51.0, 0.0, 10.0))
    assert c2.mode == CopterMode.RTL
