"""End to end: a pymavlink script is the pilot. MANUAL_CONTROL at 10 Hz (as QGroundControl's
virtual joystick sends it) flies STABILIZE, a box healthy and again with propeller 1 stuck
mid-flight; the flight-mode switch on an RC channel (RC_CHANNELS_OVERRIDE) picks FLTMODE1..6.

The script paces itself on the vehicle's clock (LOCAL_POSITION_NED's time_boot_ms, streamed at
20 Hz of simulated time) and sees the vehicle as a pilot does, through that telemetry. The checks
are on the true track (tests/e2e_pilot.py) and on what the vehicle answered.
"""

from __future__ import annotations

import numpy as np
import pytest
from e2e_pilot import BOX, LEG_S, PAUSE_S, TrackProbe, check_box, spin_rad, watch_suspicions
from pymavlink import mavutil
from test_e2e_pymavlink import command, connect

from cvpp_sitl.autopilot.vocabulary import CopterMode
from cvpp_sitl.control.fdi import STATUS_HEALTHY
from cvpp_sitl.testing import sitl, wait_until

pytestmark = pytest.mark.e2e
mav = mavutil.mavlink


class JoystickPilot:
    """MANUAL_CONTROL every 100 ms of the vehicle's time; eyes: LOCAL_POSITION_NED."""

    def __init__(self, gcs) -> None:
        self.gcs = gcs
        self.t_ms = 0
        self.pos = np.zeros(3)  # ENU
        self.vel = np.zeros(3)
        self.texts: list[str] = []
        self.rc_channels = None
        self.acks: dict[int, int] = {}  # the last COMMAND_ACK result of each command
        self._next_ms = 0
        assert command(gcs, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                       mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50_000) == 0

    def _see(self, timeout_s: float = 2.0) -> bool:
        msg = self.gcs.recv_match(type=["LOCAL_POSITION_NED", "STATUSTEXT", "RC_CHANNELS",
                                        "COMMAND_ACK"], blocking=True, timeout=timeout_s)
        if msg is None:
            return False
        if msg.get_type() == "STATUSTEXT":
            self.texts.append(msg.text)
        elif msg.get_type() == "COMMAND_ACK":
            self.acks[msg.command] = msg.result
        elif msg.get_type() == "RC_CHANNELS":
            self.rc_channels = msg
        else:
            self.t_ms = msg.time_boot_ms
            self.pos = np.array([msg.y, msg.x, -msg.z])
            self.vel = np.array([msg.vy, msg.vx, -msg.vz])
        return True

    def fly(self, seconds: float, law) -> None:
        """Send ``law(self) -> (x, y, z, r)`` at 10 Hz for ``seconds`` of simulated time (a law
        returning None sends something else itself)."""
        self._first_sight()
        end_ms = self.t_ms + seconds * 1000
        self._fly_until(law, lambda: self.t_ms >= end_ms)

    def command(self, cmd: int, *params: float, law, timeout_s: float = 10.0) -> int:
        """COMMAND_LONG while the sticks keep flying ``law``, as a pilot holds the sticks while
        pressing a button: retransmitted every simulated second (confirmation 0, 1, ...) until
        its COMMAND_ACK; returns the result. A script that stopped its sticks to wait for an
        answer would let RC_FS_TIMEOUT lapse on a machine that starves its thread."""
        p = list(params) + [0.0] * (7 - len(params))
        self.acks.pop(cmd, None)
        self._first_sight()
        give_up_ms = self.t_ms + timeout_s * 1000
        sent = {"next_ms": self.t_ms, "confirmation": 0}

        def answered() -> bool:
            if cmd in self.acks:
                return True
            assert self.t_ms < give_up_ms, f"no COMMAND_ACK for {cmd} in {timeout_s} s"
            if self.t_ms >= sent["next_ms"]:
                self.gcs.mav.command_long_send(1, 1, cmd, sent["confirmation"], *p)
                sent["confirmation"] += 1
                sent["next_ms"] = self.t_ms + 1000
            return False

        self._fly_until(law, answered)
        return self.acks[cmd]

    def arm(self, law, timeout_s: float = 30.0) -> int:
        """Arm once the pre-arm checks pass (the EKF aligns a couple of simulated seconds after
        boot), retrying every half second while flying ``law``; the last result."""
        self._first_sight()
        give_up_ms = self.t_ms + timeout_s * 1000
        while True:
            result = self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, law=law)
            if result == 0 or self.t_ms >= give_up_ms:
                return result
            self.fly(0.5, law)

    def _first_sight(self) -> None:
        while not self._see() or self.t_ms == 0:
            pass

    def _fly_until(self, law, done) -> None:
        while not done():
            if self.t_ms >= self._next_ms:
                sticks = law(self)
                if sticks is not None:
                    x, y, z, r = (int(v) for v in sticks)
                    self.gcs.mav.manual_control_send(1, x, y, z, r, 0)
                self._next_ms = self.t_ms + 100
            assert self._see(), "telemetry stopped"

    @property
    def now_us(self) -> int:
        return self.t_ms * 1000


