"""The runtime without sockets: commands fed as datagrams, decisions, parameters, persistence."""

import pytest

from cvpp_sitl.link.dialect import Packer
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.sim.runtime import RunConfig, Runtime

GCS = Packer(255, 190)


def feed(rt, msg):
    rt.feed(GCS.pack(msg), link_id=0)


def cmd_long(command, *p):
    p = list(p) + [0.0] * (7 - len(p))
    return mav.MAVLink_command_long_message(1, 1, command, 0, *p)


@pytest.fixture
def runtime():
    # The sockets are never opened: feed() answers into the endpoint's queue.
    return Runtime(RunConfig(links=("udpin:127.0.0.1:0",), speedup=0.0))


def ready(rt, max_s=30.0):
    """Step until the pre-arm checks pass (the navigation filter aligned), as a GCS waits."""
    for _ in range(round(max_s * rt.vehicle.sim.control_hz)):
        if rt.vehicle.prearm_failure() is None:
            return rt
        rt.step()
    raise AssertionError(f"not ready: {rt.vehicle.prearm_failure()}")


def capture(rt):
    sent = []
    rt._send = lambda out: sent.extend(out)  # what would go to the sockets
    return sent


def results(sent, command):
    out = []
    for _link, data in sent:
        for m in mav.MAVLink(None).parse_buffer(data) or []:
            if m.get_type() == "COMMAND_ACK" and m.command == command:
                out.append(m.result)
    return out


def test_every_accepted_param_set_is_stored_and_read_back_at_the_next_start(tmp_path):
    path = tmp_path / "vehicle.parm"
    rt = Runtime(RunConfig(links=("udpin:127.0.0.1:0",), params_file=str(path),
                           params_create=True))
    sent = capture(rt)
    feed(rt, mav.MAVLink_param_set_message(1, 1, b"WPNAV_SPEED", 350.0,
                                           mav.MAV_PARAM_TYPE_REAL32))
    assert rt.params.get("WPNAV_SPEED") == 350.0
    assert rt.vehicle.commander.executor_config.cruise_speed_m_s == pytest.approx(3.5)
    assert path.read_text() == "WPNAV_SPEED 350\n"  # stored at once, as ArduPilot does
    feed(rt, cmd_long(mav.MAV_CMD_PREFLIGHT_STORAGE, 1))  # write: nothing left to do
    assert results(sent, mav.MAV_CMD_PREFLIGHT_STORAGE) == [mav.MAV_RESULT_ACCEPTED]
    again = Runtime(RunConfig(links=("udpin:127.0.0.1:0",), params_file=str(path)))
    assert again.params.get("WPNAV_SPEED") == 350.0
    assert again.vehicle.commander.executor_config.cruise_speed_m_s == pytest.approx(3.5)


def test_storage_without_a_file_fails_with_a_reason(runtime):
    sent = capture(runtime)
    feed(runtime, cmd_long(mav.MAV_CMD_PREFLIGHT_STORAGE, 1))
    assert results(sent, mav.MAV_CMD_PREFLIGHT_STORAGE) == [mav.MAV_RESULT_FAILED]


def test_fault_injection_is_gated_and_mirrored_in_the_sim_parameters():
    # fault knowledge "oracle": the controller is told, as in the paper (detect: tests/test_fdi*)
    runtime = Runtime(RunConfig(links=("udpin:127.0.0.1:0",), speedup=0.0,
                                fault_knowledge="oracle"))
    sent = capture(runtime)
    inject = cmd_long(mav.MAV_CMD_INJECT_FAILURE, mav.FAILURE_UNIT_SYSTEM_SERVO,
                      mav.FAILURE_TYPE_STUCK, 3, 0.15)
    feed(runtime, inject)
    assert results(sent, mav.MAV_CMD_INJECT_FAILURE) == [mav.MAV_RESULT_DENIED]
    assert runtime.vehicle.plant.fault is None
    runtime.params.set("SYS_FAILURE_EN", 1)
    sent.clear()
    feed(runtime, inject)  # a new request (confirmation 0), not a retransmission
    assert results(sent, mav.MAV_CMD_INJECT_FAILURE) == [mav.MAV_RESULT_ACCEPTED]
    fault = runtime.vehicle.plant.fault
    assert fault.prop == 3 and fault.angle_rad == pytest.approx(0.15)
    assert runtime.vehicle.ctl.fault == fault  # the controller knows it, as in the paper
    assert runtime.params.get("SIM_STUCK_PROP") == 3
    assert runtime.params.get("SIM_STUCK_ANGLE") == pytest.approx(0.15)
    texts = [m.text for _l, d in sent for m in (mav.MAVLink(None).parse_buffer(d) or [])
             if m.get_type() == "STATUSTEXT"]
    assert any("propeller 3" in t for t in texts)
    feed(runtime, cmd_long(mav.MAV_CMD_INJECT_FAILURE, 102, mav.FAILURE_TYPE_OK, 3))
    assert runtime.vehicle.plant.fault is None and runtime.params.get("SIM_STUCK_PROP") == 0


