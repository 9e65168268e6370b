"""Action-conditioned latent world model and its EMA target pathway (paper section 3.4). Training only.

Dims legend: b batch, n sparse state tokens (v * K_q), m waypoints, c width.

    a_t      = vec(W^_t)                                  [b, 2m]
    G_t      = MLP_a([S_t; Repeat(a_t, n)])               [b, n, c]
    S~_{t+1} = F_phi(G_t)                                 [b, n, c]
The target S^ema_{t+1} comes from an EMA copy of the representation pathway run on frame t+1; the loss
(losses.py) compares both after a per-token LayerNorm.
Reading: the action a_t is detached, so the world-model loss shapes the representation S_t and the
predictor but does not pull the waypoints towards whatever helps the prediction.
Reading: MLP_a's hidden width is wm_ffn; F_phi gets a learned token embedding (one per view and query),
since S_t itself carries no position and the target is compared token by token.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from uss_serve.model_config import USSConfig

from .layers import EncoderLayer, FeedForward


class WorldModel(nn.Module):
    """(S_t [b, n, c], waypoints [b, m, 2] metres) -> predicted next state S~_{t+1} [b, n, c]."""

    def __init__(self, cfg: USSConfig):
        super().__init__()
        tokens = cfg.views * cfg.num_queries
        self.action_mlp = FeedForward(cfg.dim + 2 * cfg.num_waypoints, cfg.wm_ffn, cfg.dim)
        self.token_embed = nn.Parameter(torch.zeros(tokens, cfg.dim))
        self.layers = nn.ModuleList(EncoderLayer(cfg.dim, cfg.wm_heads, cfg.wm_ffn) for _ in range(cfg.wm_layers))
        self.norm = nn.LayerNorm(cfg.dim)

    def forward(self, state: torch.Tensor, waypoints: torch.Tensor) -> torch.Tensor:
        b, n, c = state.shape
        action = waypoints.detach().reshape(b, 1, -1).expand(b, n, -1)  # [b, n, 2m]
        g = self.action_mlp(torch.cat([state, action], dim=-1)) + self.token_embed  # [b, n, c]
        for layer in self.layers:
            g = layer(g)
        return self.norm(g)


def make_ema_copy(module: nn.Module) -> nn.Module:
    """A frozen deep copy that only `ema_update_` changes (no gradients, never in the optimizer)."""
    ema = copy.deepcopy(module)
    ema.requires_grad_(False)
    return ema


@torch.no_grad()
def ema_update_(ema: nn.Module, online: nn.Module, momentum: float) -> None:
    """theta_ema <- mu * theta_ema + (1 - mu) * theta, parameter by parameter (names must match)."""
    if not 0.0 <= momentum <= 1.0:
        raise ValueError(f"momentum: expected a value in [0, 1], got {momentum}")
    online_params = dict(online.named_parameters())
    ema_params = dict(ema.named_parameters())
    if online_params.keys() != ema_params.keys():
        missing = sorted(online_params.keys() ^ ema_params.keys())[:5]
        raise ValueError(f"ema: parameter names differ from the online module's (first: {missing})")
    for name, p_ema in ema_params.items():
        p_ema.mul_(momentum).add_(online_params[name], alpha=1.0 - momentum)
