"""Episodes of the three EVT-Bench-style splits, drawn from a seed (REFERENCE.md section 3).

  stt  the target walks alone; a describing instruction;
  dt   1-7 distractors whose shirts differ from the target's; a describing instruction;
  at   1-7 distractors, one of them the target's twin; one of ten generic instructions.

Person 0 is always the target. The robot starts 1.5-3.0 m behind the target (its first walking
direction, +-35 deg; any side when a wall is behind it) facing it with the heading perturbed within
+-20 deg, as USS's spatial-prompt protocol does; `SimRobot.reset` redraws the start until the target is
visible, so that every spatial prompt exists (for text prompts too, so all prompt types share episodes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .appearance import GENERIC_INSTRUCTIONS, Appearance, describe, random_appearance, twin_of
from .geometry import wrap_angle
from .humanoid import PERSON_RADIUS
from .mjcf import ROBOT_RADIUS
from .scene import SceneLayout, generate_scene
from .walker import Route, plan_route

SPLITS = ("stt", "dt", "at")
MAX_STEPS = 300  # EVT-Bench episode cap, control steps of 0.1 s
START_DISTANCE = (1.5, 3.0)  # metres, robot to target at the start
HEADING_PERTURBATION = math.radians(20.0)  # radians, uniform +- around the bearing to the target


@dataclass
class PersonSpec:
    appearance: Appearance
    route: Route
    speed: float  # m/s


@dataclass
class EpisodeSpec:
    seed: int
    split: str
    scene: SceneLayout
    people: list[PersonSpec]  # people[0] is the target
    twin: int | None  # index of the target's twin (AT), else None
    instruction: str
    wait_steps: int  # steps the episode runs on after the target's route ends (EVT-Bench: 5-15)
    rng: np.random.Generator  # continues the episode's stream (robot start redraws)

    def robot_start(self) -> np.ndarray:
        """A start pose (x, y, yaw) behind the target, free and in line of sight of it."""
        nav, target = self.scene.nav, self.people[0].route
        p0 = np.asarray(target.legs[0][0])
        leg = target.legs[0]
        d = leg[1] - leg[0]
        back = math.atan2(-d[1], -d[0])
        for k in range(400):
            # Behind the target first (+-35 deg); with a wall there, widen the cone to any side.
            cone = math.radians(35) if k < 200 else math.pi
            dist = self.rng.uniform(*START_DISTANCE)
            ang = back + self.rng.uniform(-cone, cone)
            p = p0 + dist * np.array([math.cos(ang), math.sin(ang)])
            if nav.is_free(p[0], p[1], ROBOT_RADIUS + 0.15) and nav.line_of_sight(p, p0, 0.05):
                bearing = math.atan2(p0[1] - p[1], p0[0] - p[0])
                yaw = float(wrap_angle(bearing + self.rng.uniform(-HEADING_PERTURBATION, HEADING_PERTURBATION)))
                return np.array([p[0], p[1], yaw])
        raise RuntimeError(f"episode seed {self.seed}: no free robot start behind the target")


def _episode_rng(seed: int, split: str) -> np.random.Generator:
    return np.random.default_rng([int(seed), SPLITS.index(split), 0xE715])


def check_split(split: str) -> str:
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    return split


def make_episode(seed: int, split: str) -> EpisodeSpec:
    """The episode of (seed, split): scene, people with routes, instruction. Deterministic."""
    check_split(split)
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    rng = _episode_rng(int(seed), split)
    for attempt in range(20):
        scene = generate_scene(int(seed) * 131 + attempt)
        spec = _populate(int(seed), split, scene, rng)
        if spec is not None:
            return spec
    raise RuntimeError(f"episode seed {seed}, split {split}: could not place the people in 20 scenes")


def _populate(seed: int, split: str, scene: SceneLayout, rng: np.random.Generator) -> EpisodeSpec | None:
    nav = scene.nav
    speed = float(rng.uniform(0.5, 0.9))  # m/s: below the robot's 1.0 m/s so it can catch up
    target_route = None
    for _ in range(20):
        start = nav.sample_free(rng, 1.0)  # room behind the target for the robot
        target_route = plan_route(nav, rng, start, speed * float(rng.uniform(12.0, 26.0)), PERSON_RADIUS, 0.35)
        if target_route is not None and target_route.length >= speed * 8.0:
            break
        target_route = None
    if target_route is None:
        return None
    target = random_appearance(rng)
    people = [PersonSpec(target, target_route, speed)]
    twin = None
    if split != "stt":
        n = int(rng.integers(1, 8))
        for k in range(n):
            if split == "at" and k == 0:
                app = twin_of(target, rng)
                twin = 1
            else:
                app = random_appearance(rng, avoid_shirts={target.shirt})
            d_speed = float(rng.uniform(0.5, 1.2))
            route = None
            for _ in range(20):
                if rng.random() < 0.5:
                    # Start near the target's route so that paths cross and people pass each other.
                    leg = target_route.legs[int(rng.integers(len(target_route.legs)))]
                    base = leg[int(rng.integers(len(leg)))] + rng.normal(0, 1.5, 2)
                    if not nav.is_free(base[0], base[1], PERSON_RADIUS + 0.1):
                        continue
                else:
                    base = nav.sample_free(rng, PERSON_RADIUS + 0.1)
                if np.linalg.norm(base - target_route.legs[0][0]) < 1.2:
                    continue
                route = plan_route(nav, rng, base, d_speed * 40.0, PERSON_RADIUS, 0.3)
                if route is not None:
                    break
            if route is None:
                continue
            people.append(PersonSpec(app, route, d_speed))
        if split == "at" and twin is None:
            return None
    instruction = str(rng.choice(GENERIC_INSTRUCTIONS)) if split == "at" else describe(target, rng)
    return EpisodeSpec(
        seed=seed,
        split=split,
        scene=scene,
        people=people,
        twin=twin,
        instruction=instruction,
        wait_steps=int(rng.integers(5, 16)),
        rng=rng,
    )
