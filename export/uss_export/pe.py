"""Perception Encoder towers: the PE-Spatial-style vision ViT and the PE-Core-style text transformer.

Both follow REFERENCE.md section 2 exactly, with parameter names that mirror the released checkpoints, so that
`load_vision_checkpoint` / `load_text_checkpoint` can fill them from `PE-Spatial-B16-512.pt` and
`PE-Core-B16-224.pt` key for key. The vision tower exports to ONNX (opset 17 TorchScript exporter, and the
dynamo exporter): RoPE is real-valued with fp32 angles precomputed as buffers, attention is SDPA.

Dims legend:
  b batch, n sequence length (1 + p for vision, the context for text), p patch tokens (gh * gw),
  gh/gw patch grid rows/columns, c width, nh heads, hd head dim (c / nh), f RoPE frequencies per axis (hd / 4).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uss_serve.model_config import TextConfig, VisionConfig

# --- 2D rotary position embedding -----------------------------------------------------------------------


def rope_2d(grid_h: int, grid_w: int, head_dim: int, theta: float = 10000.0) -> tuple[Tensor, Tensor]:
    """cos, sin [1 + p, hd] (fp32) of PE's 2D RoPE for a CLS token followed by a gh x gw patch grid.

    The first half of each head rotates with the patch column, the second half with the row; each angle is
    used for one interleaved pair (dims 2i, 2i+1). Positions start at 1 so that the CLS row (angle 0) is the
    identity rotation.
    """
    if head_dim % 4:
        raise ValueError(f"head_dim must be divisible by 4 for 2D RoPE, got {head_dim}")
    axis_dim = head_dim // 2
    freqs = theta ** (-torch.arange(0, axis_dim, 2, dtype=torch.float32) / axis_dim)  # [f]
    rows = torch.arange(1, grid_h + 1, dtype=torch.float32)
    cols = torch.arange(1, grid_w + 1, dtype=torch.float32)
    row_angle = (rows[:, None] * freqs).repeat_interleave(2, dim=-1)  # [gh, 2f]
    col_angle = (cols[:, None] * freqs).repeat_interleave(2, dim=-1)  # [gw, 2f]
    angle = torch.cat(
        [col_angle[None, :, :].expand(grid_h, -1, -1), row_angle[:, None, :].expand(-1, grid_w, -1)], dim=-1
    ).reshape(grid_h * grid_w, head_dim)  # [p, hd], row-major patches like the conv's flatten
    angle = torch.cat([torch.zeros(1, head_dim), angle], dim=0)  # [1 + p, hd], CLS first
    return angle.cos(), angle.sin()


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate each interleaved pair (a, b) of x [b, nh, n, hd] by its angle: (a, b) -> a*cos + (-b, a)*sin."""
    dtype = x.dtype
    if dtype != torch.float32:  # angles and rotation in fp32, as PE does
        x = x.float()
    pairs = x.unflatten(-1, (-1, 2))  # [b, nh, n, hd/2, 2]
    rotated = torch.stack((-pairs[..., 1], pairs[..., 0]), dim=-1).flatten(-2)  # [b, nh, n, hd]
    out = x * cos + rotated * sin
    return out if dtype == torch.float32 else out.to(dtype)


# --- transformer blocks ---------------------------------------------------------------------------------


