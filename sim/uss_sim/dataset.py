"""Teacher-labelled training episodes: one compressed .npz per episode (format in sim/README.md).

The robot is driven by the teacher's own command, optionally perturbed by Gaussian noise so that the data
also covers states a learned policy drifts into (the labels are always the teacher's plan for the state the
robot is actually in, as in the paper's DAgger round). Each observation step t stores the frames the robot
saw, the teacher's M waypoints (robot frame at t) and per-view visibility, and the command executed.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np

from uss_serve.model_config import NUM_WAYPOINTS, WAYPOINT_DT
from uss_serve.velocity import plan_to_velocity

from .episodes import MAX_STEPS
from .sim_robot import CONTROL_DT, SimRobot
from .teacher import Teacher

FORMAT_VERSION = 2  # 2: every view's person segmentation ("people")
NOISE_SCALE = np.array([0.25, 0.15, 0.3])  # (m/s, m/s, rad/s) of command noise at noise = 1


def record_episode(
    robot: SimRobot,
    seed: int,
    split: str,
    noise: float = 0.0,
    teacher: Teacher | None = None,
    drive: Callable[[np.ndarray], np.ndarray] | None = None,
    start: Callable[[], None] | None = None,
) -> dict:
    """Run one teacher-labelled episode and return its arrays (see sim/README.md for every field).

    By default the teacher's own command (plus `noise`) drives. `drive(teacher_command) -> command` lets
    another policy drive instead (the DAgger round); it is called once per step after the observation is
    recorded. `start()` runs right after the robot is reset (e.g. to open a policy's session).
    """
    if not noise >= 0:
        raise ValueError(f"noise must be >= 0 (a multiple of {NOISE_SCALE.tolist()} m/s, m/s, rad/s), got {noise!r}")
    teacher = teacher or Teacher(limits=robot.limits)
    rng = np.random.default_rng([int(seed), 0xDA7A])
    robot.reset(seed, split)
    if start is not None:
        start()
    frames, people, wps, vis, cmds, tcmds, rposes, tposes, pixels = [], [], [], [], [], [], [], [], []
    while not robot.done:
        plan = teacher.plan(robot.world)  # the label for the state the robot is actually in
        tcmd = plan_to_velocity(plan.waypoints, teacher.waypoint_dt, teacher.limits)
        frames.append(robot.frames().copy())
        people.append(robot.segmentation() + 1)  # 0 no person, 1 the target, k + 1 person k
        wps.append(plan.waypoints)
        vis.append(plan.visibility)
        rposes.append(robot.world.robot_pose.copy())
        tposes.append(robot.world.target_pose())
        pixels.append(robot.target_pixels)
        tcmds.append(tcmd)
        if drive is not None:
            cmd = drive(tcmd)
        else:
            cmd = tcmd + (rng.normal(0.0, 1.0, 3) * NOISE_SCALE * noise if noise > 0 else 0.0)
        robot.apply(*cmd)
        cmds.append(robot.last_command.copy())  # after the base's clamping
    result = robot.result()
    p = robot.prompts
    spec = robot.spec
    meta = {
        "format_version": FORMAT_VERSION,
        "seed": int(seed),
        "split": split,
        "scene": {
            "seed": spec.scene.seed,
            "kind": spec.scene.kind,
            "width_m": spec.scene.width,
            "depth_m": spec.scene.depth,
        },
        "instruction": spec.instruction,
        "people": [asdict(q.appearance) for q in spec.people],
        "twin": spec.twin,
        "outcome": asdict(result),
        "views": robot.views,
        "image_size": robot.rig.image_size,
        "hfov_rad": robot.rig.hfov,
        "control_dt_s": CONTROL_DT,
        "waypoint_dt_s": WAYPOINT_DT,
        "num_waypoints": NUM_WAYPOINTS,
        "noise": float(noise),
        "max_steps": robot.max_steps,
    }
    return {
        "frames": np.stack(frames).astype(np.uint8),  # [t, v, h, w, 3]
        "people": np.stack(people).astype(np.uint8),  # [t, v, h, w] person index + 1 per pixel, 0 = none
        "waypoints": np.stack(wps).astype(np.float32),  # [t, m, 2]
        "visibility": np.stack(vis).astype(bool),  # [t, v]
        "commands": np.stack(cmds).astype(np.float32),  # [t, 3]
        "teacher_commands": np.stack(tcmds).astype(np.float32),  # [t, 3]
        "robot_pose": np.stack(rposes).astype(np.float32),  # [t, 3]
        "target_pose": np.stack(tposes).astype(np.float32),  # [t, 3]
        "target_pixels": np.asarray(pixels, dtype=np.int32),  # [t]
        "intrinsics": robot.intrinsics.astype(np.float32),  # [v, 4]
        "poses": robot.poses.astype(np.float32),  # [v, 7]
        "prompt_view": np.int64(p.view),
        "prompt_text": np.str_(p.text),
        "prompt_box": p.box.astype(np.float32),  # [4]
        "prompt_point": p.point.astype(np.float32),  # [2]
        "prompt_mask": p.mask.astype(bool),  # [h, w]
        "meta": np.str_(json.dumps(meta)),
    }


def write_episode(path: str | Path, episode: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **episode)
    return path


def load_episode(path: str | Path, fields: tuple[str, ...] | None = None) -> dict:
    """Read an episode written by `write_episode` (no pickle: every field is a plain array or string); only
    `fields` (and its meta) when given, which skips decompressing the frames of a pose-only reader."""
    with np.load(path, allow_pickle=False) as data:
        names = data.files if fields is None else [*fields, "meta"]
        missing = sorted(set(names) - set(data.files))
        if missing:
            raise ValueError(f"{path}: no field {', '.join(missing)} (an episode of uss-sim-data has them)")
        out = {k: data[k] for k in names}
    if "prompt_text" in out:
        out["prompt_text"] = str(out["prompt_text"])
    out["meta"] = json.loads(str(out["meta"]))
    if out["meta"].get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format_version {out['meta'].get('format_version')} is not {FORMAT_VERSION}")
    return out


def episode_path(out_dir: str | Path, split: str, seed: int) -> Path:
    return Path(out_dir) / f"{split}_{seed:06d}.npz"


def generate(
    out_dir: str | Path,
    split: str,
    seeds: list[int],
    views: int = 3,
    image_size: int = 128,
    max_steps: int = MAX_STEPS,
    noise: float = 0.0,
) -> list[Path]:
    """Write the episodes of `seeds` (one process; `dataset_cli` spreads seeds over workers)."""
    robot = SimRobot(views=views, image_size=image_size, max_steps=max_steps, segment_views=True)
    paths = []
    try:
        for seed in seeds:
            paths.append(write_episode(episode_path(out_dir, split, seed), record_episode(robot, seed, split, noise)))
    finally:
        robot.close()
    return paths
