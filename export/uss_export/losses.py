"""The USS training objective, exactly as the paper writes it (sections 3.3-3.5).

Dims legend: b batch (samples, or samples x time steps flattened), m waypoints, v views,
n sparse state tokens (v * K_q), c width.

    L_wp   = 1/(2M) sum_i ||w^_i - w*_i||_1                       mean over the batch
    L_pres = BCE-with-logits(v^, v*)                               mean over views and batch
    L_wm   = 1/(n c) sum_{i,c} SmoothL1_beta(LN(S~) - sg(LN(S_ema)))  mean over the batch
    L      = L_wp + lambda_pres L_pres + lambda_wm L_wm
LN is a per-token LayerNorm without affine parameters; sg is stop-gradient.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F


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


def waypoint_loss(pred: torch.Tensor, target: torch.Tensor, control_weight: float = 1.0) -> torch.Tensor:
    """pred, target [b, m, 2] metres -> scalar: per-sample L1 summed over waypoints and axes / (2M), batch mean.

    control_weight != 1 weighs the first and the last waypoint (what the velocity rule reads) by that factor
    against the others, the M weights scaled to mean 1; 1.0 is the paper's uniform sum."""
    _same_shape("waypoints", pred, target)
    if pred.dim() != 3 or pred.shape[-1] != 2:
        raise ValueError(f"waypoints: expected [b, m, 2], got {list(pred.shape)}")
    if not control_weight > 0:
        raise ValueError(f"control_weight: expected > 0, got {control_weight}")
    m = pred.shape[1]
    weights = pred.new_ones(m)
    weights[0] = weights[-1] = control_weight
    weights = weights * (m / weights.sum())  # mean 1: the loss keeps the paper's scale
    per_sample = ((pred - target).abs().sum(dim=2) * weights).sum(dim=1) / (2 * m)  # [b]
    return per_sample.mean()


def presence_loss(logits: torch.Tensor, visible: torch.Tensor, pos_weight: float = 1.0) -> torch.Tensor:
    """logits [b, v], visible [b, v] (bool or {0, 1}) -> scalar BCE-with-logits, mean over views and batch; a
    visible view's term weighed pos_weight (1.0: the paper's plain BCE)."""
    _same_shape("presence", logits, visible)
    weight = logits.new_tensor(pos_weight)
    return F.binary_cross_entropy_with_logits(logits, visible.to(logits.dtype), pos_weight=weight)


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


def uss_loss(
    waypoints: torch.Tensor,
    waypoints_target: torch.Tensor,
    presence_logits: torch.Tensor,
    visible: torch.Tensor,
    wm_pred: torch.Tensor | None,
    wm_target: torch.Tensor | None,
    lambda_pres: float,
    lambda_wm: float,
    beta: float,
    token_logits: torch.Tensor | None = None,
    token_cover: torch.Tensor | None = None,
    lambda_token: float = 0.0,
    attention_weights: torch.Tensor | None = None,
    lambda_attn: float = 0.0,
    position: torch.Tensor | None = None,
    position_target: torch.Tensor | None = None,
    lambda_pos: float = 0.0,
    control_weight: float = 1.0,
    presence_pos_weight: float = 1.0,
) -> LossTerms:
    """The total objective and its terms; pass wm_pred = wm_target = None when there is no world-model term,
    and token_logits = token_cover = None (the paper's objective) unless the auxiliary token loss is on;
    attention_weights [..., r, p] (with token_cover [..., p]) turns on the auxiliary attention term, and
    position [b, 2] with position_target [b, 2] (robot-frame metres) the position term, over the samples with a
    visible target (`visible` [b, v]); control_weight weighs L_wp's first and last waypoint (`waypoint_loss`),
    presence_pos_weight L_pres's visible views (`presence_loss`)."""
    wp = waypoint_loss(waypoints, waypoints_target, control_weight)
    pres = presence_loss(presence_logits, visible, presence_pos_weight)
    if (wm_pred is None) != (wm_target is None):
        raise ValueError("wm_pred, wm_target: give both or neither")
    wm = world_model_loss(wm_pred, wm_target, beta) if wm_pred is not None else wp.new_zeros(())
    if token_logits is not None and token_cover is None:
        raise ValueError("token_cover: the token term needs the cover labels, got None")
    tok = target_token_loss(token_logits, token_cover) if token_logits is not None else wp.new_zeros(())
    if attention_weights is not None and token_cover is None:
        raise ValueError("attention_weights: the attention term needs token_cover, got None")
    att = target_attention_loss(attention_weights, token_cover) if attention_weights is not None else wp.new_zeros(())
    if (position is None) != (position_target is None):
        raise ValueError("position, position_target: give both or neither")
    pos = (
        target_position_loss(position, position_target, visible.bool().any(-1), beta)
        if position is not None
        else wp.new_zeros(())
    )
    total = wp + lambda_pres * pres + lambda_wm * wm + lambda_token * tok + lambda_attn * att + lambda_pos * pos
    return LossTerms(total, wp, pres, wm, tok, att, pos)
