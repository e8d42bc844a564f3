"""End to end: MAVProxy's ``rc`` command is the pilot's radio. Boxes in ALT_HOLD and LOITER,
healthy and again after ``long INJECT_FAILURE`` stuck propeller 1 mid-flight, then down with the
throttle and disarmed by the vehicle.

MAVProxy (headless, through its stdin: tests/mavproxy_driver.py) sends RC_CHANNELS_OVERRIDE at
``rc set override_hz 50`` of wall time. The test types ``rc N PWM`` lines at fixed steps of the
vehicle's simulated time, as a pilot moving sticks: in LOITER the stick is the wanted speed, in
ALT_HOLD a lean, so the pilot watches the vehicle's speed (the true state, as one watches the
vehicle) and closes the loop. At speedup 4 MAVProxy's frames are 0.08 s of simulated time apart
when the machine keeps up; RC_FS_TIMEOUT=10 (its maximum) lets MAVProxy stall 2.5 s of wall time
on a loaded machine before the radio failsafe trips (docs/modes.md: timeouts at a speedup; at
speedup 8 and RC_FS_TIMEOUT=5 a CI run once lost a box). Every STATUSTEXT the vehicle sent is
printed, so a failed run says what the vehicle did.
"""

from __future__ import annotations

import numpy as np
import pytest
from e2e_pilot import BOX, LEG_S, PAUSE_S, TrackProbe, check_box, spin_rad, watch_suspicions
from mavproxy_driver import MavProxy, find_mavproxy

from cvpp_sitl.autopilot.vocabulary import CopterMode
from cvpp_sitl.control.fdi import STATUS_HEALTHY
from cvpp_sitl.testing import sitl, wait_until

pytestmark = pytest.mark.e2e
MAVPROXY = find_mavproxy()
STEP_US = 250_000  # the pilot moves the sticks every 0.25 s of simulated time
WALL_S = 60.0


def pwm_of(stick: float, *, reverse: bool = False) -> int:
    """PWM of a stick deflection -1..1 on a channel with RCn_MIN/TRIM/MAX 1100/1500/1900 and a
    20 us dead zone (the defaults); ``reverse`` for the pitch channel (forward = low PWM)."""
    s = float(np.clip(-stick if reverse else stick, -1.0, 1.0))
    if s == 0.0:
        return 1500
    return round(1520 + 380 * s) if s > 0 else round(1480 + 380 * s)


class RcPilot:
    def __init__(self, mp: MavProxy, rt, probe: TrackProbe) -> None:
        self.mp, self.rt, self.probe = mp, rt, probe
        self.sent: dict[int, int] = {}

    @property
    def now_us(self) -> int:
        return self.rt.vehicle.now_us

    def rc(self, channel: int, pwm: int) -> None:
        if self.sent.get(channel) != pwm:
            self.mp.send(f"rc {channel} {pwm}")
            self.sent[channel] = pwm

    def fly(self, seconds: float, law) -> None:
        """Every STEP_US of simulated time: ``law(state) -> {channel: pwm}``."""
        end = self.now_us + round(seconds * 1e6)
        t = self.now_us
        while t < end:
            assert wait_until(lambda t=t: self.now_us >= t, WALL_S), "simulation stalled"
            for ch, pwm in law(self.probe.latest()[1]).items():
                self.rc(ch, pwm)
            t += STEP_US


def loiter_leg(e: float, n: float):
    # forward = East, right = South; full stick = 3 m/s: 2 m/s is 2/3 of the stick
    return lambda s: {2: pwm_of(2.0 / 3.0 * e, reverse=True), 1: pwm_of(-2.0 / 3.0 * n),
                      3: 1500}


def althold_leg(e: float, n: float):
    # a lean stick: the pilot steers the speed he sees toward 2 m/s along the leg
    def law(s):
        return {2: pwm_of(0.25 * (2.0 * e - s[3]), reverse=True),
                1: pwm_of(0.25 * (-2.0 * n + s[4])), 3: 1500}
    return law


def fly_box(pilot: RcPilot, leg) -> list[tuple[str, int, int]]:
    legs = []
    for name, (e, n) in BOX:
        t0 = pilot.now_us
        pilot.fly(LEG_S, leg(e, n))
        legs.append((name, t0, pilot.now_us))
        pilot.fly(PAUSE_S, leg(0.0, 0.0))
    return legs


