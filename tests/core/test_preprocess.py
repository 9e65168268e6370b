"""uss_serve.core preprocessing and JPEG decoding against PIL, OpenCV, simplejpeg and numpy.

Tolerances: the resize matches PIL `BILINEAR` (antialias=True) and OpenCV `INTER_LINEAR` (antialias=False)
to within 1 level of 255 before normalisation; normalisation itself is bit-identical to numpy's float32
`(x / 255 - mean) / std`. JPEG decoding (zune-jpeg) is within a few levels of libjpeg-turbo.
"""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
import simplejpeg
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from uss_serve import core
from uss_serve.model_config import get_config

MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


def normalise(rgb: np.ndarray, mean=MEAN, std=STD) -> np.ndarray:
    """The reference: uint8 [H, W, 3] -> float32 [3, H, W], as PE's transform computes it in numpy."""
    x = rgb.astype(np.float32) / 255.0
    return ((x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)).transpose(2, 0, 1)


def pil_resize(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    return np.asarray(Image.fromarray(rgb).resize((hw[1], hw[0]), Image.BILINEAR))


def level_tolerance(std=STD) -> float:
    """One level of 255, in normalised units, plus float32 rounding."""
    return 1.0 / 255.0 / min(std) + 1e-5


def scene(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A camera-like frame: smooth gradients, hard edges and sensor noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([x / max(w, 1) * 255, y / max(h, 1) * 255, 128 + 100 * np.sin(x / 17 + y / 29)], -1)
    img[h // 4 : h // 2, w // 3 : w // 2] = (220, 30, 40)
    img += rng.normal(0, 6, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.mark.parametrize(
    ("src", "dst"),
    [
        ((720, 1280), (512, 512)),  # the paper's input from a 720p camera
        ((480, 848), (512, 512)),  # D455 at 848x480, upscaled vertically
        ((480, 848), (224, 224)),
        ((100, 120), (512, 384)),  # upscaling both ways
        ((37, 53), (19, 7)),
        ((1, 1), (4, 4)),
        ((64, 64), (64, 64)),  # same size: normalisation only
    ],
)
def test_matches_pil_bilinear_within_one_level(src, dst):
    rng = np.random.default_rng(sum(src + dst))
    frames = [rng.integers(0, 256, (*src, 3), dtype=np.uint8), scene(*src)]
    out = core.preprocess(frames, dst, MEAN, STD)
    assert out.shape == (2, 3, *dst) and out.dtype == np.float32
    for view, frame in enumerate(frames):
        ref = normalise(pil_resize(frame, dst))
        np.testing.assert_allclose(out[view], ref, rtol=0, atol=level_tolerance())
        if src == dst:
            np.testing.assert_array_equal(out[view], ref)  # no resize: bit-identical to numpy


@pytest.mark.parametrize(("src", "dst"), [((720, 1280), (512, 512)), ((480, 848), (224, 224)), ((50, 40), (128, 96))])
def test_opencv_mode_matches_inter_linear_within_one_level(src, dst):
    frame = np.random.default_rng(1).integers(0, 256, (*src, 3), dtype=np.uint8)
    out = core.preprocess([frame], dst, MEAN, STD, antialias=False)
    ref = normalise(cv2.resize(frame, (dst[1], dst[0]), interpolation=cv2.INTER_LINEAR))
    np.testing.assert_allclose(out[0], ref, rtol=0, atol=level_tolerance())


def test_antialiasing_differs_from_interpolation_when_downscaling():
    # Guards against the two modes silently being the same filter: a fine checkerboard averages to grey
    # under PIL's widened kernel but not under a 2x2 interpolation.
    board = (np.indices((480, 640)).sum(0) % 2 * 255).astype(np.uint8)[..., None].repeat(3, -1)
    pil_like = core.preprocess([board], 96, (0, 0, 0), (1, 1, 1))
    cv_like = core.preprocess([board], 96, (0, 0, 0), (1, 1, 1), antialias=False)
    assert np.abs(pil_like - 0.5).max() < 0.05
    assert np.abs(cv_like - 0.5).max() > 0.2


def test_non_contiguous_frames_match_their_contiguous_copies():
    frame = scene(300, 400)
    bgr = np.ascontiguousarray(frame[..., ::-1])
    views = {
        "crop": scene(400, 500)[50:350, 60:460],
        "channel flip": bgr[..., ::-1],
        "fortran": np.asfortranarray(frame),
        "column step": scene(300, 800)[:, ::2],
    }
    for name, view in views.items():
        assert not view.flags.c_contiguous, name
        got = core.preprocess([view], 128, MEAN, STD)
        np.testing.assert_array_equal(got, core.preprocess([np.ascontiguousarray(view)], 128, MEAN, STD), err_msg=name)


def test_views_of_different_sizes_stacked_array_and_tuple_size():
    a, b = scene(480, 848, 1), scene(720, 1280, 2)
    out = core.preprocess((a, b), (96, 128), MEAN, STD)
    assert out.shape == (2, 3, 96, 128)
    np.testing.assert_array_equal(out[1], core.preprocess([b], (96, 128), MEAN, STD)[0])
    stacked = np.stack([a, scene(480, 848, 3)])  # [v, H, W, 3]
    np.testing.assert_array_equal(
        core.preprocess(stacked, 64, MEAN, STD), core.preprocess(list(stacked), 64, MEAN, STD)
    )


def test_out_is_filled_in_place_and_returned():
    cfg = get_config("tiny")
    frames = [scene(480, 848, v) for v in range(cfg.views)]
    images = np.full((1, cfg.views, 3, cfg.image_size, cfg.image_size), np.nan, np.float32)  # graph's `images`
    result = core.preprocess(frames, cfg.image_size, cfg.image_mean, cfg.image_std, out=images[0])
    assert result is not None and np.shares_memory(result, images)
    assert not np.isnan(images).any()
    np.testing.assert_array_equal(images[0], core.preprocess(frames, cfg.image_size, cfg.image_mean, cfg.image_std))
    mean, std = (np.array(x, np.float32).reshape(3, 1, 1) for x in (cfg.image_mean, cfg.image_std))
    low, high = -mean / std - 1e-5, (1 - mean) / std + 1e-5  # pixels in [0, 1], normalised
    assert np.all(images >= low) and np.all(images <= high)


def test_float16_output_is_the_rounded_float32_output():
    frames = [scene(240, 320)]
    f32 = core.preprocess(frames, 64, MEAN, STD)
    f16 = core.preprocess(frames, 64, MEAN, STD, dtype="float16")
    assert f16.dtype == np.float16
    np.testing.assert_array_equal(f16, f32.astype(np.float16))
    out = np.empty((1, 3, 64, 64), np.float16)
    assert core.preprocess(frames, 64, MEAN, STD, out=out) is out  # out's dtype picks float16
    np.testing.assert_array_equal(out, f16)
    np.testing.assert_array_equal(core.preprocess(frames, 64, MEAN, STD, dtype=np.float16), f16)


def test_two_threads_give_the_same_result():
    frames = [scene(480, 848, v) for v in range(3)]
    one = core.preprocess(frames, 128, MEAN, STD)
    core.set_num_threads(2)
    try:
        assert core.get_num_threads() == 2
        two = core.preprocess(frames, 128, MEAN, STD)
    finally:
        core.set_num_threads(1)
    np.testing.assert_array_equal(one, two)
    assert core.get_num_threads() == 1


@settings(max_examples=30, deadline=None)
@given(
    src=st.tuples(st.integers(1, 70), st.integers(1, 70)),
    dst=st.tuples(st.integers(1, 70), st.integers(1, 70)),
    seed=st.integers(0, 2**16),
    antialias=st.booleans(),
)
def test_property_any_sizes_match_the_reference(src, dst, seed, antialias):
    frame = np.random.default_rng(seed).integers(0, 256, (*src, 3), dtype=np.uint8)
    out = core.preprocess([frame], dst, MEAN, STD, antialias=antialias)
    if antialias:
        resized = pil_resize(frame, dst)
    else:
        resized = cv2.resize(frame, (dst[1], dst[0]), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_allclose(out[0], normalise(resized), rtol=0, atol=level_tolerance())


# --- JPEG -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("subsampling", ["444", "422", "420"])
def test_decode_matches_libjpeg_turbo_within_a_few_levels(subsampling):
    frame = scene(480, 848)
    data = simplejpeg.encode_jpeg(frame, quality=90, colorsubsampling=subsampling)
    got = core.decode_jpeg(data)
    assert got.shape == (480, 848, 3) and got.dtype == np.uint8
    for ref in (simplejpeg.decode_jpeg(data), np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))):
        diff = np.abs(got.astype(np.int16) - ref)
        assert diff.max() <= 4 and diff.mean() < 0.5, (diff.max(), diff.mean())


def test_decode_grayscale_progressive_and_cmyk():
    frame = scene(120, 160)
    gray = simplejpeg.encode_jpeg(frame[..., :1].copy(), colorspace="GRAY")
    got = core.decode_jpeg(gray)
    assert got.shape == (120, 160, 3)
    assert (got[..., 0] == got[..., 1]).all() and (got[..., 0] == got[..., 2]).all()
    assert np.abs(got[..., 0].astype(np.int16) - simplejpeg.decode_jpeg(gray, colorspace="GRAY")[..., 0]).max() <= 2
    for mode, kwargs in (("RGB", {"progressive": True}), ("CMYK", {})):
        buf = io.BytesIO()
        Image.fromarray(frame).convert(mode).save(buf, "JPEG", quality=92, **kwargs)
        ref = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
        assert np.abs(core.decode_jpeg(buf.getvalue()).astype(np.int16) - ref).max() <= 4, mode


def test_fused_jpeg_path_equals_decode_then_preprocess():
    """At a model input that no DCT scale covers (480 rows for 256) the fused path decodes at full size; the
    scaled decode for smaller inputs is tested against libjpeg-turbo's in test_jpeg_scaled.py."""
    jpegs = [simplejpeg.encode_jpeg(scene(480, 848, v), quality=85) for v in range(3)]
    fused = core.preprocess_jpeg(jpegs, 256, MEAN, STD)
    np.testing.assert_array_equal(fused, core.preprocess([core.decode_jpeg(j) for j in jpegs], 256, MEAN, STD))
    out = np.zeros((3, 3, 128, 128), np.float16)
    core.preprocess_jpeg(jpegs, 128, MEAN, STD, out=out, antialias=False)
    ref = core.preprocess([core.decode_jpeg(j) for j in jpegs], 128, MEAN, STD, dtype="float16", antialias=False)
    np.testing.assert_array_equal(out, ref)


def test_truncated_and_garbage_jpegs_are_errors():
    data = simplejpeg.encode_jpeg(scene(64, 80), quality=90)
    with pytest.raises(ValueError, match=r"^data: not a decodable JPEG"):
        core.decode_jpeg(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"^jpegs\[1\]: not a decodable JPEG"):
        core.preprocess_jpeg([data, b"\xff\xd8 garbage"], 32, MEAN, STD)
    with pytest.raises(TypeError, match=r"^data: got an object of type bytearray, expected bytes"):
        core.decode_jpeg(bytearray(data))
    with pytest.raises(TypeError, match=r"^jpegs\[0\]: got a uint8 array"):
        core.preprocess_jpeg([np.frombuffer(data, np.uint8)], 32, MEAN, STD)


# --- argument errors: each names the argument, what it got and what it expected ----------------------

FRAME = np.zeros((8, 8, 3), np.uint8)


@pytest.mark.parametrize(
    ("kwargs", "error", "pattern"),
    [
        ({"frames": 3}, TypeError, r"^frames: got an object of type int, expected a sequence"),
        ({"frames": FRAME}, ValueError, r"^frames: got a uint8 array of shape \(8, 8, 3\), .*wrap a single frame"),
        ({"frames": []}, ValueError, r"^frames: got an empty sequence, expected at least one view"),
        ({"frames": [FRAME, FRAME.astype(np.float32)]}, TypeError, r"^frames\[1\]: got a float32 array .* uint8"),
        ({"frames": [np.zeros((8, 8, 4), np.uint8)]}, ValueError, r"^frames\[0\]: got shape \(8, 8, 4\)"),
        ({"frames": [np.zeros((8, 8), np.uint8)]}, ValueError, r"^frames\[0\]: got a uint8 array of shape \(8, 8\)"),
        ({"frames": [[[1, 2, 3]]]}, TypeError, r"^frames\[0\]: got an object of type list, expected a numpy"),
        ({"size": 0}, ValueError, r"^size: got 0, expected sizes >= 1"),
        ({"size": (4, -2)}, ValueError, r"^size: got -2"),
        ({"size": "512"}, TypeError, r"^size: got '512', expected an int or a \(height, width\) tuple"),
        ({"mean": (0.5, 0.5)}, ValueError, r"^mean: got 2 values, expected three floats"),
        ({"mean": "abc"}, TypeError, r"^mean: got 'abc'"),
        ({"std": (0.5, 0.0, 0.5)}, ValueError, r"^std\[1\]: got 0, expected a number > 0"),
        ({"std": (0.5, float("nan"), 0.5)}, ValueError, r"^std\[1\]: got NaN, expected a finite number"),
        ({"out": np.zeros((1, 3, 4, 4), np.float32)}, ValueError, r"^out: got a float32 array of shape \(1, 3, 4, 4\)"),
        ({"out": np.zeros((1, 3, 8, 8), np.float64)}, TypeError, r"^out: got a float64 array"),
        ({"out": np.zeros((1, 3, 8, 16), np.float32)[..., ::2]}, ValueError, r"^out: .* not C-contiguous"),
        ({"out": [0.0]}, TypeError, r"^out: got an object of type list"),
        ({"dtype": "int8"}, ValueError, r"^dtype: got 'int8', expected one of float32, float16"),
        ({"dtype": "float16", "out": np.zeros((1, 3, 8, 8), np.float32)}, TypeError, r"^out: got a float32 .* float16"),
    ],
)
def test_bad_arguments_raise_naming_the_argument(kwargs, error, pattern):
    args = {"frames": [FRAME], "size": 8, "mean": MEAN, "std": STD, **kwargs}
    with pytest.raises(error, match=pattern):
        core.preprocess(args.pop("frames"), args.pop("size"), args.pop("mean"), args.pop("std"), **args)


def test_read_only_out_is_refused():
    out = np.zeros((1, 3, 8, 8), np.float32)
    out.flags.writeable = False
    with pytest.raises(ValueError, match=r"^out: got a float32 array of shape \(1, 3, 8, 8\) that is read-only"):
        core.preprocess([FRAME], 8, MEAN, STD, out=out)


def test_thread_budget_is_checked():
    for bad in (0, -1, 10_000):
        with pytest.raises(ValueError, match=r"^n: got"):
            core.set_num_threads(bad)
    assert core.get_num_threads() == 1