def hover_throttle(p: JoystickPilot, z_want: float) -> float:
    """The pilot's throttle (0..1000, 500 = mid stick = hover) holding an altitude."""
    return np.clip(500 + 150 * (z_want - p.pos[2]) - 250 * p.vel[2], 0, 1000)


def stick_for(p: JoystickPilot, v_want_en) -> tuple[float, float]:
    """Pitch and roll sticks (x forward, y right) toward a ground velocity, in the pilot frame
    (forward = East, right = South)."""
    fwd = 400 * (v_want_en[0] - p.vel[0])
    right = 400 * (-v_want_en[1] + p.vel[1])
    return np.clip(fwd, -600, 600), np.clip(right, -600, 600)


def fly_box(p: JoystickPilot, z_want: float) -> list[tuple[str, int, int]]:
    legs = []
    for name, (e, n) in BOX:
        t0 = p.now_us
        p.fly(LEG_S, lambda p, e=e, n=n: (*stick_for(p, (2.0 * e, 2.0 * n)),
                                          hover_throttle(p, z_want), 0))
        legs.append((name, t0, p.now_us))
        p.fly(PAUSE_S, lambda p: (*stick_for(p, (0.0, 0.0)), hover_throttle(p, z_want), 0))
    return legs


def test_manual_control_at_10_hz_flies_stabilize_a_box_healthy_and_with_the_pitch_stuck():
    args = ["--param", "SYS_FAILURE_EN=1", "--param", "DISARM_DELAY=0",
            "--param", "RC_FS_TIMEOUT=10"]
    with sitl(speedup=8, args=args) as vehicle:
        rt = vehicle.runtime
        probe = TrackProbe(rt)
        suspected = watch_suspicions(rt)
        gcs = connect(vehicle)
        p = JoystickPilot(gcs)
        p.fly(1.0, lambda p: (0, 0, 0, 0))  # sticks centred, throttle down
        assert rt.vehicle.commander.mode == CopterMode.STABILIZE
        assert p.arm(lambda p: (0, 0, 0, 0)) == 0  # once the pre-arm checks pass (EKF aligned)
        # 10 s: the pre-flight servo sweep (issue 9) keeps it on the ground for the first 1.7 s
        p.fly(10.0, lambda p: (0, 0, hover_throttle(p, min(4.0, 1.0 + p.pos[2])), 0))
        assert abs(p.pos[2] - 4.0) < 0.5, p.pos
        healthy = fly_box(p, 4.0)
        def hold(p):
            return (*stick_for(p, (0.0, 0.0)), hover_throttle(p, 4.0), 0)
        assert not suspected, p.texts  # the healthy box raised no suspicion
        assert p.command(mav.MAV_CMD_INJECT_FAILURE, 102, 2, 1, 0.18, law=hold) == 0  # c 0.18 rad
        t_fault = p.now_us
        p.fly(3.0, hold)
        faulted = fly_box(p, 4.0)
        p.fly(12.0, lambda p: (*stick_for(p, (0.0, 0.0)),
                               0 if p.pos[2] < 0.1 else hover_throttle(p, p.pos[2] - 1.0), 0))
        assert rt.vehicle.plant.on_ground
        assert p.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, law=lambda p: (0, 0, 0, 0)) == 0
        assert wait_until(lambda: not rt.vehicle.commander.armed, 10)
        summary_h = check_box(probe, healthy)
        summary_f = check_box(probe, faulted)
        spin = spin_rad(probe.between(faulted[0][1], faulted[-1][2]))
        rc = p.rc_channels
    print(f"healthy: {summary_h}\nfaulted: {summary_f}; spun {spin:.1f} rad")
    assert spin > 1.5  # the body spun through the box, the box kept its directions
    assert spin_rad(probe.between(healthy[0][1], healthy[-1][2])) < 0.1
    assert any("Yaw lost (propeller 1 stuck)" in t for t in p.texts), p.texts
    assert rc is not None and rc.chancount >= 4 and 1100 <= rc.chan3_raw <= 1900
    assert t_fault < faulted[0][1]


