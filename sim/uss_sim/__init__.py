"""uss_sim: a simulated indoor tracking world for USS.

Seeded MuJoCo scenes with walking people, the tracker robot (`SimRobot`), EVT-Bench-style splits and
metrics, the paper's teacher tracker, baselines (teacher, CSRT + visual servoing, standing still), a dataset
writer and closed-loop evaluation against a running uss-serve (`uss-eval`).
"""

import os

# Offscreen rendering on a headless machine: this must be set before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from .episodes import SPLITS, EpisodeSpec, make_episode  # noqa: E402
from .metrics import EpisodeResult, EpisodeTracker, SplitMetrics, VisibilityRule, aggregate, evaluate_trajectory  # noqa: E402
from .prompts import Prompts  # noqa: E402
from .sim_robot import CONTROL_DT, Observation, SimRobot  # noqa: E402
from .teacher import Teacher, TeacherPlan  # noqa: E402

__all__ = [
    "CONTROL_DT",
    "SPLITS",
    "EpisodeResult",
    "EpisodeSpec",
    "EpisodeTracker",
    "Observation",
    "Prompts",
    "SimRobot",
    "SplitMetrics",
    "Teacher",
    "TeacherPlan",
    "VisibilityRule",
    "aggregate",
    "evaluate_trajectory",
    "make_episode",
]
