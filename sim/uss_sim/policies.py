"""Policies that drive a `SimRobot`: the teacher (privileged upper bound), a classical CSRT tracker with
image-based visual servoing, and a robot that stands still. The server policy lives in `server_policy.py`.

Every policy returns an `Action`: the velocity command (robot frame; m/s, m/s, rad/s) plus what it can show
in a video (waypoints, per-view presence, a tracked box).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from uss_serve.velocity import plan_to_velocity

from .sim_robot import SimRobot
from .teacher import Teacher

POLICIES = ("server", "teacher", "csrt", "still")


@dataclass
class Action:
    vx: float  # m/s, robot +x (forward)
    vy: float  # m/s, robot +y (left)
    yaw_rate: float  # rad/s, counter-clockwise
    waypoints: np.ndarray | None = None  # f32 [m, 2] robot frame, metres
    presence: np.ndarray | None = None  # f32 [v] probabilities the target is in each view
    box: np.ndarray | None = None  # f32 [4] tracked box (x1, y1, x2, y2) in the front view, pixels

    @property
    def command(self) -> tuple[float, float, float]:
        return (self.vx, self.vy, self.yaw_rate)


class Policy(Protocol):
    name: str

    def start(self, robot: SimRobot, prompt: str) -> None:
        """Called once after `robot.reset`, with the prompt type (text, point, box, mask) to use."""

    def act(self, robot: SimRobot) -> Action:
        """The command for the current step."""

    def close(self) -> None: ...


class TeacherPolicy:
    """The paper's teacher tracker executed through the same waypoint-to-velocity rule as the server: the
    privileged upper bound (it knows where every person is, seen or not). The same teacher with a model's
    perception deficits imposed is a diagnostic, not a baseline: `uss_sim.diagnostics.degraded_teacher`."""

    name = "teacher"

    def __init__(self, teacher: Teacher | None = None):
        self.teacher = teacher or Teacher()

    def start(self, robot: SimRobot, prompt: str) -> None:
        pass

    def act(self, robot: SimRobot) -> Action:
        plan = self.teacher.plan(robot.world)
        command = plan_to_velocity(plan.waypoints, self.teacher.waypoint_dt, self.teacher.limits)
        return Action(
            *(float(v) for v in command), np.asarray(plan.waypoints, np.float32), plan.visibility.astype(np.float32)
        )

    def close(self) -> None:
        pass


class StillPolicy:
    """Stands still: the lower bound (it scores only while the target stays near the start)."""

    name = "still"

    def start(self, robot: SimRobot, prompt: str) -> None:
        pass

    def act(self, robot: SimRobot) -> Action:
        return Action(0.0, 0.0, 0.0)

    def close(self) -> None:
        pass


def create_csrt() -> cv2.Tracker:
    """OpenCV's CSRT tracker; it is in the contrib build (opencv-contrib-python-headless)."""
    for factory in (
        getattr(cv2, "TrackerCSRT_create", None),
        getattr(getattr(cv2, "TrackerCSRT", None), "create", None),
        getattr(getattr(cv2, "legacy", None), "TrackerCSRT_create", None),
    ):
        if factory is not None:
            return factory()
    raise RuntimeError(
        f"OpenCV {cv2.__version__} has no CSRT tracker: install opencv-contrib-python-headless (same version as any "
        "other OpenCV wheel installed, since they share the cv2 package)"
    )


class CsrtPolicy:
    """CSRT on the first-frame box in the front view, steered by image-based visual servoing.

    Features: x = (u - cx) / fx, the box centre's normalised horizontal coordinate, and a = h / fy, the box
    height over the focal length (a = H / Z for a person of height H at depth Z). Their image motion under
    the robot's yaw rate w and forward speed v (pinhole, point feature at the box centre):
        dx/dt = (1 + x^2) w          (turning left moves the image to the right)
        da/dt = a^2 / H * v
    and the control laws drive them to (0, H / z_star) with gains `k_yaw` and `k_dist`:
        w = -k_yaw x / (1 + x^2),    v = -k_dist (a - a_star) H / a^2.
    H is a nominal 1.7 m person; z_star the 2 m following distance. When CSRT reports a loss the robot stops
    and turns slowly towards where the target was last seen.
    """

    name = "csrt"

    def __init__(
        self, k_yaw: float = 2.0, k_dist: float = 1.0, follow_distance: float = 2.0, person_height: float = 1.7
    ):
        self.k_yaw, self.k_dist, self.z_star, self.height = k_yaw, k_dist, follow_distance, person_height
        self.tracker: cv2.Tracker | None = None
        self.last_x = 0.0

    def start(self, robot: SimRobot, prompt: str) -> None:
        p = robot.prompts
        if p.view != 0:
            raise ValueError(f"csrt tracks in the front view (0); the prompt is in view {p.view}")
        if prompt == "box":
            x1, y1, x2, y2 = (float(v) for v in p.box)
        elif prompt == "mask":
            rows, cols = np.nonzero(p.mask)
            x1, y1, x2, y2 = cols.min(), rows.min(), cols.max() + 1, rows.max() + 1
        elif prompt == "point":
            half = robot.rig.image_size * 40.0 / 128 / 2  # the model's point pseudo-box (160 px of 512)
            x1, y1, x2, y2 = p.point[0] - half, p.point[1] - half, p.point[0] + half, p.point[1] + half
        else:
            raise ValueError(f"csrt needs a spatial prompt (box, mask or point), got {prompt!r}")
        s = robot.rig.image_size
        x1, y1, x2, y2 = max(0, int(x1)), max(0, int(y1)), min(s, int(math.ceil(x2))), min(s, int(math.ceil(y2)))
        self.tracker = create_csrt()
        self.tracker.init(self._bgr(robot), (x1, y1, max(2, x2 - x1), max(2, y2 - y1)))
        self.last_x = 0.0

    @staticmethod
    def _bgr(robot: SimRobot) -> np.ndarray:
        return np.ascontiguousarray(robot.frames()[0][..., ::-1])

    def act(self, robot: SimRobot) -> Action:
        if self.tracker is None:
            raise RuntimeError("CsrtPolicy.act before start()")
        ok, (bx, by, bw, bh) = self.tracker.update(self._bgr(robot))
        fx, fy, cx, _ = (float(v) for v in robot.intrinsics[0])
        if not ok or bh <= 1:
            return Action(0.0, 0.0, 0.5 * (-1.0 if self.last_x > 0 else 1.0))
        x = (bx + bw / 2 - cx) / fx
        a = bh / fy
        a_star = self.height / self.z_star
        self.last_x = x
        w = -self.k_yaw * x / (1 + x * x)
        v = -self.k_dist * (a - a_star) * self.height / (a * a)
        box = np.array([bx, by, bx + bw, by + bh], dtype=np.float32)
        return Action(float(v), 0.0, float(w), box=box)

    def close(self) -> None:
        self.tracker = None


def make_policy(name: str, **server_args) -> Policy:
    """A policy by name; 'server' needs `url` (and optional `timeout`)."""
    if name == "teacher":
        return TeacherPolicy()
    if name == "csrt":
        return CsrtPolicy()
    if name == "still":
        return StillPolicy()
    if name == "server":
        from .server_policy import ServerPolicy

        return ServerPolicy(**server_args)
    raise ValueError(f"policy must be one of {', '.join(POLICIES)}, got {name!r}")
