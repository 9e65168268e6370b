"""`uss-train`: supervised imitation of the simulator's teacher (paper appendix B), resumable and deterministic.

    uss-train --config tiny --data /work/runs/data --out /work/runs/main/uss.pt --steps 2000
    uss-train --config tiny --data /work/runs/data --out /work/runs/main/uss.pt --resume   # continue a run
    uss-train --init main/uss.pt --data data --data dagger --out dagger/uss.pt --steps 600   # DAgger retrain

One model for all four prompt types: step s trains a window with prompt type prompts[s % 4], so every type
sees the same data and the same number of updates. Loss: L_wp + lambda_pres L_pres + lambda_wm L_wm with the
EMA target (`training.window_loss`); AdamW with the backbone multiplier, cosine schedule with warm-up,
gradient clipping (`training.train_step`). Written beside CKPT: CKPT.history.jsonl (one line per step) and
CKPT.curves.png (every loss term). Same data, seed and arguments -> the same weights, resumed or not.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import json
import math
import os
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

from uss_serve.model_config import PROMPT_TYPES, USSConfig, VisionConfig, get_config

from .checkpoints import TrainingCheckpoint, load_training_checkpoint, save_training_checkpoint
from .curves import plot_curves
from .data import EpisodeStore, WindowSampler, drop_commands
from .feature_cache import EncoderFeatureCache
from .model import USS
from .training import apply_freezing, build_optimizer, cosine_schedule, train_step, window_loss

# Arguments that fix the run: a resumed run must repeat them, or its schedule and data would silently change.
_PROBE_SEED = 0x9B0BE  # fixed probe windows, the same for every run and seed
_RECIPE_KEYS = (
    "seed",
    "steps",
    "loss_steps",
    "context_frames",
    "batch_size",
    "warmup",
    "prompts",
    "splits",
    "data",
    "data_weights",
    "command_dropout",
)
_RECIPE_DEFAULTS = {"command_dropout": 0.0}  # what a checkpoint saved before the key existed was trained with


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uss-train", description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--config", default="tiny", help="model config name (uss_serve.model_config.CONFIGS)")
    p.add_argument(
        "--data",
        action="append",
        required=True,
        type=Path,
        help="uss-sim-data folder (repeat for several, e.g. the DAgger round's)",
    )
    p.add_argument(
        "--data-weight",
        action="append",
        type=float,
        default=None,
        help="share of the draws per --data folder, in order (default: every window equally likely)",
    )
    p.add_argument("--out", required=True, type=Path, help="checkpoint to write, e.g. runs/main/uss.pt")
    p.add_argument(
        "--epochs",
        type=float,
        default=None,
        help="passes over the data, one pass = each frame a loss step once on average "
        "(default: the config's epochs; --steps overrides)",
    )
    p.add_argument("--steps", type=int, default=None, help="optimiser steps in all (overrides --epochs)")
    p.add_argument("--seed", type=int, default=0, help="weights, window draws; the run is a function of it")
    p.add_argument("--splits", default=None, help="comma list of splits to train on (default: all found)")
    p.add_argument("--prompts", default=",".join(PROMPT_TYPES), help="prompt types, cycled one per step")
    p.add_argument("--loss-steps", type=int, default=4, help="loss steps per window (after the context frames)")
    p.add_argument(
        "--context-frames",
        type=int,
        default=None,
        help="memory-filling frames before a window's loss steps (default: memory_length, a full bank)",
    )
    p.add_argument("--batch-size", type=int, default=1, help="windows per step (paper: 1 per GPU)")
    p.add_argument("--warmup", type=int, default=None, help="linear warm-up steps (default: 3%% of steps)")
    p.add_argument("--lr", type=float, default=None, help="planner learning rate (default: the config's, 5e-5)")
    p.add_argument(
        "--backbone-lr-mult",
        type=float,
        default=None,
        help="learning-rate factor of the PE towers (default: the config's, 0.1)",
    )
    p.add_argument(
        "--trainable-blocks",
        type=int,
        default=None,
        help="image-encoder blocks trained, counted from the last (default: the config's); with --init it "
        "unfreezes (or freezes) blocks of the initial model's encoder",
    )
    p.add_argument("--memory-length", type=int, default=None, help="memory-bank frames (ablation: 0)")
    p.add_argument("--no-world-model", action="store_true", help="ablation: train without L_wm and the EMA target")
    p.add_argument(
        "--lambda-wm",
        type=float,
        default=None,
        help="weight of L_wm (default: the config's, the paper's 0.2); 0 with --init fine-tunes a model "
        "that has a world model without its loss (the ablation of a later training stage)",
    )
    p.add_argument(
        "--control-waypoint-weight",
        type=float,
        default=None,
        help="L_wp weight of the first and last waypoint, the two the velocity rule reads, against 1 for "
        "the others (mean-normalised; default: the config's, 1 = the paper's uniform L_wp); "
        "allowed with --init",
    )
    p.add_argument(
        "--planner-init",
        choices=("trunc_normal", "xavier"),
        default=None,
        help="planner Linear init (default: the config's)",
    )
    p.add_argument(
        "--petr-on-tokens",
        action="store_true",
        help="add the PETR code to the fused tokens (keys and values), not to the keys only",
    )
    p.add_argument(
        "--command-input",
        action="store_true",
        help="the waypoint decoder also reads the previous velocity command, not the paper's "
        "(docs/ARCHITECTURE.md, 'The last command'; the server feeds the command it sent last)",
    )
    p.add_argument(
        "--command-dropout",
        type=float,
        default=0.0,
        help="with a --command-input model: share of training frames whose previous command is zeroed "
        "(history dropout against copying it; 0 = off; allowed with --init; the probe never drops)",
    )
    p.add_argument(
        "--lambda-pres", type=float, default=None, help="weight of L_pres (default: the config's, the paper's 0.05)"
    )
    p.add_argument(
        "--presence-pos-weight",
        type=float,
        default=None,
        help="BCE weight of L_pres's visible views (default 1.0, the paper's; docs/ARCHITECTURE.md, "
        "'The target in a side camera, from the start of training')",
    )
    p.add_argument(
        "--lambda-token",
        type=float,
        default=None,
        help="weight of the auxiliary per-token target loss, not the paper's (default: the config's; "
        "0 = the paper's objective exactly)",
    )
    p.add_argument(
        "--lambda-attn",
        type=float,
        default=None,
        help="weight of the auxiliary loss pointing one view-decoder attention head at the target, not "
        "the paper's (default: the config's; 0 = off)",
    )
    p.add_argument(
        "--lambda-pos",
        type=float,
        default=None,
        help="weight of the auxiliary loss reading the target's robot-frame position off the view states, "
        "not the paper's (default: the config's; 0 = off)",
    )
    p.add_argument(
        "--vision-checkpoint",
        type=Path,
        default=None,
        help="PE-Spatial checkpoint for the image encoder (a released one, or uss-pretrain-vision's)",
    )
    p.add_argument(
        "--init",
        type=Path,
        default=None,
        help="start from this checkpoint's weights and config (fresh optimiser and schedule)",
    )
    p.add_argument("--resume", action="store_true", help="continue --out from its last saved step")
    p.add_argument(
        "--stop-after",
        type=int,
        default=None,
        help="stop (checkpointed) after N steps of this invocation; --resume continues the same schedule",
    )
    p.add_argument("--save-every", type=int, default=200, help="checkpoint every N steps (and at the end)")
    p.add_argument(
        "--probe-windows",
        type=int,
        default=0,
        help="windows of the input-dependence probe run at every checkpoint (0 = off; see probe())",
    )
    p.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="uncompressed frames and, with a frozen encoder, its features (default: DATA/cache)",
    )
    p.add_argument(
        "--no-feature-cache",
        action="store_true",
        help="run the frozen image encoder in every step instead of encoding each episode once into "
        "the cache folder (same losses, about twice the step time; the cache is only used when "
        "the encoder is frozen, --trainable-blocks 0)",
    )
    p.add_argument(
        "--device",
        default="cpu",
        help="where to train: cpu, or cuda / cuda:N on a machine with a GPU (checkpoints load "
        "onto the CPU, so a GPU run resumes, exports and serves on a CPU-only machine; bit-for-bit "
        "determinism for a seed holds on the CPU only)",
    )
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared 2-core box)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def with_trainable_blocks(vision: VisionConfig, blocks: int | None) -> VisionConfig:
    """The image-encoder config with `--trainable-blocks` applied (unchanged when not given)."""
    if blocks is None:
        return vision
    if not 0 <= blocks <= vision.layers:
        raise ValueError(f"--trainable-blocks: expected 0..{vision.layers}, got {blocks}")
    return dataclasses.replace(vision, trainable_blocks=blocks)


def model_config(args: argparse.Namespace) -> USSConfig:
    """The config named by --config with the command line's overrides applied."""
    cfg = get_config(args.config)
    return cfg.replace(vision=with_trainable_blocks(cfg.vision, args.trainable_blocks), **config_changes(args))


