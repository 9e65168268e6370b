"""Optimisation (appendix B): which weights train, AdamW parameter groups, the cosine schedule, the EMA update
and one training step.

AdamW (betas 0.9/0.999, eps 1e-8), weight decay except on norms, biases and embeddings, backbone at lr times
`backbone_lr_mult`, linear warm-up then cosine decay, gradient clipping.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import nn

from .batch import WindowBatch
from .model import USS
from .recipe import Optimiser
from .window_objective import window_loss
from .world_model import ema_update_

_BACKBONE_PREFIXES = ("vision.", "text.")  # the pretrained PE towers
_NO_DECAY_MARKERS = ("embed", "quer")  # learned tables and queries: class/positional embeddings, queries, ...


def apply_freezing(model: USS, trainable_vision_blocks: int) -> dict[str, int]:
    """Text tower frozen; image encoder frozen but for its last `trainable_vision_blocks` blocks (appendix B).

    Returns the trainable and frozen parameter counts (elements).
    """
    blocks = model.vision.blocks
    keep = trainable_vision_blocks
    if not 0 <= keep <= len(blocks):
        raise ValueError(f"trainable_vision_blocks: expected 0..{len(blocks)}, got {keep}")
    model.text.requires_grad_(False)
    model.vision.requires_grad_(False)
    for block in blocks[len(blocks) - keep :]:
        block.requires_grad_(True)
    if model.ema_pathway is not None:
        model.ema_pathway.requires_grad_(False)
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in model.parameters() if not p.requires_grad)
    return {"trainable": trainable, "frozen": frozen}


def param_groups(model: USS, lr: float, optimiser: Optimiser) -> list[dict]:
    """AdamW groups over the trainable parameters: (backbone | planner) x (decay | no decay).

    No weight decay on norms, biases (every parameter of fewer than 2 dims), embedding tables and learned
    queries. Each group carries "name" and "param_names" for logging and tests.
    """
    groups: dict[tuple[bool, bool], dict] = {}
    for module_name, module in model.named_modules():
        for param_name, param in module.named_parameters(recurse=False):
            if not param.requires_grad:
                continue
            full = f"{module_name}.{param_name}" if module_name else param_name
            backbone = full.startswith(_BACKBONE_PREFIXES)
            no_decay = (
                param.ndim < 2
                or isinstance(module, (nn.LayerNorm, nn.Embedding))
                or any(marker in param_name for marker in _NO_DECAY_MARKERS)
            )
            key = (backbone, not no_decay)
            if key not in groups:
                groups[key] = {
                    "name": f"{'backbone' if backbone else 'planner'}/{'decay' if not no_decay else 'no_decay'}",
                    "params": [],
                    "param_names": [],
                    "lr": lr * (optimiser.backbone_lr_mult if backbone else 1.0),
                    "weight_decay": optimiser.weight_decay if not no_decay else 0.0,
                }
            groups[key]["params"].append(param)
            groups[key]["param_names"].append(full)
    return [groups[k] for k in sorted(groups)]


def build_optimizer(model: USS, lr: float, optimiser: Optimiser) -> torch.optim.AdamW:
    """AdamW (betas 0.9/0.999, eps 1e-8) over `param_groups`; call `apply_freezing` first."""
    groups = param_groups(model, lr, optimiser)
    return torch.optim.AdamW(groups, lr=lr, betas=(0.9, 0.999), eps=1e-8, weight_decay=optimiser.weight_decay)


def cosine_schedule(
    optimizer: torch.optim.Optimizer, total_steps: int, warmup_steps: int = 0, min_lr_ratio: float = 0.0
) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up over `warmup_steps`, then cosine decay to min_lr_ratio x lr at `total_steps`.

    The factor multiplies every group's own lr, so the backbone keeps its 0.1x ratio throughout.
    """
    if total_steps < 1:
        raise ValueError(f"total_steps: expected >= 1, got {total_steps}")
    if not 0 <= warmup_steps < total_steps:
        raise ValueError(f"warmup_steps: expected 0 <= warmup_steps < total_steps ({total_steps}), got {warmup_steps}")
    if not 0.0 <= min_lr_ratio <= 1.0:
        raise ValueError(f"min_lr_ratio: expected a value in [0, 1], got {min_lr_ratio}")

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
        return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def ema_update(model: USS) -> None:
    """theta_ema <- mu theta_ema + (1 - mu) theta for the EMA pathway (no-op without a world model)."""
    if model.ema_pathway is not None:
        ema_update_(model.ema_pathway, model.representation, model.objective.ema_momentum)


def train_step(
    model: USS,
    batch: WindowBatch | Mapping,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
    grad_clip: float = Optimiser.grad_clip,
) -> dict[str, float]:
    """One optimiser step on one window: loss, backward, clip, step, schedule, EMA. Returns floats to log."""
    model.train()
    optimizer.zero_grad(set_to_none=True)
    terms = window_loss(model, batch)
    terms.total.backward()
    params = [p for group in optimizer.param_groups for p in group["params"]]
    grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    lr = max(group["lr"] for group in optimizer.param_groups)  # the planner lr used by this step
    optimizer.step()
    if scheduler is not None:
        scheduler.step()
    ema_update(model)
    return {**terms.as_floats(), "grad_norm": float(grad_norm), "lr": lr}
