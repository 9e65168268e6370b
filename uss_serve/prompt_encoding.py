"""Prompts: read and check them, then encode them once into cached prompt tokens (or a mask anchor).

Dims: v views, p tokens per view, c planner width, l prompt length, h/w model input pixels, H/W frame pixels.

Pixel coordinates are continuous in the prompted view's frame (top-left corner (0, 0), bottom-right corner
(W, H)). The squash resize maps them to model-input pixels by (x * w / W, y * h / H), and RoIAlign runs on
those with spatial_scale = 1 / patch (aligned=True, so a box edge maps to a token-cell edge). A point becomes
a pseudo box of side `config.point_box_px` model-input pixels centred on the click, not clipped to the image
(as in training: `uss_export.prompts.point_pseudo_box`).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

import numpy as np
from PIL import Image
from uss_client import protocol as P
from uss_client.protocol import ProtocolError, check_type, require

from uss_serve import core
from uss_serve.engine import Engine
from uss_serve.tokenizer import ClipTokenizer, TextPrompt


@dataclass(frozen=True)
class PromptSpec:
    """A prompt as the client gave it, checked for form (bounds are checked once frame sizes are known)."""

    kind: str  # text | point | box | mask
    view: int  # index of the view it was given on
    text: TextPrompt | None = None
    point: tuple[float, float] | None = None  # (x, y) frame pixels
    box: tuple[float, float, float, float] | None = None  # (x1, y1, x2, y2) frame pixels
    mask: np.ndarray | bytes | None = None  # uint8 [H, W] or PNG bytes


@dataclass(frozen=True)
class EncodedPrompt:
    """What a session keeps for its whole epoch."""

    kind: str
    view: int
    tokens: np.ndarray  # f32 [l, c], zero where `mask` is False
    mask: np.ndarray  # bool [l]
    anchor: np.ndarray | None  # f32 [p, c], the mask prompt's memory anchor (None otherwise)


def parse_prompt(value: Any, views: int, tokenizer: ClipTokenizer, max_nouns: int) -> PromptSpec:
    """Check a prompt map's form; text is tokenized here (cheap), so a bad text fails before any inference."""
    check_type(value, P.F_PROMPT, dict)
    kind = require(value, P.F_TYPE, str, where="prompt")
    if kind not in P.PROMPT_TYPES:
        raise ProtocolError("bad_field", f"prompt type must be one of {', '.join(P.PROMPT_TYPES)}, got {kind!r:.40}")
    view = check_type(value.get(P.P_VIEW, 0), P.P_VIEW, int, where="prompt")
    if not 0 <= view < views:
        raise ProtocolError(
            "bad_view", f"prompt view must be in 0..{views - 1} (the model has {views} views), got {view}"
        )

    if kind == "text":
        text = require(value, P.P_TEXT, str, where="text prompt")
        return PromptSpec(kind, view, text=_tokenize(tokenizer, text, max_nouns))
    if kind == "point":
        x, y = _numbers(require(value, P.P_POINT, list, where="point prompt"), P.P_POINT, 2, "[x, y]")
        return PromptSpec(kind, view, point=(x, y))
    if kind == "box":
        box = _numbers(require(value, P.P_BOX, list, where="box prompt"), P.P_BOX, 4, "[x1, y1, x2, y2]")
        return PromptSpec(kind, view, box=box)
    mask = require(value, P.P_MASK, (np.ndarray, bytes, list), where="mask prompt")
    if isinstance(mask, list):  # JSON body: nested lists of 0/1 or 0..255
        mask = P.as_array(mask, P.P_MASK, np.uint8, (None, None), where="mask prompt")
    return PromptSpec(kind, view, mask=mask)


