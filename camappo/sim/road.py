"""Road geometry: the two main lanes and the ramp (straight, sine section, merge lane).

The fast simulator has three *logical* lanes: main lane 0 (``y = 0``), main lane 1 (``y = 4``) and
the ramp, whose centre line is a function of x: ``ramp_y`` for x < 220, a half cosine down to the
merge-lane height over [220, 320] (highway-env's SineLane with amplitude 3.25 m, pulsation
2*pi/200 and phase pi/2), then the merge lane at ``y = 8`` up to the obstacle at x = 420. Like
highway-env, every lane's longitudinal coordinate is x itself (its sine lane measures along the
straight chord), so distances along a lane are differences of x.

The main lanes are treated as single unbounded lines. highway-env splits them into segments at
x = 320 and 420 and, by default, a vehicle does not see leaders past the end of its segment; one
continuous lane is what the scenario means and is what the reference backend configures.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from camappo.scenario import LANE_MAIN_0, LANE_MAIN_1, LANE_RAMP, Scenario

# highway-env's IDM/MOBIL treat a vehicle as "on" a lane within half a width plus this margin.
ON_LANE_MARGIN = 1.0  # m
# A lane is reachable for a lane change within two lane widths laterally (is_reachable_from).
REACH_LANES = 2.0


def ramp_center_y(sc: Scenario, x):
    """Centre line of the ramp at longitudinal position x (m)."""
    s = jnp.clip(x - sc.sine_start, 0.0, sc.sine_length)
    mid = sc.ramp_y - sc.sine_amplitude  # centre of the sine's oscillation
    return mid + sc.sine_amplitude * jnp.cos(math.pi * s / sc.sine_length)


def ramp_heading(sc: Scenario, x):
    """Heading (rad) of the ramp centre line at x: atan(dy/dx), zero outside the sine section."""
    s = x - sc.sine_start
    on_sine = (s >= 0.0) & (s <= sc.sine_length)
    k = math.pi / sc.sine_length
    slope = -sc.sine_amplitude * k * jnp.sin(k * s)
    return jnp.where(on_sine, jnp.arctan(slope), 0.0)


def lane_center_y(sc: Scenario, lane, x):
    """Centre-line y of logical lane ``lane`` (int array) at x."""
    y0, y1 = sc.main_lane_y
    return jnp.where(lane == LANE_MAIN_0, y0, jnp.where(lane == LANE_MAIN_1, y1, ramp_center_y(sc, x)))


def lane_heading(sc: Scenario, lane, x):
    """Heading of logical lane ``lane`` at x (main lanes are straight along +x)."""
    return jnp.where(lane == LANE_RAMP, ramp_heading(sc, x), 0.0)


def ramp_out_of_range(sc: Scenario, x):
    """Distance (m) by which x lies outside the ramp's extent [0, merge_end]."""
    return jnp.maximum(x - sc.merge_end, 0.0) + jnp.maximum(-x, 0.0)


def wrap_to_pi(angle):
    """Angle in [-pi, pi]. Rounding, not a floating remainder (slow in XLA on CPU)."""
    return angle - 2.0 * math.pi * jnp.round(angle / (2.0 * math.pi))


def closest_lane(sc: Scenario, x, y, heading):
    """highway-env's lane assignment: argmin of |lateral| + out-of-range + |heading error|."""
    y0, y1 = sc.main_lane_y
    d0 = jnp.abs(y - y0) + jnp.abs(wrap_to_pi(heading))
    d1 = jnp.abs(y - y1) + jnp.abs(wrap_to_pi(heading))
    dr = (
        jnp.abs(y - ramp_center_y(sc, x))
        + ramp_out_of_range(sc, x)
        + jnp.abs(wrap_to_pi(heading - ramp_heading(sc, x)))
    )
    # Ties go to the lower index, as highway-env's argmin over its lane list does.
    return jnp.where(
        (d0 <= d1) & (d0 <= dr), LANE_MAIN_0, jnp.where(d1 <= dr, LANE_MAIN_1, LANE_RAMP)
    ).astype(jnp.int32)


def on_merge_lane(sc: Scenario, lane, x):
    """True on the merge lane: the ramp between the end of the sine section and the obstacle."""
    return (lane == LANE_RAMP) & (x >= sc.merge_start)


def left_lane(sc: Scenario, lane, x, y):
    """Lane reached by LANE_LEFT (towards smaller y) from ``lane`` at (x, y), or -1 if none.

    Lane 1 -> lane 0; merge lane -> lane 1 while the lane-1 section beside it is reachable
    (x in [merge_start, merge_end + vehicle length), highway-env's is_reachable_from).
    """
    y0, y1 = sc.main_lane_y
    reach = REACH_LANES * sc.lane_width
    from_main1 = (lane == LANE_MAIN_1) & (jnp.abs(y - y0) <= reach)
    from_merge = (
        (lane == LANE_RAMP)
        & (x >= sc.merge_start)
        & (x < sc.merge_end + sc.vehicle_length)
        & (jnp.abs(y - y1) <= reach)
    )
    return jnp.where(from_main1, LANE_MAIN_0, jnp.where(from_merge, LANE_MAIN_1, -1)).astype(
        jnp.int32
    )


def right_lane(sc: Scenario, lane, x, y):
    """Lane reached by LANE_RIGHT (towards larger y), or -1: only lane 0 -> lane 1.

    Nothing on the main road leads onto the ramp (scenario.md).
    """
    del x
    y1 = sc.main_lane_y[1]
    ok = (lane == LANE_MAIN_0) & (jnp.abs(y - y1) <= REACH_LANES * sc.lane_width)
    return jnp.where(ok, LANE_MAIN_1, -1).astype(jnp.int32)


def on_lane_all(sc: Scenario, x, y):
    """[..., 3] mask: is a vehicle at (x, y) "on" each logical lane (IDM/MOBIL neighbour search).

    highway-env's on_lane with margin 1: |lateral| <= width / 2 + 1, and for the ramp
    x within [-vehicle_length, merge_end + vehicle_length).
    """
    half = sc.lane_width / 2.0 + ON_LANE_MARGIN
    y0, y1 = sc.main_lane_y
    m0 = jnp.abs(y - y0) <= half
    m1 = jnp.abs(y - y1) <= half
    mr = (
        (jnp.abs(y - ramp_center_y(sc, x)) <= half)
        & (x >= -sc.vehicle_length)
        & (x < sc.merge_end + sc.vehicle_length)
    )
    return jnp.stack([m0, m1, mr], axis=-1)
