"""The OpenAPI document as the server behaves: every route's body, required fields, headers and replies.

FastAPI's own document knows nothing of the protocol (the routes read their bodies themselves, in JSON or
msgpack), so this module writes each operation's request body, parameters and responses from the protocol's
definitions, with the served model's sizes (the number of views) filled in. The rule for errors is the
protocol's: a request that breaks this schema is answered 400; one that fits it but cannot be served (a box
off its frame, frames of unequal rows, a text over the text tower's token budget) is answered 422; both as
the one error schema, {type: "error", code, message}.

msgpack bodies take the same maps as JSON ones; there arrays may also be openpi ndarray maps and a frame may
be the bytes of a JPEG (docs/PROTOCOL.md, "Encoding"), which JSON Schema cannot state.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from uss_client import protocol as P

from uss_serve.step_parsing import MAX_FRAME_SIDE
from uss_serve.tokenizer import MAX_PROMPT_CHARS

MEDIA_TYPES = ("application/json", P.MSGPACK)
METRICS_MEDIA_TYPE = "text/plain"
_REF = "#/components/schemas/"


def _ref(name: str) -> dict[str, Any]:
    return {"$ref": _REF + name}


INTEGER = {"type": "integer", "minimum": P.INT_RANGE[0], "maximum": P.INT_RANGE[1]}
FLOAT32 = {"type": "number", "minimum": -P.F32_MAX, "maximum": P.F32_MAX}


def _numbers(count: int, number: dict[str, Any] | None = None) -> dict[str, Any]:
    return {"type": "array", "items": number or {"type": "number"}, "minItems": count, "maxItems": count}


def _rows(rows: int, width: int) -> dict[str, Any]:
    """A float32 [rows, width] array as nested lists."""
    return {"type": "array", "items": _numbers(width, FLOAT32), "minItems": rows, "maxItems": rows}


def _message(kind: str, properties: dict[str, Any], required: list[str], doc: str) -> dict[str, Any]:
    """A protocol message; on HTTP its `type` may be left out (the route implies it). Other fields are ignored."""
    return {
        "type": "object",
        "description": doc,
        "properties": {
            P.F_TYPE: {"const": kind, "description": "may be left out: the route implies it"},
            **properties,
        },
        "required": required,
    }


def _reply(kind: str, properties: dict[str, Any], doc: str) -> dict[str, Any]:
    """A reply's schema: every property is sent, except the move notice a draining server adds to step replies."""
    return {
        "type": "object",
        "description": doc,
        "properties": {P.F_TYPE: {"const": kind}, **properties},
        "required": [P.F_TYPE, *(name for name in properties if name != P.R_MOVE)],
    }


def component_schemas(views: int) -> dict[str, dict[str, Any]]:
    """Every message of the HTTP routes as JSON Schema (2020-12, as OpenAPI 3.1 takes it)."""
    view = {"type": "integer", "minimum": 0, "maximum": views - 1, "default": 0, "description": "the prompted view"}
    pixel = {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255}, "minItems": 3, "maxItems": 3}
    side = {"minItems": 1, "maxItems": MAX_FRAME_SIDE}
    frame = {
        "type": "array",
        "description": "uint8 RGB [H, W, 3] as nested lists (all rows of one length, else 422 bad_shape); in msgpack "
        "also an openpi ndarray map or the bytes of a JPEG",
        "items": {"type": "array", "items": pixel, **side},
        **side,
    }
    frames = {
        "type": "array",
        "items": _ref("Frame"),
        "minItems": views,
        "maxItems": views,
        "description": "one per view",
    }
    timestamp = {"type": "number", "description": "seconds on the robot's monotonic clock, when the frames were taken"}
    opening = {P.F_PROMPT: _ref("Prompt"), P.F_FRAMES: frames, P.F_TIMESTAMP: timestamp}
    timing = {"type": "object", "additionalProperties": {"type": "number"}, "description": "milliseconds"}
    result = {
        P.F_EPOCH: {"type": "integer"},
        P.F_SEQ: {"type": "integer"},
        P.F_TIMESTAMP: {"type": "number"},
        P.R_WAYPOINTS: {"type": "array", "items": _numbers(2), "description": "robot frame, metres"},
        P.R_PRESENCE: {"type": "array", "items": {"type": "number"}, "minItems": views, "maxItems": views},
        P.R_VELOCITY: {**_numbers(3), "description": "vx m/s, vy m/s, yaw rate rad/s"},
        P.R_PLAN: {"type": "array", "items": _numbers(2)},
        P.R_FALLBACK: {"type": "boolean"},
        P.R_HOLD: {
            "enum": [None, P.HOLD_NO_TARGET, P.HOLD_CONSOLE_STOP],
            "description": "why the velocity is held at zero (the operator console's Stop), or null",
        },
        P.R_DROPPED: {"type": "integer"},
        P.R_TIMING: timing,
        P.R_MOVE: _ref("Move"),
    }
    prompt_type = {"enum": list(P.PROMPT_TYPES)}
    return {
        "Frame": frame,
        **_prompt_schemas(view, side),
        **_request_schemas(views, frames, opening, timestamp),
        **_reply_schemas(result, prompt_type),
    }


