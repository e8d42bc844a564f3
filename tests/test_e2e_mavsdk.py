"""End to end: MAVSDK 4 (the native binding, ``import mavsdk``) flies `cvpp-sitl run` over UDP.

A MAVSDK ground station connects to the in-process vehicle (``cvpp_sitl.testing.sitl``) with
the ``udpout://`` URL the harness prints, discovers the system and uses the plugins the way an
application does: telemetry (health, position, home, armed, in air), param (INT32 and REAL32),
action (arm, takeoff, land), mission_raw (the QGC plan of the 10 m square: import, upload,
download, start, progress) and failure (stuck pitch servo, gated by SYS_FAILURE_EN).

Waits are bounded in wall time (generous, the machine is shared); every assertion is on the
vehicle's answers or on the simulated truth (``vehicle.runtime`` and the flight log, simulated
time). World frame of the truth: x East, y North, z Up [m], origin at home.
"""

from __future__ import annotations

import contextlib
import math
import threading
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

try:  # the native binding (MAVSDK >= 4); the gRPC mavsdk-python has none of these names
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.failure import (
        Failure,
        FailureError,
        FailureResult,
        FailureType,
        FailureUnit,
    )
    from mavsdk.plugins.mission_raw import MissionItem, MissionRaw
    from mavsdk.plugins.param import Param, ParamError
    from mavsdk.plugins.telemetry import FlightMode, Telemetry
except Exception as exc:  # noqa: BLE001 - ImportError, or the C library failing to load
    pytest.skip(
        f"MAVSDK 4 native binding (import mavsdk) not importable: {exc!r}", allow_module_level=True
    )

from cvpp_sitl.logs.logtools import open_log
from cvpp_sitl.testing import sitl, wait_until

pytestmark = pytest.mark.e2e

SQUARE_PLAN = Path(__file__).resolve().parents[1] / "missions" / "square.plan"
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 47.397742, 8.545594, 488.0
SQUARE_ENU_M = np.array([(0.0, 0.0), (0.0, 10.0), (10.0, 10.0), (10.0, 0.0), (0.0, 0.0)])
DEG_PER_M = 1.0 / 111_000.0  # latitude degrees per metre, close enough for tolerances
WAIT_S = 60.0  # wall-time bound of one wait; the flights take a few seconds at speedup 20
# DISARM_DELAY 10 s (the default) is 0.5 s of wall time at speedup 20: a stall of the shared VM
# between MAVSDK's arm and its takeoff / mission start would let the vehicle disarm on the ground.
# 0 turns the auto-disarm off.
# The GPS's wandering error (1.7 m by default, docs/sensors.md) would move the true track and the
# reported position by a metre or two: the tests that compare them with home or the mission turn
# it off; the rest of the sensor suite and the EKF fly as by default.
EXACT_GPS = ("--param", "SIM_GPS_ERR_H=0")
FLIGHT_ARGS = ("--param", "DISARM_DELAY=0", *EXACT_GPS)


@contextlib.contextmanager
def ground_station(vehicle, timeout_s: float = 30.0):
    """A MAVSDK ground station connected to ``vehicle``; its plugins; destroyed at the end."""
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        mavsdk.add_any_connection(vehicle.mavsdk_url)  # raises ConnectionError on failure
        system = mavsdk.first_autopilot(timeout_s)
        assert system is not None, f"MAVSDK discovered no autopilot on {vehicle.mavsdk_url}"
        yield SimpleNamespace(
            mavsdk=mavsdk,
            system=system,
            telemetry=Telemetry(system),
            action=Action(system),
            param=Param(system),
            mission=MissionRaw(system),
            failure=Failure(system),
        )
    finally:
        mavsdk.destroy()  # plugins and systems first, then the instance (its threads, sockets)


def wait_ready(gcs) -> None:
    """Wait (wall-bounded) for the health flags MAVSDK wants before arming."""

    def ready():
        h = gcs.telemetry.health()
        return h.is_global_position_ok and h.is_home_position_ok and h.is_armable

    assert wait_until(ready, WAIT_S), f"health never became ready: {gcs.telemetry.health()}"


def take_off(gcs, rt, alt_m: float = 5.0) -> None:
    """arm, set_takeoff_altitude, takeoff; returns once the true altitude is near ``alt_m``."""
    gcs.action.set_takeoff_altitude(alt_m)
    assert gcs.action.get_takeoff_altitude() == pytest.approx(alt_m)
    gcs.action.arm()
    assert rt.vehicle.commander.armed
    gcs.action.takeoff()
    assert wait_until(lambda: abs(rt.vehicle.plant.state[2] - alt_m) < 0.2, WAIT_S), (
        f"true altitude {rt.vehicle.plant.state[2]:.2f} m never reached {alt_m} m"
    )


