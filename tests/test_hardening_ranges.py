"""Issue 11, item 5: one consistent local frame, and ranges that are physical, not only finite.

Found: lat/lon were converted with curved-Earth geodesy while the ground is the plane z = 0, so a
DO_REPOSITION 20 km away at +5 m lay 26 m below the ground and the vehicle descended into it;
mission items had no distance or altitude bound (3e38 m and 15,000 km were accepted), nor a
waypoint yaw (1e30) or DO_CHANGE_SPEED (1e-30 m/s) one.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cvpp_sitl.autopilot.commands import Reposition
from cvpp_sitl.autopilot.paramstore import ParamStore
from cvpp_sitl.autopilot.snapshot import VehicleSnapshot
from cvpp_sitl.link import MavlinkEndpoint
from cvpp_sitl.link.dialect import MissionResult
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.model import frames
from cvpp_sitl.model.frames import PX4_DEFAULT_HOME as HOME
from cvpp_sitl.testing.fake_gcs import FakeGcs


def _north_of_home(distance_m: float) -> tuple[float, float]:
    lat, lon, _ = frames.enu_to_geodetic(HOME, np.array([0.0, distance_m, 0.0]))
    return lat, lon


def _gcs() -> tuple[MavlinkEndpoint, FakeGcs]:
    ep = MavlinkEndpoint(ParamStore())
    gcs = FakeGcs(ep)
    gcs.poll(VehicleSnapshot(now_us=0, home=HOME))
    gcs.clear()
    return ep, gcs


def _command_int(command, lat, lon, alt, p=(0.0, 0.0, 0.0, math.nan)):
    return mav.MAVLink_command_int_message(
        1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command, 0, 0, *p, round(lat * 1e7),
        round(lon * 1e7), alt)


def _upload(gcs: FakeGcs, items) -> int:
    """Upload items (seq 1..n after a home row) and return the MISSION_ACK type."""
    rows = [mav.MAVLink_mission_item_int_message(
        1, 1, 0, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
        round(HOME.lat_deg * 1e7), round(HOME.lon_deg * 1e7), HOME.alt_amsl_m, 0)]
    for seq, (command, p, lat, lon, alt) in enumerate(items, start=1):
        rows.append(mav.MAVLink_mission_item_int_message(
            1, 1, seq, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command, 0, 1, *p,
            round(lat * 1e7), round(lon * 1e7), alt, 0))
    gcs.send(mav.MAVLink_mission_count_message(1, 1, len(rows), 0))
    for _ in range(len(rows)):
        requests = gcs.take("MISSION_REQUEST_INT")
        acks = gcs.take("MISSION_ACK")
        if acks:
            return acks[-1].type
        gcs.send(rows[requests[-1].seq])
    return gcs.take("MISSION_ACK")[-1].type


# --- the local frame ------------------------------------------------------------------------


def test_the_ground_never_rises_above_a_distant_target():
    for d in (1_000.0, 20_000.0, 100_000.0):
        lat, lon = _north_of_home(d)
        pos = frames.geodetic_to_enu(HOME, lat, lon, HOME.alt_amsl_m + 5.0)
        assert pos[2] == pytest.approx(5.0, abs=1e-9)  # 5 m above the ground, at any distance


def test_a_reposition_20_km_away_at_plus_5_m_is_5_m_above_the_ground():
    ep, gcs = _gcs()
    lat, lon = _north_of_home(20_000.0)
    (cmd,) = gcs.send(_command_int(mav.MAV_CMD_DO_REPOSITION, lat, lon, 5.0))
    assert isinstance(cmd, Reposition)
    assert cmd.pos_enu_m[2] == pytest.approx(5.0, abs=1e-9)  # was 5 - 31 = -26 m
    assert cmd.pos_enu_m[1] == pytest.approx(20_000.0, abs=0.02)  # 1e-7 deg on the wire


def test_a_waypoint_20_km_away_flies_at_its_altitude():
    from cvpp_sitl.autopilot.mission import MissionItem, planned_path_enu_m

    lat, lon = _north_of_home(20_000.0)
    item = MissionItem(seq=1, command=mav.MAV_CMD_NAV_WAYPOINT, x=lat, y=lon, z=5.0)
    path = planned_path_enu_m([item], HOME)
    assert path[-1][2] == pytest.approx(5.0, abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(st.floats(-89.0, 89.0), st.floats(-180.0, 180.0), st.floats(-100_000.0, 100_000.0),
       st.floats(-100_000.0, 100_000.0), st.floats(-10_000.0, 10_000.0))
def test_the_local_frame_round_trips_everywhere(lat0, lon0, e, n, u):
    home = frames.Home(lat0, lon0, 100.0)
    lat, lon, alt = frames.enu_to_geodetic(home, np.array([e, n, u]))
    assert -90.0 <= lat <= 90.0 or abs(n) > 5_000.0  # near a pole the plane runs past it
    assert -180.0 <= lon <= 180.0
    if -90.0 <= lat <= 90.0:
        np.testing.assert_allclose(frames.geodetic_to_enu(home, lat, lon, alt), [e, n, u],
                                   atol=1e-6)


@pytest.mark.parametrize("distance_m,tolerance_m", [(20_000.0, 0.35), (100_000.0, 8.0)])
def test_local_distances_match_the_wgs84_geodesic(distance_m, tolerance_m):
    pytest.importorskip("pymap3d")
    from pymap3d import vincenty

    worst = 0.0
    for bearing_deg in range(0, 360, 15):
        b = math.radians(bearing_deg)
        lat, lon, _ = frames.enu_to_geodetic(
            HOME, np.array([distance_m * math.sin(b), distance_m * math.cos(b), 0.0]))
        geodesic, _ = vincenty.vdist(HOME.lat_deg, HOME.lon_deg, lat, lon)
        worst = max(worst, abs(float(geodesic) - distance_m))
    assert worst <= tolerance_m, worst


def test_longitudes_wrap_across_the_antimeridian():
    home = frames.Home(0.0, 179.9995, 0.0)
    lat, lon, _ = frames.enu_to_geodetic(home, np.array([200.0, 0.0, 0.0]))
    assert -180.0 <= lon < -179.99
    np.testing.assert_allclose(frames.geodetic_to_enu(home, lat, lon, 0.0), [200.0, 0.0, 0.0],
                               atol=1e-6)


# --- mission bounds -------------------------------------------------------------------------

WP = mav.MAV_CMD_NAV_WAYPOINT


@pytest.mark.parametrize(
    ("item", "result"),
    [
        ((WP, (0, 0, 0, 0), *_north_of_home(50.0), 3e38), MissionResult.INVALID_PARAM7),
        ((WP, (0, 0, 0, 0), *_north_of_home(50.0), -20_000.0), MissionResult.INVALID_PARAM7),
        ((WP, (0, 0, 0, 0), -47.0, 8.5, 10.0), MissionResult.INVALID_PARAM5_X),  # 15,000 km
        ((WP, (0, 0, 0, 0), *_north_of_home(150_000.0), 10.0), MissionResult.INVALID_PARAM5_X),
        ((WP, (0, 0, 0, 1e30), *_north_of_home(50.0), 10.0), MissionResult.INVALID_PARAM4),
        ((WP, (1e30, 0, 0, 0), *_north_of_home(50.0), 10.0), MissionResult.INVALID_PARAM1),
        ((WP, (0, 1e30, 0, 0), *_north_of_home(50.0), 10.0), MissionResult.INVALID_PARAM2),
        ((mav.MAV_CMD_DO_CHANGE_SPEED, (1, 1e-30, -1, 0), 0.0, 0.0, 0.0),
         MissionResult.INVALID_PARAM2),
        ((mav.MAV_CMD_DO_CHANGE_SPEED, (1, 1e30, -1, 0), 0.0, 0.0, 0.0),
         MissionResult.INVALID_PARAM2),
    ],
)
def test_unphysical_mission_items_get_the_right_mission_ack(item, result):
    ep, gcs = _gcs()
    assert _upload(gcs, [item]) == result
    assert ep.mission.total == 0  # nothing stored


def test_a_mission_at_the_edge_of_the_bounds_is_accepted():
    ep, gcs = _gcs()
    items = [(WP, (0, 0, 0, 0), *_north_of_home(99_000.0), 9_000.0),
             (WP, (10, 2, 0, -359), *_north_of_home(10.0), 10.0),
             (mav.MAV_CMD_DO_CHANGE_SPEED, (1, 0.1, -1, 0), 0.0, 0.0, 0.0)]
    assert _upload(gcs, items) == MissionResult.ACCEPTED


def test_a_preloaded_mission_file_is_checked_against_home_too(tmp_path):
    from cvpp_sitl.autopilot.mission import Mission, MissionItem, save_plan
    from cvpp_sitl.sim.runtime import RunConfig, Runtime

    lat, lon = _north_of_home(150_000.0)
    path = tmp_path / "far.plan"
    save_plan(Mission(items=(MissionItem(seq=1, command=WP, x=lat, y=lon, z=10.0),), home=HOME),
              path)
    with pytest.raises(ValueError, match="km from home"):
        Runtime(RunConfig(links=("udpin:127.0.0.1:0",), speedup=0.0, mission=str(path)))


# --- command and setpoint bounds -------------------------------------------------------------


@pytest.mark.parametrize(
    "msg",
    [
        mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_CHANGE_SPEED, 0, 1, 1e-30, -1, 0,
                                         0, 0, 0),
        mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_CHANGE_SPEED, 0, 2, 1e30, -1, 0,
                                         0, 0, 0),
        _command_int(mav.MAV_CMD_DO_REPOSITION, *_north_of_home(100.0), 10.0,
                     p=(-1.0, 0.0, 0.0, 1e30)),  # yaw 1e30 deg
        _command_int(mav.MAV_CMD_DO_REPOSITION, *_north_of_home(100.0), 10.0,
                     p=(1e-30, 0.0, 0.0, math.nan)),  # speed 1e-30 m/s
        _command_int(mav.MAV_CMD_DO_REPOSITION, *_north_of_home(150_000.0), 10.0),
        _command_int(mav.MAV_CMD_DO_REPOSITION, *_north_of_home(100.0), 3e38),
    ],
)
def test_unphysical_commands_are_denied(msg):
    ep, gcs = _gcs()
    assert gcs.send(msg) == []
    (ack,) = gcs.take("COMMAND_ACK")
    assert ack.result == mav.MAV_RESULT_DENIED


def test_a_setpoint_yaw_of_1e30_is_refused():
    ep, gcs = _gcs()
    msg = mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0x09F8, 0, 0, -5, 0, 0, 0, 0, 0, 0, 1e30, 0)
    assert gcs.send(msg) == []
    assert any("yaw" in t for t in gcs.texts())