def _prompt_schemas(view: dict, side: dict) -> dict[str, dict[str, Any]]:
    """The four prompt types and their union."""
    return {
        "TextPrompt": {
            "type": "object",
            "properties": {
                P.F_TYPE: {"const": "text"},
                P.P_TEXT: {
                    "type": "string",
                    "minLength": 1,
                    "maxLength": MAX_PROMPT_CHARS,
                    "description": "a description of the target; it must also fit the text tower's BPE token "
                    "budget (metadata limits.max_text_tokens) and hold more than whitespace, else 422 bad_text",
                },
            },
            "required": [P.F_TYPE, P.P_TEXT],
        },
        "PointPrompt": {
            "type": "object",
            "properties": {
                P.F_TYPE: {"const": "point"},
                P.P_POINT: {**_numbers(2), "description": "[x, y] pixels; off the prompted frame: 422 bad_point"},
                P.P_VIEW: view,
            },
            "required": [P.F_TYPE, P.P_POINT],
        },
        "BoxPrompt": {
            "type": "object",
            "properties": {
                P.F_TYPE: {"const": "box"},
                P.P_BOX: {**_numbers(4), "description": "[x1, y1, x2, y2] pixels; empty or off the frame: 422 bad_box"},
                P.P_VIEW: view,
            },
            "required": [P.F_TYPE, P.P_BOX],
        },
        "MaskPrompt": {
            "type": "object",
            "properties": {
                P.F_TYPE: {"const": "mask"},
                P.P_MASK: {
                    "type": "array",
                    "items": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255}, **side},
                    **side,
                    "description": "uint8 [H, W] as nested lists, nonzero = target, the prompted frame's size (in "
                    "msgpack also an ndarray map or PNG bytes); another size or an empty mask: 422 bad_mask",
                },
                P.P_VIEW: view,
            },
            "required": [P.F_TYPE, P.P_MASK],
        },
        "Prompt": {
            "oneOf": [_ref("TextPrompt"), _ref("PointPrompt"), _ref("BoxPrompt"), _ref("MaskPrompt")],
            "discriminator": {"propertyName": P.F_TYPE},
        },
    }


def _request_schemas(views: int, frames: dict, opening: dict, timestamp: dict) -> dict[str, dict[str, Any]]:
    """What a client sends: the session's opening, its steps, a new prompt, a reset and the close."""
    return {
        "Start": _message(
            P.START,
            {
                **opening,
                P.F_SEQ: {**INTEGER, "default": 0},
                P.F_INTRINSICS: {
                    **_rows(views, 4),
                    "description": "(fx, fy, cx, cy) per view in the frames' pixels, with poses; fx, fy <= 0: 422",
                },
                P.F_POSES: {
                    **_rows(views, 7),
                    "description": "camera-in-robot (x, y, z m, qw, qx, qy, qz) per view, with intrinsics; a "
                    "quaternion not of unit length: 422 bad_geometry",
                },
            },
            [P.F_PROMPT, P.F_FRAMES, P.F_TIMESTAMP],
            "open a session on the frames the prompt was given on (they are its first step)",
        )
        | {"dependentRequired": {P.F_INTRINSICS: [P.F_POSES], P.F_POSES: [P.F_INTRINSICS]}},
        "Step": _message(
            P.STEP,
            {
                P.F_FRAMES: frames,
                P.F_TIMESTAMP: timestamp,
                P.F_SEQ: {**INTEGER, "description": "grows within an epoch (409 out_of_order otherwise)"},
                P.F_EPOCH: {**INTEGER, "description": "the session's epoch (409 stale_epoch if older)"},
                P.F_LAST_RTT: {
                    "type": "number",
                    "minimum": 0,
                    "description": "optional: the client's round trip of its previous step, milliseconds",
                },
            },
            [P.F_FRAMES, P.F_TIMESTAMP, P.F_SEQ, P.F_EPOCH],
            "frames in, a command out",
        ),
        "Reprompt": _message(P.PROMPT, opening, [P.F_PROMPT, P.F_FRAMES, P.F_TIMESTAMP], "a new prompt, a new epoch"),
        "Reset": _message(P.RESET, {}, [], "forget memory, plan and command; keep the prompt"),
        "Close": _message(P.CLOSE, {}, [], "end the session"),
    }


