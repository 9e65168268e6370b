"""One robot's session: its id and secret, and the queue that orders its operations.

Each operation runs after the one before. A step that arrives while an earlier step of the same session
still waits for the worker replaces it (latest frame wins): the older one is answered `dropped` and counted,
so latency does not grow when a client sends faster than inference runs. At most one job per session is
ever in the worker's queue.
"""

from __future__ import annotations

import asyncio
import collections
import functools
import hmac
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from uss_client import protocol as P
from uss_client.protocol import ProtocolError

from uss_serve.inference_worker import InferenceWorker
from uss_serve.metrics import Metrics
from uss_serve.step_parsing import StepRequest
from uss_serve.track_state import TrackState

MAX_QUEUED_OPS = 16  # per session: bounds what one client can park in the server


@dataclass
class _Op:
    kind: str  # "step" or "call"
    future: asyncio.Future
    request: StepRequest | None = None
    fn: Callable[[], Any] | None = None


class Session:
    """One robot's session. Operations run one after another; queued steps coalesce to the newest."""

    def __init__(
        self, worker: InferenceWorker, metrics: Metrics, state: TrackState, replica: str | None = None
    ) -> None:
        self.worker = worker
        self.metrics = metrics
        self.state = state
        # Behind a balancer the id names its replica (up to the first "-"), so every later call can be routed
        # to the process that holds the session's memory.
        self.id = secrets.token_hex(8) if replica is None else f"{replica}-{secrets.token_hex(8)}"
        self.secret = secrets.token_urlsafe(24)
        self.owner: object | None = None  # the WebSocket connection bound to it, if any
        self.over_http = False  # opened by POST /v1/sessions: a draining server waits for it to move (close)
        self.last_active = time.monotonic()
        self.closed = False
        self.created = time.time()  # wall clock, for the console's list
        self.last_error: dict[str, Any] | None = None  # the last error a step of it was answered with
        self._ops: collections.deque[_Op] = collections.deque()
        self._drainer: asyncio.Task | None = None

    def touch(self) -> None:
        self.last_active = time.monotonic()

    def check_secret(self, secret: str) -> bool:
        return hmac.compare_digest(self.secret.encode(), secret.encode())

    @property
    def busy(self) -> bool:
        return bool(self._ops) or (self._drainer is not None and not self._drainer.done())

    @property
    def epoch(self) -> int:
        return self.state.epoch

    async def step(self, request: StepRequest) -> dict[str, Any]:
        """The result of this step, or a `dropped` message if a newer step overtook it in the queue."""
        self.touch()
        loop = asyncio.get_running_loop()
        if self._ops and self._ops[-1].kind == "step":
            self._drop(self._ops.pop(), request)
        op = _Op("step", loop.create_future(), request=request)
        self._enqueue(op)
        return await op.future

    def _drop(self, old: _Op, newer: StepRequest) -> None:
        """Answer a queued step that `newer` overtook with a `dropped` notice, and count it."""
        self.state.dropped += 1
        self.metrics.dropped.inc()
        notice = {
            P.F_TYPE: P.DROPPED,
            P.F_SEQ: old.request.seq,
            P.F_EPOCH: old.request.epoch,
            P.R_DROPPED: self.state.dropped,
            "reason": f"seq {newer.seq} arrived before it was stepped",
        }
        if old.request.request_id is not None:
            notice[P.F_ID] = old.request.request_id
        if not old.future.done():
            old.future.set_result(notice)

    async def call(self, fn: Callable[[TrackState], Any]) -> Any:
        """Run fn(state) on the worker thread, after everything queued before it."""
        self.touch()
        op = _Op("call", asyncio.get_running_loop().create_future(), fn=fn)
        self._enqueue(op)
        return await op.future

    def _enqueue(self, op: _Op) -> None:
        if len(self._ops) >= MAX_QUEUED_OPS:  # steps coalesce; only a flood of control messages gets here
            raise ProtocolError("busy", f"{len(self._ops)} operations of this session are queued; wait for replies")
        self._ops.append(op)
        if self._drainer is None or self._drainer.done():
            self._drainer = asyncio.get_running_loop().create_task(self._drain())

    async def _drain(self) -> None:
        while self._ops:
            op = self._ops.popleft()
            try:
                if self.closed:
                    raise ProtocolError("unknown_session", f"session {self.id} was closed")
                if op.kind == "step":
                    result = await self.worker.submit(state=self.state, request=op.request)
                else:
                    result = await self.worker.submit(fn=functools.partial(op.fn, self.state))
            except asyncio.CancelledError:
                raise
            except BaseException as exc:  # noqa: BLE001 - handed to the waiting request
                if not op.future.done():
                    op.future.set_exception(exc)
                continue
            if not op.future.done():
                op.future.set_result(result)
        self.touch()
