"""Commander: every ArduCopter mode accepted or refused with its reason, pilot input, the radio
failsafe, the mode switch, the stuck-propeller rules, auto-yaw, home, SMART_RTL, THROW."""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from pymavlink.dialects.v20 import common as mavlink

from cvpp_sitl.autopilot import commands as lc
from cvpp_sitl.autopilot.commander import ACCEPTED, DENIED, Commander, CommanderConfig
from cvpp_sitl.autopilot.mission import MissionItem, Phase, VehicleView
from cvpp_sitl.autopilot.modes import MODES
from cvpp_sitl.autopilot.vocabulary import CopterMode as M
from cvpp_sitl.autopilot.vocabulary import Severity
from cvpp_sitl.model.frames import PX4_DEFAULT_HOME

ORIGIN = lc.Origin(link_id=0, sysid=255, compid=190)
GROUND = VehicleView(np.zeros(3), np.zeros(3), True)
STEP = 20_000


def air(x=0.0, y=0.0, z=5.0, vx=0.0, vy=0.0):
    return VehicleView(np.array([x, y, z]), np.array([vx, vy, 0.0]), False)


def cmd(cls, *args, **kw):
    return cls(*args, origin=ORIGIN, **kw)


def flying(mode, view=None, **config):
    """A commander armed in GUIDED in the air, then switched to ``mode``."""
    v = view or air()
    c = Commander(PX4_DEFAULT_HOME, CommanderConfig(**config))
    c.handle(cmd(lc.SetMode, M.GUIDED), 0, v)
    assert c.handle(cmd(lc.Arm), 0, v).result == ACCEPTED
    if mode != M.GUIDED:
        assert c.handle(cmd(lc.SetMode, mode), 0, v).result == ACCEPTED
    c.pop_texts()
    return c


def sticks(c, t_us, x=0, y=0, z=500, r=0, view=None):
    c.handle(cmd(lc.ManualControl, x, y, z, r), t_us, view or air())


def texts(c):
    return [t for _, t in c.pop_texts()]


@pytest.mark.parametrize("mode", [m for m, info in MODES.items() if not info.supported])
def test_every_refused_mode_says_why(mode):
    c = Commander(PX4_DEFAULT_HOME)
    d = c.handle(cmd(lc.SetMode, mode), 0, air())
    assert d.result == DENIED and d.text.startswith(f"{mode.name}: ") and len(d.text) > 30
    assert c.mode == M.STABILIZE


@pytest.mark.parametrize("mode", [m for m, info in MODES.items() if info.supported
                                  and m not in (M.AUTO, M.SMART_RTL, M.THROW)])
def test_every_supported_mode_is_entered_in_flight_and_gives_a_reference(mode):
    c = flying(mode)
    assert c.mode == mode
    sp = c.update(STEP, air())
    assert sp is not None and np.all(np.isfinite(sp.pos_enu_m))


def test_stick_modes_without_pilot_hold_and_say_so_once():
    c = flying(M.ALT_HOLD)
    for k in range(1, 20):
        sp = c.update(k * STEP, air())
    assert sp.pos_enu_m[2] == pytest.approx(5.0)
    assert sp.lean_enu_rad is not None
    assert texts(c) == ["ALT_HOLD: no pilot input; sticks centred"]


def test_radio_failsafe_when_pilot_input_stops_in_a_stick_mode():
    c = flying(M.LOITER)
    for k in range(1, 50):
        sticks(c, k * STEP)
        c.update(k * STEP, air())
    assert not c.radio_failsafe and c.mode == M.LOITER
    t = 49 * STEP
    while c.mode == M.LOITER and t < 3_000_000:
        t += STEP
        c.update(t, air())
    assert c.mode == M.RTL and c.radio_failsafe and c.failsafe
    assert t - 49 * STEP == pytest.approx(1_000_000, abs=STEP)  # RC_FS_TIMEOUT 1 s
    assert "Radio failsafe (no input): RTL" in texts(c)
    sticks(c, t + STEP)
    c.update(t + STEP, air())
    assert not c.radio_failsafe and c.mode == M.RTL  # the pilot switches back himself