def _reply_schemas(result: dict, prompt_type: dict) -> dict[str, dict[str, Any]]:
    """What the server answers, on every route, errors included."""
    return {
        "Result": _reply(P.RESULT, result, "one step's plan and command"),
        "Dropped": _reply(
            P.DROPPED,
            {
                P.F_SEQ: {"type": "integer"},
                P.F_EPOCH: {"type": "integer"},
                P.R_DROPPED: {"type": "integer"},
                P.R_MOVE: _ref("Move"),
            },
            "a newer step of the session overtook this one before it was stepped",
        ),
        "Move": _reply(
            P.MOVE,
            {"reason": {"const": "draining"}, "deadline_s": {"type": "number", "minimum": 0}},
            "only in a step reply while the server drains: open the session elsewhere (a new POST /v1/sessions "
            "through the balancer) within deadline_s seconds and close this one",
        ),
        "Session": _reply(
            P.SESSION,
            {
                P.F_SESSION_ID: {"type": "string"},
                P.F_SECRET: {"type": "string", "description": "send it as the X-USS-Session-Secret header"},
                P.F_EPOCH: {"type": "integer"},
                "prompt_type": prompt_type,
                "result": _ref("Result"),
            },
            "the new session and the result of its first frames",
        ),
        "Prompted": _reply(
            P.PROMPTED,
            {P.F_EPOCH: {"type": "integer"}, "prompt_type": prompt_type, "result": _ref("Result")},
            "the new epoch and the result of the prompt's frames",
        ),
        "ResetDone": _reply(P.RESET_DONE, {P.F_EPOCH: {"type": "integer"}}, "the new epoch"),
        "Closed": _reply(P.CLOSED, {P.F_SESSION_ID: {"type": "string"}}, "the session has ended"),
        "Metadata": _reply(
            P.METADATA,
            {
                "protocol_version": {"type": "integer"},
                "server_version": {"type": "string"},
                "model": {"type": "object"},
                "views": {"type": "integer", "minimum": 1},
                "input_size": _numbers(2),
                "num_waypoints": {"type": "integer"},
                "waypoint_dt": {"type": "number"},
                "memory_length": {"type": "integer"},
                "prompt_types": {"type": "array", "items": prompt_type},
                "frame_formats": {"type": "array", "items": {"type": "string"}},
                "limits": {"type": "object"},
                "device": {"type": "string"},
                "batch_max": {"type": "integer"},
                "auth": {"type": "boolean"},
            },
            "the served model, its sizes and the server's limits",
        ),
        "Error": _reply(
            P.ERROR,
            {"code": {"enum": list(P.ERROR_CODES)}, "message": {"type": "string", "description": "what was expected"}},
            "every failure, on every route; never a traceback",
        ),
        "Live": {"type": "object", "properties": {"live": {"const": True}}, "required": ["live"]},
        "Ready": {"type": "object", "properties": {"ready": {"const": True}}, "required": ["ready"]},
    }


def _content(schema: dict[str, Any]) -> dict[str, Any]:
    return {media: {"schema": schema} for media in MEDIA_TYPES}


