"""EVT-Bench metrics (REFERENCE.md section 3): per-step following, episode termination and outcome, SR/TR/CR.

Per step (after the robot's action is executed):
  following  = distance(robot, target) <= 3.0 m and the target is visible, where visible means its
               segmentation pixel count in the front camera lies in [min_pixels, max_pixels].
Episode ends, checked in this order each step:
  collision  the robot came within 0.5 m of the target (sticky; the episode fails);
  lost       more than 20 steps beyond 4 m since the last following step (fails);
  stopped    the target finished its route and waited `wait_steps` (5-15) more steps: success iff the
             robot is 1-3 m away and following;
  cap        300 steps executed: success iff following at the last step.
Split metrics: SR = successes / episodes, TR = sum of following steps / sum of executed steps (step
weighted, over the whole split), CR = collided episodes / episodes.

Visibility threshold: EVT-Bench counts 3000 px .. 30% of a 640x480 image with a 90 deg horizontal FOV. We
render other sizes, so the bounds are scaled by (f / 320)^2, with f the focal length in pixels of our render
(320 px is EVT-Bench's at 640 px and 90 deg): the same solid angle, so a person at a given distance gets
the same verdict at any render size. At 128x128 and 90 deg (f = 64) this is 120 .. 3686 px.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

FOLLOW_DISTANCE = 3.0  # metres
LOST_DISTANCE = 4.0  # metres
LOST_STEPS = 20  # steps beyond LOST_DISTANCE since the last following step before "lost"
COLLISION_DISTANCE = 0.5  # metres
SUCCESS_RANGE = (1.0, 3.0)  # metres, at the end when the target has stopped
MAX_STEPS = 300
OUTCOMES = ("success", "collision", "lost", "timeout", "not_following_at_end")

_EVT_PIXELS = (3000.0, 0.3 * 640 * 480)  # EVT-Bench bounds at 640x480
_EVT_FOCAL = 320.0  # pixels: 640 px wide, 90 deg horizontal FOV


@dataclass(frozen=True)
class VisibilityRule:
    min_pixels: float
    max_pixels: float

    @classmethod
    def for_camera(cls, image_width: int, hfov: float = math.pi / 2) -> VisibilityRule:
        """EVT-Bench's bounds scaled to a render `image_width` pixels wide with horizontal FOV `hfov` radians."""
        if image_width <= 0:
            raise ValueError(f"image_width must be > 0 pixels, got {image_width!r}")
        f = (image_width / 2) / math.tan(hfov / 2)
        scale = (f / _EVT_FOCAL) ** 2
        # Rounded so that tan(pi/4) != 1 in floating point does not move a bound by a pixel.
        return cls(round(_EVT_PIXELS[0] * scale, 6), round(_EVT_PIXELS[1] * scale, 6))

    def visible(self, pixels: float) -> bool:
        return self.min_pixels <= pixels <= self.max_pixels


@dataclass
class EpisodeResult:
    outcome: str  # one of OUTCOMES
    success: bool
    collided: bool
    steps: int  # executed steps
    following_steps: int
    seed: int | None = None
    split: str | None = None

    @property
    def tracking_rate(self) -> float:
        return self.following_steps / self.steps if self.steps else 0.0


