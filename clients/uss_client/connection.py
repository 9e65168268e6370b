"""A robot's WebSocket session with uss-serve that survives the link: reconnect with backoff, then resume.

    client = SessionClient("ws://server:8000")
    await client.open(Opening(prompt, first_frames, timestamp))   # connect, metadata, start
    outcome = await client.step(frames, timestamp)                 # result / dropped / timeout / recovered
    await client.close()

Protocol steps (uss_client.protocol): connect -> metadata -> start -> session; then step -> result. Every
request carries an "id" and its reply is matched by it, so a reply that comes after its timeout is
recognised and discarded, never taken for the answer to a newer frame.

When the link drops (or a session error says this connection lost the session), `step` reconnects with
exponential backoff and sends `resume` with the session's id and secret; the server keeps the session, its
memory and its epoch for its idle timeout. If the session is gone (expired, or the server restarted), the
client opens a new one from the stored first frames and prompt and reports it: the target is the same, but
the memory starts empty. The start reply of a re-created session is about the stored (old) frames, so it is
never handed out as a command.

When a draining server says `move` (protocol version 2), the client opens a new session from the same stored
frames and prompt on a second connection made without the session header (so a balancer sends it to another
replica), while steps go on over the first; the next step after that start has succeeded goes over the new
connection, and the old session is closed. The robot is not stopped for it.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from uss_client import codec
from uss_client import protocol as P
from uss_client.protocol import ProtocolError

log = logging.getLogger("uss_robot")

# Errors after which this connection no longer holds the session: resume (or re-create) it.
SESSION_LOST = frozenset({"no_session", "session_taken", "unknown_session", "session_expired"})
# Errors after which the client's epoch/seq disagree with the server's: resume to read the server's.
OUT_OF_STEP = frozenset({"stale_epoch", "out_of_order"})
GONE = frozenset({"unknown_session", "session_expired"})
# Errors while reconnecting that a later try can cure (a restarted server warming up, sessions expiring).
RETRY = frozenset({"not_ready", "too_many_sessions", "internal"})


class LinkLost(ConnectionError):
    """The WebSocket closed or failed while a request waited."""


class OutageTooLong(ConnectionError):
    """Reconnecting failed for longer than `max_outage` seconds."""


@dataclass
class Opening:
    """What a session is opened (and re-created) from: the prompt and the frames it was given on. No prompt
    (version 3): the session waits for the operator to name the target on the server's console."""

    prompt: dict[str, Any] | None
    frames: list[np.ndarray | bytes]  # wire frames, one per view
    timestamp: float  # seconds, robot clock
    intrinsics: np.ndarray | None = None  # f32 [v, 4] in frame pixels
    poses: np.ndarray | None = None  # f32 [v, 7] camera-in-robot


@dataclass
class StepOutcome:
    kind: str  # "result", "dropped", "timeout", "error" or "recovered" (the link was re-established instead)
    reply: dict[str, Any] | None = None
    rtt_ms: float | None = None  # client clock, send to reply
    seq: int | None = None
    note: str = ""


@dataclass(frozen=True)
class Backoff:
    """Reconnect delays: first, doubling up to `cap` seconds, each with +-`jitter` relative noise (so that
    many robots do not reconnect in lock-step after a server restart)."""

    first: float = 0.1
    cap: float = 2.0
    jitter: float = 0.2

    def delays(self):
        delay = self.first
        while True:
            yield delay * (1 + random.uniform(-self.jitter, self.jitter))
            delay = min(delay * 2, self.cap)