def _errors(statuses: set[int]) -> dict[str, Any]:
    """The error replies of an operation, each status described by the codes that carry it."""
    out = {}
    for status in sorted(statuses):
        codes = ", ".join(code for code, (s, _) in P.ERROR_CODES.items() if s == status)
        out[str(status)] = {"description": codes, "content": _content(_ref("Error"))}
    return out


def _body(schema: str, required: bool) -> dict[str, Any]:
    return {
        "required": required,
        "description": "a protocol message (docs/PROTOCOL.md) as JSON, arrays as nested lists, or as msgpack",
        "content": _content(_ref(schema)),
    }


_SECRET = {
    "name": P.SECRET_HEADER,
    "in": "header",
    "required": True,
    "schema": {"type": "string"},
    "description": "the session's secret, from the start reply (400 missing_field without it)",
}
_SESSION_ID = {"name": "session_id", "in": "path", "required": True, "schema": {"type": "string"}}


def _operations(auth: bool) -> dict[tuple[str, str], dict[str, Any]]:
    """Each route's body, parameters and replies; statuses are those the route can answer."""
    token = {401} if auth else set()
    every = {413, 500, 503} | token  # body too large, a server failure, not warmed up (or draining)
    opening = every | {400, 409, 422, 429}
    on_session = every | {400, 404, 409, 410, 422, 429}
    session_path = P.HTTP_SESSIONS + "/{session_id}"

    def ok(status: str, *schemas: str, description: str) -> dict[str, Any]:
        schema = _ref(schemas[0]) if len(schemas) == 1 else {"oneOf": [_ref(s) for s in schemas]}
        return {status: {"description": description, "content": _content(schema)}}

    def on(path_params: bool, body: str | None, required: bool, replies: dict, errors: set[int]) -> dict[str, Any]:
        op: dict[str, Any] = {"parameters": [_SESSION_ID, _SECRET] if path_params else [], "responses": replies}
        op["responses"].update(_errors(errors))
        if body is not None:
            op["requestBody"] = _body(body, required)
        return op

    return {
        (P.HTTP_SESSIONS, "post"): on(False, "Start", True, ok("201", "Session", description="session"), opening),
        (session_path + "/step", "post"): on(
            True, "Step", True, ok("200", "Result", "Dropped", description="result, or dropped"), on_session
        ),
        (session_path + "/prompt", "post"): on(
            True, "Reprompt", True, ok("200", "Prompted", description="prompted"), on_session
        ),
        (session_path + "/reset", "post"): on(
            True, "Reset", False, ok("200", "ResetDone", description="reset"), on_session
        ),
        (session_path, "delete"): on(True, "Close", False, ok("200", "Closed", description="closed"), on_session),
        (P.HTTP_MODEL, "get"): on(False, None, False, ok("200", "Metadata", description="metadata"), token),
        ("/v2/health/live", "get"): {
            "responses": {"200": {"description": "live", "content": {"application/json": {"schema": _ref("Live")}}}}
            | _errors(token)
        },
        ("/v2/health/ready", "get"): {
            "responses": {"200": {"description": "ready", "content": {"application/json": {"schema": _ref("Ready")}}}}
            | _errors({503} | token)
        },
        ("/metrics", "get"): {
            "responses": {
                "200": {
                    "description": "Prometheus text exposition format",
                    "content": {METRICS_MEDIA_TYPE: {"schema": {"type": "string"}}},
                }
            }
            | _errors(token)
        },
    }


def build_openapi(app: FastAPI, views: int, auth: bool) -> dict[str, Any]:
    """FastAPI's document (paths, summaries, the description) with every operation's contract written in."""
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    operations = _operations(auth)
    for (path, method), contract in operations.items():
        op = doc["paths"][path][method]
        op.pop("requestBody", None)
        op.update(contract)
    missing = {(p, m) for p, ms in doc["paths"].items() for m in ms} - set(operations)
    if missing:  # a route without a written contract would be documented as FastAPI guesses it
        raise RuntimeError(f"routes without an OpenAPI contract: {sorted(missing)}")
    doc["components"] = {"schemas": component_schemas(views)}
    if auth:
        doc["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
        doc["security"] = [{"bearer": []}]
    return doc


def install(app: FastAPI, views: int, auth: bool) -> None:
    """Serve this document at /openapi.json (built once, on first request)."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = build_openapi(app, views, auth)
        return app.openapi_schema

    app.openapi = openapi
