"""RC input: channel calibration, overrides, MANUAL_CONTROL mapping, timeouts, the mode switch."""

import pytest

from cvpp_sitl.autopilot.rc import ChannelCal, RcConfig, RcInput, mode_switch_position

MS = 1_000


def override(*pwm, n=18):
    return tuple(pwm) + (None,) * (n - len(pwm))


def test_angle_and_range_follow_arduPilots_rc_channel():
    cal = ChannelCal(min_pwm=1100, max_pwm=1900, trim_pwm=1500, dead_zone_pwm=20)
    assert cal.angle(1500) == 0.0 and cal.angle(1519) == 0.0  # inside the dead zone
    assert cal.angle(1900) == 1.0 and cal.angle(1100) == -1.0
    assert cal.angle(1700) == pytest.approx((1700 - 1520) / (1900 - 1520))
    assert cal.angle(2100) == 1.0  # clamped to RCn_MAX
    assert ChannelCal(reversed=True).angle(1900) == -1.0
    thr = ChannelCal(dead_zone_pwm=30)
    assert thr.range(1100) == 0.0 and thr.range(1130) == 0.0 and thr.range(1900) == 1.0
    assert thr.range(1515) == pytest.approx((1515 - 1130) / (1900 - 1130))
    assert ChannelCal(reversed=True).range(1100) == 1.0
    with pytest.raises(ValueError, match="MIN < MAX"):
        ChannelCal(min_pwm=1900, max_pwm=1100)
    with pytest.raises(ValueError, match="four different"):
        RcConfig(roll_channel=1, pitch_channel=1)


def test_override_release_ignore_and_timeout():
    rc = RcInput(RcConfig(override_timeout_s=3.0))
    assert rc.sticks(0) is None and not rc.present(0)
    rc.override(override(1500, 1500, 1100, 1500), 0)
    assert rc.present(0) and rc.ever_present
    assert rc.pwm(3, 0) == 1100 and rc.pwm(5, 0) is None
    rc.override(override(None, None, 1900), 500 * MS)  # None leaves channels 1 and 2 alone
    assert rc.pwm(1, 500 * MS) == 1500 and rc.pwm(3, 500 * MS) == 1900
    rc.override(override(0), 600 * MS)  # 0 releases channel 1
    assert rc.pwm(1, 600 * MS) is None
    # RC_FS_TIMEOUT (1 s) without a frame: input no longer present, values still held
    assert not rc.present(1_700 * MS) and rc.pwm(3, 1_700 * MS) == 1900
    # RC_OVERRIDE_TIME (3 s): each channel expires
    assert rc.pwm(2, 3_100 * MS) is None and rc.pwm(3, 3_400 * MS) == 1900
    assert rc.pwm(3, 3_510 * MS) is None
    assert rc.channels_pwm(3_600 * MS) == (0,) * 18


def test_override_time_minus_one_never_expires_and_zero_ignores_overrides():
    rc = RcInput(RcConfig(override_timeout_s=-1.0))
    rc.override(override(1500, 1500, 1500, 1500), 0)
    assert rc.pwm(3, 3_600_000_000) == 1500
    off = RcInput(RcConfig(override_timeout_s=0.0))
    off.override(override(1500, 1500, 1500, 1500), 0)
    assert off.pwm(3, 0) is None and not off.ever_present


def test_manual_control_maps_onto_the_stick_channels_as_arduPilot():
    rc = RcInput()
    rc.manual_control(x=1000, y=-1000, z=0, r=500, now_us=0)  # full forward, full left
    pwm = rc.channels_pwm(0)
    assert pwm[:4] == (1100, 1100, 1100, 1700)  # pitch reversed: forward is a low PWM
    s = rc.sticks(0)
    assert s.forward == 1.0 and s.right == -1.0 and s.throttle == 0.0
    assert s.yaw_right == pytest.approx((1700 - 1520) / 380)
    rc.manual_control(x=0, y=0, z=500, r=0, now_us=10 * MS)
    s = rc.sticks(10 * MS)
    assert s.centred and s.yaw_right == 0.0 and s.throttle == pytest.approx(370 / 770)
    rc.manual_control(x=None, y=None, z=None, r=None, now_us=20 * MS)  # every axis unused
    assert rc.channels_pwm(20 * MS)[:4] == (0, 0, 0, 0) and rc.sticks(20 * MS) is None


def test_the_channel_map_moves_the_sticks():
    rc = RcInput(RcConfig(roll_channel=2, pitch_channel=1))  # RCMAP_ROLL 2, RCMAP_PITCH 1
    rc.override(override(1100, 1900, 1500, 1500), 0)
    s = rc.sticks(0)
    assert s.right == 1.0 and s.forward == 1.0


@pytest.mark.parametrize(("pwm", "position"), [
    (1000, 1), (1230, 1), (1231, 2), (1295, 2), (1425, 3), (1555, 4), (1685, 5), (1749, 5),
    (1750, 6), (2000, 6), (799, None), (2300, None)])
def test_mode_switch_bands(pwm, position):
    # MAVProxy's `switch N` sends 1165, 1295, 1425, 1555, 1685, 1815 for positions 1..6
    assert mode_switch_position(pwm) == position


def test_mode_switch_is_debounced():
    rc = RcInput()
    rc.override(override(0, 0, 0, 0, 1555), 0)
    assert rc.mode_switch(0) is None
    assert rc.mode_switch(190 * MS) is None
    assert rc.mode_switch(200 * MS) == 4
    rc.override(override(None, None, None, None, 1815), 210 * MS)
    assert rc.mode_switch(210 * MS) is None and rc.mode_switch(300 * MS) is None
    assert rc.mode_switch(410 * MS) == 6
    assert RcInput(RcConfig(mode_channel=0)).mode_switch(0) is None
