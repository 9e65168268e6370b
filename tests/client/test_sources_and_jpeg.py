"""uss-robot's frame sources (video files, image folders) and its JPEG and raw frame encoders."""

import io

import cv2
import numpy as np
import pytest
from PIL import Image, JpegImagePlugin
from uss_client.jpeg import FrameEncoder, JpegEncoder
from uss_client.sources import EndOfStream, ImageFolderSource, VideoSource


def _smooth(seed: int, h: int = 48, w: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (h // 8 + 1, w // 8 + 1, 3), dtype=np.uint8)
    return np.asarray(Image.fromarray(coarse).resize((w, h), Image.BILINEAR))


def test_video_source_reads_every_frame_in_order_as_rgb_then_ends(tmp_path):
    frames = [_smooth(i) for i in range(4)]
    path = tmp_path / "v.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for f in frames:
        out.write(np.ascontiguousarray(f[..., ::-1]))
    out.release()
    with VideoSource([path, path]) as src:
        assert src.views == 2
        got = [src.read() for _ in range(4)]
        with pytest.raises(EndOfStream):
            src.read()
    assert [c.index for c in got] == [0, 1, 2, 3]
    assert all(a.timestamp < b.timestamp for a, b in zip(got, got[1:], strict=False))
    for want, capture in zip(frames, got, strict=True):
        assert capture.frames[0].shape == (48, 64, 3) and capture.frames[0].dtype == np.uint8
        # MJPG is lossy: the decoded frame is close to what was written, and in RGB order (not BGR)
        err_rgb = np.abs(capture.frames[0].astype(int) - want).mean()
        err_bgr = np.abs(capture.frames[0].astype(int) - want[..., ::-1]).mean()
        assert err_rgb < 10 and err_rgb < err_bgr / 3
    with pytest.raises(ValueError, match="--input: no video file at"):
        VideoSource([tmp_path / "missing.mp4"])


def test_image_folder_source_pairs_views_by_file_order(tmp_path):
    for view in ("a", "b"):
        (tmp_path / view).mkdir()
        for i in range(3):
            Image.fromarray(_smooth(10 * (view == "b") + i)).save(tmp_path / view / f"{i:03d}.png")
    with ImageFolderSource([tmp_path / "a", tmp_path / "b"], loop=True) as src:
        shots = [src.read() for _ in range(4)]
    np.testing.assert_array_equal(shots[1].frames[1], _smooth(11))
    np.testing.assert_array_equal(shots[3].frames[0], shots[0].frames[0])  # looped
    (tmp_path / "a" / "003.png").write_bytes((tmp_path / "a" / "000.png").read_bytes())
    with pytest.raises(ValueError, match="must hold as many images each"):
        ImageFolderSource([tmp_path / "a", tmp_path / "b"])


def test_jpeg_encoder_backends_agree_and_raw_frames_pass_as_they_are():
    frame = _smooth(3)
    decoded = {}
    for backend in ("simplejpeg", "pillow"):
        data = JpegEncoder(90, backend).encode(frame)
        assert data[:2] == b"\xff\xd8"
        image = Image.open(io.BytesIO(data))
        assert JpegImagePlugin.get_sampling(image) == 0, backend  # 4:4:4 from both: the same colours
        decoded[backend] = np.asarray(image.convert("RGB")).astype(int)
        assert np.abs(decoded[backend] - frame).mean() < 4
    assert np.abs(decoded["simplejpeg"] - decoded["pillow"]).mean() < 1
    raw = FrameEncoder(None).encode([frame[:, ::-1]])  # a strided view goes out C-contiguous
    assert raw[0].flags.c_contiguous
    np.testing.assert_array_equal(raw[0], frame[:, ::-1])
    with pytest.raises(ValueError, match="--jpeg-quality must be an int in 1..100, got 0"):
        JpegEncoder(0)
    with pytest.raises(ValueError, match=r"frames\[0\] must be a uint8 \[H, W, 3\] RGB array, got float32"):
        FrameEncoder(None).encode([frame.astype(np.float32)])


def _sampling(encoder: FrameEncoder, frame: np.ndarray) -> int:
    """The chroma subsampling of `frame` as `encoder` puts it on the wire: 0 for 4:4:4, 2 for 4:2:0."""
    return JpegImagePlugin.get_sampling(Image.open(io.BytesIO(encoder.encode([frame])[0])))


def test_chroma_is_subsampled_only_where_half_the_frame_still_covers_the_model_input():
    frame = _smooth(4, 48, 64)  # h 48, w 64
    for backend in ("simplejpeg", "pillow"):
        encoder = FrameEncoder(JpegEncoder(90, backend))
        assert _sampling(encoder, frame) == 0, backend  # the model is not known yet: full chroma
        encoder.match_model({"input_size": [24, 32]})  # exactly half the frame: 4:2:0 loses nothing it sees
        assert _sampling(encoder, frame) == 2, backend
        encoder.match_model({"input_size": [25, 32]})  # half the frame's height falls short of the input
        assert _sampling(encoder, frame) == 0, backend
        encoder.match_model({"input_size": [16, 33]})
        assert _sampling(encoder, frame) == 0, backend
    raw = FrameEncoder(None)
    raw.match_model({"input_size": [24, 32]})  # nothing to set for raw frames
    np.testing.assert_array_equal(raw.encode([frame])[0], frame)
