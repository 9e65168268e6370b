"""Every malformed or out-of-range input gets a structured {code, message} that says what was expected, over
WebSocket (the connection stays open) and HTTP (4xx); no traceback or server path reaches a client; the
session limit answers too_many_sessions."""

import io

import httpx
import msgpack
import numpy as np
import pytest
import simplejpeg
from PIL import Image
from server_harness import ServerProcess, WsClient, http_post, make_frames
from uss_client import codec
from uss_client import protocol as P

HW = (60, 80)  # frame (H, W)
LIMIT = 400_000  # --max-payload-bytes of the server under test


@pytest.fixture(scope="module")
def server():
    """Not the shared server (conftest.py): this one has a small --max-payload-bytes."""
    with ServerProcess("--max-payload-bytes", str(LIMIT)) as srv:
        yield srv


def _frames(views, seed=0):
    return make_frames(views, seed, HW)


def _png(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def _claiming(height: int, width: int) -> bytes:
    """A 320x240 JPEG whose frame header (SOF0) is patched to claim `height` x `width` pixels."""
    buf = io.BytesIO()
    Image.fromarray(make_frames(1, 3, (240, 320))[0]).save(buf, format="JPEG", quality=85)
    data = buf.getvalue()
    sof = data.index(b"\xff\xc0")
    return data[: sof + 5] + height.to_bytes(2, "big") + width.to_bytes(2, "big") + data[sof + 9 :]


def _start_cases(views):
    """(name, start message, expected code, a word the message must contain)."""
    ok = _frames(views)
    good_mask = np.zeros(HW, np.uint8)
    good_mask[10:30, 10:30] = 1
    last = views - 1
    big_jpegs = [simplejpeg.encode_jpeg(np.full((600, 800, 3), 128, np.uint8)), *ok[1:]]  # view 0 large, flat
    cases = [
        ("no prompt", {"type": "start", "frames": ok, "timestamp": 0.0}, "missing_field", "prompt"),
        ("no frames", {"type": "start", "prompt": P.text_prompt("a man"), "timestamp": 0.0}, "missing_field", "frames"),
        ("bad timestamp", P.start_message(P.text_prompt("a man"), ok, float("nan")), "bad_field", "finite"),
        ("prompt type", P.start_message({"type": "scribble"}, ok, 0.0), "bad_field", "text, point, box, mask"),
        ("view index", P.start_message(P.box_prompt(1, 1, 9, 9, view=views), ok, 0.0), "bad_view", f"0..{last}"),
        ("empty text", P.start_message(P.text_prompt("   "), ok, 0.0), "bad_text", "besides whitespace"),
        ("long text", P.start_message(P.text_prompt("red " * 40), ok, 0.0), "bad_text", "BPE tokens"),
        ("huge text", P.start_message(P.text_prompt("x" * 1000), ok, 0.0), "bad_text", "at most"),
        ("text type", P.start_message({"type": "text", "text": 5}, ok, 0.0), "bad_field", "'text' must be str"),
        ("box outside", P.start_message(P.box_prompt(10, 10, 90, 50), ok, 0.0), "bad_box", "x2 <= 80"),
        ("box empty", P.start_message(P.box_prompt(10, 10, 10, 50), ok, 0.0), "bad_box", "x1 < x2"),
        ("box negative", P.start_message(P.box_prompt(-1, 10, 20, 50), ok, 0.0), "bad_box", "0 <= x1"),
        ("box form", P.start_message({"type": "box", "box": [1, 2, 3]}, ok, 0.0), "bad_field", "4 numbers"),
        ("point outside", P.start_message(P.point_prompt(10, 60), ok, 0.0), "bad_point", "y < 60"),
        ("mask size", P.start_message(P.mask_prompt(np.ones((10, 10), np.uint8)), ok, 0.0), "bad_mask", "[60, 80]"),
        ("mask empty", P.start_message(P.mask_prompt(np.zeros(HW, np.uint8)), ok, 0.0), "bad_mask", "empty"),
        ("mask dtype", P.start_message(P.mask_prompt(np.ones(HW, np.float32)), ok, 0.0), "bad_mask", "uint8"),
        (
            "mask png size",
            P.start_message(P.mask_prompt(_png(np.ones((5, 5), np.uint8))), ok, 0.0),
            "bad_mask",
            "80x60",
        ),
        ("mask not png", P.start_message(P.mask_prompt(b"\x89PNGnot really"), ok, 0.0), "bad_mask", "PNG"),
        (
            "tiny mask",
            P.start_message(
                P.mask_prompt(_png(np.pad(np.ones((1, 1), np.uint8), ((300, 299), (400, 399))))), big_jpegs, 0.0
            ),
            "bad_mask",
            "too small",
        ),  # gone when downscaled
        (
            "frame dtype",
            P.start_message(P.text_prompt("a man"), [f.astype(np.float32) for f in ok], 0.0),
            "bad_dtype",
            "uint8",
        ),
        (
            "frame shape",
            P.start_message(P.text_prompt("a man"), [f[..., :2] for f in ok], 0.0),
            "bad_shape",
            "[H, W, 3]",
        ),
        ("frame count", P.start_message(P.text_prompt("a man"), ok[:-1] + ok + ok, 0.0), "bad_shape", "per view"),
        ("not jpeg", P.start_message(P.text_prompt("a man"), [b"GIF89a"] + ok[1:], 0.0), "bad_image", "not JPEG"),
        (
            "broken jpeg",
            P.start_message(P.text_prompt("a man"), [b"\xff\xd8\xff\xe0garbage"] + ok[1:], 0.0),
            "bad_image",
            "decodable",
        ),
        ("frame type", P.start_message(P.text_prompt("a man"), ["hello"] + ok[1:], 0.0), "bad_image", "JPEG bytes"),
        (  # 10 KB that would decode into 16 M zero-filled pixels: refused before decoding
            "jpeg size lie",
            P.start_message(P.text_prompt("a man"), [_claiming(4096, 4096)] + ok[1:], 0.0),
            "bad_image",
            "ends before its last block",
        ),
        (
            "jpeg rows lie",
            P.start_message(P.text_prompt("a man"), [_claiming(480, 320)] + ok[1:], 0.0),
            "bad_image",
            "ends before its last block",
        ),
        (
            "geometry half",
            P.start_message(P.text_prompt("a man"), ok, 0.0, intrinsics=np.ones((views, 4))),
            "missing_field",
            "together",
        ),
        (
            "geometry shape",
            P.start_message(
                P.text_prompt("a man"), ok, 0.0, intrinsics=np.ones((views, 3)), poses=np.zeros((views, 7))
            ),
            "bad_shape",
            f"[{views}, 4]",
        ),
    ]
    return cases


def _check_error(reply: dict, code: str, word: str) -> None:
    assert reply["type"] == P.ERROR and reply["code"] == code, reply
    assert word in reply["message"], reply["message"]
    _no_leaks(reply["message"])


def _no_leaks(text: str) -> None:
    assert "Traceback" not in text and "/work/" not in text and ".py" not in text and "site-packages" not in text


def test_ws_bad_inputs_are_answered_and_the_connection_stays_open(server, views):
    with WsClient(server) as ws:
        ws.send_raw(b"\xc1\x00")
        _check_error(ws.recv(), "bad_message", "msgpack")
        ws.send_raw("a text frame")
        _check_error(ws.recv(), "bad_message", "binary")
        ws.send_raw(msgpack.packb([1, 2]))
        _check_error(ws.recv(), "bad_message", "map")
        ws.send_raw(msgpack.packb({"x": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}}))
        _check_error(ws.recv(), "bad_array", "not allowed")
        _check_error(ws.request({"type": "dance"}), "unknown_type", "start, resume")
        _check_error(ws.request(P.step_message(_frames(views), 0.1, 1, 0)), "no_session", "start")
        _check_error(ws.request(P.resume_message("nope", "nope")), "unknown_session", "nope")
        _check_error(ws.request(P.resume_message(3, None)), "bad_field", "strings")
        for name, msg, code, word in _start_cases(views):
            msg["id"] = name
            reply = ws.request(msg)
            assert reply.get("id") == name
            _check_error(reply, code, word)
        big = [np.zeros((250, 250, 3), np.uint8)] * views  # over LIMIT, under the 2 x LIMIT where the WS layer closes
        _check_error(ws.request(P.start_message(P.text_prompt("a man"), big, 0.0)), "payload_too_large", str(LIMIT))

        # after all that, the same connection opens a session and steps
        good = ws.request(P.start_message(P.text_prompt("a man"), _frames(views), 0.0))
        assert good["type"] == P.SESSION, good
        _check_error(ws.request(P.start_message(P.text_prompt("a man"), _frames(views), 0.0)), "session_open", "prompt")
        _check_error(
            ws.request({"type": "step", "frames": _frames(views), "timestamp": 0.1, "epoch": 0}), "missing_field", "seq"
        )
        _check_error(ws.request(P.step_message(_frames(views), 0.0, 1, 0)), "out_of_order", "timestamp")
        not_reprompts = {"no prompt", "no frames", "bad timestamp", "geometry half", "geometry shape"}
        for name, msg, code, word in _start_cases(views):  # the same prompts as re-prompts leave the session intact
            if name in not_reprompts:
                continue
            _check_error(ws.request(P.prompt_message(msg["prompt"], msg["frames"], 0.05)), code, word)
        result = ws.request(P.step_message(_frames(views, 1), 0.1, 1, 0))
        assert result["type"] == P.RESULT and result["epoch"] == 0, result


