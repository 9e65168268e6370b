"""WebSocket transport: /v1/stream, msgpack messages (uss_client.protocol), one `StreamConnection` per client."""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse
from uss_client import codec
from uss_client import protocol as P
from uss_client.protocol import ProtocolError

from uss_serve.auth import bearer_ok
from uss_serve.errors import as_protocol_error, codec_error
from uss_serve.protocol_operations import ProtocolOperations, echo_id
from uss_serve.session import Session

log = logging.getLogger("uss_serve")
router = APIRouter()


class StreamConnection:
    """One client connection. Protocol steps:

    1. Refuse the handshake with HTTP 503 while draining (a balancer retries it on another replica); accept
       otherwise. With --token, a missing or wrong bearer token gets an `unauthorized` error and close 1008.
    2. Send the metadata message, in the protocol version the client asked for (PROTOCOL_HEADER; none: 1).
    3. Read messages until the client goes: each is decoded and checked, then run as its own task, so the
       reader keeps reading while a step runs (a newer frame can overtake a queued one) and replies are
       sent as they are ready, by one writer task. A recoverable error is answered and reading goes on.
    4. Finally: stop the tasks; the session (if any) stays open for `resume` until its idle timeout.
    """

    def __init__(self, ws: WebSocket, ops: ProtocolOperations) -> None:
        self.ws = ws
        self.ops = ops
        self.metrics = ops.metrics
        self.session: Session | None = None
        self._out: asyncio.Queue[dict[str, Any] | None] = asyncio.Queue()
        self._tasks: set[asyncio.Task] = set()
        self.version = P.negotiated_version(ws.headers.get(P.PROTOCOL_HEADER))

    def tell(self, msg: dict[str, Any]) -> None:
        """Send a message nobody asked for (the drain's move notice, the console's prompted notice)."""
        self._out.put_nowait(msg)

    async def run(self) -> None:
        if self.ops.draining:
            err = ProtocolError("not_ready", "this server is draining: it takes no new connections")
            await self.ws.send_denial_response(JSONResponse(err.to_message(), status_code=err.http_status))
            return
        await self.ws.accept()
        if not bearer_ok(self.ws.headers.get("authorization"), self.ops.settings.token):
            err = ProtocolError("unauthorized", "this server needs 'Authorization: Bearer <token>' on the handshake")
            self.metrics.errors.labels(code=err.code).inc()
            await self.ws.send_bytes(codec.packb(err.to_message()))
            await self.ws.close(code=1008)
            return
        self.metrics.connections.inc()
        self.ops.connections.add(self)
        writer = asyncio.create_task(self._write())
        try:
            await self._out.put(self.ops.metadata(self.version))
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
            self.ops.connections.discard(self)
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
        while True:
            event = await self.ws.receive()
            if event["type"] == "websocket.disconnect":
                raise WebSocketDisconnect(event.get("code", 1000))
            received = time.perf_counter()
            try:
                msg = self._decode(event.get("bytes"))
            except ProtocolError as err:  # answered; the connection stays open for the next message
                self._send_error(err)
                continue
            kind = msg[P.F_TYPE]
            self.metrics.requests.labels(transport="ws", type=kind if kind in P.CLIENT_TYPES else "unknown").inc()
            try:
                self._dispatch(kind, msg, received)
            except Exception as exc:  # answered; the connection stays open for the next message
                self._send_error(as_protocol_error(exc, f"a {kind[:40]} message"), msg)

    def _decode(self, data: bytes | None) -> dict[str, Any]:
        """One binary frame as a protocol message: a msgpack map with a str 'type' field, within the size limit."""
        limit = self.ops.settings.max_payload_bytes
        if data is None:
            raise ProtocolError("bad_message", "send binary frames holding msgpack maps, not text")
        if len(data) > limit:
            raise ProtocolError(
                "payload_too_large",
                f"message of {len(data)} bytes; the limit is {limit} bytes (send JPEG frames, or fewer views)",
            )
        try:
            msg = codec.unpackb(data, max_bytes=limit)
        except codec.CodecError as exc:
            raise codec_error(exc) from None
        if not isinstance(msg, dict) or not isinstance(msg.get(P.F_TYPE), str):
            raise ProtocolError("bad_message", "a message must be a map with a str 'type' field")
        return msg

    def _dispatch(self, kind: str, msg: dict[str, Any], received: float) -> None:
        """Answer resume and close at once; run start, step, prompt and reset as tasks (they queue for the model)."""
        self.ops.require_ready()
        if kind == P.START:
            self.ops.require_accepting()
            self._start(msg, received)
        elif kind == P.RESUME:
            self._resume(msg)
        elif kind == P.STEP:
            session = self._current()
            self._spawn(self.ops.step(session, msg, received), msg)
        elif kind == P.PROMPT:
            self._spawn(self.ops.reprompt(self._current(), msg, received), msg)
        elif kind == P.RESET:
            self._spawn(self.ops.reset(self._current(), msg), msg)
        elif kind == P.CLOSE:
            self._close(msg)
        else:
            raise ProtocolError("unknown_type", f"message type {kind[:40]!r} is not one of {', '.join(P.CLIENT_TYPES)}")

    def _start(self, msg: dict[str, Any], received: float) -> None:
        if self.session is not None and not self.session.closed and self.session.owner is self:
            raise ProtocolError(
                "session_open",
                f"session {self.session.id} is open on this connection; close it or use prompt to change the target",
            )

        async def start() -> dict[str, Any]:
            _, reply = await self.ops.start(msg, received, bind=self._bind, version=self.version)
            return reply

        self._spawn(start(), msg)

    def _resume(self, msg: dict[str, Any]) -> None:
        """Bind an open session to this connection (taking it from any other) and say where it stands."""
        session = self.ops.sessions.get(msg.get(P.F_SESSION_ID), msg.get(P.F_SECRET))
        self._bind(session)
        st = session.state
        reply = {
            P.F_TYPE: P.RESUMED,
            P.F_SESSION_ID: session.id,
            P.F_EPOCH: st.epoch,
            P.F_SEQ: st.seq,
            P.F_TIMESTAMP: st.timestamp,
            P.R_DROPPED: st.dropped,
        }
        self._out.put_nowait(echo_id(reply, msg))

    def _close(self, msg: dict[str, Any]) -> None:
        session = self._current()
        self.ops.sessions.close(session)
        self.session = None
        self._out.put_nowait(echo_id({P.F_TYPE: P.CLOSED, P.F_SESSION_ID: session.id}, msg))

    def _bind(self, session: Session) -> None:
        session.owner = self
        self.session = session

    def _current(self) -> Session:
        session = self.session
        if session is None:
            raise ProtocolError("no_session", "no session on this connection: send start (or resume) first")
        if session.closed:
            self.session = None
            self.ops.sessions.get(session.id, session.secret)  # raises session_expired / unknown_session
        if session.owner is not self:
            self.session = None
            raise ProtocolError("session_taken", f"session {session.id} was resumed on another connection")
        session.touch()
        return session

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
    await StreamConnection(ws, ws.app.state.operations).run()