def test_the_flight_mode_switch_on_channel_5_picks_fltmode_with_and_without_the_fault():
    args = ["--param", "SYS_FAILURE_EN=1", "--param", "DISARM_DELAY=0",
            "--param", "FLTMODE1=0", "--param", "FLTMODE2=2", "--param", "FLTMODE3=5",
            "--param", "FLTMODE4=16", "--param", "FLTMODE5=14", "--param", "FLTMODE6=6"]
    with sitl(speedup=10, args=args) as vehicle:
        rt = vehicle.runtime
        probe = TrackProbe(rt)
        gcs = connect(vehicle)
        p = JoystickPilot(gcs)
        texts = p.texts
        suspected = watch_suspicions(rt)

        def override(pwm, throttle=1500):
            def law(p):
                # RC_CHANNELS_OVERRIDE: sticks centred, throttle, the mode switch on channel 5
                gcs.mav.rc_channels_override_send(1, 1, 1500, 1500, throttle, 1500, pwm,
                                                  0, 0, 0, *([0] * 10))
                return None  # no MANUAL_CONTROL: the override holds every channel
            return law

        def switch(pwm, throttle=1500, seconds=1.0):
            p.fly(seconds, override(pwm, throttle))

        switch(1295)  # position 2: ALT_HOLD
        assert rt.vehicle.commander.mode == CopterMode.ALT_HOLD
        assert p.arm(override(1295)) == 0  # once the pre-arm checks pass (the EKF aligned)
        switch(1295, throttle=1800, seconds=5.0)  # climb in ALT_HOLD
        switch(1425, seconds=1.0)  # position 3: LOITER
        assert rt.vehicle.commander.mode == CopterMode.LOITER
        switch(1685)  # position 5: FLIP, refused with the reason
        assert rt.vehicle.commander.mode == CopterMode.LOITER
        assert any(t.startswith("Mode switch position 5: FLIP:") for t in texts), texts
        # the healthy flight raised no suspicion: the jam goes in mid-flight, whenever
        assert not suspected and rt.vehicle.fdi.out["status"][0] == STATUS_HEALTHY, texts
        assert p.command(mav.MAV_CMD_INJECT_FAILURE, 102, 2, 1, 0.18,
                         law=override(1425)) == 0  # c = 0.18 rad
        switch(1555)  # position 4: POSHOLD, with the pitch stuck
        assert rt.vehicle.commander.mode == CopterMode.POSHOLD
        t0 = p.now_us
        switch(1555, seconds=15.0)
        held = probe.between(t0, p.now_us)
        drift = max(np.linalg.norm(s[:2] - held[0][:2]) for s in held)
        switch(1815, seconds=2.0)  # position 6: RTL
        assert rt.vehicle.commander.mode == CopterMode.RTL
    assert drift < 0.5  # POSHOLD held its position while the body spun
    assert spin_rad(held) > 1.0
    assert "Mode switch position 4: POSHOLD" in texts


def test_a_stick_flight_is_logged_and_resimulates_identically(tmp_path):
    """The pilot's MANUAL_CONTROL is on /mavlink/in, the sticks and the stick modes' lean on
    /pilot; `replay --resimulate` feeds the recorded inputs again and gets the same flight."""
    import json

    from test_replay import run_cli

    from cvpp_sitl.logs import logtools as lt

    log = tmp_path / "sticks.mcap"
    with sitl(speedup=20, log_path=log, args=["--param", "RC_FS_TIMEOUT=10"]) as vehicle:
        gcs = connect(vehicle)
        p = JoystickPilot(gcs)
        assert command(gcs, mav.MAV_CMD_DO_SET_MODE, 1, CopterMode.ALT_HOLD) == 0
        p.fly(0.5, lambda p: (0, 0, 500, 0))
        assert p.arm(lambda p: (0, 0, 500, 0)) == 0  # once the pre-arm checks pass
        p.fly(4.0, lambda p: (0, 0, 900, 0))  # climb
        p.fly(4.0, lambda p: (600, -300, 500, 400))  # forward and left, yawing right
    pilot = lt.open_log(log, ["/pilot"]).arrays("/pilot")
    assert set(pilot["custom_mode"]) == {int(CopterMode.STABILIZE), int(CopterMode.ALT_HOLD)}
    assert pilot["custom_mode"][-1] == CopterMode.ALT_HOLD
    flying = pilot["rc_present"] & (pilot["ref_mode"] == 1)  # lean, altitude held
    assert flying.sum() > 100
    # MANUAL_CONTROL x = 600: PWM 1500 - 0.6 x 400 = 1260, 220 us below the dead zone of 380
    assert max(pilot["sticks"][flying, 1]) == pytest.approx(220 / 380, abs=0.01)
    code, out, err = run_cli("replay", log, "--resimulate", "--json")
    assert code == 0, out + err
    result = json.loads(out)
    assert result["identical"] is True and result["late_inbound_messages"] == 0
