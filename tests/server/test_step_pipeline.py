"""The step pipeline in-process: the paper's fallback with dead reckoning, and frame checks.

The seeded model's presence hovers around 0.5, so the fallback is driven here by giving `finish` the real
step outputs with the presence logits pushed below 0 (every view < 0.5)."""

import math

import numpy as np
import pytest
from server_harness import make_frames, model_file
from uss_client import protocol as P
from uss_client.protocol import ProtocolError

from uss_serve import core
from uss_serve.dead_reckoning import dead_reckon
from uss_serve.engine import Engine
from uss_serve.prompt_encoding import parse_prompt
from uss_serve.step_parsing import StepRequest, jpeg_size, parse_frames
from uss_serve.track_state import TrackState
from uss_serve.velocity import VelocityLimits


@pytest.fixture(scope="module")
def engine():
    return Engine(model_file(), threads=1)


def _state(engine) -> TrackState:
    st = TrackState(engine, VelocityLimits())
    spec = parse_prompt(
        P.text_prompt("the man in black"), engine.config.views, _tokenizer(), engine.config.max_text_nouns
    )
    st.open(spec, StepRequest(make_frames(engine.config.views, 0), 0.0, 0, None))
    return st


def _tokenizer():
    from uss_serve.tokenizer import ClipTokenizer

    return ClipTokenizer()


def _velocity(plan, cfg, previous, dt):
    lim = VelocityLimits()
    return core.waypoints_to_velocity(
        np.asarray(plan, np.float64),
        cfg.waypoint_dt,
        max_forward=lim.max_forward,
        max_backward=lim.max_backward,
        max_lateral=lim.max_lateral,
        max_yaw_rate=lim.max_yaw_rate,
        previous=previous,
        dt=dt,
    )


def _step_with_presence(engine, st: TrackState, seq: int, logit: float) -> tuple[dict, dict]:
    """One step of `st` on fresh frames with every view's presence logit set to `logit`: (outputs, reply)."""
    prepared = st.prepare(StepRequest(make_frames(engine.config.views, seq), 0.2 * seq, seq, 0))
    outputs = dict(engine.step(prepared.feeds))
    outputs["presence_logits"] = np.full_like(outputs["presence_logits"], logit)
    return outputs, st.finish(prepared, outputs, 0.0)


def test_fallback_follows_the_previous_plan_until_it_runs_out(engine):
    cfg = engine.config
    st = _state(engine)
    m = cfg.num_waypoints
    _step_with_presence(engine, st, 1, 3.0)  # the target seen: the plan is the model's m waypoints
    pushed = st.bank.frames_pushed
    for i in range(1, m + 2):
        plan_before, command_before = st.plan.astype(np.float64), tuple(st.command)
        prepared = st.prepare(StepRequest(make_frames(cfg.views, i + 1), 0.2 * (i + 1), i + 1, 0))
        outputs = dict(engine.step(prepared.feeds))
        outputs["presence_logits"] = np.full_like(outputs["presence_logits"], -3.0)  # every view absent
        reply = st.finish(prepared, outputs, 0.0)
        assert reply["fallback"] is True and np.all(reply["presence"] < 0.5)
        np.testing.assert_array_equal(reply["waypoints"], outputs["waypoints"][0])  # the model's plan is reported
        expected = dead_reckon(plan_before, command_before, 0.2)[1:] if len(plan_before) else plan_before
        np.testing.assert_allclose(reply["plan"], expected, rtol=1e-6, atol=1e-6)
        assert len(reply["plan"]) == max(m - i, 0)
        if len(expected):
            np.testing.assert_allclose(reply["velocity"], _velocity(expected, cfg, command_before, 0.2), atol=1e-6)
        else:
            np.testing.assert_array_equal(reply["velocity"], [0, 0, 0])  # nothing left to follow: stand still
    assert st.bank.frames_pushed == pushed + m + 1  # frames seen during a fallback still enter the memory

    _, reply = _step_with_presence(engine, st, 99, 3.0)
    assert reply["fallback"] is False and len(reply["plan"]) == m  # target seen again: the model's plan


