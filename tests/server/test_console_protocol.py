"""The console's side of the protocol against a real `uss-serve`: a session started without a prompt waits at zero
velocity, the console names its target on frozen frames (a new epoch the robot's steps in flight are taken into,
told to a version-3 connection with the frames and prompt), Stop holds the robot, and the console's own checks."""

import base64
import io

import httpx
import numpy as np
import pytest
from PIL import Image
from server_harness import ServerProcess, WsClient, make_frames
from uss_client import protocol as P

HW = (96, 128)
CONSOLE_API = "/console/api/sessions"
POST = {"x-uss-console": "1"}


def _frames(views: int, seed: int) -> list:
    return make_frames(views, seed, HW, jpeg_views=(0,))


def _waiting(ws: WsClient, views: int) -> dict:
    reply = ws.request(P.start_message(None, _frames(views, 0), 0.0))
    assert reply["type"] == P.SESSION and reply["prompt_type"] is None, reply
    return reply


def test_a_session_started_without_a_prompt_waits_at_zero_velocity(server, views):
    with WsClient(server, protocol=3) as ws:
        start = _waiting(ws, views)
        assert start["result"][P.R_HOLD] == P.HOLD_NO_TARGET
        step = ws.request(P.step_message(_frames(views, 1), 0.1, 1, 0, last_rtt_ms=12.5))
        assert step["type"] == P.RESULT and step[P.R_HOLD] == P.HOLD_NO_TARGET
        assert np.all(np.asarray(step[P.R_VELOCITY]) == 0) and len(step[P.R_PLAN]) == 0
        listed = httpx.get(server.http + CONSOLE_API).json()["sessions"]
        mine = next(s for s in listed if s["id"] == start["session_id"])
        assert mine["waiting"] and mine["prompt"] is None and mine["steps"] == 2
        assert mine["round_trip_ms"] == 12.5  # the robot's own round trip, as its step reported it
        bad = ws.request(P.step_message(_frames(views, 2), 0.2, 2, 0, last_rtt_ms=-1.0))
        assert bad["type"] == P.ERROR and bad["code"] == "bad_field" and "last_rtt_ms" in bad["message"]


def test_an_older_client_must_still_give_a_prompt(server, views):
    with WsClient(server, protocol=2) as ws:
        reply = ws.request(P.start_message(None, _frames(views, 0), 0.0))
        assert reply["type"] == P.ERROR and reply["code"] == "missing_field"


def test_the_console_names_the_target_on_the_frozen_frames(server, views):
    with WsClient(server, protocol=3) as ws:
        sid = _waiting(ws, views)["session_id"]
        ws.request(P.step_message(_frames(views, 1), 0.1, 1, 0))
        frozen = httpx.post(f"{server.http}{CONSOLE_API}/{sid}/freeze", headers=POST).json()
        assert frozen == {"seq": 1, "sizes": [[HW[1], HW[0]]] * views}
        ws.request(P.step_message(_frames(views, 2), 0.2, 2, 0))  # newer frames step on while the operator draws

        box = [20.0, 10.0, 90.0, 80.0]
        named = httpx.post(
            f"{server.http}{CONSOLE_API}/{sid}/prompt", json={"type": "box", "box": box, "view": 0}, headers=POST
        )
        assert named.status_code == 200 and named.json() == {"epoch": 1, "prompt_type": "box"}
        notice = ws.recv()  # unasked, to the robot's version-3 connection: what to re-create the session from
        assert notice["type"] == P.PROMPTED and notice[P.F_BY] == P.BY_CONSOLE and notice[P.F_EPOCH] == 1
        assert notice[P.F_PROMPT] == {"type": "box", "box": box, "view": 0} and notice[P.F_TIMESTAMP] == 0.1
        assert notice[P.F_FRAMES][0] == _frames(views, 1)[0]  # exactly the frozen frames, as the robot sent them

        # The robot's next step still carries epoch 0: it is newer than the frozen frames and taken into epoch 1.
        step = ws.request(P.step_message(_frames(views, 3), 0.3, 3, 0))
        assert step["type"] == P.RESULT and step[P.F_EPOCH] == 1 and step[P.R_HOLD] is None
        detail = httpx.get(f"{server.http}{CONSOLE_API}/{sid}").json()
        assert detail["prompt"] == {"type": "box", "view": 0, "box": box} and not detail["waiting"]

        # A re-prompt of the robot's own ends the adoption: epoch 1 is stale after it.
        ws.request(P.prompt_message(P.point_prompt(40, 40), _frames(views, 4), 0.4))
        stale = ws.request(P.step_message(_frames(views, 5), 0.5, 5, 1))
        assert stale["type"] == P.ERROR and stale["code"] == "stale_epoch"


