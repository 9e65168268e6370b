"""Frames as they go on the wire: JPEG bytes (default) or raw uint8 RGB arrays.

JPEG keeps three 640x480 views near 100 KB per step instead of 2.7 MB raw (LeRobot #2561 measured about
650 Mbit/s for three raw cameras). The encoder is simplejpeg (libjpeg-turbo, fastest) when installed, else
Pillow; with neither, `JpegEncoder` says how to install one or to send raw frames instead. OpenCV is not
needed on the robot for this.
"""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np

INSTALL_HINT = "pip install 'uss-client[jpeg]' (simplejpeg) or Pillow, or send raw frames (--raw)"


class JpegUnavailable(RuntimeError):
    """Neither simplejpeg nor Pillow is installed."""


def check_rgb_frame(frame: object, name: str = "frame") -> np.ndarray:
    """`frame` as a C-contiguous uint8 [H, W, 3] array; raises ValueError naming `name` otherwise."""
    if not isinstance(frame, np.ndarray):
        raise ValueError(f"{name} must be a uint8 [H, W, 3] RGB numpy array, got {type(frame).__name__}")
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3 or min(frame.shape[:2]) < 1:
        raise ValueError(f"{name} must be a uint8 [H, W, 3] RGB array, got {frame.dtype} {list(frame.shape)}")
    return np.ascontiguousarray(frame)


class JpegEncoder:
    """Encodes uint8 RGB frames to JPEG bytes with the best available library.

    quality: 1..100 (libjpeg's scale); 85 keeps the model's 128-512 px input visually unchanged.
    Chroma is subsampled 4:2:0 only where the model's input (`model_input`, (h, w) pixels, from the server's
    metadata) is at most half the frame on both axes: the half-resolution chroma then still covers every pixel the
    server shrinks the frame to, the message is about 30% smaller and the server decodes it about 1.5x as fast
    (`benchmarks/bench_core.py`). Otherwise, and while the model is not known, chroma stays at full resolution
    (4:4:4), the closest to the raw frames the model is evaluated on. Either library encodes the same way.
    backend: "auto" (simplejpeg, then Pillow), "simplejpeg" or "pillow".
    """

    def __init__(self, quality: int = 85, backend: str = "auto", model_input: tuple[int, int] | None = None) -> None:
        if not isinstance(quality, int) or isinstance(quality, bool) or not 1 <= quality <= 100:
            raise ValueError(f"--jpeg-quality must be an int in 1..100, got {quality!r}")
        if backend not in ("auto", "simplejpeg", "pillow"):
            raise ValueError(f"jpeg backend must be 'auto', 'simplejpeg' or 'pillow', got {backend!r}")
        self.quality = quality
        self.backend = self._pick(backend)
        self.model_input = model_input

    @staticmethod
    def _pick(backend: str) -> str:
        if backend in ("auto", "simplejpeg"):
            try:
                import simplejpeg  # noqa: F401
            except ImportError:
                if backend == "simplejpeg":
                    raise JpegUnavailable(f"simplejpeg is not installed ({INSTALL_HINT})") from None
            else:
                return "simplejpeg"
        try:
            import PIL.Image  # noqa: F401
        except ImportError:
            raise JpegUnavailable(f"JPEG frames need simplejpeg or Pillow, neither is here: {INSTALL_HINT}") from None
        return "pillow"

    def subsampling(self, frame_hw: tuple[int, int]) -> str:
        """ "420" where half of a frame of `frame_hw` (h, w) still covers the model's input on both axes, else "444"."""
        if self.model_input is None:
            return "444"
        return "420" if all(side >= 2 * want for side, want in zip(frame_hw, self.model_input, strict=True)) else "444"

    def encode(self, frame: np.ndarray) -> bytes:
        frame = check_rgb_frame(frame)
        chroma = self.subsampling(frame.shape[:2])
        if self.backend == "simplejpeg":
            import simplejpeg

            return simplejpeg.encode_jpeg(frame, quality=self.quality, colorspace="RGB", colorsubsampling=chroma)
        from PIL import Image

        buf = io.BytesIO()
        pillow_subsampling = {"444": 0, "420": 2}[chroma]
        Image.fromarray(frame, mode="RGB").save(
            buf, format="JPEG", quality=self.quality, subsampling=pillow_subsampling
        )
        return buf.getvalue()


class FrameEncoder:
    """One step's views to wire frames: JPEG bytes with an encoder, raw uint8 arrays without one."""

    def __init__(self, jpeg: JpegEncoder | None) -> None:
        self.jpeg = jpeg

    @property
    def description(self) -> str:
        return "raw uint8 RGB" if self.jpeg is None else f"JPEG q{self.jpeg.quality} ({self.jpeg.backend})"

    def match_model(self, metadata: dict) -> None:
        """Encode for the model the server's metadata describes (its `input_size` sets the chroma rule)."""
        size = metadata.get("input_size")
        if self.jpeg is not None and isinstance(size, list | tuple) and len(size) == 2:
            self.jpeg.model_input = (int(size[0]), int(size[1]))

    def encode(self, frames: Sequence[np.ndarray]) -> list[np.ndarray | bytes]:
        checked = [check_rgb_frame(f, f"frames[{i}]") for i, f in enumerate(frames)]
        if self.jpeg is None:
            return list(checked)
        return [self.jpeg.encode(f) for f in checked]
