"""How much of the teacher's waypoint labels each kind of input explains: a quadratic least-squares fit per input
set, trained on 4 of every 5 episodes and scored (L1, metres, over all waypoints) on the fifth.

    python scripts/label_predictability.py --data DATA_DIR [--data MORE ...]

The input sets are what a planner could know at a frame: the target's position in the robot frame (what one
image shows), the same over the last frames (each in its own frame, as the memory holds them), and the velocity
command executed before the frame (what `command_input` feeds). The best constant plan (the labels' median) is
the floor. docs/ARCHITECTURE.md, "The last command", quotes this on the default recipe's data.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from uss_export.data import world_to_robot_xy


def episode_inputs(path: Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """({input set: [T, k]}, flattened waypoint labels [T, 2m]) of one uss-sim-data episode."""
    with np.load(path, allow_pickle=False) as z:
        robot, target = z["robot_pose"].astype(np.float64), z["target_pose"].astype(np.float64)
        labels, commands = z["waypoints"].reshape(len(robot), -1).astype(np.float64), z["commands"].astype(np.float64)
    t = len(robot)
    own = world_to_robot_xy(robot, target[:, None, :2])[:, 0]  # [T, 2] the target in each frame's robot frame
    past = [own[np.maximum(np.arange(t) - lag, 0)] for lag in (1, 2, 3)]
    last = np.concatenate([np.zeros((1, 3)), commands[:-1]])  # executed before each frame (zeros at frame 0)
    inputs = {
        "target position (this frame)": own,
        "target position (this and the 3 frames before)": np.concatenate([own, *past], 1),
        "last command": last,
        "target position + last command": np.concatenate([own, last], 1),
    }
    return inputs, labels


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, action="append", required=True, help="uss-sim-data folder (repeatable)")
    args = p.parse_args()
    files = sorted(f for d in args.data for f in d.glob("*.npz"))
    if not files:
        raise SystemExit(f"no episodes (*.npz) in {', '.join(map(str, args.data))}")
    per_episode = [episode_inputs(f) for f in files]
    held_out = np.concatenate([np.full(len(y), i % 5 == 0) for i, (_, y) in enumerate(per_episode)])
    labels = np.concatenate([y for _, y in per_episode])
    fit, test = ~held_out, held_out
    median = np.median(labels[fit], axis=0)
    print(f"{len(files)} episodes, {len(labels)} frames ({int(test.sum())} held out); L1 metres on the held-out:")
    print(f"  {'best constant plan (median)':48s} {np.abs(labels[test] - median).mean():.3f}")
    for name in per_episode[0][0]:
        x = np.concatenate([inputs[name] for inputs, _ in per_episode])
        design = np.concatenate([x, x**2, np.ones((len(x), 1))], axis=1)
        weights = np.linalg.lstsq(design[fit], labels[fit], rcond=None)[0]
        print(f"  {name:48s} {np.abs(labels[test] - design[test] @ weights).mean():.3f}")


if __name__ == "__main__":
    main()
