"""Training recipes: how a model is trained, as data (frozen dataclasses in a registry looked up by name).

A `Recipe` is everything `uss-train --recipe NAME` does from nothing: the teacher's episodes to record, the
image encoder's weights, an imitation stage, then two DAgger rounds each followed by a fine-tune on its
rollouts, and the export. The model's shape
is the named model config (`uss_serve.model_config`); the recipe holds only how it is trained: the objective,
the optimiser and the schedule of each stage. `override` changes single fields by dotted path, the way
`uss-train --set base.steps=1000` does, with the field's own type.

Units: steps are optimiser steps; episodes are simulator episodes of at most `Episodes.max_steps` 0.1 s
control steps; learning rates are per step of AdamW.
"""

from __future__ import annotations

import dataclasses
import difflib
import typing
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Objective:
    """The training loss, L = L_wp + lambda_pres L_pres + lambda_wm L_wm + the auxiliary terms below.

    The first three are the paper's (section 3.5, appendix B). The auxiliary terms are the small-scale
    departures of docs/ARCHITECTURE.md, "Training at small scale"; each trains a head that is never exported.
    """

    lambda_pres: float = 0.05  # weight of the per-view presence BCE (paper)
    lambda_wm: float = 0.2  # weight of the world-model loss; 0 trains no world model and no EMA target (paper Table 4)
    lambda_token: float = 0.0  # per-token "this is the prompted target" BCE on the fused tokens Z_f
    lambda_attn: float = 0.0  # KL pulling one head of each view-decoder cross-attention onto the target's tokens
    lambda_pos: float = 0.0  # SmoothL1 of the target's robot-frame (x, y) read off the view states S_t
    smoothl1_beta: float = 1.0  # SmoothL1 beta of the world-model and position terms (not published; torch's default)
    ema_momentum: float = 0.996  # EMA target momentum (not published; a BYOL/JEPA-style value for short runs)

    @property
    def world_model(self) -> bool:
        """Whether the world model and its EMA target pathway exist (they are training-only)."""
        return self.lambda_wm > 0


@dataclass(frozen=True)
class Optimiser:
    """AdamW with the backbone multiplier, cosine schedule and gradient clipping (appendix B), and which
    encoder blocks train."""

    weight_decay: float = 0.01  # not on norms, biases, embeddings and learned queries
    backbone_lr_mult: float = 0.1  # the PE towers' lr relative to the planner's
    grad_clip: float = 35.0  # gradient norm
    trainable_vision_blocks: int = 1  # image-encoder blocks trained, counted from the last (appendix B: one)
    # Planner Linear init: "trunc_normal" (std 0.02, the ViT/BERT convention of pretrained-scale runs) or
    # "xavier" (DETR's: attention starts far from uniform, so short runs from scratch learn).
    planner_init: str = "trunc_normal"


@dataclass(frozen=True)
class Stage:
    """One imitation run: windows of `context_frames` memory-filling frames then `loss_steps` loss steps."""

    steps: int  # optimiser steps
    lr: float  # planner learning rate at the end of warm-up
    warmup: int  # linear warm-up steps, then cosine decay to 0
    seed: int  # weights (first stage) and window draws; the run is a function of it
    batch_size: int = 6  # windows per step
    loss_steps: int = 4  # loss steps per window
    context_frames: int = 4  # memory-filling frames before them (at most the model's memory_length)
    dagger_weight: float = 0.0  # share of draws from the DAgger rollouts, against 1 for the teacher's episodes


@dataclass(frozen=True)
class Episodes:
    """The teacher's episodes per split (uss-sim-data), seeds SEED .. SEED + n - 1 of each split."""

    stt: int = 40
    dt: int = 100
    at: int = 70
    seed: int = 0  # off the DAgger (500000..) and held-out evaluation (1000000..) seeds
    max_steps: int = 300  # 0.1 s control steps per episode at most
    noise: float = 0.3  # command noise on the executed action, as a multiple of (0.25 m/s, 0.15 m/s, 0.3 rad/s)