# The loss weights the command line may set, in the order they are checked: (config field, whether 0 is allowed);
# each flag is its field's name with dashes (--lambda-pres sets lambda_pres).
_LOSS_WEIGHTS = (
    ("lambda_token", True),
    ("lambda_wm", True),
    ("control_waypoint_weight", False),
    ("lambda_pres", True),
    ("presence_pos_weight", False),
    ("lambda_attn", True),
    ("lambda_pos", True),
)


def config_changes(args: argparse.Namespace) -> dict:
    """The config fields the command line sets (--trainable-blocks aside), checked."""
    changes = {}
    if args.lr is not None:
        changes["lr"] = args.lr
    if args.backbone_lr_mult is not None:
        changes["backbone_lr_mult"] = args.backbone_lr_mult
    if args.memory_length is not None:
        if args.memory_length < 0:
            raise ValueError(f"--memory-length: expected >= 0 frames, got {args.memory_length}")
        changes["memory_length"] = args.memory_length
    if args.no_world_model:
        changes["use_world_model"] = False
    if args.planner_init is not None:
        changes["planner_init"] = args.planner_init
    if args.petr_on_tokens:
        changes["petr_on_tokens"] = True
    if args.command_input:
        changes["command_input"] = True
    for field, zero_allowed in _LOSS_WEIGHTS:
        value = getattr(args, field)
        if value is None:
            continue
        if not (value >= 0 if zero_allowed else value > 0):
            raise ValueError(f"--{field.replace('_', '-')}: expected {'>= 0' if zero_allowed else '> 0'}, got {value}")
        changes[field] = value
    return changes


