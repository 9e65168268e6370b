"""`uss-sim-bench`: simulation + rendering throughput of one SimRobot on the current core.

Each step moves the people and the robot (with contact checks), renders every view and the front
camera's segmentation (one read-back) and updates the metrics: what `uss-eval` pays per step before any
policy. Run it pinned to one core for the one-core figure: `taskset -c 0 uss-sim-bench`.
"""

from __future__ import annotations

import argparse
import sys
import time

from .sim_robot import SimRobot


def measure(views: int = 3, image_size: int = 128, steps: int = 300, seed: int = 1) -> float:
    """Steps per second over `steps` control steps (episode resets excluded)."""
    robot = SimRobot(views=views, image_size=image_size)
    try:
        robot.reset(seed, "dt")
        robot.apply(0.0, 0.0, 0.0)  # warm the GL pipeline
        busy = 0.0
        for k in range(steps):
            if robot.done:
                seed += 1
                robot.reset(seed, "dt")
            t = time.perf_counter()
            robot.apply(0.3, 0.0, 0.3 if (k // 20) % 2 else -0.3)
            robot.frames()
            busy += time.perf_counter() - t
        return steps / busy
    finally:
        robot.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="uss-sim-bench", description=__doc__.splitlines()[0])
    p.add_argument("--views", type=int, choices=(1, 3), default=3)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--steps", type=int, default=300)
    args = p.parse_args(argv)
    rate = measure(args.views, args.image_size, args.steps)
    print(
        f"{args.views} views at {args.image_size} px + segmentation + simulation: {rate:.1f} steps/s "
        f"({1000 / rate:.2f} ms/step)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