@pytest.mark.parametrize(("fs", "mode"),
                         [(3, M.LAND), (4, M.SMART_RTL), (7, M.BRAKE), (0, M.ALT_HOLD)])
def test_radio_failsafe_actions(fs, mode):
    c = flying(M.ALT_HOLD, fs_thr_enable=fs)
    sticks(c, 0)
    c.update(STEP, air())
    c.update(2_000_000, air())
    assert c.mode == mode  # 4: SMART_RTL (its path is the arming point), else RTL


def test_radio_failsafe_on_low_throttle_pwm_and_in_auto_modes_as_fs_options_say():
    """As ArduCopter's failsafe_radio_on_event: GUIDED and AUTO carry on only with FS_OPTIONS
    bits 2 and 0 (or FS_THR_ENABLE 2 for AUTO); without them they RTL too. Here
    every automatic mode carried on (review of 64eb1a4)."""
    from cvpp_sitl.autopilot.safety import FailsafeOptions

    c = flying(M.ALT_HOLD)
    c.handle(cmd(lc.RcOverride, (1500, 1500, 900, 1500) + (None,) * 14), 0, air())
    c.update(STEP, air())
    assert c.mode == M.RTL and any("throttle low" in t for t in texts(c))
    guided = int(FailsafeOptions.CONTINUE_GUIDED_ON_RC)
    # ArduCopter carries on in GUIDED only while the GCS failsafe watches the ground station
    for options, gcs, mode in ((0, 1, M.RTL), (guided, 0, M.RTL), (guided, 1, M.GUIDED)):
        g = flying(M.GUIDED, fs_gcs_enable=gcs)
        g.safety.configure(options=options)
        sticks(g, 0)
        g.update(STEP, air())
        g.update(2_000_000, air())
        assert g.mode == mode, (options, gcs)
    assert any("continuing in GUIDED" in t for t in texts(g))
    landed = flying(M.STABILIZE, view=GROUND)
    sticks(landed, 0, z=0, view=GROUND)
    landed.update(STEP, GROUND)
    landed.update(2_000_000, GROUND)
    assert not landed.armed


def test_mode_switch_selects_fltmode_and_reports_refusals():
    c = flying(M.GUIDED, flight_modes=(0, 2, 5, 16, 14, 17))
    t = 0
    for pwm, want in [(1295, M.ALT_HOLD), (1555, M.POSHOLD), (1685, M.POSHOLD), (1815, M.BRAKE)]:
        for _ in range(15):
            t += STEP
            c.handle(cmd(lc.RcOverride, (0, 0, 1500, 0, pwm) + (None,) * 13), t, air())
            c.update(t, air())
        assert c.mode == want
    said = texts(c)
    assert "Mode switch position 2: ALT_HOLD" in said
    assert any(s.startswith("Mode switch position 5: FLIP: ") for s in said)
    c.handle(cmd(lc.SetMode, M.LOITER), t, air())  # a GCS mode change sticks
    for _ in range(20):
        t += STEP
        c.handle(cmd(lc.RcOverride, (0, 0, 1500, 0, 1815) + (None,) * 13), t, air())
        c.update(t, air())
    assert c.mode == M.LOITER  # the switch acts on a change of position only


