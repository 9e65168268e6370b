"""A full session per prompt type, over WebSocket and over HTTP, against a real `uss-serve` process: every result
equals the in-process reference (ONNX Runtime + the Rust core called directly) for the same frames."""

import io

import httpx
import numpy as np
import pytest
from PIL import Image
from server_harness import (
    Reference,
    WsClient,
    assert_result_matches,
    box_mask,
    http_post,
    make_frames,
    model_config,
    model_file,
)
from uss_client import protocol as P

from uss_serve.model_config import default_poses

HW = (120, 160)  # frame (H, W) pixels; the model input is square, so the squash resize changes the aspect
STEPS = 3


def _prompts(views: int) -> dict[str, dict]:
    last = views - 1
    return {
        "text": P.text_prompt("the woman in the blue jacket"),
        "point": P.point_prompt(60, 50, view=min(1, last)),
        "box": P.box_prompt(40, 20, 110, 100, view=0),
        "mask": P.mask_prompt(box_mask(HW, (30, 20, 90, 110)), view=last),
    }


def _frames(views: int, seed: int) -> list:
    # Mixed on purpose: view 0 as JPEG bytes, the others as raw uint8 arrays.
    return make_frames(views, seed, HW, jpeg_views=(0,))


@pytest.mark.parametrize("kind", ["text", "point", "box", "mask"])
def test_ws_session_matches_reference(server, views, kind):
    prompt = _prompts(views)[kind]
    ref = Reference()
    with WsClient(server) as ws:
        # A client that names no protocol version (this one) is served version 1, as before version 2 existed.
        assert ws.metadata["type"] == P.METADATA and ws.metadata["protocol_version"] == 1
        frames = _frames(views, 0)
        reply = ws.request(P.start_message(prompt, frames, timestamp=10.0, request_id="s"))
        assert reply["type"] == P.SESSION and reply["id"] == "s" and reply["epoch"] == 0, reply
        assert reply["prompt_type"] == kind
        assert_result_matches(reply["result"], ref.open(prompt, frames, 10.0))
        for i in range(1, STEPS + 1):
            frames = _frames(views, i)
            got = ws.request(P.step_message(frames, timestamp=10.0 + 0.1 * i, seq=i, epoch=0))
            assert got["seq"] == i and got["epoch"] == 0 and got["dropped"] == 0
            assert_result_matches(got, ref.step(frames, 10.0 + 0.1 * i))

        # reset keeps the prompt, empties the memory, and opens epoch 1
        assert ws.request(P.reset_message()) == {"type": P.RESET_DONE, "epoch": 1}
        ref.reset()
        frames = _frames(views, 7)
        got = ws.request(P.step_message(frames, timestamp=11.0, seq=1, epoch=1))
        assert_result_matches(got, ref.step(frames, 11.0))
        assert ws.request(P.close_message())["type"] == P.CLOSED


@pytest.mark.parametrize("kind", ["text", "point", "box", "mask"])
def test_http_session_matches_reference(server, views, kind):
    prompt = dict(_prompts(views)[kind])
    if kind == "mask":  # over HTTP, send the mask as PNG bytes
        buf = io.BytesIO()
        Image.fromarray(prompt["mask"] * 255).save(buf, format="PNG")
        prompt["mask"] = buf.getvalue()
    ref = Reference()
    with httpx.Client(base_url=server.http, timeout=60) as client:
        frames = _frames(views, 20)
        status, reply = http_post(client, P.HTTP_SESSIONS, P.start_message(prompt, frames, timestamp=5.0))
        assert status == 201, reply
        ref_prompt = dict(prompt, mask=_prompts(views)["mask"]["mask"]) if kind == "mask" else prompt
        assert_result_matches(reply["result"], ref.open(ref_prompt, frames, 5.0))
        sid, secret = reply["session_id"], reply["secret"]
        for i in range(1, STEPS + 1):
            frames = _frames(views, 20 + i)
            status, got = http_post(
                client,
                f"{P.HTTP_SESSIONS}/{sid}/step",
                P.step_message(frames, 5.0 + 0.1 * i, seq=i, epoch=0),
                secret=secret,
            )
            assert status == 200
            assert_result_matches(got, ref.step(frames, 5.0 + 0.1 * i))
        r = client.delete(f"{P.HTTP_SESSIONS}/{sid}", headers={P.SECRET_HEADER: secret})
        assert r.status_code == 200 and r.json()["type"] == P.CLOSED


def test_reprompt_and_geometry_match_reference(server, views):
    """Start a box session with camera geometry, re-prompt it with text: new epoch, fresh memory, same graph."""
    ref = Reference()
    intrinsics = np.tile(np.array([[100.0, 100.0, 80.0, 60.0]], np.float32), (views, 1))  # frame pixels
    poses = default_poses(views)
    frames = _frames(views, 40)
    prompts = _prompts(views)
    with WsClient(server) as ws:
        reply = ws.request(P.start_message(prompts["box"], frames, 1.0, intrinsics=intrinsics, poses=poses))
        assert_result_matches(reply["result"], ref.open(prompts["box"], frames, 1.0, intrinsics, poses))
        frames = _frames(views, 41)
        assert_result_matches(ws.request(P.step_message(frames, 1.1, 1, 0)), ref.step(frames, 1.1))
        frames = _frames(views, 42)
        reply = ws.request(P.prompt_message(prompts["text"], frames, 1.2))
        assert reply["type"] == P.PROMPTED and reply["epoch"] == 1 and reply["prompt_type"] == "text"
        assert_result_matches(reply["result"], ref.open(prompts["text"], frames, 1.2, intrinsics, poses))
        frames = _frames(views, 43)
        assert_result_matches(ws.request(P.step_message(frames, 1.3, 1, 1)), ref.step(frames, 1.3))


def test_json_bodies_work_for_small_messages(server, views):
    """JSON with nested lists carries the same messages (for curl and debugging); replies follow Accept."""
    frames = [f.tolist() for f in make_frames(views, 50, (8, 8))]
    body = {"prompt": {"type": "point", "point": [4, 4], "view": 0}, "frames": frames, "timestamp": 0.0}
    with httpx.Client(base_url=server.http, timeout=60) as client:
        r = client.post(P.HTTP_SESSIONS, json=body)
        assert r.status_code == 201, r.text
        reply = r.json()
        assert len(reply["result"]["waypoints"]) == model_config(model_file()).num_waypoints
        r = client.post(
            f"{P.HTTP_SESSIONS}/{reply['session_id']}/reset", json={}, headers={P.SECRET_HEADER: reply["secret"]}
        )
        assert r.status_code == 200 and r.json() == {"type": "reset", "epoch": 1}
