"""`uss-sim-diagnose degraded-teacher`: the privileged teacher with a model's perception deficits imposed.

    uss-sim-diagnose degraded-teacher --sees front --aim-scale 0.33 --aim-noise 0.2 --split dt --episodes 20

A trained model falls short of the teacher for two kinds of reasons: what it perceives (it sees the target
only through its cameras, misjudges its bearing) and everything else (its plan, its memory). Giving the teacher
one measured deficit at a time and scoring it as `uss-eval` does says how much of the gap that deficit alone
explains (docs/ARCHITECTURE.md, "What perception costs"). The baseline `uss-eval --policy teacher` is the
plain privileged teacher; this is a measurement of a model, not a policy to compare models with.

The deficits:
  --sees       what the teacher knows of the target: everything (privileged), only what some camera of the
               rig shows, or only what the front camera shows;
  --unseen     what it does while those cameras miss the target: repeat its last command (as the server's
               fallback follows the previous plan) or stop and turn on the spot, at the yaw-rate limit, the
               way that command turned;
  --aim-scale  multiply the bearing of its last waypoint (robot frame, the yaw rate's source) by this, at
               the waypoint's own distance (e.g. 0.33: a model that turns a third as much);
  --aim-noise  add Gaussian noise of this standard deviation (radians) to that bearing, drawn anew each step
               from the episode's seed (the same episode gets the same noise).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from uss_serve.velocity import plan_to_velocity

from ..eval_cli import (
    DEFAULT_IMAGE_SIZE,
    add_episode_arguments,
    check_episode_arguments,
    note_split_prompt,
    run_and_report,
)
from ..policies import Action, TeacherPolicy
from ..sim_robot import SimRobot
from ..teacher import Teacher

NAME = "degraded-teacher"
SEES = ("everything", "cameras", "front")  # what the teacher may know of the target
UNSEEN = ("repeat", "search")  # what it does while it cannot see the target


def scale_aim(waypoints: np.ndarray, scale: float, offset: float = 0.0) -> np.ndarray:
    """`waypoints` [m, 2] (robot frame, metres) with the last one's bearing multiplied by `scale` and `offset`
    radians added, at its own distance."""
    out = np.array(waypoints, dtype=np.float64)
    bearing = math.atan2(float(out[-1, 1]), float(out[-1, 0])) * scale + offset
    reach = float(np.linalg.norm(out[-1]))
    out[-1] = (reach * math.cos(bearing), reach * math.sin(bearing))
    return out


class DegradedTeacherPolicy(TeacherPolicy):
    """The teacher limited to what `sees` allows, doing `unseen` when that misses the target, with its aim
    scaled by `aim_scale` and disturbed by `aim_noise` radians of noise (the module docstring says each).
    With the defaults it is the plain teacher, and is named so."""

    def __init__(
        self,
        teacher: Teacher | None = None,
        sees: str = "everything",
        aim_scale: float = 1.0,
        aim_noise: float = 0.0,
        unseen: str = "repeat",
    ):
        if sees not in SEES:
            raise ValueError(f"teacher sees: expected one of {', '.join(SEES)}, got {sees!r}")
        if unseen not in UNSEEN:
            raise ValueError(f"teacher unseen: expected one of {', '.join(UNSEEN)}, got {unseen!r}")
        for what, value in (("aim scale", aim_scale), ("aim noise", aim_noise)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"teacher {what}: expected a finite number >= 0, got {value!r}")
        super().__init__(teacher)
        self.sees, self.aim_scale, self.aim_noise, self.unseen = sees, aim_scale, aim_noise, unseen
        self.last: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s, m/s, rad/s, robot frame
        self.rng = np.random.default_rng(0)
        if sees != "everything" or aim_scale != 1.0 or aim_noise != 0.0:
            noise = f" + {aim_noise:g} rad noise" if aim_noise else ""
            lost = "" if sees == "everything" or unseen == "repeat" else ", searches when unseen"
            self.name = f"teacher (sees {sees}, aim x{aim_scale:g}{noise}{lost})"

    def start(self, robot: SimRobot, prompt: str) -> None:
        self.last = (0.0, 0.0, 0.0)
        self.rng = np.random.default_rng([robot.spec.seed, 0x7EAC])  # the same noise for the same episode

    def act(self, robot: SimRobot) -> Action:
        plan = self.teacher.plan(robot.world)
        presence = plan.visibility.astype(np.float32)
        if not self._sees_target(plan.visibility):
            if self.unseen == "search":
                yaw = math.copysign(self.teacher.limits.max_yaw_rate, self.last[2])
                return Action(0.0, 0.0, yaw, presence=presence)
            return Action(*self.last, presence=presence)
        waypoints = plan.waypoints
        if self.aim_scale != 1.0 or self.aim_noise > 0:
            offset = float(self.rng.normal(0.0, self.aim_noise)) if self.aim_noise > 0 else 0.0
            waypoints = scale_aim(waypoints, self.aim_scale, offset)
        self.last = tuple(map(float, plan_to_velocity(waypoints, self.teacher.waypoint_dt, self.teacher.limits)))
        return Action(*self.last, np.asarray(waypoints, np.float32), presence)

    def _sees_target(self, visibility: np.ndarray) -> bool:
        """visibility: bool [v], the target in each view (front first)."""
        if self.sees == "cameras":
            return bool(visibility.any())
        if self.sees == "front":
            return bool(visibility[0])
        return True


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The module docstring as written (its list of deficits), and every flag's default."""


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        NAME,
        help="the privileged teacher with a model's perception deficits: what each deficit costs",
        description=__doc__,
        formatter_class=HelpFormatter,
    )
    p.add_argument(
        "--sees", choices=SEES, default="everything", help="what the teacher knows of the target (see above)"
    )
    p.add_argument(
        "--unseen",
        choices=UNSEEN,
        default="repeat",
        help="with --sees cameras|front, what it does while they miss the target",
    )
    p.add_argument("--aim-scale", type=float, default=1.0, help="factor on its last waypoint's bearing")
    p.add_argument("--aim-noise", type=float, default=0.0, help="noise on that bearing: standard deviation, radians")
    add_episode_arguments(p, "degraded_teacher_<split>_<prompt>", str(DEFAULT_IMAGE_SIZE))
    p.set_defaults(run=lambda args: run(p, args))
    return p


def run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    check_episode_arguments(parser, args)
    if args.unseen != "repeat" and args.sees == "everything":
        parser.error("--unseen needs --sees cameras or front (a teacher that sees everything never loses the target)")
    note_split_prompt(parser.prog, args)
    try:
        policy = DegradedTeacherPolicy(
            sees=args.sees, aim_scale=args.aim_scale, aim_noise=args.aim_noise, unseen=args.unseen
        )
    except ValueError as exc:
        parser.error(str(exc))
    return run_and_report(parser.prog, args, policy, f"degraded_teacher_{args.split}_{args.prompt}")
