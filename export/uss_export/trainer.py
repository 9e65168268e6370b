"""One imitation stage of a recipe (paper appendix B), resumable and deterministic.

One model serves all four prompt types: step s trains a batch of windows with prompt type PROMPT_TYPES[s % 4],
so every type sees the same data and the same number of updates. Loss: the recipe's objective with the EMA
target (`window_objective.window_loss`); AdamW with the backbone multiplier, cosine schedule with warm-up,
gradient clipping (`optimisation`). Written beside the checkpoint CKPT: CKPT.history.jsonl (one line per step),
CKPT.curves.png (every loss term) and CKPT.probe.jsonl (the input-dependence probe at each checkpoint).
Same data, recipe and seed -> the same weights, resumed or not (on the CPU).
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from uss_serve.model_config import PROMPT_TYPES, USSConfig, get_config

from .checkpoints import TrainingCheckpoint, load_training_checkpoint, save_training_checkpoint
from .curves import plot_curves
from .data import EpisodeStore, WindowSampler
from .feature_cache import EncoderFeatureCache
from .mobilenet import LICENCE, WEIGHTS_SHA256, WHEEL_MEMBER
from .model import USS
from .optimisation import apply_freezing, build_optimizer, cosine_schedule, train_step
from .probe import probe
from .recipe import TRAINING_STAGES, Recipe, Stage

_LOGGED = ("total", "waypoint", "presence", "world_model", "token", "attention", "position")


@dataclass(frozen=True)
class StageRun:
    """Where one stage reads and writes, and on what it runs: everything of a run that is not the recipe's."""

    out: Path  # the checkpoint to write; an existing one is resumed when it was written by the same stage
    data: tuple[Path, ...]  # uss-sim-data folders: the teacher's episodes first, then the DAgger rollouts
    cache: Path  # uncompressed frames and, with a frozen encoder, its features
    init: Path | None = None  # start from this checkpoint's weights (fresh optimiser and schedule)
    vision_checkpoint: Path | None = None  # PE-Spatial-layout checkpoint for the image encoder (a new run)
    device: str = "cpu"  # cpu, cuda or cuda:N
    threads: int = 1  # torch intra-op threads
    progress: bool = True
    save_every: int = 200  # checkpoint every N steps (and at the end)
    stop_after: int | None = None  # stop, checkpointed, after this many steps of this invocation
    feature_cache: bool = True  # encode each episode once with the frozen encoder (same losses, faster steps)


def side_paths(out: Path) -> tuple[Path, Path, Path]:
    """(history .jsonl, curves .png, probe .jsonl) written beside the checkpoint."""
    return out.with_suffix(".history.jsonl"), out.with_suffix(".curves.png"), out.with_suffix(".probe.jsonl")


def training_device(name: str) -> torch.device:
    """The device to train on, checked: a clear error where the machine has no such device."""
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"device: expected cpu, cuda or cuda:N, got {name!r}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"device {name}: PyTorch sees no CUDA device here (torch.cuda.is_available() is False); "
                "train with --device cpu"
            )
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"device {name}: only {torch.cuda.device_count()} CUDA device(s) visible")
    elif device.type != "cpu":
        raise ValueError(f"device: expected cpu, cuda or cuda:N, got {name!r}")
    return device


def read_history(path: Path, upto: int) -> list[dict]:
    """Logged rows with step < upto (a resumed run drops what was logged after its last checkpoint)."""
    if not path.is_file():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if r["step"] < upto]


def simulator_version() -> str:
    try:
        return f"uss-sim {importlib.metadata.version('uss-sim')}"
    except importlib.metadata.PackageNotFoundError:
        return "uss-sim (version unknown: package not installed)"


def stage_identity(recipe: Recipe, name: str, cfg: USSConfig, run: StageRun) -> dict:
    """What fixes a stage's result: a resumed run must repeat it, or its schedule or data would silently change."""
    stage: Stage = getattr(recipe, name)
    return {
        "recipe": recipe.name,
        "stage": name,
        "schedule": dataclasses.asdict(stage),
        "objective": dataclasses.asdict(recipe.objective),
        "optimiser": dataclasses.asdict(recipe.optimiser),
        "model": cfg.to_dict(),
        "data": [str(d.resolve()) for d in run.data],
        "init": None if run.init is None else str(run.init.resolve()),
    }


