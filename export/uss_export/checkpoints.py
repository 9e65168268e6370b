"""Training checkpoints: one torch file holding tensors and plain data only (loaded with weights_only=True).

Layout: {"format": "uss-checkpoint", "version": 2, "config": USSConfig.to_dict(), "objective": Objective as a
dict, "model": state_dict, "optimizer": state_dict | None, "step": int, "meta": {...}}. The objective decides
which training-only heads the state dict holds; `meta` says what the weights were trained on and how (it is
copied into the exported model's provenance).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from uss_serve.model_config import USSConfig

from .recipe import Objective

FORMAT = "uss-checkpoint"
VERSION = 2


@dataclass
class TrainingCheckpoint:
    config: USSConfig
    objective: Objective
    model_state: dict[str, torch.Tensor]
    optimizer_state: dict[str, Any] | None = None
    step: int = 0
    meta: dict[str, Any] = field(default_factory=dict)


def save_training_checkpoint(path: str | os.PathLike, ckpt: TrainingCheckpoint) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(
        {
            "format": FORMAT,
            "version": VERSION,
            "config": ckpt.config.to_dict(),
            "objective": dataclasses.asdict(ckpt.objective),
            "model": ckpt.model_state,
            "optimizer": ckpt.optimizer_state,
            "step": ckpt.step,
            "meta": ckpt.meta,
        },
        tmp,
    )
    os.replace(tmp, path)  # a crash mid-write never leaves a truncated checkpoint behind


def load_training_checkpoint(path: str | os.PathLike) -> TrainingCheckpoint:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    data = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"{path} is not a uss-train checkpoint (expected format {FORMAT!r})")
    if data.get("version") != VERSION:
        raise ValueError(
            f"{path}: checkpoint version {data.get('version')} unsupported (expected {VERSION}); retrain it with "
            "uss-train --recipe"
        )
    return TrainingCheckpoint(
        config=USSConfig.from_dict(data["config"]),
        objective=Objective(**data["objective"]),
        model_state=data["model"],
        optimizer_state=data.get("optimizer"),
        step=int(data.get("step", 0)),
        meta=dict(data.get("meta") or {}),
    )
