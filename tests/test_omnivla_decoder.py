"""OmniVLA's action decoder and goal encoding against hand-computed cases."""

import math

import numpy as np
import pytest

from pss_drake.omnivla import DT, decode, goal_features


def _waypoints(dx, dy, theta=0.0):
    """Eight waypoints whose fifth is (dx, dy) in 0.1 m units, heading theta."""
    wp = np.zeros((8, 4))
    wp[:, 2] = 1.0
    wp[4] = [dx, dy, math.cos(theta), math.sin(theta)]
    return wp


def test_straight_ahead_is_clipped_to_the_speed_limit():
    # 0.5 m in 1/3 s is 1.5 m/s: clipped to 0.5, then rescaled to 0.3 with no turn.
    assert decode(_waypoints(5.0, 0.0)) == pytest.approx((0.3, 0.0))
    # 0.05 m in 1/3 s is 0.15 m/s: inside every limit.
    assert decode(_waypoints(0.5, 0.0)) == pytest.approx((0.15, 0.0))


def test_a_turn_keeps_the_turning_radius():
    # dx = 0.05, dy = 0.05: v = 0.15, w = atan(1) / DT = 2.356 -> clipped to 1.0,
    # then scaled by 1/0.3 ... keeping v / w = 0.15.
    v, w = decode(_waypoints(0.5, 0.5))
    assert w == pytest.approx(0.3)
    assert v / w == pytest.approx(0.15 / 1.0)


def test_the_special_cases():
    # No displacement: turn on the spot towards theta.
    v, w = decode(_waypoints(0.0, 0.0, theta=0.05))
    assert v == 0.0 and w == pytest.approx(0.05 / DT)
    # Only sideways: a quarter turn in one step, clipped and rescaled to 0.3 rad/s.
    assert decode(_waypoints(0.0, 1.0)) == pytest.approx((0.0, 0.3))
    assert decode(_waypoints(0.0, -1.0)) == pytest.approx((0.0, -0.3))
    # Backwards is not driven: v clips to 0.
    v, w = decode(_waypoints(-1.0, 0.0))
    assert v == 0.0 and w == pytest.approx(0.0)


def test_bad_predictions_are_refused():
    with pytest.raises(ValueError, match="8, 4"):
        decode(np.zeros((5, 4)))
    bad = _waypoints(1.0, 0.0)
    bad[4, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        decode(bad)


def test_goal_features_are_in_the_robot_frame_and_clipped():
    # A goal 2 m ahead and 1 m to the left of a robot facing +y.
    f = goal_features((0.0, 0.0), math.pi / 2, (-1.0, 2.0))
    np.testing.assert_allclose(f, [1.0 / 0.1, -2.0 / 0.1, math.cos(-math.pi / 2), -1.0], atol=1e-9)
    far = goal_features((0.0, 0.0), 0.0, (100.0, 0.0))
    np.testing.assert_allclose(far[:2], [0.0, -300.0], atol=1e-9)
