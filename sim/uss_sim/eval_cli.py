"""`uss-eval`: closed-loop evaluation of uss-serve (or a baseline) on the simulated EVT-Bench-style splits.

uss-eval --server ws://127.0.0.1:8000 --split dt --prompt box --episodes 20 --seed 0 --video dt_box.mp4
uss-eval --policy teacher --split stt --prompt text --episodes 50
"""

from __future__ import annotations

import argparse
import sys

from uss_client import protocol as P

from .agreement import CommandAgreement
from .episodes import MAX_STEPS, SPLITS
from .evaluate import EvalReport, run_split
from .metrics import aggregate
from .policies import POLICIES, TEACHER_SEES, TEACHER_UNSEEN, TeacherPolicy, make_policy
from .sim_robot import SimRobot

PROMPTS = P.PROMPT_TYPES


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
    p.add_argument("--split", choices=SPLITS, default="stt")
    p.add_argument("--prompt", choices=PROMPTS, default="box")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0, help="episode i uses episode seed SEED + i")
    p.add_argument("--views", type=int, choices=(1, 3), default=3, help="3: front, left, right; 1: front")
    p.add_argument(
        "--image-size",
        type=int,
        default=None,
        help="render size in pixels (default: the server's model input, else 128)",
    )
    p.add_argument("--max-steps", type=int, default=MAX_STEPS, help="episode cap in 0.1 s steps")
    p.add_argument("--video", default=None, help="write the first episode as .mp4 or .gif")
    p.add_argument(
        "--table",
        default=None,
        help="write the table to PATH.md and PATH.json (default: eval_<policy>_<split>_<prompt>)",
    )
    p.add_argument("--token", default=None, help="bearer token of the server, if it needs one")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for a server reply")
    p.add_argument(
        "--teacher-sees",
        choices=TEACHER_SEES,
        default="everything",
        help="with --policy teacher, what it knows of the target: everything (privileged), only what "
        "some camera shows, or only what the front camera shows (see --teacher-unseen). Measures "
        "what a model's perception costs",
    )
    p.add_argument(
        "--teacher-aim-scale",
        type=float,
        default=1.0,
        help="with --policy teacher, multiply the bearing of its last waypoint (the yaw rate's source) "
        "by this (e.g. 0.33: a model that turns a third as much)",
    )
    p.add_argument(
        "--teacher-aim-noise",
        type=float,
        default=0.0,
        help="with --policy teacher, add Gaussian noise of this standard deviation (radians) to that "
        "bearing, drawn each step",
    )
    p.add_argument(
        "--teacher-unseen",
        choices=TEACHER_UNSEEN,
        default="repeat",
        help="with --teacher-sees cameras|front, what it does while they miss the target: repeat its "
        "last command, or stop and turn on the spot at the yaw-rate limit the way it last "
        "turned",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--compare-teacher",
        action="store_true",
        help="at every step also plan with the teacher and report how the policy's commands differ "
        "(per axis: means, mean absolute difference, correlation)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    policy_name = args.policy or ("server" if args.server else None)
    if policy_name is None:
        parser.error("give --server ws://HOST:PORT, or --policy teacher|csrt|still")
    if policy_name == "server" and not args.server:
        parser.error("--policy server needs --server ws://HOST:PORT")
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    if args.video and not args.video.lower().endswith((".mp4", ".gif")):
        parser.error(f"--video must end in .mp4 or .gif, got {args.video!r}")
    if policy_name == "csrt" and args.prompt == "text":
        parser.error("--policy csrt needs a spatial prompt (box, point or mask): CSRT starts from a box")
    degraded = (
        args.teacher_sees != "everything"
        or args.teacher_aim_scale != 1.0
        or args.teacher_aim_noise != 0.0
        or args.teacher_unseen != "repeat"
    )
    if degraded and policy_name != "teacher":
        parser.error(
            "--teacher-sees, --teacher-aim-scale, --teacher-aim-noise and --teacher-unseen are for --policy teacher"
        )
    if args.teacher_unseen != "repeat" and args.teacher_sees == "everything":
        parser.error(
            "--teacher-unseen needs --teacher-sees cameras or front (a teacher that sees everything never "
            "loses the target)"
        )
    if args.split == "at" and args.prompt != "text":
        print(
            "uss-eval: note: AT is meant for text prompts (a spatial prompt already grounds the twin)", file=sys.stderr
        )
    try:
        if policy_name == "server":
            policy = make_policy(policy_name, url=args.server, timeout=args.timeout, token=args.token)
        elif policy_name == "teacher":
            policy = TeacherPolicy(
                sees=args.teacher_sees,
                aim_scale=args.teacher_aim_scale,
                aim_noise=args.teacher_aim_noise,
                unseen=args.teacher_unseen,
            )
        else:
            policy = make_policy(policy_name)
    except ValueError as exc:
        parser.error(str(exc))
    size = args.image_size
    if size is None and policy_name == "server":
        size = _server_input_size(policy)
    robot = SimRobot(
        views=args.views,
        image_size=size or 128,
        max_steps=args.max_steps,
        render_frames=policy_name in ("server", "csrt") or bool(args.video),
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
        print(f"uss-eval: error: cannot reach the server at {args.server}: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"uss-eval: error: {exc}", file=sys.stderr)
        return 2
    finally:
        robot.close()
    metrics = aggregate(results)
    report = EvalReport(results, metrics, policy.name, args.split, args.prompt, args.views, agreement)
    print(report.table())
    md, js = report.write(args.table or f"eval_{policy_name}_{args.split}_{args.prompt}")
    print(
        f"SR {metrics.sr:.1f} (95% {metrics.sr_ci95[0]:.0f}-{metrics.sr_ci95[1]:.0f})  TR {metrics.tr:.1f}  "
        f"CR {metrics.cr:.1f}  ({metrics.episodes} episodes); "
        f"table: {md}, {js}" + (f"; video: {args.video}" if args.video else "")
    )
    return 0


def _server_input_size(policy) -> int | None:
    """The model's input size from the server's metadata (one short connection)."""
    from uss_client import codec
    from websockets.sync.client import connect

    headers = {"Authorization": f"Bearer {policy.token}"} if policy.token else None
    try:
        with connect(policy.url, additional_headers=headers, open_timeout=policy.timeout, max_size=None) as ws:
            meta = codec.unpackb(ws.recv(timeout=policy.timeout))
    except OSError:
        return None  # the run itself reports the connection error
    size = meta.get("input_size")
    return int(size[0]) if isinstance(size, list | tuple) and size else None


if __name__ == "__main__":
    sys.exit(main())
