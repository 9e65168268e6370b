"""The shared view decoder (with the presence query), the target head and the waypoint decoder (section 3.3).

Dims legend: n batch of views (b * v), b batch, v views, q abstraction queries (K_q), p tokens per view,
m waypoints, c width.
"""

from __future__ import annotations

import torch
from torch import nn

from uss_serve.model_config import USSConfig

from .layers import FFN_RATIO, DecoderLayer


class ViewDecoder(nn.Module):
    """[S^; v^] = Dec([Q; q_pres], Z~): keys Z_f + PETR code, values Z_f (or both Z_f + code when
    cfg.petr_on_tokens); shared by all views.

    Returns the view state S^ [n, q, c] and one presence logit per view [n] (None with
    cfg.presence_from_tokens: the target head gives the presence, and q_pres is one more query of the state).
    Reading: q_pres is learned per view index (the paper writes q_pres^(n)).
    """

    def __init__(self, cfg: USSConfig):
        super().__init__()
        self.views = cfg.views
        self.num_queries = cfg.num_queries
        self.presence_query = nn.Parameter(torch.zeros(cfg.views, 1, cfg.dim))
        self.layers = nn.ModuleList(
            DecoderLayer(cfg.dim, cfg.decoder_heads, FFN_RATIO * cfg.dim) for _ in range(cfg.decoder_layers)
        )
        self.norm = nn.LayerNorm(cfg.dim)
        self.presence = None if cfg.presence_from_tokens else nn.Linear(cfg.dim, 1)
        self.code_on_tokens = cfg.petr_on_tokens

    def forward(
        self, queries: torch.Tensor, z_fused: torch.Tensor, key_pos: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """queries [n, q, c], z_fused [n, p, c], key_pos [n, p, c] -> (S^ [n, q, c], logits [n] or None)."""
        n = queries.shape[0]
        presence = self.presence_query.repeat(n // self.views, 1, 1)  # [n, 1, c], view index fastest
        x = torch.cat([queries, presence], dim=1)  # [n, q + 1, c]
        if self.code_on_tokens:  # Z~ = Z_f + code: the attended values carry each token's robot-frame ray
            z_fused, key_pos = z_fused + key_pos, None
        for layer in self.layers:
            x = layer(x, z_fused, key_pos=key_pos)
        x = self.norm(x)
        state = x[:, : self.num_queries]
        return state, None if self.presence is None else self.presence(x[:, self.num_queries]).squeeze(-1)


class TargetHead(nn.Module):
    """Per-token target logits on the target-conditioned tokens Z_f, and (cfg.presence_from_tokens) a presence
    logit per view read off them.

    z_fused [n, p, c] -> logits [n, p]; presence(logits) -> [n]. The logits are trained by the token loss to mark
    the prompted target's tokens (never a distractor's); the presence is the most target-like token's logit,
    scaled and shifted by two learned numbers. With cfg.presence_from_tokens the model reports that presence
    instead of the presence query's: the same weights judge every view, so no view can learn "never" from how
    rarely the teacher's data shows the target there (docs/ARCHITECTURE.md, "Presence").
    """

    def __init__(self, cfg: USSConfig):
        super().__init__()
        self.logit = nn.Linear(cfg.dim, 1)
        self.gives_presence = cfg.presence_from_tokens
        if self.gives_presence:  # only then are they in the graph
            self.presence_scale = nn.Parameter(torch.ones(()))
            self.presence_shift = nn.Parameter(torch.zeros(()))

    def forward(self, z_fused: torch.Tensor) -> torch.Tensor:
        return self.logit(z_fused)[..., 0]  # [n, p]

    def presence(self, logits: torch.Tensor) -> torch.Tensor:
        return self.presence_scale * logits.max(dim=-1).values + self.presence_shift  # [n]


class WaypointDecoder(nn.Module):
    """S_t [b, v * q, c] -> waypoints [b, m, 2]: M learned queries cross-attend every view's state.

    Outputs are (x, y) in the robot frame at the time of the frame (+x forward, +y left), metres.
    Reading: the learned view embedding of S_t is added here, so that the waypoint queries can tell the
    cameras apart (the world model sees S_t without it and has its own token embedding).
    """

    def __init__(self, cfg: USSConfig):
        super().__init__()
        self.num_queries = cfg.num_queries
        self.queries = nn.Parameter(torch.zeros(cfg.num_waypoints, cfg.dim))
        self.view_embed = nn.Parameter(torch.zeros(cfg.views, 1, cfg.dim))
        self.layers = nn.ModuleList(
            DecoderLayer(cfg.dim, cfg.decoder_heads, FFN_RATIO * cfg.dim) for _ in range(cfg.waypoint_layers)
        )
        self.norm = nn.LayerNorm(cfg.dim)
        self.out = nn.Linear(cfg.dim, 2)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """state [b, v * q, c] -> waypoints [b, m, 2]."""
        b, vq, c = state.shape
        view_embed = self.view_embed.expand(-1, self.num_queries, -1).reshape(1, vq, c)  # [1, v * q, c]
        context = state + view_embed  # [b, v * q, c]
        x = self.queries.expand(b, -1, -1)  # [b, m, c]
        for layer in self.layers:
            x = layer(x, context)
        return self.out(self.norm(x))  # [b, m, 2] metres