@pytest.mark.parametrize(
    ("command", "dt"),
    [((1.0, 0.0, 0.0), 0.5), ((0.0, 0.4, 0.0), 1.0), ((0.0, 0.0, math.pi / 2), 1.0), ((0.8, -0.2, 0.7), 0.6)],
)
def test_dead_reckoning_matches_integrated_motion(command, dt):
    """Plan points moved into the new robot frame equal an Euler integration of the constant twist."""
    plan = np.array([[1.0, 0.0], [2.0, 0.5], [3.0, -1.0]])
    x = y = th = 0.0
    n = 20000
    vx, vy, wz = command
    for _ in range(n):  # robot pose in the old frame (+x forward, +y left, +yaw counter-clockwise)
        x += (vx * math.cos(th) - vy * math.sin(th)) * dt / n
        y += (vx * math.sin(th) + vy * math.cos(th)) * dt / n
        th += wz * dt / n
    c, s = math.cos(th), math.sin(th)
    rel = plan - [x, y]
    want = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], axis=1)
    np.testing.assert_allclose(dead_reckon(plan, command, dt), want, atol=1e-4)


def test_pure_rotation_example():
    """Turning 90 degrees left in place: a point 2 m ahead is now 2 m to the right."""
    got = dead_reckon(np.array([[2.0, 0.0]]), (0.0, 0.0, math.pi / 2), 1.0)
    np.testing.assert_allclose(got, [[0.0, -2.0]], atol=1e-12)


def test_frame_checks():
    import simplejpeg

    jpeg = simplejpeg.encode_jpeg(np.zeros((33, 47, 3), np.uint8))
    assert jpeg_size(jpeg) == (33, 47)
    assert parse_frames([jpeg], 1) == ([jpeg], [jpeg_size(jpeg)])
    bomb = _claims(jpeg, 5000, 47)
    assert jpeg_size(bomb) == (5000, 47)
    with pytest.raises(ProtocolError, match="largest side"):
        parse_frames([bomb], 1)
    with pytest.raises(ProtocolError, match="sides 1..4096"):
        parse_frames([np.zeros((0, 4, 3), np.uint8)], 1)


def _claims(jpeg: bytes, h: int, w: int) -> bytes:
    """The same JPEG with its start-of-frame header claiming another size."""
    i = 2
    while jpeg[i + 1] not in (0xC0, 0xC1, 0xC2):
        i += 2 + int.from_bytes(jpeg[i + 2 : i + 4], "big")
    return jpeg[: i + 5] + h.to_bytes(2, "big") + w.to_bytes(2, "big") + jpeg[i + 9 :]


def test_all_jpeg_frames_take_the_fused_scaled_decode(engine):
    """Every view JPEG: the model input is the Rust core's fused scaled decode + resize, exactly; a raw view among
    them sends all through decode, then resize (timed apart)."""
    st = TrackState(engine, VelocityLimits())
    views = engine.config.views
    frames = make_frames(views, 7, (480, 640), jpeg_views=range(views))
    timing = {}
    sizes = st.decode_and_preprocess(StepRequest(frames, 0.0, 0, None), timing)
    pre = engine.preprocess
    want = core.preprocess_jpeg(frames, pre.size, pre.mean, pre.std, antialias=pre.antialias)
    assert sizes == [(480, 640)] * views and timing["preprocess_ms"] == 0.0
    np.testing.assert_array_equal(st.images[0], want)
    mixed = [core.decode_jpeg(frames[0]), *frames[1:]]
    timing = {}
    st.decode_and_preprocess(StepRequest(mixed, 0.0, 0, None), timing)
    assert timing["preprocess_ms"] > 0.0
    decoded = [core.decode_jpeg(f) if isinstance(f, bytes) else f for f in mixed]
    full = core.preprocess(decoded, pre.size, pre.mean, pre.std, antialias=pre.antialias)
    np.testing.assert_array_equal(st.images[0], full)