def test_the_fault_through_sim_parameters(runtime):
    capture(runtime)
    feed(runtime, mav.MAVLink_param_set_message(1, 1, b"SIM_STUCK_ANGLE", 0.2,
                                                mav.MAV_PARAM_TYPE_REAL32))
    feed(runtime, mav.MAVLink_param_set_message(1, 1, b"SIM_STUCK_PROP", 4,
                                                mav.MAV_PARAM_TYPE_INT32))
    fault = runtime.vehicle.plant.fault
    assert fault is not None and fault.prop == 4 and fault.angle_rad == pytest.approx(0.2)
    for _ in range(10):  # it slews there at its rate limit (never teleports): 18 ms
        runtime.step()
    assert runtime.vehicle.plant.state[13 + 3] == pytest.approx(0.2)


def test_one_ack_per_command_even_for_unknown_and_refused(runtime):
    sent = capture(runtime)
    feed(runtime, cmd_long(31999))
    feed(runtime, cmd_long(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0))  # not armed
    feed(runtime, cmd_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0))  # already disarmed
    assert results(sent, 31999) == [mav.MAV_RESULT_UNSUPPORTED]
    assert results(sent, mav.MAV_CMD_NAV_TAKEOFF) == [mav.MAV_RESULT_FAILED]
    assert results(sent, mav.MAV_CMD_COMPONENT_ARM_DISARM) == [mav.MAV_RESULT_ACCEPTED]


