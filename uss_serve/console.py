"""The operator console: `GET /console`, a web page served by the server itself, and the JSON API it polls.

The page (uss_serve/console_static/, shipped in the wheel, no CDN) lists the live sessions, shows one
session's views as the server stepped them with its presence, plan and command, names the target on a frozen
frame (point, box, mask or text) and holds the robot at zero velocity (Stop) until released.

Who may use it: the console steers robots, so it is never open to the network by accident.
- With `--token`, every console route needs the token: as the `Authorization: Bearer` header, or as the
  HttpOnly, SameSite=Strict cookie that the login form (`POST /console/login`) sets. The cookie holds an HMAC
  of the token, never the token, and no token travels in a URL.
- Without a token the console answers only clients on this machine (loopback); others get `not_found`.
- Requests that change anything (POST) must carry `X-USS-Console: 1`, which a page of another site cannot send
  without a CORS preflight this server never grants.

Routes (all under /console, none in the OpenAPI document of the robot API):
    GET  /console                               the page (the login form when not logged in)
    POST /console/login, /console/logout        token form -> cookie; clear the cookie
    GET  /console/static/NAME                   the page's script and style
    GET  /console/api/sessions                  every live session, in brief
    GET  /console/api/sessions/ID               one session: views, presence, plan, command, timings
    GET  /console/api/sessions/ID/views/V       the last stepped frame of view V as an image (?pinned=1: frozen)
    POST /console/api/sessions/ID/freeze        keep the last stepped frames to draw the target on
    POST /console/api/sessions/ID/prompt        name the target on the frozen frames (a new epoch)
    POST /console/api/sessions/ID/stop|release  hold the robot at zero velocity / let it go on
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import hmac
import ipaddress
import json
import urllib.parse
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from uss_client import protocol as P
from uss_client.protocol import ProtocolError

from uss_serve.auth import bearer_ok
from uss_serve.console_views import frame_image, session_brief, session_detail
from uss_serve.protocol_operations import ProtocolOperations
from uss_serve.session import Session

PREFIX = "/console"
COOKIE = "uss_console"
CSRF_HEADER = "x-uss-console"
STATIC = Path(__file__).parent / "console_static"
_STATIC_TYPES = {"console.js": "text/javascript", "console.css": "text/css"}
_MAX_FORM_BYTES = 4096
_MAX_PROMPT_BYTES = 16 * 1024 * 1024  # a painted mask of a 4K frame as PNG stays far below this

router = APIRouter(prefix=PREFIX, include_in_schema=False)


def login_cookie(token: str) -> str:
    """The cookie value that proves a login: an HMAC of the token (the token itself never leaves the form)."""
    return hmac.new(token.encode(), b"uss-serve console login", hashlib.sha256).hexdigest()


def check_access(request: Request) -> None:
    """Raise ProtocolError unless this request may use the console (module docstring): `not_found` off loopback
    without a token, `unauthorized` without the token."""
    token = request.app.state.settings.token
    if token is None:
        host = request.client.host if request.client else ""
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = host == "localhost"
        if not loopback:
            raise ProtocolError("not_found", f"no route {PREFIX} (see /docs)")
        return
    if bearer_ok(request.headers.get("authorization"), token):
        return
    cookie = request.cookies.get(COOKIE, "")
    if not hmac.compare_digest(cookie.encode(), login_cookie(token).encode()):
        raise ProtocolError("unauthorized", "log in to the console with the server's token")


def _check_post(request: Request) -> None:
    check_access(request)
    if request.headers.get(CSRF_HEADER) != "1":
        raise ProtocolError("unauthorized", f"console requests that change anything need {CSRF_HEADER}: 1")


def _ops(request: Request) -> ProtocolOperations:
    return request.app.state.operations


def _session(request: Request, session_id: str) -> Session:
    return _ops(request).sessions.find(session_id)


def _page(name: str, status: int = 200, **fill: str) -> HTMLResponse:
    html = (STATIC / name).read_text()
    for key, value in fill.items():
        html = html.replace("{{" + key + "}}", value)
    return HTMLResponse(html, status_code=status, headers={"cache-control": "no-store"})


# --- the page and the login ----------------------------------------------------------------------------------
@router.get("")
async def console_page(request: Request) -> Response:
    try:
        check_access(request)
    except ProtocolError as denied:
        if denied.code == "not_found":
            raise
        return _page("login.html", status=401, message="")
    return _page("index.html")


@router.post("/login")
async def login(request: Request) -> Response:
    token = request.app.state.settings.token
    if token is None:
        check_access(request)
        return RedirectResponse(PREFIX, status_code=303)
    body = await request.body()
    given = urllib.parse.parse_qs(body[:_MAX_FORM_BYTES].decode("utf-8", "replace")).get("token", [""])[0]
    if not hmac.compare_digest(given.encode(), token.encode()):
        return _page("login.html", status=401, message="Wrong token.")
    reply = RedirectResponse(PREFIX, status_code=303)
    secure = request.url.scheme == "https"
    reply.set_cookie(COOKIE, login_cookie(token), httponly=True, samesite="strict", secure=secure, path=PREFIX)
    return reply


@router.post("/logout")
async def logout(request: Request) -> Response:
    reply = RedirectResponse(PREFIX, status_code=303)
    reply.delete_cookie(COOKIE, path=PREFIX)
    return reply


@router.get("/static/{name}")
async def static(request: Request, name: str) -> Response:
    check_access(request)
    if name not in _STATIC_TYPES:
        raise ProtocolError("not_found", f"no console file {name[:40]!r}")
    return Response((STATIC / name).read_bytes(), media_type=_STATIC_TYPES[name])


# --- what the page polls -----------------------------------------------------------------------------------------
@router.get("/api/sessions")
async def sessions(request: Request) -> Response:
    check_access(request)
    ops = _ops(request)
    return JSONResponse({"sessions": [session_brief(s) for s in ops.sessions.all()], "views": ops.engine.config.views})


@router.get("/api/sessions/{session_id}")
async def session(request: Request, session_id: str) -> Response:
    check_access(request)
    return JSONResponse(session_detail(_session(request, session_id)))


@router.get("/api/sessions/{session_id}/views/{view}")
async def view_image(request: Request, session_id: str, view: int, pinned: int = 0) -> Response:
    check_access(request)
    state = _session(request, session_id).state
    observed = state.pinned if pinned else state.observed
    if observed is None or not 0 <= view < len(observed.frames):
        raise ProtocolError("not_found", f"no {'frozen ' if pinned else ''}frame of view {view} yet")
    data, media = await asyncio.to_thread(frame_image, observed.frames[view])
    return Response(data, media_type=media, headers={"cache-control": "no-store", "x-uss-seq": str(observed.seq)})


# --- what the operator does ----------------------------------------------------------------------------------------
@router.post("/api/sessions/{session_id}/freeze")
async def freeze(request: Request, session_id: str) -> Response:
    _check_post(request)
    pinned = _session(request, session_id).state.pin()
    return JSONResponse({"seq": pinned.seq, "sizes": [[w, h] for h, w in pinned.sizes]})


@router.post("/api/sessions/{session_id}/prompt")
async def prompt(request: Request, session_id: str) -> Response:
    """Body: {type: point, point: [x, y], view} | {type: box, box: [x1, y1, x2, y2], view} | {type: text, text}
    | {type: mask, mask_png: base64 PNG of the frame's size, view}; pixels of the frozen frame."""
    _check_post(request)
    session_ = _session(request, session_id)
    body = await request.body()
    if len(body) > _MAX_PROMPT_BYTES:
        raise ProtocolError("payload_too_large", f"a console prompt is at most {_MAX_PROMPT_BYTES} bytes")
    reply = await _ops(request).console_prompt(session_, _wire_prompt(body))
    return JSONResponse({"epoch": reply[P.F_EPOCH], "prompt_type": reply["prompt_type"]})


def _wire_prompt(body: bytes) -> dict[str, Any]:
    """The console's JSON prompt as a protocol prompt (a painted mask arrives as base64 PNG)."""
    try:
        prompt = json.loads(body)
    except (ValueError, UnicodeDecodeError):
        raise ProtocolError("bad_message", "a console prompt is a JSON object") from None
    if not isinstance(prompt, dict):
        raise ProtocolError("bad_message", "a console prompt is a JSON object")
    if prompt.get(P.F_TYPE) == "mask":
        encoded = prompt.pop("mask_png", None)
        if not isinstance(encoded, str):
            raise ProtocolError("missing_field", "a console mask prompt carries mask_png: a base64 PNG")
        try:
            prompt[P.P_MASK] = base64.b64decode(encoded, validate=True)
        except ValueError:
            raise ProtocolError("bad_mask", "mask_png is not base64") from None
    return prompt


@router.post("/api/sessions/{session_id}/stop")
async def stop(request: Request, session_id: str) -> Response:
    """From the next step on, the robot is told zero velocity (the model still steps) until released."""
    _check_post(request)
    _session(request, session_id).state.console_stop = True
    return JSONResponse({"stopped": True})


@router.post("/api/sessions/{session_id}/release")
async def release(request: Request, session_id: str) -> Response:
    _check_post(request)
    _session(request, session_id).state.console_stop = False
    return JSONResponse({"stopped": False})


def install(app) -> None:
    """The console's routes; their refusals are the protocol's errors, answered by the app's own handler."""
    app.include_router(router)