def test_stuck_propeller_fixes_the_pilot_frame_and_refuses_heading_commands():
    c = flying(M.ALT_HOLD)
    c.yaw_rad = 1.0
    c.update(STEP, air())
    c.stuck_prop = 1  # the controller's law in force (set by the vehicle each step)
    c.update(2 * STEP, air())
    assert c.simple_frame_yaw_rad == 1.0
    assert [t for t in texts(c) if "Yaw" in t] == [
        "Yaw lost (propeller 1 stuck): sticks now fly fixed to the ground, forward = heading "
        "033 deg"]
    c.yaw_rad = 2.5  # spinning
    for k in range(3, 10):
        sticks(c, k * STEP, x=1000, r=800)
        sp = c.update(k * STEP, air())
    assert sp.yaw_rad is None
    assert_allclose(sp.lean_enu_rad / np.linalg.norm(sp.lean_enu_rad),
                    [math.cos(1.0), math.sin(1.0)], atol=1e-12)  # forward = the frozen heading
    assert [t for t in texts(c) if "Yaw stick ignored" in t] == [
        "Yaw stick ignored: propeller 1 is stuck, the heading cannot be controlled"]  # once
    d = c.handle(cmd(lc.ConditionYaw, yaw_rad=0.0), 0, air())
    assert d.result == DENIED and "propeller 1 is stuck" in d.text
    assert c.handle(cmd(lc.SetRoi, (10.0, 0.0, 0.0)), 0, air()).result == DENIED
    assert c.handle(cmd(lc.SetRoi, None), 0, air()).result == ACCEPTED  # clearing is harmless
    g = flying(M.GUIDED)
    g.stuck_prop = 2
    g.update(STEP, air())
    for k in range(5):
        g.handle(cmd(lc.PositionTarget, pos_enu_m=(1, 0, 5), yaw_rad=1.0), k * STEP, air())
    assert len([t for t in texts(g) if t.startswith("Ignoring the heading")]) == 1
    g.stuck_prop = 0
    g.update(10 * STEP, air())
    assert g.simple_frame_yaw_rad is None
    assert "Yaw control back" in texts(g)[-1]


def test_condition_yaw_and_roi_steer_guided_and_a_new_target_restores_the_default():
    c = flying(M.GUIDED, wp_yaw_behavior=2)  # ArduCopter's default: face the next waypoint
    c.handle(cmd(lc.PositionTarget, pos_enu_m=(0, 0, 5)), 0, air())
    assert c.handle(cmd(lc.ConditionYaw, yaw_rad=-math.pi / 2, direction=0), 0,
                    air()).result == ACCEPTED
    for k in range(1, 400):
        sp = c.update(k * STEP, air())
    assert sp.yaw_rad == pytest.approx(-math.pi / 2)
    c.handle(cmd(lc.SetRoi, (-10.0, 0.0, 0.0)), 0, air())
    assert c.update(400 * STEP, air()).yaw_rad == pytest.approx(math.pi)
    c.handle(cmd(lc.PositionTarget, pos_enu_m=(0, 20, 5)), 401 * STEP, air())
    assert c.update(402 * STEP, air()).yaw_rad == pytest.approx(math.pi / 2)  # face the target


def _square_mission():
    lat0, lon0 = PX4_DEFAULT_HOME.lat_deg, PX4_DEFAULT_HOME.lon_deg
    return (MissionItem(seq=1, command=mavlink.MAV_CMD_NAV_WAYPOINT, x=lat0, y=lon0 + 2e-4, z=5),
            MissionItem(seq=2, command=mavlink.MAV_CMD_NAV_WAYPOINT, x=lat0 + 2e-4, y=lon0 + 2e-4,
                        z=5))


@pytest.mark.parametrize(("behaviour", "first_yaw"), [(0, None), (1, 0.0), (2, 0.0), (3, None)])
def test_wp_yaw_behavior_in_auto(behaviour, first_yaw):
    c = flying(M.GUIDED, wp_yaw_behavior=behaviour)
    c.handle(cmd(lc.MissionUploaded, items=_square_mission()), 0, air())
    c.handle(cmd(lc.MissionStart), 0, air())
    sp = c.update(STEP, air())
    if first_yaw is None:
        assert sp.yaw_rad is None
    else:
        assert sp.yaw_rad == pytest.approx(first_yaw, abs=1e-3)  # the first leg goes East


