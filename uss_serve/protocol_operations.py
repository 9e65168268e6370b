"""The protocol's operations, shared by the WebSocket and HTTP transports: message in, reply out.

start, step, prompt (re-prompt) and reset parse their message on the event loop (cheap; a malformed message
never reaches the worker), run on the session's queue, and build the reply of docs/PROTOCOL.md. Step timings
and fallbacks are counted in the metrics here, once, whichever transport carried the message. Closing and
resuming need no model work; the transports do them on `sessions` directly.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from uss_client import protocol as P
from uss_client.protocol import ProtocolError

from uss_serve.engine import Engine
from uss_serve.metrics import Metrics
from uss_serve.model_metadata import metadata_message
from uss_serve.prompt_encoding import PromptSpec, parse_prompt
from uss_serve.session import Session
from uss_serve.session_manager import SessionManager
from uss_serve.settings import Settings
from uss_serve.step_parsing import StepRequest, parse_geometry, parse_step
from uss_serve.tokenizer import ClipTokenizer


def echo_id(reply: dict[str, Any], msg: dict[str, Any]) -> dict[str, Any]:
    """The reply, carrying the request's `id` when it had one (clients match replies to requests by it)."""
    if msg.get(P.F_ID) is not None:
        reply[P.F_ID] = msg[P.F_ID]
    return reply


class ProtocolOperations:
    """What the transports call. `ready` turns True once the engine is warmed up (the app's lifespan)."""

    def __init__(self, engine: Engine, settings: Settings, metrics: Metrics, sessions: SessionManager) -> None:
        self.engine = engine
        self.settings = settings
        self.metrics = metrics
        self.sessions = sessions
        self.tokenizer = ClipTokenizer(context_length=engine.config.text.context_length)
        self.ready = False
        # Set by a SIGTERM (uss_serve.drain): the time.monotonic() by which this server exits. While it is set the
        # server drains: no new sessions, the sessions open go on.
        self.drain_ends: float | None = None
        self.connections: set = set()  # the open WebSocket connections, told to move when draining

    @property
    def draining(self) -> bool:
        return self.drain_ends is not None

    def require_ready(self) -> None:
        if not self.ready:
            raise ProtocolError("not_ready", "the model is still warming up; retry in a moment")

    def require_accepting(self) -> None:
        """New sessions only on a warmed-up server that is not draining."""
        self.require_ready()
        if self.draining:
            raise ProtocolError("not_ready", "this server is draining: it takes no new sessions; open one elsewhere")

    def move_notice(self) -> dict[str, Any] | None:
        """While draining, the `move` notice: sent to each WebSocket client once, carried by every HTTP step reply."""
        if self.drain_ends is None:
            return None
        left = max(0.0, self.drain_ends - time.monotonic())
        return {P.F_TYPE: P.MOVE, "reason": "draining", "deadline_s": round(left, 3)}

    def metadata(self, version: int = P.PROTOCOL_VERSION) -> dict[str, Any]:
        """What a client needs to know before it sends anything (first WS message; GET /v1/model)."""
        return metadata_message(self.engine, self.settings, version)

    async def start(
        self,
        msg: dict[str, Any],
        received: float,
        bind: Callable[[Session], None] | None = None,
        version: int = 1,
    ) -> tuple[Session, dict[str, Any]]:
        """start -> session: id, secret, epoch and the first step's result. From protocol version 3 the prompt may
        be left out: the session then waits, held at zero velocity, for a target named on the console."""
        self.require_accepting()
        waiting = version >= 3 and msg.get(P.F_PROMPT) is None
        spec, request = self._parse_opening(msg, received, prompt_required=not waiting)
        intrinsics, poses = parse_geometry(msg, self.engine.config.views)
        session, result = await self.sessions.open(spec, request, intrinsics, poses, bind)
        self._observe(result)
        reply = {
            P.F_TYPE: P.SESSION,
            P.F_SESSION_ID: session.id,
            P.F_SECRET: session.secret,
            P.F_EPOCH: session.epoch,
            "prompt_type": None if spec is None else spec.kind,
            "result": result,
        }
        return session, echo_id(reply, msg)

    async def step(self, session: Session, msg: dict[str, Any], received: float) -> dict[str, Any]:
        """step -> result (or dropped). A failure is also kept as the session's last error, for the console."""
        try:
            return self._observe(await session.step(parse_step(msg, self.engine.config.views, received)))
        except ProtocolError as err:
            session.last_error = err.to_message()
            raise

    async def console_prompt(self, session: Session, prompt: dict[str, Any]) -> dict[str, Any]:
        """The console names the target on the frames it pinned: a new epoch, told to the robot's connection
        (protocol version 3) with the frames and prompt, which the client re-creates its session from."""
        cfg = self.engine.config
        spec = parse_prompt(prompt, cfg.views, self.tokenizer, cfg.max_text_nouns)
        result = self._observe(await session.call(lambda st: st.open_on_pinned(spec)))
        pinned = session.state.pinned
        notice = {
            P.F_TYPE: P.PROMPTED,
            P.F_BY: P.BY_CONSOLE,
            P.F_EPOCH: session.epoch,
            "prompt_type": spec.kind,
            P.F_PROMPT: prompt,
            P.F_FRAMES: list(pinned.frames),
            P.F_TIMESTAMP: pinned.timestamp,
        }
        tell = getattr(session.owner, "tell", None)
        if tell is not None and session.owner.version >= 3:
            tell(notice)
        return {P.F_EPOCH: session.epoch, "prompt_type": spec.kind, "result": result}

    async def reprompt(self, session: Session, msg: dict[str, Any], received: float) -> dict[str, Any]:
        """prompt -> prompted: the new epoch and the first step's result on the prompt's frames."""
        spec, request = self._parse_opening(msg, received)
        result = self._observe(await session.call(lambda st: st.open(spec, request, new_epoch=True)))
        reply = {P.F_TYPE: P.PROMPTED, P.F_EPOCH: session.epoch, "prompt_type": spec.kind, "result": result}
        return echo_id(reply, msg)

    async def reset(self, session: Session, msg: dict[str, Any]) -> dict[str, Any]:
        """reset -> reset: the new epoch (memory, plan and command forgotten, the prompt kept)."""
        epoch = await session.call(lambda st: st.reset())
        return echo_id({P.F_TYPE: P.RESET_DONE, P.F_EPOCH: epoch}, msg)

    def _parse_opening(
        self, msg: dict[str, Any], received: float, prompt_required: bool = True
    ) -> tuple[PromptSpec | None, StepRequest]:
        """The prompt (None when not required and absent) and the frames of a start or prompt message."""
        cfg = self.engine.config
        spec = None
        if prompt_required:
            prompt = P.require(msg, P.F_PROMPT, dict, where=msg.get(P.F_TYPE, "message"))
            spec = parse_prompt(prompt, cfg.views, self.tokenizer, cfg.max_text_nouns)
        return spec, parse_step(msg, cfg.views, received, opening=True)

    def _observe(self, result: dict[str, Any]) -> dict[str, Any]:
        if result.get(P.F_TYPE) == P.RESULT:
            self.metrics.observe_timing(result[P.R_TIMING])
            if result[P.R_FALLBACK]:
                self.metrics.fallbacks.inc()
        return result