def test_http_bad_inputs(server, views):
    with httpx.Client(base_url=server.http, timeout=60) as client:
        for name, msg, code, word in _start_cases(views):
            status, reply = http_post(client, P.HTTP_SESSIONS, msg)
            assert status == P.ERROR_CODES[code][0] and 400 <= status < 500, (name, status, reply)
            _check_error(reply, code, word)

        r = client.post(
            P.HTTP_SESSIONS, content=b"\x93\x01", headers={"content-type": P.MSGPACK, "accept": "application/json"}
        )
        assert r.status_code == 400 and r.json()["code"] == "bad_message"
        r = client.post(P.HTTP_SESSIONS, content=b"{nope", headers={"content-type": "application/json"})
        assert r.status_code == 400 and r.json()["code"] == "bad_message"
        r = client.post(P.HTTP_SESSIONS, content=b"x", headers={"content-type": "text/plain"})
        assert r.status_code == 400 and "application/msgpack" in r.json()["message"]
        r = client.post(P.HTTP_SESSIONS, json={"type": "step"})
        assert r.status_code == 400 and r.json()["code"] == "unknown_type"
        r = client.post(
            P.HTTP_SESSIONS,
            content=b"\0" * (LIMIT + 1),
            headers={"content-type": P.MSGPACK, "accept": "application/json"},
        )
        assert r.status_code == 413 and r.json()["code"] == "payload_too_large"
        r = client.get("/v1/nothing")
        assert r.status_code == 404 and r.json()["code"] == "not_found"
        r = client.put(P.HTTP_SESSIONS)
        assert r.status_code == 405 and r.json()["code"] == "method_not_allowed"

        status, start = http_post(client, P.HTTP_SESSIONS, P.start_message(P.text_prompt("a man"), _frames(views), 0.0))
        assert status == 201
        path = f"{P.HTTP_SESSIONS}/{start['session_id']}"
        status, reply = http_post(client, path + "/step", P.step_message(_frames(views), 0.1, 1, 0))
        assert (status, reply["code"]) == (400, "missing_field") and P.SECRET_HEADER in reply["message"]
        status, reply = http_post(
            client, f"{P.HTTP_SESSIONS}/unknown/step", P.step_message(_frames(views), 0.1, 1, 0), secret="x"
        )
        assert (status, reply["code"]) == (404, "unknown_session")
        jpeg = simplejpeg.encode_jpeg(np.zeros((8, 8, 3), np.uint8))
        status, reply = http_post(
            client, path + "/step", P.step_message([jpeg[:20]] * views, 0.1, 1, 0), secret=start["secret"]
        )
        assert (status, reply["code"]) == (422, "bad_image")  # a JPEG that fits the schema but does not decode
        status, reply = http_post(
            client, path + "/step", P.step_message(_frames(views), 0.1, 1, 0), secret=start["secret"]
        )
        assert status == 200 and reply["type"] == P.RESULT  # the failed step left the session as it was
        r = client.delete(path, headers={P.SECRET_HEADER: start["secret"]})
        assert r.status_code == 200
        status, reply = http_post(
            client, path + "/step", P.step_message(_frames(views), 0.2, 2, 0), secret=start["secret"]
        )
        assert (status, reply["code"]) == (404, "unknown_session")


def test_too_many_sessions(views):
    with ServerProcess("--max-sessions", "1") as srv, httpx.Client(base_url=srv.http, timeout=60) as client:
        msg = P.start_message(P.text_prompt("a man"), _frames(views), 0.0)
        assert http_post(client, P.HTTP_SESSIONS, msg)[0] == 201
        status, reply = http_post(client, P.HTTP_SESSIONS, msg)
        assert (status, reply["code"]) == (429, "too_many_sessions")


def test_codec_errors_reach_the_client_readably(server):
    """A float64 frame is refused with the dtype named, not re-quantised."""
    frame = codec.unpackb(codec.packb({"f": np.zeros((4, 4, 3))}))["f"]
    assert frame.dtype == np.float64
    with WsClient(server) as ws:
        _check_error(
            ws.request(P.start_message(P.text_prompt("a man"), [frame] * ws.metadata["views"], 0.0)),
            "bad_dtype",
            "float64",
        )
