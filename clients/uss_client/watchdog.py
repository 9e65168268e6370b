"""The safety layer between the network and the robot: clamp every command, stop when none is fresh.

A command is fresh for `deadline` seconds after the frames it was computed from were captured (not after
it arrived: a reply that spent the deadline on a slow link is already stale and is never executed). The
watchdog's own thread is the only caller of the controller, so it keeps stopping the robot while the
network loop is blocked (reconnecting, waiting on a camera, or crashed):

  - no fresh command within the deadline  -> stop ("deadline")
  - the link drops                        -> stop at once ("link down"), not a deadline later
  - `close()` (normal exit, Ctrl-C, any exception in the client) -> stop, then release the controller

All times are time.monotonic() seconds.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from uss_client.controllers import CommandLimits, Controller

log = logging.getLogger("uss_robot")

DEFAULT_DEADLINE_S = 0.3  # seconds a command stays fresh after its frames were captured (uss-robot --deadline)


@dataclass(frozen=True)
class StopEvent:
    at: float  # time.monotonic() when the stop was sent
    reason: str  # "deadline", "link down: ...", "stale reply", "close"
    last_fresh: float | None  # when the last fed command stops (or stopped) being fresh; None: none was fed


class Watchdog:
    """Forwards clamped, fresh commands to `controller` from its own thread; stops the robot otherwise.

    deadline: seconds a command stays valid after its frames were captured (> 0).
    period: how often the thread checks, seconds; defaults to deadline / 10, at most 0.02 s.
    on_stop: called (from the watchdog thread) with each StopEvent, e.g. to log it.
    """

    def __init__(
        self,
        controller: Controller,
        limits: CommandLimits,
        deadline: float = DEFAULT_DEADLINE_S,
        period: float | None = None,
        on_stop: Callable[[StopEvent], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (isinstance(deadline, int | float) and math.isfinite(deadline) and deadline > 0):
            raise ValueError(f"--deadline must be > 0 seconds, got {deadline!r}")
        self.controller = controller
        self.limits = limits
        self.deadline = float(deadline)
        self.period = float(period) if period is not None else min(self.deadline / 10, 0.02)
        self.on_stop = on_stop
        self.clock = clock
        self.stops: list[StopEvent] = []
        self.stale_replies = 0  # commands that arrived already past their deadline
        self._cv = threading.Condition()
        self._pending: tuple[float, float, float] | None = None  # clamped command not yet sent
        self._valid_until = -math.inf  # monotonic seconds
        self._moving = False  # the last thing sent was a nonzero move
        self._stop_reason: str | None = None  # set by link_down()
        self._closing = False
        self._thread: threading.Thread | None = None

    # --- called by the client ----------------------------------------------------------------------
    def start(self) -> Watchdog:
        self._thread = threading.Thread(target=self._run, name="uss-watchdog", daemon=True)
        self._thread.start()
        return self

    def feed(self, vx: float, vy: float, yaw_rate: float, captured: float) -> tuple[float, float, float] | None:
        """Offer a command computed from frames captured at `captured`. Returns the clamped command that will
        be executed, or None when it is already stale (then the robot is stopped instead)."""
        command = self.limits.clamp(vx, vy, yaw_rate)
        with self._cv:
            if self.clock() > captured + self.deadline:
                self.stale_replies += 1
                self._pending = None
                self._stop_reason = self._stop_reason or "stale reply"
                self._cv.notify()
                return None
            self._pending = command
            self._valid_until = captured + self.deadline
            self._cv.notify()  # a stop asked for before (link down) is still sent first: see check()
        return command

    def link_down(self, why: str) -> None:
        """Stop now: the link is gone, so no fresh command can come."""
        with self._cv:
            self._pending = None
            self._stop_reason = f"link down: {why}"
            self._cv.notify()

    def close(self) -> None:
        """Stop the robot and release the controller; safe to call more than once."""
        with self._cv:
            if self._closing:
                return
            self._closing = True
            self._pending = None
            self._cv.notify()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        try:
            self._send_stop("close")
        finally:
            try:
                self.controller.close()
            except Exception:  # noqa: BLE001 - closing must not hide why the client is exiting
                log.exception("controller close failed")

    def __enter__(self) -> Watchdog:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # --- the thread ---------------------------------------------------------------------------------------
    def check(self) -> None:
        """One round of the thread's work: send the pending command, or stop if nothing is fresh.
        The thread calls it every `period`; tests call it directly with a fake clock."""
        with self._cv:
            command, self._pending = self._pending, None
            reason, self._stop_reason = self._stop_reason, None
            valid_until = self._valid_until
        now = self.clock()
        last_fresh = None if math.isinf(valid_until) else valid_until
        if reason is not None:  # link down or a stale reply: stop even if at rest, even if a command came since
            self._send_stop(reason, last_fresh)
        if command is not None and now <= valid_until:
            self._send(command)
        elif self._moving and now > valid_until:
            self._send_stop("deadline", last_fresh)

    def _run(self) -> None:
        while True:
            with self._cv:
                if self._closing:
                    return
                self._cv.wait(timeout=self.period)
                if self._closing:
                    return
            try:
                self.check()
            except Exception:  # noqa: BLE001 - a failing robot call must not end the watchdog
                log.exception("controller call failed; retrying on the next check")

    def _send(self, command: tuple[float, float, float]) -> None:
        if command == (0.0, 0.0, 0.0):
            self.controller.stop()
            self._moving = False
        else:
            self.controller.move(*command)
            self._moving = True

    def _send_stop(self, reason: str, last_fresh: float | None = None) -> None:
        self.controller.stop()
        self._moving = False
        event = StopEvent(self.clock(), reason, last_fresh)
        self.stops.append(event)
        if self.on_stop is not None:
            self.on_stop(event)
