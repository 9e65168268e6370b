"""A stand-in for PE-Spatial's pretraining at tiny scale, written as a PE checkpoint (a recipe's "vision" stage).

The paper's planner starts from an image encoder that already knows what a person is. Released PE weights
cannot be downloaded here and a random encoder's tokens barely say where a person stands (a per-token MLP
probe on them does no better than the position prior), so this tool trains the `tiny` image encoder on the
simulator's single-person (STT) frames to mark, per token, the share of its patch covered by the person's
projected box (`data.target_token_labels`). It is told nothing about prompts or distractors: the person
detector carries over to every split, and choosing *which* person stays the planner's job.

The result is saved in PE's checkpoint layout (`visual.` keys), so the training stages load it through the same
loader as a released PE-Spatial checkpoint. Deterministic for a seed; progress bar, a
history JSONL and a curve PNG beside the checkpoint.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from uss_serve.model_config import USSConfig, get_config

from .curves import plot_curves
from .data import EpisodeStore, normalised_images, target_token_labels
from .optimisation import cosine_schedule
from .pe import VisionTransformer

_SPLITS = ("stt",)  # one person in view: the cover label is "a person", not "the prompted person"


class FrameSampler:
    """Random (episode, frame) draws of the STT episodes as (images [n*v, 3, h, w], cover [n*v, p])."""

    def __init__(self, store: EpisodeStore, cfg: USSConfig):
        self.store, self.cfg = store, cfg
        self.steps = np.array([r.steps for r in store.records])
        if len(self.steps) == 0:
            raise ValueError("data: no stt episodes (write some with uss-sim-data --split stt)")

    def sample(self, seed: int, step: int, frames: int) -> tuple[torch.Tensor, torch.Tensor]:
        rng = np.random.default_rng([seed, step, 0x9E7])
        cfg = self.cfg
        images, covers = [], []
        for i in rng.integers(0, len(self.steps), size=frames):
            ep = self.store.episode(int(i))
            t = int(rng.integers(0, self.steps[i]))
            images.append(np.asarray(ep["frames"][t]))  # [v, h, w, 3] uint8
            covers.append(target_token_labels(ep, [t], cfg)[0])  # [v, p]
        x = normalised_images(np.stack(images), cfg)  # [n, v, 3, h, w]
        return x.flatten(0, 1), torch.from_numpy(np.stack(covers)).flatten(0, 1)


def cover_loss(encoder: VisionTransformer, head: nn.Linear, images: torch.Tensor, cover: torch.Tensor) -> torch.Tensor:
    """BCE-with-logits of the per-token cover (CLS dropped), mean over tokens and images."""
    logits = head(encoder(images)[:, 1:])[..., 0]  # [n, p]
    return F.binary_cross_entropy_with_logits(logits, cover)


def pretrain(
    config: str,
    data: list[Path],
    out: Path,
    steps: int,
    cache: Path,
    threads: int = 1,
    progress: bool = True,
    frames: int = 8,
    lr: float = 1e-3,
    weight_decay: float = 0.05,
    seed: int = 0,
) -> Path:
    """Train config `config`'s image encoder on the STT episodes of `data` for `steps` steps of `frames` frames
    (every view of each) and write it to `out` in PE's layout; returns `out`."""
    if steps < 1 or frames < 1:
        raise ValueError(f"steps and frames: expected >= 1, got {steps} and {frames}")
    torch.set_num_threads(threads)
    cfg = get_config(config)
    store = EpisodeStore(data, cache, splits=_SPLITS)
    sampler = FrameSampler(store, cfg)
    torch.manual_seed(seed)
    encoder = VisionTransformer(cfg.vision)  # PE-style init (pe.init_weights), seeded above
    head = nn.Linear(cfg.vision.width, 1)
    nn.init.zeros_(head.weight)
    nn.init.constant_(head.bias, -3.0)  # the cover prior: about 4 % of tokens hold the person
    params = [*encoder.parameters(), *head.parameters()]
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    scheduler = cosine_schedule(optimizer, steps, warmup_steps=steps // 20)
    # A fixed report batch, drawn apart from the training draws but from the same episodes (not a held-out set).
    fixed = sampler.sample(seed + 1, 0, 16)
    history = []
    bar = tqdm(range(steps), desc="encoder pretraining", unit="step", disable=not progress, mininterval=2)
    encoder.train()
    for step in bar:
        images, cover = sampler.sample(seed, step, frames)
        loss = cover_loss(encoder, head, images, cover)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        scheduler.step()
        history.append({"step": step, "loss": float(loss.detach()), "lr": scheduler.get_last_lr()[0]})
        bar.set_postfix(loss=f"{np.mean([h['loss'] for h in history[-20:]]):.4f}", refresh=False)
    encoder.eval()
    with torch.no_grad():
        probe = float(cover_loss(encoder, head, *fixed))
        cover = fixed[1]
        prior = float(F.binary_cross_entropy(cover.mean().clamp(1e-4, 1 - 1e-4).expand_as(cover), cover))
    out.parent.mkdir(parents=True, exist_ok=True)
    state = {f"visual.{k}": v for k, v in encoder.state_dict().items()}
    meta = {
        "config": cfg.name,
        "steps": steps,
        "frames_per_step": frames,
        "seed": seed,
        "data": store.summary(),
        "fixed_batch_bce": probe,
        "fixed_batch_bce_constant": prior,
    }
    torch.save({"state_dict": state, "uss_meta": json.dumps(meta)}, out)
    out.with_suffix(".history.jsonl").write_text("".join(json.dumps(h) + "\n" for h in history))
    plot_curves(history, out.with_suffix(".curves.png"), title=f"{out.name}: person-cover BCE", terms=("loss", "lr"))
    print(
        f"encoder pretraining: cover BCE on a fixed batch {probe:.4f} (constant prior {prior:.4f}); wrote {out}",
        file=sys.stderr,
    )
    return out
