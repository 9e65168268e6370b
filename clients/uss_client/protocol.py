"""The uss-serve wire protocol, defined once: message types and fields, error codes, timing names.

The server imports everything here; a robot client needs nothing else (plus `codec`). docs/PROTOCOL.md
is the prose version of this file. Every message is a msgpack map with str keys and a "type" field;
arrays use the openpi convention of `uss_client.codec`.

WebSocket /v1/stream, in order:
  1. server -> client  metadata   (model, views, input size, prompt types, limits, protocol version)
  2. client -> server  start      (prompt + the frames it was given on)   -> session (with a first result)
     or                resume     (session_id + secret after a reconnect) -> resumed
  3. client -> server  step       (frames, timestamp, seq, epoch)         -> result, or dropped if a newer
                                                                             frame overtook it in the queue
     client -> server  prompt     (re-prompt: new prompt + frames)        -> prompted (with a first result)
     client -> server  reset      (clear memory and plan)                 -> reset
     client -> server  close                                              -> closed
  Any time (version 2): server -> client  move  (reason, deadline_s): the server is draining; the client opens
     a new session on another server (through the balancer) while this connection is still served, then
     closes this one.
  Any time (version 3): server -> client  prompted  (by: "console", epoch, prompt_type, prompt, frames,
     timestamp): the operator named a new target on the server's console, on those frames; a client keeps them
     as the opening it re-creates the session from.
  Any message may carry "id" (str or int); the reply to it echoes it. Errors come back as
  {"type": "error", "code", "message", "id"?, "seq"?}; the connection stays open unless the code is fatal.

HTTP carries the same messages as bodies (see docs/PROTOCOL.md for the routes).

Frames: waypoints and velocities are in the robot frame, +x forward, +y left, +yaw counter-clockwise;
metres, seconds, radians. Pixel coordinates are continuous: the top-left corner of the image is (0, 0) and
the bottom-right corner is (width, height); pixel (i, j) covers [i, i+1) x [j, j+1).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

# Version 2 adds the server's `move` notice (a draining server asks its clients to open their sessions
# elsewhere). Version 3 adds a start without a prompt (the session waits, held at zero velocity, until a target
# is named on the server's operator console) and the server's unasked `prompted` notice when the console names
# or changes the target. A client says which version it speaks in the PROTOCOL_HEADER of its handshake (none: 1),
# and the server answers in that version, so an older client is served exactly as before.
PROTOCOL_VERSION = 3
PROTOCOL_VERSIONS = (1, 2, 3)  # what this side speaks
PROTOCOL_HEADER = "x-uss-protocol"

# --- message types ----------------------------------------------------------------------------------------
# client -> server
START = "start"
RESUME = "resume"
STEP = "step"
PROMPT = "prompt"
RESET = "reset"
CLOSE = "close"
CLIENT_TYPES = (START, RESUME, STEP, PROMPT, RESET, CLOSE)
# server -> client
METADATA = "metadata"
SESSION = "session"  # reply to start: session_id, secret, epoch, result
RESUMED = "resumed"
RESULT = "result"
PROMPTED = "prompted"  # reply to prompt: epoch, result
RESET_DONE = "reset"  # reply to reset: epoch
CLOSED = "closed"
DROPPED = "dropped"
ERROR = "error"
MOVE = "move"  # (version 2) unsolicited: this server is draining; open the session elsewhere within deadline_s
# PROMPTED is also (version 3) unsolicited, with F_BY = BY_CONSOLE: the console named the target on `frames`.
BY_CONSOLE = "console"

PROMPT_TYPES = ("text", "point", "box", "mask")

# --- HTTP -------------------------------------------------------------------------------------------------
# Routes (bodies are the messages above, msgpack or JSON; see docs/PROTOCOL.md).
WS_PATH = "/v1/stream"
TOKEN_ENV = "USS_SERVE_TOKEN"  # where server and clients read the bearer token: it stays out of `ps` listings
HTTP_SESSIONS = "/v1/sessions"  # POST start -> session
HTTP_MODEL = "/v1/model"  # GET metadata
SECRET_HEADER = "x-uss-session-secret"  # HTTP calls on a session carry its secret in this header
# A WebSocket handshake that will resume a session names it here, so that a balancer can route the connection to
# the replica that holds it (the session id's prefix up to "-", docs/FLEET.md); servers themselves ignore it.
SESSION_HEADER = "x-uss-session-id"
MSGPACK = "application/msgpack"

# --- fields -----------------------------------------------------------------------------------------------
# Names of the fields, for both sides to share. Types and meaning in docs/PROTOCOL.md.
F_TYPE = "type"
F_ID = "id"  # optional request id, echoed in the reply
F_SESSION_ID = "session_id"
F_SECRET = "secret"  # per-session secret: proof of ownership for resume and HTTP calls
F_PROMPT = "prompt"  # {"type": "text"|"point"|"box"|"mask", "view": int, ...}
F_FRAMES = "frames"  # list, one per view: uint8 ndarray [H, W, 3] RGB, or JPEG bytes
F_INTRINSICS = "intrinsics"  # f32 [v, 4] (fx, fy, cx, cy) in the start frames' pixels
F_POSES = "poses"  # f32 [v, 7] camera-in-robot (x, y, z m, qw, qx, qy, qz)
F_TIMESTAMP = "timestamp"  # float seconds on the robot's monotonic clock, when the frames were captured
F_SEQ = "seq"  # int, strictly increasing per session within an epoch
F_EPOCH = "epoch"  # int, bumped by reset and re-prompt; late frames of an older epoch fail as stale_epoch
F_BY = "by"  # who sent an unasked prompted notice (BY_CONSOLE)
F_LAST_RTT = "last_rtt_ms"  # optional in a step: the client's round trip of its previous step (shown on the console)
# prompt fields
P_TEXT = "text"
P_POINT = "point"  # [x, y] pixels of the prompted view's frame
P_BOX = "box"  # [x1, y1, x2, y2] pixels, x1 < x2, y1 < y2
P_MASK = "mask"  # uint8 ndarray [H, W] (nonzero = target) or PNG bytes, frame-sized
P_VIEW = "view"  # index of the view the prompt was given on
# result fields
R_WAYPOINTS = "waypoints"  # f32 [m, 2], the model's plan, robot frame at the frame's time, metres
R_PRESENCE = "presence"  # f32 [v], per-view target presence probability
R_VELOCITY = "velocity"  # f32 [3], (vx m/s, vy m/s, yaw rate rad/s) to execute now
R_PLAN = "plan"  # f32 [k, 2], the plan the velocity came from (= waypoints unless fallback)
R_FALLBACK = "fallback"  # bool, True when every view's presence < 0.5 and the previous plan was used
R_DROPPED = "dropped"  # int, frames of this session dropped so far (latest-frame-wins)
R_TIMING = "server_timing"  # {name: milliseconds}, see TIMING_FIELDS
R_HOLD = "hold"  # None, or why the velocity is held at zero: HOLD_NO_TARGET or HOLD_CONSOLE_STOP
HOLD_NO_TARGET = "no_target"  # (version 3) the session was started without a prompt and waits for the console
HOLD_CONSOLE_STOP = "console_stop"  # the operator pressed Stop on the console; the model still steps
R_MOVE = "move"  # over HTTP, only while the server drains: the `move` notice, {type, reason, deadline_s}

# --- timing (milliseconds, measured on the server's clock only) --------------------------------------------
TIMING_FIELDS = (
    "queue_ms",  # waiting for the inference worker
    "decode_ms",  # JPEG decode (0 for raw frames)
    "preprocess_ms",  # resize + normalise to the model input
    "inference_ms",  # ONNX Runtime step graph
    "postprocess_ms",  # memory push, fallback, velocity
    "total_ms",  # receipt of the message to the reply being ready
)

# --- error codes -------------------------------------------------------------------------------------------
# code -> (HTTP status, what it means). The WS transport sends the same codes in error messages. Over HTTP, 400
# says the request breaks the route's documented schema (/openapi.json); 422 says it fits the schema but cannot
# be served (what JSON Schema cannot state: a box off its frame, rows of unequal length, a text over the token
# budget, an undecodable JPEG).
ERROR_CODES: dict[str, tuple[int, str]] = {
    "bad_message": (400, "not a msgpack/JSON map, or undecodable"),
    "bad_array": (400, "an ndarray map is malformed or has a refused dtype"),
    "unknown_type": (400, "the message type is not one of the protocol's"),
    "missing_field": (400, "a required field is absent"),
    "bad_field": (400, "a field has the wrong type or an out-of-range value"),
    "bad_dtype": (400, "an array has the wrong dtype"),
    "bad_view": (400, "a view index is out of range"),
    "bad_shape": (422, "an array has the wrong shape"),
    "bad_image": (422, "a frame is not decodable JPEG / not a uint8 RGB array"),
    "bad_box": (422, "the box is empty or outside the image"),
    "bad_point": (422, "the point is outside the image"),
    "bad_mask": (422, "the mask is undecodable, of the wrong size, or empty"),
    "bad_text": (422, "the text is empty or too long"),
    "bad_geometry": (422, "camera intrinsics or poses the model cannot use (focal length <= 0, a non-unit quaternion)"),
    "no_session": (409, "no session is open on this connection (send start or resume first)"),
    "session_open": (409, "a session is already open on this connection"),
    "unknown_session": (404, "no such session, or the secret does not match"),
    "session_expired": (410, "the session ended after the idle timeout"),
    "session_taken": (409, "the session was resumed on another connection"),
    "stale_epoch": (409, "the message belongs to an epoch before the last reset/re-prompt"),
    "out_of_order": (409, "seq did not increase, or timestamp went backwards"),
    "too_many_sessions": (429, "the server holds its maximum number of sessions"),
    "busy": (429, "too many operations of this session are queued; wait for replies"),
    "unauthorized": (401, "missing or wrong bearer token"),
    "payload_too_large": (413, "the message is larger than the server's limit"),
    "not_ready": (503, "the model is still loading or warming up, or the server is draining (no new sessions)"),
    "not_found": (404, "no such HTTP route"),
    "method_not_allowed": (405, "the HTTP route exists but not with this method"),
    "internal": (500, "the server failed; details are in its log"),
}
# Codes after which the server closes a WebSocket connection (the others leave it open).
FATAL_CODES = frozenset({"unauthorized"})


class ProtocolError(Exception):
    """A protocol-level error: `code` is one of ERROR_CODES, `message` says what was expected."""

    def __init__(self, code: str, message: str) -> None:
        if code not in ERROR_CODES:
            raise ValueError(f"unknown protocol error code {code!r} (known: {', '.join(ERROR_CODES)})")
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message

    @property
    def http_status(self) -> int:
        return ERROR_CODES[self.code][0]

    def to_message(self, **extra: Any) -> dict[str, Any]:
        return {F_TYPE: ERROR, "code": self.code, "message": self.message, **extra}


# --- reading fields (both sides; the server uses these on every request) ------------------------------------


def require(msg: dict[str, Any], name: str, kinds: type | tuple[type, ...], where: str = "message") -> Any:
    """msg[name], checked to be an instance of `kinds` (bool is not accepted as an int)."""
    if name not in msg:
        raise ProtocolError("missing_field", f"{where} needs field {name!r}")
    return check_type(msg[name], name, kinds, where)


def optional(
    msg: dict[str, Any], name: str, kinds: type | tuple[type, ...], default: Any = None, where: str = "message"
) -> Any:
    value = msg.get(name)
    return default if value is None else check_type(value, name, kinds, where)


INT_RANGE = (-(2**63), 2**63 - 1)  # integer fields are 64-bit: msgpack carries no more, JSON is held to the same
F32_MAX = 3.4e38  # a float32 array field's values lie within +-F32_MAX (larger ones would become inf)


def check_type(value: Any, name: str, kinds: type | tuple[type, ...], where: str = "message") -> Any:
    """`value` if it is one of `kinds` (bool is not an int). An integral float passes for an int and comes back as
    one: JSON has one number type, so `1.0` and `1` are the same value there."""
    kinds = kinds if isinstance(kinds, tuple) else (kinds,)
    if int in kinds and float not in kinds and isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) and bool not in kinds:
        ok = False
    else:
        ok = isinstance(value, kinds)
    if not ok:
        names = " or ".join(k.__name__ for k in kinds)
        raise ProtocolError("bad_field", f"{where} field {name!r} must be {names}, got {type(value).__name__}")
    integer_only = float not in kinds and isinstance(value, int) and not isinstance(value, bool)
    if integer_only and not INT_RANGE[0] <= value <= INT_RANGE[1]:
        raise ProtocolError("bad_field", f"{where} field {name!r} must fit in a signed 64-bit integer")
    return value


def _numbers_only(value: Any, integral: bool) -> bool:
    """True when every leaf of nested lists is a number (no bool, no str), integral ones where `integral`."""
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, list | tuple):
            stack.extend(item)
        elif isinstance(item, bool) or not isinstance(item, int | float):
            return False
        elif integral and isinstance(item, float) and not item.is_integer():
            return False
    return True


def as_array(
    value: Any,
    name: str,
    dtype: np.dtype | type,
    shape: Sequence[int | None],
    where: str = "message",
    allow_cast: bool = False,
) -> np.ndarray:
    """An ndarray field checked for dtype and shape (None = any size on that axis).

    Nested lists (JSON bodies) are accepted and converted to `dtype`. A wire ndarray must have `dtype`
    exactly unless `allow_cast` (then any int/float dtype is converted), so that a float64 frame sent by
    mistake is refused with a clear message rather than silently re-quantised.
    """
    dtype = np.dtype(dtype)
    if isinstance(value, list | tuple):
        # numpy would take True, "7" and 7.5 into a uint8 array without a word; a JSON array must hold numbers
        # of the field's kind, within its dtype's range.
        integral = dtype.kind in "iu"
        if not _numbers_only(value, integral):
            kind = "integers" if integral else "numbers"
            raise ProtocolError("bad_field", f"{where} field {name!r} must hold {kind} only")
        try:
            wide = np.asarray(value, dtype=np.float64)
            if not np.all(np.isfinite(wide)):
                raise ProtocolError("bad_field", f"{where} field {name!r} must be finite (no NaN or inf)")
            low, high = (np.iinfo(dtype).min, np.iinfo(dtype).max) if integral else (-F32_MAX, F32_MAX)
            if wide.size and not (low <= wide.min() and wide.max() <= high):
                raise ProtocolError("bad_field", f"{where} field {name!r} must lie in {low:g}..{high:g}")
            arr = wide.astype(dtype)
        except ValueError as exc:
            if "inhomogeneous" in str(exc):  # numpy's word for nested lists of unequal lengths
                raise ProtocolError("bad_shape", f"{where} field {name!r}: rows of unequal length") from None
            raise ProtocolError("bad_field", f"{where} field {name!r}: cannot read the list as {dtype}") from None
        except (TypeError, OverflowError):
            raise ProtocolError("bad_field", f"{where} field {name!r}: cannot read the list as {dtype}") from None
    elif isinstance(value, np.ndarray):
        arr = value
        if arr.dtype != dtype:
            if allow_cast and arr.dtype.kind in "iuf":
                arr = arr.astype(dtype)
            else:
                raise ProtocolError("bad_dtype", f"{where} field {name!r} must have dtype {dtype}, got {arr.dtype}")
    else:
        raise ProtocolError("bad_field", f"{where} field {name!r} must be an array, got {type(value).__name__}")
    want = "[" + ", ".join("*" if d is None else str(d) for d in shape) + "]"
    if arr.ndim != len(shape) or any(d is not None and d != a for d, a in zip(shape, arr.shape, strict=True)):
        raise ProtocolError("bad_shape", f"{where} field {name!r} must have shape {want}, got {list(arr.shape)}")
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ProtocolError("bad_field", f"{where} field {name!r} must be finite (no NaN or inf)")
    return arr


# --- building client messages ---------------------------------------------------------------------------


def text_prompt(text: str) -> dict[str, Any]:
    """A language prompt, e.g. 'the person in the red shirt'."""
    return {F_TYPE: "text", P_TEXT: text}


def point_prompt(x: float, y: float, view: int = 0) -> dict[str, Any]:
    """A click at pixel (x, y) of view `view`'s frame."""
    return {F_TYPE: "point", P_POINT: [float(x), float(y)], P_VIEW: int(view)}