class Attention(nn.Module):
    """Multi-head self-attention with nn.MultiheadAttention's parameter layout (one packed q, k, v projection)."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.head_dim = width // heads
        self.scale = self.head_dim**-0.5  # 0.125 for hd 64
        self.in_proj_weight = nn.Parameter(torch.empty(3 * width, width))
        self.in_proj_bias = nn.Parameter(torch.empty(3 * width))
        self.out_proj = nn.Linear(width, width)

    def forward(self, x: Tensor, rope: tuple[Tensor, Tensor] | None = None, mask: Tensor | None = None) -> Tensor:
        b, n, c = x.shape
        qkv = F.linear(x, self.in_proj_weight, self.in_proj_bias)  # [b, n, 3c], packed in the order q, k, v
        q, k, v = qkv.view(b, n, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)  # 3x [b, nh, n, hd]
        if rope is not None:
            q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=self.scale)  # [b, nh, n, hd]
        return self.out_proj(y.transpose(1, 2).reshape(b, n, c))


class MLP(nn.Module):
    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.c_fc = nn.Linear(width, hidden)
        self.c_proj = nn.Linear(hidden, width)

    def forward(self, x: Tensor) -> Tensor:
        return self.c_proj(F.gelu(self.c_fc(x)))  # exact (erf) GELU, as PE and CLIP


class ResidualBlock(nn.Module):
    """Pre-norm block without LayerScale: x + attn(ln_1(x)), then x + mlp(ln_2(x))."""

    def __init__(self, width: int, heads: int, mlp_hidden: int, eps: float):
        super().__init__()
        self.ln_1 = nn.LayerNorm(width, eps=eps)
        self.attn = Attention(width, heads)
        self.ln_2 = nn.LayerNorm(width, eps=eps)
        self.mlp = MLP(width, mlp_hidden)

    def forward(self, x: Tensor, rope: tuple[Tensor, Tensor] | None = None, mask: Tensor | None = None) -> Tensor:
        x = x + self.attn(self.ln_1(x), rope=rope, mask=mask)
        return x + self.mlp(self.ln_2(x))


class Transformer(nn.Module):
    def __init__(self, width: int, layers: int, heads: int, mlp_hidden: int, eps: float):
        super().__init__()
        self.resblocks = nn.ModuleList(ResidualBlock(width, heads, mlp_hidden, eps) for _ in range(layers))

    def forward(self, x: Tensor, rope: tuple[Tensor, Tensor] | None = None, mask: Tensor | None = None) -> Tensor:
        for block in self.resblocks:
            x = block(x, rope=rope, mask=mask)
        return x


def _check_heads(kind: str, width: int, heads: int, rope: bool) -> None:
    if width <= 0 or heads <= 0 or width % heads:
        raise ValueError(f"{kind}.width must be a positive multiple of {kind}.heads, got width={width}, heads={heads}")
    if rope and (width // heads) % 4:
        raise ValueError(f"{kind}: head dim width/heads must be divisible by 4 for 2D RoPE, got {width // heads}")


# --- the towers -----------------------------------------------------------------------------------------


class VisionTransformer(nn.Module):
    """PE-Spatial-style ViT: patchify, CLS, absolute positions, ln_pre, RoPE blocks; no ln_post, no pooling."""

    def __init__(self, cfg: VisionConfig):
        super().__init__()
        if cfg.image_size % cfg.patch_size:
            raise ValueError(f"vision.image_size {cfg.image_size} must be a multiple of patch_size {cfg.patch_size}")
        _check_heads("vision", cfg.width, cfg.heads, rope=True)
        self.cfg = cfg
        c = cfg.width
        self.conv1 = nn.Conv2d(3, c, kernel_size=cfg.patch_size, stride=cfg.patch_size, bias=False)
        self.class_embedding = nn.Parameter(torch.empty(c))
        self.positional_embedding = nn.Parameter(torch.empty(1 + cfg.num_patches, c))
        self.ln_pre = nn.LayerNorm(c, eps=cfg.ln_eps)
        self.transformer = Transformer(c, cfg.layers, cfg.heads, int(c * cfg.mlp_ratio), cfg.ln_eps)
        cos, sin = rope_2d(cfg.grid, cfg.grid, c // cfg.heads, cfg.rope_theta)
        # Not in state_dict: RoPE has no weights, and the checkpoints carry none.
        self.register_buffer("rope_cos", cos, persistent=False)  # [1 + p, hd]
        self.register_buffer("rope_sin", sin, persistent=False)
        init_weights(self)

    @property
    def blocks(self) -> nn.ModuleList:
        """The encoder's blocks in order (freezing trains the last of them)."""
        return self.transformer.resblocks

    def forward(self, x: Tensor) -> Tensor:
        """x [b, 3, h, w] normalised (mean/std 0.5) -> tokens [b, 1 + p, c], CLS first."""
        patch = self.cfg.patch_size
        if x.dim() != 4 or x.shape[1] != 3 or x.shape[2] % patch or x.shape[3] % patch:
            raise ValueError(f"x must be [b, 3, h, w] with h and w multiples of {patch}, got {list(x.shape)}")
        b = x.shape[0]
        gh, gw = x.shape[2] // patch, x.shape[3] // patch
        x = self.conv1(x).flatten(2).transpose(1, 2)  # [b, p, c], patches row-major
        cls = self.class_embedding.to(x.dtype).expand(b, 1, -1)  # [b, 1, c]
        x = torch.cat([cls, x], dim=1)  # [b, 1 + p, c]
        if (gh, gw) == (self.cfg.grid, self.cfg.grid):
            pos, rope = self.positional_embedding, (self.rope_cos, self.rope_sin)
        else:  # another input size: resize the table as PE does at run time
            pos = resize_positional_embedding(self.positional_embedding, gh, gw)
            cos, sin = rope_2d(gh, gw, self.cfg.width // self.cfg.heads, self.cfg.rope_theta)
            rope = (cos.to(x.device), sin.to(x.device))
        x = self.ln_pre(x + pos.to(x.dtype))
        return self.transformer(x, rope=rope)


class TextTransformer(nn.Module):
    """PE-Core-style text tower: causal CLIP transformer; pooled = ln_final state at the end token, projected."""

    def __init__(self, cfg: TextConfig):
        super().__init__()
        _check_heads("text", cfg.width, cfg.heads, rope=False)
        self.cfg = cfg
        c = cfg.width
        self.token_embedding = nn.Embedding(cfg.vocab_size, c)
        self.positional_embedding = nn.Parameter(torch.empty(cfg.context_length, c))
        self.transformer = Transformer(c, cfg.layers, cfg.heads, int(c * cfg.mlp_ratio), cfg.ln_eps)
        self.ln_final = nn.LayerNorm(c, eps=cfg.ln_eps)
        self.text_projection = nn.Parameter(torch.empty(c, cfg.output_dim))
        causal = torch.ones(cfg.context_length, cfg.context_length, dtype=torch.bool).tril()  # True = may attend
        self.register_buffer("attn_mask", causal, persistent=False)  # [context, context]
        init_weights(self)

    def forward(self, ids: Tensor) -> tuple[Tensor, Tensor]:
        """ids [b, n] int64, n <= context -> (tokens [b, n, c] after ln_final, pooled [b, output_dim])."""
        if ids.dim() != 2 or ids.dtype != torch.int64 or ids.shape[1] > self.cfg.context_length:
            raise ValueError(
                f"ids must be int64 [b, n] with n <= {self.cfg.context_length}, got {ids.dtype} {list(ids.shape)}"
            )
        if not (torch.jit.is_tracing() or torch.compiler.is_compiling()) and ids.numel():
            lo, hi = int(ids.min()), int(ids.max())
            if lo < 0 or hi >= self.cfg.vocab_size:
                raise ValueError(f"ids must lie in [0, {self.cfg.vocab_size}), got values in [{lo}, {hi}]")
        b, n = ids.shape
        x = self.token_embedding(ids) + self.positional_embedding[:n]  # [b, n, c]
        x = self.ln_final(self.transformer(x, mask=self.attn_mask[:n, :n]))  # [b, n, c]
        # CLIP's pooling: the end token has the largest id (49407), so argmax finds it.
        eot = x[torch.arange(b, device=x.device), ids.argmax(dim=-1)]  # [b, c]
        return x, eot @ self.text_projection


# --- weight init (the one place) ------------------------------------------------------------------------


@torch.no_grad()
def init_weights(tower: VisionTransformer | TextTransformer) -> None:
    """CLIP/PE-style small-normal init; deterministic under torch.manual_seed (fixed draw order).

    Embeddings and tables std c^-0.5 (vision) or 0.02/0.01 (text, as CLIP); qkv std c^-0.5; residual output
    projections std c^-0.5 * (2 * layers)^-0.5 so the residual stream does not grow with depth; MLP input
    std (2c)^-0.5; biases zero; LayerNorms identity.
    """
    c = tower.cfg.width
    layers = len(tower.transformer.resblocks)
    if isinstance(tower, VisionTransformer):
        nn.init.normal_(tower.conv1.weight, std=c**-0.5)
        nn.init.normal_(tower.class_embedding, std=c**-0.5)
        nn.init.normal_(tower.positional_embedding, std=c**-0.5)
    else:
        nn.init.normal_(tower.token_embedding.weight, std=0.02)
        nn.init.normal_(tower.positional_embedding, std=0.01)
        nn.init.normal_(tower.text_projection, std=c**-0.5)
    for block in tower.transformer.resblocks:
        nn.init.normal_(block.attn.in_proj_weight, std=c**-0.5)
        nn.init.zeros_(block.attn.in_proj_bias)
        nn.init.normal_(block.attn.out_proj.weight, std=c**-0.5 * (2 * layers) ** -0.5)
        nn.init.zeros_(block.attn.out_proj.bias)
        nn.init.normal_(block.mlp.c_fc.weight, std=(2 * c) ** -0.5)
        nn.init.zeros_(block.mlp.c_fc.bias)
        nn.init.normal_(block.mlp.c_proj.weight, std=c**-0.5 * (2 * layers) ** -0.5)
        nn.init.zeros_(block.mlp.c_proj.bias)
    for module in tower.modules():
        if isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)


