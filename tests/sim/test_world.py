"""The simulated world: the camera rig's conventions, determinism per seed, prompts that project onto the
target, walls that stop the robot, and clear errors for bad input."""

import math

import numpy as np
import pytest
from uss_sim import SimRobot
from uss_sim.episodes import make_episode
from uss_sim.geometry import CameraRig
from uss_sim.prompts import box_contains_mask, point_on_mask

from uss_serve.model_config import default_intrinsics, default_poses, get_config


def test_rig_is_the_model_configs():
    cfg = get_config("tiny")
    rig = CameraRig(3, cfg.image_size)
    np.testing.assert_array_equal(rig.poses, default_poses(3))
    np.testing.assert_array_equal(rig.intrinsics, np.tile(default_intrinsics(cfg), (3, 1)))
    with pytest.raises(ValueError, match="image_size must be an int >= 16"):
        CameraRig(3, 8)


def test_projection_follows_robot_and_camera_frames():
    rig = CameraRig(3, 128)
    pose = np.array([1.0, 2.0, math.pi / 2])  # robot facing world +y
    ahead = np.array([[1.0, 5.0, 1.2]])  # 3 m ahead at camera height: the front image centre
    uv, z = rig.project(pose, 0, ahead)
    np.testing.assert_allclose(uv[0], [64.0, 64.0], atol=1e-6)
    assert z[0] == pytest.approx(3.0)
    left = np.array([[-2.0, 2.0, 1.2]])  # 3 m to the robot's left: centre of the left view (+90 deg yaw)
    uv, z = rig.project(pose, 1, left)
    np.testing.assert_allclose(uv[0], [64.0, 64.0], atol=1e-6)
    right_of_centre = np.array([[1.5, 5.0, 1.2]])  # world +x is the robot's right when facing +y
    uv, _ = rig.project(pose, 0, right_of_centre)
    assert uv[0, 0] > 64.0


@pytest.fixture(scope="module")
def robot():
    r = SimRobot(views=3, image_size=128)
    yield r
    r.close()


def test_same_seed_same_episode(robot):
    def run():
        robot.reset(11, "dt")
        for k in range(6):
            robot.apply(0.4, 0.1 * (-1) ** k, 0.3)
        return robot.frames().copy(), robot.info()["robot_pose"], robot.info()["target_pose"], robot.prompts

    f1, r1, t1, p1 = run()
    f2, r2, t2, p2 = run()
    np.testing.assert_array_equal(f1, f2)
    np.testing.assert_array_equal(r1, r2)
    np.testing.assert_array_equal(t1, t2)
    assert p1.text == p2.text
    np.testing.assert_array_equal(p1.box, p2.box)
    robot.reset(12, "dt")
    assert not np.array_equal(robot.frames(), f1)


@pytest.mark.parametrize("seed,split", [(0, "stt"), (1, "dt"), (2, "dt"), (3, "at"), (4, "dt")])
def test_prompts_project_onto_the_target(robot, seed, split):
    obs = robot.reset(seed, split)
    p = obs.prompts
    assert p.view == 0 and p.mask.shape == (128, 128) and p.mask.sum() >= robot.rule.min_pixels
    assert box_contains_mask(p.box, p.mask), (p.box, np.nonzero(p.mask))
    assert point_on_mask(p.point, p.mask)
    # The box is tight enough to be a prompt: the mask fills a fair share of it.
    area = (p.box[2] - p.box[0]) * (p.box[3] - p.box[1])
    assert p.mask.sum() / area > 0.15
    assert obs.frames.shape == (3, 128, 128, 3) and obs.frames.dtype == np.uint8


def test_splits_have_their_people_and_instructions():
    stt, dt, at = make_episode(5, "stt"), make_episode(5, "dt"), make_episode(5, "at")
    assert len(stt.people) == 1 and stt.twin is None
    assert 2 <= len(dt.people) <= 8 and all(q.appearance.shirt != dt.people[0].appearance.shirt for q in dt.people[1:])
    assert dt.people[0].appearance.shirt in dt.instruction
    assert at.twin is not None and at.people[at.twin].appearance.key == at.people[0].appearance.key
    assert at.people[0].appearance.shirt not in at.instruction  # generic: "Follow the person in front of you."


def test_walls_stop_the_robot(robot):
    robot.reset(2, "stt")
    w = robot.world
    nav = w.spec.scene.nav
    pose = w.robot_pose.copy()
    for _ in range(120):  # drive forward until a wall or obstacle is touched
        if robot.done:
            break
        robot.apply(1.0, 0.0, 0.0)
        if robot.wall_contacts:
            break
    assert robot.wall_contacts > 0
    # The base never ends inside the wall: its centre keeps about its radius of clearance.
    assert nav.clearance_at(w.robot_pose[:2])[()] >= 0.2
    assert not np.array_equal(pose, w.robot_pose)


def test_bad_input_is_refused_with_a_clear_message(robot):
    with pytest.raises(ValueError, match="views must be 1"):
        SimRobot(views=2)
    with pytest.raises(ValueError, match="split must be one of"):
        robot.reset(0, "hard")
    with pytest.raises(ValueError, match="seed must be a non-negative int"):
        make_episode(-1, "stt")
    robot.reset(0, "stt")
    with pytest.raises(ValueError, match="vy must be a finite number"):
        robot.apply(0.0, float("nan"), 0.0)
    fresh = SimRobot(views=1)
    with pytest.raises(RuntimeError, match="call reset"):
        fresh.frames()


@pytest.mark.bench
def test_bench_sim_and_render_throughput():
    """Steps per second of simulation + 3 views + segmentation at 128 px (reported, not asserted)."""
    from uss_sim.bench import measure

    rate = measure(3, 128, 200)
    print(f"sim + 3 views + segmentation at 128 px: {rate:.1f} steps/s")
    assert rate > 0