@dataclass(frozen=True)
class DaggerRound:
    """Rollouts of the previous stage's model through a real uss-serve, labelled by the teacher (appendix B)."""

    stt: int = 6
    dt: int = 10
    at: int = 4
    seed: int = 500000  # off the training and held-out seeds


@dataclass(frozen=True)
class Recipe:
    """A model trained from nothing: data -> encoder weights -> base stage -> DAgger rounds (ROUNDS): each round's
    rollouts are driven by the model of the stage before it, and the round's stage starts from that model and
    trains on the teacher's episodes and those rollouts."""

    name: str
    model: str  # model config name (uss_serve.model_config.CONFIGS)
    description: str
    episodes: Episodes = field(default_factory=Episodes)
    objective: Objective = field(default_factory=Objective)
    optimiser: Optimiser = field(default_factory=Optimiser)
    base: Stage = field(default_factory=lambda: Stage(steps=2200, lr=1e-3, warmup=50, seed=0))
    dagger: DaggerRound = field(default_factory=DaggerRound)
    final: Stage = field(default_factory=lambda: Stage(steps=500, lr=3e-4, warmup=20, seed=1, dagger_weight=0.5))
    dagger2: DaggerRound = field(default_factory=lambda: DaggerRound(stt=10, dt=20, at=10, seed=510000))
    final2: Stage = field(default_factory=lambda: Stage(steps=800, lr=3e-4, warmup=20, seed=2, dagger_weight=0.5))
    probe_windows: int = 24  # fixed windows of the input-dependence probe at every checkpoint (0 = off)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# The embedded default's recipe. Every departure from the paper's (docs/ARCHITECTURE.md, "Departures from the
# paper's recipe"): a frozen ImageNet encoder, Xavier planner init, a 20x larger lr with the backbone at the
# planner's, the auxiliary token, attention and position terms, and no world-model loss (the run that made the
# embedded default; a single run each way does not separate the loss from the run: docs/experiments.md,
# "Does the world-model loss help?").
_TINY = Recipe(
    name="tiny",
    model="tiny",
    description="the embedded default: the tiny config trained in the simulator on two CPU cores",
    objective=Objective(lambda_wm=0.0, lambda_token=1.0, lambda_attn=0.5, lambda_pos=1.0),
    optimiser=Optimiser(backbone_lr_mult=1.0, trainable_vision_blocks=0, planner_init="xavier"),
)

# The same recipe at the smallest sizes that run every stage: for tests and a first try of the pipeline.
_DEBUG = dataclasses.replace(
    _TINY,
    name="debug",
    description="tiny at the smallest sizes that run every stage (tests, a first try of the pipeline)",
    episodes=Episodes(stt=1, dt=1, at=0, max_steps=8),
    base=Stage(steps=3, lr=1e-3, warmup=1, seed=0, batch_size=2, loss_steps=2, context_frames=2),
    dagger=DaggerRound(stt=0, dt=1, at=0),
    final=Stage(steps=2, lr=3e-4, warmup=1, seed=1, batch_size=2, loss_steps=2, context_frames=2, dagger_weight=0.5),
    dagger2=DaggerRound(stt=0, dt=1, at=0, seed=510000),
    final2=Stage(steps=2, lr=3e-4, warmup=1, seed=2, batch_size=2, loss_steps=2, context_frames=2, dagger_weight=0.5),
    probe_windows=2,
)

RECIPES: dict[str, Recipe] = {r.name: r for r in (_TINY, _DEBUG)}
# The DAgger rounds in order, each (its rollouts' folder and recipe field, the stage trained on them). Round k is
# driven by the model of the stage before it (base for the first), and its stage starts from that model.
# Two: a third evens out runs of other seeds but scores the default's own run below it on held-out seeds (docs/
# experiments.md, "Do DAgger rounds help, and how many?"). A round is a DaggerRound and a Stage field here.
ROUNDS = (("dagger", "final"), ("dagger2", "final2"))
TRAINING_STAGES = ("base", *(stage for _, stage in ROUNDS))  # the recipe's imitation stages, in order
DEFAULT_RECIPE = "tiny"


