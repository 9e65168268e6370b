"""Sessions and the inference worker: who runs what, in which order, on which thread.

- `InferenceWorker` is the one thread that runs the graphs (and decode/preprocess/postprocess), so the event
  loop keeps answering pings, health checks and other clients while a step runs, and ONNX Runtime's
  intra-op threads (--threads) are the whole CPU budget. With batch_max > 1 it takes the step jobs of
  several sessions that are waiting together and runs the step graph once on their stacked feeds.
- `Session` orders one session's operations: each runs after the one before. A step that arrives while an
  earlier step of the same session still waits for the worker replaces it (latest frame wins): the older
  one is answered `dropped` and counted, so latency does not grow when a client sends faster than inference
  runs. At most one job per session is ever in the worker's queue.
- `SessionManager` holds the sessions (ids, secrets, idle expiry, the max-sessions limit).
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import functools
import hmac
import logging
import re
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from uss_client import protocol as P
from uss_client.protocol import ProtocolError

from uss_serve import __version__
from uss_serve.engine import Engine
from uss_serve.metrics import Metrics
from uss_serve.prompt_encoding import PromptSpec, parse_prompt
from uss_serve.settings import Settings
from uss_serve.stepping import Prepared, StepRequest, TrackState, parse_geometry, parse_step
from uss_serve.tokenizer import MAX_PROMPT_CHARS, ClipTokenizer

log = logging.getLogger("uss_serve")
MAX_QUEUED_OPS = 16  # per session: bounds what one client can park in the server


# --- the worker thread -----------------------------------------------------------------------------------


@dataclass
class _Job:
    fn: Callable[[], Any] | None  # a plain call (start, re-prompt, reset) ...
    state: TrackState | None = None  # ... or a step of this session's state
    request: StepRequest | None = None
    future: asyncio.Future = field(default=None)  # type: ignore[assignment]
    loop: asyncio.AbstractEventLoop = field(default=None)  # type: ignore[assignment]

    def resolve(self, result: Any = None, error: BaseException | None = None) -> None:
        def set_() -> None:
            if self.future.done():  # the waiting request was cancelled (client gone)
                return
            if error is not None:
                self.future.set_exception(error)
            else:
                self.future.set_result(result)

        self.loop.call_soon_threadsafe(set_)


class InferenceWorker:
    def __init__(self, engine: Engine, metrics: Metrics, batch_max: int = 1) -> None:
        self.engine = engine
        self.metrics = metrics
        self.batch_max = batch_max
        self._jobs: collections.deque[_Job] = collections.deque()
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="uss-inference", daemon=True)
        self._thread.start()

    def submit(
        self, fn: Callable[[], Any] | None = None, state: TrackState | None = None, request: StepRequest | None = None
    ) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        job = _Job(fn, state, request, loop.create_future(), loop)
        with self._cv:
            if self._stop:
                raise ProtocolError("not_ready", "the server is shutting down")
            self._jobs.append(job)
            self.metrics.queue_depth.set(len(self._jobs))
            self._cv.notify()
        return job.future

    @property
    def depth(self) -> int:
        return len(self._jobs)

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=30)

    def _take(self) -> list[_Job]:
        """The next job; when it is a step and batching is on, the other waiting steps with it."""
        with self._cv:
            while not self._jobs and not self._stop:
                self._cv.wait()
            if self._stop:
                return []
            first = self._jobs.popleft()
            batch = [first]
            if first.fn is None and self.batch_max > 1:
                rest = collections.deque()
                while self._jobs and len(batch) < self.batch_max:
                    job = self._jobs.popleft()
                    (batch if job.fn is None else rest).append(job)
                self._jobs.extendleft(reversed(rest))  # other jobs keep their places
            self.metrics.queue_depth.set(len(self._jobs))
            return batch

    def _run(self) -> None:
        while True:
            batch = self._take()
            if not batch:
                break
            if batch[0].fn is not None:
                job = batch[0]
                try:
                    job.resolve(job.fn())
                except BaseException as exc:  # noqa: BLE001 - every failure goes back to its request
                    job.resolve(error=exc)
            else:
                self._run_steps(batch)
        with self._cv:  # answer what is left so no request waits forever
            for job in self._jobs:
                job.resolve(error=ProtocolError("not_ready", "the server is shutting down"))
            self._jobs.clear()

    def _run_steps(self, batch: list[_Job]) -> None:
        prepared: list[tuple[_Job, Prepared]] = []
        for job in batch:
            try:
                prepared.append((job, job.state.prepare(job.request)))
            except BaseException as exc:  # noqa: BLE001
                job.resolve(error=exc)
        if not prepared:
            return
        try:
            t0 = time.perf_counter()
            if len(prepared) == 1:
                outputs = [self.engine.step(prepared[0][1].feeds)]
            else:
                names = prepared[0][1].feeds.keys()
                stacked = {n: np.concatenate([p.feeds[n] for _, p in prepared], axis=0) for n in names}
                out = self.engine.step(stacked)
                outputs = [{k: v[i : i + 1] for k, v in out.items()} for i in range(len(prepared))]
            inference_s = time.perf_counter() - t0
            self.metrics.batch_size.observe(len(prepared))
        except BaseException as exc:  # noqa: BLE001
            for job, _ in prepared:
                job.resolve(error=exc)
            return
        for (job, prep), out in zip(prepared, outputs, strict=True):
            try:
                job.resolve(job.state.finish(prep, out, inference_s))
            except BaseException as exc:  # noqa: BLE001
                job.resolve(error=exc)


# --- sessions ----------------------------------------------------------------------------------------------


@dataclass
class _Op:
    kind: str  # "step" or "call"
    future: asyncio.Future
    request: StepRequest | None = None
    fn: Callable[[], Any] | None = None


class Session:
    """One robot's session. Operations run one after another; queued steps coalesce to the newest."""

    def __init__(self, manager: SessionManager, state: TrackState) -> None:
        self.manager = manager
        self.state = state
        self.id = secrets.token_hex(8)
        self.secret = secrets.token_urlsafe(24)
        self.owner: object | None = None  # the WebSocket connection bound to it, if any
        self.last_active = time.monotonic()
        self.closed = False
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
            old = self._ops.pop()
            self.state.dropped += 1
            self.manager.metrics.dropped.inc()
            notice = {
                P.F_TYPE: P.DROPPED,
                P.F_SEQ: old.request.seq,
                P.F_EPOCH: old.request.epoch,
                P.R_DROPPED: self.state.dropped,
                "reason": f"seq {request.seq} arrived before it was stepped",
            }
            if old.request.request_id is not None:
                notice[P.F_ID] = old.request.request_id
            if not old.future.done():
                old.future.set_result(notice)
        op = _Op("step", loop.create_future(), request=request)
        self._enqueue(op)
        return await op.future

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
        worker = self.manager.worker
        while self._ops:
            op = self._ops.popleft()
            try:
                if self.closed:
                    raise ProtocolError("unknown_session", f"session {self.id} was closed")
                if op.kind == "step":
                    result = await worker.submit(state=self.state, request=op.request)
                else:
                    result = await worker.submit(fn=functools.partial(op.fn, self.state))
            except asyncio.CancelledError:
                raise
            except BaseException as exc:  # noqa: BLE001 - handed to the waiting request
                if not op.future.done():
                    op.future.set_exception(exc)
                continue
            if not op.future.done():
                op.future.set_result(result)
        self.touch()


