"""The sessions a server holds: opening one, finding it by id and secret, closing it, and ending idle ones.

Ids and secrets are random; a wrong secret and an unknown id get the same error, so a client cannot probe
for other sessions. A session nobody sent a message to for `session_idle_timeout` seconds (and that has no
operation in flight) ends; its id is remembered for a while so a late client hears `session_expired`
rather than `unknown_session`.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from uss_client.protocol import ProtocolError

from uss_serve.engine import Engine
from uss_serve.inference_worker import InferenceWorker
from uss_serve.metrics import Metrics
from uss_serve.prompt_encoding import PromptSpec
from uss_serve.session import Session
from uss_serve.settings import Settings
from uss_serve.step_parsing import StepRequest
from uss_serve.track_state import TrackState

log = logging.getLogger("uss_serve")
REMEMBERED_EXPIRED = 4096  # ids of expired sessions kept for the session_expired answer (oldest forgotten first)
# A draining server waits for the HTTP sessions called within this many seconds: a robot steps every 0.1 s, and a
# session its client left open unused (gone, or done with it) need not hold the drain to its timeout.
HTTP_IN_USE_S = 1.0


class SessionManager:
    """The server's sessions by id, at most `max_sessions` of them; the reaper task ends idle ones."""

    def __init__(self, engine: Engine, settings: Settings, metrics: Metrics, worker: InferenceWorker) -> None:
        self.engine = engine
        self.settings = settings
        self.metrics = metrics
        self.worker = worker
        self._sessions: dict[str, Session] = {}
        self._expired: collections.OrderedDict[str, float] = collections.OrderedDict()  # id -> when
        self._reaper: asyncio.Task | None = None

    # --- idle expiry -----------------------------------------------------------------------------------
    def start_reaper(self) -> None:
        self._reaper = asyncio.get_running_loop().create_task(self._reap_forever())

    def stop_reaper(self) -> None:
        if self._reaper is not None:
            self._reaper.cancel()

    async def _reap_forever(self) -> None:
        period = min(1.0, self.settings.session_idle_timeout / 4)  # seconds between checks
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

    def all(self) -> list[Session]:
        """The open sessions, oldest first (the operator console lists them)."""
        return list(self._sessions.values())

    def find(self, session_id: str) -> Session:
        """A session by id alone, for the operator console (which is authenticated as the operator, not a robot)."""
        session = self._sessions.get(session_id)
        if session is None:
            raise ProtocolError("unknown_session", f"no session {session_id[:32]!r}")
        return session

    @property
    def any_busy(self) -> bool:
        """Whether some session has an operation queued or running (a drain waits for it)."""
        return any(session.busy for session in self._sessions.values())

    @property
    def any_over_http(self) -> bool:
        """Whether a session opened over HTTP is still in use: open, with a call in the last HTTP_IN_USE_S seconds
        (a drain waits for its client to move and close it; one whose client has gone does not hold the drain)."""
        since = time.monotonic() - HTTP_IN_USE_S
        return any(s.over_http and s.last_active > since for s in self._sessions.values())

    async def open(
        self,
        spec: PromptSpec | None,
        request: StepRequest,
        intrinsics: np.ndarray | None,
        poses: np.ndarray | None,
        bind: Callable[[Session], None] | None = None,
    ) -> tuple[Session, dict]:
        """Create a session and run its first step (no prompt: it waits for the console); on failure nothing is left
        behind."""
        if len(self._sessions) >= self.settings.max_sessions:
            raise ProtocolError(
                "too_many_sessions",
                f"the server holds its maximum of {self.settings.max_sessions} sessions; close one first",
            )
        session = Session(
            self.worker, self.metrics, TrackState(self.engine, self.settings.velocity), replica=self.settings.replica
        )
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
            while len(self._expired) > REMEMBERED_EXPIRED:
                self._expired.popitem(last=False)
            self.metrics.sessions_expired.inc()
        self.metrics.sessions.set(len(self._sessions))