def _tokenize(tokenizer: ClipTokenizer, text: str, max_nouns: int) -> TextPrompt:
    try:
        prompt = tokenizer.prompt(text, max_nouns)
    except ValueError as exc:
        raise ProtocolError("bad_text", str(exc)) from None
    if prompt.truncated:
        limit = tokenizer.context_length - 2
        raise ProtocolError("bad_text", f"text is too long: it must fit in {limit} BPE tokens; shorten the description")
    return prompt


def _numbers(values: list, name: str, count: int, form: str) -> tuple[float, ...]:
    if len(values) != count or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        raise ProtocolError("bad_field", f"prompt field {name!r} must be {count} numbers {form}, got {values!r:.80}")
    out = tuple(float(v) for v in values)
    if not all(np.isfinite(out)):
        raise ProtocolError("bad_field", f"prompt field {name!r} must be finite, got {values!r:.80}")
    return out


# --- bounds, with the prompted frame's size known -------------------------------------------------------


def model_box(
    spec: PromptSpec, frame_hw: tuple[int, int], model_hw: tuple[int, int], point_box_px: float
) -> np.ndarray:
    """The box or point's pseudo box in model-input pixels, f32 [1, 4]; refuses boxes/points off the frame."""
    fh, fw = frame_hw
    sy, sx = model_hw[0] / fh, model_hw[1] / fw
    if spec.kind == "box":
        x1, y1, x2, y2 = spec.box
        if not (0 <= x1 < x2 <= fw and 0 <= y1 < y2 <= fh):
            raise ProtocolError(
                "bad_box",
                f"box [{x1:g}, {y1:g}, {x2:g}, {y2:g}] must satisfy 0 <= x1 < x2 <= {fw} and 0 <= y1 < y2 <= {fh} "
                f"(pixels of view {spec.view}'s {fw}x{fh} frame)",
            )
        return np.array([[x1 * sx, y1 * sy, x2 * sx, y2 * sy]], dtype=np.float32)
    x, y = spec.point
    if not (0 <= x < fw and 0 <= y < fh):
        raise ProtocolError(
            "bad_point",
            f"point [{x:g}, {y:g}] must satisfy 0 <= x < {fw} and 0 <= y < {fh} "
            f"(pixels of view {spec.view}'s {fw}x{fh} frame)",
        )
    half = point_box_px / 2
    cx, cy = x * sx, y * sy
    return np.array([[cx - half, cy - half, cx + half, cy + half]], dtype=np.float32)


def model_mask(spec: PromptSpec, frame_hw: tuple[int, int], model_hw: tuple[int, int]) -> np.ndarray:
    """The mask as the prompt graph wants it: f32 [1, 1, h, w] of {0, 1}.

    Resized by area (PIL's antialiased bilinear on 0/255 levels), then a model pixel is target when at least
    half of it was: the same majority rule at any scale, so thin masks stay connected when downscaled.
    """
    fh, fw = frame_hw
    raw = spec.mask
    if isinstance(raw, bytes):
        mask = _decode_png(raw, fw, fh, spec.view)
    else:
        if raw.dtype not in (np.uint8, np.bool_):
            raise ProtocolError("bad_mask", f"mask array must be uint8 or bool [H, W], got dtype {raw.dtype}")
        mask = raw
    if mask.shape != (fh, fw):
        raise ProtocolError(
            "bad_mask",
            f"mask must be the size of view {spec.view}'s frame, [{fh}, {fw}] (H, W), got {list(mask.shape)}",
        )
    levels = np.where(mask != 0, 255, 0).astype(np.uint8)
    if not levels.any():
        raise ProtocolError("bad_mask", "mask is empty: no nonzero pixel marks the target")
    h, w = model_hw
    resized = np.asarray(Image.fromarray(levels, mode="L").resize((w, h), Image.BILINEAR))
    binary = resized >= 128
    if not binary.any():
        raise ProtocolError("bad_mask", f"mask is too small: it covers no pixel of the {w}x{h} model input")
    return binary.astype(np.float32)[None, None]


