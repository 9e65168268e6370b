"""A blocking HTTP client for uss-serve's session routes (standard library only; msgpack bodies).

    client = HttpSessionClient("http://server:8000")
    reply = client.start(prompt, frames, timestamp)          # POST /v1/sessions
    reply = client.step(frames, timestamp)                   # POST /v1/sessions/{id}/step
    client.close()                                           # DELETE /v1/sessions/{id}

One keep-alive connection per client (one per thread). The same messages as the WebSocket; errors come back
as ProtocolError with the server's code.

A draining server (docs/FLEET.md) adds a `move` notice to its step replies. The client then opens a new session
from the frames and prompt it started with, on a thread and a connection of its own (through the balancer, to
a replica that is not draining), while its steps go on here; the first step after that session is open goes to
it, and the old session is closed. Which refusals are retried, and how often, is `uss_client.connection`'s rule.
"""

from __future__ import annotations

import http.client
import threading
import time
import urllib.parse
from typing import Any

import numpy as np

from uss_client import codec
from uss_client import protocol as P
from uss_client.connection import RETRY, Backoff, Opening
from uss_client.protocol import ProtocolError


def http_base(url: str) -> tuple[str, str, int]:
    """(scheme, host, port) of http(s)://host:port (ws(s):// is accepted and converted)."""
    parsed = urllib.parse.urlsplit(url)
    scheme = {"ws": "http", "wss": "https"}.get(parsed.scheme, parsed.scheme)
    if scheme not in ("http", "https") or not parsed.hostname:
        raise ValueError(f"--server must be a URL like http://HOST:8000, got {url!r}")
    return scheme, parsed.hostname, parsed.port or (443 if scheme == "https" else 80)


class HttpSessionClient:
    def __init__(self, url: str, token: str | None = None, timeout: float = 30.0, follow_moves: bool = True) -> None:
        self.url = url
        self.scheme, self.host, self.port = http_base(url)
        self.token = token
        self.timeout = timeout
        self.follow_moves = follow_moves
        self.session_id: str | None = None
        self.secret: str | None = None
        self.epoch = 0
        self.seq = 0
        self.moves = 0  # sessions moved to another server because the one they were on was draining
        self.move_error: ProtocolError | OSError | None = None  # why the last move failed, if it did
        self._conn: http.client.HTTPConnection | None = None
        self._opening: Opening | None = None  # what the session was started with: a move opens it again
        self._mover: threading.Thread | None = None
        self._moved: HttpSessionClient | None = None  # the session opened elsewhere, once the mover has it

    def _connection(self) -> http.client.HTTPConnection:
        if self._conn is None:
            cls = http.client.HTTPSConnection if self.scheme == "https" else http.client.HTTPConnection
            self._conn = cls(self.host, self.port, timeout=self.timeout)
        return self._conn

    def request(self, method: str, path: str, msg: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        """One call; returns (HTTP status, decoded reply). Reconnects once if the kept-alive socket was closed."""
        body = b"" if msg is None else codec.packb(msg)
        headers = {"content-type": P.MSGPACK, "accept": P.MSGPACK}
        if self.token:
            headers["authorization"] = f"Bearer {self.token}"
        if self.secret is not None:
            headers[P.SECRET_HEADER] = self.secret
        for attempt in (0, 1):
            conn = self._connection()
            try:
                conn.request(method, path, body=body, headers=headers)
                response = conn.getresponse()
                data = response.read()
                break
            except (http.client.RemoteDisconnected, ConnectionResetError, BrokenPipeError):
                self._conn = None
                conn.close()
                if attempt:
                    raise
        ctype = response.getheader("content-type", "")
        if P.MSGPACK not in ctype:
            import json

            try:
                return response.status, json.loads(data)
            except ValueError:
                raise ProtocolError("bad_message", f"HTTP {response.status} with an unreadable body") from None
        return response.status, codec.unpackb(data)

    def metadata(self) -> dict[str, Any]:
        _, reply = self.request("GET", P.HTTP_MODEL)
        return P.raise_if_error(reply)

    def start(
        self,
        prompt: dict[str, Any],
        frames: list[np.ndarray | bytes],
        timestamp: float,
        intrinsics: np.ndarray | None = None,
        poses: np.ndarray | None = None,
    ) -> dict[str, Any]:
        _, reply = self.request("POST", P.HTTP_SESSIONS, P.start_message(prompt, frames, timestamp, intrinsics, poses))
        P.raise_if_error(reply)
        self.session_id, self.secret = reply[P.F_SESSION_ID], reply[P.F_SECRET]
        self.epoch = reply.get(P.F_EPOCH, 0)
        self.seq = reply.get("result", {}).get(P.F_SEQ, 0)
        self._opening = Opening(prompt, list(frames), timestamp, intrinsics, poses)
        return reply

    def step(self, frames: list[np.ndarray | bytes], timestamp: float | None = None) -> dict[str, Any]:
        """A result or a dropped notice; raises ProtocolError for an error reply."""
        if self._moved is not None:
            self._finish_move()
        self.seq += 1
        ts = time.monotonic() if timestamp is None else timestamp
        path = f"{P.HTTP_SESSIONS}/{self.session_id}/step"
        _, reply = self.request("POST", path, P.step_message(frames, ts, self.seq, self.epoch))
        P.raise_if_error(reply)
        self.epoch = reply.get(P.F_EPOCH, self.epoch)
        notice = reply.get(P.R_MOVE)
        if notice is not None and self.follow_moves and self._opening is not None and self._mover is None:
            deadline = time.monotonic() + float(notice.get("deadline_s", 0.0))
            self._mover = threading.Thread(target=self._open_elsewhere, args=(deadline,), daemon=True)
            self._mover.start()
        return reply

    def _open_elsewhere(self, deadline: float) -> None:
        """On the mover thread: the same opening through a new connection, retried with the WebSocket client's
        backoff and rule (`connection.RETRY`: a balancer may still send a new session to the draining replica
        for a moment) until `deadline`."""
        other = HttpSessionClient(self.url, self.token, self.timeout, self.follow_moves)
        o = self._opening
        for delay in Backoff().delays():
            try:
                other.start(o.prompt, o.frames, o.timestamp, o.intrinsics, o.poses)
                self.move_error, self._moved = None, other
                return
            except ProtocolError as err:
                self.move_error = err
                if err.code not in RETRY:
                    return
            except OSError as err:
                self.move_error = err
            if time.monotonic() + delay > deadline:
                return
            time.sleep(delay)

    def _finish_move(self) -> None:
        """Go on with the session opened elsewhere and close the old one (its server is leaving anyway)."""
        other, self._moved, self._mover = self._moved, None, None
        try:
            self.close()
        except (ProtocolError, OSError):
            pass  # the draining server may be gone already: nothing of the old session is needed
        self.session_id, self.secret, self.epoch, self.seq = other.session_id, other.secret, other.epoch, other.seq
        self._conn, other._conn = other._conn, None
        self.moves += 1

    def close(self) -> None:
        """Close the session, and one that a move under way has opened elsewhere meanwhile."""
        mover, self._mover = self._mover, None
        if mover is not None:
            mover.join(self.timeout)  # bounded by the move's deadline
        moved, self._moved = self._moved, None
        try:
            if moved is not None:
                moved.close()
            if self.session_id is not None:
                self.request("DELETE", f"{P.HTTP_SESSIONS}/{self.session_id}")
        finally:
            self.session_id = self.secret = None
            if self._conn is not None:
                self._conn.close()
                self._conn = None