def get_recipe(name: str) -> Recipe:
    """Look a recipe up by name; a typo gets the nearest names suggested."""
    try:
        return RECIPES[name]
    except KeyError:
        close = difflib.get_close_matches(name, RECIPES, n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise KeyError(f"unknown recipe {name!r} (known: {', '.join(RECIPES)}){hint}") from None


def override(recipe: Recipe, assignment: str) -> Recipe:
    """`recipe` with one field set from "dotted.path=value" (e.g. "base.steps=1000"), parsed as the field's type."""
    path, sep, text = assignment.partition("=")
    if not sep or not path:
        raise ValueError(f"--set: expected FIELD=VALUE (e.g. base.steps=1000), got {assignment!r}")
    return _set(recipe, path.split("."), text, path)


def _set(obj: Any, keys: list[str], text: str, path: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(obj)}
    key = keys[0]
    if key not in fields or key == "name":
        close = difflib.get_close_matches(key, [k for k in fields if k != "name"], n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise ValueError(f"--set {path}: {type(obj).__name__} has no field {key!r}{hint}")
    value = getattr(obj, key)
    if len(keys) > 1:
        if not dataclasses.is_dataclass(value):
            raise ValueError(f"--set {path}: {key!r} is a value, not a group of fields")
        return dataclasses.replace(obj, **{key: _set(value, keys[1:], text, path)})
    if dataclasses.is_dataclass(value):
        names = ", ".join(f.name for f in dataclasses.fields(value))
        raise ValueError(f"--set {path}: {key!r} is a group of fields ({names}); set one of them")
    kind = typing.get_type_hints(type(obj))[key]
    return dataclasses.replace(obj, **{key: _parse(text, kind, path)})


def _parse(text: str, kind: type, path: str) -> Any:
    try:
        if kind is bool:
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return text.lower() in ("true", "1")
        return kind(text)
    except ValueError:
        raise ValueError(f"--set {path}: expected {kind.__name__}, got {text!r}") from None


def check(recipe: Recipe, layers: int, memory_length: int) -> None:
    """Refuse values no run could use, naming the field (layers: the image encoder's blocks)."""
    problems = []
    for name in TRAINING_STAGES:
        stage: Stage = getattr(recipe, name)
        if stage.steps < 2:
            problems.append(f"{name}.steps must be >= 2, got {stage.steps}")
        if not 0 <= stage.warmup < stage.steps:
            problems.append(f"{name}.warmup must be in 0..steps-1, got {stage.warmup}")
        for key in ("batch_size", "loss_steps"):
            if getattr(stage, key) < 1:
                problems.append(f"{name}.{key} must be >= 1, got {getattr(stage, key)}")
        if not 0 <= stage.context_frames <= memory_length:
            got = stage.context_frames
            problems.append(f"{name}.context_frames must be in 0..{memory_length} (the memory), got {got}")
        if not stage.lr > 0 or not stage.dagger_weight >= 0:
            problems.append(f"{name}.lr must be > 0 and {name}.dagger_weight >= 0")
    if recipe.base.dagger_weight != 0:
        problems.append("base.dagger_weight must be 0: the DAgger rollouts come from the base stage's model")
    weights = dataclasses.asdict(recipe.objective)
    problems += [f"objective.{k} must be >= 0, got {v}" for k, v in weights.items() if k.startswith("lambda") and v < 0]
    if not 0 <= recipe.optimiser.trainable_vision_blocks <= layers:
        problems.append(f"optimiser.trainable_vision_blocks must be in 0..{layers}")
    if recipe.optimiser.planner_init not in ("trunc_normal", "xavier"):
        problems.append(f"optimiser.planner_init must be trunc_normal or xavier, got {recipe.optimiser.planner_init!r}")
    if problems:
        raise ValueError(f"recipe {recipe.name}: " + "; ".join(problems))
