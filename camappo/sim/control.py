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
    """tan of the steering angle (rad) that tracks the centre line of ``target_lane``.

    highway-env: lateral speed command -> heading reference -> heading-rate command -> slip
    angle beta = asin(L/2 / v * rate) -> steering delta = atan(2 tan beta), clipped to
    +-max_steering. The tangent is returned because that is all the bicycle model needs:
    tan(delta) = 2 tan(beta) = 2 z / sqrt(1 - z^2) with z = sin(beta), and clipping delta is
    clipping its tangent (tan is monotonic on (-pi/2, pi/2)); this saves four transcendentals per
    vehicle and frame on the hot path.
    """
    lateral = y - road.lane_center_y(sc, target_lane, x)
    future_heading = road.lane_heading(sc, target_lane, x + speed * sc.tau_pursuit)
    lateral_speed_cmd = -lateral / sc.tau_lateral
    heading_cmd = jnp.arcsin(jnp.clip(lateral_speed_cmd / not_zero(speed), -1.0, 1.0))
    heading_ref = future_heading + jnp.clip(heading_cmd, -math.pi / 4, math.pi / 4)
    heading_rate_cmd = road.wrap_to_pi(heading_ref - heading) / sc.tau_heading
    z = jnp.clip(sc.vehicle_length / 2.0 / not_zero(speed) * heading_rate_cmd, -1.0, 1.0)
    tan_max = math.tan(sc.max_steering)
    return jnp.clip(2.0 * z / jnp.sqrt(jnp.maximum(1.0 - z * z, 1e-12)), -tan_max, tan_max)


def kinematic_step(sc: Scenario, x, y, cos_h, sin_h, heading, speed, tan_steering, acceleration,
                   crashed):
    """One Euler step of the kinematic bicycle (highway-env ``Vehicle.step``).

    beta = atan(tan(delta) / 2); x += v cos(psi + beta) dt; y += v sin(psi + beta) dt;
    psi += v sin(beta) / (L / 2) dt; v += a dt. ``cos_h`` / ``sin_h`` are cos / sin of the heading
    (already computed by the caller); cos and sin of beta come from its tangent. A crashed vehicle
    steers 0 and brakes with a = -v; |v| is kept within max_speed.
    """
    tan_steering = jnp.where(crashed, 0.0, tan_steering)
    acceleration = jnp.where(crashed, -speed, acceleration)
    acceleration = jnp.where(
        speed > sc.max_speed,
        jnp.minimum(acceleration, sc.max_speed - speed),
        jnp.where(speed < -sc.max_speed, jnp.maximum(acceleration, -sc.max_speed - speed), acceleration),
    )
    dt = sc.dt
    tan_beta = 0.5 * tan_steering
    cos_b = 1.0 / jnp.sqrt(1.0 + tan_beta * tan_beta)
    sin_b = tan_beta * cos_b
    x = x + speed * (cos_h * cos_b - sin_h * sin_b) * dt
    y = y + speed * (sin_h * cos_b + cos_h * sin_b) * dt
    heading = heading + speed * sin_b / (sc.vehicle_length / 2.0) * dt
    speed = speed + acceleration * dt
    return x, y, heading, speed
