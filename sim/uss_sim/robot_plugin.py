"""`uss-robot --source sim --controller sim`: the simulator as the robot client's camera and robot.

Registered in `sim/pyproject.toml` under the robot client's entry-point group `uss_client.sources` (see
`uss_client.plugins`), so the client finds this module without importing the simulator by name.

One `SimRig` holds a `SimRobot`. Its source renders the robot's views; its controller stores the latest
command, and each read after the first advances the world by one 0.1 s control step under that command, as a
real robot would keep executing its last velocity. Timestamps are simulated seconds, so a slow server does not
change what the simulated robot does between two frames; freshness for the watchdog is still the wall clock.
The episode's prompts (all four types) come from the simulator.
"""

from __future__ import annotations

import time

import numpy as np
from uss_client.controllers import Controller
from uss_client.sources import Capture, EndOfStream, FrameSource

from .sim_robot import CONTROL_DT, SimRobot
from .wire_prompt import protocol_prompt


class SimRig:
    """The `sim` rig: one simulated episode (seed, split) with `views` cameras rendering `image_size` px squares."""

    def __init__(self, seed: int = 0, split: str = "stt", views: int = 3, image_size: int = 128) -> None:
        self.control_dt = CONTROL_DT  # seconds of simulated time per control step
        self.robot = SimRobot(views=views, image_size=image_size)
        self.observation = self.robot.reset(seed=seed, split=split)
        self.command = (0.0, 0.0, 0.0)  # m/s, m/s, rad/s, robot frame

    def source(self) -> SimSource:
        return SimSource(self)

    def controller(self) -> SimController:
        return SimController(self)

    def prompt(self, kind: str) -> dict:
        """The episode's first-frame prompt of one type, as a protocol prompt (plain lists for coordinates)."""
        return protocol_prompt(self.observation.prompts, kind)

    def close(self) -> None:
        self.robot.close()


class SimSource(FrameSource):
    name = "sim"
    same_thread = True  # MuJoCo's EGL context belongs to the thread that created the renderer

    def __init__(self, rig: SimRig) -> None:
        super().__init__(rig.robot.views)
        self.rig = rig
        self.intrinsics = np.asarray(rig.robot.intrinsics, np.float32)
        self.poses = np.asarray(rig.robot.poses, np.float32)

    def read(self) -> Capture:
        robot = self.rig.robot
        if self._count > 0:
            if robot.done:
                raise EndOfStream(f"simulated episode ended: {robot.result()}")
            robot.apply(*self.rig.command)
        frames = [np.ascontiguousarray(f) for f in robot.frames()]
        capture = Capture(frames, robot.step_count * self.rig.control_dt, time.monotonic(), self._count)
        self._count += 1
        return capture

    def close(self) -> None:
        self.rig.close()


class SimController(Controller):
    name = "sim"

    def __init__(self, rig: SimRig) -> None:
        self.rig = rig

    def move(self, vx: float, vy: float, yaw_rate: float) -> None:
        self.rig.command = (vx, vy, yaw_rate)
