"""People walking routes on the free space: legs between goals, pauses, turning, gait phase.

A route is a list of legs (polylines in world metres, from `NavGrid.astar`) with a pause (seconds) after
each leg. The walker moves along the polyline at its speed (metres per second), turns its body towards the
direction of motion at a bounded yaw rate, and advances its gait phase with the distance walked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import wrap_angle
from .humanoid import gait_angles, stride_length
from .navgrid import NavGrid, path_length, point_along

MAX_TURN_RATE = 3.5  # rad/s: how fast a walker's body turns to its direction of motion


@dataclass
class Route:
    legs: list[list[np.ndarray]]  # polylines, world metres
    pauses: list[float]  # seconds of standing after each leg

    def __post_init__(self) -> None:
        self.leg_lengths = [path_length(leg) for leg in self.legs]

    @property
    def length(self) -> float:
        return sum(self.leg_lengths)


def plan_route(
    nav: NavGrid,
    rng: np.random.Generator,
    start: np.ndarray,
    min_length: float,
    radius: float,
    pause_prob: float,
    max_legs: int = 12,
) -> Route | None:
    """Legs from `start` through random goals until the route is at least `min_length` metres.

    Goals are drawn 2.5-8 m away so that routes turn and cross rooms; a pause of 1-3 s follows a leg with
    probability `pause_prob`. Returns None when no reachable goal is found.
    """
    legs, pauses, total, here = [], [], 0.0, np.asarray(start, dtype=np.float64)
    for _ in range(max_legs):
        leg = None
        for _ in range(30):
            goal = nav.sample_free(rng, radius + 0.1)
            if not 2.5 <= float(np.linalg.norm(goal - here)) <= 8.0:
                continue
            leg = nav.astar(here, goal, radius)
            if leg:
                break
        if not leg:
            return None if not legs else Route(legs, pauses)
        legs.append(leg)
        pauses.append(float(rng.uniform(1.0, 3.0)) if rng.random() < pause_prob else 0.0)
        total += path_length(leg)
        here = leg[-1]
        if total >= min_length:
            break
    return Route(legs, pauses)


@dataclass
class Walker:
    """One person's motion state. `step(dt)` advances it; `qpos()` gives its joint values."""

    route: Route
    speed: float  # m/s while walking
    height: float  # metres, for the stride length
    yaw: float = 0.0  # radians, world
    pos: np.ndarray = field(default_factory=lambda: np.zeros(2))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))  # world m/s over the last step
    phase: float = 0.0
    amplitude: float = 0.0  # gait amplitude in [0, 1], eases in and out
    leg: int = 0
    along: float = 0.0  # metres along the current leg
    pause_left: float = 0.0
    finished: bool = False  # walked every leg (and the last pause)
    steps_since_finish: int = 0

    def __post_init__(self) -> None:
        self.pos = np.asarray(self.route.legs[0][0], dtype=np.float64).copy()
        first = self.route.legs[0]
        d = first[1] - first[0] if len(first) > 1 else np.array([1.0, 0.0])
        self.yaw = math.atan2(d[1], d[0])

    def heading_vector(self) -> np.ndarray:
        """Walking direction (unit, world) when moving, else the way the body faces."""
        v = float(np.linalg.norm(self.velocity))
        return self.velocity / v if v > 0.05 else np.array([math.cos(self.yaw), math.sin(self.yaw)])

    def step(self, dt: float, blocked: bool = False) -> None:
        """Advance `dt` seconds: walk along the current leg, pause at its end, then start the next.

        `blocked`: something stands right in the walker's way (the robot); it waits in place this step."""
        legs, before = self.route.legs, self.pos.copy()
        if self.finished:
            self.steps_since_finish += 1
        elif self.pause_left > 0:
            self.pause_left = max(0.0, self.pause_left - dt)
            self.finished = self.pause_left == 0 and self.leg >= len(legs)
        elif not blocked:
            self.along += self.speed * dt
            if self.along >= self.route.leg_lengths[self.leg]:
                # End of the leg (the few centimetres beyond it are dropped): pause, then the next leg.
                self.pos = np.asarray(legs[self.leg][-1], dtype=np.float64).copy()
                self.pause_left = self.route.pauses[self.leg]
                self.leg += 1
                self.along = 0.0
                self.finished = self.leg >= len(legs) and self.pause_left == 0
            else:
                self.pos = point_along(legs[self.leg], self.along)
        self.velocity = (self.pos - before) / dt
        speed = float(np.linalg.norm(self.velocity))
        if speed > 1e-3:
            want = math.atan2(self.velocity[1], self.velocity[0])
            turn = float(np.clip(wrap_angle(want - self.yaw), -MAX_TURN_RATE * dt, MAX_TURN_RATE * dt))
            self.yaw = float(wrap_angle(self.yaw + turn))
        self.phase = (self.phase + 2 * math.pi * speed * dt / stride_length(self.height)) % (2 * math.pi)
        goal_amp = min(1.0, speed / 1.1)
        self.amplitude += float(np.clip(goal_amp - self.amplitude, -dt / 0.3, dt / 0.3))

    def qpos(self) -> np.ndarray:
        """Joint values [11] in humanoid.JOINTS order."""
        return np.concatenate([[self.pos[0], self.pos[1], self.yaw], gait_angles(self.phase, self.amplitude)])
