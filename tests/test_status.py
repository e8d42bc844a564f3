"""The terminal of `cvpp-sitl run`: the live status line and the STATUSTEXT lines."""

from cvpp_sitl.autopilot import commands as lc
from cvpp_sitl.autopilot.vocabulary import CopterMode, Severity
from cvpp_sitl.model.params import FaultSpec
from cvpp_sitl.sim.runtime import RunConfig, Runtime
from cvpp_sitl.sim.status import StatusLine, format_text


def test_status_line_shows_time_factor_mode_altitude_fault_r_and_clients():
    clock = [0.0]
    # the paper's state sensors: ready to arm at once (the avionics EKF aligns in 1.3 s)
    # and the paper's fault knowledge (FDI_MODE 1, oracle): no pre-flight servo sweep before
    # take-off, and the fault set below is the law in force at once, as the line shows it
    rt = Runtime(RunConfig(speedup=0.0, params={"DISARM_DELAY": 0, "SIM_SENSORS": 1,
                                                "FDI_MODE": 1}),
                 clock=lambda: clock[0])
    line = StatusLine(interval_s=1.0, clock=lambda: clock[0])
    origin = lc.Origin(0, 255, 190)
    rt.vehicle.handle(lc.SetMode(CopterMode.GUIDED, origin=origin))
    rt.vehicle.handle(lc.Arm(origin=origin))
    rt.vehicle.handle(lc.Takeoff(3.0, origin=origin))
    assert line.sample(rt) is None  # the first sample starts the window
    rt.endpoint.gcs_heartbeats[(0, 255, 190)] = 0
    while rt.vehicle.now_us < 5_000_000:
        rt.step()
    clock[0] = 0.5
    assert line.sample(rt) is None  # not a second yet
    clock[0] = 1.0
    rt.endpoint.gcs_heartbeats[(0, 255, 190)] = rt.vehicle.now_us
    text = line.sample(rt)
    assert text.startswith("t     5.0 s  x  5.0  GUIDED armed  alt    3.0 m")
    assert "fault none" in text and "r* +0.00" in text and text.endswith("clients 1")
    assert "fdi off" in text  # FDI_MODE 1: the fault is given, no detector runs
    rt.vehicle.set_fault(FaultSpec(1, 0.18))
    assert "fault P1 stuck 0.180 rad (fault law)" in StatusLine.describe(rt, 1.0)


def test_statustext_lines_and_listeners():
    assert format_text(12_345_000, Severity.WARNING, "x") == "[   12.345 s] WARNING   x"
    rt = Runtime(RunConfig(speedup=0.0))
    heard = []
    rt.text_listeners.append(lambda now_us, sev, text: heard.append((sev, text)))
    rt.endpoint.statustext(Severity.CRITICAL, "y" * 80)  # chunked on the wire, whole here
    assert heard == [(Severity.CRITICAL, "y" * 80)]


def test_status_line_shows_the_detectors_state():
    """Issue 13 asks for the detector's state on the line; it was missing after issue 9 landed."""
    rt = Runtime(RunConfig(speedup=0.0, params={"SIM_SENSORS": 1}), clock=lambda: 0.0)
    assert "fdi healthy" in StatusLine.describe(rt, 1.0)  # detect, the default