def side_paths(out: Path) -> tuple[Path, Path]:
    """(history .jsonl, curves .png) written beside the checkpoint; the probe writes CKPT.probe.jsonl."""
    return out.with_suffix(".history.jsonl"), out.with_suffix(".curves.png")


def training_device(name: str) -> torch.device:
    """`--device`, checked: a clear error where the machine has no such device."""
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device: expected cpu, cuda or cuda:N, got {name!r}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"--device {name}: PyTorch sees no CUDA device here (torch.cuda.is_available() is "
                "False); train with --device cpu"
            )
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) visible")
    elif device.type != "cpu":
        raise ValueError(f"--device: expected cpu, cuda or cuda:N, got {name!r}")
    return device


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
                batch = sampler.sample(_PROBE_SEED, k, prompts[k % len(prompts)]).to(device)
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


def read_history(path: Path, upto: int) -> list[dict]:
    """Logged steps < upto (a resumed run drops what was logged after its last checkpoint)."""
    if not path.is_file():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if r["step"] < upto]


def simulator_version() -> str:
    try:
        return f"uss-sim {importlib.metadata.version('uss-sim')}"
    except importlib.metadata.PackageNotFoundError:
        return "uss-sim (version unknown: package not installed)"


def _recipe(
    args: argparse.Namespace, steps: int, warmup: int, prompts: tuple[str, ...], splits: tuple[str, ...] | None
) -> dict:
    return {
        "seed": args.seed,
        "steps": steps,
        "loss_steps": args.loss_steps,
        "context_frames": args.context_frames,
        "batch_size": args.batch_size,
        "warmup": warmup,
        "prompts": list(prompts),
        "splits": None if splits is None else list(splits),
        "data": [str(d.resolve()) for d in args.data],
        "data_weights": args.data_weight,
        "command_dropout": args.command_dropout,
    }