def test_set_home_moves_rtl_and_home_follows_arming_unless_set():
    c = flying(M.GUIDED, view=air(20, 0, 5))
    assert_allclose(c.home_enu_m, [20, 0, 5])  # armed there (in the air here): home is there
    c.handle(cmd(lc.SetHome, current=False, pos_enu_m=(-10.0, 5.0, 0.0)), 0, air(20, 0, 5))
    assert c.home_locked and "Home set to" in texts(c)[-1]
    c.handle(cmd(lc.ReturnToLaunch), 0, air(20, 0, 5))
    t = 0
    v = air(20, 0, 5)
    for _ in range(5000):
        t += 100_000
        sp = c.update(t, v)
        v = air(*sp.pos_enu_m)
        if sp.phase == Phase.LAND:
            break
    assert_allclose(sp.pos_enu_m[:2], [-10, 5], atol=1e-6)  # lands at the new home
    assert c.rtl_target(v.pos_enu_m)[0] == -10.0
    c.handle(cmd(lc.Disarm, force=True), t, v)
    c.handle(cmd(lc.Arm), t, GROUND)
    assert_allclose(c.home_enu_m, [-10, 5, 0])  # locked: arming does not move it


def test_smart_rtl_needs_a_path_and_retraces_it():
    c = Commander(PX4_DEFAULT_HOME)
    d = c.handle(cmd(lc.SetMode, M.SMART_RTL), 0, GROUND)
    assert d.result == DENIED and "arm and fly first" in d.text
    c = flying(M.GUIDED, view=GROUND)
    t = 0
    for p in [(0, 0, 5), (10, 0, 5), (10, 10, 5)]:
        for s in np.linspace(0, 1, 40):
            t += STEP
            c.update(t, air(*(np.array(p) * s + c._last_view.pos_enu_m * (1 - s))))
    assert c.handle(cmd(lc.SetMode, M.SMART_RTL), t, air(10, 10, 5)).result == ACCEPTED
    items = c._executor.items
    wps = [(i.x, i.y) for i in items if i.command == mavlink.MAV_CMD_NAV_WAYPOINT]
    assert len(wps) >= 2 and items[-1].command == mavlink.MAV_CMD_NAV_LAND


def test_throw_is_entered_disarmed_and_arms_with_the_motor_stopped():
    c = flying(M.GUIDED)
    assert c.handle(cmd(lc.SetMode, M.THROW), 0, air()).result == DENIED
    c = Commander(PX4_DEFAULT_HOME)
    assert c.handle(cmd(lc.SetMode, M.THROW), 0, GROUND).result == ACCEPTED
    assert c.handle(cmd(lc.Arm), 0, GROUND).result == ACCEPTED
    sp = c.update(STEP, GROUND)
    assert sp.motors_stopped and c.armed
    assert c.update(20_000_000, GROUND) is not None  # no auto-disarm while waiting for a throw


def test_attitude_targets_in_guided_nogps_lean_and_time_out():
    c = flying(M.GUIDED_NOGPS)
    sp = c.update(STEP, air())
    assert_allclose(sp.lean_enu_rad, 0.0)
    assert sp.pos_enu_m[2] == 5.0
    c.handle(cmd(lc.AttitudeTarget, (0.1, 0.0), yaw_rad=0.5, climb_rate_m_s=0.5), STEP, air())
    sp = c.update(2 * STEP, air())
    assert_allclose(sp.lean_enu_rad, [0.1, 0.0])
    assert sp.yaw_rad == 0.5
    assert sp.vel_enu_m_s[2] == 0.5
    sp = c.update(4_000_000, air())
    assert_allclose(sp.lean_enu_rad, 0.0)
    assert "attitude target timed out" in texts(c)[-1]
    s = flying(M.LOITER)
    assert s.handle(cmd(lc.AttitudeTarget, (0.1, 0.0), climb_rate_m_s=0.0), 0,
                    air()).result == DENIED


