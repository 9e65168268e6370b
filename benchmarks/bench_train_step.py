"""A uss-train step with the frozen encoder run in the step (images) against cached encoder features.

    python benchmarks/bench_train_step.py --data DATA_DIR [--checkpoint uss.pt] [--steps 6] [--threads 2]

Both modes run the same windows (the default recipe's: 6 windows of 4 context + 4 loss frames, box prompts)
through `train_step` on the same model; the cache is filled first and its one-off cost reported per episode.
Without --checkpoint the model is the tiny config with the default recipe's switches (random weights: the
cost does not depend on them). Prints seconds per step for each mode and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from uss_export.checkpoints import load_training_checkpoint
from uss_export.data import EpisodeStore, WindowSampler
from uss_export.feature_cache import EncoderFeatureCache
from uss_export.model import USS
from uss_export.optimisation import apply_freezing, build_optimizer, train_step
from uss_export.recipe import DEFAULT_RECIPE, get_recipe

from uss_serve.model_config import get_config


def recipe_model(checkpoint: Path | None) -> tuple[USS, float]:
    """The model a training stage of the default recipe steps (from a checkpoint, or freshly initialised), with
    its encoder frozen as the recipe freezes it; and the recipe's planner learning rate."""
    recipe = get_recipe(DEFAULT_RECIPE)
    if checkpoint is not None:
        ckpt = load_training_checkpoint(checkpoint)
        model = USS(ckpt.config, ckpt.objective)
        model.load_state_dict(ckpt.model_state)
    else:
        torch.manual_seed(0)
        model = USS(get_config(recipe.model), recipe.objective, recipe.optimiser.planner_init)
    apply_freezing(model, recipe.optimiser.trainable_vision_blocks)
    if any(p.requires_grad for p in model.vision.parameters()):
        raise SystemExit("bench_train_step: the checkpoint trains its encoder; the cache applies to a frozen one")
    return model, recipe.base.lr


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="a uss-sim-data folder")
    p.add_argument("--checkpoint", type=Path, default=None, help="a uss-train checkpoint with a frozen encoder")
    p.add_argument("--steps", type=int, default=6, help="timed steps per mode")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    model, lr = recipe_model(args.checkpoint)
    optimizer = build_optimizer(model, lr, get_recipe(DEFAULT_RECIPE).optimiser)
    with tempfile.TemporaryDirectory() as cache_dir:
        store = EpisodeStore([args.data], Path(cache_dir))
        sampler = WindowSampler(store, model.cfg, loss_steps=4, batch_size=6, context_frames=4)
        cache = EncoderFeatureCache(model, store)
        batches = range(args.steps)
        start = time.perf_counter()
        for step in batches:  # fill the cache for exactly these windows (and their frame cache)
            sampler.features = cache
            sampler.sample(0, step, "box")
            sampler.features = None
            sampler.sample(0, step, "box")
        per_episode = (time.perf_counter() - start) / max(cache.encoded, 1)
        times: dict[str, list[float]] = {"images": [], "features": []}
        for _ in range(2):  # interleaved, so drift of a shared machine hits both modes alike
            for mode in times:
                sampler.features = cache if mode == "features" else None
                for step in batches:
                    t0 = time.perf_counter()
                    train_step(model, sampler.sample(0, step, "box"), optimizer)
                    times[mode].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"episodes encoded: {cache.encoded}, {per_episode:.1f} s each (one-off, includes the frame cache)")
    for mode, value in med.items():
        print(
            f"step with {mode:8s}: median {value:.2f} s over {len(times[mode])} steps "
            f"(min {min(times[mode]):.2f}, max {max(times[mode]):.2f})"
        )
    print(f"cached features: {med['images'] / med['features']:.2f}x faster per step")


if __name__ == "__main__":
    main()
