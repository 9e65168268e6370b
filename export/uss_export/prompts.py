"""Prompt encoders: text, point, box and mask target specifications -> prompt tokens (paper section 3.2).

Dims legend: b batch, L text context length, j kept noun tokens (max_text_nouns), l prompt tokens,
r RoIAlign side, t prompt tokens of one type, p tokens per view, e prompt embedding width (prompt_dim),
c planner width, h/w model input pixels.

Every explicit prompt type first becomes an embedding sequence [b, t, e] and then goes through its own
prompt MLP e -> c ("projected into the visual embedding space with an MLP") plus a learned prompt-type
embedding, so that one model serves text, point and box prompts.
- box / point: Y^g = psi_g(RoIAlign(V, R^g)) + E_g, psi_g = adaptive average pooling of the r x r RoIAlign
  grid (7x7 -> 3x3, 5x5 -> 2x2) followed by an MLP c -> e; E_g a learned grid embedding [t, e].
- text: Y^text = [pooled; tokens at the noun positions]; the pooled token is PE's end-of-text token after
  text_projection (REFERENCE.md section 1), brought to the token width by a Linear when output_dim differs;
  then a Linear width -> e.
- mask: B = phi(m_1), a light strided-conv encoder down to the token grid; Y^mask = V_1 + Flatten(B) is a
  dense anchor for the memory's anchor slot, not prompt tokens.
Reading: the embedding width e is `prompt_dim` (256 in the paper's table) for every type; the paper names
no other width between psi and the prompt MLP.
Reading: a mask prompt has no prompt tokens, so it gets no type embedding; the memory's learned anchor
embedding marks its anchor slot instead.
RoIAlign runs outside the graphs (Rust at serving time); `roi_align_tokens` is its training counterpart.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from uss_serve.model_config import PROMPT_TYPES, USSConfig

from .layers import FeedForward

_EXPLICIT_TYPES = tuple(t for t in PROMPT_TYPES if t != "mask")  # types that produce prompt tokens


def adaptive_pool_matrix(in_side: int, out_side: int) -> torch.Tensor:
    """[out_side**2, in_side**2] averaging matrix with torch's adaptive_avg_pool2d bins.

    Bin i covers [floor(i * in / out), ceil((i + 1) * in / out)); 7 -> 3 overlaps neighbouring bins. A fixed
    matrix traces to one MatMul, where ONNX's pooling ops cannot express bins that do not divide the input.
    """
    weights = torch.zeros(out_side, in_side)
    for i in range(out_side):
        start, end = (i * in_side) // out_side, -((-(i + 1) * in_side) // out_side)
        weights[i, start:end] = 1.0 / (end - start)
    return torch.einsum("ay,bx->abyx", weights, weights).reshape(out_side * out_side, in_side * in_side)


class SpatialPromptEncoder(nn.Module):
    """psi_g + E_g for box or point prompts: RoIAlign grid [b, c, r, r] -> embeddings [b, t, e]."""

    def __init__(self, name: str, dim: int, prompt_dim: int, roi_side: int, tokens: int):
        super().__init__()
        side = math.isqrt(tokens)
        if side * side != tokens or not 0 < side <= roi_side:
            raise ValueError(f"{name}_tokens: expected a square number of tokens <= {roi_side}**2, got {tokens}")
        self.roi_side = roi_side
        self.register_buffer("pool", adaptive_pool_matrix(roi_side, side), persistent=False)  # [t, r*r]
        self.psi = FeedForward(dim, prompt_dim, prompt_dim)
        self.grid_embed = nn.Parameter(torch.zeros(tokens, prompt_dim))

    def forward(self, roi: torch.Tensor) -> torch.Tensor:
        b, c, r, _ = roi.shape
        pooled = self.pool @ roi.reshape(b, c, r * r).transpose(1, 2)  # [b, t, c]
        return self.psi(pooled) + self.grid_embed  # [b, t, e]


class TextPromptEncoder(nn.Module):
    """(tokens [b, L, width], pooled [b, output_dim], noun_index [b, j]) -> [b, 1+j, e]; masking is the caller's."""

    def __init__(self, cfg: USSConfig):
        super().__init__()
        width, output_dim = cfg.text.width, cfg.text.output_dim
        self.pooled_proj = nn.Linear(output_dim, width) if output_dim != width else nn.Identity()
        self.embed = nn.Linear(width, cfg.prompt_dim)

    def forward(self, tokens: torch.Tensor, pooled: torch.Tensor, noun_index: torch.Tensor) -> torch.Tensor:
        width = tokens.shape[-1]
        index = noun_index[:, :, None].expand(-1, -1, width)  # [b, j, width]
        nouns = torch.gather(tokens, 1, index)  # [b, j, width]
        y = torch.cat([self.pooled_proj(pooled)[:, None], nouns], dim=1)  # [b, 1+j, width]
        return self.embed(y)  # [b, 1+j, e]


