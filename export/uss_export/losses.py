"""The USS training objective: the paper's three terms (sections 3.3-3.5) and the small-scale auxiliary ones.

Dims legend: b batch (samples, or samples x time steps flattened), m waypoints, v views,
n sparse state tokens (v * K_q), c width.

    L_wp   = 1/(2M) sum_i ||w^_i - w*_i||_1                       mean over the batch
    L_pres = BCE-with-logits(v^, v*)                               mean over views and batch
    L_wm   = 1/(n c) sum_{i,c} SmoothL1_beta(LN(S~) - sg(LN(S_ema)))  mean over the batch
    L      = L_wp + lambda_pres L_pres + lambda_wm L_wm
             + lambda_token L_token + lambda_attn L_attn + lambda_pos L_pos
LN is a per-token LayerNorm without affine parameters; sg is stop-gradient. The auxiliary terms (not the
paper's; docs/ARCHITECTURE.md, "Training at small scale") train heads that are never exported.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F

from .recipe import Objective


class LossTerms(NamedTuple):
    total: torch.Tensor
    waypoint: torch.Tensor
    presence: torch.Tensor
    world_model: torch.Tensor  # zero when the world model is off or the window has no next frame
    token: torch.Tensor  # auxiliary target-token term (not the paper's); zero when lambda_token is 0
    attention: torch.Tensor  # auxiliary decoder-attention term (not the paper's); zero when lambda_attn is 0
    position: torch.Tensor  # auxiliary target-position term (not the paper's); zero when lambda_pos is 0

    def as_floats(self) -> dict[str, float]:
        return {name: float(value.detach()) for name, value in self._asdict().items()}


def _same_shape(name: str, pred: torch.Tensor, target: torch.Tensor) -> None:
    if pred.shape != target.shape:
        raise ValueError(f"{name}: prediction shape {list(pred.shape)} differs from target {list(target.shape)}")


def waypoint_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """pred, target [b, m, 2] metres -> scalar: per-sample L1 summed over waypoints and axes / (2M), batch mean."""
    _same_shape("waypoints", pred, target)
    if pred.dim() != 3 or pred.shape[-1] != 2:
        raise ValueError(f"waypoints: expected [b, m, 2], got {list(pred.shape)}")
    m = pred.shape[1]
    return ((pred - target).abs().sum(dim=(1, 2)) / (2 * m)).mean()


def presence_loss(logits: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """logits [b, v], visible [b, v] (bool or {0, 1}) -> scalar BCE-with-logits, mean over views and batch."""
    _same_shape("presence", logits, visible)
    return F.binary_cross_entropy_with_logits(logits, visible.to(logits.dtype))


def world_model_loss(pred: torch.Tensor, target: torch.Tensor, beta: float) -> torch.Tensor:
    """pred S~_{t+1}, target S^ema_{t+1} [b, n, c] -> scalar normalised SmoothL1 (target never gets gradients)."""
    _same_shape("world model state", pred, target)
    c = pred.shape[-1]
    pred_n = F.layer_norm(pred, (c,))
    target_n = F.layer_norm(target.detach(), (c,))
    return F.smooth_l1_loss(pred_n, target_n, beta=beta)  # mean over b, n and c


def target_token_loss(logits: torch.Tensor, cover: torch.Tensor) -> torch.Tensor:
    """logits [b, v, p], cover [b, v, p] in [0, 1] (share of each token's patch inside the target's box) ->
    scalar BCE-with-logits against the soft cover, mean over tokens, views and batch. Not the paper's: the
    auxiliary term that makes a from-scratch encoder find the prompted target (ARCHITECTURE.md)."""
    _same_shape("target tokens", logits, cover)
    return F.binary_cross_entropy_with_logits(logits, cover.to(logits.dtype))


def target_attention_loss(weights: torch.Tensor, cover: torch.Tensor) -> torch.Tensor:
    """weights [..., r, p] (r attention rows over a view's p tokens, each summing to 1), cover [..., p] ->
    scalar KL(target || attention) per row, mean over rows and over the views where the target is seen.

    The target distribution is the cover normalised over the view's tokens; views without the target (all-zero
    cover) do not count. Zero when every row puts its weight where the target is, in proportion to its cover.
    Not the paper's: the auxiliary term of docs/ARCHITECTURE.md, "Training at small scale".
    """
    if weights.dim() < 2 or weights.shape[:-2] != cover.shape[:-1] or weights.shape[-1] != cover.shape[-1]:
        raise ValueError(
            f"attention weights {list(weights.shape)} do not match cover {list(cover.shape)} "
            "(expected [..., r, p] and [..., p])"
        )
    total = cover.sum(-1, keepdim=True)  # [..., 1]
    seen = total[..., 0] > 0  # [...]
    if not bool(seen.any()):
        return weights.new_zeros(())
    target = (cover / total.clamp_min(1e-12))[..., None, :]  # [..., 1, p]
    kl = (target * (torch.log(target.clamp_min(1e-12)) - torch.log(weights.clamp_min(1e-12)))).sum(-1)  # [..., r]
    return kl.mean(-1)[seen].mean()


def target_position_loss(pred: torch.Tensor, target: torch.Tensor, seen: torch.Tensor, beta: float) -> torch.Tensor:
    """pred, target [b, 2] (robot-frame x, y metres), seen [b] bool (target visible in some view) -> scalar
    SmoothL1_beta over both axes, mean over the samples that see the target (zero when none does). Not the
    paper's: the auxiliary term of docs/ARCHITECTURE.md, "Training at small scale"."""
    _same_shape("target position", pred, target)
    if seen.shape != pred.shape[:1]:
        raise ValueError(f"seen: expected shape [{pred.shape[0]}], got {list(seen.shape)}")
    if not bool(seen.any()):
        return pred.new_zeros(())
    return F.smooth_l1_loss(pred[seen], target[seen], beta=beta)


