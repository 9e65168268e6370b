"""A synchronous session with uss-serve, for callers without an event loop that wait for every reply.

    with BlockingSession("ws://server:8000", reply_timeout=60) as session:
        metadata = session.connect()                                  # the server's metadata message
        first = session.start(prompt, frames, timestamp, intrinsics, poses)["result"]
        result = session.step(frames, timestamp)                       # the result message of these frames

The simulator's closed loop (`uss-eval --server`) is such a caller: the world does not move while it waits,
so every step must get its own result, and a link or session lost half-way through an episode would spoil
the measurement rather than be recovered from. So this is `connection.SessionClient` (the same handshake,
protocol-version check, request ids and codec) with reconnecting off, run on a private event loop in a
background thread, and every outcome other than a result raises:

    no reply within reply_timeout           TimeoutError
    the link drops, or cannot be opened     OSError (LinkLost is a ConnectionError)
    an error reply (bad frame, lost session) ProtocolError with the server's code and message
    a dropped step                          ProtocolError (bad_message): with one step in flight there is no
                                            newer frame for the server to prefer, so it never drops one

The loop runs in its own thread rather than only during each call so that WebSocket keep-alive pings are
answered while the caller renders its next frame.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Coroutine
from typing import Any

import numpy as np

from uss_client import protocol as P
from uss_client.connection import Opening, SessionClient
from uss_client.protocol import ProtocolError

# websockets' own default: a blocking caller may spend seconds between two calls (rendering, writing a video),
# and the robot's 2 s keep-alive is for noticing a dead link quickly, which this caller does not need.
PING_INTERVAL_S = 20.0


class BlockingSession:
    """One session over one WebSocket, one step at a time; usable as a context manager (closes on exit).

    url: ws:// or wss:// of the server, with or without the /v1/stream path (http(s):// is converted).
    reply_timeout: seconds a request waits for its reply; connect_timeout: for opening the connection and
    reading the metadata (default: reply_timeout).
    """

    def __init__(
        self,
        url: str,
        token: str | None = None,
        reply_timeout: float = 60.0,
        connect_timeout: float | None = None,
    ) -> None:
        self.reply_timeout = reply_timeout
        self.connect_timeout = reply_timeout if connect_timeout is None else connect_timeout
        self._client = SessionClient(
            url,
            token,
            reply_timeout=reply_timeout,
            connect_timeout=self.connect_timeout,
            ping_interval=PING_INTERVAL_S,
            reconnect=False,
        )
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return self._client.url

    @property
    def metadata(self) -> dict[str, Any] | None:
        """The server's metadata message, once connected."""
        return self._client.metadata

    def connect(self) -> dict[str, Any]:
        """Open the WebSocket; returns the server's metadata (the first message)."""
        return self._run(self._client.connect(), "metadata", self.connect_timeout)

    def start(
        self,
        prompt: dict[str, Any],
        frames: list[np.ndarray | bytes],
        timestamp: float,
        intrinsics: np.ndarray | None = None,
        poses: np.ndarray | None = None,
    ) -> dict[str, Any]:
        """Start the session (connecting first if needed); returns the session reply, whose "result" is the
        result of these first frames. timestamp: seconds on the caller's clock; intrinsics f32 [v, 4] in frame
        pixels, poses f32 [v, 7] camera-in-robot."""
        opening = Opening(prompt, list(frames), timestamp, intrinsics, poses)
        return self._run(self._client.open(opening), "session reply", self.reply_timeout)

    def step(self, frames: list[np.ndarray | bytes], timestamp: float) -> dict[str, Any]:
        """Send the next frames (one per view) and return their result message."""
        outcome = self._run(self._client.step(list(frames), timestamp), "result", self.reply_timeout)
        if outcome.kind == "result":
            return outcome.reply
        if outcome.kind == "timeout":
            raise TimeoutError(f"no reply from {self.url} within {self.reply_timeout:g} s: {outcome.note}")
        if outcome.kind == "error":
            P.raise_if_error(outcome.reply)
        raise ProtocolError(
            "bad_message",
            f"step {outcome.seq} came back {outcome.kind!r} ({outcome.note or 'no note'}); a blocking session "
            "expects a result for every step",
        )

    def close(self) -> None:
        """Close the session on the server (best effort), the connection and the loop's thread."""
        if self._loop is None:
            return
        try:
            self._run(self._client.close(), "close reply", self.reply_timeout)
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join()
            self._loop.close()
            self._loop = self._thread = None

    def __enter__(self) -> BlockingSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self, coroutine: Coroutine[Any, Any, Any], waiting_for: str, timeout: float) -> Any:
        """Run `coroutine` on the session's loop and wait for it; its own timeouts (`timeout` seconds) bound the
        wait, and `waiting_for` names what did not come in time."""
        if self._loop is None:
            self._loop = asyncio.new_event_loop()
            self._thread = threading.Thread(target=self._loop.run_forever, name="uss-blocking-session", daemon=True)
            self._thread.start()
        try:
            return asyncio.run_coroutine_threadsafe(coroutine, self._loop).result()
        except TimeoutError:  # the builtin TimeoutError from Python 3.11 on; asyncio's own before
            raise TimeoutError(f"no {waiting_for} from {self.url} within {timeout:g} s") from None


def server_metadata(url: str, token: str | None = None, timeout: float = 60.0) -> dict[str, Any]:
    """The server's metadata message, over one short connection (no session is opened)."""
    with BlockingSession(url, token, reply_timeout=timeout) as session:
        return session.connect()
