"""HTTP transport: the WebSocket protocol's messages as request and response bodies, plus health and metrics.

Bodies are msgpack (Content-Type: application/msgpack) or JSON (application/json; arrays as nested lists,
so only sensible for small messages). A reply is JSON when the Accept header asks for it (or, without an
Accept preference, when the request was JSON), msgpack otherwise. Calls on a session carry its secret in
the X-USS-Session-Secret header. Errors are {code, message} with the code's HTTP status.
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np
from fastapi import APIRouter, Header, Request
from fastapi.responses import JSONResponse, Response
from uss_client import codec
from uss_client import protocol as P
from uss_client.protocol import ProtocolError

from uss_serve.metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE
from uss_serve.sessions import Session, SessionManager

router = APIRouter()

_BODY_DOC = {
    "requestBody": {
        "required": False,
        "description": "A protocol message (docs/PROTOCOL.md) as msgpack with openpi-style arrays, or JSON with "
        "arrays as nested lists. The 'type' field may be left out: the route implies it.",
        "content": {
            P.MSGPACK: {"schema": {"type": "string", "format": "binary"}},
            "application/json": {"schema": {"type": "object"}},
        },
    }
}
_ERRORS = {
    status: {
        "description": ", ".join(code for code, (s, _) in P.ERROR_CODES.items() if s == status) + ": {code, message}"
    }
    for status in sorted({s for s, _ in P.ERROR_CODES.values()})
}


# --- encoding --------------------------------------------------------------------------------------------


def reply_format(request: Request) -> str:
    """'json' or 'msgpack' for the reply, from Accept, then the request's Content-Type; JSON by default."""
    accept = request.headers.get("accept", "")
    if "msgpack" in accept:
        return "msgpack"
    if "application/json" in accept:
        return "json"
    ctype = request.headers.get("content-type", "")
    return "msgpack" if "msgpack" in ctype else "json"


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    return value


def encode_reply(request: Request, msg: dict[str, Any], status: int = 200) -> Response:
    if reply_format(request) == "msgpack":
        return Response(codec.packb(msg), status_code=status, media_type=P.MSGPACK)
    return JSONResponse(_jsonable(msg), status_code=status)


def error_response(request: Request, err: ProtocolError) -> Response:
    manager = getattr(request.app.state, "manager", None)
    if manager is not None:
        manager.metrics.errors.labels(code=err.code).inc()
    return encode_reply(request, err.to_message(), status=err.http_status)


async def read_message(request: Request, kind: str) -> dict[str, Any]:
    """The request body as a protocol message of type `kind` (an empty body is an empty message)."""
    manager: SessionManager = request.app.state.manager
    limit = manager.settings.max_payload_bytes
    manager.metrics.requests.labels(transport="http", type=kind).inc()
    if not manager.ready:
        raise ProtocolError("not_ready", "the model is still warming up; retry in a moment")
    length = request.headers.get("content-length", "")
    if length.isdigit() and int(length) > limit:
        raise ProtocolError("payload_too_large", f"body of {length} bytes; the limit is {limit} bytes")
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise ProtocolError("payload_too_large", f"body over the limit of {limit} bytes")
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if not body:
        msg: Any = {}
    elif ctype in (P.MSGPACK, "application/x-msgpack"):
        try:
            msg = codec.unpackb(bytes(body), max_bytes=limit)
        except codec.CodecError as exc:
            code = "bad_array" if "array" in str(exc) or "dtype" in str(exc) else "bad_message"
            raise ProtocolError(code, str(exc)) from None
    elif ctype == "application/json":
        try:
            msg = json.loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
            raise ProtocolError("bad_message", "body is not valid JSON") from None
    else:
        raise ProtocolError("bad_message", f"Content-Type must be {P.MSGPACK} or application/json, got {ctype!r:.60}")
    if not isinstance(msg, dict):
        raise ProtocolError("bad_message", f"body must be a map (a protocol message), got {type(msg).__name__}")
    if msg.setdefault(P.F_TYPE, kind) != kind:
        raise ProtocolError("unknown_type", f"this route takes {kind!r} messages, the body says {msg[P.F_TYPE]!r:.40}")
    return msg


