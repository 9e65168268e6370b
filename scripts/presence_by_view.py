"""Does a trained model see the target, and aim its plan at it, in each camera? Read off a checkpoint in PyTorch.

    python scripts/presence_by_view.py --checkpoint CKPT.pt --data DIR [--per-episode 12] [--prompt box]

On windows drawn from DIR's episodes (uss-sim-data or uss-dagger; 4 memory frames before the frame read), split by
where the target is at that frame (in the front camera, or only in a side camera), this prints the mean presence
probability of each view, the share of frames where no view passes 0.5 (there the server falls back to the
previous plan), and how the bearing of the plan's last waypoint (it sets the yaw rate) follows the label's.
docs/ARCHITECTURE.md, "History dropout, and the target in a side camera", quotes it.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch
from uss_export.checkpoints import load_training_checkpoint
from uss_export.data import EpisodeStore, WindowSampler, collate
from uss_export.model import USS
from uss_export.training import window_loss

from uss_serve.model_config import PROMPT_TYPES

CONTEXT = 4  # memory frames before the frame read (the trained tiny model's memory)


def read_frames(model: USS, sampler: WindowSampler, picks: list[tuple[int, int]], prompt: str) -> np.ndarray:
    """Per (episode, frame): [bearing of the plan's last waypoint, the label's, presence per view...]."""
    plans, presences = [], []
    hook = model.waypoint_head.register_forward_hook(lambda _m, _i, out: plans.append(out.detach()))
    sparse_state = model.sparse_state

    def keep_presence(*args, **kwargs):
        out = sparse_state(*args, **kwargs)
        presences.append(out[1].detach())
        return out

    model.sparse_state = keep_presence  # the instance attribute shadows the method for this read only
    rows = []
    try:
        with torch.no_grad():
            for episode, frame in picks:
                batch = collate([sampler.window(episode, frame, prompt)], prompt)
                plans.clear(), presences.clear()
                window_loss(model, batch)
                plan, label = plans[-1][0, -1], batch.waypoints[0, -1, -1]  # last waypoint [2]
                rows.append(
                    [
                        float(torch.atan2(plan[1], plan[0])),
                        float(torch.atan2(label[1], label[0])),
                        *torch.sigmoid(presences[-1][0]).tolist(),
                    ]
                )
    finally:
        hook.remove()
        del model.sparse_state
    return np.array(rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True, type=Path, help="uss-train checkpoint (.pt)")
    p.add_argument("--data", required=True, type=Path, help="a uss-sim-data or uss-dagger folder")
    p.add_argument("--per-episode", type=int, default=12, help="frames drawn per episode")
    p.add_argument("--prompt", default="box", choices=PROMPT_TYPES)
    p.add_argument("--seed", type=int, default=0, help="which frames are drawn")
    args = p.parse_args()

    ckpt = load_training_checkpoint(args.checkpoint)
    model = USS(ckpt.config)
    model.load_state_dict(ckpt.model_state)
    model.eval()
    with tempfile.TemporaryDirectory() as cache:  # uncompressed frames, only for this read
        store = EpisodeStore([args.data], cache, None)
        sampler = WindowSampler(store, ckpt.config, loss_steps=1, batch_size=1, context_frames=CONTEXT)
        rng = np.random.default_rng(args.seed)
        picks, seen = [], []
        for episode, record in enumerate(store.records):
            visible = np.asarray(store.episode(episode)["visibility"]).astype(bool)  # [T, views], 0 = front
            frames = np.arange(CONTEXT + 1, record.steps)
            for frame in rng.choice(frames, size=min(args.per_episode, len(frames)), replace=False):
                if visible[frame].any():
                    picks.append((episode, int(frame)))
                    seen.append("front" if visible[frame, 0] else "side only")
        rows = read_frames(model, sampler, picks, args.prompt)
    seen = np.array(seen)
    print(f"{args.checkpoint} on {args.data} ({args.prompt} prompts): presence per view (front, left, right)")
    for name in ("front", "side only"):
        r = rows[seen == name]
        if len(r) < 2:
            continue
        corr = np.corrcoef(r[:, 0], r[:, 1])[0, 1] if r[:, 0].std() > 0 and r[:, 1].std() > 0 else float("nan")
        presence = ", ".join(f"{x:.2f}" for x in r[:, 2:].mean(0))
        print(
            f"  target {name:<9}: {len(r):4d} frames, presence ({presence}), no view > 0.5 on "
            f"{(r[:, 2:].max(1) <= 0.5).mean():.0%}, last bearing corr. {corr:.2f}, mean |bearing| "
            f"{np.abs(r[:, 0]).mean():.2f} / label {np.abs(r[:, 1]).mean():.2f} rad"
        )


if __name__ == "__main__":
    main()
