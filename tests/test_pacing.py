"""Pacer: absolute deadlines, overruns and re-anchoring, on a fake clock (no wall time)."""

import pytest

from cvpp_sitl.sim.pacing import Pacer


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += dt


def test_deadlines_are_absolute_and_scale_with_speedup():
    clock = FakeClock()
    p = Pacer(speedup=20.0, clock=clock)
    p.start(0)
    assert p.deadline(1_000_000) == pytest.approx(100.05)
    p.wait(1_000_000, clock.sleep)
    assert clock.t == pytest.approx(100.05)
    clock.t += 0.001  # a slow step: the next deadline does not move
    p.wait(2_000_000, clock.sleep)
    assert clock.t == pytest.approx(100.10)
    assert p.stats.overruns == 0


def test_late_steps_count_as_overruns_and_long_stalls_reanchor():
    clock = FakeClock()
    p = Pacer(speedup=1.0, clock=clock)
    p.start(0)
    clock.t += 0.020  # 20 ms late for sim time 1 ms
    p.wait(1_000, clock.sleep)
    assert p.stats.overruns == 1 and p.stats.reanchors == 0
    clock.t += 2.0  # a 2 s stall
    p.wait(2_000, clock.sleep)
    assert p.stats.reanchors == 1
    p.wait(3_000, clock.sleep)  # the schedule restarts from the stall
    assert clock.t == pytest.approx(102.020 + 0.001)


def test_waiter_may_return_early_and_is_called_again():
    clock = FakeClock()
    calls = []

    def waiter(timeout):
        calls.append(timeout)
        clock.t += min(timeout, 0.004)  # a datagram arrives every 4 ms

    p = Pacer(speedup=1.0, clock=clock)
    p.start(0)
    p.wait(10_000, waiter)
    assert clock.t == pytest.approx(100.010)
    assert len(calls) == 3


def test_speedup_zero_never_waits_and_bad_speedup_is_refused():
    p = Pacer(speedup=0.0, clock=FakeClock())
    p.wait(10**12, lambda t: pytest.fail("must not wait"))
    with pytest.raises(ValueError, match="speedup"):
        Pacer(speedup=-1.0)
    with pytest.raises(ValueError, match="speedup"):
        Pacer(speedup=float("nan"))


def test_a_far_deadline_is_waited_in_short_slices_and_stop_ends_it():
    # PARAM_SET SIM_SPEEDUP=1e-30 once crashed the loop: the waiter (select) got a timeout of
    # 1e24 s (OverflowError); 1e-6 froze it for an hour with no heartbeat or Ctrl-C.
    from cvpp_sitl.sim.pacing import MAX_WAIT_S

    clock = FakeClock()
    p = Pacer(speedup=1e-30, clock=clock)
    p.start(0)
    asked = []

    def waiter(timeout_s):
        asked.append(timeout_s)
        clock.t += timeout_s

    p.wait(4000, waiter, stop=lambda: len(asked) >= 5)
    assert len(asked) == 5
    assert all(0.0 < t <= MAX_WAIT_S for t in asked)
