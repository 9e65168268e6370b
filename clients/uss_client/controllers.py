"""Where velocity commands go: the log, a Unitree G1 (SDK2 Python bindings), or a plugin rig's robot (plugins.py).

A command is (vx m/s, vy m/s, yaw rate rad/s) in the robot frame: +x forward, +y left, +yaw
counter-clockwise. Controllers are called from the watchdog's thread only (watchdog.py), so a slow robot
call never blocks the network loop, and they never see a command outside `CommandLimits`.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass

log = logging.getLogger("uss_robot")


@dataclass(frozen=True)
class CommandLimits:
    """The robot's own bounds, applied after the server's (a server may be configured for another robot)."""

    max_forward: float = 0.8  # m/s, +vx
    max_backward: float = 0.2  # m/s, magnitude of -vx (0 = never reverse)
    max_lateral: float = 0.4  # m/s, |vy|
    max_yaw_rate: float = 1.0  # rad/s, |yaw rate|

    def __post_init__(self) -> None:
        for name in ("max_forward", "max_backward", "max_lateral", "max_yaw_rate"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {value!r}")

    def clamp(self, vx: float, vy: float, yaw_rate: float) -> tuple[float, float, float]:
        """Each axis clamped to its bound; a non-finite value becomes 0 (never guess a speed)."""
        vx, vy, wz = (float(v) if math.isfinite(float(v)) else 0.0 for v in (vx, vy, yaw_rate))
        return (
            min(max(vx, -self.max_backward), self.max_forward),
            min(max(vy, -self.max_lateral), self.max_lateral),
            min(max(wz, -self.max_yaw_rate), self.max_yaw_rate),
        )


class Controller:
    """Base class. `move` executes a command until the next one; `stop` brings the robot to rest."""

    name = "controller"

    def move(self, vx: float, vy: float, yaw_rate: float) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        self.move(0.0, 0.0, 0.0)

    def close(self) -> None:
        pass


class LogController(Controller):
    """Prints and keeps what the robot was told (the default: nothing moves).

    history: (time.monotonic() seconds, vx, vy, yaw rate) of the last `keep` calls; stop() records zeros.
    """

    name = "log"

    def __init__(self, keep: int = 100_000, echo: bool = True) -> None:
        self.history: deque[tuple[float, float, float, float]] = deque(maxlen=keep)
        self.echo = echo

    def move(self, vx: float, vy: float, yaw_rate: float) -> None:
        self.history.append((time.monotonic(), vx, vy, yaw_rate))
        if self.echo:
            log.debug("move vx %+.3f m/s  vy %+.3f m/s  yaw %+.3f rad/s", vx, vy, yaw_rate)

    def stop(self) -> None:
        self.history.append((time.monotonic(), 0.0, 0.0, 0.0))
        if self.echo:
            log.debug("stop")


class UnitreeController(Controller):
    """Unitree G1 locomotion through `unitree_sdk2py` (LocoClient.Move(vx, vy, vyaw)).

    The robot must already stand in its walking mode (the operator does that with the remote); this client
    only sends velocities. Move without continuous mode lasts 1 s on the robot, so even a client killed
    with SIGKILL (no chance to send a stop) leaves the robot walking for at most 1 s.
    """

    name = "unitree"

    def __init__(self, network_interface: str, domain_id: int = 0, rpc_timeout_s: float = 1.0) -> None:
        try:
            from unitree_sdk2py.core.channel import ChannelFactoryInitialize
            from unitree_sdk2py.g1.loco.g1_loco_client import LocoClient
        except ImportError:
            raise RuntimeError(
                "--controller unitree needs the Unitree SDK2 Python bindings (unitree_sdk2py; see "
                "github.com/unitreerobotics/unitree_sdk2_python); use --controller log to run without a robot"
            ) from None
        if not network_interface:
            raise ValueError("--network-interface must name the NIC wired to the robot (e.g. eth0)")
        ChannelFactoryInitialize(domain_id, network_interface)
        self.client = LocoClient()
        self.client.SetTimeout(rpc_timeout_s)
        self.client.Init()

    def move(self, vx: float, vy: float, yaw_rate: float) -> None:
        self.client.Move(vx, vy, yaw_rate)

    def stop(self) -> None:
        self.client.StopMove()
