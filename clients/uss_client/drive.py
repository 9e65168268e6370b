"""The robot's control loop, and the replay of a recorded run.

`drive`: connect, check the model's views against the source, open the session on the first frames with
the operator's prompt (or with none: the server holds the robot still until a target is named on its console),
then once per control period read the newest frames, send them, and hand the reply's
velocity to the watchdog (which clamps it, executes it while fresh and stops the robot otherwise). One step
is in flight at a time; a step that takes longer than the period is followed at once by a fresh frame, never
by the frames that waited meanwhile.

`replay`: send a record's start and steps through a server again, in order, and compare the replies with the
recorded ones. It drives no robot.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uss_client import protocol as P
from uss_client.connection import Opening, SessionClient
from uss_client.jpeg import FrameEncoder
from uss_client.prompting import check_prompt
from uss_client.recording import Recorder
from uss_client.runlog import RunLog
from uss_client.sources import Capture, EndOfStream, FrameSource
from uss_client.watchdog import Watchdog


@dataclass
class DriveLimits:
    rate: float = 10.0  # control steps per second
    steps: int | None = None  # stop after this many steps (after the start), None = until the source ends
    duration: float | None = None  # seconds, None = no limit
    max_errors: int = 5  # consecutive error replies before giving up (the same frames would keep failing)


def check_views(metadata: dict[str, Any], source: FrameSource) -> None:
    views = metadata.get("views")
    if source.views != views:
        raise ValueError(
            f"the server's model takes {views} view(s) per step but --source {source.name} gives {source.views} "
            "(give one --input per view, or serve a model with the source's view count)"
        )


async def drive(
    client: SessionClient,
    source: FrameSource,
    encoder: FrameEncoder,
    watchdog: Watchdog,
    prompt: dict[str, Any] | None,
    runlog: RunLog,
    limits: DriveLimits,
    recorder: Recorder | None = None,
) -> dict[str, Any]:
    loop = asyncio.get_running_loop()

    def capture() -> tuple[Capture, list]:
        shot = source.read()
        return shot, encoder.encode(shot.frames)

    async def read() -> tuple[Capture, list]:
        return capture() if source.same_thread else await loop.run_in_executor(None, capture)

    metadata = client.metadata or await client.connect()
    check_views(metadata, source)
    encoder.match_model(metadata)
    if prompt is None and metadata.get("protocol_version", 1) < 3:
        raise ValueError("the server speaks protocol version < 3: it has no console to name the target on")
    first, wire = await read()
    if prompt is not None:
        check_prompt(prompt, [f.shape[:2] for f in first.frames])
    opening = Opening(prompt, wire, first.timestamp, source.intrinsics, source.poses)
    sent = time.perf_counter()
    reply = await client.open(opening)
    rtt_ms = (time.perf_counter() - sent) * 1000.0
    result = reply["result"]
    told = watchdog.feed(*np.asarray(result[P.R_VELOCITY], np.float64), first.captured)
    kind = f"{reply.get('prompt_type')} prompt" if prompt is not None else "waiting for a target named on the console"
    runlog.event("session", f"opened session {client.session_id} ({kind}, frames as {encoder.description})")
    runlog.step("result", 0, client.session_id, result, rtt_ms, told)
    if recorder is not None:
        secretless = {k: v for k, v in reply.items() if k != P.F_SECRET}  # a record may be shared; the secret not
        record_start(recorder, opening, secretless, told, rtt_ms)

    # What the record last opened from: a re-created session, or a target named on the console (whose notice
    # may come at any moment, between steps too), replays as a session opened afresh.
    recorded_recreated, recorded_opening = client.recreated, client.opening
    period = 1.0 / limits.rate
    began = time.monotonic()
    next_at = began
    steps = errors = 0
    while limits.steps is None or steps < limits.steps:
        if limits.duration is not None and time.monotonic() - began >= limits.duration:
            break
        next_at += period
        delay = next_at - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        else:
            next_at = time.monotonic()  # behind schedule: no burst of catch-up steps
        try:
            shot, wire = await read()
        except EndOfStream as end:
            runlog.event("end", str(end))
            break
        outcome = await client.step(wire, shot.timestamp)
        steps += 1
        told = None
        if outcome.kind == "result":
            errors = 0
            told = watchdog.feed(*np.asarray(outcome.reply[P.R_VELOCITY], np.float64), shot.captured)
        runlog.step(outcome.kind, outcome.seq, client.session_id, outcome.reply, outcome.rtt_ms, told, outcome.note)
        if outcome.kind == "error":
            errors += 1
            if errors >= limits.max_errors:
                code = outcome.reply.get("code")
                raise P.ProtocolError(
                    code if code in P.ERROR_CODES else "internal",
                    f"{errors} steps in a row failed, the last with {outcome.note}",
                )
        if recorder is not None:
            if client.recreated != recorded_recreated or client.opening is not recorded_opening:
                recorded_recreated, recorded_opening = client.recreated, client.opening
                record_start(recorder, recorded_opening)
            recorder.write(
                "step",
                frames=wire,
                timestamp=shot.timestamp,
                seq=outcome.seq,
                outcome=outcome.kind,
                reply=outcome.reply,
                told=told,
                rtt_ms=outcome.rtt_ms,
            )
    await client.close()
    return runlog.summary(
        session=client.session_id,
        reconnects=client.reconnects,
        recreated=client.recreated,
        moves=client.moves,
        watchdog_stops=len(watchdog.stops),
        stale_replies=watchdog.stale_replies,
    )


def record_start(
    recorder: Recorder, opening: Opening, reply: dict | None = None, told: Any = None, rtt_ms: float | None = None
) -> None:
    """A session opened from `opening`: the first one (with its reply), or one the client opened again."""
    recorder.write(
        "start",
        prompt=opening.prompt,
        frames=opening.frames,
        timestamp=opening.timestamp,
        intrinsics=opening.intrinsics,
        poses=opening.poses,
        reply=reply,
        told=told,
        rtt_ms=rtt_ms,
    )


# --- replay ------------------------------------------------------------------------------------------------

COMPARED = (P.R_WAYPOINTS, P.R_PRESENCE, P.R_VELOCITY)


@dataclass
class ReplayReport:
    steps: int = 0
    compared: int = 0
    max_abs_diff: dict[str, float] = field(default_factory=lambda: {k: 0.0 for k in COMPARED})
    mismatched: int = 0  # replies whose difference exceeds the tolerance, or whose type differs
    sessions: int = 0

    def compare(self, got: dict[str, Any] | None, want: dict[str, Any] | None, tolerance: float) -> None:
        if not want or want.get(P.F_TYPE) != P.RESULT:
            return  # dropped or errors were not results then; nothing to reproduce
        self.compared += 1
        if not got or got.get(P.F_TYPE) != P.RESULT:
            self.mismatched += 1
            return
        worst = 0.0
        for key in COMPARED:
            diff = float(np.max(np.abs(np.asarray(got[key], np.float64) - np.asarray(want[key], np.float64))))
            self.max_abs_diff[key] = max(self.max_abs_diff[key], diff)
            worst = max(worst, diff)
        self.mismatched += worst > tolerance


async def replay(
    client_factory, records: Iterable[dict[str, Any]], runlog: RunLog, tolerance: float = 1e-4
) -> ReplayReport:
    """Send a record's sessions through the server `client_factory()` connects to; compare the replies."""
    report = ReplayReport()
    client: SessionClient | None = None
    try:
        for record in records:
            kind = record["record"]
            if kind == "start":
                if client is not None:
                    await client.close()
                client = client_factory()
                opening = Opening(
                    record["prompt"],
                    record["frames"],
                    record["timestamp"],
                    record.get("intrinsics"),
                    record.get("poses"),
                )
                reply = await client.open(opening)
                report.sessions += 1
                recorded = record.get("reply")
                report.compare(reply["result"], recorded and recorded.get("result"), tolerance)
                runlog.step("result", 0, client.session_id, reply["result"])
            elif kind == "step":
                if client is None:
                    raise ValueError("the record has a step before any start record")
                if record.get("outcome") == "recovered":
                    continue  # the link broke under this step: it was not stepped then, so not now either
                outcome = await client.step(record["frames"], record["timestamp"])
                report.steps += 1
                report.compare(outcome.reply, record.get("reply"), tolerance)
                runlog.step(
                    outcome.kind, outcome.seq, client.session_id, outcome.reply, outcome.rtt_ms, note=outcome.note
                )
    finally:
        if client is not None:
            await client.close()
    return report
