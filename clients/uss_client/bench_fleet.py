"""The fleet load of `uss-bench --rate`: K robots, each sending frames at the control rate on its own schedule.

Unlike `bench_load` (each session steps as fast as its replies come), a robot here is open-loop: its camera
gives a frame every 1/rate seconds whether or not the server has answered. One step is in flight per robot, and
frames are latest-frame-wins: a frame that falls due while a reply is outstanding waits in a one-frame slot and
goes out the moment the reply arrives; a newer frame that falls due meanwhile replaces it, and the replaced frame
is a drop. Robot i's schedule starts i/K of a period after robot 0's, so that the fleet does not fire at once.

Frames are attributed to the window by the time they fell due (their capture time): a frame due inside the
window is either sent or dropped, and a sent frame gets a result, a `dropped` notice from the server, an error
or no reply within the reply timeout. A result is a deadline miss when it arrives later than the robot's
watchdog deadline after its frame's capture (the robot would have stopped); a step with no reply is one too.
Round trip is send to reply, on the client's clock.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field

from uss_client.connection import Opening, SessionClient, StepOutcome

REPLY_TIMEOUT_FLOOR_S = 5.0  # a late reply is still measured (as a miss) for at least this long


@dataclass
class RobotStats:
    """One robot's figures over the window (frames counted by when they fell due)."""

    phase_s: float  # offset of its schedule from robot 0's
    due: int = 0  # frames that fell due in the window
    sent: int = 0
    drops: int = 0  # replaced in the slot by a newer frame before they could be sent
    results: int = 0
    server_dropped: int = 0  # `dropped` notices: the server's queue let a newer frame overtake it
    timeouts: int = 0  # no reply within the reply timeout
    failed: int = 0  # error replies, or steps the link took down
    deadline_misses: int = 0  # results later than the deadline after capture, and timeouts
    rtt_ms: list[float] = field(default_factory=list)  # send to reply, results only
    age_ms: list[float] = field(default_factory=list)  # capture to reply, results only
    lag_ms: list[float] = field(default_factory=list)  # how late the client's own timer woke for each frame
    errors: list[str] = field(default_factory=list)


@dataclass
class FleetRun:
    robots: list[RobotStats]
    seconds: float  # the window's length
    rate: float
    deadline: float


class _Schedule:
    """The fleet's shared clock: robot frames fall due from `start`; the window is [opens, closes)."""

    def __init__(self, rate: float, warmup: float, seconds: float) -> None:
        self.period = 1.0 / rate
        self.start = time.monotonic() + 0.05  # a moment for every robot's ticker to be waiting
        self.opens = self.start + warmup
        self.closes = self.opens + seconds

    def in_window(self, due: float) -> bool:
        return self.opens <= due < self.closes


class _Robot:
    """One robot: a ticker that fills the one-frame slot at the control rate, a sender that empties it."""

    def __init__(self, client: SessionClient, frames: list, stats: RobotStats, deadline: float) -> None:
        self.client, self.frames, self.stats, self.deadline = client, frames, stats, deadline
        self.slot: tuple[float, int] | None = None  # (due time, frame index) of the newest unsent frame
        self.filled = asyncio.Event()
        self.finished = False

    async def tick(self, schedule: _Schedule) -> None:
        n = 0
        while True:
            due = schedule.start + self.stats.phase_s + n * schedule.period
            if due >= schedule.closes:
                break
            await asyncio.sleep(max(0.0, due - time.monotonic()))
            woke = time.monotonic()
            if self.slot is not None and schedule.in_window(self.slot[0]):
                self.stats.drops += 1  # the reply is still outstanding: the waiting frame is replaced
            if schedule.in_window(due):
                self.stats.due += 1
                self.stats.lag_ms.append((woke - due) * 1000.0)
            self.slot = (due, n)
            self.filled.set()
            n += 1
        self.finished = True
        self.filled.set()

    async def send(self, schedule: _Schedule) -> None:
        while True:
            if self.slot is None:
                if self.finished:
                    return
                self.filled.clear()  # no await since the check: the ticker cannot have filled the slot meanwhile
                await self.filled.wait()
                continue
            (due, n), self.slot = self.slot, None
            counted = schedule.in_window(due)
            sent = time.monotonic()
            try:
                outcome = await self.client.step(self.frames[n % len(self.frames)], due)
            except Exception as exc:  # noqa: BLE001 - the session is lost (OutageTooLong, ProtocolError): reported
                outcome = StepOutcome("error", note=f"{type(exc).__name__}: {exc}")
            if counted:
                self._account(outcome, due, sent, time.monotonic())

    def _account(self, outcome: StepOutcome, due: float, sent: float, answered: float) -> None:
        s = self.stats
        s.sent += 1
        if outcome.kind == "result":
            s.results += 1
            s.rtt_ms.append((answered - sent) * 1000.0)
            s.age_ms.append((answered - due) * 1000.0)
            s.deadline_misses += answered - due > self.deadline
        elif outcome.kind == "dropped":
            s.server_dropped += 1
        elif outcome.kind == "timeout":
            s.timeouts += 1
            s.deadline_misses += 1
        else:  # "error", or "recovered" after the link went down
            s.failed += 1
            if len(s.errors) < 10:
                s.errors.append(f"{outcome.kind}: {outcome.note}")


def run_fleet(
    url: str,
    token: str | None,
    prompt: dict,
    frames: list,
    robots: int,
    rate: float,
    warmup: float,
    seconds: float,
    deadline: float,
) -> FleetRun:
    """K = `robots` WebSocket sessions at `rate` Hz in one event loop, `seconds` measured after `warmup`."""
    period = 1.0 / rate
    stats = [RobotStats(phase_s=period * i / robots) for i in range(robots)]

    async def main() -> None:
        timeout = max(REPLY_TIMEOUT_FLOOR_S, 10 * deadline)
        clients = [SessionClient(url, token, reply_timeout=timeout, max_outage=5.0) for _ in range(robots)]
        try:
            opened = await asyncio.gather(
                *(c.open(Opening(prompt, frames[0], time.monotonic())) for c in clients), return_exceptions=True
            )
            live = []
            for client, s, got in zip(clients, stats, opened, strict=True):
                if isinstance(got, BaseException):
                    s.errors.append(f"session not opened: {type(got).__name__}: {got}")
                else:
                    live.append(_Robot(client, frames, s, deadline))
            schedule = _Schedule(rate, warmup, seconds)
            await asyncio.gather(*(r.tick(schedule) for r in live), *(r.send(schedule) for r in live))
        finally:
            await asyncio.gather(*(c.close() for c in clients), return_exceptions=True)

    asyncio.run(main())
    return FleetRun(stats, seconds, rate, deadline)
