"""The input-dependence probe run at every checkpoint: does the plan read its input, and how well does it fit?"""

from __future__ import annotations

import torch

from .data import WindowSampler
from .model import USS
from .window_objective import window_loss

PROBE_SEED = 0x9B0BE  # fixed probe windows, the same for every run and seed


def probe(
    model: USS, sampler: WindowSampler, windows: int, prompts: tuple[str, ...], device: torch.device | str = "cpu"
) -> dict[str, float]:
    """Fit and input-dependence of the plan on `windows` fixed windows (last loss step of each, no grad).

    l1: the waypoint loss; l1_median: the same loss of the best constant plan (the labels' median), so a model
    that has not learnt to read its input sits at l1 >= l1_median; pred_std / label_std: spread of the last
    waypoint across the windows, metres. pred_std near 0 while label_std is not means the plan ignores the
    images and the prompt (the collapse a batch-1 run from scratch falls into).
    """
    plans: list[torch.Tensor] = []
    hook = model.waypoint_head.register_forward_hook(lambda _m, _i, out: plans.append(out.detach()))
    preds, labels = [], []
    try:
        with torch.no_grad():
            for k in range(windows):
                batch = sampler.sample(PROBE_SEED, k, prompts[k % len(prompts)]).to(device)
                plans.clear()
                window_loss(model, batch)
                preds.append(plans[-1][0])  # [m, 2] the plan at the window's last loss step
                labels.append(batch.waypoints[0, -1])
    finally:
        hook.remove()
    pred, label = torch.stack(preds), torch.stack(labels)  # [k, m, 2] metres
    median = label.median(dim=0).values
    return {
        "l1": float((pred - label).abs().mean()),
        "l1_median": float((median - label).abs().mean()),
        "pred_std": float(pred[:, -1].std(dim=0).norm()),
        "label_std": float(label[:, -1].std(dim=0).norm()),
    }