@dataclass
class EpisodeTracker:
    """Streams one episode's steps and decides when and how it ends."""

    rule: VisibilityRule
    wait_steps: int = 10  # steps after the target's route ends (EVT-Bench draws 5-15)
    max_steps: int = MAX_STEPS
    steps: int = 0
    following_steps: int = 0
    beyond_since_following: int = 0
    following: bool = False
    collided: bool = False
    outcome: str | None = None
    history: list[tuple[float, float, bool]] = field(default_factory=list)  # (distance, pixels, following)

    def __post_init__(self) -> None:
        if not (isinstance(self.wait_steps, int) and self.wait_steps >= 0):
            raise ValueError(f"wait_steps must be a non-negative int, got {self.wait_steps!r}")
        if not (isinstance(self.max_steps, int) and self.max_steps > 0):
            raise ValueError(f"max_steps must be a positive int, got {self.max_steps!r}")

    @property
    def done(self) -> bool:
        return self.outcome is not None

    def update(self, distance: float, target_pixels: float, steps_since_target_stopped: int | None) -> bool:
        """Record one executed step; returns True when the episode has ended.

        distance: robot-target distance in metres on the floor plane; target_pixels: the target's pixel
        count in the front camera; steps_since_target_stopped: None while the target walks its route, else
        the steps since it finished.
        """
        if self.done:
            raise RuntimeError(f"episode already ended ({self.outcome}); reset before stepping again")
        self.steps += 1
        self.following = distance <= FOLLOW_DISTANCE and self.rule.visible(target_pixels)
        self.following_steps += int(self.following)
        self.history.append((float(distance), float(target_pixels), self.following))
        if distance < COLLISION_DISTANCE:
            self.collided = True
            self.outcome = "collision"
        elif self._lost(distance):
            self.outcome = "lost"
        elif steps_since_target_stopped is not None and steps_since_target_stopped >= self.wait_steps:
            ok = SUCCESS_RANGE[0] <= distance <= SUCCESS_RANGE[1] and self.following
            self.outcome = "success" if ok else "not_following_at_end"
        elif self.steps >= self.max_steps:
            self.outcome = "success" if self.following else "timeout"
        return self.done

    def _lost(self, distance: float) -> bool:
        if self.following:
            self.beyond_since_following = 0
        elif distance > LOST_DISTANCE:
            self.beyond_since_following += 1
        return self.beyond_since_following > LOST_STEPS

    def result(self, seed: int | None = None, split: str | None = None) -> EpisodeResult:
        if not self.done:
            raise RuntimeError("episode has not ended yet")
        return EpisodeResult(
            self.outcome, self.outcome == "success", self.collided, self.steps, self.following_steps, seed, split
        )


def evaluate_trajectory(
    distances,
    target_pixels,
    target_stop_step: int | None = None,
    wait_steps: int = 10,
    rule: VisibilityRule | None = None,
    max_steps: int = MAX_STEPS,
) -> EpisodeResult:
    """Score a recorded trajectory: per-step distances (m) and target pixel counts; the target's route ends
    at step index `target_stop_step` (None: it never does). Steps after the episode's end are ignored."""
    if len(distances) != len(target_pixels):
        raise ValueError(f"distances ({len(distances)}) and target_pixels ({len(target_pixels)}) must be equally long")
    tracker = EpisodeTracker(rule or VisibilityRule.for_camera(640), wait_steps, max_steps)
    for i, (d, px) in enumerate(zip(distances, target_pixels, strict=True)):
        since = None if target_stop_step is None or i < target_stop_step else i - target_stop_step
        if tracker.update(float(d), float(px), since):
            return tracker.result()
    raise ValueError(f"trajectory of {len(distances)} steps ends before the episode does (no termination reached)")


@dataclass(frozen=True)
class SplitMetrics:
    episodes: int
    sr: float  # success rate, percent
    tr: float  # step-weighted tracking rate, percent
    cr: float  # collision rate, percent
    outcomes: dict[str, int]
    sr_ci95: tuple[float, float]  # Wilson 95% interval of SR, percent


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a rate, in percent. Why: at 10 episodes one episode is 10 points of SR, so a
    figure without its interval invites reading noise as a difference (3 of 10 is compatible with 11-60 %)."""
    if n <= 0:
        raise ValueError(f"wilson_interval: expected n >= 1 episodes, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: expected 0 <= successes <= n ({n}), got {successes}")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return 100.0 * max(0.0, centre - half), 100.0 * min(1.0, centre + half)


def aggregate(results: list[EpisodeResult]) -> SplitMetrics:
    """SR, TR (step weighted) and CR in percent over a split's episodes."""
    if not results:
        raise ValueError("aggregate needs at least one episode result, got none")
    n = len(results)
    steps = sum(r.steps for r in results)
    counts = {o: sum(r.outcome == o for r in results) for o in OUTCOMES}
    return SplitMetrics(
        episodes=n,
        sr=100.0 * sum(r.success for r in results) / n,
        tr=100.0 * sum(r.following_steps for r in results) / max(steps, 1),
        cr=100.0 * sum(r.collided for r in results) / n,
        outcomes=counts,
        sr_ci95=wilson_interval(sum(r.success for r in results), n),
    )
