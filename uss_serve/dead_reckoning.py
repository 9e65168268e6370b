"""SE(2) dead reckoning: where points of an earlier robot frame lie in the robot frame now.

The fallback step (every view's presence below the threshold) keeps following the previous plan; that plan
was written in the robot frame of the previous step, so it is moved into the current one by the command the
robot was told to drive in between.

Robot frame: +x forward, +y left, +yaw counter-clockwise; metres, seconds, radians.
"""

from __future__ import annotations

import math

import numpy as np


def dead_reckon(points: np.ndarray, command, dt: float) -> np.ndarray:
    """Points [k, 2] of the robot frame of dt seconds ago, in the robot frame now.

    The robot is taken to have driven `command` = (vx m/s, vy m/s, yaw rate rad/s), constant, for dt seconds
    (exact SE(2) integration); a point p of the old frame is R(-dtheta) (p - d) in the new one.
    """
    vx, vy, wz = (float(c) for c in command)
    theta = wz * dt
    if abs(wz) < 1e-9:
        dx, dy = vx * dt, vy * dt
    else:
        dx = (vx * math.sin(theta) - vy * (1 - math.cos(theta))) / wz
        dy = (vx * (1 - math.cos(theta)) + vy * math.sin(theta)) / wz
    c, s = math.cos(theta), math.sin(theta)
    rel = np.asarray(points, np.float64) - np.array([dx, dy])
    return np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], axis=1)