def test_landed_in_a_stick_mode_with_throttle_down_disarms_after_the_delay():
    c = flying(M.ALT_HOLD, view=GROUND, disarm_delay_s=2.0)
    c._took_off = True  # it flew and came back down
    t = 0
    while c.armed and t < 5_000_000:
        t += STEP
        sticks(c, t, z=0, view=GROUND)
        c.update(t, GROUND)
    assert not c.armed and t == pytest.approx(2_000_000, abs=2 * STEP)
    c2 = flying(M.ALT_HOLD, view=GROUND, disarm_delay_s=2.0)
    c2._took_off = True
    for k in range(1, 200):  # throttle at mid: the pilot is about to take off; stays armed
        sticks(c2, k * STEP, z=500, view=GROUND)
        c2.update(k * STEP, GROUND)
    assert c2.armed


def test_severities():
    c = flying(M.LOITER)
    sticks(c, 0)
    c.update(STEP, air())
    c.update(2_000_000, air())
    assert (Severity.CRITICAL, "Radio failsafe (no input): RTL") in c.pop_texts()


def test_mission_heading_and_home_items():
    lat0, lon0 = PX4_DEFAULT_HOME.lat_deg, PX4_DEFAULT_HOME.lon_deg
    rel = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
    items = (
        MissionItem(seq=1, command=mavlink.MAV_CMD_NAV_WAYPOINT, x=lat0, y=lon0 + 1e-4, z=5),
        MissionItem(seq=2, frame=mavlink.MAV_FRAME_MISSION, command=mavlink.MAV_CMD_CONDITION_YAW,
                    param1=180.0, param3=0.0),  # face South on the next leg
        MissionItem(seq=3, command=mavlink.MAV_CMD_NAV_WAYPOINT, x=lat0 + 1e-4, y=lon0 + 1e-4,
                    z=5),
        MissionItem(seq=4, frame=rel, command=mavlink.MAV_CMD_DO_SET_ROI_LOCATION, x=lat0,
                    y=lon0, z=0.0),
        MissionItem(seq=5, command=mavlink.MAV_CMD_NAV_WAYPOINT, x=lat0 + 2e-4, y=lon0, z=5),
        MissionItem(seq=6, command=mavlink.MAV_CMD_DO_SET_HOME, param1=1.0),
        MissionItem(seq=7, command=mavlink.MAV_CMD_NAV_LOITER_UNLIM),
    )
    c = flying(M.GUIDED)
    c.handle(cmd(lc.MissionUploaded, items=items), 0, air())
    c.handle(cmd(lc.MissionStart), 0, air())
    t, v, yaws = 0, air(), {}  # (WP_YAW_BEHAVIOR 0: the ROI and CONDITION_YAW persist)
    for _ in range(20_000):
        t += STEP
        sp = c.update(t, v)
        v = air(*sp.pos_enu_m)
        yaws.setdefault(c.mission_seq, []).append(sp.yaw_rad)
        if c.mission_seq == 7:
            break
    assert yaws[3][-1] == pytest.approx(-math.pi / 2)  # CONDITION_YAW 180 on the leg after it
    assert np.hypot(*v.pos_enu_m[:2]) > 20 and c.autoyaw.roi_enu_m is not None
    to_roi = math.atan2(-v.pos_enu_m[1], -v.pos_enu_m[0])
    assert math.remainder(yaws[7][-1] - to_roi, 2 * math.pi) == pytest.approx(0, abs=0.05)
    assert_allclose(c.home_enu_m, v.pos_enu_m, atol=0.01)  # DO_SET_HOME here
    assert not c.home_locked  # a mission's home is not locked (ArduCopter)
    stuck = flying(M.GUIDED)
    stuck.stuck_prop = 1
    stuck.handle(cmd(lc.MissionUploaded, items=items), 0, air())
    stuck.handle(cmd(lc.MissionStart), 0, air())
    for k in range(1, 3000):
        stuck.update(k * STEP, air(*stuck._executor.target_enu_m) if stuck._executor
                     and stuck._executor.target_enu_m is not None else air())
    said = texts(stuck)
    assert any("Mission item 2 CONDITION_YAW skipped: propeller 1 is stuck" in t for t in said)


