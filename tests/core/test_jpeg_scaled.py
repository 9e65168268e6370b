"""The fused JPEG path against libjpeg-turbo's scaled decode, and frames whose header claims more than their data.

`preprocess_jpeg` (antialiased) decodes each view in the DCT domain at the smallest scale 1/s, s in 1, 2, 4, 8,
that still covers the model input on both axes, as Pillow's `Image.draft` picks it; the reference is Pillow's
draft decode (libjpeg-turbo's reduced IDCT) followed by the same antialiased resize.

Tolerances, in levels of 255 (model inputs are compared after normalisation, divided by one level):
- 4:4:4, 4:2:0 and grayscale: max 3, mean 0.5. Both decoders output the exact means of the full-size pixels
  (libjpeg's reduced IDCTs are "averages of adjacent outputs"); they differ only in integer against float
  rounding, measured at most 3 levels on the scaled image and 2 on the model input.
- 4:2:2: libjpeg-turbo upsamples the half-width chroma with a triangle filter where the scaled decode averages
  it in the DCT domain, so colour edges differ by tens of levels (mean 1.5 or less). The test holds the scaled
  decode at least as close to the source frame as libjpeg-turbo's.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import simplejpeg
from PIL import Image
from test_preprocess import MEAN, STD, normalise, pil_resize, scene

from uss_serve import core

LEVEL = 1.0 / 255.0 / min(STD)  # one level of 255 in normalised units
LEVELS = ((0.0, 0.0, 0.0), (1 / 255, 1 / 255, 1 / 255))  # mean, std that make the model input the levels


def draft(data: bytes, size: tuple[int, int]) -> np.ndarray:
    """Pillow's scaled decode for a (h, w) model input: uint8 [H/s, W/s, 3]."""
    image = Image.open(io.BytesIO(data))
    image.draft("RGB", (size[1], size[0]))
    return np.asarray(image.convert("RGB"))


def levels_diff(got: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return np.abs(got.astype(np.float64) - ref) / LEVEL


@pytest.mark.parametrize("hw", [(480, 640), (720, 1280), (479, 641), (1080, 1920)])
@pytest.mark.parametrize("subsampling", ["444", "420"])
@pytest.mark.parametrize("size", [(128, 128), (96, 160)])
def test_model_input_matches_pil_draft_then_resize(hw, subsampling, size):
    data = simplejpeg.encode_jpeg(scene(*hw), quality=85, colorsubsampling=subsampling)
    reduced = draft(data, size)
    assert reduced.shape[0] < hw[0]  # the scaled path is what this compares
    got = core.preprocess_jpeg([data], size, MEAN, STD)[0]
    diff = levels_diff(got, normalise(pil_resize(reduced, size)))
    assert diff.max() <= 3 + 1e-3 and diff.mean() <= 0.5, (diff.max(), diff.mean())


def test_grayscale_matches_pil_draft():
    data = simplejpeg.encode_jpeg(scene(480, 640)[..., :1].copy(), quality=85, colorspace="GRAY")
    levels = core.preprocess_jpeg([data], 128, *LEVELS)[0]
    assert np.array_equal(levels[0], levels[1]) and np.array_equal(levels[1], levels[2])  # gray as RGB
    got = core.preprocess_jpeg([data], 128, MEAN, STD)[0]
    diff = levels_diff(got, normalise(pil_resize(draft(data, (128, 128)), (128, 128))))
    assert diff.max() <= 3 + 1e-3 and diff.mean() <= 0.5, (diff.max(), diff.mean())


@pytest.mark.parametrize("subsampling", ["444", "420", "422"])
def test_scaled_image_against_pil_draft_and_the_source(subsampling):
    """At the draft size the resize is the identity, so the model input is the scaled decode itself."""
    frame = scene(480, 640)
    data = simplejpeg.encode_jpeg(frame, quality=85, colorsubsampling=subsampling)
    reduced = draft(data, (240, 320)).astype(np.float64)
    assert reduced.shape == (240, 320, 3)
    got = core.preprocess_jpeg([data], (240, 320), *LEVELS)[0].transpose(1, 2, 0)
    diff = np.abs(got - reduced)
    source = frame.astype(np.float64).reshape(240, 2, 320, 2, 3).mean(axis=(1, 3))  # the 2x2 block means
    if subsampling == "422":
        assert diff.mean() <= 1.5, diff.mean()
        for quantile in (0.5, 0.99, 1.0):
            ours, theirs = (np.quantile(np.abs(x - source), quantile) for x in (got, reduced))
            assert ours <= theirs + 0.5, (quantile, ours, theirs)
    else:
        assert diff.max() <= 3 + 1e-3 and diff.mean() <= 0.5, (diff.max(), diff.mean())


def test_small_frames_and_the_opencv_mode_decode_at_full_size():
    """No scale covers 128 px from 240 rows at 1/2, and the interpolating resize always gets the full frame."""
    small = simplejpeg.encode_jpeg(scene(240, 320), quality=85)
    full = core.preprocess([core.decode_jpeg(small)], 128, MEAN, STD)
    np.testing.assert_array_equal(core.preprocess_jpeg([small], 128, MEAN, STD), full)
    large = simplejpeg.encode_jpeg(scene(480, 640), quality=85)
    ref = core.preprocess([core.decode_jpeg(large)], 128, MEAN, STD, antialias=False)
    np.testing.assert_array_equal(core.preprocess_jpeg([large], 128, MEAN, STD, antialias=False), ref)


def claiming(data: bytes, height: int, width: int) -> bytes:
    """`data` with its baseline frame header (SOF0) patched to claim `height` x `width` pixels."""
    sof = data.index(b"\xff\xc0")
    return data[: sof + 5] + height.to_bytes(2, "big") + width.to_bytes(2, "big") + data[sof + 9 :]


def pil_jpeg(frame: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, "JPEG", quality=85)
    return buf.getvalue()


@pytest.mark.parametrize("claim", [(4096, 4096), (480, 320)], ids=["4096x4096", "twice the rows"])
def test_a_header_claiming_more_pixels_than_the_data_holds_is_refused(claim):
    """A 320x240 JPEG patched to claim more: far more blocks than bytes is refused before decoding, twice the
    rows when the decoder runs out of data; either way on every path, never as a zero-filled frame."""
    data = claiming(pil_jpeg(scene(240, 320)), *claim)
    pattern = r"^(data|jpegs\[0\]): not a decodable JPEG \(.*ends before its last block"
    with pytest.raises(ValueError, match=pattern):
        core.decode_jpeg(data)
    for size, antialias in [(128, True), (4096, True), (128, False)]:
        with pytest.raises(ValueError, match=pattern):
            core.preprocess_jpeg([data], size, MEAN, STD, antialias=antialias)


@pytest.mark.parametrize("keep_end_marker", [True, False])
def test_a_scan_cut_short_is_refused_on_both_paths(keep_end_marker):
    data = simplejpeg.encode_jpeg(scene(480, 640), quality=85)
    for cut in (1, 5, 40):
        stream = data[: -2 - cut] + (b"\xff\xd9" if keep_end_marker else b"")
        with pytest.raises(ValueError, match="not a decodable JPEG"):
            core.decode_jpeg(stream)
        with pytest.raises(ValueError, match="not a decodable JPEG"):
            core.preprocess_jpeg([stream], 128, MEAN, STD)
