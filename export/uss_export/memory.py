"""Memory-bank attention: Z_t = FFN(CrossAttn(SelfAttn(V_t), K_t)), per view (paper eq. 1).

Dims legend: n batch of views (b * v), s memory slots (memory_length ring slots + 1 anchor, anchor last),
p tokens per view, c width.

K_t is built from the bank as it lies: attention is order-free given each slot's time code, so the ring
buffer never has to be rotated. Each ring slot gets the sinusoidal code of its age (frames since it was
written; 1 = the previous frame). The anchor slot (a mask prompt's V_1 + phi(m_1)) gets a learned anchor
embedding instead, because its age grows without bound and says nothing about its role.
Reading: the current frame V_t is appended to K_t with age 0, so the keys are never empty (an empty bank at
session start, or memory_length 0) and the additive -inf bias of invalid slots always leaves a finite softmax.
Reading: K_t is built once from the layer input and held fixed across the memory layers.
"""

from __future__ import annotations

import torch
from torch import nn

from uss_serve.model_config import USSConfig

from .layers import (
    FFN_RATIO,
    CrossAttentionBlock,
    FeedForwardBlock,
    SelfAttentionBlock,
    key_padding_bias,
    sinusoidal_code,
)


class MemoryLayer(nn.Module):
    """One pre-norm block: SelfAttn over V, CrossAttn into K, FFN."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.self_attn = SelfAttentionBlock(dim, heads)
        self.cross_attn = CrossAttentionBlock(dim, heads)
        self.ffn = FeedForwardBlock(dim, FFN_RATIO * dim)

    def forward(self, x: torch.Tensor, keys: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        return self.ffn(self.cross_attn(self.self_attn(x), keys, bias))


class MemoryEncoder(nn.Module):
    """Reads the per-view memory bank into the current tokens: V_t [n, p, c] -> Z_t [n, p, c]."""

    def __init__(self, cfg: USSConfig):
        super().__init__()
        self.slots = cfg.memory_slots
        self.dim = cfg.dim
        self.anchor_embed = nn.Parameter(torch.zeros(cfg.dim))
        self.layers = nn.ModuleList(MemoryLayer(cfg.dim, cfg.memory_heads) for _ in range(cfg.memory_layers))
        is_anchor = torch.zeros(self.slots, dtype=torch.bool)
        is_anchor[-1] = True
        self.register_buffer("is_anchor", is_anchor, persistent=False)  # [s]

    def forward(
        self, tokens: torch.Tensor, memory: torch.Tensor, memory_age: torch.Tensor, memory_valid: torch.Tensor
    ) -> torch.Tensor:
        """tokens [n, p, c], memory [n, s, p, c], memory_age [n, s] frames, memory_valid bool [n, s] (USS checks)."""
        n, p, _ = tokens.shape
        s, c = self.slots, self.dim  # config constants: traced shapes would only be compared symbolically
        time_code = sinusoidal_code(memory_age, c).to(tokens.dtype)  # [n, s, c]
        slot_code = torch.where(self.is_anchor[None, :, None], self.anchor_embed, time_code)  # [n, s, c]
        current_code = sinusoidal_code(torch.zeros_like(memory_age[:, :1]), c).to(tokens.dtype)  # [n, 1, c], age 0
        keys = torch.cat([memory + slot_code[:, :, None], (tokens + current_code)[:, None]], dim=1)
        keys = keys.reshape(n, (s + 1) * p, c)  # [n, (s+1)*p, c]
        valid = torch.cat([memory_valid, torch.ones_like(memory_valid[:, :1])], dim=1)  # [n, s+1]
        valid = valid[:, :, None].expand(n, s + 1, p).reshape(n, (s + 1) * p)  # [n, (s+1)*p]
        bias = key_padding_bias(valid, tokens.dtype)  # [n, 1, 1, (s+1)*p]
        x = tokens
        for layer in self.layers:
            x = layer(x, keys, bias)
        return x