# --- checkpoint loading ---------------------------------------------------------------------------------


def resize_positional_embedding(table: Tensor, grid_h: int, grid_w: int) -> Tensor:
    """[1 + g*g, c] -> [1 + gh*gw, c]: bilinear resize of the square patch rows (align_corners=False), CLS kept."""
    cls, patches = table[:1], table[1:]
    side = math.isqrt(patches.shape[0])
    if side * side != patches.shape[0]:
        raise ValueError(f"positional_embedding patch rows must form a square grid, got {patches.shape[0]} rows")
    if (side, side) == (grid_h, grid_w):
        return table
    grid = patches.reshape(1, side, side, -1).permute(0, 3, 1, 2)  # [1, c, g, g]
    grid = F.interpolate(grid.float(), size=(grid_h, grid_w), mode="bilinear", align_corners=False)
    patches = grid.permute(0, 2, 3, 1).reshape(grid_h * grid_w, -1).to(table.dtype)  # [gh * gw, c]
    return torch.cat([cls, patches], dim=0)


class CheckpointError(ValueError):
    """A checkpoint that does not fit the tower: missing keys or mismatched shapes (all of them listed)."""


@dataclass
class LoadReport:
    """What a checkpoint load did. Missing keys and shape mismatches raise CheckpointError instead."""

    loaded: list[str] = field(default_factory=list)  # model keys filled from the checkpoint
    resized: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = field(default_factory=dict)  # key: (got, now)
    ignored: list[str] = field(default_factory=list)  # keys of the other tower or CLIP head, skipped on purpose
    unexpected: list[str] = field(default_factory=list)  # keys that fit nothing: check that this is the right file

    def __str__(self) -> str:
        parts = [f"loaded {len(self.loaded)} tensors"]
        parts += [f"resized {k} {list(a)} -> {list(b)}" for k, (a, b) in self.resized.items()]
        if self.ignored:
            parts.append(f"ignored {len(self.ignored)} keys of other parts")
        if self.unexpected:
            parts.append(f"unexpected keys {self.unexpected}")
        return "; ".join(parts)