def box_prompt(x1: float, y1: float, x2: float, y2: float, view: int = 0) -> dict[str, Any]:
    """A box with corners (x1, y1) top-left and (x2, y2) bottom-right, pixels of view `view`'s frame."""
    return {F_TYPE: "box", P_BOX: [float(x1), float(y1), float(x2), float(y2)], P_VIEW: int(view)}


def mask_prompt(mask: np.ndarray | bytes, view: int = 0) -> dict[str, Any]:
    """A target mask: uint8 [H, W] array (nonzero = target) or PNG bytes, the size of view `view`'s frame."""
    return {F_TYPE: "mask", P_MASK: mask, P_VIEW: int(view)}


def start_message(
    prompt: dict[str, Any] | None,
    frames: Sequence[np.ndarray | bytes],
    timestamp: float,
    intrinsics: np.ndarray | None = None,
    poses: np.ndarray | None = None,
    request_id: str | int | None = None,
) -> dict[str, Any]:
    """Open a session. The frames are the ones the prompt was given on, and also the session's first step.

    Without a prompt (version 3) the session waits, held at zero velocity, for a target named on the console.
    """
    msg: dict[str, Any] = {F_TYPE: START, F_FRAMES: list(frames), F_TIMESTAMP: float(timestamp)}
    if prompt is not None:
        msg[F_PROMPT] = prompt
    if intrinsics is not None:
        msg[F_INTRINSICS] = np.asarray(intrinsics, dtype=np.float32)
    if poses is not None:
        msg[F_POSES] = np.asarray(poses, dtype=np.float32)
    return _with_id(msg, request_id)