def _parse_list(value: str, allowed: tuple[str, ...] | None, name: str) -> tuple[str, ...]:
    items = tuple(x.strip() for x in value.split(",") if x.strip())
    if not items:
        raise ValueError(f"{name}: expected a comma list, got {value!r}")
    if allowed is not None:
        bad = [x for x in items if x not in allowed]
        if bad:
            raise ValueError(f"{name}: {bad} not among {allowed}")
    return items


def run(args: argparse.Namespace) -> Path:
    """Train as the arguments say; returns the checkpoint path."""
    torch.set_num_threads(args.threads)
    device = training_device(args.device)
    prompts = _parse_list(args.prompts, PROMPT_TYPES, "--prompts")
    splits = _parse_list(args.splits, None, "--splits") if args.splits else None
    config_changes(args)  # checks the flags' values whichever way the run starts (--init does not apply them all)
    if args.resume and args.init:
        raise ValueError("--resume and --init: give one (resume continues --out; init starts a new run)")
    if args.resume and not args.out.is_file():
        raise FileNotFoundError(f"--resume: {args.out} does not exist (start the run without --resume)")
    if not args.resume and args.out.exists():
        raise FileExistsError(f"--out: {args.out} exists; pass --resume to continue it or choose another path")

    resumed = load_training_checkpoint(args.out) if args.resume else None
    init = load_training_checkpoint(args.init) if args.init else None
    if resumed is not None:
        cfg = resumed.config
        # A resumed run keeps its own settings: a flag that would change them is refused, not silently ignored.
        conflicts = {
            f"{k} (saved, given)": (getattr(cfg, k), v) for k, v in config_changes(args).items() if getattr(cfg, k) != v
        }
        if args.trainable_blocks is not None and args.trainable_blocks != cfg.vision.trainable_blocks:
            conflicts["trainable_blocks (saved, given)"] = (cfg.vision.trainable_blocks, args.trainable_blocks)
        if conflicts:
            raise ValueError(f"--resume: the run continues with its own settings; these flags differ: {conflicts}")
    elif init is not None:
        # The architecture is the initial weights'; only the optimisation may change (e.g. a lower lr).
        fixed = {
            "--memory-length": args.memory_length,
            "--no-world-model": args.no_world_model or None,
            "--lambda-token": args.lambda_token,
            "--lambda-pos": args.lambda_pos,
            "--planner-init": args.planner_init,
            "--petr-on-tokens": args.petr_on_tokens or None,
            "--command-input": args.command_input or None,
        }
        given = [k for k, v in fixed.items() if v is not None]
        if given:
            raise ValueError(f"--init: {', '.join(given)} cannot change the architecture of {args.init}")
        optimisation = (
            ("lr", args.lr),
            ("backbone_lr_mult", args.backbone_lr_mult),
            ("lambda_attn", args.lambda_attn),
            ("lambda_wm", args.lambda_wm),
            ("control_waypoint_weight", args.control_waypoint_weight),
            ("lambda_pres", args.lambda_pres),
            ("presence_pos_weight", args.presence_pos_weight),
        )
        cfg = init.config.replace(**{k: v for k, v in optimisation if v is not None})
        # Which encoder blocks train is a freezing choice, not architecture: the weights keep their shapes, so a
        # later stage may unfreeze blocks of the initial model's encoder (the paper fine-tunes its backbone).
        cfg = cfg.replace(vision=with_trainable_blocks(cfg.vision, args.trainable_blocks))
    else:
        cfg = model_config(args)
    if args.command_dropout and not cfg.command_input:
        raise ValueError("--command-dropout: only for a model that reads the previous command (--command-input)")
    if not 0.0 <= args.command_dropout < 1.0:
        raise ValueError(f"--command-dropout: expected 0 <= p < 1, got {args.command_dropout}")

    cache = args.cache or (args.data[0] / "cache")
    store = EpisodeStore(args.data, cache, splits)
    if args.data_weight is not None and len(args.data_weight) != len(args.data):
        raise ValueError(f"--data-weight: expected one per --data ({len(args.data)}), got {len(args.data_weight)}")
    sampler = WindowSampler(
        store,
        cfg,
        args.loss_steps,
        args.batch_size,
        folder_weights=args.data_weight,
        context_frames=args.context_frames,
    )
    epochs = args.epochs if args.epochs is not None else cfg.epochs
    steps = args.steps or max(1, math.ceil(epochs * sampler.windows / args.loss_steps / args.batch_size))
    if steps < 2:
        raise ValueError(f"--steps: expected >= 2, got {steps}")
    warmup = args.warmup if args.warmup is not None else max(1, steps * 3 // 100)
    recipe = _recipe(args, steps, warmup, prompts, splits)
    if resumed is not None:
        saved = {**_RECIPE_DEFAULTS, **resumed.meta.get("recipe", {})}
        differ = {k: (saved.get(k), recipe[k]) for k in _RECIPE_KEYS if saved.get(k) != recipe[k]}
        if differ:
            raise ValueError(f"--resume: arguments differ from the run being resumed (saved, given): {differ}")

    torch.manual_seed(args.seed)
    model = USS(cfg)
    if args.vision_checkpoint is not None:
        if init is not None or resumed is not None:
            raise ValueError("--vision-checkpoint: only for a new run (--init and --resume bring their encoder)")
        report = model.load_pretrained_vision(args.vision_checkpoint)
        tqdm.write(f"uss-train: image encoder from {args.vision_checkpoint} ({report})")
    if init is not None:
        model.load_state_dict(init.model_state, strict=True)
    model.to(device)  # before the optimiser: its state (and a resumed one's) lives where the parameters do
    counts = apply_freezing(model)
    optimizer = build_optimizer(model)
    scheduler = cosine_schedule(optimizer, steps, warmup)
    start = 0
    if resumed is not None:
        model.load_state_dict(resumed.model_state, strict=True)
        optimizer.load_state_dict(resumed.optimizer_state["optimizer"])
        scheduler.load_state_dict(resumed.optimizer_state["scheduler"])
        start = resumed.step
    if cfg.vision.trainable_blocks == 0 and not args.no_feature_cache:
        sampler.features = EncoderFeatureCache(model, store, device)  # needs the final encoder weights: set here

    meta = {
        "trained_on": {"simulator": simulator_version(), "folders": [d.name for d in args.data], **store.summary()},
        "recipe": recipe,
        "objective": {
            "lambda_pres": cfg.lambda_pres,
            "lambda_wm": cfg.lambda_wm if cfg.use_world_model else 0.0,
            "ema_momentum": cfg.ema_momentum,
            "world_model": cfg.use_world_model,
            "memory_length": cfg.memory_length,
            "lambda_token": cfg.lambda_token,
            "lambda_attn": cfg.lambda_attn,
            "lambda_pos": cfg.lambda_pos,
            "control_waypoint_weight": cfg.control_waypoint_weight,
            "presence_pos_weight": cfg.presence_pos_weight,
        },
        "optimiser": {
            "lr": cfg.lr,
            "backbone_lr_mult": cfg.backbone_lr_mult,
            "weight_decay": cfg.weight_decay,
            "grad_clip": cfg.grad_clip,
            "schedule": "cosine",
            "trainable_vision_blocks": cfg.vision.trainable_blocks,
            "parameters": counts,
        },
        "prompt_model": "one model for all prompt types " + ",".join(prompts) + " (one type per step, cycled)",
        "init": args.init.name if args.init else None,
        "vision_checkpoint": args.vision_checkpoint.name if args.vision_checkpoint else None,
    }
    if init is not None:
        meta["init_meta"] = {k: init.meta.get(k) for k in ("trained_on", "recipe", "steps")}
    if resumed is not None:  # keep what later tools added (evaluation figures, DAgger notes)
        meta = {**resumed.meta, **meta}

    history_path, curves_path = side_paths(args.out)
    history = read_history(history_path, start)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    history_path.write_text("".join(json.dumps(h) + "\n" for h in history))
    probe_path = args.out.with_suffix(".probe.jsonl")
    if probe_path.is_file():  # as the history: a resumed run drops what was probed after its checkpoint
        kept = read_history(probe_path, start + 1)
        probe_path.write_text("".join(json.dumps(r) + "\n" for r in kept))

    def save(step: int) -> None:
        meta["steps"] = step
        meta["wall_s"] = meta.get("wall_s", 0.0) + time.perf_counter() - save.since
        save.since = time.perf_counter()
        state = {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict()}
        save_training_checkpoint(
            args.out, TrainingCheckpoint(cfg, model.state_dict(), state, step, {**meta, "device": str(device)})
        )
        if history:
            plot_curves(history, curves_path, title=f"{args.out.name}: {cfg.name}, {step} steps")
        if args.probe_windows:
            row = {"step": step, **probe(model, sampler, args.probe_windows, prompts, device)}
            with probe_path.open("a") as f:
                f.write(json.dumps(row) + "\n")
            tqdm.write(
                f"uss-train: probe at step {step}: " + ", ".join(f"{k} {v:.3f}" for k, v in row.items() if k != "step")
            )

    save.since = time.perf_counter()
    bar = tqdm(total=steps, initial=start, desc="uss-train", unit="step", disable=args.no_progress, mininterval=2)
    smooth: dict[str, float] = {}
    with history_path.open("a") as log:
        stop = steps if args.stop_after is None else min(steps, start + args.stop_after)
        for step in range(start, stop):
            prompt_type = prompts[step % len(prompts)]
            batch = sampler.sample(args.seed, step, prompt_type)
            batch = drop_commands(batch, args.command_dropout, args.seed, step).to(device)
            out = train_step(model, batch, optimizer, scheduler)
            row = {"step": step, "prompt": prompt_type, **out}
            history.append(row)
            log.write(json.dumps(row) + "\n")
            for k in ("total", "waypoint", "presence", "world_model", "token", "attention", "position"):
                smooth[k] = out[k] if k not in smooth else 0.98 * smooth[k] + 0.02 * out[k]
            bar.set_postfix({k[:5]: f"{v:.3f}" for k, v in smooth.items()} | {"lr": f"{out['lr']:.1e}"}, refresh=False)
            bar.update(1)
            if (step + 1) % args.save_every == 0 and step + 1 < stop:
                log.flush()
                save(step + 1)
    bar.close()
    save(stop)
    return args.out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.probe_windows < 0:
        parser.error(f"--probe-windows: expected >= 0, got {args.probe_windows}")
    if args.context_frames is not None and args.context_frames < 0:
        parser.error(f"--context-frames: expected >= 0, got {args.context_frames}")
    for name in ("steps", "loss_steps", "batch_size", "save_every", "threads", "stop_after"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')}: expected >= 1, got {value}")
    try:
        out = run(args)
    except (ValueError, FileNotFoundError, FileExistsError, KeyError) as exc:
        print(f"uss-train: error: {exc}", file=sys.stderr)
        return 2
    history, curves = side_paths(out)
    print(f"uss-train: wrote {out}, {history.name}, {curves.name}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(main())