def _model_config(recipe: Recipe, init: TrainingCheckpoint | None) -> USSConfig:
    cfg = get_config(recipe.model)
    if init is not None and init.config != cfg:
        raise ValueError(f"init: the checkpoint's model config differs from the recipe's {recipe.model!r} config")
    return cfg


def _data_weights(stage: Stage, run: StageRun) -> list[float] | None:
    """Draw shares per data folder: the teacher's episodes at 1, the DAgger rollouts at stage.dagger_weight."""
    if stage.dagger_weight == 0:
        if len(run.data) != 1:
            raise ValueError(f"data: a stage without DAgger rollouts reads one folder, got {len(run.data)}")
        return None
    if len(run.data) != 2:
        raise ValueError(
            f"data: a stage with dagger_weight reads the teacher's folder and the rollouts, got {run.data}"
        )
    return [1.0, stage.dagger_weight]


class _Run:
    """The state of one stage's training: model, optimiser, schedule, data and the files beside the checkpoint."""

    def __init__(self, recipe: Recipe, name: str, run: StageRun):
        self.recipe, self.name, self.run = recipe, name, run
        self.stage: Stage = getattr(recipe, name)
        self.device = training_device(run.device)
        resumed = load_training_checkpoint(run.out) if run.out.is_file() else None
        init = load_training_checkpoint(run.init) if run.init is not None and resumed is None else None
        self.cfg = _model_config(recipe, init if resumed is None else None)
        self.identity = stage_identity(recipe, name, self.cfg, run)
        if resumed is not None:
            self._check_resume(resumed)
        self.store = EpisodeStore(list(run.data), run.cache)
        stage = self.stage
        self.sampler = WindowSampler(
            self.store,
            self.cfg,
            stage.loss_steps,
            stage.batch_size,
            folder_weights=_data_weights(stage, run),
            context_frames=stage.context_frames,
        )
        self._build_model(init, resumed)
        self.meta = self._meta(init, resumed)

    def _check_resume(self, resumed: TrainingCheckpoint) -> None:
        saved = resumed.meta.get("identity", {})
        differ = {k: (saved.get(k), v) for k, v in self.identity.items() if saved.get(k) != v}
        if differ:
            raise ValueError(
                f"{self.run.out} was written by another stage or recipe (saved, now): {differ}; "
                "remove it or use another output folder"
            )

    def _build_model(self, init: TrainingCheckpoint | None, resumed: TrainingCheckpoint | None) -> None:
        recipe, stage, run = self.recipe, self.stage, self.run
        torch.manual_seed(stage.seed)
        self.model = USS(self.cfg, recipe.objective, recipe.optimiser.planner_init)
        if run.vision_checkpoint is not None and init is None and resumed is None:
            report = self.model.load_pretrained_vision(run.vision_checkpoint)
            tqdm.write(f"uss-train: image encoder from {run.vision_checkpoint.name} ({report})")
        if init is not None:
            self.model.load_state_dict(init.model_state, strict=True)  # same model config, same objective
        self.model.to(self.device)  # before the optimiser: its state lives where the parameters do
        self.counts = apply_freezing(self.model, recipe.optimiser.trainable_vision_blocks)
        self.optimizer = build_optimizer(self.model, stage.lr, recipe.optimiser)
        self.scheduler = cosine_schedule(self.optimizer, stage.steps, stage.warmup)
        self.start = 0
        if resumed is not None:
            self.model.load_state_dict(resumed.model_state, strict=True)
            self.optimizer.load_state_dict(resumed.optimizer_state["optimizer"])
            self.scheduler.load_state_dict(resumed.optimizer_state["scheduler"])
            self.start = resumed.step
        if recipe.optimiser.trainable_vision_blocks == 0 and run.feature_cache:
            # needs the final encoder weights, so it comes after loading them
            self.sampler.features = EncoderFeatureCache(self.model, self.store, self.device)

    def _meta(self, init: TrainingCheckpoint | None, resumed: TrainingCheckpoint | None) -> dict:
        meta = {
            "trained_on": {
                "simulator": simulator_version(),
                "folders": [d.name for d in self.run.data],
                **self.store.summary(),
            },
            "identity": self.identity,
            "parameters": self.counts,
            "prompt_model": "one model for all prompt types " + ",".join(PROMPT_TYPES) + " (one type per step)",
            "init": self.run.init.name if self.run.init else None,
            "vision_checkpoint": self.run.vision_checkpoint.name if self.run.vision_checkpoint else None,
        }
        if self.run.vision_checkpoint is not None and self.cfg.vision.kind == "mobilenet-v2":
            meta["image_encoder"] = {"weights": WHEEL_MEMBER, "sha256": WEIGHTS_SHA256, "licence": LICENCE}
        if init is not None:
            meta["init_meta"] = {k: init.meta.get(k) for k in ("trained_on", "identity", "steps")}
            if "image_encoder" in init.meta:  # the encoder's weights came with the init: so do their origin and licence
                meta["image_encoder"] = init.meta["image_encoder"]
        if resumed is not None:  # keep what later tools added, and what the first invocation recorded
            meta = {**resumed.meta, **{k: v for k, v in meta.items() if k not in ("init_meta", "init")}}
        return meta

    def save(self, step: int, history: list[dict]) -> None:
        meta = self.meta
        now = time.perf_counter()
        meta["steps"] = step
        meta["wall_s"] = meta.get("wall_s", 0.0) + now - self._since
        self._since = now
        state = {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict()}
        ckpt = TrainingCheckpoint(
            self.cfg, self.recipe.objective, self.model.state_dict(), state, step, {**meta, "device": str(self.device)}
        )
        save_training_checkpoint(self.run.out, ckpt)
        _, curves, probe_path = side_paths(self.run.out)
        if history:
            plot_curves(history, curves, title=f"{self.run.out.name}: {self.recipe.name} {self.name}, {step} steps")
        if self.recipe.probe_windows:
            row = {
                "step": step,
                **probe(self.model, self.sampler, self.recipe.probe_windows, PROMPT_TYPES, self.device),
            }
            with probe_path.open("a") as f:
                f.write(json.dumps(row) + "\n")
            shown = ", ".join(f"{k} {v:.3f}" for k, v in row.items() if k != "step")
            tqdm.write(f"uss-train: {self.name} probe at step {step}: {shown}")

    def train(self) -> Path:
        run, stage = self.run, self.stage
        history_path, _, probe_path = side_paths(run.out)
        history = read_history(history_path, self.start)
        run.out.parent.mkdir(parents=True, exist_ok=True)
        history_path.write_text("".join(json.dumps(h) + "\n" for h in history))
        if probe_path.is_file():  # as the history: a resumed run drops what was probed after its checkpoint
            probe_path.write_text("".join(json.dumps(r) + "\n" for r in read_history(probe_path, self.start + 1)))
        self._since = time.perf_counter()
        stop = stage.steps if run.stop_after is None else min(stage.steps, self.start + run.stop_after)
        bar = tqdm(
            total=stage.steps,
            initial=self.start,
            desc=f"uss-train {self.name}",
            unit="step",
            disable=not run.progress,
            mininterval=2,
        )
        smooth: dict[str, float] = {}
        with history_path.open("a") as log:
            for step in range(self.start, stop):
                prompt_type = PROMPT_TYPES[step % len(PROMPT_TYPES)]
                batch = self.sampler.sample(stage.seed, step, prompt_type).to(self.device)
                out = train_step(self.model, batch, self.optimizer, self.scheduler, self.recipe.optimiser.grad_clip)
                row = {"step": step, "prompt": prompt_type, **out}
                history.append(row)
                log.write(json.dumps(row) + "\n")
                for k in _LOGGED:
                    smooth[k] = out[k] if k not in smooth else 0.98 * smooth[k] + 0.02 * out[k]
                postfix = {k[:5]: f"{v:.3f}" for k, v in smooth.items() if v} | {"lr": f"{out['lr']:.1e}"}
                bar.set_postfix(postfix, refresh=False)
                bar.update(1)
                if (step + 1) % run.save_every == 0 and step + 1 < stop:
                    log.flush()
                    self.save(step + 1, history)
        bar.close()
        self.save(stop, history)
        return run.out


def train_stage(recipe: Recipe, name: str, run: StageRun) -> Path:
    """Train stage `name` (one of TRAINING_STAGES: "base", "final", "final2", ...) of `recipe` into run.out,
    resuming a checkpoint of the same stage; returns the checkpoint path."""
    if name not in TRAINING_STAGES:
        raise ValueError(f"stage: expected one of {', '.join(TRAINING_STAGES)}, got {name!r}")
    torch.set_num_threads(run.threads)
    return _Run(recipe, name, run).train()
