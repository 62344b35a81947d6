"""One simulation frame (1/15 s) of the whole traffic: decisions, controls, kinematics, lanes,
collisions.

Order within a frame is highway-env's ``Road.act`` then ``Road.step``: every vehicle decides from
the same snapshot (HDVs: abort or start a lane change with MOBIL, then IDM; AVs: track their
target lane and speed), all vehicles move, lanes are reassigned, collisions are checked.
highway-env's vehicles act one after another, so a later HDV's abort check sees an earlier one's
new target lane in the same frame; here all decide simultaneously on the previous targets.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from camappo.scenario import Scenario
from camappo.sim import behaviour, control, road
from camappo.sim.collision import collisions


class Traffic(NamedTuple):
    """Per-vehicle world state, shape [V] each (AV slots first, then HDV slots)."""

    x: jnp.ndarray  # m
    y: jnp.ndarray  # m
    heading: jnp.ndarray  # rad
    speed: jnp.ndarray  # m/s
    lane: jnp.ndarray  # int32, logical lane the vehicle is on
    target_lane: jnp.ndarray  # int32, lane it steers to
    target_speed: jnp.ndarray  # m/s (AVs: chosen by the policy; HDVs: initial speed, IDM's v0)
    crashed: jnp.ndarray  # bool
    present: jnp.ndarray  # bool
    timer: jnp.ndarray  # s since the last MOBIL decision (HDVs)
    time_wanted: jnp.ndarray  # s, IDM's desired time gap of each HDV (Scenario.hdv_drivers)
    politeness: jnp.ndarray  # MOBIL politeness of each HDV


def _side_lane(sc: Scenario, lane, x, y):
    """The one lane MOBIL may consider: left if there is one, else right, else -1."""
    left = road.left_lane(sc, lane, x, y)
    return jnp.where(left >= 0, left, road.right_lane(sc, lane, x, y))


def frame(sc: Scenario, tr: Traffic, is_av) -> Traffic:
    """Advance the traffic by one simulation frame. ``is_av`` is a static [V] bool mask."""
    n_v = tr.x.shape[0]
    is_hdv = ~is_av
    cos_h, sin_h = jnp.cos(tr.heading), jnp.sin(tr.heading)
    vx, vy = tr.speed * cos_h, tr.speed * sin_h

    # Entities = vehicles + the obstacle closing the merge lane (index n_v).
    def ext(values, obstacle_value):
        return jnp.concatenate([values, jnp.asarray([obstacle_value], values.dtype)])

    ex, ey = ext(tr.x, sc.merge_end), ext(tr.y, sc.merge_lane_y)
    evx, evy = ext(vx, 0.0), ext(vy, 0.0)
    epresent = ext(tr.present, True)
    eon_lane = jnp.concatenate(
        [road.on_lane_all(sc, tr.x, tr.y), road.on_lane_all(sc, ex[-1:], ey[-1:])], axis=0
    )
    espeed, etarget = ext(tr.speed, 0.0), ext(tr.target_speed, 0.0)
    ecos, esin = ext(cos_h, 1.0), ext(sin_h, 0.0)

    gather = behaviour.gather
    # Drivers of their own (hdv_drivers): each vehicle's time gap and politeness, as highway-env's
    # instance constants; a vehicle predicts others' accelerations with its own constants (its
    # row). Identical drivers keep the scalar constants (and the paper's program).
    varied = sc.hdv_drivers != "identical"
    time_wanted = tr.time_wanted if varied else sc.idm_time_wanted

    def idm_between(follower, leader):
        """IDM acceleration of entity ``follower`` behind entity ``leader`` (-1: none), [V]."""
        v_f, ts_f = gather(espeed, follower), gather(etarget, follower)
        c_f, s_f = gather(ecos, follower), gather(esin, follower)
        gap = gather(ex, leader) - gather(ex, follower)
        dv = v_f - (gather(evx, leader) * c_f + gather(evy, leader) * s_f)
        acc = behaviour.idm_acceleration(sc, v_f, ts_f, leader >= 0, gap, dv, time_wanted)
        is_vehicle = (follower >= 0) & (follower < n_v)  # an obstacle has no acceleration
        return jnp.where(is_vehicle, acc, 0.0)

    me = jnp.arange(n_v)
    lane, target = tr.lane, tr.target_lane
    active_hdv = is_hdv & tr.present & ~tr.crashed
    changing = lane != target

    # HDV: abort a lane change if someone else is changing into the same lane just ahead.
    lead_proj = evx[None, :n_v] * cos_h[:, None] + evy[None, :n_v] * sin_h[:, None]
    dstar = behaviour.desired_gap(sc, tr.speed[:, None], tr.speed[:, None] - lead_proj,
                                  time_wanted[:, None] if varied else time_wanted)
    d = tr.x[None, :] - tr.x[:, None]
    rival = (
        tr.present[None, :]
        & (me[None, :] != me[:, None])
        & (lane[None, :] != target[:, None])
        & (target[None, :] == target[:, None])
        & (d > 0)
        & (d < dstar)
    )
    abort = active_hdv & changing & jnp.any(rival, axis=1)
    target = jnp.where(abort, lane, target)

    # Leaders on the current, the (old) target and the side lane; followers on the side lane
    # (and on the current lane when MOBIL is polite).
    side = _side_lane(sc, lane, tr.x, tr.y)
    polite = varied or sc.mobil_politeness != 0.0
    rear_lanes = jnp.stack([side, lane] if polite else [side], axis=1)
    nb = behaviour.find_neighbours(
        tr.x, ex, eon_lane, epresent, jnp.stack([lane, target, side], axis=1), rear_lanes
    )
    front_here, front_old_target, new_front = nb.front[:, 0], nb.front[:, 1], nb.front[:, 2]
    new_rear = nb.rear[:, 0]

    # HDV: every mobil_delay seconds, MOBIL on the side lane.
    due = active_hdv & ~changing & (tr.timer > sc.mobil_delay)
    self_a = idm_between(me, front_here)
    self_pred_a = idm_between(me, new_front)
    new_rear_pred_a = idm_between(new_rear, me)
    gain = self_pred_a - self_a
    if polite:
        rear_here = nb.rear[:, 1]
        gain = gain + (tr.politeness if varied else sc.mobil_politeness) * (
            new_rear_pred_a - idm_between(new_rear, new_front)
            + idm_between(rear_here, front_here) - idm_between(rear_here, me)
        )
    change = (
        due
        & (side >= 0)
        & (jnp.abs(tr.speed) >= 1.0)
        & (new_rear_pred_a >= -sc.mobil_max_braking)
        & (gain >= sc.mobil_min_acc_gain)
    )
    target = jnp.where(change, side, target).astype(jnp.int32)
    timer = jnp.where(due, 0.0, tr.timer)

    # Longitudinal control. HDVs: IDM on the current lane, and on the target lane while changing.
    acc_hdv = self_a
    front_target = jnp.where(
        target == lane, front_here, jnp.where(target == side, new_front, front_old_target)
    )
    acc_target = idm_between(me, front_target)
    acc_hdv = jnp.where(lane != target, jnp.minimum(acc_hdv, acc_target), acc_hdv)
    acc_hdv = jnp.clip(acc_hdv, -sc.idm_acc_max, sc.idm_acc_max)
    acc = jnp.where(is_av, control.speed_control(sc, tr.target_speed, tr.speed), acc_hdv)
    steer = control.steering_control(sc, tr.x, tr.y, tr.heading, tr.speed, target)

    # Move, reassign lanes, collide.
    x, y, heading, speed = control.kinematic_step(
        sc, tr.x, tr.y, cos_h, sin_h, tr.heading, tr.speed, steer, acc, tr.crashed
    )
    keep = tr.present
    x, y = jnp.where(keep, x, tr.x), jnp.where(keep, y, tr.y)
    heading, speed = jnp.where(keep, heading, tr.heading), jnp.where(keep, speed, tr.speed)
    lane = jnp.where(keep, road.closest_lane(sc, x, y, heading), tr.lane)

    c2, s2 = jnp.cos(heading), jnp.sin(heading)
    half_l = ext(jnp.full((n_v,), sc.vehicle_length / 2.0), sc.obstacle_length / 2.0)
    half_w = ext(jnp.full((n_v,), sc.vehicle_width / 2.0), sc.obstacle_width / 2.0)
    hit = collisions(
        ext(x, sc.merge_end), ext(y, sc.merge_lane_y), ext(c2, 1.0), ext(s2, 0.0),
        ext(speed, 0.0), half_l, half_w, epresent, sc.dt,
    )
    crashed = tr.crashed | hit[:n_v]
    return Traffic(x, y, heading, speed, lane, target, tr.target_speed, crashed, tr.present,
                   timer + sc.dt, tr.time_wanted, tr.politeness)