class MaskEncoder(nn.Module):
    """phi: binary mask [b, 1, h, w] -> dense prior [b, p, c] on the token grid.

    Stride-2 3x3 convs (GELU between) halve the mask down to the patch grid, then a 1x1 conv to c; the mask
    enters as {0, 1} pixels so that its absence (all zeros) is a fixed, learnable offset.
    """

    def __init__(self, cfg: USSConfig):
        super().__init__()
        patch, hidden = cfg.vision.patch_size, cfg.mask_channels
        halvings = patch.bit_length() - 1
        if patch != 1 << halvings or halvings == 0:
            raise ValueError(
                f"vision.patch_size: the mask encoder halves to the token grid, needs a power of 2 > 1, got {patch}"
            )
        layers: list[nn.Module] = []
        for i in range(halvings):
            layers += [nn.Conv2d(1 if i == 0 else hidden, hidden, 3, stride=2, padding=1), nn.GELU()]
        layers.append(nn.Conv2d(hidden, cfg.dim, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, mask: torch.Tensor) -> torch.Tensor:
        return self.net(mask).flatten(2).transpose(1, 2)  # [b, c, gh, gw] -> [b, p, c]


class PromptEncoder(nn.Module):
    """All four prompt types. Explicit types end as planner tokens [b, t, c]; a mask ends as an anchor [b, p, c]."""

    def __init__(self, cfg: USSConfig):
        super().__init__()
        self.prompt_length = cfg.prompt_length
        self.max_text_nouns = cfg.max_text_nouns
        self.text = TextPromptEncoder(cfg)
        self.box = SpatialPromptEncoder("box", cfg.dim, cfg.prompt_dim, cfg.box_roi, cfg.box_tokens)
        self.point = SpatialPromptEncoder("point", cfg.dim, cfg.prompt_dim, cfg.point_roi, cfg.point_tokens)
        self.mask = MaskEncoder(cfg)
        self.project = nn.ModuleDict({t: FeedForward(cfg.prompt_dim, cfg.dim, cfg.dim) for t in _EXPLICIT_TYPES})
        self.type_embed = nn.ParameterDict({t: nn.Parameter(torch.zeros(cfg.dim)) for t in _EXPLICIT_TYPES})

    def _to_planner(self, kind: str, embeddings: torch.Tensor) -> torch.Tensor:
        return self.project[kind](embeddings) + self.type_embed[kind]  # [b, t, c]

    def encode_text(
        self, tokens: torch.Tensor, pooled: torch.Tensor, noun_index: torch.Tensor, noun_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Text tower outputs -> (prompt_tokens [b, l, c] zero where padded, prompt_mask bool [b, l])."""
        y = self._to_planner("text", self.text(tokens, pooled, noun_index))  # [b, 1+j, c]
        mask = torch.cat([torch.ones_like(noun_mask[:, :1]), noun_mask], dim=1)  # [b, 1+j]; pooled always kept
        pad = self.prompt_length - 1 - self.max_text_nouns
        if pad > 0:  # a config constant: l exceeds 1 + j when box_tokens is larger
            y = torch.cat([y, torch.zeros_like(y[:, :1]).expand(-1, pad, -1)], dim=1)
            mask = torch.cat([mask, torch.zeros_like(mask[:, :1]).expand(-1, pad)], dim=1)
        return y * mask[..., None], mask

    def encode_box(self, box_roi: torch.Tensor) -> torch.Tensor:
        return self._to_planner("box", self.box(box_roi))  # [b, box_tokens, c]

    def encode_point(self, point_roi: torch.Tensor) -> torch.Tensor:
        return self._to_planner("point", self.point(point_roi))  # [b, point_tokens, c]

    def encode_mask(self, mask: torch.Tensor, frame_tokens: torch.Tensor) -> torch.Tensor:
        """Y^mask = V_1 + Flatten(phi(m_1)) [b, p, c], the memory's anchor slot."""
        return frame_tokens + self.mask(mask)


def pad_prompt(tokens: torch.Tensor, length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Spatial prompt tokens [b, t, c] -> (prompt_tokens [b, length, c], prompt_mask bool [b, length])."""
    b, t, c = tokens.shape
    if t > length:
        raise ValueError(f"tokens: {t} prompt tokens do not fit the prompt length {length}")
    padded = torch.cat([tokens, tokens.new_zeros(b, length - t, c)], dim=1)
    mask = torch.arange(length, device=tokens.device)[None, :].expand(b, -1) < t
    return padded, mask


def point_pseudo_box(points: torch.Tensor, side_px: float) -> torch.Tensor:
    """Click points [b, 2] (x, y model-input pixels) -> pseudo boxes [b, 4] (x1, y1, x2, y2) of the given side."""
    half = side_px / 2
    return torch.cat([points - half, points + half], dim=-1)


def roi_align_tokens(frame_tokens: torch.Tensor, boxes: torch.Tensor, output_size: int, cfg: USSConfig) -> torch.Tensor:
    """RoIAlign over the token grid, as the Rust side does at serving time.

    frame_tokens [b, p, c]; boxes [b, 4] (x1, y1, x2, y2) in model-input pixels, one per sample;
    returns [b, c, r, r]. spatial_scale = 1 / patch_size maps pixels onto the grid; sampling ratio and
    alignment come from the config (torchvision semantics).
    """
    from torchvision.ops import roi_align  # training only; the exported graphs never contain RoIAlign

    b, p, c = frame_tokens.shape
    if p != cfg.num_tokens:
        raise ValueError(f"frame_tokens: expected {cfg.num_tokens} tokens per view, got {p}")
    if boxes.shape != (b, 4):
        raise ValueError(f"boxes: expected shape ({b}, 4) (x1, y1, x2, y2 pixels), got {tuple(boxes.shape)}")
    grid = frame_tokens.transpose(1, 2).reshape(b, c, cfg.grid, cfg.grid)  # [b, c, gh, gw]
    rois = torch.cat([torch.arange(b, dtype=boxes.dtype, device=boxes.device)[:, None], boxes], dim=1)  # [b, 5]
    return roi_align(
        grid,
        rois,
        output_size=output_size,
        spatial_scale=1.0 / cfg.vision.patch_size,
        sampling_ratio=cfg.roi_sampling_ratio,
        aligned=cfg.roi_aligned,
    )
