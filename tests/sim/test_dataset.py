"""The dataset writer's episodes (`uss_sim.dataset`) read back as documented in sim/README.md."""

import numpy as np
import pytest
from uss_sim import SimRobot
from uss_sim.dataset import load_episode, record_episode, write_episode


def test_dataset_episode_round_trip(tmp_path):
    robot = SimRobot(views=3, image_size=64, max_steps=12, segment_views=True)
    try:
        ep = record_episode(robot, seed=3, split="dt", noise=0.3)
    finally:
        robot.close()
    path = write_episode(tmp_path / "dt_000003.npz", ep)
    got = load_episode(path)
    t = got["frames"].shape[0]
    assert got["frames"].shape == (t, 3, 64, 64, 3) and got["frames"].dtype == np.uint8 and 1 <= t <= 12
    assert got["waypoints"].shape == (t, 10, 2) and np.all(np.isfinite(got["waypoints"]))
    assert got["visibility"].shape == (t, 3) and got["visibility"][0, 0]  # the target starts in the front view
    assert got["commands"].shape == (t, 3) and got["intrinsics"].shape == (3, 4) and got["poses"].shape == (3, 7)
    assert got["prompt_mask"].shape == (64, 64) and got["prompt_mask"].sum() > 0
    assert got["prompt_text"] and got["meta"]["split"] == "dt" and got["meta"]["num_waypoints"] == 10
    # Waypoints are the robot's future positions in its own frame: the first lies within one 0.5 s step
    # of the base's top speed (1 m/s), and the labelled commands obey the base's limits.
    assert np.all(np.linalg.norm(got["waypoints"][:, 0], axis=-1) <= 0.5 + 1e-3)
    assert np.all(np.abs(got["commands"][:, 0]) <= 1.0 + 1e-6)


def test_dataset_rejects_negative_noise():
    robot = SimRobot(views=1, image_size=64, max_steps=5)
    try:
        with pytest.raises(ValueError, match="noise must be >= 0"):
            record_episode(robot, 0, "stt", noise=-1.0)
    finally:
        robot.close()
