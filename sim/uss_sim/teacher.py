"""The teacher tracker of the USS paper (appendix A): privileged state in, waypoint and visibility labels out.

At each step:
 1. following point: `follow_distance` behind the target along its walking direction; when the target
    stands still, on the line from the target to the robot at the current distance clamped into
    [1.5, 2.2] m (so the robot neither circles nor closes in on a standing person). Moved to the nearest free
    spot if it lies in an obstacle.
 2. short-horizon path from the robot to that point on the free space (straight when in line of sight,
    else A* on the clearance grid; from the nearest spot with clearance when the robot stands too close to
    a wall), extended by the target's predicted motion (constant velocity);
 3. rollout over M * waypoint_dt seconds in 0.1 s steps: the robot advances along the path at the target's
    speed (velocity matching) plus `catch_up` times the arc-length gap to the moving following point,
    never passing it, capped by what the base's limits allow in that direction while its heading turns
    towards the target at the yaw-rate limit (so a label is a motion the robot can make);
 4. collision-aware steering: rollout positions are pushed away from people's predicted positions (1.0 m
    from the target, 0.7 m from others) where the push stays in free space;
 5. labels: the positions at waypoint_dt, 2 waypoint_dt, ... in the current robot frame, and per view
    whether any of the target's seven keypoints is in the frustum and unoccluded.

The velocity rule takes the yaw rate from the bearing of the last waypoint. The rollout's last position
(5 s ahead) lies where the target will have *walked*, which a camera cannot see, so the label's last
waypoint is turned to the target's current bearing (its distance kept, at least 0.3 m): the yaw rate is then
a proportional servo on where the target is now, which a model can read off the frame, and which keeps the
target nearer the centre of the front camera (held-out seeds 1000000.., 10 episodes at 128 px: STT SR 1.0 /
TR 0.99 vs 1.0 / 0.91 with the rollout's own last position, DT 0.9 / 0.89 vs 0.8 / 0.74). The other
waypoints, and so (vx, vy), are the rollout's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from uss_serve.model_config import NUM_WAYPOINTS, WAYPOINT_DT
from uss_serve.velocity import VelocityLimits, plan_to_velocity

from .geometry import world_to_robot_xy
from .mjcf import ROBOT_RADIUS
from .navgrid import path_length, point_along
from .world import World

ROLLOUT_DT = 0.1  # seconds


def face_target(waypoints: np.ndarray, target: np.ndarray, min_reach: float = 0.3) -> np.ndarray:
    """`waypoints` [m, 2] with the last one turned to the bearing of `target` (robot frame, metres), at its own
    distance or `min_reach` metres, whichever is larger (a last waypoint at the origin has no bearing)."""
    out = np.array(waypoints, dtype=np.float64)
    bearing = math.atan2(float(target[1]), float(target[0]))
    reach = max(float(np.linalg.norm(out[-1])), min_reach)
    out[-1] = (reach * math.cos(bearing), reach * math.sin(bearing))
    return out


@dataclass
class TeacherPlan:
    waypoints: np.ndarray  # f32 [m, 2], current robot frame, metres
    follow_point: np.ndarray  # world (x, y)
    visibility: np.ndarray  # bool [v]


@dataclass
class Teacher:
    follow_distance: float = 1.8  # metres behind a walking target
    num_waypoints: int = NUM_WAYPOINTS
    waypoint_dt: float = WAYPOINT_DT  # seconds
    max_speed: float = 1.0  # m/s along the path (the robot's forward limit)
    catch_up: float = 0.8  # 1/s: extra speed per metre of gap to the following point
    target_keepout: float = 1.0  # metres the rollout keeps from the target
    person_keepout: float = 0.7  # metres from other people
    clearance: float = ROBOT_RADIUS + 0.1  # metres from walls for planning
    limits: VelocityLimits = field(default_factory=VelocityLimits)  # the base's velocity limits
    _nav: object = None  # the scene's NavGrid while planning

    def plan(self, world: World) -> TeacherPlan:
        nav = self._nav = world.spec.scene.nav
        r0 = world.robot_pose[:2].copy()
        tw = world.walkers[0]
        p, v = tw.pos.copy(), tw.velocity.copy()
        speed = float(np.linalg.norm(v))
        follow = self._follow_point(r0, p, tw.heading_vector(), speed)
        if not nav.is_free(follow[0], follow[1], self.clearance):
            follow = nav.nearest_free(follow, self.clearance, 1.5)
            follow = r0.copy() if follow is None else follow
        path = self._path(nav, r0, follow)
        horizon = self.num_waypoints * self.waypoint_dt
        base_len = path_length(path)
        # The following point moves with the target: extend the path along the predicted motion while free.
        ahead = follow + v * horizon
        if speed > 0.05:
            n = 10
            for k in range(n, 0, -1):
                cand = follow + (ahead - follow) * k / n
                if nav.line_of_sight(follow, cand, self.clearance):
                    path = path + [cand]
                    break
        total_len = path_length(path)
        others = [(w.pos.copy(), w.velocity.copy(), self.person_keepout) for w in world.walkers[1:]]
        people = [(p, v, self.target_keepout)] + others
        positions = self._rollout(nav, path, base_len, total_len, speed, people, horizon, world.robot_pose[2])
        wp_world = positions[np.arange(1, self.num_waypoints + 1) * round(self.waypoint_dt / ROLLOUT_DT) - 1]
        wp = face_target(world_to_robot_xy(world.robot_pose, wp_world), world_to_robot_xy(world.robot_pose, p[None])[0])
        return TeacherPlan(wp.astype(np.float32), follow, world.keypoint_visibility(0))

    def _path(self, nav, start: np.ndarray, goal: np.ndarray) -> list[np.ndarray]:
        """Polyline from the robot to the following point over the free space. A robot inside a wall's
        planning margin (pushed there by command noise, a person or a corner) first steps to the nearest spot
        with full clearance: planning from where it stands would find no path, and the straight line that
        remained pressed it into the wall while the target walked away."""
        entry = start
        if not nav.is_free(start[0], start[1], self.clearance):
            free = nav.nearest_free(start, self.clearance, 1.0)
            if free is not None:
                entry = np.asarray(free, dtype=np.float64)
        path = nav.astar(entry, goal, self.clearance)
        if path and entry is not start:
            path = [start, *path]
        return path or [start, goal]

    def _follow_point(self, robot: np.ndarray, target: np.ndarray, heading: np.ndarray, speed: float) -> np.ndarray:
        away = robot - target
        dist = float(np.linalg.norm(away))
        toward = away / dist if dist > 1e-6 else -heading
        moving = target - self.follow_distance * heading
        # A target walking towards the robot: step to the side of its walking line instead of crossing it.
        normal = np.array([-heading[1], heading[0]])
        side = target + (1.0 if float(np.dot(normal, away)) >= 0 else -1.0) * 1.6 * normal
        approach = float(np.clip((float(np.dot(heading, toward)) - 0.2) / 0.3, 0.0, 1.0))
        moving = (1 - approach) * moving + approach * side
        hold = target + float(np.clip(dist, 1.5, 2.2)) * toward
        if self._nav is not None and approach > 0 and not self._nav.is_free(side[0], side[1], self.clearance):
            # No room beside its line (a corridor): back off along the line instead.
            moving = (1 - approach) * (target - self.follow_distance * heading) + approach * hold
        alpha = float(np.clip((speed - 0.1) / 0.3, 0.0, 1.0))  # 0 standing .. 1 walking at >= 0.4 m/s
        return alpha * moving + (1 - alpha) * hold

    def _speed_cap(self, direction: np.ndarray, heading: float) -> float:
        """Fastest speed (m/s) along a world direction that the base's limits allow at body heading `heading`."""
        norm = float(np.linalg.norm(direction))
        if norm < 1e-9:
            return self.max_speed
        rel = math.atan2(direction[1], direction[0]) - heading
        c, s = math.cos(rel), math.sin(rel)
        lim = self.limits
        cap = self.max_speed
        if c > 1e-6:
            cap = min(cap, lim.max_forward / c)
        elif c < -1e-6:
            cap = min(cap, lim.max_backward / -c)
        if abs(s) > 1e-6:
            cap = min(cap, lim.max_lateral / abs(s))
        return cap

    def _rollout(self, nav, path, base_len, total_len, speed, people, horizon, heading) -> np.ndarray:
        steps = int(round(horizon / ROLLOUT_DT))
        sigma = 0.0
        offset = np.zeros(2)
        out = np.zeros((steps, 2))
        target, target_v = people[0][0], people[0][1]
        here = point_along(path, 0.0)
        for k in range(steps):
            tau = (k + 1) * ROLLOUT_DT
            sigma_f = min(base_len + speed * tau, total_len)  # arc length of the moving following point
            # The base turns towards the target at its yaw limit and moves no faster than its limits allow
            # in the direction of travel at that heading, so the labels are motions the robot can make.
            tq = target + target_v * tau - here
            want = math.atan2(tq[1], tq[0])
            turn = (want - heading + math.pi) % (2 * math.pi) - math.pi
            max_turn = self.limits.max_yaw_rate * ROLLOUT_DT
            heading += float(np.clip(turn, -max_turn, max_turn))
            ahead = point_along(path, min(sigma + 0.1, sigma_f)) - point_along(path, sigma)
            cap = self._speed_cap(ahead, heading)
            rate = float(np.clip(speed + self.catch_up * (sigma_f - sigma), 0.0, cap))
            sigma = min(sigma + rate * ROLLOUT_DT, sigma_f)
            b = point_along(path, sigma)
            pos = b + offset
            push = np.zeros(2)
            for q, qv, keep in people:
                qt = q + qv * tau
                d = pos - qt
                dist = float(np.linalg.norm(d))
                if dist < keep:
                    if dist < 1e-3:
                        d, dist = np.array([-qv[1], qv[0]]) if np.linalg.norm(qv) > 1e-3 else np.array([1.0, 0.0]), 1.0
                    away = d / dist
                    # Step aside of a person walking at us rather than backing up in front of them.
                    side = np.array([-qv[1], qv[0]])
                    if np.linalg.norm(side) > 1e-3 and float(np.dot(away, qv)) > 0.3:
                        side = side / np.linalg.norm(side)
                        away = away + (side if np.dot(side, d) >= 0 else -side)
                        away /= np.linalg.norm(away)
                    push += (keep - dist) * away
            offset = 0.7 * offset + push
            cand = b + offset
            if nav.is_free(cand[0], cand[1], ROBOT_RADIUS + 0.05):
                out[k] = cand
            else:
                offset[:] = 0.0
                out[k] = b
            here = out[k]
        return out

    def act(self, world: World) -> tuple[TeacherPlan, tuple[float, float, float]]:
        """The plan and the command the velocity rule makes of it (the teacher baseline's action)."""
        plan = self.plan(world)
        return plan, tuple(map(float, plan_to_velocity(plan.waypoints, self.waypoint_dt, self.limits)))
