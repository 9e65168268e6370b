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
    Chroma is kept at full resolution (4:4:4) by either library (Pillow would subsample it 4:2:0 by default), so
    the model sees the same colours whichever is installed, and the closest to the raw frames it is evaluated on.
    backend: "auto" (simplejpeg, then Pillow), "simplejpeg" or "pillow".
    """

    def __init__(self, quality: int = 85, backend: str = "auto") -> None:
        if not isinstance(quality, int) or isinstance(quality, bool) or not 1 <= quality <= 100:
            raise ValueError(f"--jpeg-quality must be an int in 1..100, got {quality!r}")
        if backend not in ("auto", "simplejpeg", "pillow"):
            raise ValueError(f"jpeg backend must be 'auto', 'simplejpeg' or 'pillow', got {backend!r}")
        self.quality = quality
        self.backend = self._pick(backend)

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

    def encode(self, frame: np.ndarray) -> bytes:
        frame = check_rgb_frame(frame)
        if self.backend == "simplejpeg":
            import simplejpeg

            return simplejpeg.encode_jpeg(frame, quality=self.quality, colorspace="RGB")
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(frame, mode="RGB").save(buf, format="JPEG", quality=self.quality, subsampling=0)  # 4:4:4
        return buf.getvalue()


class FrameEncoder:
    """One step's views to wire frames: JPEG bytes with an encoder, raw uint8 arrays without one."""

    def __init__(self, jpeg: JpegEncoder | None) -> None:
        self.jpeg = jpeg

    @property
    def description(self) -> str:
        return "raw uint8 RGB" if self.jpeg is None else f"JPEG q{self.jpeg.quality} ({self.jpeg.backend})"

    def encode(self, frames: Sequence[np.ndarray]) -> list[np.ndarray | bytes]:
        checked = [check_rgb_frame(f, f"frames[{i}]") for i, f in enumerate(frames)]
        if self.jpeg is None:
            return list(checked)
        return [self.jpeg.encode(f) for f in checked]