# Root keys of a PE-Core / CLIP checkpoint that belong to the text tower or the contrastive head.
_TEXT_ONLY_PREFIXES = ("token_embedding.", "ln_final.", "text_projection", "logit_scale", "logit_bias")
_VISION_PREFIX = "visual."


def load_vision_checkpoint(model: VisionTransformer, source: str | os.PathLike | dict) -> LoadReport:
    """Fill `model` from a PE vision checkpoint (file path or state dict); keys with or without `visual.`."""
    if not isinstance(model, VisionTransformer):
        raise TypeError(f"model must be a VisionTransformer, got {type(model).__name__}")
    state = _read_state_dict(source)
    if any(k.startswith(_VISION_PREFIX) for k in state):
        chosen = {k[len(_VISION_PREFIX) :]: v for k, v in state.items() if k.startswith(_VISION_PREFIX)}
        ignored = [k for k in state if not k.startswith(_VISION_PREFIX)]
    else:
        chosen = {k: v for k, v in state.items() if not k.startswith(_TEXT_ONLY_PREFIXES)}
        ignored = [k for k in state if k.startswith(_TEXT_ONLY_PREFIXES)]
    report = LoadReport(ignored=sorted(ignored))
    pos = chosen.get("positional_embedding")
    want = model.positional_embedding.shape
    if isinstance(pos, Tensor) and pos.dim() == 2 and pos.shape[1] == want[1] and pos.shape[0] != want[0]:
        grid = model.cfg.grid
        resized = resize_positional_embedding(pos, grid, grid)  # raises if the rows are not a square grid
        report.resized["positional_embedding"] = (tuple(pos.shape), tuple(resized.shape))
        chosen["positional_embedding"] = resized
    return _copy_into(model, chosen, report, "vision")


