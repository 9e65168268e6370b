"""The teacher tracker: near-perfect on STT, labels that are motions the robot can make, and the degraded
teacher of `uss-sim-diagnose degraded-teacher`."""

import numpy as np
import pytest
from uss_sim import SimRobot, aggregate
from uss_sim.diagnostics.degraded_teacher import DegradedTeacherPolicy, scale_aim
from uss_sim.evaluate import run_episode
from uss_sim.geometry import world_to_robot_xy
from uss_sim.policies import TeacherPolicy
from uss_sim.teacher import Teacher, face_target

# Development seeds and held-out ones; 1000001 and 1000004 once got the robot pinned to a wall (the path was
# planned from inside the wall's margin) and lost the target. On 10 held-out seeds (1000000..1000009) the
# teacher scores SR 100 %, TR 98.9 %, CR 0 (uss-eval --policy teacher --split stt --episodes 10 --seed 1000000).
NEAR_PERFECT_SEEDS = (0, 1, 1000001, 1000004, 1000008)


def test_teacher_is_near_perfect_on_stt():
    robot = SimRobot(views=3, image_size=128, render_frames=False)  # privileged: no frames needed
    try:
        results = [run_episode(robot, TeacherPolicy(), seed, "stt", "box") for seed in NEAR_PERFECT_SEEDS]
    finally:
        robot.close()
    m = aggregate(results)
    assert m.sr == 100.0 and m.cr == 0.0, [(r.seed, r.outcome) for r in results]
    assert m.tr >= 75.0


def test_face_target_turns_only_the_last_waypoint():
    wp = np.array([[0.4, 0.1], [0.8, 0.3], [2.0, -1.0]])
    got = face_target(wp, np.array([0.0, 3.0]))  # target straight to the left
    np.testing.assert_array_equal(got[:2], wp[:2])
    np.testing.assert_allclose(got[-1], [0.0, np.hypot(2.0, -1.0)], atol=1e-12)  # its distance kept
    held = face_target(np.zeros((2, 2)), np.array([-1.0, 0.0]))  # holding position, target behind
    np.testing.assert_allclose(held[-1], [-0.3, 0.0], atol=1e-12)


def test_teacher_yaw_label_points_at_the_target_now():
    """The label's last waypoint (the velocity rule's yaw) lies on the bearing of the target's current position."""
    robot = SimRobot(views=1, image_size=64, render_frames=False, max_steps=40)
    teacher = Teacher(limits=robot.limits)
    try:
        robot.reset(2, "dt")
        while not robot.done:
            plan = teacher.plan(robot.world)
            rel = world_to_robot_xy(robot.world.robot_pose, robot.world.walkers[0].pos[None])[0]
            last = plan.waypoints[-1]
            assert np.linalg.norm(last) >= 0.3 - 1e-6
            turn = np.arctan2(last[1], last[0]) - np.arctan2(rel[1], rel[0])
            assert abs(np.arctan2(np.sin(turn), np.cos(turn))) < 1e-5
            robot.apply(*TeacherPolicy(teacher).act(robot).command)
    finally:
        robot.close()


def test_scale_aim_turns_only_the_last_waypoint_and_keeps_its_distance():
    wp = np.array([[0.4, 0.1], [0.0, 2.0]])  # last waypoint straight to the left: bearing pi/2
    got = scale_aim(wp, 0.5)
    np.testing.assert_array_equal(got[0], wp[0])
    np.testing.assert_allclose(got[1], [2.0 * np.cos(np.pi / 4), 2.0 * np.sin(np.pi / 4)], atol=1e-12)
    np.testing.assert_allclose(scale_aim(wp, 1.0, -np.pi / 2)[1], [2.0, 0.0], atol=1e-12)  # offset: radians added
    with pytest.raises(ValueError, match="aim scale: expected a finite number >= 0"):
        DegradedTeacherPolicy(aim_scale=-1.0)
    with pytest.raises(ValueError, match="aim noise: expected a finite number >= 0"):
        DegradedTeacherPolicy(aim_noise=float("nan"))
    with pytest.raises(ValueError, match="teacher sees: expected one of everything, cameras, front"):
        DegradedTeacherPolicy(sees="left")


def test_a_teacher_limited_to_its_cameras_repeats_its_last_command_while_they_miss_the_target():
    """sees='front' acts only on what the front camera shows (aim scaled), else repeats its last command;
    sees='cameras' acts wherever some camera shows the target. The robot is turned away from the target for
    1.5 s, so the target passes into a side camera and out of the front one."""
    robot = SimRobot(views=3, image_size=32, max_steps=60, render_frames=False)
    privileged, cameras = TeacherPolicy(), DegradedTeacherPolicy(sees="cameras")
    front = DegradedTeacherPolicy(sees="front", aim_scale=0.5)
    searching = DegradedTeacherPolicy(sees="front", unseen="search")
    assert front.name == "teacher (sees front, aim x0.5)" and privileged.name == "teacher"
    assert DegradedTeacherPolicy().name == "teacher"  # nothing degraded: the plain teacher, named so
    assert searching.name == "teacher (sees front, aim x1, searches when unseen)"
    unseen = side_only = 0
    try:
        robot.reset(3, "dt")
        for policy in (privileged, front, cameras, searching):
            policy.start(robot, "box")
        last, last_yaw, step = None, None, 0
        while not robot.done:
            full = privileged.act(robot)
            seen = full.presence.astype(bool)
            got, cams, search = front.act(robot), cameras.act(robot), searching.act(robot)
            if seen[0]:
                if abs(full.yaw_rate) < robot.limits.max_yaw_rate:  # the velocity rule saturates at the limit
                    assert got.yaw_rate == pytest.approx(0.5 * full.yaw_rate, abs=1e-9)
                assert (got.vx, got.vy) == pytest.approx((full.vx, full.vy), abs=1e-9)
                assert search.command == pytest.approx(full.command, abs=1e-9)
                last, last_yaw = got.command, full.yaw_rate
            else:
                unseen += 1
                assert got.command == last and got.waypoints is None
                assert search.command == (0.0, 0.0, np.copysign(robot.limits.max_yaw_rate, last_yaw))
            if seen.any():
                assert cams.command == pytest.approx(full.command, abs=1e-9)
            side_only += bool(seen[1:].any() and not seen[0])
            robot.apply(full.vx, full.vy, 0.8 if 10 <= step < 25 else full.yaw_rate)
            step += 1
    finally:
        robot.close()
    assert unseen >= 3 and side_only >= 1, (unseen, side_only)


def test_aim_noise_is_drawn_from_the_episode_seed():
    """The same episode gets the same noise (a rerun reproduces a report); the noise moves the yaw rate only."""
    robot = SimRobot(views=3, image_size=32, max_steps=20, render_frames=False)

    def yaw_offsets(policy: DegradedTeacherPolicy) -> list[float]:
        robot.reset(5, "dt")
        policy.start(robot, "box")
        offsets = []
        while not robot.done:
            full, got = TeacherPolicy().act(robot), policy.act(robot)
            assert (got.vx, got.vy) == pytest.approx((full.vx, full.vy), abs=1e-9)
            offsets.append(got.yaw_rate - full.yaw_rate)
            robot.apply(*full.command)
        return offsets

    try:
        noisy = DegradedTeacherPolicy(aim_noise=0.3)
        first, again = yaw_offsets(noisy), yaw_offsets(noisy)
    finally:
        robot.close()
    assert first == again and noisy.name == "teacher (sees everything, aim x1 + 0.3 rad noise)"
    assert np.std(first) > 0.1  # 0.3 rad of bearing is 0.6 rad/s of yaw rate at the 0.5 s horizon
