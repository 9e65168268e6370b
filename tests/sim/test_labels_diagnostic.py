"""`uss-sim-diagnose labels`: on episodes whose label is made from one reading of the state, that reading
explains it and a reading without the needed information does not."""

from __future__ import annotations

import json

import numpy as np
import pytest
from uss_sim.dataset import FORMAT_VERSION, write_episode
from uss_sim.diagnostics.cli import main as diagnose
from uss_sim.diagnostics.labels import knn_predict, measure

DT = 0.1


def _episode(rng: np.random.Generator, label_from: str, steps: int = 80) -> dict:
    """A robot following a walking target at a wandering offset, as a follower does: the target's place in the
    frame says nothing of its walking. The first waypoint's forward offset is the target's forward range
    (label_from "range") or its forward walking speed (label_from "walking"), which the frames show only with
    the robot's own motion."""
    walk = rng.uniform(-1.0, 1.0, size=2)
    time = np.arange(steps) * DT
    target = rng.uniform(-5, 5, size=2) + walk * time[:, None]
    offset = np.array([2.0, 0.0]) + rng.normal(0, 0.05, size=(steps, 2))  # the target as the robot sees it
    robot = np.concatenate([target - offset, np.zeros((steps, 1))], -1)  # heading +x: robot frame = world axes
    waypoints = np.zeros((steps, 10, 2), np.float32)
    if label_from == "range":
        waypoints[:, 0, 0] = offset[:, 0]
    else:
        waypoints[:, 0, 0] = walk[0]
    meta = {"format_version": FORMAT_VERSION, "control_dt_s": DT}
    return {
        "robot_pose": robot.astype(np.float32),
        "target_pose": np.concatenate([target, np.zeros((steps, 1))], -1).astype(np.float32),
        "waypoints": waypoints,
        "prompt_text": np.str_("the person"),
        "meta": np.str_(json.dumps(meta)),
    }


def _write(folder, label_from: str, episodes: int = 40) -> None:
    rng = np.random.default_rng(0)
    for i in range(episodes):
        write_episode(folder / f"dt_{i:06d}.npz", _episode(rng, label_from))


def test_knn_predicts_a_smooth_function_of_the_features():
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, size=(2000, 2))
    y = np.sin(2 * x[:, 0]) + x[:, 1] ** 2
    query = rng.uniform(-0.9, 0.9, size=(300, 2))
    truth = np.sin(2 * query[:, 0]) + query[:, 1] ** 2
    assert np.abs(knn_predict(x, y, query, k=10) - truth).mean() < 0.05


def test_a_label_made_from_the_range_is_explained_by_one_frame(tmp_path):
    _write(tmp_path, "range")
    rows = measure(tmp_path, memory=4)["readings"]
    assert rows["position now"]["correlation"] > 0.95
    assert rows["position now"]["slope"] == pytest.approx(1.0, abs=0.1)


def test_a_label_made_from_the_walking_speed_needs_the_robots_own_motion(tmp_path):
    _write(tmp_path, "walking")
    rows = measure(tmp_path, memory=4)["readings"]
    one_frame = rows["position now"]["correlation"]
    over_ground = rows["position and its motion over the ground"]["correlation"]
    assert over_ground > 0.9
    assert one_frame < 0.3 and rows["position and its motion in the frames"]["correlation"] < 0.3


def test_the_command_writes_its_report_and_refuses_too_few_episodes(tmp_path, capsys):
    data = tmp_path / "data"
    _write(data, "range", episodes=5)
    assert diagnose(["labels", "--data", str(data), "--out", str(tmp_path / "labels")]) == 0
    assert "| position now |" in capsys.readouterr().out
    report = json.loads((tmp_path / "labels.json").read_text())
    assert report["episodes"] == 5 and set(report["readings"]) >= {"position now"}
    assert (tmp_path / "labels.md").read_text().startswith("The teacher's first-waypoint")
    (data / "dt_000004.npz").unlink()
    assert diagnose(["labels", "--data", str(data)]) == 2
    assert "need at least 5" in capsys.readouterr().err
    write_episode(data / "dt_000004.npz", _episode(np.random.default_rng(2), "range", steps=80))
    assert diagnose(["labels", "--data", str(data), "--memory", "100"]) == 2  # every episode shorter than that
    assert "no episode longer than 100 frames" in capsys.readouterr().err
    episode = _episode(np.random.default_rng(3), "range")
    del episode["target_pose"]
    write_episode(data / "dt_000000.npz", episode)
    assert diagnose(["labels", "--data", str(data)]) == 2
    assert "no field target_pose" in capsys.readouterr().err