def test_a_painted_mask_and_a_text_name_the_target(server, views):
    with WsClient(server, protocol=3) as ws:
        sid = _waiting(ws, views)["session_id"]
        httpx.post(f"{server.http}{CONSOLE_API}/{sid}/freeze", headers=POST)
        painted = np.zeros((HW[0], HW[1], 4), np.uint8)  # RGBA as a browser canvas exports it
        painted[20:70, 30:80] = 255
        png = io.BytesIO()
        Image.fromarray(painted, "RGBA").save(png, format="PNG")
        mask = {"type": "mask", "view": 0, "mask_png": base64.b64encode(png.getvalue()).decode()}
        assert httpx.post(f"{server.http}{CONSOLE_API}/{sid}/prompt", json=mask, headers=POST).status_code == 200
        assert ws.recv()[P.F_PROMPT][P.P_MASK].startswith(b"\x89PNG")
        detail = httpx.get(f"{server.http}{CONSOLE_API}/{sid}").json()
        assert detail["prompt"] == {"type": "mask", "view": 0}  # PNG bytes: the area is known after decoding only
        text = {"type": "text", "text": "the person in red"}
        assert httpx.post(f"{server.http}{CONSOLE_API}/{sid}/prompt", json=text, headers=POST).json()["epoch"] == 2


def test_stop_holds_the_robot_until_released(server, views):
    with WsClient(server, protocol=3) as ws:
        start = ws.request(P.start_message(P.box_prompt(20, 10, 90, 80), _frames(views, 0), 0.0))
        sid = start["session_id"]
        assert httpx.post(f"{server.http}{CONSOLE_API}/{sid}/stop", headers=POST).json() == {"stopped": True}
        held = ws.request(P.step_message(_frames(views, 1), 0.1, 1, 0))
        assert held[P.R_HOLD] == P.HOLD_CONSOLE_STOP and np.all(np.asarray(held[P.R_VELOCITY]) == 0)
        assert len(held[P.R_WAYPOINTS]) > 0  # the model still steps: its plan is shown, not driven
        httpx.post(f"{server.http}{CONSOLE_API}/{sid}/release", headers=POST)
        assert ws.request(P.step_message(_frames(views, 2), 0.2, 2, 0))[P.R_HOLD] is None


def test_console_requests_are_checked(server, views):
    with WsClient(server, protocol=3) as ws:
        sid = _waiting(ws, views)["session_id"]
        base = f"{server.http}{CONSOLE_API}/{sid}"
        no_csrf = httpx.post(base + "/stop")
        assert no_csrf.status_code == 401 and "x-uss-console" in no_csrf.json()["message"]
        unfrozen = httpx.post(base + "/prompt", json={"type": "point", "point": [5, 5]}, headers=POST)
        assert unfrozen.status_code == 400 and "freeze" in unfrozen.json()["message"]
        httpx.post(base + "/freeze", headers=POST)
        off_frame = httpx.post(base + "/prompt", json={"type": "box", "box": [0, 0, 500, 50]}, headers=POST)
        assert off_frame.status_code == 422 and off_frame.json()["code"] == "bad_box"
        not_json = httpx.post(base + "/prompt", content=b"\xff", headers=POST)
        assert not_json.status_code == 400 and not_json.json()["code"] == "bad_message"
        assert httpx.get(f"{server.http}{CONSOLE_API}/nope").json()["code"] == "unknown_session"
        assert ws.request(P.step_message(_frames(views, 1), 0.1, 1, 0))[P.R_HOLD] == P.HOLD_NO_TARGET  # unharmed


def test_with_a_token_the_console_needs_it():
    with ServerProcess(env={P.TOKEN_ENV: "console-secret"}) as srv:
        assert httpx.get(srv.http + CONSOLE_API).status_code == 401
        page = httpx.get(srv.http + "/console")
        assert page.status_code == 401 and 'name="token"' in page.text  # the login form, not the console
        wrong = httpx.post(srv.http + "/console/login", data={"token": "guess"})
        assert wrong.status_code == 401 and "Wrong token" in wrong.text and "set-cookie" not in wrong.headers
        login = httpx.post(srv.http + "/console/login", data={"token": "console-secret"})
        assert login.status_code == 303
        cookie = login.headers["set-cookie"]
        assert "HttpOnly" in cookie and "SameSite=strict" in cookie and "console-secret" not in cookie
        with httpx.Client(base_url=srv.http, cookies=login.cookies) as browser:
            assert browser.get(CONSOLE_API).status_code == 200
            assert 'id="session-cards"' in browser.get("/console").text
        assert httpx.get(srv.http + P.HTTP_MODEL).status_code == 401  # the robot API still wants the bearer header


def _own_address() -> str | None:
    """An address of this machine other than loopback (None when it has none)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("10.255.255.255", 1))  # no packet is sent: this only picks the outgoing interface
        except OSError:
            return None
        address = s.getsockname()[0]
    return None if address.startswith("127.") else address


def test_without_a_token_the_console_exists_only_on_loopback():
    address = _own_address()
    if address is None:
        pytest.skip("this machine has no address but loopback")
    with ServerProcess("--host", "0.0.0.0") as srv:
        assert httpx.get(f"http://127.0.0.1:{srv.port}/console").status_code == 200
        remote = httpx.get(f"http://{address}:{srv.port}/console/api/sessions")
        assert remote.status_code == 404 and remote.json()["code"] == "not_found"
        assert httpx.get(f"http://{address}:{srv.port}/v2/health/live").status_code == 200  # the robot API is there
