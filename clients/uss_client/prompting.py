"""The operator's prompt, from command-line values to a protocol prompt, checked against the first frame.

Pixel coordinates follow the protocol: (x, y) = (column, row), the image's top-left corner is (0, 0) and
its bottom-right corner is (width, height), in the pixels of the prompted view's frame.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from uss_client import protocol as P

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def parse_floats(text: str, count: int, name: str) -> list[float]:
    """'1.5,2' -> [1.5, 2.0], exactly `count` finite numbers; ValueError naming `name` otherwise."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"{name} must be {count} comma-separated numbers, got {text!r}") from None
    if len(values) != count or not all(np.isfinite(values)):
        raise ValueError(f"{name} must be {count} comma-separated finite numbers, got {text!r}")
    return values


def read_mask(path: Path | str) -> np.ndarray | bytes:
    """A mask file as a uint8 [H, W] array (nonzero = target) when Pillow is installed, else its PNG bytes.

    Colour PNGs are reduced to luminance, the rule the server applies to PNG bytes, so a file means the same
    target whichever way it travels.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--mask: no file at {str(path)!r} (expected a PNG, nonzero pixels = target)")
    data = path.read_bytes()
    try:
        from PIL import Image
    except ImportError:
        if not data.startswith(PNG_MAGIC):
            raise ValueError(f"--mask: {path.name!r} is not a PNG; without Pillow only PNG files can be sent") from None
        return data  # the server decodes PNG masks itself
    try:
        image = Image.open(io.BytesIO(data))
        image.load()
    except Exception as exc:  # Pillow raises several types for broken files
        raise ValueError(f"--mask: cannot read {path.name!r} as an image: {exc}") from None
    return (np.asarray(image.convert("L")) != 0).astype(np.uint8)


def build_prompt(
    text: str | None = None,
    point: str | None = None,
    box: str | None = None,
    mask: str | Path | None = None,
    view: int = 0,
) -> dict[str, Any]:
    """Exactly one of text / point 'X,Y' / box 'X1,Y1,X2,Y2' / mask PATH as a protocol prompt."""
    given = [name for name, value in (("text", text), ("point", point), ("box", box), ("mask", mask)) if value]
    if len(given) != 1:
        raise ValueError(f"give exactly one prompt (--text, --point, --box or --mask), got {given or 'none'}")
    if not isinstance(view, int) or view < 0:
        raise ValueError(f"--view must be an int >= 0, got {view!r}")
    if text:
        return P.text_prompt(text)
    if point:
        return P.point_prompt(*parse_floats(point, 2, "--point X,Y"), view=view)
    if box:
        x1, y1, x2, y2 = parse_floats(box, 4, "--box X1,Y1,X2,Y2")
        if not (x1 < x2 and y1 < y2):
            raise ValueError(f"--box must have x1 < x2 and y1 < y2 (top-left, then bottom-right), got {box!r}")
        return P.box_prompt(x1, y1, x2, y2, view=view)
    return P.mask_prompt(read_mask(mask), view=view)


def check_prompt(prompt: dict[str, Any], frame_sizes: list[tuple[int, int]]) -> None:
    """Refuse, before anything is sent, a prompt that cannot fit the first frames ((H, W) per view).

    The bounds are the server's (uss_serve/prompt_encoding.py), checked here so that an operator's typo
    is reported before a session is opened.
    """
    kind = prompt[P.F_TYPE]
    if kind == "text":
        if not prompt[P.P_TEXT].strip():
            raise ValueError("--text must not be empty")
        return
    view = prompt.get(P.P_VIEW, 0)
    if not 0 <= view < len(frame_sizes):
        raise ValueError(f"--view {view} is out of range: the source gives {len(frame_sizes)} view(s)")
    h, w = frame_sizes[view]
    if kind == "point":
        x, y = prompt[P.P_POINT]
        if not (0 <= x < w and 0 <= y < h):
            raise ValueError(f"--point {x:g},{y:g} must satisfy 0 <= x < {w} and 0 <= y < {h} (view {view}'s frame)")
    elif kind == "box":
        x1, y1, x2, y2 = prompt[P.P_BOX]
        if not (0 <= x1 < x2 <= w and 0 <= y1 < y2 <= h):
            raise ValueError(
                f"--box {x1:g},{y1:g},{x2:g},{y2:g} must satisfy 0 <= x1 < x2 <= {w} and 0 <= y1 < y2 <= {h} "
                f"(view {view}'s frame)"
            )
    elif kind == "mask" and isinstance(prompt[P.P_MASK], np.ndarray):
        mask = prompt[P.P_MASK]
        if mask.shape != (h, w):
            raise ValueError(f"--mask is {mask.shape[1]}x{mask.shape[0]} but view {view}'s frame is {w}x{h}")
        if not mask.any():
            raise ValueError("--mask has no nonzero (target) pixel")
