"""AV meta-actions, the low-level controllers shared by AVs and HDVs, and the kinematic model.

highway-env 1.12: ``MDPVehicle.act`` (meta-actions), ``ControlledVehicle.steering_control`` and
``speed_control`` (proportional controllers), ``Vehicle.step`` (kinematic bicycle).
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from camappo.scenario import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, N_ACTIONS, SLOWER, Scenario
from camappo.sim import road
from camappo.sim.behaviour import not_zero


def speed_to_index(sc: Scenario, speed):
    """Index of the target speed closest to ``speed`` (uniform grid; round half to even)."""
    lo, hi = sc.target_speeds[0], sc.target_speeds[-1]
    n = len(sc.target_speeds)
    return jnp.clip(jnp.round((speed - lo) / (hi - lo) * (n - 1)), 0, n - 1).astype(jnp.int32)


def index_to_speed(sc: Scenario, index):
    return jnp.asarray(sc.target_speeds, dtype=jnp.float32)[index]


def apply_meta_action(sc: Scenario, action, x, y, lane, target_lane, speed, speed_index):
    """Apply one decision. Returns (target_lane, speed_index, lane_change_started).

    FASTER / SLOWER move the target speed one step from the index of the *current* speed; lane
    changes move the target lane if a lane exists there and is reachable, else act as IDLE.
    """
    faster = jnp.minimum(speed_to_index(sc, speed) + 1, len(sc.target_speeds) - 1)
    slower = jnp.maximum(speed_to_index(sc, speed) - 1, 0)
    new_index = jnp.where(action == FASTER, faster, jnp.where(action == SLOWER, slower, speed_index))
    left = road.left_lane(sc, target_lane, x, y)
    right = road.right_lane(sc, target_lane, x, y)
    candidate = jnp.where(action == LANE_LEFT, left, jnp.where(action == LANE_RIGHT, right, -1))
    changes = (candidate >= 0) & (candidate != target_lane)
    new_target = jnp.where(changes, candidate, target_lane)
    return new_target.astype(jnp.int32), new_index.astype(jnp.int32), changes


def available_actions(sc: Scenario, lane, x, y, speed_index, present):
    """[..., 5] mask of the meta-actions that can do something now (highway-env's
    get_available_actions): IDLE always; a lane change where a reachable lane exists beside the
    current lane; FASTER / SLOWER unless the target speed is already at the top / bottom.
    Absent AVs may only IDLE.
    """
    left = road.left_lane(sc, lane, x, y) >= 0
    right = road.right_lane(sc, lane, x, y) >= 0
    faster = speed_index < len(sc.target_speeds) - 1
    slower = speed_index > 0
    idle = jnp.ones_like(left)
    mask = jnp.stack([left, idle, right, faster, slower], axis=-1)
    return mask & (present[..., None] | (jnp.arange(N_ACTIONS) == IDLE))


def speed_control(sc: Scenario, target_speed, speed):
    """a = (v* - v) / tau_acc (m/s^2)."""
    return (target_speed - speed) / sc.tau_acc


def steering_control(sc: Scenario, x, y, heading, speed, target_lane):
    """Steering angle (rad) that tracks the centre line of ``target_lane``."""
    lateral = y - road.lane_center_y(sc, target_lane, x)
    future_heading = road.lane_heading(sc, target_lane, x + speed * sc.tau_pursuit)
    lateral_speed_cmd = -lateral / sc.tau_lateral
    heading_cmd = jnp.arcsin(jnp.clip(lateral_speed_cmd / not_zero(speed), -1.0, 1.0))
    heading_ref = future_heading + jnp.clip(heading_cmd, -math.pi / 4, math.pi / 4)
    heading_rate_cmd = road.wrap_to_pi(heading_ref - heading) / sc.tau_heading
    slip = jnp.arcsin(
        jnp.clip(sc.vehicle_length / 2.0 / not_zero(speed) * heading_rate_cmd, -1.0, 1.0)
    )
    steering = jnp.arctan(2.0 * jnp.tan(slip))
    return jnp.clip(steering, -sc.max_steering, sc.max_steering)


def kinematic_step(sc: Scenario, x, y, heading, speed, steering, acceleration, crashed):
    """One Euler step of the kinematic bicycle. A crashed vehicle steers 0 and brakes a = -v."""
    steering = jnp.where(crashed, 0.0, steering)
    acceleration = jnp.where(crashed, -speed, acceleration)
    acceleration = jnp.where(
        speed > sc.max_speed,
        jnp.minimum(acceleration, sc.max_speed - speed),
        jnp.where(speed < -sc.max_speed, jnp.maximum(acceleration, -sc.max_speed - speed), acceleration),
    )
    dt = sc.dt
    beta = jnp.arctan(0.5 * jnp.tan(steering))
    x = x + speed * jnp.cos(heading + beta) * dt
    y = y + speed * jnp.sin(heading + beta) * dt
    heading = heading + speed * jnp.sin(beta) / (sc.vehicle_length / 2.0) * dt
    speed = speed + acceleration * dt
    return x, y, heading, speed
