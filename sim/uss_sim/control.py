"""Waypoints to a velocity command: the same rule the server applies (docs/ARCHITECTURE.md).

    (vx, vy) = w_0 / h,   yaw_rate = atan2(y_{M-1}, x_{M-1}) / h,   h = waypoint_dt (0.5 s)

Waypoints are (x, y) metres in the current robot frame (+x forward, +y left); the command is robot frame,
m/s and rad/s (+yaw counter-clockwise). The simulator applies its own velocity limits afterwards.
"""

from __future__ import annotations

import math

import numpy as np

WAYPOINT_DT = 0.5  # seconds between waypoints; model_config.USSConfig.waypoint_dt
NUM_WAYPOINTS = 10  # model_config.USSConfig.num_waypoints


def waypoints_to_velocity(waypoints: np.ndarray, horizon: float = WAYPOINT_DT) -> tuple[float, float, float]:
    """(vx, vy, yaw_rate) from waypoints [m, 2] (robot frame, metres)."""
    w = np.asarray(waypoints, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != 2 or w.shape[0] < 1:
        raise ValueError(f"waypoints must have shape [m, 2] with m >= 1, got {list(w.shape)}")
    if not np.all(np.isfinite(w)):
        raise ValueError("waypoints must be finite metres, got NaN or inf")
    if horizon <= 0:
        raise ValueError(f"horizon must be > 0 seconds, got {horizon!r}")
    return float(w[0, 0] / horizon), float(w[0, 1] / horizon), float(math.atan2(w[-1, 1], w[-1, 0]) / horizon)