def load_text_checkpoint(model: TextTransformer, source: str | os.PathLike | dict) -> LoadReport:
    """Fill `model` from the root (non-`visual.`) keys of a PE-Core checkpoint (file path or state dict)."""
    if not isinstance(model, TextTransformer):
        raise TypeError(f"model must be a TextTransformer, got {type(model).__name__}")
    state = _read_state_dict(source)
    skip = [k for k in state if k.startswith(_VISION_PREFIX) or k in ("logit_scale", "logit_bias")]
    chosen = {k: v for k, v in state.items() if k not in set(skip)}
    return _copy_into(model, chosen, LoadReport(ignored=sorted(skip)), "text")


def _read_state_dict(source: str | os.PathLike | Mapping) -> dict[str, object]:
    """The flat state dict of a checkpoint: unwrap `state_dict`/`weights`, strip DDP's `module.` prefix."""
    if isinstance(source, (str, os.PathLike)):
        if not os.path.isfile(source):
            raise FileNotFoundError(f"source: no checkpoint file at {os.fspath(source)!r}")
        # weights_only: a checkpoint is data; never run pickled code from a downloaded file.
        state = torch.load(source, map_location="cpu", weights_only=True)
    elif isinstance(source, Mapping):
        state = source
    else:
        raise TypeError(f"source must be a checkpoint path or a state dict, got {type(source).__name__}")
    for _ in range(4):  # wrappers nest at most a couple of levels in practice
        if not isinstance(state, Mapping):
            break
        inner = next((state[k] for k in ("state_dict", "weights") if isinstance(state.get(k), Mapping)), None)
        if inner is None:
            break
        state = inner
    if not isinstance(state, Mapping):
        raise CheckpointError(f"source: checkpoint holds a {type(state).__name__}, expected a dict of tensors")
    flat: dict[str, object] = {}
    for key, value in state.items():
        name = str(key)
        while name.startswith("module."):
            name = name[len("module.") :]
        flat[name] = value
    return flat


def _copy_into(model: nn.Module, chosen: dict[str, object], report: LoadReport, kind: str) -> LoadReport:
    """Check every key and shape first (listing all problems), then copy; the model is untouched on error."""
    targets = model.state_dict()
    missing = [k for k in targets if k not in chosen]
    mismatched = []
    for key, target in targets.items():
        value = chosen.get(key)
        if key in missing:
            continue
        if not isinstance(value, Tensor):
            mismatched.append(f"{key}: got {type(value).__name__}, expected tensor {list(target.shape)}")
        elif value.shape != target.shape:
            mismatched.append(f"{key}: got shape {list(value.shape)}, expected {list(target.shape)}")
        elif value.is_floating_point() != target.is_floating_point():
            mismatched.append(f"{key}: got dtype {value.dtype}, expected {target.dtype}")
    if missing or mismatched:
        problems = []
        if missing:
            problems.append(f"missing keys {missing}")
        if mismatched:
            problems.append("shape mismatches: " + "; ".join(mismatched))
        raise CheckpointError(f"{kind} checkpoint does not fit {type(model).__name__}: " + " | ".join(problems))
    with torch.no_grad():
        for key, target in targets.items():
            target.copy_(chosen[key])
    report.loaded = list(targets)
    report.unexpected = sorted(k for k in chosen if k not in targets)
    return report