def _session(request: Request, session_id: str, secret: str | None) -> Session:
    if secret is None:
        raise ProtocolError(
            "missing_field", f"calls on a session need the {P.SECRET_HEADER} header (the secret from the start reply)"
        )
    return request.app.state.manager.get(session_id, secret)


# --- routes ----------------------------------------------------------------------------------------------

SecretHeader = Header(None, alias=P.SECRET_HEADER, description="the session's secret, from the start reply")


@router.post(
    P.HTTP_SESSIONS,
    status_code=201,
    openapi_extra=_BODY_DOC,
    responses=_ERRORS,
    summary="Start a session (start message) and step its first frames",
)
async def create_session(request: Request) -> Response:
    received = time.perf_counter()
    msg = await read_message(request, P.START)
    _, reply = await request.app.state.manager.start(msg, received)
    return encode_reply(request, reply, status=201)


@router.post(
    P.HTTP_SESSIONS + "/{session_id}/step",
    openapi_extra=_BODY_DOC,
    responses=_ERRORS,
    summary="Step: frames -> waypoints, presence, velocity (or a dropped notice)",
)
async def step_session(request: Request, session_id: str, secret: str | None = SecretHeader) -> Response:
    received = time.perf_counter()
    session = _session(request, session_id, secret)
    msg = await read_message(request, P.STEP)
    return encode_reply(request, await request.app.state.manager.step(session, msg, received))


@router.post(
    P.HTTP_SESSIONS + "/{session_id}/prompt",
    openapi_extra=_BODY_DOC,
    responses=_ERRORS,
    summary="Re-prompt: a new prompt on new frames; starts a new epoch",
)
async def reprompt_session(request: Request, session_id: str, secret: str | None = SecretHeader) -> Response:
    received = time.perf_counter()
    session = _session(request, session_id, secret)
    msg = await read_message(request, P.PROMPT)
    return encode_reply(request, await request.app.state.manager.reprompt(session, msg, received))


@router.post(
    P.HTTP_SESSIONS + "/{session_id}/reset",
    openapi_extra=_BODY_DOC,
    responses=_ERRORS,
    summary="Reset: clear memory and plan, keep the prompt; starts a new epoch",
)
async def reset_session(request: Request, session_id: str, secret: str | None = SecretHeader) -> Response:
    session = _session(request, session_id, secret)
    msg = await read_message(request, P.RESET)
    return encode_reply(request, await request.app.state.manager.reset(session, msg))


@router.delete(P.HTTP_SESSIONS + "/{session_id}", responses=_ERRORS, summary="Close a session")
async def close_session(request: Request, session_id: str, secret: str | None = SecretHeader) -> Response:
    session = _session(request, session_id, secret)
    await read_message(request, P.CLOSE)
    request.app.state.manager.close(session)
    return encode_reply(request, {P.F_TYPE: P.CLOSED, P.F_SESSION_ID: session.id})


@router.get(P.HTTP_MODEL, summary="Model metadata: the same map a WebSocket client gets first")
async def model_metadata(request: Request) -> Response:
    return encode_reply(request, request.app.state.manager.metadata())


@router.get("/v2/health/live", summary="Liveness: the process answers")
async def live() -> JSONResponse:
    return JSONResponse({"live": True})


@router.get(
    "/v2/health/ready",
    summary="Readiness: 200 once the model is loaded and warmed up, else 503",
    responses={503: {"description": "not_ready: {code, message}"}},
)
async def ready(request: Request) -> Response:
    if not request.app.state.manager.ready:
        return error_response(request, ProtocolError("not_ready", "the model is still warming up"))
    return JSONResponse({"ready": True})


@router.get("/metrics", summary="Prometheus metrics (text exposition format)")
async def metrics(request: Request) -> Response:
    manager: SessionManager = request.app.state.manager
    manager.metrics.queue_depth.set(manager.worker.depth)
    return Response(manager.metrics.render(), media_type=METRICS_CONTENT_TYPE)
