"""Tests of cvpp_sitl.autopilot.mission: items, .plan / WPL files, the executor flown in simulated
time."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from pymavlink.dialects.v20 import common as mavlink

from cvpp_sitl.autopilot.mission import (
    EventKind,
    ExecutorConfig,
    Mission,
    MissionExecutor,
    MissionItem,
    Phase,
    VehicleView,
    format_plan,
    format_wpl,
    load_mission,
    parse_plan,
    parse_wpl,
    path_distance_m,
    planned_path_enu_m,
    save_plan,
    save_wpl,
)
from cvpp_sitl.model import frames
from cvpp_sitl.model.frames import PX4_DEFAULT_HOME as HOME

MISSIONS = Path(__file__).resolve().parent.parent / "missions"
REL = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT


# ----------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------


def lat_lon(east_m: float, north_m: float) -> tuple[float, float]:
    lat, lon, _ = frames.enu_to_geodetic(HOME, np.array([east_m, north_m, 0.0]))
    return lat, lon


def takeoff(seq: int, alt_m: float) -> MissionItem:
    return MissionItem(seq=seq, frame=REL, command=mavlink.MAV_CMD_NAV_TAKEOFF, z=alt_m)


def waypoint(seq: int, east_m: float, north_m: float, alt_m: float, **kw) -> MissionItem:
    lat, lon = lat_lon(east_m, north_m)
    return MissionItem(
        seq=seq, frame=REL, command=mavlink.MAV_CMD_NAV_WAYPOINT, x=lat, y=lon, z=alt_m, **kw
    )


def land(seq: int, east_m: float | None = None, north_m: float | None = None) -> MissionItem:
    lat, lon = (0.0, 0.0) if east_m is None else lat_lon(east_m, north_m)
    return MissionItem(seq=seq, frame=REL, command=mavlink.MAV_CMD_NAV_LAND, x=lat, y=lon)


def change_speed(seq: int, speed_m_s: float) -> MissionItem:
    return MissionItem(
        seq=seq, frame=mavlink.MAV_FRAME_MISSION, command=mavlink.MAV_CMD_DO_CHANGE_SPEED,
        param1=1.0, param2=speed_m_s, param3=-1.0,
    )  # fmt: skip


def rtl(seq: int) -> MissionItem:
    return MissionItem(
        seq=seq, frame=mavlink.MAV_FRAME_MISSION, command=mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH
    )


class Flight:
    """Fly an executor on a point-mass vehicle in simulated time and keep a log.

    ``lag_per_s`` = None: the vehicle sits exactly on the setpoint. Otherwise it follows
    ``pos' = vel_ff + lag_per_s * (pos_ref - pos)``. The ground is z = 0.
    """

    def __init__(self, executor, *, dt_us=20_000, lag_per_s=None, start=(0.0, 0.0, 0.0)):
        self.ex = executor
        self.dt_us = dt_us
        self.lag_per_s = lag_per_s
        self.pos = np.array(start, dtype=float)
        self.vel = np.zeros(3)
        self.now_us = 0
        self.times_s, self.setpoints, self.positions, self.events = [], [], [], []

    def step(self):
        view = VehicleView(self.pos, self.vel, on_ground=self.pos[2] <= 1e-9)
        sp = self.ex.update(self.now_us, view)
        self.events += self.ex.pop_events()
        self.times_s.append(self.now_us * 1e-6)
        self.setpoints.append(sp)
        self.positions.append(self.pos.copy())
        dt = self.dt_us * 1e-6
        if self.lag_per_s is None:
            new = sp.pos_enu_m.copy()
        else:
            new = self.pos + dt * (sp.vel_enu_m_s + self.lag_per_s * (sp.pos_enu_m - self.pos))
        new[2] = max(new[2], 0.0)
        self.vel = (new - self.pos) / dt
        self.pos = new
        self.now_us += self.dt_us
        return sp

    def run(self, max_s=300.0, until_finished=True):
        while self.now_us * 1e-6 < max_s:
            self.step()
            if until_finished and self.ex.finished:
                break
        return self

    def kinds(self):
        return [(e.kind.value, e.seq) for e in self.events]

    def ref_vel(self):
        return np.array([sp.vel_enu_m_s for sp in self.setpoints])

    def event_time_s(self, kind, seq):
        return next(e.now_us * 1e-6 for e in self.events if e.kind == kind and e.seq == seq)


def square_items():
    return load_mission(MISSIONS / "square.plan").items


# ----------------------------------------------------------------------------------------------
# Mission items
# ----------------------------------------------------------------------------------------------


def test_item_defaults_and_nan_params_compare_equal():
    a = MissionItem(seq=1, command=mavlink.MAV_CMD_NAV_WAYPOINT, param4=float("nan"), x=1, y=2)
    b = MissionItem(seq=1, command=mavlink.MAV_CMD_NAV_WAYPOINT, param4=float("nan"), x=1, y=2)
    assert a == b
    assert a.frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT and a.autocontinue is True
    assert isinstance(a.x, float) and a.is_nav
    assert not change_speed(2, 3.0).is_nav


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"command": mavlink.MAV_CMD_DO_JUMP}, "MAV_CMD_DO_JUMP"),
        ({"command": 31000}, "31000"),
        ({"command": mavlink.MAV_CMD_NAV_WAYPOINT, "frame": mavlink.MAV_FRAME_LOCAL_ENU},
         "MAV_FRAME_LOCAL_ENU"),
        ({"command": mavlink.MAV_CMD_NAV_WAYPOINT, "frame": mavlink.MAV_FRAME_MISSION},
         "MAV_FRAME_MISSION"),
        ({"command": mavlink.MAV_CMD_NAV_WAYPOINT, "x": 91.0}, "latitude"),
        ({"command": mavlink.MAV_CMD_NAV_WAYPOINT, "y": -181.0}, "longitude"),
        ({"command": mavlink.MAV_CMD_NAV_WAYPOINT, "z": float("nan")}, "z must be finite"),
        ({"command": mavlink.MAV_CMD_NAV_WAYPOINT, "param1": float("inf")}, "param1"),
        ({"command": mavlink.MAV_CMD_NAV_WAYPOINT, "param1": -1.0}, "hold time"),
        ({"command": mavlink.MAV_CMD_NAV_WAYPOINT, "param2": -1.0}, "acceptance radius"),
        ({"command": mavlink.MAV_CMD_NAV_WAYPOINT, "seq": True}, "seq"),
        ({"command": mavlink.MAV_CMD_NAV_WAYPOINT, "current": 2}, "current"),
        ({"command": mavlink.MAV_CMD_NAV_WAYPOINT, "x": "47"}, "x must be a number"),
        ({"command": mavlink.MAV_CMD_DO_CHANGE_SPEED, "frame": 2, "param1": 1, "param2": 0.0},
         "speed"),
        ({"command": mavlink.MAV_CMD_DO_CHANGE_SPEED, "frame": 2, "param1": 7, "param2": 3.0},
         "speed type"),
    ],
)  # fmt: skip
def test_item_validation_errors(kwargs, match):
    kwargs = {"seq": 1, **kwargs}
    with pytest.raises(ValueError, match=match):
        MissionItem(**kwargs)


def test_do_change_speed_special_values_and_rtl_in_mission_frame_are_valid():
    for speed in (-1.0, -2.0, 0.5, float("nan")):
        MissionItem(seq=1, frame=2, command=mavlink.MAV_CMD_DO_CHANGE_SPEED, param2=speed)
    rtl(1)


def test_mission_numbering_and_wire_items():
    items = (takeoff(1, 5.0), waypoint(2, 0.0, 10.0, 5.0))
    mission = Mission(items=items, home=HOME)
    wire = mission.to_wire_items()
    assert [i.seq for i in wire] == [0, 1, 2]
    assert (wire[0].x, wire[0].y, wire[0].z) == (HOME.lat_deg, HOME.lon_deg, HOME.alt_amsl_m)
    assert Mission.from_wire_items(wire) == mission
    with pytest.raises(ValueError, match="numbered 1..n"):
        Mission(items=(waypoint(2, 0.0, 0.0, 5.0),))
    with pytest.raises(ValueError, match="seq 0"):
        Mission.from_wire_items(list(items))


# ----------------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------------

finite_param = st.floats(-1e4, 1e4, allow_nan=False) | st.just(float("nan"))
yaw_param = st.floats(-360.0, 360.0, allow_nan=False) | st.just(float("nan"))  # a heading [deg]


@st.composite
def missions(draw):
    n = draw(st.integers(0, 6))
    items = []
    for seq in range(1, n + 1):
        kind = draw(st.sampled_from(["wp", "takeoff", "land", "speed", "rtl", "loiter"]))
        if kind == "speed":
            items.append(change_speed(seq, draw(st.floats(0.1, 20.0))))
            continue
        if kind == "rtl":
            items.append(rtl(seq))
            continue
        command = {
            "wp": mavlink.MAV_CMD_NAV_WAYPOINT,
            "takeoff": mavlink.MAV_CMD_NAV_TAKEOFF,
            "land": mavlink.MAV_CMD_NAV_LAND,
            "loiter": mavlink.MAV_CMD_NAV_LOITER_TIME,
        }[kind]
        items.append(
            MissionItem(
                seq=seq,
                frame=draw(st.sampled_from([0, 3, 5, 6])),
                command=command,
                autocontinue=draw(st.booleans()),
                param1=draw(st.floats(0.0, 100.0)),
                param2=draw(st.floats(0.0, 10.0)),
                param3=draw(finite_param),
                param4=draw(yaw_param),
                x=draw(st.floats(-90.0, 90.0)),
                y=draw(st.floats(-180.0, 180.0)),
                z=draw(st.floats(-100.0, 1000.0)),
            )
        )
    home = draw(
        st.none()
        | st.builds(frames.Home, st.floats(-89.0, 89.0).filter(bool), st.floats(-179.0, 179.0),
                    st.floats(-100.0, 3000.0))
    )  # fmt: skip
    return Mission(items=tuple(items), home=home)


@given(missions())
@settings(max_examples=60)
def test_plan_round_trip(mission):
    assert parse_plan(format_plan(mission)) == mission


@given(missions())
@settings(max_examples=60)
def test_wpl_round_trip(mission):
    assert parse_wpl(format_wpl(mission)) == mission


def test_plan_and_wpl_round_trip_through_files(tmp_path):
    mission = Mission(items=square_items(), home=HOME)
    save_plan(mission, tmp_path / "a.plan")
    save_wpl(mission, tmp_path / "a.waypoints")
    assert load_mission(tmp_path / "a.plan") == mission
    assert load_mission(tmp_path / "a.waypoints") == mission
    # The .plan file is plain JSON (no NaN literal) even with NaN params.
    with_nan = Mission(items=(waypoint(1, 0.0, 0.0, 5.0, param4=float("nan")),), home=HOME)
    assert "NaN" not in format_plan(with_nan) and "null" in format_plan(with_nan)


def test_square_files_are_the_same_mission():
    plan = load_mission(MISSIONS / "square.plan")
    wpl = load_mission(MISSIONS / "square.waypoints")
    assert plan == wpl
    assert plan.home == HOME


def test_square_geometry():
    mission = load_mission(MISSIONS / "square.plan")
    nav = [i for i in mission.items if i.command == mavlink.MAV_CMD_NAV_WAYPOINT]
    corners = np.array([frames.geodetic_to_enu(HOME, i.x, i.y, HOME.alt_amsl_m + i.z) for i in nav])
    # Corners B, C, D, A = (0, 10), (10, 10), (10, 0), (0, 0) East/North at 5 m, within 1 cm.
    assert_allclose(corners, [[0, 10, 5], [10, 10, 5], [10, 0, 5], [0, 0, 5]], atol=0.01)
    commands = [i.command for i in mission.items]
    assert commands[0] == mavlink.MAV_CMD_NAV_TAKEOFF and mission.items[0].z == 5.0
    assert commands[-1] == mavlink.MAV_CMD_NAV_LAND
    path = planned_path_enu_m(mission.items, HOME)
    assert_allclose(path[[0, 1, -1]], [[0, 0, 0], [0, 0, 5], [0, 0, 0]], atol=0.01)


def test_wpl_reader_accepts_spaces_and_blank_lines():
    text = "QGC WPL 110\n0 1 0 16 0 0 0 0 47.397742 8.545594 488 1\n\n1 0 3 22 0 0 0 0 0 0 5 1\n"
    mission = parse_wpl(text)
    assert mission.home == HOME
    assert mission.items == (takeoff(1, 5.0),)


def test_zero_home_means_no_home():
    text = "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t0\t0\t0\t1\n"
    assert parse_wpl(text).home is None
    assert parse_plan(format_plan(Mission(items=()))).home is None


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("QGC WPL 100\n", "line 1: expected the header"),
        ("QGC WPL 110\n0 1 0 16 0 0 0 0 47 8 488\n", "line 2: expected 12 columns"),
        ("QGC WPL 110\n0 1 0 16 0 0 0 0 47 8 488 1\n2 0 3 16 0 0 0 0 47 8 5 1\n",
         "line 3: expected seq 1, got 2"),
        ("QGC WPL 110\n0 1 0 16 0 0 0 0 47 8 488 1\n1 0 3 177 1 0 0 0 0 0 0 1\n",
         "line 3: command 177 \\(MAV_CMD_DO_JUMP\\)"),
        ("QGC WPL 110\n0 1 0 16 0 0 0 0 47 8 488 1\n1 0 3 16 x 0 0 0 0 0 0 1\n",
         "line 3: columns must be numbers"),
        ("QGC WPL 110\n0 1 0 16 0 0 0 0 47 8 inf 1\n", "line 2: home alt"),
    ],
)  # fmt: skip
def test_bad_wpl_names_file_and_line(text, match):
    with pytest.raises(ValueError, match=match) as info:
        parse_wpl(text, source="bad.waypoints")
    assert str(info.value).startswith("bad.waypoints: ")


def _plan_text(items, home=(47.0, 8.0, 400.0)):
    mission = {"items": items, "version": 2}
    if home is not None:
        mission["plannedHomePosition"] = home
    import json

    return json.dumps({"fileType": "Plan", "mission": mission, "version": 1})


def _simple(command=16, frame=3, params=(0, 0, 0, None, 47.0, 8.0, 5.0), **kw):
    return {"type": "SimpleItem", "command": command, "frame": frame, "params": list(params),
            "autoContinue": True, "doJumpId": 1, **kw}  # fmt: skip


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("{not json", "not valid JSON"),
        ('{"fileType": "Mission"}', "not a QGC plan"),
        ('{"fileType": "Plan", "mission": {}}', "no mission.items"),
        (_plan_text([_simple(), {"type": "ComplexItem"}]), "mission item 2: type 'ComplexItem'"),
        (_plan_text([_simple(params=(0, 0, 0))]), "mission item 1: params must be"),
        (_plan_text([_simple(command=177)]), "mission item 1: command 177"),
        (_plan_text([{"type": "SimpleItem", "command": 16}]), "mission item 1: missing key"),
        (_plan_text([_simple(params=(0, 0, 0, 0, None, 8.0, 5.0))]), "mission item 1: x"),
        (_plan_text([_simple(command=True)]), "mission item 1: command must be an integer"),
        (_plan_text([], home=[1, 2]), "plannedHomePosition"),
        (_plan_text([], home=[95, 2, 3]), "plannedHomePosition"),
    ],
)
def test_bad_plan_names_file_and_item(text, match):
    with pytest.raises(ValueError, match=match) as info:
        parse_plan(text, source="bad.plan")
    assert str(info.value).startswith("bad.plan: ")


def test_plan_null_param_is_nan():
    mission = parse_plan(_plan_text([_simple()]))
    assert math.isnan(mission.items[0].param4)
    assert mission.home == frames.Home(47.0, 8.0, 400.0)


def test_load_mission_errors(tmp_path):
    with pytest.raises(ValueError, match="cannot read"):
        load_mission(tmp_path / "missing.plan")
    (tmp_path / "x.txt").write_text("hello\n")
    with pytest.raises(ValueError, match="neither"):
        load_mission(tmp_path / "x.txt")
    (tmp_path / "b.bin").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ValueError, match="not a text file"):
        load_mission(tmp_path / "b.bin")


# ----------------------------------------------------------------------------------------------
# Executor
# ----------------------------------------------------------------------------------------------


def test_square_completes_with_ordered_events_and_lands():
    ex = MissionExecutor(square_items(), HOME)
    assert ex.current_seq == 1
    flight = Flight(ex).run()
    assert ex.finished and ex.current_seq is None
    expected = []
    for seq in range(1, 8):
        if seq > 1:
            expected.append(("current_changed", seq))
        if seq == 7:
            expected.append(("landed", 7))
        expected.append(("item_reached", seq))
    expected.append(("mission_complete", None))
    assert flight.kinds() == expected
    last = flight.setpoints[-1]
    assert last.landed_request_disarm and last.phase == Phase.IDLE
    assert_allclose(flight.pos, [0.0, 0.0, 0.0], atol=0.02)
    # It did fly the square: the vehicle went through every corner at 5 m.
    positions = np.array(flight.positions)
    for corner in ([0, 10, 5], [10, 10, 5], [10, 0, 5]):
        assert np.min(np.linalg.norm(positions - corner, axis=1)) < 0.02
    # 4 legs of 10 m at 2 m/s with 1 m/s^2 ramps take 7 s each; takeoff 5 m at 1 m/s takes 6 s;
    # the 5 m landing at 0.5 m/s about 10.5 s plus 1 s of landed confirmation.
    assert flight.times_s[-1] == pytest.approx(6 + 4 * 7 + 11.5, abs=0.5)


def test_reference_speed_and_acceleration_limits():
    flight = Flight(MissionExecutor(square_items(), HOME), dt_us=10_000).run()
    vel = flight.ref_vel()
    horizontal = np.hypot(vel[:, 0], vel[:, 1])
    assert horizontal.max() <= 2.0 + 1e-9
    assert horizontal.max() == pytest.approx(2.0)  # and it does reach the cruise speed
    assert vel[:, 2].max() <= 1.0 + 1e-9  # climb speed
    assert vel[:, 2].min() >= -0.5 - 1e-9  # land speed
    # Smooth: the feed-forward velocity changes by at most accel * dt per step (plus rounding),
    # until touchdown, where the vehicle has stopped and the -0.5 m/s push ends.
    landed_s = flight.event_time_s(EventKind.LANDED, 7)
    airborne = np.array(flight.times_s) < landed_s
    dv = np.linalg.norm(np.diff(vel[airborne], axis=0), axis=1)
    assert dv.max() <= 1.0 * 0.01 + 1e-6


def test_reference_position_is_continuous_and_consistent_with_velocity():
    flight = Flight(MissionExecutor(square_items(), HOME), dt_us=10_000).run()
    pos = np.array([sp.pos_enu_m for sp in flight.setpoints])
    vel = flight.ref_vel()
    moving = slice(0, int(40 / 0.01))  # before touchdown (the landing reference is clamped)
    # Trapezoidal integration of the velocity reproduces the position steps.
    predicted = 0.5 * (vel[1:] + vel[:-1]) * 0.01
    assert_allclose(np.diff(pos, axis=0)[moving], predicted[moving], atol=2e-4)


def test_do_change_speed_changes_reference_speed():
    items = [takeoff(1, 5.0), change_speed(2, 1.0), waypoint(3, 0.0, 20.0, 5.0)]
    flight = Flight(MissionExecutor(items, HOME)).run()
    vel = flight.ref_vel()
    assert np.hypot(vel[:, 0], vel[:, 1]).max() == pytest.approx(1.0)
    # 20 m at 1 m/s with 1 m/s^2 ramps: 21 s from the end of the takeoff.
    leg_s = flight.event_time_s(EventKind.ITEM_REACHED, 3) - flight.event_time_s(
        EventKind.ITEM_REACHED, 1
    )
    assert leg_s == pytest.approx(21.0, abs=0.05)


def test_change_speed_mid_leg_replans_without_a_position_jump():
    items = [waypoint(1, 0.0, 40.0, 0.0)]
    ex = MissionExecutor(items, HOME)
    flight = Flight(ex, dt_us=10_000)
    for _ in range(500):  # 5 s: at 2 m/s
        flight.step()
    ex.change_speed(1, 4.0)
    flight.run()
    pos = np.array([sp.pos_enu_m for sp in flight.setpoints])
    assert np.linalg.norm(np.diff(pos, axis=0), axis=1).max() < 4.0 * 0.01 + 1e-6
    assert np.hypot(*flight.ref_vel()[:, :2].T).max() == pytest.approx(4.0)
    with pytest.raises(ValueError, match="speed"):
        ex.change_speed(1, -5.0)


def test_hold_time_is_honoured():
    items = [waypoint(1, 0.0, 5.0, 0.0, param1=3.0), waypoint(2, 0.0, 0.0, 0.0)]
    flight = Flight(MissionExecutor(items, HOME), dt_us=10_000).run()
    reached = flight.event_time_s(EventKind.ITEM_REACHED, 1)
    next_current = flight.event_time_s(EventKind.CURRENT_CHANGED, 2)
    assert next_current - reached == pytest.approx(3.0, abs=0.011)
    during = [sp for t, sp in zip(flight.times_s, flight.setpoints, strict=True)
              if reached < t < next_current]  # fmt: skip
    assert all(np.allclose(sp.vel_enu_m_s, 0.0) for sp in during)
    assert_allclose(during[-1].pos_enu_m[:2], [0.0, 5.0], atol=0.02)


def test_loiter_time_and_unlimited():
    lat, lon = lat_lon(3.0, 0.0)
    loiter = MissionItem(seq=1, frame=REL, command=mavlink.MAV_CMD_NAV_LOITER_TIME, param1=2.0,
                         x=lat, y=lon, z=0.0)  # fmt: skip
    unlim = MissionItem(seq=2, frame=REL, command=mavlink.MAV_CMD_NAV_LOITER_UNLIM, x=0.0, y=0.0)
    ex = MissionExecutor([loiter, unlim], HOME)
    flight = Flight(ex).run(max_s=60.0)
    assert not ex.finished and ex.current_seq == 2
    assert flight.event_time_s(EventKind.CURRENT_CHANGED, 2) - flight.event_time_s(
        EventKind.ITEM_REACHED, 1
    ) == pytest.approx(2.0, abs=0.021)
    assert flight.setpoints[-1].phase == Phase.LOITER
    assert ("item_reached", 2) in flight.kinds()  # reached, then holds for ever


def test_land_here_requests_disarm():
    items = [takeoff(1, 3.0), waypoint(2, 4.0, 2.0, 3.0), land(3)]
    flight = Flight(MissionExecutor(items, HOME), lag_per_s=3.0).run()
    assert flight.ex.finished
    assert_allclose(flight.pos, [4.0, 2.0, 0.0], atol=0.05)  # landed where it was
    assert flight.setpoints[-1].landed_request_disarm
    assert not any(sp.landed_request_disarm for sp in flight.setpoints[:-60])
    assert flight.kinds()[-3:] == [("landed", 3), ("item_reached", 3), ("mission_complete", None)]


def test_land_at_position_flies_there_first():
    items = [takeoff(1, 3.0), land(2, 6.0, -2.0)]
    flight = Flight(MissionExecutor(items, HOME)).run()
    assert_allclose(flight.pos, [6.0, -2.0, 0.0], atol=0.02)
    # It does not descend before reaching the landing point.
    positions = np.array(flight.positions)
    away = np.hypot(positions[:, 0] - 6.0, positions[:, 1] + 2.0) > 0.1
    assert positions[away & (np.array(flight.times_s) > 5.0), 2].min() > 2.99


def test_landing_reference_does_not_run_away_underground():
    # A vehicle that never reports ground contact while sitting on a 0.3 m platform.
    ex = MissionExecutor([land(1)], HOME)
    pos = np.array([1.0, 1.0, 2.0])
    for k in range(3000):
        sp = ex.update(k * 10_000, VehicleView(pos, np.zeros(3), on_ground=False))
        pos = np.array([1.0, 1.0, max(0.3, sp.pos_enu_m[2])])
    assert sp.pos_enu_m[2] >= 0.3 - ex.config.land_lead_m - 1e-9
    assert not ex.finished


def test_rtl_climbs_returns_home_and_lands():
    items = [takeoff(1, 4.0), waypoint(2, 20.0, 5.0, 4.0), rtl(3)]
    config = ExecutorConfig(rtl_altitude_m=8.0)
    flight = Flight(MissionExecutor(items, HOME, config), lag_per_s=3.0).run()
    assert flight.ex.finished
    positions = np.array(flight.positions)
    assert positions[:, 2].max() == pytest.approx(8.0, abs=0.1)
    assert_allclose(flight.pos, [0.0, 0.0, 0.0], atol=0.05)
    assert flight.setpoints[-1].landed_request_disarm
    # It climbed before leaving: while still near the waypoint, it went up to 8 m.
    phases = [sp.phase for sp in flight.setpoints]
    first_rtl = phases.index(Phase.RTL)
    assert_allclose(flight.setpoints[first_rtl].pos_enu_m[:2], [20.0, 5.0], atol=0.05)
    climb_end = next(i for i in range(first_rtl, len(phases))
                     if flight.setpoints[i].pos_enu_m[2] >= 8.0 - 1e-9)  # fmt: skip
    # (1e-4: lat/lon -> ENU of a point at a relative altitude includes the Earth's curvature.)
    assert_allclose(flight.setpoints[climb_end].pos_enu_m[:2], [20.0, 5.0], atol=1e-4)


def test_rtl_above_rtl_altitude_keeps_altitude():
    items = [takeoff(1, 10.0), rtl(2)]
    flight = Flight(MissionExecutor(items, HOME, ExecutorConfig(rtl_altitude_m=5.0))).run()
    assert np.array(flight.positions)[:, 2].max() == pytest.approx(10.0, abs=1e-6)
    assert_allclose(flight.pos, 0.0, atol=0.02)


def test_takeoff_already_at_altitude_completes_at_once():
    ex = MissionExecutor([takeoff(1, 5.0), waypoint(2, 1.0, 0.0, 6.0)], HOME)
    sp = ex.update(0, VehicleView([0.0, 0.0, 5.2], [0.0, 0.0, 0.0], on_ground=False))
    assert [(e.kind, e.seq) for e in ex.pop_events()] == [
        (EventKind.ITEM_REACHED, 1), (EventKind.CURRENT_CHANGED, 2),
    ]  # fmt: skip
    assert sp.phase == Phase.WAYPOINT and sp.seq == 2


def test_takeoff_climbs_vertically():
    flight = Flight(MissionExecutor([takeoff(1, 5.0)], HOME), start=(2.0, 3.0, 0.0)).run()
    positions = np.array(flight.positions)
    assert_allclose(positions[:, :2], np.tile([2.0, 3.0], (len(positions), 1)), atol=1e-9)
    assert flight.pos[2] == pytest.approx(5.0)
    assert {sp.phase for sp in flight.setpoints[:-1]} == {Phase.TAKEOFF}
    assert flight.setpoints[-1].phase == Phase.IDLE


def test_set_current_and_start_seq():
    items = [takeoff(1, 2.0), waypoint(2, 5.0, 0.0, 2.0), waypoint(3, 0.0, 5.0, 2.0), land(4)]
    ex = MissionExecutor(items, HOME, start_seq=3)
    assert ex.current_seq == 3
    flight = Flight(ex, start=(0.0, 0.0, 2.0)).run()
    assert ("item_reached", 2) not in flight.kinds()
    assert flight.kinds()[0] == ("item_reached", 3)
    # Jump back to 2 after completion: it resumes and flies 2, 3, 4 again.
    ex.set_current(2)
    assert not ex.finished and ex.pop_events()[0].kind == EventKind.CURRENT_CHANGED
    flight.events.clear()
    flight.pos = np.array([0.0, 0.0, 2.0])
    flight.run()
    reached = [s for k, s in flight.kinds() if k == "item_reached"]
    assert reached == [2, 3, 4]
    with pytest.raises(ValueError, match="seq 9"):
        ex.set_current(9)


def test_set_current_mid_leg_keeps_the_reference_continuous():
    items = [waypoint(1, 0.0, 30.0, 0.0), waypoint(2, 30.0, 0.0, 0.0)]
    ex = MissionExecutor(items, HOME)
    flight = Flight(ex, dt_us=10_000)
    for _ in range(600):
        flight.step()
    ex.set_current(2)
    flight.run()
    pos = np.array([sp.pos_enu_m for sp in flight.setpoints])
    assert np.linalg.norm(np.diff(pos, axis=0), axis=1).max() < 2.0 * 0.01 + 1e-6
    assert [s for k, s in flight.kinds() if k == "item_reached"] == [2]


def test_autocontinue_false_holds_until_set_current():
    items = [waypoint(1, 3.0, 0.0, 0.0, autocontinue=False), waypoint(2, 0.0, 0.0, 0.0)]
    ex = MissionExecutor(items, HOME)
    flight = Flight(ex).run(max_s=30.0)
    assert ex.current_seq == 1 and not ex.finished
    assert flight.setpoints[-1].phase == Phase.LOITER
    ex.set_current(2)
    flight.run()
    assert ex.finished


def test_empty_mission_and_time_checks():
    ex = MissionExecutor([], HOME)
    sp = ex.update(0, VehicleView([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], False))
    assert ex.finished and sp.phase == Phase.IDLE
    assert_allclose(sp.pos_enu_m, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="backwards"):
        ex.update(-1, VehicleView([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], False))
    with pytest.raises(ValueError, match="pos_enu_m"):
        VehicleView([0.0, float("nan"), 0.0], [0.0, 0.0, 0.0], False)
    with pytest.raises(ValueError, match="consecutive"):
        MissionExecutor([takeoff(1, 2.0), takeoff(3, 2.0)], HOME)
    with pytest.raises(ValueError, match="cruise_speed_m_s"):
        ExecutorConfig(cruise_speed_m_s=0.0)


def test_first_order_lag_vehicle_flies_the_square():
    flight = Flight(MissionExecutor(square_items(), HOME), lag_per_s=2.0).run()
    assert flight.ex.finished
    reached = [s for k, s in flight.kinds() if k == "item_reached"]
    assert reached == list(range(1, 8))
    polyline = flight.ex.planned_path_enu_m()
    positions = np.array(flight.positions)
    assert path_distance_m(positions, polyline).max() < 0.1


@st.composite
def waypoint_lists(draw):
    n = draw(st.integers(1, 5))
    coord = st.floats(-15.0, 15.0, allow_nan=False)
    items = [takeoff(1, draw(st.floats(1.0, 6.0)))]
    for seq in range(2, n + 2):
        kw = {"param1": draw(st.sampled_from([0.0, 0.0, 1.0])),
              "param2": draw(st.sampled_from([0.0, 0.3, 2.0]))}  # fmt: skip
        items.append(waypoint(seq, draw(coord), draw(coord), draw(st.floats(1.0, 8.0)), **kw))
    if draw(st.booleans()):
        items.append(land(n + 2))
    lag = draw(st.sampled_from([None, 4.0]))
    return items, lag


@given(waypoint_lists())
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_executor_visits_each_item_once_in_order(case):
    items, lag = case
    flight = Flight(MissionExecutor(items, HOME), dt_us=50_000, lag_per_s=lag).run(max_s=400.0)
    assert flight.ex.finished
    seqs = [i.seq for i in items]
    kinds = flight.kinds()
    assert [s for k, s in kinds if k == "item_reached"] == seqs
    assert [s for k, s in kinds if k == "current_changed"] == seqs[1:]
    assert kinds[-1] == ("mission_complete", None)
    # Each item is reached after it became current, and only one item is current at a time.
    current = seqs[0]
    for kind, seq in kinds:
        if kind == "current_changed":
            assert seq == current + 1
            current = seq
        elif kind in ("item_reached", "landed"):
            assert seq == current
    vel = flight.ref_vel()
    assert np.hypot(vel[:, 0], vel[:, 1]).max() <= 2.0 + 1e-9


# ----------------------------------------------------------------------------------------------
# Planned path and tracking error
# ----------------------------------------------------------------------------------------------


def test_path_distance_known_values():
    square = np.array([[0, 0], [0, 10], [10, 10], [10, 0], [0, 0]], dtype=float)
    points = np.array([[5.0, 5.0], [-1.0, 5.0], [0.0, 0.0], [12.0, 12.0], [3.0, 10.5]])
    assert_allclose(path_distance_m(points, square), [5.0, 1.0, 0.0, math.hypot(2, 2), 0.5])
    # z is ignored, for the points and for the polyline.
    points3 = np.column_stack([points, np.full(5, 7.0)])
    square3 = np.column_stack([square, np.arange(5.0)])
    assert_allclose(path_distance_m(points3, square3), path_distance_m(points, square))
    # A one-point (or repeated-point) polyline is a distance to a point.
    assert_allclose(path_distance_m([[3.0, 4.0]], [[0.0, 0.0]]), [5.0])
    assert_allclose(path_distance_m([[3.0, 4.0]], [[0.0, 0.0], [0.0, 0.0]]), [5.0])
    assert path_distance_m(np.zeros((0, 3)), square).shape == (0,)


def test_planned_path_of_square_and_rtl():
    path = planned_path_enu_m(square_items(), HOME)
    expected = [[0, 0, 0], [0, 0, 5], [0, 10, 5], [10, 10, 5], [10, 0, 5], [0, 0, 5], [0, 0, 0]]
    assert_allclose(path, expected, atol=0.01)
    path = planned_path_enu_m([takeoff(1, 3.0), waypoint(2, 5.0, 0.0, 3.0), rtl(3)], HOME,
                              rtl_altitude_m=6.0)  # fmt: skip
    assert_allclose(path, [[0, 0, 0], [0, 0, 3], [5, 0, 3], [5, 0, 6], [0, 0, 6], [0, 0, 0]],
                    atol=1e-4)  # fmt: skip


def test_executor_refuses_the_home_item():
    with pytest.raises(ValueError, match="seq 0 is home"):
        MissionExecutor(Mission(items=square_items(), home=HOME).to_wire_items(), HOME)


@given(
    st.floats(0.0, 100.0),  # length [m]
    st.floats(0.0, 6.0),  # initial speed [m/s]
    st.floats(0.1, 5.0),  # speed limit [m/s]
    st.floats(0.2, 3.0),  # acceleration [m/s^2]
)
def test_speed_profile_properties(length, v0, v_max, accel):
    from cvpp_sitl.autopilot.mission import _SpeedProfile

    profile = _SpeedProfile.plan(length, v0, v_max, accel)
    t = np.linspace(0.0, profile.duration_s, 400)
    s, v = np.array([profile.sample(ti) for ti in t]).T
    assert profile.sample(profile.duration_s + 1.0) == (length, 0.0)
    assert np.all(np.diff(s) >= -1e-9) and s.max() <= length + 1e-9
    assert np.all(v >= -1e-9) and v.max() <= max(v0, v_max) + 1e-9
    dt = t[1] - t[0]
    if v0 * v0 < 2.0 * accel * length:  # it can stop in time: the acceleration limit holds
        assert np.all(np.abs(np.diff(v)) <= accel * dt + 1e-9)
    if length > 1e-6:
        assert s[-1] == pytest.approx(length, abs=1e-6)
        # Position is the integral of speed (trapezoid rule: off by < one step at the corners).
        assert np.trapezoid(v, t) == pytest.approx(length, abs=2.0 * v.max() * dt + 1e-9)