class SessionClient:
    """One robot session over one WebSocket at a time (asyncio; one `step` in flight).

    url: ws:// or wss:// of the server, with or without the /v1/stream path.
    reply_timeout: seconds a request waits for its reply before `step` reports "timeout".
    max_outage: seconds of failed reconnecting before `step` raises OutageTooLong (None: keep trying).
    on_event: called with (kind, message) for "link_down", "reconnected", "resumed", "recreated", "late", "move",
        "moved" and "console_prompt".
    reconnect: False for a caller that must not go on without a reply to every step (an evaluation, see
        blocking.py): `step` then raises LinkLost when the link drops and returns a lost session as "error",
        instead of resuming or re-creating it.
    """

    def __init__(
        self,
        url: str,
        token: str | None = None,
        reply_timeout: float = 2.0,
        connect_timeout: float = 5.0,
        ping_interval: float = 2.0,
        backoff: Backoff | None = None,
        max_outage: float | None = None,
        on_event: Callable[[str, str], None] | None = None,
        reconnect: bool = True,
    ) -> None:
        self.url = stream_url(url)
        self.token = token
        self.reply_timeout = reply_timeout
        self.connect_timeout = connect_timeout
        self.ping_interval = ping_interval
        self.backoff = backoff or Backoff()
        self.max_outage = max_outage
        self.on_event = on_event or (lambda kind, message: None)
        self.reconnect = reconnect
        self.metadata: dict[str, Any] | None = None
        self.opening: Opening | None = None
        self.session_id: str | None = None
        self.secret: str | None = None
        self.epoch = 0
        self.seq = 0
        self.reconnects = 0
        self.recreated = 0
        self.moves = 0  # sessions moved to another server because the one they were on was draining
        self.late_replies = 0
        self.last_rtt_ms: float | None = None  # of the last step answered with a result; sent with the next step
        self._move: asyncio.Task | None = None  # opening the session elsewhere, after a move notice
        self._ws = None
        self._lost: str | None = None  # why the link went down, until it is recovered
        self._recovering = False
        self._reader: asyncio.Task | None = None
        self._waiting: dict[int, asyncio.Future] = {}
        self._ids = itertools.count(1)

    # --- public ----------------------------------------------------------------------------------------
    async def connect(self) -> dict[str, Any]:
        """Open the WebSocket and read the server's metadata (the first message)."""
        ws, first = await self._open_link(affinity=True)
        self._ws = ws
        self.metadata = first
        self._reader = asyncio.create_task(self._read(ws))
        return first

    async def _open_link(self, affinity: bool):
        """A new WebSocket and the server's metadata. With `affinity`, a known session's id goes in the handshake
        (P.SESSION_HEADER) so that a balancer routes it to the session's replica."""
        from websockets.asyncio.client import connect

        headers = {P.PROTOCOL_HEADER: str(P.PROTOCOL_VERSION)}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        if affinity and self.session_id is not None:
            headers[P.SESSION_HEADER] = self.session_id
        ws = await connect(
            self.url,
            additional_headers=headers,
            max_size=None,  # the server bounds its replies; ours are bounded by the server's payload limit
            compression=None,  # frames are JPEG or raw pixels: deflate would cost CPU for little gain
            proxy=None,  # a robot link goes straight to the server, whatever HTTP_PROXY says
            open_timeout=self.connect_timeout,
            ping_interval=self.ping_interval,
            ping_timeout=2 * self.ping_interval,
        )
        try:
            first = codec.unpackb(await asyncio.wait_for(ws.recv(), self.connect_timeout))
            P.raise_if_error(first)  # e.g. unauthorized: the server closes right after
            if first.get(P.F_TYPE) != P.METADATA:
                raise ProtocolError("bad_message", f"expected the server's metadata first, got {first.get(P.F_TYPE)!r}")
            if first.get("protocol_version") not in P.PROTOCOL_VERSIONS:
                raise ProtocolError(
                    "bad_message",
                    f"server speaks protocol {first.get('protocol_version')!r}, this client {P.PROTOCOL_VERSIONS}",
                )
        except BaseException:
            await ws.close()
            raise
        return ws, first

    async def open(self, opening: Opening) -> dict[str, Any]:
        """Connect (if needed) and start the session; returns the session reply (with its first result)."""
        if self._ws is None:
            await self.connect()
        self.opening = opening
        return await self._start()

    async def step(self, frames: list[np.ndarray | bytes], timestamp: float) -> StepOutcome:
        """Send one step and wait for its reply. Never raises for link trouble: it recovers the session and
        says so ("recovered"), so the caller goes on with a fresh frame. An error reply that recovering
        cannot fix (a bad frame, a server failure) comes back as "error". Raises OutageTooLong, and
        ProtocolError when a session cannot be resumed or re-created. With `reconnect` off, raises LinkLost
        instead of recovering, and a lost session is an "error"."""
        if self.opening is None:
            raise RuntimeError("SessionClient.step needs an open session: call open() first")
        if self._move is not None and (self._move.done() or self._ws is None):
            await self._finish_move()
        if self._ws is None:
            why = self._lost or "not connected"
            if not self.reconnect:
                raise LinkLost(why)
            await self._recover(why)
            return StepOutcome("recovered", note=why)
        self.seq += 1
        seq = self.seq
        started = time.perf_counter()
        try:
            msg = P.step_message(frames, timestamp, seq, self.epoch, last_rtt_ms=self.last_rtt_ms)
            reply = await self._request(msg)
        except TimeoutError:
            return StepOutcome("timeout", seq=seq, note=f"no reply within {self.reply_timeout:g} s")
        except LinkLost as exc:
            if not self.reconnect:
                raise
            await self._recover(str(exc))
            return StepOutcome("recovered", seq=seq, note=str(exc))
        rtt_ms = (time.perf_counter() - started) * 1000.0
        kind = reply.get(P.F_TYPE)
        if kind == P.RESULT:
            self.last_rtt_ms = round(rtt_ms, 3)
            self.epoch = reply.get(P.F_EPOCH, self.epoch)
            return StepOutcome("result", reply, rtt_ms, seq)
        if kind == P.DROPPED:
            return StepOutcome("dropped", reply, rtt_ms, seq)
        code = reply.get("code") if kind == P.ERROR else None
        if self.reconnect and (code in SESSION_LOST or code in OUT_OF_STEP):
            await self._resume_or_recreate(f"{code}: {reply.get('message', '')}")
            return StepOutcome("recovered", reply, rtt_ms, seq, note=str(code))
        if kind == P.ERROR:
            return StepOutcome("error", reply, rtt_ms, seq, note=f"{code}: {reply.get('message', '')}")
        raise ProtocolError("bad_message", f"unexpected reply type {kind!r} to a step")

    async def close(self) -> None:
        """Close the session on the server (best effort) and the connection."""
        if self._move is not None:
            self._move.cancel()
            self._move = None
        ws = self._ws
        if ws is None:
            return
        try:
            if self.session_id is not None:
                await self._request(P.close_message(), timeout=min(self.reply_timeout, 2.0))
        except (TimeoutError, LinkLost, OSError):
            pass
        finally:
            self._ws = None
            await self._drop(ws)

    # --- requests --------------------------------------------------------------------------------------
    async def _request(self, msg: dict[str, Any], timeout: float | None = None, ws=None) -> dict[str, Any]:
        ws = ws or self._ws
        if ws is None:
            raise LinkLost("not connected")
        request_id = next(self._ids)
        msg[P.F_ID] = request_id
        future = asyncio.get_running_loop().create_future()
        self._waiting[request_id] = future

        async def exchange() -> dict[str, Any]:
            await ws.send(codec.packb(msg))  # on a slow link this waits for the socket buffer: inside the timeout
            return await future

        try:
            return await asyncio.wait_for(exchange(), timeout or self.reply_timeout)
        except (TimeoutError, LinkLost):
            raise
        except Exception as exc:  # websockets raises ConnectionClosed and OSError subclasses on send
            raise LinkLost(f"{type(exc).__name__}: {exc}") from None
        finally:
            self._waiting.pop(request_id, None)

    async def _read(self, ws) -> None:
        """Hand each reply to the request waiting for its id; fail every waiting request when the link ends."""
        why = "connection closed"
        try:
            async for raw in ws:
                try:
                    msg = codec.unpackb(raw)
                except codec.CodecError as exc:
                    log.warning("undecodable message from the server: %s", exc)
                    continue
                if isinstance(msg, dict) and msg.get(P.F_TYPE) == P.MOVE and ws is self._ws:
                    self._start_move(msg)
                    continue
                if isinstance(msg, dict) and msg.get(P.F_BY) == P.BY_CONSOLE and ws is self._ws:
                    self._adopt_console_prompt(msg)
                    continue
                future = self._waiting.get(msg.get(P.F_ID)) if isinstance(msg, dict) else None
                if future is not None and not future.done():
                    future.set_result(msg)
                else:
                    self.late_replies += 1
                    self.on_event("late", f"reply {msg.get(P.F_TYPE)!r} to request {msg.get(P.F_ID)!r} came too late")
        except Exception as exc:  # ConnectionClosedError, OSError: the link is gone either way
            why = f"{type(exc).__name__}: {exc}"
        for future in list(self._waiting.values()):
            if not future.done():
                future.set_exception(LinkLost(why))
        if self._ws is ws and not self._recovering:
            # Said at once, not at the next send: the watchdog stops the robot now rather than a deadline later.
            self._ws, self._lost = None, why
            self.on_event("link_down", why)

    async def _drop(self, ws) -> None:
        if self._reader is not None:
            self._reader.cancel()
            self._reader = None
        try:
            await asyncio.wait_for(ws.close(), 1.0)
        except Exception:  # noqa: BLE001 - the connection is being discarded
            pass

    # --- the session -----------------------------------------------------------------------------------
    async def _start(self) -> dict[str, Any]:
        o = self.opening
        reply = P.raise_if_error(
            await self._request(P.start_message(o.prompt, o.frames, o.timestamp, o.intrinsics, o.poses))
        )
        if reply.get(P.F_TYPE) != P.SESSION:
            raise ProtocolError("bad_message", f"expected a session reply to start, got {reply.get(P.F_TYPE)!r}")
        self.session_id, self.secret = reply[P.F_SESSION_ID], reply[P.F_SECRET]
        self.epoch = reply.get(P.F_EPOCH, 0)
        self.seq = reply.get("result", {}).get(P.F_SEQ, 0)  # the start frames were step `seq` (0)
        return reply

    async def _resume_or_recreate(self, why: str) -> None:
        reply = await self._request(P.resume_message(self.session_id, self.secret))
        if reply.get(P.F_TYPE) == P.RESUMED:
            self.epoch = reply.get(P.F_EPOCH, self.epoch)
            self.seq = max(self.seq, reply.get(P.F_SEQ, self.seq))
            self.on_event("resumed", f"resumed session {self.session_id} at epoch {self.epoch}, seq {self.seq}")
            return
        code = reply.get("code")
        if code not in GONE:
            P.raise_if_error(reply)
            raise ProtocolError("bad_message", f"expected a resumed reply, got {reply.get(P.F_TYPE)!r}")
        old = self.session_id
        await self._start()
        self.recreated += 1
        self.on_event(
            "recreated",
            f"session {old} is gone ({code}); opened session {self.session_id} from the stored first frame and "
            f"prompt ({why}); the target is the same but the model's memory starts empty",
        )

    def _adopt_console_prompt(self, notice: dict[str, Any]) -> None:
        """The operator named the target on the server's console (version 3): a re-created or moved session is
        opened from those frames and that prompt from now on, and steps carry the new epoch."""
        if self.opening is None or notice.get(P.F_TYPE) != P.PROMPTED:
            return
        o = self.opening
        self.opening = Opening(notice[P.F_PROMPT], notice[P.F_FRAMES], notice[P.F_TIMESTAMP], o.intrinsics, o.poses)
        self.epoch = max(self.epoch, int(notice.get(P.F_EPOCH, self.epoch)))
        self.on_event("console_prompt", f"the console named the target ({notice.get('prompt_type')} prompt)")

    # --- moving off a draining server -------------------------------------------------------------------
    def _start_move(self, notice: dict[str, Any]) -> None:
        deadline = notice.get("deadline_s")
        deadline = float(deadline) if isinstance(deadline, int | float) and deadline > 0 else 10.0
        self.on_event("move", f"the server is draining ({notice.get('reason', '')}): moving the session elsewhere")
        if self._move is None and self.reconnect and self.opening is not None:
            self._move = asyncio.create_task(self._open_elsewhere(time.monotonic() + deadline))

    async def _open_elsewhere(self, deadline: float):
        """A new connection without the session header and a session started there from the stored opening;
        retried (a balancer may still pick the draining server for a moment) until `deadline`."""
        o = self.opening
        failure: BaseException | None = None
        for delay in self.backoff.delays():
            ws = reader = None
            try:
                ws, first = await self._open_link(affinity=False)
                reader = asyncio.create_task(self._read(ws))
                start = P.start_message(o.prompt, o.frames, o.timestamp, o.intrinsics, o.poses)
                reply = P.raise_if_error(await self._request(start, ws=ws))
                if reply.get(P.F_TYPE) == P.SESSION:
                    return ws, reader, first, reply
                failure = ProtocolError("bad_message", f"expected a session reply, got {reply.get(P.F_TYPE)!r}")
            except ProtocolError as exc:
                if exc.code not in RETRY:
                    raise
                failure = exc
            except Exception as exc:  # noqa: BLE001 - OSError, timeouts, a handshake refused while draining
                failure = exc
            if reader is not None:
                reader.cancel()
            if ws is not None:
                await self._drop_link(ws)
            if time.monotonic() + delay > deadline:
                raise OutageTooLong(f"could not open the session elsewhere before the drain ended: {failure}")
            await asyncio.sleep(delay)

    async def _finish_move(self) -> None:
        """Go on over the new connection (when the move succeeded) and close the old session; otherwise leave the
        session to the ordinary recovery when the draining server goes."""
        task, self._move = self._move, None
        try:
            ws, reader, first, reply = await task
        except Exception as exc:  # noqa: BLE001 - the old link's recovery takes over
            log.warning("moving the session failed: %s", exc)
            return
        old_ws, old_reader, old_id = self._ws, self._reader, self.session_id
        self._ws, self._reader, self.metadata = ws, reader, first
        self.session_id, self.secret = reply[P.F_SESSION_ID], reply[P.F_SECRET]
        self.epoch = reply.get(P.F_EPOCH, 0)
        self.seq = reply.get("result", {}).get(P.F_SEQ, 0)
        self.moves += 1
        self.on_event("moved", f"session {old_id} moved to {self.session_id} (same first frame and prompt)")
        if old_ws is not None:
            asyncio.create_task(self._retire(old_ws, old_reader))

    async def _retire(self, ws, reader) -> None:
        try:
            await self._request(P.close_message(), timeout=1.0, ws=ws)
        except (TimeoutError, LinkLost, OSError):
            pass
        if reader is not None:
            reader.cancel()
        await self._drop_link(ws)

    @staticmethod
    async def _drop_link(ws) -> None:
        try:
            await asyncio.wait_for(ws.close(), 1.0)
        except Exception:  # noqa: BLE001 - the connection is being discarded
            pass

    async def _recover(self, why: str) -> None:
        """Reconnect with backoff until the session is resumed or re-created."""
        if self._ws is not None:  # else the reader has already said the link is down
            ws, self._ws = self._ws, None
            await self._drop(ws)
            self.on_event("link_down", why)
        self._recovering = True
        try:
            await self._reconnect(why)
        finally:
            self._recovering, self._lost = False, None

    async def _reconnect(self, why: str) -> None:
        began = time.monotonic()
        for attempt, delay in enumerate(self.backoff.delays(), start=1):
            try:
                await self.connect()
                await self._resume_or_recreate(why)
                self.reconnects += 1
                self.on_event("reconnected", f"reconnected after {time.monotonic() - began:.2f} s ({attempt} tries)")
                return
            except ProtocolError as exc:
                if exc.code not in RETRY:
                    raise  # e.g. unauthorized, or a re-created start refused: trying again cannot help
                failure = exc
            except Exception as exc:  # noqa: BLE001 - OSError, timeouts, LinkLost, websockets' handshake errors
                failure = exc
            if self._ws is not None:
                ws, self._ws = self._ws, None
                await self._drop(ws)
            if self.max_outage is not None and time.monotonic() - began + delay > self.max_outage:
                raise OutageTooLong(f"no connection to {self.url} for {time.monotonic() - began:.1f} s: {failure}")
            log.debug("reconnect attempt %d failed (%s); next in %.2f s", attempt, failure, delay)
            await asyncio.sleep(delay)


def stream_url(url: str) -> str:
    """ws(s)://host:port[/v1/stream] (http(s):// is accepted and converted)."""
    if not isinstance(url, str) or "://" not in url:
        raise ValueError(f"--server must be a URL like ws://HOST:8000, got {url!r}")
    scheme, rest = url.split("://", 1)
    scheme = {"http": "ws", "https": "wss"}.get(scheme.lower(), scheme.lower())
    if scheme not in ("ws", "wss"):
        raise ValueError(f"--server must start with ws://, wss://, http:// or https://, got {url!r}")
    rest = rest.rstrip("/")
    if not rest.endswith(P.WS_PATH):
        rest += P.WS_PATH
    return f"{scheme}://{rest}"
