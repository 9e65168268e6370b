"""uss_serve.core.roi_align against torchvision.ops.roi_align on CPU (the golden reference, float32).

The Rust kernel follows torchvision's float32 operations in the same order, so the contract is
max |Δ| <= 1e-6 and, on an x86-64 CPU build of torchvision, bit equality.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torchvision
from hypothesis import given, settings
from hypothesis import strategies as st

from uss_serve import core
from uss_serve.model_config import get_config

torch.set_num_threads(1)


def reference(tokens: np.ndarray, grid, boxes, output_size, spatial_scale=1.0, sampling_ratio=-1, aligned=False):
    """torchvision on the same tokens laid out as the [1, c, h, w] map it expects."""
    gh, gw = grid
    fmap = torch.from_numpy(np.ascontiguousarray(tokens.T).reshape(1, tokens.shape[1], gh, gw))
    rois = [torch.from_numpy(np.asarray(boxes, np.float32).reshape(-1, 4))]
    return torchvision.ops.roi_align(fmap, rois, output_size, spatial_scale, sampling_ratio, aligned).numpy()


def assert_matches(tokens, grid, boxes, output_size, spatial_scale=1.0, sampling_ratio=-1, aligned=False):
    got = core.roi_align(tokens, grid, boxes, output_size, spatial_scale, sampling_ratio, aligned)
    ref = reference(tokens, grid, boxes, output_size, spatial_scale, sampling_ratio, aligned)
    assert got.shape == ref.shape and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)
    return got, ref


def test_paper_box_prompt_is_bit_exact():
    """768-d tokens on the 32x32 grid of a 512 px input, 7x7 bins, sampling 2, aligned (the box prompt)."""
    rng = np.random.default_rng(0)
    tokens = rng.standard_normal((32 * 32, 768)).astype(np.float32)
    boxes = np.array([[100.5, 80.25, 300.0, 420.75], [0, 0, 512, 512], [-40, 500, 30, 560]], np.float32)
    got, ref = assert_matches(tokens, (32, 32), boxes, (7, 7), 1 / 16, 2, True)
    np.testing.assert_array_equal(got, ref)


def test_model_config_prompt_shapes():
    cfg = get_config("tiny")
    tokens = np.random.default_rng(1).standard_normal((cfg.num_tokens, cfg.dim)).astype(np.float32)
    for side in (cfg.box_roi, cfg.point_roi):
        box = np.array([[30.0, 20.0, 30.0 + cfg.point_box_px, 20.0 + cfg.point_box_px]], np.float32)
        got, _ = assert_matches(
            tokens,
            (cfg.grid, cfg.grid),
            box,
            (side, side),
            1 / cfg.vision.patch_size,
            cfg.roi_sampling_ratio,
            cfg.roi_aligned,
        )
        assert got.shape == (1, cfg.dim, side, side)  # the prompt graph's box_roi / point_roi without batch


@pytest.mark.parametrize("aligned", [False, True])
@pytest.mark.parametrize("sampling_ratio", [-1, 0, 1, 2, 3])
def test_special_boxes(aligned, sampling_ratio):
    rng = np.random.default_rng(2)
    tokens = rng.standard_normal((6 * 9, 5)).astype(np.float32)
    boxes = np.array(
        [
            [1.0, 1.0, 7.5, 4.5],  # inside
            [-3.0, -2.0, 4.0, 3.0],  # partly outside (top-left): samples in [-1, 0) clamp to the edge
            [6.0, 4.0, 14.0, 9.0],  # partly outside (bottom-right)
            [20.0, 20.0, 30.0, 25.0],  # wholly outside: zeros
            [-9.0, -9.0, -2.0, -1.5],  # wholly outside, negative side
            [3.0, 2.0, 3.0, 2.0],  # zero-sized
            [2.5, 1.0, 2.5, 5.0],  # zero width
            [0.0, 0.0, 9.0, 6.0],  # the whole grid
        ],
        np.float32,
    )
    assert_matches(tokens, (6, 9), boxes, (3, 4), 1.0, sampling_ratio, aligned)
    if sampling_ratio > 0 or not aligned:
        # Inverted boxes: torchvision's adaptive grid turns negative with aligned=True and crashes there.
        inverted = np.array([[5.0, 4.0, 1.0, 1.0]], np.float32)
        assert_matches(tokens, (6, 9), inverted, (2, 2), 1.0, sampling_ratio, aligned)


def test_float64_boxes_int_sizes_and_strided_tokens():
    rng = np.random.default_rng(3)
    tokens_cp = rng.standard_normal((7, 4 * 5)).astype(np.float32)  # [c, p] as a channels-first model gives
    tokens = tokens_cp.T  # [p, c] strided view: not C-contiguous
    assert not tokens.flags.c_contiguous
    boxes64 = rng.uniform(-2, 6, (4, 4))
    got = core.roi_align(tokens, (4, 5), boxes64, 3, 1.0, 2, True)
    np.testing.assert_array_equal(
        got, core.roi_align(np.ascontiguousarray(tokens), (4, 5), boxes64.astype(np.float32), (3, 3), 1.0, 2, True)
    )
    np.testing.assert_allclose(
        got, reference(tokens, (4, 5), boxes64.astype(np.float32), (3, 3), 1.0, 2, True), rtol=0, atol=1e-6
    )
    square = np.ascontiguousarray(tokens[:16])
    by_int = core.roi_align(square, 4, boxes64, 2)  # square grid and output given as one int
    np.testing.assert_array_equal(by_int, core.roi_align(square, (4, 4), boxes64, (2, 2)))


def test_no_boxes_and_two_threads():
    rng = np.random.default_rng(4)
    tokens = rng.standard_normal((8 * 8, 16)).astype(np.float32)
    assert core.roi_align(tokens, (8, 8), np.zeros((0, 4), np.float32), (2, 3)).shape == (0, 16, 2, 3)
    boxes = rng.uniform(0, 8, (9, 4)).astype(np.float32)
    one = core.roi_align(tokens, (8, 8), boxes, 4, 1.0, -1, False)
    core.set_num_threads(2)
    try:
        two = core.roi_align(tokens, (8, 8), boxes, 4, 1.0, -1, False)
    finally:
        core.set_num_threads(1)
    np.testing.assert_array_equal(one, two)


coordinate = st.floats(-12.0, 40.0, allow_nan=False, width=32)


@settings(max_examples=60, deadline=None)
@given(
    grid=st.tuples(st.integers(1, 10), st.integers(1, 10)),
    channels=st.integers(1, 12),
    boxes=st.lists(st.tuples(coordinate, coordinate, coordinate, coordinate), min_size=1, max_size=5),
    output_size=st.tuples(st.integers(1, 7), st.integers(1, 7)),
    spatial_scale=st.sampled_from([1.0, 0.5, 0.25, 1 / 16, 1 / 3]),
    sampling_ratio=st.sampled_from([-1, 0, 1, 2, 3]),
    aligned=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_property_matches_torchvision(grid, channels, boxes, output_size, spatial_scale, sampling_ratio, aligned, seed):
    boxes = np.asarray(boxes, np.float32)
    if sampling_ratio <= 0 and aligned:
        # Order the corners: torchvision crashes on inverted boxes with an adaptive grid and aligned=True.
        boxes = np.concatenate([np.minimum(boxes[:, :2], boxes[:, 2:]), np.maximum(boxes[:, :2], boxes[:, 2:])], 1)
    tokens = np.random.default_rng(seed).standard_normal((grid[0] * grid[1], channels)).astype(np.float32)
    assert_matches(tokens, grid, boxes, output_size, spatial_scale, sampling_ratio, aligned)


TOKENS = np.zeros((16, 3), np.float32)
BOX = np.array([[0.0, 0.0, 2.0, 2.0]], np.float32)


@pytest.mark.parametrize(
    ("kwargs", "error", "pattern"),
    [
        ({"tokens": TOKENS.astype(np.float64)}, TypeError, r"^tokens: got a float64 array of shape \(16, 3\)"),
        ({"tokens": TOKENS[None]}, ValueError, r"^tokens: got a float32 array of shape \(1, 16, 3\)"),
        ({"tokens": TOKENS.tolist()}, TypeError, r"^tokens: got an object of type list, expected a numpy"),
        ({"grid": (4, 5)}, ValueError, r"^grid: got \(4, 5\), expected .* height \* width = 16"),
        ({"grid": (4, 0)}, ValueError, r"^grid: got 0"),
        ({"boxes": np.zeros((1, 5), np.float32)}, ValueError, r"^boxes: got shape \(1, 5\), expected shape \(k, 4\)"),
        ({"boxes": np.zeros(4, np.float32)}, ValueError, r"^boxes: got a float32 array of shape \(4,\)"),
        ({"boxes": np.zeros((1, 4), np.int64)}, TypeError, r"^boxes: got a int64 array"),
        ({"boxes": np.array([[0, np.inf, 1, 1]], np.float32)}, ValueError, r"^boxes\[0\]: got y1 = inf"),
        ({"boxes": np.array([[0, 0, 1e9, 1e9]], np.float32)}, ValueError, r"^boxes\[0\]: .* at most 4194304"),
        ({"output_size": 0}, ValueError, r"^output_size: got 0"),
        ({"output_size": (2, 2000)}, ValueError, r"^output_size: got \(2, 2000\), expected two sides in \[1, 1024\]"),
        ({"spatial_scale": 0.0}, ValueError, r"^spatial_scale: got 0, expected a float32 number > 0"),
        ({"spatial_scale": float("nan")}, ValueError, r"^spatial_scale: got NaN"),
        ({"sampling_ratio": 5000}, ValueError, r"^sampling_ratio: got 5000"),
    ],
)
def test_bad_arguments_raise_naming_the_argument(kwargs, error, pattern):
    args = {"tokens": TOKENS, "grid": (4, 4), "boxes": BOX, "output_size": 2, **kwargs}
    with pytest.raises(error, match=pattern):
        core.roi_align(args.pop("tokens"), args.pop("grid"), args.pop("boxes"), args.pop("output_size"), **args)
