"""The MuJoCo world of one episode: people walking, the robot base moving with contacts, offscreen renders.

Everything is kinematic: walkers and the robot write joint positions, `mj_kinematics` places the bodies,
`mj_collision` finds contacts, and the renderer draws the robot's cameras. There is no dynamics step.
The robot cannot enter walls or obstacles: a motion whose end pose touches one is cut back (see
`move_robot`). Touching a person is recorded but does not block (people are not pushed either).
"""

from __future__ import annotations

import math
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen on a headless machine (Mesa's EGL); set before import
import mujoco  # noqa: E402

from .episodes import EpisodeSpec  # noqa: E402
from .geometry import CameraRig, rot_z  # noqa: E402
from .humanoid import JOINTS, SITES, person_dims  # noqa: E402
from .mjcf import ROBOT_BODY, ROBOT_GEOM, scene_mjcf  # noqa: E402
from .render import ViewRenderer  # noqa: E402
from .walker import Walker  # noqa: E402

YIELD_DISTANCE = 1.0  # metres between a walker and the robot ahead of it at which the walker waits


class World:
    """Holds the compiled model, the renderer and the motion state of one episode."""

    def __init__(self, spec: EpisodeSpec, rig: CameraRig):
        self.spec, self.rig = spec, rig
        self.model = mujoco.MjModel.from_xml_string(scene_mjcf(spec.scene, [p.appearance for p in spec.people], rig))
        self.data = mujoco.MjData(self.model)
        m = self.model
        jadr = m.jnt_qposadr
        self._robot_q = np.array([jadr[m.joint(f"robot_{n}").id] for n in ("x", "y", "yaw")])
        self._person_q = np.array([[jadr[m.joint(f"p{i}_{n}").id] for n in JOINTS] for i in range(len(spec.people))])
        self._sites = np.array([[m.site(f"p{i}_site_{n}").id for n in SITES] for i in range(len(spec.people))])
        self.robot_body = m.body(ROBOT_BODY).id
        self.robot_geom = m.geom(ROBOT_GEOM).id
        # Which person (0 = target) each geom belongs to; -1 for everything else. Indexed by geom id.
        self.geom_person = np.full(m.ngeom + 1, -1, dtype=np.int32)
        for i in range(len(spec.people)):
            root = m.body(f"p{i}_root").id
            for g in range(m.ngeom):
                if m.body_rootid[m.geom_bodyid[g]] == root:
                    self.geom_person[g] = i
        self._cams = [m.camera(f"view{v}").id for v in range(rig.views)]
        self.renderer = ViewRenderer(m, rig.image_size, self._cams, self.geom_person)
        self.walkers = [Walker(p.route, p.speed, p.appearance.height) for p in spec.people]
        self.dims = [person_dims(p.appearance) for p in spec.people]
        self.robot_pose = np.zeros(3)  # (x, y, yaw) world metres / radians
        self._ray_geom = np.zeros(1, dtype=np.int32)
        self.sync()

    def close(self) -> None:
        self.renderer.close()

    # --- state ------------------------------------------------------------------------------------------
    def sync(self) -> None:
        """Write every joint from the motion state and place the bodies (and cameras)."""
        q = self.data.qpos
        q[self._robot_q] = self.robot_pose
        for w, idx in zip(self.walkers, self._person_q, strict=True):
            q[idx] = w.qpos()
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def step_people(self, dt: float) -> None:
        """Advance every walker `dt` seconds. A walker yields (waits) while the robot stands within
        YIELD_DISTANCE ahead of it, inside +-60 deg of its walking direction, as a pedestrian would."""
        r = self.robot_pose[:2]
        for w in self.walkers:
            d = r - w.pos
            dist = float(np.linalg.norm(d))
            ahead = dist < YIELD_DISTANCE and float(np.dot(w.heading_vector(), d)) > 0.5 * dist
            w.step(dt, blocked=ahead)

    def target_pose(self) -> np.ndarray:
        w = self.walkers[0]
        return np.array([w.pos[0], w.pos[1], w.yaw])

    # --- robot motion and contacts -----------------------------------------------------------------------
    def contacts_at(self, pose: np.ndarray) -> tuple[bool, bool]:
        """(touches a wall or obstacle, touches a person) for the robot at `pose`; people as they stand now."""
        self.data.qpos[self._robot_q] = pose
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_collision(self.model, self.data)
        static = person = False
        for c in self.data.contact[: self.data.ncon]:
            other = c.geom2 if c.geom1 == self.robot_geom else c.geom1 if c.geom2 == self.robot_geom else -1
            if other < 0:
                continue
            if self.geom_person[other] >= 0:
                person = True
            else:
                static = True
        return static, person

    def move_robot(self, vx: float, vy: float, yaw_rate: float, dt: float, substeps: int) -> tuple[bool, bool]:
        """Integrate a robot-frame velocity (m/s, m/s, rad/s) for `dt` seconds in `substeps` steps.

        A substep whose end pose touches a wall or obstacle is retried with only its x or only its y world
        displacement (sliding along the wall), else the translation is dropped and only the rotation kept.
        Returns (hit a wall or obstacle, touched a person) during the motion.
        """
        h = dt / substeps
        hit_static = hit_person = False
        pose = self.robot_pose.copy()
        for _ in range(substeps):
            yaw = pose[2] + yaw_rate * h
            mid = pose[2] + yaw_rate * h / 2  # midpoint heading for the translation
            dxy = rot_z(mid)[:2, :2] @ np.array([vx, vy]) * h
            moved = False
            for cand in (dxy, np.array([dxy[0], 0.0]), np.array([0.0, dxy[1]]), np.zeros(2)):
                trial = np.array([pose[0] + cand[0], pose[1] + cand[1], yaw])
                static, person = self.contacts_at(trial)
                hit_person |= person
                if not static:
                    pose = trial
                    moved = True
                    break
                hit_static = True
            if not moved:  # even rotating in place touches (should not happen from a free pose): hold still
                break
        self.robot_pose = np.array([pose[0], pose[1], math.atan2(math.sin(pose[2]), math.cos(pose[2]))])
        self.sync()
        return hit_static, hit_person

    # --- rendering ----------------------------------------------------------------------------------------
    def render(
        self, rgb: bool = True, seg_views: tuple[int, ...] = (0,)
    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(RGB frames uint8 [v, h, w, 3] of every view or None, person index int32 [len(seg_views), h, w] or
        None) as the robot's cameras see now. Person index: 0 target, k person k, -1 none."""
        return self.renderer.render(self.data, rgb, seg_views)

    def person_segmentation(self, view: int) -> np.ndarray:
        """Per-pixel person index int32 [h, w] (0 = target, -1 = no person) in `view`."""
        return self.renderer.render(self.data, False, (view,))[1][0]

    # --- the target's geometry (for prompts and the teacher's labels) -------------------------------------
    def keypoints(self, person: int = 0) -> np.ndarray:
        """Seven approximate keypoints [7, 3] in world metres: head, shoulders, torso, hips, lower body."""
        p = self.data.site_xpos[self._sites[person]]  # [8, 3] in SITES order
        return np.concatenate([p[:6], p[6:8].mean(axis=0, keepdims=True)], axis=0)

    def cuboid(self, person: int = 0) -> np.ndarray:
        """The eight corners [8, 3] of a coarse upright cuboid around a person (world metres), as the paper's
        box prompt uses; wide and deep enough to hold swinging arms and legs."""
        w, d = self.walkers[person], self.dims[person]
        top = d["height"] + (0.06 if self.spec.people[person].appearance.hat else 0.0)
        hx, hy = d["half_depth"] + 0.15, d["half_width"] + 0.03
        local = np.array([[sx * hx, sy * hy, z] for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, top)])
        return local @ rot_z(w.yaw).T + np.array([w.pos[0], w.pos[1], 0.0])

    def torso_point(self, person: int = 0) -> np.ndarray:
        """A conservative torso point (world metres) relative to the person's base: centre of the chest."""
        w, d = self.walkers[person], self.dims[person]
        return np.array([w.pos[0], w.pos[1], 0.65 * d["height"]])

    def keypoint_visibility(self, person: int = 0) -> np.ndarray:
        """Per view: is any of the seven keypoints inside the frustum and unoccluded? bool [v].

        Occlusion: a ray from the camera centre to the keypoint must first hit the person itself (or nothing
        before the keypoint). The robot's own body is excluded from the ray test.
        """
        kps = self.keypoints(person)
        out = np.zeros(self.rig.views, dtype=bool)
        s = self.rig.image_size
        for v in range(self.rig.views):
            uv, z = self.rig.project(self.robot_pose, v, kps)
            inside = (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] < s) & (uv[:, 1] >= 0) & (uv[:, 1] < s)
            if not inside.any():
                continue
            _, c = self.rig.camera_in_world(self.robot_pose, v)
            for k in np.nonzero(inside)[0]:
                vec = kps[k] - c
                dist = float(np.linalg.norm(vec))
                hit = mujoco.mj_ray(self.model, self.data, c, vec / dist, None, 1, self.robot_body, self._ray_geom)
                if hit < 0 or hit >= dist - 1e-3 or self.geom_person[self._ray_geom[0]] == person:
                    out[v] = True
                    break
        return out
