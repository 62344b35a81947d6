import math

import numpy as np
import pytest

from camappo.scenario import LANE_MAIN_0, LANE_MAIN_1, LANE_RAMP
from camappo.sim import road


@pytest.mark.parametrize(
    "x, y",
    [(0.0, 14.5), (100.0, 14.5), (220.0, 14.5), (270.0, 11.25), (320.0, 8.0), (400.0, 8.0),
     # y = 11.25 + 3.25 cos(pi (x - 220) / 100)
     (245.0, 11.25 + 3.25 * math.cos(math.pi * 0.25)), (295.0, 11.25 + 3.25 * math.cos(math.pi * 0.75))],
)
def test_ramp_centre_line(sc, x, y):
    assert float(road.ramp_center_y(sc, x)) == pytest.approx(y, abs=1e-5)
    assert float(road.lane_center_y(sc, np.int32(LANE_RAMP), x)) == pytest.approx(y, abs=1e-5)


@pytest.mark.parametrize("x", [100.0, 230.0, 270.0, 300.0, 319.0, 350.0])
def test_ramp_heading_is_the_slope_of_the_centre_line(sc, x):
    # highway-env SineLane: heading = atan(A * w * cos(w s + pi / 2)), w = 2 pi / 200.
    s = x - 220.0
    expected = math.atan(3.25 * (2 * math.pi / 200) * math.cos(2 * math.pi / 200 * s + math.pi / 2)) if 0 <= s <= 100 else 0.0
    assert float(road.ramp_heading(sc, x)) == pytest.approx(expected, abs=1e-6)
    # and it matches a finite difference of the centre line
    if 0 < s < 100:
        h = 1e-2
        slope = (float(road.ramp_center_y(sc, x + h)) - float(road.ramp_center_y(sc, x - h))) / (2 * h)
        assert math.atan(slope) == pytest.approx(expected, abs=1e-3)
    assert float(road.ramp_heading(sc, 270.0)) == pytest.approx(-math.atan(3.25 * math.pi / 100), abs=1e-6)


def test_closest_lane(sc):
    xs = np.array([50.0, 50.0, 50.0, 270.0, 350.0, 350.0, 350.0, 600.0])
    ys = np.array([0.3, 3.5, 14.0, 11.0, 7.0, 5.5, 1.0, 4.2])
    lanes = road.closest_lane(sc, xs, ys, np.zeros_like(xs))
    assert lanes.tolist() == [0, 1, 2, 2, 2, 1, 0, 1]


def test_lane_change_targets(sc):
    lanes = np.array([LANE_MAIN_0, LANE_MAIN_1, LANE_RAMP, LANE_RAMP, LANE_RAMP])
    xs = np.array([100.0, 100.0, 100.0, 330.0, 430.0])
    ys = np.array([0.0, 4.0, 14.5, 8.0, 8.0])
    assert road.left_lane(sc, lanes, xs, ys).tolist() == [-1, 0, -1, 1, -1]
    assert road.right_lane(sc, lanes, xs, ys).tolist() == [1, -1, -1, -1, -1]
