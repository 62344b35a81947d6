"""The reward of Eqs. 1-7, written once.

Per AV and decision, r = w_c r_c + w_s r_s + w_h r_h + w_m r_m + w_l r_l with
  r_c = -1 on collision                                   (Eq. 2)
  r_s = clip((v - v_min) / (v_max - v_min), 0, 1)          (Eq. 3, clipped as in MARL_CAVs)
  r_h = min(log(d / (t_h v)), 0), 0 when v <= 0            (Eq. 4; d = headway, capped at 60 m)
  r_m = -exp(-(x - x_end)^2 / (10 L)) on the merge lane    (Eq. 5; x_end = 420 m, L = 100 m)
  r_l = -1 when the AV starts a lane change                (Eq. 6)
and the regional reward of Eq. 7 averages r over the AV and the AVs it observes.
All functions take plain arrays (NumPy or JAX).
"""

from __future__ import annotations

import jax.numpy as jnp

from camappo.scenario import Scenario

TERMS: tuple[str, ...] = ("collision", "speed", "headway", "merge", "lane_change")


def headway_distance(sc: Scenario, x, lane, present, n_avs: int):
    """[A] distance (m) from each AV to the nearest vehicle ahead on its lane, capped.

    As MARL_CAVs: centre-to-centre difference in x of vehicles (not the obstacle) on the same
    lane with a larger x; ``headway_cap`` when there is none.
    """
    ax, alane = x[:n_avs], lane[:n_avs]
    dx = x[None, :] - ax[:, None]  # [A, V]
    ahead = present[None, :] & (lane[None, :] == alane[:, None]) & (dx > 0)
    return jnp.minimum(jnp.min(jnp.where(ahead, dx, jnp.inf), axis=1), sc.headway_cap)


def reward_terms(sc: Scenario, speed, crashed, headway, on_merge_lane, x, lane_change):
    """[A, 5] unscaled terms (r_c, r_s, r_h, r_m, r_l), each before its weight."""
    v_min, v_max = sc.reward_speed_range
    r_c = -crashed.astype(jnp.float32)
    r_s = jnp.clip((speed - v_min) / (v_max - v_min), 0.0, 1.0)
    safe_v = jnp.where(speed > 0, speed, 1.0)
    r_h = jnp.where(
        speed > 0, jnp.minimum(jnp.log(jnp.maximum(headway, 1e-6) / (sc.headway_time * safe_v)), 0.0), 0.0
    )
    merge_l = sc.merge_lane_length
    r_m = jnp.where(on_merge_lane, -jnp.exp(-((x - sc.merge_end) ** 2) / (10.0 * merge_l)), 0.0)
    r_l = -lane_change.astype(jnp.float32)
    return jnp.stack([r_c, r_s, r_h, r_m, r_l], axis=-1)


def weights(sc: Scenario):
    return jnp.asarray(
        [sc.w_collision, sc.w_speed, sc.w_headway, sc.w_merge, sc.w_lane_change], jnp.float32
    )


def local_reward(sc: Scenario, terms):
    """Eq. 1: [A] weighted sum of the terms."""
    return terms @ weights(sc)


def regional_reward(local, seen):
    """Eq. 7: [A] mean of the local rewards of the AVs in ``seen`` ([A, A] bool, diagonal set)."""
    counts = jnp.maximum(jnp.sum(seen, axis=1), 1)
    return (seen.astype(local.dtype) @ local) / counts
