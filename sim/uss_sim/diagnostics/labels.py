"""`uss-sim-diagnose labels`: how much of the teacher's forward speed a perfect reading of the state explains.

    uss-sim-data --out DATA --split dt --episodes 40
    uss-sim-diagnose labels --data DATA

The velocity rule sets the forward speed from the first waypoint's forward offset, so a plan that follows that
label at a slope of 0.5 keeps up with half of the teacher's speed. How far can any model follow it? Over the
recorded episodes (uss-sim-data's format) the label is predicted from privileged readings of the state by
k-nearest-neighbour regression (each reading standardised), fit on four episodes in five and measured on the
fifth (by episode, so no frame of a measured episode is fit), and the report gives the correlation and slope
(prediction on label) per reading:

- **position now**: the target's robot-frame (x, y) in the current frame, what one frame shows at best;
- **position and its motion in the frames**: with the change of that position over the memory (MEMORY frames
  before the current one), each frame's in the robot frame of its own time: what the memory's frames show of
  the target's motion at best, its walking mixed with the robot's own motion;
- **position and its motion over the ground**: with the target's own velocity over the same frames (its
  past positions in the current robot frame), which needs the robot's own motion since then;
- **position and the robot's velocity**: the continuation of the robot's own motion (what a previous-
  command input gives, and why such an input becomes a copycat closed loop).

Each reading is four numbers at most, so that the regression sees them densely enough to be fair to each.
A model whose inputs are the frames cannot beat the row of what they show, except by reading the scene's own
motion; its plan's figures come from `uss-sim-diagnose perception` (the forward offset row).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ..agreement import correlation_and_slope
from ..dataset import load_episode
from ..geometry import world_to_robot_xy
from .reporting import add_report_parser, measure_and_report

# Its line in uss-sim-diagnose --help.
SUMMARY = "how much of the teacher's forward speed a perfect reading of the state would explain"
NAME = "labels"
NEIGHBOURS = 25  # k of the regression: smooth enough for ~10k frames, local enough for the label's kinks
HELD_OUT_EVERY = 5  # every fifth episode (by file order) is measured, the others are fit
POSE_FIELDS = ("robot_pose", "target_pose", "waypoints")  # all the diagnostic reads of an episode
READINGS = {
    "position now": "position",
    "position and its motion in the frames": "motion_in_frames",
    "position and its motion over the ground": "motion_over_ground",
    "position and the robot's velocity": "position_ego",
}


def episode_readings(ep: dict, memory: int) -> dict[str, np.ndarray]:
    """Per frame t >= memory (>= 1) of one episode: each reading's features [n, d] and the label [n, 1] (metres)."""
    robot, target = ep["robot_pose"].astype(np.float64), ep["target_pose"][:, :2].astype(np.float64)
    span = memory * float(ep["meta"]["control_dt_s"])  # seconds over which the motions are taken
    now = np.arange(memory, len(robot))
    then = now - memory
    position = world_to_robot_xy(robot[now], target[now])
    in_frames = (position - world_to_robot_xy(robot[then], target[then])) / span
    over_ground = (position - world_to_robot_xy(robot[now], target[then])) / span
    ego = -world_to_robot_xy(robot[now], robot[then, :2]) / span  # where the robot was, seen from now
    return {
        "position": position,
        "motion_in_frames": np.concatenate([position, in_frames], -1),
        "motion_over_ground": np.concatenate([position, over_ground], -1),
        "position_ego": np.concatenate([position, ego], -1),
        "label": ep["waypoints"][now, 0, :1].astype(np.float64),
    }


def knn_predict(fit_x: np.ndarray, fit_y: np.ndarray, query: np.ndarray, k: int = NEIGHBOURS) -> np.ndarray:
    """Mean label of the k nearest fit rows (Euclidean, features standardised on the fit rows) per query row."""
    mean, std = fit_x.mean(0), fit_x.std(0) + 1e-9
    fit_x, query = (fit_x - mean) / std, (query - mean) / std
    k = min(k, len(fit_x))
    out = np.empty(len(query))
    for start in range(0, len(query), 256):  # chunks keep the distance matrix to 256 x n
        d = ((query[start : start + 256, None, :] - fit_x[None]) ** 2).sum(-1)
        nearest = np.argpartition(d, k - 1, axis=1)[:, :k]
        out[start : start + 256] = fit_y[nearest].mean(1)
    return out


def measure(data: Path, memory: int) -> dict:
    files = sorted(Path(data).glob("*.npz"))
    if len(files) < HELD_OUT_EVERY:
        raise ValueError(f"{data}: {len(files)} episodes, need at least {HELD_OUT_EVERY} (one in five is measured)")
    fit: dict[str, list[np.ndarray]] = {}
    held: dict[str, list[np.ndarray]] = {}
    for i, path in enumerate(files):
        episode = load_episode(path, POSE_FIELDS)
        if len(episode["robot_pose"]) <= memory:
            continue  # too short to show a motion over the memory
        side = held if i % HELD_OUT_EVERY == 0 else fit
        for key, value in episode_readings(episode, memory).items():
            side.setdefault(key, []).append(value)
    if not fit or not held:
        raise ValueError(f"{data}: no episode longer than {memory} frames to {'fit' if not fit else 'measure'}")
    fit_y, held_y = np.concatenate(fit["label"])[:, 0], np.concatenate(held["label"])[:, 0]
    rows = {}
    for name, key in READINGS.items():
        prediction = knn_predict(np.concatenate(fit[key]), fit_y, np.concatenate(held[key]))
        corr, slope = correlation_and_slope(prediction, held_y)
        rows[name] = {"correlation": corr, "slope": slope}
    return {
        "data": str(data),
        "episodes": len(files),
        "frames_fit": len(fit_y),
        "frames_measured": len(held_y),
        "memory_frames": memory,
        "label": "first waypoint's forward offset (m)",
        "readings": rows,
    }


def markdown(report: dict) -> str:
    lines = [
        f"The teacher's first-waypoint forward offset predicted from a perfect reading of the state "
        f"({report['episodes']} episodes; fit on {report['frames_fit']} frames, measured on "
        f"{report['frames_measured']} of other episodes; memory of {report['memory_frames']} frames):",
        "",
        "| reading | correlation | slope |",
        "| --- | --- | --- |",
    ]
    for name, row in report["readings"].items():
        corr, slope = (f"{row[k]:.2f}" if row[k] is not None else "—" for k in ("correlation", "slope"))
        lines.append(f"| {name} | {corr} | {slope} |")
    return "\n".join(lines)


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = add_report_parser(subparsers, NAME, SUMMARY, __doc__)
    p.add_argument("--data", type=Path, required=True, help="a uss-sim-data folder (teacher-driven episodes)")
    p.add_argument("--memory", type=int, default=4, help="frames before the current one (the tiny config's 4)")
    p.set_defaults(run=run)
    return p


def run(args: argparse.Namespace) -> int:
    if args.memory < 1:
        print(
            f"uss-sim-diagnose labels: error: --memory: expected >= 1 (a motion needs two frames), got {args.memory}",
            file=sys.stderr,
        )
        return 2
    return measure_and_report(NAME, lambda: measure(args.data, args.memory), markdown, args.out)
