"""Human driver behaviour: IDM for longitudinal control, MOBIL for lane changes.

Both follow highway-env 1.12's ``IDMVehicle`` (acceleration, desired_gap, change_lane_policy,
mobil) formula for formula; the constants are Scenario fields. Everything is vectorised over the
vehicles of one environment: neighbour searches are small all-pairs tensors (a dozen vehicles),
which XLA fuses into a few loops.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from camappo.scenario import Scenario

EPS_NOT_ZERO = 1e-2  # highway-env utils.not_zero


def not_zero(x):
    """highway-env's not_zero: push |x| up to 0.01 keeping the sign (0 counts as positive)."""
    return jnp.where(jnp.abs(x) > EPS_NOT_ZERO, x, jnp.where(x >= 0, EPS_NOT_ZERO, -EPS_NOT_ZERO))


def _power(x, exponent: float):
    # Integer exponents (the default delta = 4) compile to multiplications, not exp/log.
    if float(exponent).is_integer():
        return x ** int(exponent)
    return x**exponent


def desired_gap(sc: Scenario, speed, dv, time_wanted=None):
    """IDM desired gap d* = d0 + v T + v dv / (2 sqrt(a b)) (m); dv = v - v_leader, projected.
    ``time_wanted``: T (s), per vehicle for drivers of their own; default the Scenario's."""
    ab = sc.idm_comfort_acc * sc.idm_comfort_dec
    t = sc.idm_time_wanted if time_wanted is None else time_wanted
    return sc.idm_distance_wanted + speed * t + speed * dv / (2.0 * math.sqrt(ab))


def idm_acceleration(sc: Scenario, speed, target_speed, has_front, gap, dv, time_wanted=None):
    """IDM acceleration (m/s^2), before the +-idm_acc_max clip.

    ``target_speed`` is the ego's own target speed, clipped to the lane speed limit (20 m/s by
    default) as highway-env does. Without a leader only the free-road term remains.
    ``time_wanted`` as in :func:`desired_gap`.
    """
    v0 = jnp.clip(target_speed, 0.0, sc.hdv_speed_limit)
    free = sc.idm_comfort_acc * (
        1.0 - _power(jnp.maximum(speed, 0.0) / jnp.abs(not_zero(v0)), sc.idm_delta)
    )
    interaction = sc.idm_comfort_acc * (
        desired_gap(sc, speed, dv, time_wanted) / not_zero(gap)) ** 2
    return free - jnp.where(has_front, interaction, 0.0)


class Neighbours(NamedTuple):
    """Nearest entity ahead of / behind each vehicle on some query lanes.

    Indices refer to the entity list (vehicles, then the obstacle); -1 means none. ``front`` has
    one column per front query lane, ``rear`` one per rear query lane.
    """

    front: jnp.ndarray  # [V, Qf]
    rear: jnp.ndarray  # [V, Qr]


def _on_query_lane(eon_lane, lanes):
    """[V, E, Q]: is entity j on lane ``lanes[i, q]`` (-1: no lane)?"""
    q = lanes[:, None, :]
    on = eon_lane[None, :, :]
    return ((q == 0) & on[..., 0:1]) | ((q == 1) & on[..., 1:2]) | ((q == 2) & on[..., 2:3])


def find_neighbours(x, ex, eon_lane, epresent, front_lanes, rear_lanes) -> Neighbours:
    """Leaders and followers of V vehicles at ``x`` among E entities (the first V are themselves).

    highway-env's Road.neighbour_vehicles: an entity is on lane L when ``eon_lane[j, L]``; the front
    one is the nearest with x_j >= x_i, the rear one the nearest with x_j < x_i. Only the lanes a
    vehicle asks about are searched (``front_lanes`` [V, Qf], ``rear_lanes`` [V, Qr]): the
    reductions over entities are the dearest part of a frame on CPU.
    """
    n_v, n_e = x.shape[0], ex.shape[0]
    dx = ex[None, :] - x[:, None]  # [V, E]
    not_self = jnp.arange(n_e)[None, :] != jnp.arange(n_v)[:, None]
    base = (epresent[None, :] & not_self)[:, :, None]
    dxl = dx[:, :, None]
    front_d = jnp.where(base & _on_query_lane(eon_lane, front_lanes) & (dxl >= 0), dxl, jnp.inf)
    rear_d = jnp.where(base & _on_query_lane(eon_lane, rear_lanes) & (dxl < 0), -dxl, jnp.inf)
    front = jnp.where(jnp.isfinite(jnp.min(front_d, axis=1)), jnp.argmin(front_d, axis=1), -1)
    rear = jnp.where(jnp.isfinite(jnp.min(rear_d, axis=1)), jnp.argmin(rear_d, axis=1), -1)
    return Neighbours(front.astype(jnp.int32), rear.astype(jnp.int32))


def gather(values, index):
    """values[index] along the entity axis for index arrays of any shape (-1 gives 0)."""
    picked = jnp.take(values, jnp.clip(index, 0, values.shape[-1] - 1), axis=-1)
    return jnp.where(index >= 0, picked, jnp.zeros_like(picked))