def _ack(mp: MavProxy, line: str, name: str) -> None:
    start = len(mp.snapshot())
    mp.send(line)
    m = mp.wait_for(rf"Got COMMAND_ACK: {name}: (\w+)", 20.0, start=start)
    assert m.group(1) == "ACCEPTED", f"{line!r}: {m.group(0)}\n{mp.tail()}"


@pytest.mark.skipif(MAVPROXY is None, reason="mavproxy.py (a test dependency) is not installed")
def test_mavproxy_rc_overrides_fly_boxes_in_alt_hold_and_loiter_with_the_pitch_stuck(tmp_path):
    args = ["--param", "SYS_FAILURE_EN=1", "--param", "RC_FS_TIMEOUT=10",
            "--param", "DISARM_DELAY=5"]
    with sitl(speedup=4, args=args) as vehicle:
        rt = vehicle.runtime
        probe = TrackProbe(rt)
        texts: list[str] = []
        rt.text_listeners.append(lambda now_us, severity, text: texts.append(
            f"{now_us / 1e6:8.2f} s {text}"))
        suspected = watch_suspicions(rt)
        with MavProxy.start(vehicle.connection, tmp_path / "mavproxy") as mp:
            mp.wait_for(r"Received \d+ parameters", 60.0)
            mp.send("rc set override_hz 50")
            pilot = RcPilot(mp, rt, probe)
            for ch, pwm in ((1, 1500), (2, 1500), (3, 1100), (4, 1500)):
                pilot.rc(ch, pwm)
            _ack(mp, "mode ALT_HOLD", "DO_SET_MODE")
            _ack(mp, "arm throttle", "COMPONENT_ARM_DISARM")
            # climb to 4 m: throttle toward the altitude, easing off as it nears (a pilot's
            # hand, which a machine that delays the frames does not throw past the band)
            pilot.fly(30.0, lambda s: {3: int(np.clip(1500 + 150 * (4.0 - s[2]), 1500, 1800))})
            assert 3.3 < probe.latest()[1][2] < 4.5, texts
            alt_hold = fly_box(pilot, althold_leg)
            _ack(mp, "mode LOITER", "DO_SET_MODE")
            loiter = fly_box(pilot, loiter_leg)
            # the healthy boxes raised no suspicion: the jam goes in mid-flight, whenever
            assert not suspected and rt.vehicle.fdi.out["status"][0] == STATUS_HEALTHY, texts
            _ack(mp, "long INJECT_FAILURE 102 2 1 0.18", "INJECT_FAILURE")
            t_fault = pilot.now_us
            pilot.fly(3.0, loiter_leg(0.0, 0.0))
            loiter_f = fly_box(pilot, loiter_leg)
            _ack(mp, "mode ALT_HOLD", "DO_SET_MODE")
            alt_hold_f = fly_box(pilot, althold_leg)
            # down with the throttle; on the ground, throttle to the bottom: disarmed after
            # DISARM_DELAY, as ArduCopter
            pilot.fly(40.0, lambda s: {3: 1100 if s[2] < 0.05 else 1250, 1: 1500, 2: 1500})
            assert wait_until(lambda: not rt.vehicle.commander.armed, WALL_S)
            mp.wait_for(r"DISARMED", 20.0)
            output = "\n".join(mp.snapshot())
        print("\n".join(texts))
        assert rt.vehicle.commander.mode == CopterMode.ALT_HOLD
        summaries = {name: check_box(probe, legs) for name, legs in (
            ("ALT_HOLD", alt_hold), ("LOITER", loiter), ("LOITER stuck", loiter_f),
            ("ALT_HOLD stuck", alt_hold_f))}
        spins = {name: spin_rad(probe.between(legs[0][1], legs[-1][2])) for name, legs in (
            ("healthy", alt_hold + loiter), ("stuck", loiter_f + alt_hold_f))}
    for name, text in summaries.items():
        print(f"{name}: {text}")
    print(f"heading turned: {spins}")
    assert spins["healthy"] < 0.1 and spins["stuck"] > 2.0
    assert t_fault < loiter_f[0][1]
    assert "Yaw lost (propeller 1 stuck)" in output
    assert "Disarming: landed" in output
    assert "Radio failsafe" not in output
    assert "Traceback" not in output
