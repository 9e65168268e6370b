"""`SimRobot`: the simulated tracker robot as a robot client and `uss-eval` drive it.

    robot = SimRobot(views=3, image_size=128)
    obs = robot.reset(seed=7, split="dt")          # episode, prompts, first frames
    while not robot.done:
        frames = robot.frames()                    # uint8 [v, h, w, 3], rendered lazily once per step
        ...                                         # a policy or the server turns frames into a command
        robot.apply(vx, vy, yaw_rate)              # one 0.1 s control step, robot frame, m/s and rad/s
    result = robot.result()                         # EVT-Bench outcome of the episode

The base is holonomic with velocity limits; commands outside them are clamped (and counted in `info`).
The episode's metrics are updated after every applied step from the privileged state (distance to the
target, the target's pixel count in the front camera's segmentation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uss_serve.velocity import VelocityLimits

from .episodes import MAX_STEPS, EpisodeSpec, check_split, make_episode
from .geometry import DEFAULT_HFOV, CameraRig, check_views
from .metrics import EpisodeResult, EpisodeTracker, VisibilityRule
from .prompts import Prompts, make_prompts, point_on_mask
from .world import World

CONTROL_DT = 0.1  # seconds per control step (10 Hz)
SUBSTEPS = 4  # integration substeps per control step (EVT-Bench integrates at 1/40 s)


@dataclass
class Observation:
    step: int  # control steps executed so far
    time: float  # seconds since the episode start
    frames: np.ndarray  # uint8 [v, h, w, 3]
    intrinsics: np.ndarray  # f32 [v, 4] (fx, fy, cx, cy), pixels of the frames
    poses: np.ndarray  # f32 [v, 7] camera-in-robot (x, y, z, qw, qx, qy, qz)
    prompts: Prompts


class SimRobot:
    """The simulated robot: reset to an episode, render its cameras, apply velocity commands."""

    def __init__(
        self,
        views: int = 3,
        image_size: int = 128,
        hfov: float = DEFAULT_HFOV,
        max_steps: int = MAX_STEPS,
        limits: VelocityLimits | None = None,
        render_frames: bool = True,
        segment_views: bool = False,
    ):
        """render_frames: draw the camera frames at every step together with the metric's segmentation (one
        GPU read-back); False for privileged policies that never look, frames() then renders on demand.
        segment_views: also segment every view's people in that read-back (`segmentation()`, for training
        labels); otherwise only the front view's, which the metric needs."""
        self.rig = CameraRig(check_views(views), image_size, hfov)
        if not (isinstance(max_steps, int) and max_steps > 0):
            raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
        self.max_steps = max_steps
        self.limits = limits or VelocityLimits()  # the base saturates commands at the server's default limits
        self.render_frames = bool(render_frames)
        self._seg_views = tuple(range(self.rig.views)) if segment_views else (0,)
        self._segmentation: np.ndarray | None = None  # int32 [len(seg_views), h, w] of step _frames_step
        self.rule = VisibilityRule.for_camera(image_size, hfov)
        self.world: World | None = None
        self.spec: EpisodeSpec | None = None
        self.prompts: Prompts | None = None
        self.tracker: EpisodeTracker | None = None
        self.step_count = 0
        self._frames: np.ndarray | None = None
        self._frames_step = -1
        self.last_command = np.zeros(3)
        self.wall_contacts = 0
        self.person_contacts = 0
        self.clamped = 0
        self.target_pixels = 0

    @property
    def views(self) -> int:
        return self.rig.views

    @property
    def intrinsics(self) -> np.ndarray:
        return self.rig.intrinsics.copy()

    @property
    def poses(self) -> np.ndarray:
        return self.rig.poses.copy()

    # --- episode ------------------------------------------------------------------------------------------
    def reset(self, seed: int, split: str = "stt") -> Observation:
        """Start episode (seed, split). The robot start is redrawn until the target is visible in the front
        view and its torso point lies on its mask, so every prompt type exists."""
        check_split(split)
        self.close()
        self.spec = make_episode(seed, split)
        self.world = World(self.spec, self.rig)
        for _ in range(60):
            self.world.robot_pose = self.spec.robot_start()
            self.world.sync()
            seg = self.world.person_segmentation(0)
            prompts = make_prompts(self.world, self.spec.instruction, 0, seg)
            if self.rule.visible(int(prompts.mask.sum())) and point_on_mask(prompts.point, prompts.mask):
                break
        else:
            raise RuntimeError(f"episode seed {seed} split {split}: no start with the target visible in 60 tries")
        self.prompts = prompts
        self.target_pixels = int(prompts.mask.sum())
        self._frames, self._segmentation = self.world.render(rgb=True, seg_views=self._seg_views)
        self._frames_step = 0
        self.tracker = EpisodeTracker(self.rule, self.spec.wait_steps, self.max_steps)
        self.step_count = 0
        self.wall_contacts = self.person_contacts = self.clamped = 0
        self.last_command = np.zeros(3)
        return self.observation()

    def observation(self) -> Observation:
        return Observation(
            self.step_count, self.step_count * CONTROL_DT, self.frames(), self.intrinsics, self.poses, self.prompts
        )

    def frames(self) -> np.ndarray:
        """RGB frames uint8 [v, h, w, 3] of the current step (rendered at most once per step)."""
        self._require_episode()
        if self._frames_step != self.step_count:
            self._frames, self._segmentation = self.world.render(rgb=True, seg_views=self._seg_views)
            self._frames_step = self.step_count
        return self._frames

    def segmentation(self) -> np.ndarray:
        """Person index int32 [v, h, w] of every view at the current step (0 = target, k = person k, -1 = none);
        needs segment_views=True."""
        if len(self._seg_views) != self.rig.views:
            raise RuntimeError("segmentation(): this SimRobot segments only the front view (segment_views=False)")
        self.frames()  # renders colour and segmentation of this step together when not done yet
        return self._segmentation

    def apply(self, vx: float, vy: float, yaw_rate: float) -> bool:
        """Execute one 0.1 s control step: (vx, vy) m/s and yaw_rate rad/s in the robot frame.

        Returns True when the episode has ended (see `result()`)."""
        self._require_episode()
        if self.tracker.done:
            raise RuntimeError(f"episode ended ({self.tracker.outcome}) at step {self.step_count}; call reset()")
        for name, value in (("vx", vx), ("vy", vy), ("yaw_rate", yaw_rate)):
            if not isinstance(value, int | float | np.floating | np.integer) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number (m/s or rad/s), got {value!r}")
        cmd, clamped = self.limits.clamp(float(vx), float(vy), float(yaw_rate))
        self.clamped += int(clamped)
        self.last_command = cmd
        w = self.world
        w.step_people(CONTROL_DT)
        w.sync()
        wall, person = w.move_robot(*cmd, CONTROL_DT, SUBSTEPS)
        self.wall_contacts += int(wall)
        self.person_contacts += int(person)
        self.step_count += 1
        frames, seg = w.render(rgb=self.render_frames, seg_views=self._seg_views)
        if frames is not None:
            self._frames, self._segmentation, self._frames_step = frames, seg, self.step_count
        self.target_pixels = int((seg[0] == 0).sum())  # the front view's, as EVT-Bench counts
        target = w.walkers[0]
        since = target.steps_since_finish if target.finished else None
        return self.tracker.update(self.distance(), self.target_pixels, since)

    @property
    def done(self) -> bool:
        return self.tracker is not None and self.tracker.done

    def result(self) -> EpisodeResult:
        self._require_episode()
        return self.tracker.result(self.spec.seed, self.spec.split)

    def distance(self) -> float:
        """Robot-target distance on the floor plane, metres."""
        return float(np.linalg.norm(self.world.robot_pose[:2] - self.world.walkers[0].pos))

    def info(self) -> dict:
        """Privileged state and counters of the current step (for logs and videos, never for a policy)."""
        self._require_episode()
        return {
            "step": self.step_count,
            "robot_pose": self.world.robot_pose.copy(),  # world (x, y, yaw)
            "target_pose": self.world.target_pose(),
            "distance": self.distance(),
            "target_pixels": self.target_pixels,
            "following": self.tracker.following,
            "outcome": self.tracker.outcome,
            "wall_contacts": self.wall_contacts,
            "person_contacts": self.person_contacts,
            "clamped_commands": self.clamped,
            "command": self.last_command.copy(),
        }

    def close(self) -> None:
        if self.world is not None:
            self.world.close()
            self.world = None

    def _require_episode(self) -> None:
        if self.world is None:
            raise RuntimeError("no episode: call reset(seed, split) first")

    def __enter__(self) -> SimRobot:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
