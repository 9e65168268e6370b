"""HTTP routes of the protocol: a session's messages as request and response bodies, and the model metadata.

Each route carries one protocol message (docs/PROTOCOL.md) and answers with the reply the WebSocket would
send; bodies and errors are encoded by `http_codec`. Calls on a session carry its secret in the
X-USS-Session-Secret header.
"""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Header, Request
from fastapi.responses import Response
from uss_client import protocol as P
from uss_client.protocol import ProtocolError

from uss_serve.http_codec import encode_reply, read_body_message
from uss_serve.protocol_operations import ProtocolOperations
from uss_serve.session import Session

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
SecretHeader = Header(None, alias=P.SECRET_HEADER, description="the session's secret, from the start reply")


def _ops(request: Request) -> ProtocolOperations:
    return request.app.state.operations


async def read_message(request: Request, kind: str) -> dict[str, Any]:
    """The request body as a protocol message of type `kind`, counted; refused until the model is warmed up."""
    ops = _ops(request)
    ops.metrics.requests.labels(transport="http", type=kind).inc()
    ops.require_ready()
    return await read_body_message(request, kind, ops.settings.max_payload_bytes)


def _session(request: Request, session_id: str, secret: str | None) -> Session:
    if secret is None:
        raise ProtocolError(
            "missing_field", f"calls on a session need the {P.SECRET_HEADER} header (the secret from the start reply)"
        )
    return _ops(request).sessions.get(session_id, secret)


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
    session, reply = await _ops(request).start(msg, received)
    session.over_http = True
    return encode_reply(request, reply, status=201)


@router.post(
    P.HTTP_SESSIONS + "/{session_id}/step",
    openapi_extra=_BODY_DOC,
    responses=_ERRORS,
    summary="Step: frames -> waypoints, presence, velocity (or a dropped notice); while the server drains, with a "
    "move notice",
)
async def step_session(request: Request, session_id: str, secret: str | None = SecretHeader) -> Response:
    received = time.perf_counter()
    session = _session(request, session_id, secret)
    msg = await read_message(request, P.STEP)
    ops = _ops(request)
    reply = await ops.step(session, msg, received)
    notice = ops.move_notice()  # a draining server: the client opens its session elsewhere and closes this one
    if notice is not None:
        reply = {**reply, P.R_MOVE: notice}
    return encode_reply(request, reply)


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
    return encode_reply(request, await _ops(request).reprompt(session, msg, received))


@router.post(
    P.HTTP_SESSIONS + "/{session_id}/reset",
    openapi_extra=_BODY_DOC,
    responses=_ERRORS,
    summary="Reset: clear memory and plan, keep the prompt; starts a new epoch",
)
async def reset_session(request: Request, session_id: str, secret: str | None = SecretHeader) -> Response:
    session = _session(request, session_id, secret)
    msg = await read_message(request, P.RESET)
    return encode_reply(request, await _ops(request).reset(session, msg))


@router.delete(P.HTTP_SESSIONS + "/{session_id}", responses=_ERRORS, summary="Close a session")
async def close_session(request: Request, session_id: str, secret: str | None = SecretHeader) -> Response:
    session = _session(request, session_id, secret)
    await read_message(request, P.CLOSE)
    _ops(request).sessions.close(session)
    return encode_reply(request, {P.F_TYPE: P.CLOSED, P.F_SESSION_ID: session.id})


@router.get(P.HTTP_MODEL, summary="Model metadata: the same map a WebSocket client gets first")
async def model_metadata(request: Request) -> Response:
    version = P.negotiated_version(request.headers.get(P.PROTOCOL_HEADER))
    return encode_reply(request, _ops(request).metadata(version))