@pytest.mark.parametrize(("command", "frame", "kw", "why"), [
    (mavlink.MAV_CMD_CONDITION_YAW, 2, {"param1": 400.0}, "0..360"),
    (mavlink.MAV_CMD_CONDITION_YAW, 2, {"param1": 90.0, "param3": 2.0}, "direction"),
    (mavlink.MAV_CMD_DO_SET_ROI_LOCATION, 2, {"x": 47.0, "y": 8.0}, "global frame"),
])
def test_mission_heading_items_are_checked(command, frame, kw, why):
    with pytest.raises(ValueError, match=why):
        MissionItem(seq=1, frame=frame, command=command, **kw)


def _switch(c, t, pwm, view, n=15, x=0):
    for _ in range(n):
        t += STEP
        c.handle(cmd(lc.RcOverride, (1500 + x, 1500, 1500, 1500, pwm) + (None,) * 13), t, view)
        sp = c.update(t, view)
    return t, sp


def test_simple_and_super_simple_fly_the_sticks_in_the_arming_frame_or_away_from_home():
    # positions 1 (pwm 1165) ALT_HOLD plain, 2 (1295) ALT_HOLD simple, 3 (1425) super simple
    c = flying(M.GUIDED, view=GROUND, flight_modes=(2, 2, 2, 2, 2, 2), simple_modes=0b010,
               super_simple=0b100)
    assert c._simple_yaw == 0.0  # armed heading East
    c.yaw_rad = math.pi / 2  # now facing North
    t, sp = _switch(c, 0, 1165, air(), x=400)  # right roll stick
    assert c.simple_mode == 0 and sp.lean_enu_rad[0] > 0.0  # right of North = East
    t, sp = _switch(c, t, 1295, air(), x=400)
    assert c.simple_mode == 1  # right of the arming heading (East) = South
    assert sp.lean_enu_rad[1] < 0.0 and abs(sp.lean_enu_rad[0]) < 1e-9
    t, sp = _switch(c, t, 1425, air(3.0, 0.0), x=400)  # 3 m from home: the arming frame still
    assert c.simple_mode == 2 and sp.lean_enu_rad[1] < 0.0
    t, sp = _switch(c, t, 1425, air(0.0, 20.0), x=400)  # 20 m North of home: forward = North
    assert c.stick_frame_yaw() == pytest.approx(math.pi / 2)
    assert sp.lean_enu_rad[0] > 0.0 and abs(sp.lean_enu_rad[1]) < 1e-9  # right = East


@pytest.mark.parametrize("flown, mode", [(True, M.SMART_RTL), (False, M.RTL)])
def test_smartrtl_failsafe_actions_retrace_the_path_or_fall_back(flown, mode):
    from cvpp_sitl.autopilot.battery import BatteryConfig
    from cvpp_sitl.model.battery import power_module_pins

    c = flying(M.GUIDED, view=GROUND)
    c.safety.battery.config = BatteryConfig(low_volt=11.0, low_timer_s=0.0, low_action=3)
    c.safety.battery.measure(0, *power_module_pins(12.4, 1.0))
    t = 0
    for x in np.linspace(0.0, 20.0, 60) if flown else [0.0]:
        t += STEP
        c.update(t, air(x, 0.0, 5.0))
    if not flown:
        c.path.failure = "test: no path"
    c.safety.battery.measure(t + STEP, *power_module_pins(10.9, 6.0))
    c.update(t + STEP, air(20.0 if flown else 0.0, 0.0, 5.0))
    assert c.mode == mode
    assert any(s.startswith("Battery 1 is low") and s.endswith(mode.name) for s in texts(c))
