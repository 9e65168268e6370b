"""HTTP bodies as protocol messages: reading a request body into a message, and writing a reply or an error.

Bodies are msgpack (Content-Type: application/msgpack) or JSON (application/json; arrays as nested lists,
so only sensible for small messages). A reply is JSON when the Accept header asks for it (or, without an
Accept preference, when the request was JSON), msgpack otherwise. Errors are {code, message} with the code's
HTTP status.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from fastapi import Request
from fastapi.responses import JSONResponse, Response
from uss_client import codec
from uss_client import protocol as P
from uss_client.protocol import ProtocolError

from uss_serve.errors import codec_error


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


def encode_reply(
    request: Request, msg: dict[str, Any], status: int = 200, headers: dict[str, str] | None = None
) -> Response:
    if reply_format(request) == "msgpack":
        return Response(codec.packb(msg), status_code=status, media_type=P.MSGPACK, headers=headers)
    return JSONResponse(_jsonable(msg), status_code=status, headers=headers)


def error_response(request: Request, err: ProtocolError, headers: dict[str, str] | None = None) -> Response:
    """The {code, message} reply with the code's HTTP status, counted in the metrics once the app has them."""
    metrics = getattr(request.app.state, "metrics", None)
    if metrics is not None:
        metrics.errors.labels(code=err.code).inc()
    return encode_reply(request, err.to_message(), status=err.http_status, headers=headers)


async def read_body_message(request: Request, kind: str, limit: int) -> dict[str, Any]:
    """The request body (at most `limit` bytes) as a protocol message of type `kind`; an empty body is an empty
    message, and a body without a 'type' field takes the route's."""
    body = await _read_body(request, limit)
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    msg = _decode(body, ctype, limit) if body else {}
    if not isinstance(msg, dict):
        raise ProtocolError("bad_message", f"body must be a map (a protocol message), got {type(msg).__name__}")
    if msg.setdefault(P.F_TYPE, kind) != kind:
        raise ProtocolError("unknown_type", f"this route takes {kind!r} messages, the body says {msg[P.F_TYPE]!r:.40}")
    return msg


async def _read_body(request: Request, limit: int) -> bytearray:
    """The body, refused as soon as its declared or streamed length passes `limit` bytes."""
    length = request.headers.get("content-length", "")
    if length.isdigit() and int(length) > limit:
        raise ProtocolError("payload_too_large", f"body of {length} bytes; the limit is {limit} bytes")
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise ProtocolError("payload_too_large", f"body over the limit of {limit} bytes")
    return body


def _decode(body: bytearray, ctype: str, limit: int) -> Any:
    if ctype in (P.MSGPACK, "application/x-msgpack"):
        try:
            return codec.unpackb(bytes(body), max_bytes=limit)
        except codec.CodecError as exc:
            raise codec_error(exc) from None
    if ctype == "application/json":
        try:
            return json.loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
            raise ProtocolError("bad_message", "body is not valid JSON") from None
    raise ProtocolError("bad_message", f"Content-Type must be {P.MSGPACK} or application/json, got {ctype!r:.60}")
