"""The velocity rule and its limits: the one place a plan of waypoints becomes a velocity command.

The rule itself is the Rust core's (`uss_serve.core.waypoints_to_velocity`, documented in `_core.pyi`):

    (vx, vy) = w_0 / h,   yaw_rate = atan2(y_{M-1}, x_{M-1}) / h,   h = the waypoint spacing (0.5 s)

then each axis clamped to its limit and, with a previous command and a time step, the change capped by the
acceleration limits. The server, the simulator's teacher and every baseline call `plan_to_velocity`, so a
policy is always executed the way the server would execute it.

Robot frame: +x forward, +y left, +yaw counter-clockwise; metres, seconds, radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uss_serve import core


@dataclass(frozen=True)
class VelocityLimits:
    """Limits of the velocity command, robot frame (+x forward, +y left, +yaw counter-clockwise).

    Defaults suit a Unitree G1 walking indoors (and are the simulated base's). Accelerations are None (off)
    unless set.
    """

    max_forward: float = 1.0  # m/s, +x
    max_backward: float = 0.3  # m/s, magnitude of -x
    max_lateral: float = 0.5  # m/s, |y|
    max_yaw_rate: float = 1.0  # rad/s, |yaw rate|
    max_linear_accel: float | None = None  # m/s^2 on (vx, vy), applied against the previous command
    max_yaw_accel: float | None = None  # rad/s^2

    def __post_init__(self) -> None:
        for name in ("max_forward", "max_backward", "max_lateral", "max_yaw_rate"):
            value = getattr(self, name)
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        for name in ("max_linear_accel", "max_yaw_accel"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be > 0 or unset, got {value!r}")

    def clamp(self, vx: float, vy: float, yaw_rate: float) -> tuple[np.ndarray, bool]:
        """A command saturated per axis as a base with these speed limits executes it, and whether it was."""
        cmd = np.array(
            [
                np.clip(vx, -self.max_backward, self.max_forward),
                np.clip(vy, -self.max_lateral, self.max_lateral),
                np.clip(yaw_rate, -self.max_yaw_rate, self.max_yaw_rate),
            ]
        )
        return cmd, bool(np.any(cmd != np.array([vx, vy, yaw_rate])))


def plan_to_velocity(
    plan: np.ndarray,
    horizon_s: float,
    limits: VelocityLimits,
    previous: tuple[float, float, float] | np.ndarray | None = None,
    dt: float | None = None,
) -> np.ndarray:
    """f64 [3] (vx m/s, vy m/s, yaw rate rad/s) from a plan [k, 2] (robot frame, metres); zeros for an empty
    plan (nothing left to follow: stand still). `previous` and `dt` (seconds since it) engage the
    acceleration limits; without them only the speed limits apply."""
    plan = np.asarray(plan, np.float64)
    if len(plan) == 0:
        return np.zeros(3)
    command = core.waypoints_to_velocity(
        plan,
        horizon_s,
        max_forward=limits.max_forward,
        max_backward=limits.max_backward,
        max_lateral=limits.max_lateral,
        max_yaw_rate=limits.max_yaw_rate,
        previous=None if previous is None else tuple(float(c) for c in previous),
        dt=dt,
        max_linear_accel=limits.max_linear_accel,
        max_yaw_accel=limits.max_yaw_accel,
    )
    return np.asarray(command, np.float64)