def test_reboot_keeps_the_mission_and_refuses_while_armed(runtime):
    from cvpp_sitl.autopilot import commands as lc
    from cvpp_sitl.autopilot.mission import load_mission

    sent = capture(runtime)
    items = load_mission("missions/square.plan").items
    runtime.vehicle.handle(lc.MissionUploaded(items=items, origin=lc.Origin(0, 255, 190)))
    t_us = runtime.vehicle.now_us
    feed(runtime, cmd_long(mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1))
    assert results(sent, mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN) == [mav.MAV_RESULT_ACCEPTED]
    assert runtime.vehicle.now_us == t_us and len(runtime.vehicle.commander.mission) == 7
    ready(runtime)
    feed(runtime, cmd_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    sent.clear()
    feed(runtime, mav.MAVLink_command_long_message(
        1, 1, mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 0, 0, 0, 0, 0, 0))
    assert results(sent, mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN) == [mav.MAV_RESULT_DENIED]


def test_gcs_failsafe_through_the_runtime_on_simulated_time():
    from cvpp_sitl.autopilot.vocabulary import CopterMode

    rt = Runtime(RunConfig(links=("udpin:127.0.0.1:0",), speedup=0.0,
                           params={"FS_GCS_ENABLE": 1, "FS_GCS_TIMEOUT": 3.0}))
    sent = capture(rt)
    heartbeat = mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    ready(rt)
    feed(rt, heartbeat)
    feed(rt, cmd_long(mav.MAV_CMD_DO_SET_MODE, 1, 4))
    feed(rt, cmd_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    feed(rt, cmd_long(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0))
    for k in range(2500):  # 10 s, a GCS heartbeat every simulated second
        if k % 250 == 0:
            feed(rt, heartbeat)
        rt.step()
    assert rt.vehicle.commander.mode == CopterMode.GUIDED and not rt.vehicle.commander.failsafe
    assert rt.vehicle.plant.state[2] > 4.5
    for _ in range(1000):  # 4 s of silence: past FS_GCS_TIMEOUT
        rt.step()
    assert rt.vehicle.commander.failsafe and rt.vehicle.commander.mode == CopterMode.RTL
    texts = [m.text for _l, d in sent for m in (mav.MAVLink(None).parse_buffer(d) or [])
             if m.get_type() == "STATUSTEXT"]
    assert any("GCS failsafe" in t for t in texts)


def test_a_command_is_checked_against_what_the_datagram_before_it_changed(runtime):
    """Review of 384fe42 (the snapshot built on demand, cached per simulated time): DO_SET_HOME
    moving home 50 m up, then in the next datagram at the same simulated time a takeoff to an
    altitude above sea level: the takeoff's height is above the new home."""
    rt = ready(runtime)
    decided = []
    decide = rt._decide
    rt._decide = lambda cmd: decided.append(cmd) or decide(cmd)
    home = rt.vehicle.commander.home
    new_alt = home.alt_amsl_m + 50.0
    lat, lon = round(home.lat_deg * 1e7), round(home.lon_deg * 1e7)
    feed(rt, mav.MAVLink_command_int_message(1, 1, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_DO_SET_HOME,
                                             0, 0, 0, 0, 0, 0, lat, lon, new_alt))
    assert rt.vehicle.commander.home.alt_amsl_m == pytest.approx(new_alt, abs=0.01)
    feed(rt, mav.MAVLink_command_int_message(1, 1, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_TAKEOFF,
                                             0, 0, 0, 0, 0, 0, 0, 0, new_alt + 7.0))
    takeoff = [c for c in decided if type(c).__name__ == "Takeoff"]
    assert len(takeoff) == 1 and takeoff[0].alt_m == pytest.approx(7.0, abs=0.01), takeoff


def test_wpnav_accel_sets_the_acceleration_of_legs_and_guided_targets():
    """ArduCopter's WPNAV_ACCEL (cm/s^2): the acceleration of the mission legs' and GUIDED
    targets' reference, 100 by default here (1 m/s^2, the paper's square). It was missing:
    QGroundControl's parameter editor had nothing to set."""
    rt = Runtime(RunConfig(links=("udpin:127.0.0.1:0",), speedup=0.0))
    sent = capture(rt)
    assert rt.params.get("WPNAV_ACCEL") == 100.0
    assert rt.vehicle.commander.executor_config.accel_m_s2 == pytest.approx(1.0)
    feed(rt, mav.MAVLink_param_set_message(1, 1, b"WPNAV_ACCEL", 250.0,
                                           mav.MAV_PARAM_TYPE_REAL32))
    assert rt.params.get("WPNAV_ACCEL") == 250.0
    assert rt.vehicle.commander.executor_config.accel_m_s2 == pytest.approx(2.5)
    echoed = [m for _link, data in sent for m in mav.MAVLink(None).parse_buffer(data) or []
              if m.get_type() == "PARAM_VALUE" and m.param_id == "WPNAV_ACCEL"]
    assert echoed and echoed[-1].param_value == 250.0


def test_extended_sys_state_says_landing_on_the_descent_only_and_on_the_ground_when_landed(
        tmp_path):
    """Review of c40fd93: the landed state (EXTENDED_SYS_STATE) read the plant's ground
    contact and the setpoint's LAND phase, so the leg flown to a NAV_LAND's point said
    "landing". As ArduCopter's landed_state(): on the ground when disarmed or landed
    (land_complete), landing during the descent (is_landing), else in the air."""
    from cvpp_sitl.autopilot.mission import Mission, MissionItem, save_plan
    from cvpp_sitl.autopilot.vocabulary import LandedState
    from cvpp_sitl.cli import build_parser
    from cvpp_sitl.cli.run import build_runtime
    from cvpp_sitl.model.frames import PX4_DEFAULT_HOME, enu_to_geodetic

    home = PX4_DEFAULT_HOME
    lat, lon, _ = enu_to_geodetic(home, (0.0, 15.0, 0.0))
    rel = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT
    save_plan(Mission((
        MissionItem(seq=1, frame=rel, command=mav.MAV_CMD_NAV_TAKEOFF, x=home.lat_deg,
                    y=home.lon_deg, z=3.0),
        MissionItem(seq=2, frame=rel, command=mav.MAV_CMD_NAV_LAND, x=float(lat), y=float(lon)),
    ), home=home), tmp_path / "land-there.plan")
    rt = build_runtime(build_parser().parse_args([
        "run", "--seed", "3", "--mission", str(tmp_path / "land-there.plan"), "--auto-start-s",
        "1", "--params", "none", "--speedup", "0", "--link", "udpin:127.0.0.1:0", "--log",
        "none", "--quiet"]))
    v = rt.vehicle
    seen, lift_off = [], []
    while v.now_us < 60_000_000 and not (seen and seen[-1][1] == LandedState.ON_GROUND
                                        and v.commander.mission_finished):
        rt.step()
        if v.commander.armed and not v.commander.mission_finished:
            lift_off.append((not v.plant.on_ground, v.landed_state()))
        ex = v.commander._executor
        leg = ex is not None and ex.current_command == mav.MAV_CMD_NAV_LAND
        state = v.landed_state()
        if not seen or seen[-1][1] != state or seen[-1][0] != (leg and not ex.descending):
            seen.append((leg and not ex.descending, state))
    assert (True, LandedState.IN_AIR) in seen  # the leg to the point
    assert (False, LandedState.LANDING) in seen and seen[-1][1] == LandedState.ON_GROUND
    assert all(state != LandedState.LANDING for leg, state in seen if leg)
    # the takeoff (review of 86a00d8): on the ground until lift-off, never on the ground off
    # it before the landing (it said so up to the land detector's 0.3 m), but for the one
    # control period the onboard side takes to read the touchdown switch
    first_up = next(k for k, (up, _) in enumerate(lift_off) if up)
    assert all(state == LandedState.ON_GROUND for _, state in lift_off[:first_up])
    landing = next(k for k, (_, state) in enumerate(lift_off) if state == LandedState.LANDING)
    assert all(state != LandedState.ON_GROUND
               for up, state in lift_off[first_up + 1:landing] if up)
