"""uss_serve.core.waypoints_to_velocity against a numpy reimplementation of the paper's rule.

Robot frame: +x forward, +y left, +yaw counter-clockwise; metres, seconds, radians.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uss_serve import core

INF = float("inf")
FREE = {"max_forward": INF, "max_backward": INF, "max_lateral": INF, "max_yaw_rate": INF}


def reference(
    waypoints,
    horizon_s,
    max_forward,
    max_backward,
    max_lateral,
    max_yaw_rate,
    previous=None,
    dt=None,
    max_linear_accel=None,
    max_yaw_accel=None,
):
    """The rule as the paper states it, then per-axis speed limits and acceleration limits on the change."""
    w = np.asarray(waypoints, np.float64)
    vx, vy = w[0] / horizon_s  # first waypoint's displacement over the horizon, m/s
    xf, yf = w[-1]
    wz = 0.0 if math.hypot(xf, yf) < 1e-6 else math.atan2(yf, xf) / horizon_s  # heading to the final one, rad/s

    def clamp(v):
        return np.array(
            [
                np.clip(v[0], -max_backward, max_forward),
                np.clip(v[1], -max_lateral, max_lateral),
                np.clip(v[2], -max_yaw_rate, max_yaw_rate),
            ]
        )

    target = clamp([vx, vy, wz])
    if previous is None or (max_linear_accel is None and max_yaw_accel is None):
        return target
    prev, out = np.asarray(previous, np.float64), target.copy()
    if max_linear_accel is not None:
        change = target[:2] - prev[:2]
        norm = math.hypot(*change)
        if norm > max_linear_accel * dt:
            out[:2] = prev[:2] + change * (max_linear_accel * dt / norm)
    if max_yaw_accel is not None:
        out[2] = prev[2] + np.clip(target[2] - prev[2], -max_yaw_accel * dt, max_yaw_accel * dt)
    return clamp(out)


def test_straight_ahead_turn_left_and_reverse():
    # 1 m ahead over 2 s: 0.5 m/s forward, no turn.
    np.testing.assert_allclose(
        core.waypoints_to_velocity(np.array([[1.0, 0.0], [2.0, 0.0]]), 2.0, **FREE), (0.5, 0.0, 0.0)
    )
    # final waypoint straight left (+y): heading +pi/2, a counter-clockwise (positive) yaw rate.
    vx, vy, wz = core.waypoints_to_velocity(np.array([[0.2, 0.1], [0.0, 1.0]]), 0.5, **FREE)
    assert (vx, vy) == pytest.approx((0.4, 0.2)) and wz == pytest.approx(math.pi)
    # target behind on the right: backward, rightward and clockwise (the short way round).
    vx, vy, wz = core.waypoints_to_velocity(np.array([[-0.5, -0.5], [-1.0, -0.1]]), 1.0, **FREE)
    assert (vx, vy) == (-0.5, -0.5) and wz == pytest.approx(-(math.pi - math.atan(0.1)))


def test_final_waypoint_at_origin_gives_zero_yaw_rate():
    for final in ([0.0, 0.0], [-0.0, -0.0], [3e-7, -4e-7]):
        w = np.array([[0.3, 0.1], final])
        assert core.waypoints_to_velocity(w, 1.0, **FREE)[2] == 0.0
    single = np.array([[0.0, 0.0]])
    assert core.waypoints_to_velocity(single, 1.0, **FREE) == (0.0, 0.0, 0.0)


def test_limits_and_acceleration():
    limits = {"max_forward": 1.0, "max_backward": 0.0, "max_lateral": 0.3, "max_yaw_rate": 0.5}
    assert core.waypoints_to_velocity(np.array([[-1.0, 1.0]]), 1.0, **limits) == (0.0, 0.3, 0.5)
    ramp = {**limits, "max_linear_accel": 2.0, "max_yaw_accel": 1.0}
    # From standing still, 0.1 s later: at most 0.2 m/s of speed and 0.1 rad/s of yaw rate change.
    vx, vy, wz = core.waypoints_to_velocity(np.array([[5.0, 0.0]]), 1.0, previous=(0.0, 0.0, 0.4), dt=0.1, **ramp)
    assert (vx, vy, wz) == pytest.approx((0.2, 0.0, 0.3))
    # The first command of a session has nothing to ramp from.
    assert core.waypoints_to_velocity(np.array([[5.0, 0.0]]), 1.0, **ramp) == (1.0, 0.0, 0.0)
    # A previous command beyond today's limits does not leak through the ramp.
    fast = core.waypoints_to_velocity(np.array([[5.0, 0.0]]), 1.0, previous=(3.0, 0.0, 0.0), dt=0.1, **ramp)
    assert fast[0] == 1.0


def test_float32_waypoints():
    w = np.array([[0.3, -0.2], [1.1, 0.7]], np.float32)
    np.testing.assert_array_equal(
        core.waypoints_to_velocity(w, 0.5, **FREE), core.waypoints_to_velocity(w.astype(np.float64), 0.5, **FREE)
    )


finite = st.floats(-5.0, 5.0, allow_nan=False)
limit = st.one_of(st.floats(0.0, 3.0), st.just(INF))


@settings(max_examples=200, deadline=None)
@given(
    waypoints=st.lists(st.tuples(finite, finite), min_size=1, max_size=10),
    horizon_s=st.floats(0.05, 5.0),
    limits=st.tuples(limit, limit, limit, limit),
    previous=st.one_of(st.none(), st.tuples(finite, finite, finite)),
    dt=st.floats(0.01, 1.0),
    accel=st.tuples(st.one_of(st.none(), st.floats(0.0, 5.0)), st.one_of(st.none(), st.floats(0.0, 5.0))),
)
def test_property_matches_numpy_and_respects_limits(waypoints, horizon_s, limits, previous, dt, accel):
    kwargs = dict(zip(("max_forward", "max_backward", "max_lateral", "max_yaw_rate"), limits, strict=True))
    kwargs.update(previous=previous, dt=dt, max_linear_accel=accel[0], max_yaw_accel=accel[1])
    got = core.waypoints_to_velocity(np.array(waypoints, np.float64), horizon_s, **kwargs)
    np.testing.assert_allclose(
        got, reference(waypoints, horizon_s, *limits, previous, dt, *accel), rtol=1e-12, atol=1e-12
    )
    assert -limits[1] <= got[0] <= limits[0] and abs(got[1]) <= limits[2] and abs(got[2]) <= limits[3]


W = np.array([[1.0, 0.0]])


@pytest.mark.parametrize(
    ("waypoints", "horizon", "kwargs", "error", "pattern"),
    [
        (np.array([[1.0, 0.0], [np.nan, 0]]), 1.0, {}, ValueError, r"^waypoints\[1\]: got \(NaN, 0\), expected finite"),
        (np.array([[np.inf, 0.0]]), 1.0, {}, ValueError, r"^waypoints\[0\]: got \(inf, 0\)"),
        (np.zeros((0, 2)), 1.0, {}, ValueError, r"^waypoints: got shape \(0, 2\), expected shape \(m, 2\)"),
        (np.zeros((3, 3)), 1.0, {}, ValueError, r"^waypoints: got shape \(3, 3\)"),
        (np.zeros(2), 1.0, {}, ValueError, r"^waypoints: got a float64 array of shape \(2,\)"),
        ([[1.0, 0.0]], 1.0, {}, TypeError, r"^waypoints: got an object of type list, expected a numpy"),
        (np.zeros((2, 2), np.int64), 1.0, {}, TypeError, r"^waypoints: got a int64 array"),
        (W, 0.0, {}, ValueError, r"^horizon_s: got 0, expected a finite number of seconds > 0"),
        (W, math.nan, {}, ValueError, r"^horizon_s: got NaN"),
        (W, 1.0, {"max_lateral": -1.0}, ValueError, r"^max_lateral: got -1, expected a limit >= 0"),
        (W, 1.0, {"max_yaw_rate": math.nan}, ValueError, r"^max_yaw_rate: got NaN"),
        (W, 1.0, {"max_yaw_accel": -2.0}, ValueError, r"^max_yaw_accel: got -2"),
        (W, 1.0, {"previous": (0, 0, 0), "max_linear_accel": 1.0}, ValueError, r"^dt: got None, expected the seconds"),
        (W, 1.0, {"previous": (0, 0, 0), "dt": 0.0, "max_linear_accel": 1.0}, ValueError, r"^dt: got 0, expected"),
        (W, 1.0, {"previous": (0, 0)}, ValueError, r"^previous: got 2 values, expected \(v_x, v_y, yaw_rate\)"),
        (W, 1.0, {"previous": (0, math.inf, 0)}, ValueError, r"^previous\[1\]: got inf, expected a finite number"),
        (W, 1.0, {"previous": "abc"}, TypeError, r"^previous: got 'abc'"),
    ],
)
def test_bad_arguments_raise_naming_the_argument(waypoints, horizon, kwargs, error, pattern):
    with pytest.raises(error, match=pattern):
        core.waypoints_to_velocity(waypoints, horizon, **{**FREE, **kwargs})


def test_limits_are_required_keywords():
    with pytest.raises(TypeError, match="max_forward"):
        core.waypoints_to_velocity(W, 1.0)  # type: ignore[call-arg]
