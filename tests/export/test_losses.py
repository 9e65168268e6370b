"""The training objective against values worked out by hand (paper eqs. 11, 13, 14)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from uss_export.losses import (
    LossInputs,
    presence_loss,
    target_attention_loss,
    target_position_loss,
    target_token_loss,
    uss_loss,
    waypoint_loss,
    world_model_loss,
)
from uss_export.recipe import Objective

PAPER = Objective()  # lambda_pres 0.05, lambda_wm 0.2, SmoothL1 beta 1


def plain_inputs(batch: int = 1, **optional) -> LossInputs:
    """L_wp = 1 (all-ones error over [b, 2, 2]) and L_pres = log 2 (logits 0, every view visible)."""
    return LossInputs(
        torch.zeros(batch, 2, 2), torch.ones(batch, 2, 2), torch.zeros(batch, 3), torch.ones(batch, 3), **optional
    )


def test_waypoint_loss_is_l1_over_2m_then_batch_mean() -> None:
    pred = torch.tensor([[[1.0, 2.0], [0.0, 0.0]], [[0.5, 0.5], [0.5, 0.5]]])  # [b=2, m=2, 2]
    target = torch.tensor([[[0.0, 0.0], [1.0, -1.0]], [[0.5, 0.5], [0.5, 0.5]]])
    # sample 0: |1| + |2| + |-1| + |1| = 5, / (2 * 2) = 1.25; sample 1: 0; mean 0.625
    assert waypoint_loss(pred, target).item() == pytest.approx(0.625)
    m = 5
    pred, target = torch.zeros(1, m, 2), torch.full((1, m, 2), 0.3)
    assert waypoint_loss(pred, target).item() == pytest.approx(0.3)  # 10 * 0.3 / (2 * 5)


def test_presence_loss_is_binary_cross_entropy_mean_over_views() -> None:
    logits = torch.tensor([[0.0, 2.0, -1.0]])
    visible = torch.tensor([[True, False, True]])
    # -log sigmoid(0), -log(1 - sigmoid(2)) = log(1 + e^2), -log sigmoid(-1) = log(1 + e)
    want = (math.log(2.0) + math.log(1 + math.e**2) + math.log(1 + math.e)) / 3
    assert presence_loss(logits, visible).item() == pytest.approx(want, rel=1e-6)
    assert presence_loss(logits, visible.float()).item() == pytest.approx(want, rel=1e-6)


def _layer_norm(x: np.ndarray, eps: float = 1e-5) -> np.ndarray:
    return (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + eps)


def _smooth_l1(d: np.ndarray, beta: float) -> np.ndarray:
    return np.where(np.abs(d) < beta, 0.5 * d * d / beta, np.abs(d) - 0.5 * beta)


@pytest.mark.parametrize("beta", [1.0, 4.0])
def test_world_model_loss_is_smooth_l1_of_layer_normed_tokens(beta: float) -> None:
    # Two-channel tokens normalise to (-1, 1) or (1, -1): opposite signs differ by 2 in each channel, so the
    # per-element loss is |2| - beta/2 = 1.5 for beta 1 and 0.5 * 4 / beta = 0.5 for beta 4.
    pred = torch.tensor([[[0.0, 2.0], [5.0, 7.0]]])  # [b=1, n=2, c=2]
    target = torch.tensor([[[3.0, 1.0], [1.0, 3.0]]])  # token 0 flipped, token 1 same order
    per_elem = 2 / math.sqrt(1 + 1e-5)
    want = (2 * float(_smooth_l1(np.array(per_elem), beta)) + 2 * 0.0) / 4  # mean over n * c
    assert world_model_loss(pred, target, beta).item() == pytest.approx(want, rel=1e-5)
    # a wider random case against the formula written out in numpy
    rng = np.random.default_rng(0)
    p, t = rng.standard_normal((2, 6, 8)), 3 * rng.standard_normal((2, 6, 8)) + 1
    want = _smooth_l1(_layer_norm(p) - _layer_norm(t), beta).mean()
    got = world_model_loss(torch.tensor(p, dtype=torch.float32), torch.tensor(t, dtype=torch.float32), beta)
    assert got.item() == pytest.approx(want, rel=1e-5)


def test_world_model_loss_stops_the_gradient_at_the_target() -> None:
    pred = torch.randn(2, 4, 8, requires_grad=True)
    target = torch.randn(2, 4, 8, requires_grad=True)
    world_model_loss(pred, target, 1.0).backward()
    assert pred.grad is not None and pred.grad.abs().sum() > 0
    assert target.grad is None


def test_total_is_the_weighted_sum_and_terms_are_returned() -> None:
    wm = (torch.tensor([[[0.0, 2.0]]]), torch.tensor([[[2.0, 0.0]]]))  # L_wm = 2 / sqrt(1 + eps) - 0.5
    terms = uss_loss(plain_inputs(wm_pred=wm[0], wm_target=wm[1]), PAPER)
    l_wm = 2 / math.sqrt(1 + 1e-5) - 0.5
    assert terms.waypoint.item() == pytest.approx(1.0)
    assert terms.presence.item() == pytest.approx(math.log(2))
    assert terms.world_model.item() == pytest.approx(l_wm, rel=1e-5)
    assert terms.total.item() == pytest.approx(1.0 + 0.05 * math.log(2) + 0.2 * l_wm, rel=1e-6)
    assert set(terms.as_floats()) == {"total", "waypoint", "presence", "world_model", "token", "attention", "position"}
    assert terms.token.item() == 0.0  # the paper's objective: no auxiliary term
    no_wm = uss_loss(plain_inputs(), PAPER)
    assert no_wm.world_model.item() == 0.0
    assert no_wm.total.item() == pytest.approx(1.0 + 0.05 * math.log(2), rel=1e-6)


def test_mismatched_shapes_name_the_term() -> None:
    with pytest.raises(ValueError, match="waypoints"):
        waypoint_loss(torch.zeros(1, 10, 2), torch.zeros(1, 9, 2))
    with pytest.raises(ValueError, match="presence"):
        presence_loss(torch.zeros(1, 3), torch.zeros(1, 2))
    with pytest.raises(ValueError, match="world model state"):
        world_model_loss(torch.zeros(1, 30, 8), torch.zeros(1, 20, 8), 1.0)
    with pytest.raises(ValueError, match="wm_pred, wm_target"):
        uss_loss(plain_inputs(wm_pred=torch.zeros(1, 2, 4)), PAPER)


def test_token_term_is_soft_bce_and_joins_the_total_with_its_weight() -> None:
    logits = torch.tensor([[[0.0, 2.0, -1.0]]])  # [b, v, p]
    cover = torch.tensor([[[0.5, 1.0, 0.0]]])
    want = torch.nn.functional.binary_cross_entropy_with_logits(logits, cover)
    assert target_token_loss(logits, cover).item() == pytest.approx(want.item())
    objective = Objective(lambda_token=0.5)
    terms = uss_loss(plain_inputs(token_logits=logits, token_cover=cover), objective)
    assert terms.token.item() == pytest.approx(want.item())
    assert terms.total.item() == pytest.approx(1.0 + 0.05 * math.log(2) + 0.5 * want.item(), rel=1e-6)
    with pytest.raises(ValueError, match="token_cover"):
        uss_loss(plain_inputs(token_logits=logits), objective)
    with pytest.raises(ValueError, match="target tokens"):
        target_token_loss(logits, cover[..., :2])


def test_attention_term_is_kl_to_the_normalised_cover_over_views_that_see_the_target() -> None:
    cover = torch.tensor([[[0.5, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]])  # [b=1, v=2, p=4]; view 1 sees nothing
    target = torch.tensor([1 / 3, 2 / 3, 0.0, 0.0])
    exact = torch.stack([target, target])[None, None].expand(1, 2, 2, 4)  # [b, v, r=2 rows, p]
    assert target_attention_loss(exact, cover).item() == pytest.approx(0.0, abs=1e-6)
    uniform = torch.full((1, 2, 2, 4), 0.25)
    want = float((target[:2] * torch.log(target[:2] / 0.25)).sum())  # view 1 does not count
    assert target_attention_loss(uniform, cover).item() == pytest.approx(want, rel=1e-6)
    away = torch.tensor([0.0, 0.0, 0.5, 0.5]).expand(1, 2, 2, 4)  # all weight where the target is not
    assert target_attention_loss(away, cover).item() > 10
    assert target_attention_loss(uniform, torch.zeros(1, 2, 4)).item() == 0.0  # no view sees it: no term
    objective = Objective(lambda_attn=0.5)
    terms = uss_loss(plain_inputs(token_cover=cover, attention_weights=uniform), objective)
    assert terms.attention.item() == pytest.approx(want, rel=1e-6) and terms.token.item() == 0.0
    assert terms.total.item() == pytest.approx(1.0 + 0.05 * math.log(2) + 0.5 * want, rel=1e-6)
    with pytest.raises(ValueError, match="token_cover"):
        uss_loss(plain_inputs(attention_weights=uniform), objective)
    with pytest.raises(ValueError, match="do not match"):
        target_attention_loss(uniform[..., :3], cover)


def test_position_term_counts_only_samples_that_see_the_target() -> None:
    pred = torch.tensor([[2.0, 0.5], [1.0, -1.0], [9.0, 9.0]])
    target = torch.tensor([[2.0, 0.0], [3.0, -1.0], [0.0, 0.0]])
    seen = torch.tensor([True, True, False])  # the third sample's error is never counted
    want = (0.5 * 0.5**2 + (2.0 - 0.5)) / 4  # SmoothL1 beta 1: 0.5 -> 0.125, 2.0 -> 1.5; mean over 2 x 2 values
    assert target_position_loss(pred, target, seen, beta=1.0).item() == pytest.approx(want)
    assert target_position_loss(pred, target, torch.zeros(3, dtype=torch.bool), beta=1.0).item() == 0.0
    visible = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    wp = (torch.zeros(3, 2, 2), torch.ones(3, 2, 2))
    objective = Objective(lambda_pos=2.0)
    terms = uss_loss(LossInputs(*wp, torch.zeros(3, 2), visible, position=pred, position_target=target), objective)
    assert terms.position.item() == pytest.approx(want)
    assert terms.total.item() == pytest.approx(1.0 + 0.05 * math.log(2) + 2.0 * want, rel=1e-6)
    with pytest.raises(ValueError, match="position, position_target"):
        uss_loss(LossInputs(*wp, torch.zeros(3, 2), visible, position=pred), objective)
    with pytest.raises(ValueError, match="seen"):
        target_position_loss(pred, target, seen[:2], beta=1.0)
