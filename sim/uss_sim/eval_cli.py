"""`uss-eval`: closed-loop evaluation of uss-serve (or a baseline) on the simulated EVT-Bench-style splits.

uss-eval --server ws://127.0.0.1:8000 --split dt --prompt box --episodes 20 --seed 0 --video dt_box.mp4
uss-eval --policy teacher --split stt --prompt text --episodes 50

The episode flags and the run-and-report step are shared with the diagnostics (`uss-sim-diagnose`), which
evaluate their own policies the same way.
"""

from __future__ import annotations

import argparse
import sys

from uss_client import protocol as P

from .agreement import CommandAgreement
from .episodes import MAX_STEPS, SPLITS
from .evaluate import EvalReport, run_split
from .metrics import aggregate
from .policies import POLICIES, Policy, make_policy
from .sim_robot import SimRobot

PROMPTS = P.PROMPT_TYPES
DEFAULT_IMAGE_SIZE = 128  # pixels, when no server says what its model takes


def add_episode_arguments(p: argparse.ArgumentParser, table_default: str, image_size_default: str) -> None:
    """The flags of which episodes run, how they are rendered and what is written; `table_default` and
    `image_size_default` say the defaults of --table and --image-size in their help."""
    p.add_argument(
        "--split", choices=SPLITS, default="stt", help="stt: the target alone; dt: distractors; at: the target's twin"
    )
    p.add_argument("--prompt", choices=PROMPTS, default="box", help="type of the first-frame prompt")
    p.add_argument("--episodes", type=int, default=10, help="episodes to run")
    p.add_argument("--seed", type=int, default=0, help="episode i uses episode seed SEED + i")
    p.add_argument("--views", type=int, choices=(1, 3), default=3, help="3: front, left, right; 1: front")
    p.add_argument(
        "--image-size",
        type=int,
        default=None,
        help=f"render size in pixels (default: {image_size_default})",
    )
    p.add_argument("--max-steps", type=int, default=MAX_STEPS, help="episode cap in 0.1 s steps")
    p.add_argument("--video", default=None, help="write the first episode as .mp4 or .gif")
    p.add_argument(
        "--table",
        default=None,
        help=f"write the table to PATH.md and PATH.json (default: {table_default})",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--compare-teacher",
        action="store_true",
        help="at every step also plan with the teacher and report how the policy's commands differ "
        "(per axis: means, mean absolute difference, correlation)",
    )


def check_episode_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse (parser.error) values of add_episode_arguments' flags that cannot run."""
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    if args.video and not args.video.lower().endswith((".mp4", ".gif")):
        parser.error(f"--video must end in .mp4 or .gif, got {args.video!r}")


def note_split_prompt(prog: str, args: argparse.Namespace) -> None:
    """Say so when the split and the prompt type do not test what the split is for."""
    if args.split == "at" and args.prompt != "text":
        print(
            f"{prog}: note: AT is meant for text prompts (a spatial prompt already grounds the twin)", file=sys.stderr
        )


def run_and_report(
    prog: str,
    args: argparse.Namespace,
    policy: Policy,
    table_default: str,
    image_size: int | None = None,
    render_frames: bool = False,
    server: str | None = None,
) -> int:
    """Run the episodes that add_episode_arguments' flags name with `policy`, print and write the report
    (to --table, else `table_default`). image_size: the render size when --image-size is not given;
    render_frames: whether the policy looks at the frames (a video always renders them); server: the address
    named in the error when it cannot be reached. Returns the exit status."""
    robot = SimRobot(
        views=args.views,
        image_size=args.image_size or image_size or DEFAULT_IMAGE_SIZE,
        max_steps=args.max_steps,
        render_frames=render_frames or bool(args.video),
    )
    agreement = CommandAgreement() if args.compare_teacher else None
    try:
        results = run_split(
            robot,
            policy,
            args.split,
            args.prompt,
            args.episodes,
            args.seed,
            args.video,
            progress=not args.no_progress,
            agreement=agreement,
        )
    except (OSError, TimeoutError) as exc:
        print(f"{prog}: error: cannot reach the server at {server}: {exc}", file=sys.stderr)
        return 2
    except (ValueError, P.ProtocolError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    finally:
        robot.close()
    metrics = aggregate(results)
    report = EvalReport(results, metrics, policy.name, args.split, args.prompt, args.views, agreement)
    print(report.table())
    md, js = report.write(args.table or table_default)
    print(
        f"SR {metrics.sr:.1f} (95% {metrics.sr_ci95[0]:.0f}-{metrics.sr_ci95[1]:.0f})  TR {metrics.tr:.1f}  "
        f"CR {metrics.cr:.1f}  ({metrics.episodes} episodes); "
        f"table: {md}, {js}" + (f"; video: {args.video}" if args.video else "")
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uss-eval",
        description="Run episodes of the simulated tracking benchmark closed-loop and print SR/TR/CR "
        "(EVT-Bench definitions). With --server the robot streams its cameras to a running uss-serve over the "
        "real protocol; --policy teacher|csrt|still runs a baseline without a server.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--server", default=None, help="uss-serve WebSocket address, e.g. ws://127.0.0.1:8000")
    p.add_argument("--policy", choices=POLICIES, default=None, help="default: server when --server is given")
    p.add_argument("--token", default=None, help="bearer token of the server, if it needs one")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for a server reply")
    p.add_argument(
        "--jpeg",
        type=int,
        metavar="QUALITY",
        default=None,
        help="send the views to the server as JPEG of this quality (1-100), as uss-robot does; with --image-size "
        "512 the server decodes and shrinks camera-sized frames as on a robot (default: raw frames at the model's "
        "input size)",
    )
    add_episode_arguments(p, "eval_<policy>_<split>_<prompt>", f"the server's model input, else {DEFAULT_IMAGE_SIZE}")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    policy_name = args.policy or ("server" if args.server else None)
    if policy_name is None:
        parser.error("give --server ws://HOST:PORT, or --policy teacher|csrt|still")
    if policy_name == "server" and not args.server:
        parser.error("--policy server needs --server ws://HOST:PORT")
    check_episode_arguments(parser, args)
    if policy_name == "csrt" and args.prompt == "text":
        parser.error("--policy csrt needs a spatial prompt (box, point or mask): CSRT starts from a box")
    if args.jpeg is not None and policy_name != "server":
        parser.error("--jpeg is how frames go to a server: it needs --server")
    if args.jpeg is not None and not 1 <= args.jpeg <= 100:
        parser.error(f"--jpeg QUALITY must be in 1..100, got {args.jpeg}")
    note_split_prompt("uss-eval", args)
    try:
        if policy_name == "server":
            policy = make_policy(
                policy_name, url=args.server, timeout=args.timeout, token=args.token, jpeg_quality=args.jpeg
            )
        else:
            policy = make_policy(policy_name)
    except ValueError as exc:
        parser.error(str(exc))
    size = policy.input_size() if policy_name == "server" and args.image_size is None else None
    return run_and_report(
        "uss-eval",
        args,
        policy,
        f"eval_{policy_name}_{args.split}_{args.prompt}",
        image_size=size,
        render_frames=policy_name in ("server", "csrt"),
        server=args.server,
    )


if __name__ == "__main__":
    sys.exit(main())