def land_and_wait(gcs, rt) -> None:
    """land; wait until the vehicle disarmed on the ground and telemetry says so."""
    gcs.action.land()
    wait_landed(gcs, rt)


def wait_landed(gcs, rt) -> None:
    assert wait_until(lambda: not rt.vehicle.commander.armed, WAIT_S), "never disarmed"
    assert rt.vehicle.plant.on_ground
    assert rt.vehicle.plant.state[2] == pytest.approx(0.0, abs=0.05)
    assert wait_until(lambda: not gcs.telemetry.armed() and not gcs.telemetry.in_air(), WAIT_S), (
        f"telemetry: armed {gcs.telemetry.armed()}, in air {gcs.telemetry.in_air()}"
    )


def wait_sim_time(rt, until_us: int) -> None:
    assert wait_until(lambda: rt.vehicle.now_us >= until_us, WAIT_S), "simulation stalled"


def distance_to_polyline_m(points_xy: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Horizontal distance of each point (N, 2) to a polyline (M, 2) [m]."""
    best = np.full(len(points_xy), np.inf)
    for a, b in zip(polyline[:-1], polyline[1:], strict=True):
        ab = b - a
        t = np.clip((points_xy - a) @ ab / (ab @ ab), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(points_xy - (a + t[:, None] * ab), axis=1))
    return best


def plant_track(log_path: Path) -> dict[str, np.ndarray]:
    """/plant/state of a flight log: every physics step (now_us, pos_enu_m, stuck_prop, ...)."""
    arrays = open_log(log_path, topics=["/plant/state"]).arrays("/plant/state")
    assert arrays is not None and len(arrays["now_us"]) > 0, "no /plant/state in the log"
    return arrays


# --- 1. discovery and health ----------------------------------------------------------------
def test_discovery_health_position_and_home_near_px4_default():
    with sitl(speedup=10, args=list(EXACT_GPS)) as vehicle, ground_station(vehicle) as gcs:
        assert gcs.system.get_system_id() == 1
        assert gcs.system.has_autopilot()
        assert 1 in gcs.system.component_ids()
        wait_ready(gcs)
        tel = gcs.telemetry
        assert wait_until(
            lambda: (
                math.isfinite(tel.position().latitude_deg)
                and math.isfinite(tel.home().latitude_deg)
            ),
            WAIT_S,
        )
        for where in (tel.position(), tel.home()):
            assert where.latitude_deg == pytest.approx(HOME_LAT_DEG, abs=DEG_PER_M)
            assert where.longitude_deg == pytest.approx(HOME_LON_DEG, abs=2 * DEG_PER_M)
            assert where.absolute_altitude_m == pytest.approx(HOME_ALT_M, abs=0.5)
            assert where.relative_altitude_m == pytest.approx(0.0, abs=0.5)
        assert not tel.armed() and not tel.in_air()
        assert not vehicle.runtime.vehicle.commander.armed


# --- 2. parameters --------------------------------------------------------------------------
def test_param_int_and_float_round_trip_and_refusal():
    with sitl(speedup=10, args=list(EXACT_GPS)) as vehicle, ground_station(vehicle) as gcs:
        params, p = vehicle.runtime.params, gcs.param
        assert p.get_param_int("SYS_FAILURE_EN") == 0
        p.set_param_int("SYS_FAILURE_EN", 1)
        assert p.get_param_int("SYS_FAILURE_EN") == 1
        assert params.get("SYS_FAILURE_EN") == 1  # the vehicle's own store changed

        assert p.get_param_float("WPNAV_SPEED") == pytest.approx(200.0)
        p.set_param_float("WPNAV_SPEED", 350.0)
        assert p.get_param_float("WPNAV_SPEED") == pytest.approx(350.0)
        assert params.get("WPNAV_SPEED") == pytest.approx(350.0)

        # out of range (WPNAV_SPEED <= 2000 cm/s): the vehicle answers with the unchanged
        # value and MAVSDK reports a failed set after its retries
        with pytest.raises(ParamError):
            p.set_param_float("WPNAV_SPEED", 5000.0)
        assert params.get("WPNAV_SPEED") == pytest.approx(350.0)
        with pytest.raises(ParamError):  # INT32 asked as REAL32
            p.get_param_float("SYS_FAILURE_EN")


# --- 3. action ------------------------------------------------------------------------------
def test_action_arm_takeoff_to_5_m_and_land():
    with sitl(speedup=20, args=FLIGHT_ARGS) as vehicle, ground_station(vehicle) as gcs:
        rt, tel = vehicle.runtime, gcs.telemetry
        wait_ready(gcs)
        take_off(gcs, rt, 5.0)
        assert wait_until(lambda: abs(tel.position().relative_altitude_m - 5.0) < 0.3, WAIT_S), (
            f"telemetry relative altitude {tel.position().relative_altitude_m:.2f} m"
        )
        assert wait_until(lambda: tel.armed() and tel.in_air(), WAIT_S)
        assert not rt.vehicle.plant.on_ground
        # hover: stays at 5 m for two simulated seconds, above the takeoff point
        t_us = rt.vehicle.now_us
        wait_sim_time(rt, t_us + 2_000_000)
        x, y, z = rt.vehicle.plant.state[:3]
        assert z == pytest.approx(5.0, abs=0.2) and math.hypot(x, y) < 0.3
        land_and_wait(gcs, rt)


# --- 4. mission_raw -------------------------------------------------------------------------
def test_mission_raw_square_plan_upload_download_fly_and_track(tmp_path):
    log = tmp_path / "square.mcap"
    with (
        sitl(speedup=20, args=FLIGHT_ARGS, log_path=log) as vehicle,
        ground_station(vehicle) as gcs,
    ):
        rt, mission, tel = vehicle.runtime, gcs.mission, gcs.telemetry
        imported = mission.import_qgroundcontrol_mission(str(SQUARE_PLAN)).mission_items
        # ArduPilot autopilot: MAVSDK puts the planned home in as seq 0, then the 7 plan items
        assert [it.command for it in imported] == [16, 22, 178, 16, 16, 16, 16, 21]
        assert [it.seq for it in imported] == list(range(8))
        assert sum(it.current for it in imported) == 1
        wait_ready(gcs)
        mission.upload_mission(imported)
        assert len(rt.vehicle.commander.mission) == 7  # home is not a mission item

        downloaded = mission.download_mission()
        assert len(downloaded) == len(imported)
        home = downloaded[0]
        assert home.command == 16
        assert home.x / 1e7 == pytest.approx(HOME_LAT_DEG, abs=1e-7)
        assert home.y / 1e7 == pytest.approx(HOME_LON_DEG, abs=1e-7)
        for up, down in zip(imported[1:], downloaded[1:], strict=True):
            fields = ("seq", "frame", "command", "autocontinue", "x", "y", "mission_type")
            assert [getattr(down, f) for f in fields] == [getattr(up, f) for f in fields]
            for f in ("param1", "param2", "param3", "param4", "z"):
                assert getattr(down, f) == pytest.approx(getattr(up, f)), (up.seq, f)

        progress: list[tuple[int, int]] = []
        lock = threading.Lock()

        def on_progress(p, _user_data):
            with lock:
                progress.append((p.current, p.total))

        mission.subscribe_mission_progress(on_progress)
        gcs.action.arm()
        mission.start_mission()
        modes = set()

        def landed():
            modes.add(tel.flight_mode())
            return not rt.vehicle.commander.armed

        assert wait_until(landed, 120.0), f"mission did not end; progress {progress[-3:]}"
        wait_landed(gcs, rt)
        assert FlightMode.MISSION in modes
        with lock:
            currents = [c for c, _ in progress]
            assert progress, "no mission progress reported"
            assert progress[-1] == (8, 8), progress
            assert currents == sorted(currents), progress
            assert set(range(3, 9)) <= set(currents), progress  # every waypoint, then the end
        final = mission.mission_progress()
        assert (final.current, final.total) == (8, 8)

    track = plant_track(log)
    pos = track["pos_enu_m"]
    dist = distance_to_polyline_m(pos[:, :2], SQUARE_ENU_M)
    worst = int(np.argmax(dist))
    assert dist[worst] < 1.0, (
        f"{dist[worst]:.2f} m off the square at t = "
        f"{track['now_us'][worst] / 1e6:.1f} s, {pos[worst]}"
    )
    for corner in SQUARE_ENU_M[1:4]:  # it did fly the square, not hover at home
        assert np.min(np.linalg.norm(pos[:, :2] - corner, axis=1)) < 1.0, corner
    on_legs = np.linalg.norm(pos[:, :2], axis=1) > 1.5
    assert np.all(np.abs(pos[on_legs, 2] - 5.0) < 1.0), "left 5 m altitude on the square"
    assert pos[-1, 2] == pytest.approx(0.0, abs=0.05)


def test_mission_raw_is_mission_finished_after_landing():
    with sitl(speedup=20, args=FLIGHT_ARGS) as vehicle, ground_station(vehicle) as gcs:
        rt, mission = vehicle.runtime, gcs.mission
        lat, lon = int(HOME_LAT_DEG * 1e7), int(HOME_LON_DEG * 1e7)
        items = [
            MissionItem(0, 0, 16, 0, 1, 0, 0, 0, 0, lat, lon, HOME_ALT_M, 0),
            MissionItem(1, 3, 22, 1, 1, 0, 0, 0, 0, lat, lon, 2.0, 0),
            MissionItem(2, 3, 21, 0, 1, 0, 0, 0, 0, lat, lon, 0.0, 0),
        ]
        wait_ready(gcs)
        mission.upload_mission(items)
        assert not mission.is_mission_finished()
        gcs.action.arm()
        mission.start_mission()
        assert wait_until(lambda: rt.vehicle.plant.state[2] > 1.5, WAIT_S)
        wait_landed(gcs, rt)
        progress = mission.mission_progress()
        assert (progress.current, progress.total) == (3, 3)
        assert wait_until(mission.is_mission_finished, 3.0)


# --- 5. failure plugin ----------------------------------------------------------------------
def test_failure_stuck_servo_in_flight_keeps_altitude_and_lands(tmp_path):
    log = tmp_path / "fault.mcap"
    with (
        sitl(
            speedup=20, args=[*FLIGHT_ARGS, "--param", "SYS_FAILURE_EN=1"], log_path=log
        ) as vehicle,
        ground_station(vehicle) as gcs,
    ):
        rt = vehicle.runtime
        wait_ready(gcs)
        take_off(gcs, rt, 5.0)
        wait_sim_time(rt, rt.vehicle.now_us + 1_000_000)  # settle in the hover
        result = gcs.failure.inject(FailureUnit.SYSTEM_SERVO, FailureType.STUCK, 1)
        assert result == FailureResult.SUCCESS
        fault = rt.vehicle.plant.fault
        assert fault is not None and fault.prop == 1
        t_us = rt.vehicle.now_us
        wait_sim_time(rt, t_us + 5_000_000)
        assert not rt.vehicle.plant.on_ground and rt.vehicle.commander.armed
        land_and_wait(gcs, rt)
        assert rt.vehicle.plant.fault is not None and rt.vehicle.plant.fault.prop == 1

    track = plant_track(log)
    stuck = np.flatnonzero(track["stuck_prop"] == 1)
    assert stuck.size, "the log never shows propeller 1 stuck"
    t0_us = track["now_us"][stuck[0]]
    window = (track["now_us"] >= t0_us) & (track["now_us"] <= t0_us + 5_000_000)
    z = track["pos_enu_m"][window, 2]
    z0 = track["pos_enu_m"][stuck[0], 2]
    assert z0 == pytest.approx(5.0, abs=0.3)
    assert z0 - z.min() < 1.0, f"lost {z0 - z.min():.2f} m in the 5 s after the fault"
    assert not np.any(track["on_ground"][window])


def test_failure_injection_refused_until_sys_failure_en_then_cleared():
    with sitl(speedup=10, args=list(EXACT_GPS)) as vehicle, ground_station(vehicle) as gcs:
        rt = vehicle.runtime
        with pytest.raises(FailureError) as refused:
            gcs.failure.inject(FailureUnit.SYSTEM_SERVO, FailureType.STUCK, 1)
        # the vehicle answers MAV_RESULT_DENIED; an older MAVSDK reading SYS_FAILURE_EN
        # itself would say DISABLED without sending the command
        assert refused.value.result in (FailureResult.DENIED, FailureResult.DISABLED)
        assert rt.vehicle.plant.fault is None

        gcs.param.set_param_int("SYS_FAILURE_EN", 1)
        with pytest.raises(FailureError) as unsupported:  # only the pitch servos can fail
            gcs.failure.inject(FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
        assert unsupported.value.result == FailureResult.UNSUPPORTED
        gcs.failure.inject(FailureUnit.SYSTEM_SERVO, FailureType.STUCK, 2)
        assert rt.vehicle.plant.fault is not None and rt.vehicle.plant.fault.prop == 2
        assert gcs.param.get_param_int("SIM_STUCK_PROP") == 2
        gcs.failure.inject(FailureUnit.SYSTEM_SERVO, FailureType.OK, 2)
        assert rt.vehicle.plant.fault is None


# --- 6. mission (the non-raw plugin) --------------------------------------------------------
def test_mission_plugin_uploads_and_flies_the_square(tmp_path):
    """MAVSDK's Mission plugin (not mission_raw): its items carry NaN in the params they do not
    use (DO_CHANGE_SPEED's z, NAV_TAKEOFF's params), which the vehicle accepts (issue 13). It
    inserts no home row, so its first item becomes ArduPilot's seq 0 (home, not flown): the
    plan starts with a placeholder at home, as ArduPilot users of this plugin do."""
    from mavsdk.plugins.mission import Mission, MissionPlan
    from mavsdk.plugins.mission import MissionItem as Item

    from cvpp_sitl.model import frames

    nan = math.nan

    def item(east_m, north_m, action=Item.VehicleAction.NONE, speed=2.0):
        lat, lon, _ = frames.enu_to_geodetic(frames.PX4_DEFAULT_HOME, (east_m, north_m, 0.0))
        return Item(lat, lon, 5.0, speed, False, nan, nan, Item.CameraAction.NONE, nan, nan,
                    0.5, nan, nan, action)

    plan = [item(0, 0, speed=nan),  # seq 0: ArduPilot's home row
            item(0, 0, Item.VehicleAction.TAKEOFF, speed=nan),
            *(item(e, n) for e, n in SQUARE_ENU_M[1:]),
            item(0, 0, Item.VehicleAction.LAND, speed=nan)]
    log = tmp_path / "mission.mcap"
    with (
        sitl(speedup=20, args=FLIGHT_ARGS, log_path=log) as vehicle,
        ground_station(vehicle) as gcs,
    ):
        rt = vehicle.runtime
        mission = Mission(gcs.system)
        wait_ready(gcs)
        mission.upload_mission(MissionPlan(plan))  # raises MissionError if refused
        commands = [it.command for it in rt.vehicle.commander.mission]
        # takeoff, four waypoints each with its DO_CHANGE_SPEED (NaN z), a waypoint and LAND
        assert commands == [22] + [16, 178] * 4 + [16, 21]
        gcs.action.arm()
        mission.start_mission()
        assert wait_until(lambda: not rt.vehicle.commander.armed, 120.0), "mission did not end"
        wait_landed(gcs, rt)
        assert rt.vehicle.commander.mission_finished
    pos = plant_track(log)["pos_enu_m"]
    assert np.max(distance_to_polyline_m(pos[:, :2], SQUARE_ENU_M)) < 1.0
    for corner in SQUARE_ENU_M[1:4]:
        assert np.min(np.linalg.norm(pos[:, :2] - corner, axis=1)) < 1.0, corner


# --- 7. geofence plugin -------------------------------------------------------------------
def test_geofence_plugin_uploads_and_clears_polygons_and_circles():
    """MAVSDK's Geofence plugin (mission protocol, mission_type 1): an inclusion polygon and an
    exclusion circle reach the vehicle's fence; a clear removes them."""
    from mavsdk.plugins.geofence import Circle, FenceType, Geofence, GeofenceData, Point, Polygon

    from cvpp_sitl.model import frames

    def point(east_m, north_m):
        lat, lon, _ = frames.enu_to_geodetic(frames.PX4_DEFAULT_HOME, (east_m, north_m, 0.0))
        return Point(lat, lon)

    with sitl(speedup=10) as vehicle, ground_station(vehicle) as gcs:
        fence = vehicle.runtime.vehicle.commander.safety.fence
        geofence = Geofence(gcs.system)
        square = [point(-50, -50), point(50, -50), point(50, 50), point(-50, 50)]
        geofence.upload_geofence(GeofenceData([Polygon(square, FenceType.INCLUSION)],
                                              [Circle(point(20, 0), 5.0, FenceType.EXCLUSION)]))
        assert [(z.inclusion, z.is_circle) for z in fence.zones] == [(True, False), (False, True)]
        np.testing.assert_allclose(fence.zones[0].vertices_en_m[2], (50.0, 50.0), atol=0.01)
        assert fence.zones[1].radius_m == 5.0
        geofence.clear_geofence()
        assert wait_until(lambda: fence.zones == (), WAIT_S)
