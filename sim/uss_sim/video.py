"""Episode videos: the robot's views with the prompt, predicted waypoints and presence drawn on, and a
top-down map. Written as mp4 (H.264 through imageio-ffmpeg's bundled ffmpeg) or GIF (Pillow) by extension.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from .geometry import VIEW_NAMES, robot_to_world_xy
from .policies import Action
from .sim_robot import SimRobot

SCALE = 2  # upscaling of each view for legibility
MAP_PX = 256  # height of the top-down map, pixels
_GREEN, _RED, _YELLOW, _CYAN, _WHITE = (60, 220, 60), (230, 40, 40), (250, 220, 40), (40, 220, 230), (255, 255, 255)


class VideoRecorder:
    """Collects one composite RGB frame per step; `write(path)` encodes them."""

    def __init__(self, prompt_type: str, policy: str, fps: float = 10.0, max_frames: int = 400):
        self.prompt_type, self.policy, self.fps, self.max_frames = prompt_type, policy, fps, max_frames
        self.frames: list[np.ndarray] = []

    def add(self, robot: SimRobot, action: Action | None) -> None:
        if len(self.frames) >= self.max_frames:
            return
        views = robot.frames()
        s = robot.rig.image_size * SCALE
        panels = [cv2.resize(v, (s, s), interpolation=cv2.INTER_NEAREST) for v in views]
        p = robot.prompts
        step = robot.step_count
        if step < 15:  # the prompt as given on the first frame, shown for 1.5 s
            self._draw_prompt(panels[p.view], p)
        if action is not None:
            if action.waypoints is not None:
                self._draw_waypoints(panels, robot, action.waypoints)
            if action.box is not None:
                b = (action.box * SCALE).astype(int)
                cv2.rectangle(panels[0], (b[0], b[1]), (b[2], b[3]), _CYAN, 1)
            for v, panel in enumerate(panels):
                label = VIEW_NAMES[v] if robot.views == 3 else "front"
                if action.presence is not None:
                    pr = float(action.presence[v])
                    colour = _GREEN if pr >= 0.5 else _RED
                    cv2.rectangle(panel, (4, s - 10), (4 + int((s - 8) * pr), s - 4), colour, -1)
                    label += f" p={pr:.2f}"
                cv2.putText(panel, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, _WHITE, 1, cv2.LINE_AA)
        top = np.concatenate(panels, axis=1)
        mp = self._map(robot, action, MAP_PX)
        width = max(top.shape[1], mp.shape[1])
        canvas = np.zeros((s + MAP_PX + 40, width, 3), dtype=np.uint8)
        canvas[:s, : top.shape[1]] = top
        canvas[s + 40 :, : mp.shape[1]] = mp
        info = robot.info()
        text1 = (
            f"{self.policy} | {self.prompt_type}: {p.text if self.prompt_type == 'text' else self.prompt_type} prompt"
        )
        text2 = (
            f"step {step}  d={info['distance']:.2f} m  {'following' if info['following'] else 'not following'}"
            f"  cmd=({info['command'][0]:+.2f}, {info['command'][1]:+.2f}, {info['command'][2]:+.2f})"
        )
        if info["outcome"]:
            text2 += f"  -> {info['outcome']}"
        cv2.putText(canvas, text1[:110], (4, s + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, _WHITE, 1, cv2.LINE_AA)
        cv2.putText(canvas, text2, (4, s + 32), cv2.FONT_HERSHEY_SIMPLEX, 0.4, _WHITE, 1, cv2.LINE_AA)
        self.frames.append(canvas)

    @staticmethod
    def _draw_prompt(panel: np.ndarray, p) -> None:
        b = (p.box * SCALE).astype(int)
        cv2.rectangle(panel, (b[0], b[1]), (b[2], b[3]), _YELLOW, 1)
        contours, _ = cv2.findContours(
            cv2.resize(p.mask.astype(np.uint8), None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_NEAREST),
            cv2.RETR_EXTERNAL,
            cv2.CHAIN_APPROX_SIMPLE,
        )
        cv2.drawContours(panel, contours, -1, _GREEN, 1)
        pt = (p.point * SCALE).astype(int)
        cv2.drawMarker(panel, (int(pt[0]), int(pt[1])), _RED, cv2.MARKER_CROSS, 10, 2)

    @staticmethod
    def _draw_waypoints(panels: list[np.ndarray], robot: SimRobot, waypoints: np.ndarray) -> None:
        """Waypoints are floor points in the robot frame; project them into every view they fall in."""
        world_xy = robot_to_world_xy(robot.world.robot_pose, np.asarray(waypoints, dtype=np.float64))
        pts = np.concatenate([world_xy, np.zeros((len(world_xy), 1))], axis=1)
        for v, panel in enumerate(panels):
            uv, z = robot.rig.project(robot.world.robot_pose, v, pts)
            prev = None
            for k in range(len(uv)):
                if z[k] <= 0.1:
                    prev = None
                    continue
                q = (int(uv[k, 0] * SCALE), int(uv[k, 1] * SCALE))
                if prev is not None:
                    cv2.line(panel, prev, q, _CYAN, 1, cv2.LINE_AA)
                cv2.circle(panel, q, 2, _CYAN, -1)
                prev = q

    @staticmethod
    def _map(robot: SimRobot, action: Action | None, height: int) -> np.ndarray:
        scene = robot.spec.scene
        k = height / scene.depth  # pixels per metre
        w = int(scene.width * k)
        img = np.full((height, w, 3), 40, dtype=np.uint8)
        free = (scene.nav.clearance > 0).astype(np.uint8) * 160
        img[:] = cv2.resize(free, (w, height), interpolation=cv2.INTER_NEAREST)[::-1, :, None]

        def px(p):  # world metres -> map pixels (y up)
            return int(p[0] * k), int(height - p[1] * k)

        for i, walker in enumerate(robot.world.walkers):
            colour = _RED if i == 0 else (_YELLOW if i == robot.spec.twin else (90, 90, 250))
            cv2.circle(img, px(walker.pos), max(2, int(0.25 * k)), colour, -1)
        pose = robot.world.robot_pose
        tip = pose[:2] + 0.5 * np.array([math.cos(pose[2]), math.sin(pose[2])])
        cv2.circle(img, px(pose[:2]), max(2, int(0.25 * k)), _GREEN, -1)
        cv2.line(img, px(pose[:2]), px(tip), _GREEN, 2)
        if action is not None and action.waypoints is not None:
            for q in robot_to_world_xy(pose, np.asarray(action.waypoints, dtype=np.float64)):
                cv2.circle(img, px(q), 2, _CYAN, -1)
        return img

    def write(self, path: str | Path) -> Path:
        path = Path(path)
        if not self.frames:
            raise ValueError("no frames recorded: nothing to write")
        path.parent.mkdir(parents=True, exist_ok=True)
        h = max(f.shape[0] for f in self.frames)
        w = max(f.shape[1] for f in self.frames)
        h, w = h + h % 2, w + w % 2  # H.264 with yuv420p needs even sizes
        frames = [np.pad(f, ((0, h - f.shape[0]), (0, w - f.shape[1]), (0, 0))) for f in self.frames]
        suffix = path.suffix.lower()
        if suffix == ".gif":
            from PIL import Image

            images = [Image.fromarray(f) for f in frames]
            images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / self.fps), loop=0)
        elif suffix == ".mp4":
            import imageio_ffmpeg

            writer = imageio_ffmpeg.write_frames(
                str(path), (w, h), fps=self.fps, codec="libx264", pix_fmt_out="yuv420p", quality=7, macro_block_size=2
            )
            writer.send(None)
            for f in frames:
                writer.send(np.ascontiguousarray(f))
            writer.close()
        else:
            raise ValueError(f"video path must end in .mp4 or .gif, got {str(path)!r}")
        return path