def step_message(
    frames: Sequence[np.ndarray | bytes],
    timestamp: float,
    seq: int,
    epoch: int,
    request_id: str | int | None = None,
    last_rtt_ms: float | None = None,
) -> dict[str, Any]:
    msg = {F_TYPE: STEP, F_FRAMES: list(frames), F_TIMESTAMP: float(timestamp), F_SEQ: int(seq), F_EPOCH: int(epoch)}
    if last_rtt_ms is not None:
        msg[F_LAST_RTT] = float(last_rtt_ms)
    return _with_id(msg, request_id)


def prompt_message(
    prompt: dict[str, Any], frames: Sequence[np.ndarray | bytes], timestamp: float, request_id: str | int | None = None
) -> dict[str, Any]:
    """Re-prompt: replaces the prompt, clears memory and plan, starts a new epoch."""
    return _with_id(
        {F_TYPE: PROMPT, F_PROMPT: prompt, F_FRAMES: list(frames), F_TIMESTAMP: float(timestamp)}, request_id
    )


def resume_message(session_id: str, secret: str, request_id: str | int | None = None) -> dict[str, Any]:
    return _with_id({F_TYPE: RESUME, F_SESSION_ID: session_id, F_SECRET: secret}, request_id)


def reset_message(request_id: str | int | None = None) -> dict[str, Any]:
    return _with_id({F_TYPE: RESET}, request_id)


def close_message(request_id: str | int | None = None) -> dict[str, Any]:
    return _with_id({F_TYPE: CLOSE}, request_id)


def negotiated_version(header: str | None) -> int:
    """The protocol version to speak with a client that sent `header` (PROTOCOL_HEADER) on its handshake: its
    own when this side speaks it, the newest this side speaks when the client's is newer, 1 without one."""
    try:
        wanted = int(header) if header else 1
    except ValueError:
        return 1
    return max(v for v in PROTOCOL_VERSIONS if v <= max(wanted, 1))


def _with_id(msg: dict[str, Any], request_id: str | int | None) -> dict[str, Any]:
    if request_id is not None:
        msg[F_ID] = request_id
    return msg


def raise_if_error(reply: dict[str, Any]) -> dict[str, Any]:
    """Client helper: turn an error reply into ProtocolError, pass anything else through."""
    if reply.get(F_TYPE) == ERROR:
        code = reply.get("code")
        raise ProtocolError(code if code in ERROR_CODES else "internal", str(reply.get("message", "")))
    return reply
