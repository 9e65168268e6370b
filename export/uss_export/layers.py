"""Attention and feed-forward building blocks shared by every USS planner module.

Dims legend: n query tokens, k key tokens, c width, h heads, d head width (c / h).

All blocks are pre-norm residual blocks. Masks are bool tensors (True = a real token) turned into an
additive float bias once per forward with `key_padding_bias`, so the same code traces to plain ONNX ops
(no data-dependent Python control flow). A masked key gets exactly zero attention weight (exp(-inf) = 0),
so its contents cannot change any output; every caller keeps at least one valid key per row, which keeps
the softmax finite.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import nn

# FFN hidden width of the planner blocks = FFN_RATIO * width. Reading: the paper gives only the world
# model's FFN (1024 = 4 x 256); the other planner blocks use the same ratio.
FFN_RATIO = 4


def key_padding_bias(valid: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Additive attention bias [b, 1, 1, k] from a bool key mask [b, k]: 0 where valid, -inf where not.

    `dtype` must match the attention inputs (SDPA refuses a float32 bias on float16 queries).
    """
    if valid.dtype != torch.bool:
        raise TypeError(f"valid: expected a bool mask [b, k], got dtype {valid.dtype}")
    bias = torch.zeros_like(valid, dtype=dtype).masked_fill(~valid, float("-inf"))
    return bias[:, None, None, :]  # [b, 1, 1, k], broadcast over heads and queries


def sinusoidal_code(position: torch.Tensor, dim: int, base: float = 10000.0) -> torch.Tensor:
    """Transformer sinusoidal code of real-valued positions [...] -> [..., dim], sin half then cos half.

    Positions are real (ages in frames), so the code is computed directly rather than looked up. Computed
    in float32 (float16 angles lose the fine frequencies); callers cast to their activation dtype.
    """
    if dim % 2 != 0:
        raise ValueError(f"dim: the sinusoidal code needs an even width, got {dim}")
    half = dim // 2
    freqs = torch.exp(torch.arange(half, dtype=torch.float32, device=position.device) * (-math.log(base) / half))
    angles = position.to(torch.float32)[..., None] * freqs  # [..., half]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)  # [..., dim]


class Attention(nn.Module):
    """Multi-head attention with separate query, key and value inputs (keys may carry a position code).

    With `keep_weights` set (training only, for the auxiliary attention loss) the weights are computed
    explicitly and kept in `weights` [b, h, n, k]; the exported graphs never set it and use fused SDPA.
    """

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads != 0:
            raise ValueError(f"heads: width {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)
        self.keep_weights = False
        self.weights: torch.Tensor | None = None

    def forward(
        self, x: torch.Tensor, key: torch.Tensor, value: torch.Tensor, bias: torch.Tensor | None = None
    ) -> torch.Tensor:
        b, n, c = x.shape
        k_len = key.shape[1]
        h, d = self.heads, c // self.heads
        q = self.q(x).reshape(b, n, h, d).transpose(1, 2)  # [b, h, n, d]
        k = self.k(key).reshape(b, k_len, h, d).transpose(1, 2)  # [b, h, k, d]
        v = self.v(value).reshape(b, k_len, h, d).transpose(1, 2)  # [b, h, k, d]
        if self.keep_weights:
            scores = q @ k.transpose(-2, -1) / math.sqrt(d)  # [b, h, n, k]
            self.weights = torch.softmax(scores if bias is None else scores + bias, dim=-1)
            y = self.weights @ v  # [b, h, n, d]
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # [b, h, n, d]
        y = y.transpose(1, 2).reshape(b, n, c)  # [b, n, c]
        return self.proj(y)


@contextmanager
def kept_attention_weights(modules: Sequence[Attention]) -> Iterator[None]:
    """Inside the block `modules` compute their weights explicitly and keep them (read them there); on exit
    they go back to fused SDPA and drop the weights, so nothing outlives the step that needed them."""
    for module in modules:
        module.keep_weights = True
    try:
        yield
    finally:
        for module in modules:
            module.keep_weights, module.weights = False, None


class FeedForward(nn.Module):
    """Two-layer MLP with exact GELU; also used as the prompt and action-fusion MLPs."""

    def __init__(self, dim: int, hidden: int, out: int | None = None):
        super().__init__()
        self.fc = nn.Linear(dim, hidden)
        self.out = nn.Linear(hidden, dim if out is None else out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(F.gelu(self.fc(x)))


class SelfAttentionBlock(nn.Module):
    """x + SelfAttn(LN(x)); the bias masks padded keys."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)

    def forward(self, x: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        y = self.norm(x)
        return x + self.attn(y, y, y, bias)


class CrossAttentionBlock(nn.Module):
    """x + CrossAttn(LN(x), LN(context) [+ key_pos on keys only])."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor,
        bias: torch.Tensor | None = None,
        key_pos: torch.Tensor | None = None,
    ) -> torch.Tensor:
        kv = self.norm_kv(context)
        key = kv if key_pos is None else kv + key_pos  # a position code steers where to look, not what is read
        return x + self.attn(self.norm_q(x), key, kv, bias)


class FeedForwardBlock(nn.Module):
    """x + FFN(LN(x))."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.ffn(self.norm(x))


class DecoderLayer(nn.Module):
    """Transformer decoder layer: self-attention, cross-attention to a context, FFN (all pre-norm)."""

    def __init__(self, dim: int, heads: int, hidden: int):
        super().__init__()
        self.self_attn = SelfAttentionBlock(dim, heads)
        self.cross_attn = CrossAttentionBlock(dim, heads)
        self.ffn = FeedForwardBlock(dim, hidden)

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor,
        context_bias: torch.Tensor | None = None,
        key_pos: torch.Tensor | None = None,
    ) -> torch.Tensor:
        x = self.self_attn(x)
        x = self.cross_attn(x, context, context_bias, key_pos)
        return self.ffn(x)


class EncoderLayer(nn.Module):
    """Transformer encoder layer: self-attention then FFN (pre-norm)."""

    def __init__(self, dim: int, heads: int, hidden: int):
        super().__init__()
        self.self_attn = SelfAttentionBlock(dim, heads)
        self.ffn = FeedForwardBlock(dim, hidden)

    def forward(self, x: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        return self.ffn(self.self_attn(x, bias))
