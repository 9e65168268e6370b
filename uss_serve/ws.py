"""WebSocket transport: /v1/stream, msgpack messages (uss_client.protocol)."""

from __future__ import annotations

import asyncio
import hmac
import logging
import time
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from uss_client import codec
from uss_client import protocol as P
from uss_client.protocol import ProtocolError

from uss_serve.errors import as_protocol_error
from uss_serve.sessions import Session, SessionManager

log = logging.getLogger("uss_serve")
router = APIRouter()


def bearer_ok(header: str | None, token: str | None) -> bool:
    """True when no token is required, or `header` is 'Bearer <token>' (constant-time comparison)."""
    if token is None:
        return True
    if not header or not header.startswith("Bearer "):
        return False
    return hmac.compare_digest(header[len("Bearer ") :].encode(), token.encode())


class StreamConnection:
    """One client connection. Protocol steps:

    1. Accept; with --token, a missing or wrong bearer token gets an `unauthorized` error and close 1008.
    2. Send the metadata message.
    3. Read messages until the client goes: each is decoded and checked, then run as its own task, so the
       reader keeps reading while a step runs (a newer frame can overtake a queued one) and replies are
       sent as they are ready, by one writer task. A recoverable error is answered and reading goes on.
    4. Finally: stop the tasks; the session (if any) stays open for `resume` until its idle timeout.
    """

    def __init__(self, ws: WebSocket, manager: SessionManager) -> None:
        self.ws = ws
        self.manager = manager
        self.metrics = manager.metrics
        self.session: Session | None = None
        self._out: asyncio.Queue[dict[str, Any] | None] = asyncio.Queue()
        self._tasks: set[asyncio.Task] = set()

    async def run(self) -> None:
        await self.ws.accept()
        settings = self.manager.settings
        if not bearer_ok(self.ws.headers.get("authorization"), settings.token):
            err = ProtocolError("unauthorized", "this server needs 'Authorization: Bearer <token>' on the handshake")
            self.metrics.errors.labels(code=err.code).inc()
            await self.ws.send_bytes(codec.packb(err.to_message()))
            await self.ws.close(code=1008)
            return
        self.metrics.connections.inc()
        writer = asyncio.create_task(self._write())
        try:
            await self._out.put(self.manager.metadata())
            await self._read()
        except WebSocketDisconnect:
            pass
        finally:
            for task in self._tasks:
                task.cancel()
            await self._out.put(None)
            writer.cancel()
            if self.session is not None and self.session.owner is self:
                self.session.owner = None
            self.metrics.connections.dec()

    async def _write(self) -> None:
        while (msg := await self._out.get()) is not None:
            try:
                await self.ws.send_bytes(codec.packb(msg))
            except Exception:  # the client went away; the reader will notice
                return

    def _send_error(self, err: ProtocolError, request: dict[str, Any] | None = None) -> None:
        extra = {}
        if isinstance(request, dict):
            for key in (P.F_ID, P.F_SEQ):
                if isinstance(request.get(key), str | int):
                    extra[key] = request[key]
        self.metrics.errors.labels(code=err.code).inc()
        self._out.put_nowait(err.to_message(**extra))

    async def _read(self) -> None:
        limit = self.manager.settings.max_payload_bytes
        while True:
            event = await self.ws.receive()
            if event["type"] == "websocket.disconnect":
                raise WebSocketDisconnect(event.get("code", 1000))
            received = time.perf_counter()
            data = event.get("bytes")
            if data is None:
                self._send_error(ProtocolError("bad_message", "send binary frames holding msgpack maps, not text"))
                continue
            if len(data) > limit:
                self._send_error(
                    ProtocolError(
                        "payload_too_large",
                        f"message of {len(data)} bytes; the limit is {limit} bytes (send JPEG frames, or fewer views)",
                    )
                )
                continue
            try:
                msg = codec.unpackb(data, max_bytes=limit)
            except codec.CodecError as exc:
                code = "bad_array" if "array" in str(exc) or "dtype" in str(exc) else "bad_message"
                self._send_error(ProtocolError(code, str(exc)))
                continue
            if not isinstance(msg, dict) or not isinstance(msg.get(P.F_TYPE), str):
                self._send_error(ProtocolError("bad_message", "a message must be a map with a str 'type' field"))
                continue
            kind = msg[P.F_TYPE]
            self.metrics.requests.labels(transport="ws", type=kind if kind in P.CLIENT_TYPES else "unknown").inc()
            try:
                self._dispatch(kind, msg, received)
            except Exception as exc:  # answered; the connection stays open for the next message
                self._send_error(as_protocol_error(exc, f"a {kind[:40]} message"), msg)

    def _dispatch(self, kind: str, msg: dict[str, Any], received: float) -> None:
        if not self.manager.ready:
            raise ProtocolError("not_ready", "the model is still warming up; retry in a moment")
        if kind == P.START:
            if self.session is not None and not self.session.closed and self.session.owner is self:
                raise ProtocolError(
                    "session_open",
                    f"session {self.session.id} is open on this connection; "
                    "close it or use prompt to change the target",
                )
            self._spawn(self._start(msg, received), msg)
        elif kind == P.RESUME:
            session = self.manager.get(msg.get(P.F_SESSION_ID), msg.get(P.F_SECRET))
            self._bind(session)
            st = session.state
            self._out.put_nowait(
                self._echo(
                    {
                        P.F_TYPE: P.RESUMED,
                        P.F_SESSION_ID: session.id,
                        P.F_EPOCH: st.epoch,
                        P.F_SEQ: st.seq,
                        P.F_TIMESTAMP: st.timestamp,
                        P.R_DROPPED: st.dropped,
                    },
                    msg,
                )
            )
        elif kind == P.STEP:
            session = self._current()
            self._spawn(self.manager.step(session, msg, received), msg)
        elif kind == P.PROMPT:
            self._spawn(self.manager.reprompt(self._current(), msg, received), msg)
        elif kind == P.RESET:
            self._spawn(self.manager.reset(self._current(), msg), msg)
        elif kind == P.CLOSE:
            session = self._current()
            self.manager.close(session)
            self.session = None
            self._out.put_nowait(self._echo({P.F_TYPE: P.CLOSED, P.F_SESSION_ID: session.id}, msg))
        else:
            raise ProtocolError("unknown_type", f"message type {kind[:40]!r} is not one of {', '.join(P.CLIENT_TYPES)}")

    async def _start(self, msg: dict[str, Any], received: float) -> dict[str, Any]:
        _, reply = await self.manager.start(msg, received, bind=self._bind)
        return reply

    def _bind(self, session: Session) -> None:
        session.owner = self
        self.session = session

    def _current(self) -> Session:
        session = self.session
        if session is None:
            raise ProtocolError("no_session", "no session on this connection: send start (or resume) first")
        if session.closed:
            self.session = None
            self.manager.get(session.id, session.secret)  # raises session_expired / unknown_session
        if session.owner is not self:
            self.session = None
            raise ProtocolError("session_taken", f"session {session.id} was resumed on another connection")
        session.touch()
        return session

    @staticmethod
    def _echo(reply: dict[str, Any], msg: dict[str, Any]) -> dict[str, Any]:
        if msg.get(P.F_ID) is not None:
            reply[P.F_ID] = msg[P.F_ID]
        return reply

    def _spawn(self, coro, msg: dict[str, Any]) -> None:
        async def run() -> None:
            try:
                reply = await coro
            except asyncio.CancelledError:
                raise
            except BaseException as exc:  # noqa: BLE001 - every failure is answered as {code, message}
                self._send_error(as_protocol_error(exc, f"a {msg.get(P.F_TYPE)} message"), msg)
                return
            self._out.put_nowait(reply)

        task = asyncio.create_task(run())
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)


@router.websocket(P.WS_PATH)
async def stream(ws: WebSocket) -> None:
    await StreamConnection(ws, ws.app.state.manager).run()
