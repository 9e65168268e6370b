"""A training batch: windows of T consecutive frames, each with one prompt given on its first frame.

Dims legend: b batch, t time steps of the window (T), v views, p tokens per view, W vision tower width,
m waypoints, h/w model input pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from uss_serve.model_config import PROMPT_TYPES, USSConfig

from .model import check_input


@dataclass
class WindowBatch:
    """T consecutive frames per sample and the prompt given on the first of them."""

    images: torch.Tensor | None  # [b, t, v, 3, h, w], normalised like the server's preprocessing; or None with
    # features: what the model's frozen image encoder makes of those images, [b, t, v, p, W]
    # (EncoderFeatureCache), so a step skips the encoder pass; only for a model whose encoder does not train.
    waypoints: torch.Tensor  # [b, t, m, 2] ground truth, metres, robot frame at each frame (+x fwd, +y left)
    visibility: torch.Tensor  # [b, t, v] target visible per view (bool or {0, 1})
    intrinsics: torch.Tensor  # [b, v, 4] (fx, fy, cx, cy) model-input pixels; the rig is fixed over the window
    poses: torch.Tensor  # [b, v, 7] camera-in-robot (x, y, z, qw, qx, qy, qz)
    geometry_valid: torch.Tensor  # [b] bool
    prompt_type: str  # one of model_config.PROMPT_TYPES, for the whole batch
    prompt_view: torch.Tensor | None = None  # [b] int64 view a spatial prompt was given on (default 0)
    box: torch.Tensor | None = None  # [b, 4] (x1, y1, x2, y2) model-input pixels, for "box"
    point: torch.Tensor | None = None  # [b, 2] (x, y) model-input pixels, for "point"
    mask: torch.Tensor | None = None  # [b, 1, h, w] binary, for "mask"
    token_ids: torch.Tensor | None = None  # [b, context] int64 CLIP BPE ids, for "text"
    noun_index: torch.Tensor | None = None  # [b, max_text_nouns] int64
    noun_mask: torch.Tensor | None = None  # [b, max_text_nouns] bool
    # The first `context_frames` frames only fill the memory (encoder and projection, no gradient, no loss), so
    # that a window can train with a full memory bank for the price of a few encoder passes.
    context_frames: int = 0
    # [b, t, v, p] share of each token's patch covered by the target (data.target_token_labels), for the
    # auxiliary token loss; required when the model has a target_token_head, ignored otherwise.
    target_tokens: torch.Tensor | None = None
    # [b, t, 2] the target's robot-frame (x, y) metres per frame (data.target_positions), for the auxiliary
    # position loss; required when the model has a target_position_head, ignored otherwise.
    target_position: torch.Tensor | None = None
    features: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> WindowBatch:
        """The same batch with every tensor on `device` (the sampler builds batches on the CPU)."""
        moved = {f.name: getattr(self, f.name) for f in fields(self)}
        return WindowBatch(**{k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in moved.items()})

    def validate(self, cfg: USSConfig) -> None:
        if (self.images is None) == (self.features is None):
            raise ValueError("images, features: expected exactly one of them (pixels, or the encoder's output)")
        hw = cfg.image_size
        name, pixels, per_frame = (
            ("images", self.images, (3, hw, hw))
            if self.images is not None
            else ("features", self.features, (cfg.num_tokens, cfg.vision.width))
        )
        if pixels.dim() != 3 + len(per_frame):
            raise ValueError(f"{name}: expected [b, t, v, {', '.join(map(str, per_frame))}], got {list(pixels.shape)}")
        b, t, v = pixels.shape[:3]
        check_input(name, pixels, (b, t, cfg.views, *per_frame))
        check_input("waypoints", self.waypoints, (b, t, cfg.num_waypoints, 2))
        if self.visibility.shape != (b, t, v):
            raise ValueError(f"visibility: expected shape [{b}, {t}, {v}], got {list(self.visibility.shape)}")
        check_input("intrinsics", self.intrinsics, (b, v, 4))
        check_input("poses", self.poses, (b, v, 7))
        check_input("geometry_valid", self.geometry_valid, (b,), torch.bool)
        if not 0 <= self.context_frames < t:
            raise ValueError(
                f"context_frames: expected 0 <= context_frames < {t} (frames in the window), got {self.context_frames}"
            )
        if self.prompt_type not in PROMPT_TYPES:
            raise ValueError(f"prompt_type: expected one of {PROMPT_TYPES}, got {self.prompt_type!r}")
        if self.target_tokens is not None:
            check_input("target_tokens", self.target_tokens, (b, t, v, cfg.num_tokens))
        if self.target_position is not None:
            check_input("target_position", self.target_position, (b, t, 2))
        if self.prompt_view is not None:
            check_input("prompt_view", self.prompt_view, (b,), torch.int64)
            if bool(((self.prompt_view < 0) | (self.prompt_view >= v)).any()):
                raise ValueError(f"prompt_view: expected view indices in [0, {v}), got {self.prompt_view.tolist()}")
        needed = {
            "box": {"box": (b, 4)},
            "point": {"point": (b, 2)},
            "mask": {"mask": (b, 1, hw, hw)},
            "text": {
                "token_ids": (b, cfg.text.context_length),
                "noun_index": (b, cfg.max_text_nouns),
                "noun_mask": (b, cfg.max_text_nouns),
            },
        }[self.prompt_type]
        dtypes = {"token_ids": torch.int64, "noun_index": torch.int64, "noun_mask": torch.bool}
        for name, shape in needed.items():
            value = getattr(self, name)
            if value is None:
                raise ValueError(f"{name}: required for a {self.prompt_type!r} prompt, got None")
            check_input(name, value, shape, dtypes.get(name))
