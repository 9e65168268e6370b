"""A blocking HTTP client for uss-serve's session routes (standard library only; msgpack bodies).

    client = HttpSessionClient("http://server:8000")
    reply = client.start(prompt, frames, timestamp)          # POST /v1/sessions
    reply = client.step(frames, timestamp)                   # POST /v1/sessions/{id}/step
    client.close()                                           # DELETE /v1/sessions/{id}

One keep-alive connection per client (one per thread). The same messages as the WebSocket; errors come back
as ProtocolError with the server's code.
"""

from __future__ import annotations

import http.client
import time
import urllib.parse
from typing import Any

import numpy as np

from uss_client import codec
from uss_client import protocol as P
from uss_client.protocol import ProtocolError


def http_base(url: str) -> tuple[str, str, int]:
    """(scheme, host, port) of http(s)://host:port (ws(s):// is accepted and converted)."""
    parsed = urllib.parse.urlsplit(url)
    scheme = {"ws": "http", "wss": "https"}.get(parsed.scheme, parsed.scheme)
    if scheme not in ("http", "https") or not parsed.hostname:
        raise ValueError(f"--server must be a URL like http://HOST:8000, got {url!r}")
    return scheme, parsed.hostname, parsed.port or (443 if scheme == "https" else 80)


class HttpSessionClient:
    def __init__(self, url: str, token: str | None = None, timeout: float = 30.0) -> None:
        self.scheme, self.host, self.port = http_base(url)
        self.token = token
        self.timeout = timeout
        self.session_id: str | None = None
        self.secret: str | None = None
        self.epoch = 0
        self.seq = 0
        self._conn: http.client.HTTPConnection | None = None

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
        return reply

    def step(self, frames: list[np.ndarray | bytes], timestamp: float | None = None) -> dict[str, Any]:
        """A result or a dropped notice; raises ProtocolError for an error reply."""
        self.seq += 1
        ts = time.monotonic() if timestamp is None else timestamp
        path = f"{P.HTTP_SESSIONS}/{self.session_id}/step"
        _, reply = self.request("POST", path, P.step_message(frames, ts, self.seq, self.epoch))
        P.raise_if_error(reply)
        self.epoch = reply.get(P.F_EPOCH, self.epoch)
        return reply

    def close(self) -> None:
        try:
            if self.session_id is not None:
                self.request("DELETE", f"{P.HTTP_SESSIONS}/{self.session_id}")
        finally:
            self.session_id = self.secret = None
            if self._conn is not None:
                self._conn.close()
                self._conn = None
