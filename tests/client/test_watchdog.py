"""uss-robot's watchdog (on a fake clock and on its own thread) and the command limits, without a server."""

import pytest
from uss_client.controllers import CommandLimits, LogController
from uss_client.watchdog import Watchdog


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _watchdog(deadline=0.3):
    clock, controller = FakeClock(), LogController(echo=False)
    return Watchdog(controller, CommandLimits(), deadline, clock=clock), controller, clock


def test_watchdog_executes_fresh_commands_and_stops_exactly_after_the_deadline():
    dog, ctl, clock = _watchdog(deadline=0.3)
    assert dog.feed(0.5, 0.1, 0.2, captured=clock.now) == (0.5, 0.1, 0.2)
    dog.check()
    assert [c[1:] for c in ctl.history] == [(0.5, 0.1, 0.2)]
    clock.now += 0.3  # exactly at the deadline: still valid
    dog.check()
    assert len(ctl.history) == 1 and not dog.stops
    clock.now += 1e-6  # past it: stop, once
    dog.check()
    dog.check()
    assert ctl.history[-1][1:] == (0.0, 0.0, 0.0) and len(ctl.history) == 2
    assert [s.reason for s in dog.stops] == ["deadline"]
    assert dog.stops[0].last_fresh == pytest.approx(100.3)


def test_watchdog_freshness_counts_from_capture_not_arrival():
    dog, ctl, clock = _watchdog(deadline=0.3)
    assert dog.feed(0.5, 0.0, 0.0, captured=clock.now - 0.31) is None  # spent its deadline on the link
    dog.check()
    assert dog.stale_replies == 1 and ctl.history[-1][1:] == (0.0, 0.0, 0.0)
    assert dog.stops[-1].reason == "stale reply"


def test_watchdog_stops_at_once_when_the_link_drops_and_on_close():
    dog, ctl, clock = _watchdog(deadline=0.3)
    dog.feed(0.4, 0.0, 0.0, captured=clock.now)
    dog.check()
    clock.now += 0.05  # well inside the deadline
    dog.link_down("connection reset")
    dog.check()
    assert ctl.history[-1][1:] == (0.0, 0.0, 0.0)
    assert dog.stops[-1].reason == "link down: connection reset"
    # a fresh command that arrives before the thread ran does not cancel the stop: stop, then move
    dog.link_down("reset again")
    dog.feed(0.2, 0.0, 0.0, captured=clock.now)
    dog.check()
    assert [c[1:] for c in ctl.history][-2:] == [(0.0, 0.0, 0.0), (0.2, 0.0, 0.0)]
    assert dog.stops[-1].reason == "link down: reset again"
    dog.close()
    assert dog.stops[-1].reason == "close" and ctl.history[-1][1:] == (0.0, 0.0, 0.0)
    dog.close()  # idempotent
    assert dog.stops[-1].reason == "close" and len(dog.stops) == 3


def test_watchdog_thread_stops_a_robot_whose_commands_stop_coming():
    ctl = LogController(echo=False)
    with Watchdog(ctl, CommandLimits(), deadline=0.05) as dog:
        import time

        dog.feed(0.3, 0.0, 0.0, captured=time.monotonic())
        deadline = time.monotonic() + 5
        while not dog.stops and time.monotonic() < deadline:
            time.sleep(0.01)
        assert dog.stops and dog.stops[0].reason == "deadline"
        assert dog.stops[0].at >= dog.stops[0].last_fresh  # never before the command expired
    assert [c[1:] for c in ctl.history][0] == (0.3, 0.0, 0.0)
    assert ctl.history[-1][1:] == (0.0, 0.0, 0.0)


def test_commands_are_clamped_per_axis_and_non_finite_values_become_zero():
    lim = CommandLimits(max_forward=0.8, max_backward=0.2, max_lateral=0.4, max_yaw_rate=1.0)
    assert lim.clamp(2.0, -1.0, 3.0) == (0.8, -0.4, 1.0)
    assert lim.clamp(-1.0, 1.0, -3.0) == (-0.2, 0.4, -1.0)
    assert lim.clamp(float("nan"), float("inf"), 0.5) == (0.0, 0.0, 0.5)
    with pytest.raises(ValueError, match="--max-lateral must be a finite number >= 0, got -1"):
        CommandLimits(max_lateral=-1)
    with pytest.raises(ValueError, match="--deadline must be > 0 seconds"):
        Watchdog(LogController(), lim, deadline=0)
