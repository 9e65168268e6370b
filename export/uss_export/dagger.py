"""The DAgger round (paper appendix B): roll the trained policy out in the simulator, relabel every visited
state with the teacher, and write the episodes in `uss-sim-data`'s format for retraining.

    uss-serve --model runs/main/uss.onnx --port 8011 &
    uss-dagger --server ws://127.0.0.1:8011 --out runs/dagger --split dt --episodes 40 --seed 500000

`uss-train` runs its recipe's rounds this way (the `dagger` and `dagger2` stages) and trains the next stage on
the teacher's episodes and the rollouts.

The policy drives (through a running uss-serve, so the states are exactly those the shipped model reaches,
fallback and velocity limits included); with --beta a step executes the teacher's command instead with that
probability (classic DAgger mixing; the paper's round is beta = 0). Labels are always the teacher's plan for
the state the robot is in. Episode i uses prompt type prompts[i % len(prompts)], recorded in its meta.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def rollout_episode(robot, policy, seed: int, split: str, prompt: str, beta: float = 0.0, teacher=None) -> dict:
    """One episode driven by `policy` (a uss_sim policy) and labelled by the teacher, as uss-sim-data arrays.

    robot: uss_sim.SimRobot; returns the keys of uss_sim.dataset.record_episode (which records it), with
    meta["dagger"] saying which policy drove, with which prompt, and how many steps the teacher drove instead
    (beta mixing).
    """
    from uss_sim.dataset import record_episode

    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta: expected a probability in [0, 1], got {beta!r}")
    rng = np.random.default_rng([int(seed), 0xDA66])
    teacher_steps = 0

    def drive(teacher_command: np.ndarray) -> np.ndarray:
        nonlocal teacher_steps
        action = policy.act(robot)  # every step, so a server session's memory sees every frame
        if beta > 0 and rng.random() < beta:
            teacher_steps += 1
            return teacher_command
        return np.asarray(action.command)

    try:
        episode = record_episode(
            robot, seed, split, teacher=teacher, drive=drive, start=lambda: policy.start(robot, prompt)
        )
    finally:
        policy.close()
    meta = json.loads(str(episode["meta"]))
    meta["dagger"] = {"policy": policy.name, "prompt": prompt, "beta": beta, "teacher_steps": teacher_steps}
    episode["meta"] = np.str_(json.dumps(meta))
    return episode


def collect(
    robot,
    policy,
    out: Path,
    split: str,
    seeds: list[int],
    prompts: tuple[str, ...],
    beta: float = 0.0,
    progress: bool = True,
) -> Path:
    """Roll out `seeds`, write one .npz each and the split's index (uss-sim-data's layout); returns the index."""
    from tqdm import tqdm
    from uss_sim.dataset import FORMAT_VERSION, episode_path, write_episode

    out.mkdir(parents=True, exist_ok=True)
    rows = []
    outcomes: dict[str, int] = {}
    bar = tqdm(list(enumerate(seeds)), desc=f"uss-dagger {split}", unit="ep", disable=not progress)
    for i, seed in bar:
        prompt = prompts[i % len(prompts)]
        ep = rollout_episode(robot, policy, seed, split, prompt, beta)
        path = write_episode(episode_path(out, split, seed), ep)
        outcome = json.loads(str(ep["meta"]))["outcome"]["outcome"]
        outcomes[outcome] = outcomes.get(outcome, 0) + 1
        rows.append(
            {"seed": seed, "file": path.name, "steps": int(ep["frames"].shape[0]), "outcome": outcome, "prompt": prompt}
        )
        bar.set_postfix(outcomes)
    index = {
        "format_version": FORMAT_VERSION,
        "split": split,
        "views": robot.views,
        "image_size": robot.rig.image_size,
        "max_steps": robot.max_steps,
        "noise": 0.0,
        "out": str(out),
        "dagger": {"policy": policy.name, "prompts": list(prompts), "beta": beta, "outcomes": outcomes},
        "episodes": rows,
    }
    index_path = out / f"index_{split}.json"
    index_path.write_text(json.dumps(index, indent=1))
    return index_path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="uss-dagger",
        description=__doc__.split("\n\n")[0].replace("\n", " "),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--server", default=None, help="uss-serve WebSocket address of the policy to roll out")
    p.add_argument(
        "--policy",
        choices=("server", "teacher", "still"),
        default="server",
        help="who drives (teacher/still: for checks without a server)",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (a uss-sim-data style dataset)")
    p.add_argument("--split", choices=("stt", "dt", "at"), default="dt")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=500000, help="episode i uses seed SEED + i (keep off train/eval)")
    p.add_argument("--prompts", default="text,point,box,mask", help="prompt types, cycled one per episode")
    p.add_argument("--beta", type=float, default=0.0, help="probability a step executes the teacher's command")
    p.add_argument("--image-size", type=int, default=128, help="render size (the model's input), pixels")
    p.add_argument("--max-steps", type=int, default=300, help="episode cap, 0.1 s steps")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for a server reply")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.seed < 0:
        p.error(f"--episodes must be >= 1 and --seed >= 0, got {args.episodes} and {args.seed}")
    if not 0.0 <= args.beta <= 1.0:
        p.error(f"--beta: expected a probability in [0, 1], got {args.beta}")
    prompts = tuple(x.strip() for x in args.prompts.split(",") if x.strip())
    bad = [x for x in prompts if x not in ("text", "point", "box", "mask")]
    if not prompts or bad:
        p.error(f"--prompts: expected a comma list of text, point, box, mask; got {args.prompts!r}")
    if args.policy == "server" and not args.server:
        p.error("--policy server needs --server ws://HOST:PORT")

    from uss_sim.policies import make_policy
    from uss_sim.sim_robot import SimRobot

    policy = (
        make_policy(args.policy, url=args.server, timeout=args.timeout)
        if args.policy == "server"
        else (make_policy(args.policy))
    )
    robot = SimRobot(views=3, image_size=args.image_size, max_steps=args.max_steps, segment_views=True)
    try:
        index = collect(
            robot,
            policy,
            args.out,
            args.split,
            list(range(args.seed, args.seed + args.episodes)),
            prompts,
            args.beta,
            progress=not args.no_progress,
        )
    except (OSError, TimeoutError) as exc:
        print(f"uss-dagger: error: cannot reach the server at {args.server}: {exc}", file=sys.stderr)
        return 2
    finally:
        robot.close()
    summary = json.loads(index.read_text())["dagger"]["outcomes"]
    print(f"uss-dagger: wrote {args.episodes} episodes to {args.out} (outcomes {summary}); index {index.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
