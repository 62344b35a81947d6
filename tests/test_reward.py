import math

import numpy as np
import pytest

from camappo.sim import observation, reward


def terms(sc, speed=20.0, crashed=False, headway=60.0, merge=False, x=100.0, lane_change=False):
    t = reward.reward_terms(
        sc, np.array([speed], np.float32), np.array([crashed]), np.array([headway], np.float32),
        np.array([merge]), np.array([x], np.float32), np.array([lane_change]),
    )
    return np.asarray(t)[0]


def test_collision_term(sc):
    assert terms(sc, crashed=True)[0] == -1.0 and terms(sc)[0] == 0.0


@pytest.mark.parametrize("v, expected", [(10.0, 0.0), (20.0, 0.5), (25.0, 0.75), (30.0, 1.0), (5.0, 0.0), (35.0, 1.0)])
def test_speed_term(sc, v, expected):
    assert terms(sc, speed=v)[1] == pytest.approx(expected)


@pytest.mark.parametrize("d, v", [(60.0, 20.0), (20.0, 20.0), (10.0, 25.0), (30.0, 25.0), (5.0, 0.0)])
def test_headway_term(sc, d, v):
    expected = min(math.log(d / (1.2 * v)), 0.0) if v > 0 else 0.0
    assert terms(sc, speed=v, headway=d)[2] == pytest.approx(expected, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("x", [320.0, 370.0, 410.0, 420.0])
def test_merge_term(sc, x):
    assert terms(sc, merge=True, x=x)[3] == pytest.approx(-math.exp(-((x - 420) ** 2) / 1000.0), rel=1e-5)
    assert terms(sc, merge=False, x=x)[3] == 0.0


def test_lane_change_term_and_weights(sc):
    assert terms(sc, lane_change=True)[4] == -1.0
    t = np.array([[-1.0, 0.5, -0.2, -0.3, -1.0]], np.float32)
    expected = -200 + 0.5 - 4 * 0.2 - 4 * 0.3 - 1.0 * sc.w_lane_change
    assert float(reward.local_reward(sc, t)[0]) == pytest.approx(expected)


def test_headway_distance_same_lane_only(sc):
    x = np.array([100.0, 130.0, 110.0, 300.0], np.float32)
    lane = np.array([0, 0, 1, 0])
    present = np.array([True, True, True, False])
    d = np.asarray(reward.headway_distance(sc, x, lane, present, 3))
    assert d.tolist() == [30.0, 60.0, 60.0]  # absent vehicle ignored, cap 60 m


def test_regional_reward_is_mean_over_observed_avs():
    local = np.array([1.0, 2.0, 6.0], np.float32)
    seen = observation.Seen(
        index=np.array([[1, 5], [-1, -1], [0, 1]]), valid=np.array([[True, True], [False, False], [True, True]])
    )
    mask = observation.seen_avs(seen, np.array([True, True, True]))
    r = np.asarray(reward.regional_reward(local, mask))
    assert r.tolist() == pytest.approx([1.5, 2.0, 3.0])
