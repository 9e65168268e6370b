"""How a policy's commands compare with the teacher's, step by step along the policy's own trajectory.

SR/TR say *that* a policy loses the target; this says *how*: at every executed step the teacher plans from
the same state, and both commands (robot frame; vx, vy m/s, yaw rate rad/s) are clamped by the base's
limits before they are compared, so a teacher asking for 4 rad/s counts as the 1 rad/s the base can do.
Per axis: the mean and the mean magnitude of each, the mean absolute difference and their correlation over
all steps of a run.
(This is how a trained tiny model was found never to turn: mean |yaw rate| 0.008 rad/s against the teacher's
0.71, docs/ARCHITECTURE.md.)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uss_serve.velocity import plan_to_velocity

from .sim_robot import SimRobot
from .teacher import Teacher

AXES = ("vx", "vy", "yaw_rate")  # robot frame: m/s forward, m/s left, rad/s counter-clockwise


def correlation_and_slope(estimate: np.ndarray, truth: np.ndarray) -> tuple[float | None, float | None]:
    """Pearson correlation of `estimate` with `truth` and the least-squares slope of estimate on truth; (None,
    None) where either is constant."""
    estimate, truth = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    if estimate.std() <= 1e-9 or truth.std() <= 1e-9:
        return None, None
    slope = float(np.cov(estimate, truth)[0, 1] / truth.var(ddof=1))
    return float(np.corrcoef(estimate, truth)[0, 1]), slope


@dataclass
class CommandAgreement:
    teacher: Teacher = field(default_factory=Teacher)
    policy_commands: list[np.ndarray] = field(default_factory=list)
    teacher_commands: list[np.ndarray] = field(default_factory=list)

    def add(self, robot: SimRobot, command: tuple[float, float, float]) -> None:
        """Record the policy's `command` for the robot's current state beside the teacher's for that state."""
        plan = self.teacher.plan(robot.world)
        wanted = plan_to_velocity(plan.waypoints, self.teacher.waypoint_dt, robot.limits)
        self.policy_commands.append(robot.limits.clamp(*command)[0])  # the limits the robot will apply
        self.teacher_commands.append(robot.limits.clamp(*wanted)[0])

    @property
    def steps(self) -> int:
        return len(self.policy_commands)

    def summary(self) -> dict[str, dict[str, float | None]]:
        """Per axis: policy_mean, teacher_mean, policy_mean_abs, teacher_mean_abs, mean_abs_diff, corr (None
        where either side is constant)."""
        if not self.steps:
            raise ValueError("no steps recorded: run at least one step with the agreement attached")
        ours, theirs = np.array(self.policy_commands), np.array(self.teacher_commands)  # [steps, 3]
        out = {}
        for i, axis in enumerate(AXES):
            a, b = ours[:, i], theirs[:, i]
            corr = correlation_and_slope(a, b)[0]
            out[axis] = {
                "policy_mean": float(a.mean()),
                "teacher_mean": float(b.mean()),
                "policy_mean_abs": float(np.abs(a).mean()),
                "teacher_mean_abs": float(np.abs(b).mean()),
                "mean_abs_diff": float(np.abs(a - b).mean()),
                "corr": corr,
            }
        return out

    def format(self) -> str:
        """A markdown table of `summary()`."""
        lines = [
            f"Commands against the teacher's from the same states ({self.steps} steps, both clamped by the base's "
            "limits):",
            "",
            "| axis | policy mean | teacher mean | policy mean abs | teacher mean abs | mean abs diff | correlation |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        units = {"vx": "m/s", "vy": "m/s", "yaw_rate": "rad/s"}
        for axis, s in self.summary().items():
            corr = "—" if s["corr"] is None else f"{s['corr']:.2f}"
            lines.append(
                f"| {axis} ({units[axis]}) | {s['policy_mean']:.3f} | {s['teacher_mean']:.3f} "
                f"| {s['policy_mean_abs']:.3f} | {s['teacher_mean_abs']:.3f} "
                f"| {s['mean_abs_diff']:.3f} | {corr} |"
            )
        return "\n".join(lines) + "\n"
