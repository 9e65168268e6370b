"""Writes the JPEG fixtures of uss_core's jpeg tests (run from anywhere: python make.py).

One 50x38 camera-like frame (gradients, a hard-edged block, noise; sides not multiples of 16, so MCUs are
partial) encoded as the decoders meet it: 4:4:4, 4:2:2 and 4:2:0 baseline, grayscale, progressive, and
4:2:0 with and without a restart marker after every MCU (the same coefficients, so the scaled decodes match).
"""

import io
from pathlib import Path

import cv2
import numpy as np
import simplejpeg
from PIL import Image

HERE = Path(__file__).parent


def frame(h: int = 38, w: int = 50) -> np.ndarray:
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([x / w * 255, y / h * 255, 128 + 100 * np.sin(x / 7 + y / 11)], -1)
    img[h // 4 : h // 2, w // 3 : w // 2] = (220, 30, 40)
    img += rng.normal(0, 6, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def main() -> None:
    rgb = frame()
    files = {f"{ss}.jpg": simplejpeg.encode_jpeg(rgb, quality=85, colorsubsampling=ss) for ss in ("444", "422", "420")}
    files["gray.jpg"] = simplejpeg.encode_jpeg(rgb[..., :1].copy(), quality=85, colorspace="GRAY")
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, "JPEG", quality=85, progressive=True)
    files["progressive.jpg"] = buf.getvalue()
    for name, interval in (("420_cv.jpg", 0), ("420_cv_restarts.jpg", 1)):
        params = [cv2.IMWRITE_JPEG_QUALITY, 85, cv2.IMWRITE_JPEG_RST_INTERVAL, interval]
        files[name] = cv2.imencode(".jpg", rgb[..., ::-1], params)[1].tobytes()
    for name, data in files.items():
        (HERE / name).write_bytes(data)


if __name__ == "__main__":
    main()