class SessionManager:
    def __init__(self, engine: Engine, settings: Settings, metrics: Metrics) -> None:
        self.engine = engine
        self.settings = settings
        self.metrics = metrics
        self.worker = InferenceWorker(engine, metrics, settings.batch_max)
        self.tokenizer = ClipTokenizer(context_length=engine.config.text.context_length)
        self._sessions: dict[str, Session] = {}
        self._expired: collections.OrderedDict[str, float] = collections.OrderedDict()  # id -> when
        self._reaper: asyncio.Task | None = None
        self.ready = False  # set once the engine is warmed up (app lifespan)

    # --- lifecycle -------------------------------------------------------------------------------------
    def start_reaper(self) -> None:
        self._reaper = asyncio.get_running_loop().create_task(self._reap_forever())

    async def shutdown(self) -> None:
        if self._reaper is not None:
            self._reaper.cancel()
        await asyncio.get_running_loop().run_in_executor(None, self.worker.stop)

    async def _reap_forever(self) -> None:
        period = min(1.0, self.settings.session_idle_timeout / 4)
        while True:
            await asyncio.sleep(period)
            self.expire_idle()

    def expire_idle(self) -> None:
        now = time.monotonic()
        for session in list(self._sessions.values()):
            if not session.busy and now - session.last_active > self.settings.session_idle_timeout:
                log.info("session %s expired after %.0f s idle", session.id, now - session.last_active)
                self._remove(session, expired=True)

    # --- sessions ----------------------------------------------------------------------------------------
    @property
    def count(self) -> int:
        return len(self._sessions)

    async def open(
        self,
        spec: PromptSpec,
        request: StepRequest,
        intrinsics: np.ndarray | None,
        poses: np.ndarray | None,
        bind: Callable[[Session], None] | None = None,
    ) -> tuple[Session, dict]:
        """Create a session and run its first step; on failure nothing is left behind."""
        if len(self._sessions) >= self.settings.max_sessions:
            raise ProtocolError(
                "too_many_sessions",
                f"the server holds its maximum of {self.settings.max_sessions} sessions; close one first",
            )
        session = Session(self, TrackState(self.engine, self.settings.velocity, self.settings.command_feed))
        self._sessions[session.id] = session
        self.metrics.sessions.set(len(self._sessions))
        if bind is not None:
            bind(session)
        try:
            result = await session.call(lambda st: st.open(spec, request, intrinsics, poses, new_epoch=False))
        except BaseException:
            self._remove(session)
            raise
        self.metrics.sessions_created.inc()
        return session, result

    def get(self, session_id: Any, secret: Any) -> Session:
        """The session with this id whose secret matches; the same error for both misses (no probing)."""
        if not isinstance(session_id, str) or not isinstance(secret, str):
            raise ProtocolError("bad_field", "session_id and secret must be strings (from the start reply)")
        session = self._sessions.get(session_id)
        if session is None or not session.check_secret(secret):
            if session_id in self._expired and session is None:
                raise ProtocolError(
                    "session_expired",
                    f"session {session_id[:32]} ended after {self.settings.session_idle_timeout:g} s without messages",
                )
            raise ProtocolError("unknown_session", f"no session {session_id[:32]!r} with that secret")
        session.touch()
        return session

    def close(self, session: Session) -> None:
        self._remove(session)

    def _remove(self, session: Session, expired: bool = False) -> None:
        session.closed = True
        if self._sessions.pop(session.id, None) is None:
            return
        if expired:
            self._expired[session.id] = time.monotonic()
            while len(self._expired) > 4096:
                self._expired.popitem(last=False)
            self.metrics.sessions_expired.inc()
        self.metrics.sessions.set(len(self._sessions))

    # --- the protocol's operations, shared by the WebSocket and HTTP transports -------------------------
    def _parse_opening(self, msg: dict[str, Any], received: float) -> tuple[PromptSpec, StepRequest]:
        cfg = self.engine.config
        spec = parse_prompt(
            P.require(msg, P.F_PROMPT, dict, where=msg.get(P.F_TYPE, "message")),
            cfg.views,
            self.tokenizer,
            cfg.max_text_nouns,
        )
        return spec, parse_step(msg, cfg.views, received, opening=True)

    async def start(
        self, msg: dict[str, Any], received: float, bind: Callable[[Session], None] | None = None
    ) -> tuple[Session, dict[str, Any]]:
        """start -> session: id, secret, epoch and the first step's result."""
        spec, request = self._parse_opening(msg, received)
        intrinsics, poses = parse_geometry(msg, self.engine.config.views)
        session, result = await self.open(spec, request, intrinsics, poses, bind)
        self._observe(result)
        reply = {
            P.F_TYPE: P.SESSION,
            P.F_SESSION_ID: session.id,
            P.F_SECRET: session.secret,
            P.F_EPOCH: session.epoch,
            "prompt_type": spec.kind,
            "result": result,
        }
        return session, _echo(reply, msg)

    async def step(self, session: Session, msg: dict[str, Any], received: float) -> dict[str, Any]:
        """step -> result (or dropped)."""
        return self._observe(await session.step(parse_step(msg, self.engine.config.views, received)))

    async def reprompt(self, session: Session, msg: dict[str, Any], received: float) -> dict[str, Any]:
        """prompt -> prompted: the new epoch and the first step's result on the prompt's frames."""
        spec, request = self._parse_opening(msg, received)
        result = self._observe(await session.call(lambda st: st.open(spec, request, new_epoch=True)))
        return _echo({P.F_TYPE: P.PROMPTED, P.F_EPOCH: session.epoch, "prompt_type": spec.kind, "result": result}, msg)

    async def reset(self, session: Session, msg: dict[str, Any]) -> dict[str, Any]:
        epoch = await session.call(lambda st: st.reset())
        return _echo({P.F_TYPE: P.RESET_DONE, P.F_EPOCH: epoch}, msg)

    def _observe(self, result: dict[str, Any]) -> dict[str, Any]:
        if result.get(P.F_TYPE) == P.RESULT:
            self.metrics.observe_timing(result[P.R_TIMING])
            if result[P.R_FALLBACK]:
                self.metrics.fallbacks.inc()
        return result

    def metadata(self) -> dict[str, Any]:
        """What a client needs to know before it sends anything (first WS message; GET /v1/model)."""
        eng, cfg, st = self.engine, self.engine.config, self.settings
        return {
            P.F_TYPE: P.METADATA,
            "protocol_version": P.PROTOCOL_VERSION,
            "server_version": __version__,
            "model": {
                "file": eng.path.name,
                "config": cfg.name,
                "untrained": eng.untrained,
                "provenance": _public(eng.provenance),
                "tokenizer": eng.metadata["tokenizer"],
            },
            "views": cfg.views,
            "input_size": [cfg.image_size, cfg.image_size],
            "num_waypoints": cfg.num_waypoints,
            "waypoint_dt": cfg.waypoint_dt,
            "memory_length": cfg.memory_length,
            "prompt_types": list(eng.metadata.get("prompt_types", P.PROMPT_TYPES)),
            "frame_formats": ["rgb8", "jpeg"],
            "limits": {
                "max_payload_bytes": st.max_payload_bytes,
                "max_sessions": st.max_sessions,
                "session_idle_timeout_s": st.session_idle_timeout,
                "max_text_chars": MAX_PROMPT_CHARS,
                "max_text_tokens": cfg.text.context_length - 2,
                "velocity": dataclasses.asdict(st.velocity),
            },
            "device": eng.device,
            "batch_max": st.batch_max,
            "auth": st.token is not None,
        }


_ABSOLUTE_PATH = re.compile(r"^(?:/|~|[A-Za-z]:[\\/])")


def _public(provenance: dict[str, Any]) -> dict[str, Any]:
    """Provenance for clients: file names only, never the exporting or training machine's paths. Top-level
    strings are file fields (cut to their last component); deeper down (the training recipe, the evaluation
    notes) only absolute paths are cut, so that prose such as "SR/TR/CR" passes unchanged."""
    return {k: _file_name(v) if isinstance(v, str) else _strip_paths(v) for k, v in provenance.items()}


def _strip_paths(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _strip_paths(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_strip_paths(v) for v in value]
    if isinstance(value, str) and _ABSOLUTE_PATH.match(value):
        return _file_name(value)
    return value


def _file_name(path: str) -> str:
    return re.split(r"[\\/]", path)[-1]


def _echo(reply: dict[str, Any], msg: dict[str, Any]) -> dict[str, Any]:
    if msg.get(P.F_ID) is not None:
        reply[P.F_ID] = msg[P.F_ID]
    return reply
