"""EVT-Bench metrics of uss_sim against hand-built trajectories: one per outcome, plus SR/TR/CR."""

import math

import pytest
from uss_sim.metrics import (
    LOST_STEPS,
    EpisodeResult,
    EpisodeTracker,
    VisibilityRule,
    aggregate,
    evaluate_trajectory,
    wilson_interval,
)

SEEN = 5000.0  # pixels: visible at 640x480 (3000 .. 92160)
UNSEEN = 0.0


def test_visibility_rule_scales_evt_bench_bounds_by_focal_length():
    full = VisibilityRule.for_camera(640, math.pi / 2)
    assert (full.min_pixels, full.max_pixels) == pytest.approx((3000.0, 92160.0))
    tiny = VisibilityRule.for_camera(128, math.pi / 2)  # f = 64 px: (64 / 320)^2 = 1/25
    assert (tiny.min_pixels, tiny.max_pixels) == pytest.approx((120.0, 3686.4))
    assert not tiny.visible(119) and tiny.visible(120) and tiny.visible(3686) and not tiny.visible(3700)


def test_success_when_target_stops_and_robot_follows_at_two_metres():
    n = 60
    r = evaluate_trajectory([2.0] * n, [SEEN] * n, target_stop_step=40, wait_steps=10)
    assert r.outcome == "success" and r.success and not r.collided
    assert r.steps == 51 and r.following_steps == 51  # ends at the step the wait is over (index 50)


def test_stopped_target_too_close_is_not_a_success():
    r = evaluate_trajectory([0.8] * 30, [SEEN] * 30, target_stop_step=5, wait_steps=5)
    assert r.outcome == "not_following_at_end" and not r.success


def test_collision_is_sticky_and_ends_the_episode():
    d = [2.0] * 10 + [0.45] + [2.0] * 50
    r = evaluate_trajectory(d, [SEEN] * len(d))
    assert r.outcome == "collision" and r.collided and not r.success and r.steps == 11


def test_lost_after_more_than_twenty_steps_beyond_four_metres():
    d = [2.0] * 5 + [4.5] * 40
    r = evaluate_trajectory(d, [SEEN] * 5 + [UNSEEN] * 40)
    assert r.outcome == "lost" and r.steps == 5 + LOST_STEPS + 1 and r.following_steps == 5


def test_far_but_visible_steps_count_towards_lost_while_steps_within_four_metres_do_not():
    # Beyond 3 m nothing is following; only steps beyond 4 m advance the lost counter.
    d = [3.5] * 100 + [4.5] * 30
    r = evaluate_trajectory(d, [SEEN] * len(d), max_steps=300)
    assert r.outcome == "lost" and r.steps == 100 + LOST_STEPS + 1 and r.following_steps == 0


def test_timeout_at_the_cap_when_not_following_at_the_last_step():
    d = [2.0] * 299 + [3.5]
    r = evaluate_trajectory(d, [SEEN] * 300)
    assert r.outcome == "timeout" and r.steps == 300 and r.following_steps == 299


def test_cap_with_following_at_the_last_step_is_a_success():
    r = evaluate_trajectory([2.5] * 300, [UNSEEN] * 150 + [SEEN] * 150)
    assert r.outcome == "success" and r.following_steps == 150


def test_aggregate_tracking_rate_is_step_weighted():
    results = [
        EpisodeResult("success", True, False, 100, 100),
        EpisodeResult("collision", False, True, 10, 0),
        EpisodeResult("lost", False, False, 90, 0),
        EpisodeResult("timeout", False, False, 300, 150),
    ]
    m = aggregate(results)
    assert m.sr == pytest.approx(25.0) and m.cr == pytest.approx(25.0)
    assert m.tr == pytest.approx(100 * 250 / 500)  # not the mean of per-episode rates (37.5)
    assert m.outcomes["lost"] == 1 and m.outcomes["timeout"] == 1
    assert m.sr_ci95 == pytest.approx(wilson_interval(1, 4))


def test_wilson_interval_matches_the_textbook_values():
    # Wilson 95 % intervals (z = 1.96): 3 of 10 -> 10.8-60.3 %, 0 of 20 -> 0-16.1 %, 10 of 10 -> 72.2-100 %
    assert wilson_interval(3, 10) == pytest.approx((10.78, 60.32), abs=0.01)
    assert wilson_interval(0, 20) == pytest.approx((0.0, 16.11), abs=0.01)
    assert wilson_interval(10, 10) == pytest.approx((72.25, 100.0), abs=0.01)
    with pytest.raises(ValueError, match="n >= 1"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes <= n"):
        wilson_interval(5, 4)


def test_bad_inputs_get_clear_errors():
    with pytest.raises(ValueError, match="equally long"):
        evaluate_trajectory([1.0, 2.0], [SEEN])
    with pytest.raises(ValueError, match="ends before the episode does"):
        evaluate_trajectory([2.0] * 5, [SEEN] * 5)
    with pytest.raises(ValueError, match="at least one episode"):
        aggregate([])
    with pytest.raises(ValueError, match="wait_steps"):
        EpisodeTracker(VisibilityRule.for_camera(128), wait_steps=-1)
    tracker = EpisodeTracker(VisibilityRule.for_camera(128))
    tracker.update(0.1, 500, None)
    with pytest.raises(RuntimeError, match="already ended"):
        tracker.update(2.0, 500, None)
