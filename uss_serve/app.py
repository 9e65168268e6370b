"""App factory and lifespan: the long-lived objects are built once and kept on `app.state`.

Order at start: the engine is loaded (by the CLI, so load errors exit before binding; or here), the app
accepts connections at once (liveness answers), the warm-up runs on the inference worker, and only then
does readiness turn 200 and sessions open. `on_ready(engine, seconds)` lets the CLI print its line.

`app.state` holds, for the lifetime of the app: `settings`, `engine`, `metrics`, `worker` (the inference
thread), `sessions` (the SessionManager) and `operations` (what the transports call). Every error reaches a
client as {code, message} through the handlers installed here.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from uss_client import protocol as P
from uss_client.protocol import ProtocolError

from uss_serve import __version__, console, http_monitoring, http_sessions, openapi_contract, ws_stream
from uss_serve.auth import BearerAuth
from uss_serve.engine import Engine
from uss_serve.errors import internal_error
from uss_serve.http_codec import error_response
from uss_serve.inference_worker import InferenceWorker
from uss_serve.metrics import Metrics
from uss_serve.protocol_operations import ProtocolOperations
from uss_serve.session_manager import SessionManager
from uss_serve.settings import Settings

log = logging.getLogger("uss_serve")

_DESCRIPTION = f"""USS embodied visual tracking: camera frames and a target prompt (text, point, box or mask) in,
waypoints and a velocity command out. Protocol version {P.PROTOCOL_VERSION}; docs/PROTOCOL.md has every message.

The streaming API is the WebSocket `{P.WS_PATH}` (msgpack); the HTTP routes below carry the same messages."""


def create_app(
    settings: Settings | None = None,
    engine: Engine | None = None,
    on_ready: Callable[[Engine, float], None] | None = None,
) -> FastAPI:
    settings = settings or Settings()
    if engine is None:
        engine = Engine(settings.model, settings.device, settings.intra_op_threads)
    app = FastAPI(
        title="uss-serve",
        version=__version__,
        description=_DESCRIPTION,
        lifespan=_lifespan(settings, engine, on_ready),
    )
    app.include_router(http_sessions.router)
    app.include_router(http_monitoring.router)
    app.include_router(ws_stream.router)
    console.install(app)
    app.add_middleware(BearerAuth, token=settings.token, exempt=console.PREFIX)
    _add_error_handlers(app)
    openapi_contract.install(app, engine.config.views, auth=settings.token is not None)
    return app


def _lifespan(settings: Settings, engine: Engine, on_ready: Callable[[Engine, float], None] | None):
    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        state = app.state
        state.settings, state.engine, state.metrics = settings, engine, Metrics()
        state.worker = InferenceWorker(engine, state.metrics, settings.batch_max)
        state.sessions = SessionManager(engine, settings, state.metrics, state.worker)
        state.operations = ProtocolOperations(engine, settings, state.metrics, state.sessions)
        state.sessions.start_reaper()
        warming = asyncio.create_task(_warm_up(state.operations, state.worker, on_ready))
        try:
            yield
        finally:
            warming.cancel()
            state.sessions.stop_reaper()
            await asyncio.get_running_loop().run_in_executor(None, state.worker.stop)

    return lifespan


async def _warm_up(
    ops: ProtocolOperations, worker: InferenceWorker, on_ready: Callable[[Engine, float], None] | None
) -> None:
    """Run every graph once on the worker; then the server is ready (a failed warm-up leaves it not ready)."""
    try:
        seconds = await worker.submit(fn=ops.engine.warm_up)
    except Exception as exc:
        internal_error(exc, "warm-up")
        return
    ops.ready = True
    ops.metrics.ready.set(1)
    if on_ready is not None:
        on_ready(ops.engine, seconds)


def _add_error_handlers(app: FastAPI) -> None:
    """One error schema for every route: {code, message} with the code's HTTP status, never a traceback."""

    @app.exception_handler(ProtocolError)
    async def protocol_error(request: Request, exc: ProtocolError):
        return error_response(request, exc)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        if exc.status_code == 405:
            err = ProtocolError("method_not_allowed", f"{request.method} is not allowed on {request.url.path[:80]}")
            # RFC 9110 (15.5.6): a 405 names the methods the route has; the router puts them in `Allow`.
            return error_response(request, err, headers=exc.headers)
        if exc.status_code == 404:
            err = ProtocolError("not_found", f"no route {request.url.path[:80]} (see /docs)")
        else:
            err = ProtocolError("bad_message", str(exc.detail)[:200])
        return error_response(request, err)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        first = exc.errors()[0] if exc.errors() else {}
        where = ".".join(str(x) for x in first.get("loc", ()))
        return error_response(request, ProtocolError("bad_field", f"{where}: {first.get('msg', 'invalid')}"))

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception):
        return error_response(request, internal_error(exc, f"{request.method} {request.url.path[:80]}"))