@dataclass
class LossInputs:
    """What the objective compares, flattened over the loss steps of a batch of windows (b = samples x steps).

    The optional groups belong to the auxiliary terms and are None when their weight is 0 (or, for the world
    model, when no loss step has a next frame in the window).
    """

    waypoints: torch.Tensor  # [b, m, 2] predicted, metres, robot frame
    waypoints_target: torch.Tensor  # [b, m, 2] the teacher's
    presence_logits: torch.Tensor  # [b, v]
    visible: torch.Tensor  # [b, v] bool or {0, 1}: the target is visible in the view
    wm_pred: torch.Tensor | None = None  # [b', n, c] the world model's S~_{t+1}
    wm_target: torch.Tensor | None = None  # [b', n, c] the EMA pathway's S_{t+1}
    token_logits: torch.Tensor | None = None  # [..., v, p] per-token target logits on Z_f
    token_cover: torch.Tensor | None = None  # [..., v, p] share of each token's patch covered by the target
    attention_weights: torch.Tensor | None = None  # [..., v, r, p] decoder attention rows (with token_cover)
    position: torch.Tensor | None = None  # [b, 2] the target's robot-frame (x, y) read off S_t, metres
    position_target: torch.Tensor | None = None  # [b, 2]


def uss_loss(x: LossInputs, objective: Objective) -> LossTerms:
    """The total objective and its terms (see the module docstring), weighted by `objective`."""
    wp = waypoint_loss(x.waypoints, x.waypoints_target)
    pres = presence_loss(x.presence_logits, x.visible)
    zero = wp.new_zeros(())
    if (x.wm_pred is None) != (x.wm_target is None):
        raise ValueError("wm_pred, wm_target: give both or neither")
    wm = world_model_loss(x.wm_pred, x.wm_target, objective.smoothl1_beta) if x.wm_pred is not None else zero
    if (x.token_logits is not None or x.attention_weights is not None) and x.token_cover is None:
        raise ValueError("token_cover: the token and attention terms need the cover labels, got None")
    tok = target_token_loss(x.token_logits, x.token_cover) if x.token_logits is not None else zero
    att = target_attention_loss(x.attention_weights, x.token_cover) if x.attention_weights is not None else zero
    if (x.position is None) != (x.position_target is None):
        raise ValueError("position, position_target: give both or neither")
    seen = x.visible.bool().any(-1)
    beta = objective.smoothl1_beta
    pos = target_position_loss(x.position, x.position_target, seen, beta) if x.position is not None else zero
    o = objective
    total = wp + o.lambda_pres * pres + o.lambda_wm * wm + o.lambda_token * tok + o.lambda_attn * att
    total = total + o.lambda_pos * pos
    return LossTerms(total, wp, pres, wm, tok, att, pos)
