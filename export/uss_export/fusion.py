"""Vision-prompt fusion: the read-write-read blocks of paper eqs. 6-9, per view.

Dims legend: n batch of views (b * v), v views, q abstraction queries (K_q), l prompt tokens,
u = q + l query/prompt tokens, p tokens per view, c width.

One block, on u = [queries; Y] and the memory-read tokens Z:
    u'  = SelfAttn(u)                    prompt padding masked out of the keys
    u_r = FFN(CrossAttn(u', Z))          read: prompt/query tokens gather visual evidence
    Z_f = CrossAttn(Z, u_r)              write: visual tokens read the valid prompt/query tokens
    u^  = CrossAttn(u_r, Z_f)            read again from the target-conditioned visual stream
The next block takes (u^, Z_f); Q = the first K_q rows of the last u^.
Reading: the K_q learnable queries are shared by all views plus a learned per-view embedding (the paper
writes q^(n) without saying whether the weights are shared).
Reading: the same prompt tokens Y are given to every view (REFERENCE.md section 1).
Padded prompt tokens only ever appear as masked keys or as their own rows, so their contents cannot
change Q or Z_f.
"""

from __future__ import annotations

import torch
from torch import nn

from uss_serve.model_config import USSConfig

from .layers import FFN_RATIO, CrossAttentionBlock, FeedForwardBlock, SelfAttentionBlock, key_padding_bias


class FusionBlock(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.self_attn = SelfAttentionBlock(dim, heads)
        self.read = CrossAttentionBlock(dim, heads)
        self.read_ffn = FeedForwardBlock(dim, FFN_RATIO * dim)
        self.write = CrossAttentionBlock(dim, heads)
        self.read_again = CrossAttentionBlock(dim, heads)

    def forward(self, u: torch.Tensor, z: torch.Tensor, u_bias: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """u [n, u, c], z [n, p, c], u_bias [n, 1, 1, u] -> (u^ [n, u, c], Z_f [n, p, c])."""
        u = self.self_attn(u, u_bias)
        u = self.read_ffn(self.read(u, z))
        z = self.write(z, u, u_bias)
        u = self.read_again(u, z)
        return u, z


class PromptFusion(nn.Module):
    """(Z [n, p, c], prompt tokens [n, l, c], prompt mask [n, l]) -> (Q [n, q, c], Z_f [n, p, c])."""

    def __init__(self, cfg: USSConfig):
        super().__init__()
        self.views = cfg.views
        self.num_queries = cfg.num_queries
        self.queries = nn.Parameter(torch.zeros(cfg.num_queries, cfg.dim))
        self.view_embed = nn.Parameter(torch.zeros(cfg.views, cfg.dim))
        self.blocks = nn.ModuleList(FusionBlock(cfg.dim, cfg.fusion_heads) for _ in range(cfg.fusion_depth))

    def forward(
        self, z: torch.Tensor, prompt_tokens: torch.Tensor, prompt_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        n = z.shape[0]
        queries = self.queries + self.view_embed[:, None]  # [v, q, c]
        queries = queries.repeat(n // self.views, 1, 1)  # [n, q, c], view index fastest like n = b * v
        u = torch.cat([queries, prompt_tokens], dim=1)  # [n, u, c]
        u_valid = torch.cat([torch.ones_like(prompt_mask[:, :1]).expand(-1, self.num_queries), prompt_mask], dim=1)
        u_bias = key_padding_bias(u_valid, u.dtype)  # [n, 1, 1, u]; the queries keep every row's keys non-empty
        for block in self.blocks:
            u, z = block(u, z, u_bias)
        return u[:, : self.num_queries], z