def _decode_png(data: bytes, fw: int, fh: int, view: int) -> np.ndarray:
    try:
        with Image.open(io.BytesIO(data)) as img:
            if img.format != "PNG":
                raise ProtocolError("bad_mask", f"mask bytes must be a PNG image, got {img.format or 'unknown'}")
            if img.size != (fw, fh):  # checked from the header, before decoding the pixels
                raise ProtocolError(
                    "bad_mask",
                    f"mask must be the size of view {view}'s frame, {fw}x{fh}, got {img.size[0]}x{img.size[1]}",
                )
            return np.asarray(img.convert("L"))
    except ProtocolError:
        raise
    except Exception:  # PIL raises many types for corrupt files
        raise ProtocolError("bad_mask", "mask bytes are not a decodable PNG image") from None


# --- encoding -------------------------------------------------------------------------------------------


def encode(
    engine: Engine, spec: PromptSpec, frame_hw: tuple[int, int] | None, frame_tokens: np.ndarray | None
) -> EncodedPrompt:
    """Run the text or prompt graph once. frame_tokens: f32 [v, p, c] of the prompt's frames (spatial types)."""
    cfg = engine.config
    l, c = cfg.prompt_length, cfg.dim
    if spec.kind == "text":
        t = spec.text
        out = engine.text(
            {"token_ids": t.token_ids[None], "noun_index": t.noun_index[None], "noun_mask": t.noun_mask[None]}
        )
        return EncodedPrompt(
            "text",
            spec.view,
            np.ascontiguousarray(out["prompt_tokens"][0], dtype=np.float32),
            np.ascontiguousarray(out["prompt_mask"][0], dtype=bool),
            None,
        )

    hw = (cfg.image_size, cfg.image_size)
    tokens = frame_tokens[spec.view]  # [p, c] of the prompted view
    feeds = _zero_prompt_inputs(engine)
    if spec.kind == "mask":
        feeds["mask"] = model_mask(spec, frame_hw, hw)
        feeds["frame_tokens"] = np.ascontiguousarray(tokens[None])
        anchor = engine.prompt(feeds)["mask_anchor"][0]  # [p, c]
        return EncodedPrompt(
            "mask",
            spec.view,
            np.zeros((l, c), np.float32),
            np.zeros(l, bool),
            np.ascontiguousarray(anchor, dtype=np.float32),
        )

    box = model_box(spec, frame_hw, hw, cfg.point_box_px)  # [1, 4] model-input pixels
    side = cfg.box_roi if spec.kind == "box" else cfg.point_roi
    roi = core.roi_align(
        np.ascontiguousarray(tokens),
        (cfg.grid, cfg.grid),
        box,
        (side, side),
        spatial_scale=1.0 / cfg.vision.patch_size,
        sampling_ratio=cfg.roi_sampling_ratio,
        aligned=cfg.roi_aligned,
    )  # [1, c, r, r]
    feeds[f"{spec.kind}_roi"] = roi
    got = engine.prompt(feeds)[f"{spec.kind}_tokens"][0]  # [t, c]
    padded = np.zeros((l, c), np.float32)
    padded[: got.shape[0]] = got
    mask = np.zeros(l, bool)
    mask[: got.shape[0]] = True
    return EncodedPrompt(spec.kind, spec.view, padded, mask, None)


def _zero_prompt_inputs(engine: Engine) -> dict[str, np.ndarray]:
    """Prompt-graph inputs for the branches a prompt does not use (the graph computes all three outputs)."""
    cfg = engine.config
    hw = cfg.image_size
    return {
        "box_roi": np.zeros((1, cfg.dim, cfg.box_roi, cfg.box_roi), np.float32),
        "point_roi": np.zeros((1, cfg.dim, cfg.point_roi, cfg.point_roi), np.float32),
        "mask": np.zeros((1, 1, hw, hw), np.float32),
        "frame_tokens": np.zeros((1, cfg.num_tokens, cfg.dim), np.float32),
    }
