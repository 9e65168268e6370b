"""App factory and lifespan: the long-lived objects are built once and kept on `app.state`.

Order at start: the engine is loaded (by the CLI, so load errors exit before binding; or here), the app
accepts connections at once (liveness answers), the warm-up runs on the inference worker, and only then
does readiness turn 200 and sessions open. `on_ready(engine, seconds)` lets the CLI print its line.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import Callable

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Receive, Scope, Send
from uss_client import protocol as P
from uss_client.protocol import ProtocolError

from uss_serve import __version__, http_api, ws
from uss_serve.engine import Engine
from uss_serve.errors import internal_error
from uss_serve.metrics import Metrics
from uss_serve.sessions import SessionManager
from uss_serve.settings import Settings

log = logging.getLogger("uss_serve")

_DESCRIPTION = f"""USS embodied visual tracking: camera frames and a target prompt (text, point, box or mask) in,
waypoints and a velocity command out. Protocol version {P.PROTOCOL_VERSION}; docs/PROTOCOL.md has every message.

The streaming API is the WebSocket `{P.WS_PATH}` (msgpack); the HTTP routes below carry the same messages."""


class BearerAuth:
    """Pure ASGI middleware: with a token set, every HTTP request needs `Authorization: Bearer <token>`.

    WebSocket handshakes pass through: the stream handler answers them with a structured error message.
    """

    def __init__(self, app: ASGIApp, token: str | None) -> None:
        self.app = app
        self.token = token

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and self.token is not None:
            headers = dict(scope.get("headers") or [])
            header = headers.get(b"authorization", b"").decode("latin-1")
            if not ws.bearer_ok(header, self.token):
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


def create_app(
    settings: Settings | None = None,
    engine: Engine | None = None,
    on_ready: Callable[[Engine, float], None] | None = None,
) -> FastAPI:
    settings = settings or Settings()
    if engine is None:
        engine = Engine(settings.model, settings.device, settings.intra_op_threads)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        metrics = Metrics()
        manager = SessionManager(engine, settings, metrics)
        app.state.manager = manager
        manager.start_reaper()

        async def warm_up() -> None:
            try:
                seconds = await manager.worker.submit(fn=engine.warm_up)
            except Exception as exc:
                internal_error(exc, "warm-up")
                return
            manager.ready = True
            metrics.ready.set(1)
            if on_ready is not None:
                on_ready(engine, seconds)

        warming = asyncio.create_task(warm_up())
        try:
            yield
        finally:
            warming.cancel()
            await manager.shutdown()

    app = FastAPI(title="uss-serve", version=__version__, description=_DESCRIPTION, lifespan=lifespan)
    app.include_router(http_api.router)
    app.include_router(ws.router)
    app.add_middleware(BearerAuth, token=settings.token)

    @app.exception_handler(ProtocolError)
    async def protocol_error(request: Request, exc: ProtocolError):
        return http_api.error_response(request, exc)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        if exc.status_code == 405:
            err = ProtocolError("method_not_allowed", f"{request.method} is not allowed on {request.url.path[:80]}")
        elif exc.status_code == 404:
            err = ProtocolError("not_found", f"no route {request.url.path[:80]} (see /docs)")
        else:
            err = ProtocolError("bad_message", str(exc.detail)[:200])
        return http_api.error_response(request, err)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        first = exc.errors()[0] if exc.errors() else {}
        where = ".".join(str(x) for x in first.get("loc", ()))
        return http_api.error_response(request, ProtocolError("bad_field", f"{where}: {first.get('msg', 'invalid')}"))

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception):
        return http_api.error_response(request, internal_error(exc, f"{request.method} {request.url.path[:80]}"))

    return app
