"""Bearer-token authentication: the ASGI middleware for HTTP, and the check the WebSocket handshake uses.

With `--token` set, every HTTP request needs `Authorization: Bearer <token>`; a request without it is
answered `unauthorized` (401) before any route runs. WebSocket handshakes pass the middleware: the stream
connection checks the header itself so it can answer with a protocol error message before closing.
Tokens are compared in constant time.
"""

from __future__ import annotations

import hmac
import json

from starlette.types import ASGIApp, Receive, Scope, Send
from uss_client.protocol import ProtocolError


def bearer_ok(header: str | None, token: str | None) -> bool:
    """True when no token is required, or `header` is 'Bearer <token>' (constant-time comparison)."""
    if token is None:
        return True
    if not header or not header.startswith("Bearer "):
        return False
    return hmac.compare_digest(header[len("Bearer ") :].encode(), token.encode())


class BearerAuth:
    """Pure ASGI middleware: with a token set, every HTTP request needs `Authorization: Bearer <token>`.

    WebSocket handshakes pass through: the stream handler answers them with a structured error message. Paths
    under `exempt` (the operator console) check the token themselves: a browser logs in with a cookie.
    """

    def __init__(self, app: ASGIApp, token: str | None, exempt: str | None = None) -> None:
        self.app = app
        self.token = token
        self.exempt = exempt

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        own_check = self.exempt is not None and (path == self.exempt or path.startswith(self.exempt + "/"))
        if scope["type"] == "http" and self.token is not None and not own_check:
            headers = dict(scope.get("headers") or [])
            header = headers.get(b"authorization", b"").decode("latin-1")
            if not bearer_ok(header, self.token):
                err = ProtocolError("unauthorized", "this server needs 'Authorization: Bearer <token>'")
                body = json.dumps(err.to_message()).encode()
                await send(
                    {
                        "type": "http.response.start",
                        "status": err.http_status,
                        "headers": [(b"content-type", b"application/json"), (b"www-authenticate", b"Bearer")],
                    }
                )
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)
