"""Frames, the camera rig and pinhole projection of the simulated tracker.

Frames and units (the project's conventions, docs/ARCHITECTURE.md):
  world  : +x east, +y north, +z up; metres. The floor is z = 0.
  robot  : +x forward, +y left, +z up; origin on the floor under the cameras; +yaw counter-clockwise.
  camera : OpenCV axes, +z optical axis, +x right, +y down. Poses are camera-in-robot (x, y, z, qw, qx, qy, qz).
  pixels : (u, v) = (column, row), origin at the top-left corner of the top-left pixel.

The rig is the model's (`uss_serve.model_config.default_poses` and `pinhole_intrinsics`: front, left +90 deg,
right -90 deg yaw, 1.2 m high, 90 deg horizontal FOV), so the simulator renders what a served model expects.
"""

from __future__ import annotations

import math

import numpy as np

from uss_serve import model_config as mc

DEFAULT_HFOV = mc.DEFAULT_HFOV
VIEW_NAMES = ("front", "left", "right")


def wrap_angle(a):
    """Angle(s) in radians wrapped into [-pi, pi); floats and numpy arrays alike."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def rot_z(yaw: float) -> np.ndarray:
    """3x3 rotation about +z by `yaw` radians (CCW seen from above)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def check_views(views: int) -> int:
    if views not in (1, 3):
        raise ValueError(f"views must be 1 (front camera) or 3 (front, left, right), got {views!r}")
    return views


def rig_intrinsics(image_size: int, hfov: float = DEFAULT_HFOV) -> np.ndarray:
    """(fx, fy, cx, cy) in pixels of one camera of the rig rendering `image_size` square images."""
    if not isinstance(image_size, int) or image_size < 16:
        raise ValueError(f"image_size must be an int >= 16 pixels, got {image_size!r}")
    if not 0.1 < hfov < math.pi - 0.1:
        raise ValueError(f"hfov must be in (0.1, pi - 0.1) radians, got {hfov!r}")
    return mc.pinhole_intrinsics(image_size, hfov)


def robot_to_world(pose: np.ndarray) -> np.ndarray:
    """4x4 transform world_from_robot for a robot pose (x, y, yaw) in world metres / radians."""
    t = np.eye(4)
    t[:3, :3] = rot_z(float(pose[2]))
    t[:2, 3] = pose[:2]
    return t


def world_to_robot_xy(pose: np.ndarray, points_xy: np.ndarray) -> np.ndarray:
    """World (x, y) points [n, 2] into the robot frame of `pose` (x, y, yaw); or, with poses [n, 3], each point
    [n, 2] into the frame of its own pose."""
    pose = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    d = np.asarray(points_xy, dtype=np.float64) - pose[..., :2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def robot_to_world_xy(pose: np.ndarray, points_xy: np.ndarray) -> np.ndarray:
    """Robot-frame (x, y) points [n, 2] of `pose` into world (x, y)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    p = np.asarray(points_xy, dtype=np.float64)
    return np.stack([c * p[..., 0] - s * p[..., 1] + pose[0], s * p[..., 0] + c * p[..., 1] + pose[1]], axis=-1)


class CameraRig:
    """The robot's cameras: projection of world points into each view's pixels."""

    def __init__(self, views: int, image_size: int, hfov: float = DEFAULT_HFOV):
        self.views = check_views(views)
        self.image_size = image_size
        self.hfov = hfov
        self.intrinsics = np.tile(rig_intrinsics(image_size, hfov), (views, 1))  # f32 [v, 4]
        self.poses = mc.default_poses(check_views(views))  # f32 [v, 7], camera-in-robot
        # robot_from_camera rotations [v, 3, 3] and camera positions in the robot frame [v, 3]
        self.r_robot_cam = np.stack([quat_to_matrix(p[3:]) for p in self.poses.astype(np.float64)])
        self.t_robot_cam = self.poses[:, :3].astype(np.float64)

    def camera_in_world(self, robot_pose: np.ndarray, view: int) -> tuple[np.ndarray, np.ndarray]:
        """(R world_from_camera [3, 3], camera centre in world [3]) for a robot pose (x, y, yaw)."""
        t = robot_to_world(robot_pose)
        return t[:3, :3] @ self.r_robot_cam[view], t[:3, :3] @ self.t_robot_cam[view] + t[:3, 3]

    def project(self, robot_pose: np.ndarray, view: int, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels [n, 2] (u, v) and depths [n] (metres along the optical axis) of world points [n, 3]."""
        r, c = self.camera_in_world(robot_pose, view)
        p_cam = (np.asarray(points_world, dtype=np.float64) - c) @ r  # [n, 3] = R^T (p - c) per row
        fx, fy, cx, cy = self.intrinsics[view].astype(np.float64)
        z = p_cam[:, 2]
        safe = np.where(np.abs(z) < 1e-9, 1e-9, z)
        uv = np.stack([fx * p_cam[:, 0] / safe + cx, fy * p_cam[:, 1] / safe + cy], axis=-1)
        return uv, z

    def mujoco_xyaxes(self, view: int) -> tuple[np.ndarray, np.ndarray]:
        """MuJoCo camera frame axes in the robot body: MuJoCo looks along -z with +y up, so x_mj = x_cv and
        y_mj = -y_cv."""
        r = self.r_robot_cam[view]
        return r[:, 0], -r[:, 1]

    @property
    def fovy_deg(self) -> float:
        """MuJoCo's fovy is vertical; for a square image it equals the horizontal FOV."""
        return math.degrees(self.hfov)
