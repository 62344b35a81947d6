"""Where vehicles start (Table 1, Fig. 4, Section 5.2.1; slots of MARL_CAVs).

Vehicle slots are fixed: AVs first (``max_avs`` slots), then HDVs (``max_hdvs``); ``present``
masks the slots unused in this episode. AV 0 spawns on the first straight (lane 0), AV 1 on the
second straight (lane 1), the other AVs on the ramp. HDVs are dealt to the three lanes in turn,
in a random lane order, so that they spread over all lanes (at most one more on any lane than on
another), each on a free slot. Within a lane slots are drawn without replacement; positions get
U[-1.5, 1.5] m of noise and speeds U[25, 27] m/s.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from camappo.scenario import LANE_MAIN_0, LANE_MAIN_1, LANE_RAMP, N_LANES, Scenario
from camappo.sim import road

FAR_AWAY = -1.0e4  # m, x of absent slots: out of every lane, perception range and collision


class Spawn(NamedTuple):
    x: jnp.ndarray  # [V] m
    y: jnp.ndarray  # [V] m
    heading: jnp.ndarray  # [V] rad
    speed: jnp.ndarray  # [V] m/s
    lane: jnp.ndarray  # [V] int, logical lane
    present: jnp.ndarray  # [V] bool
    n_avs: jnp.ndarray  # int
    n_hdvs: jnp.ndarray  # int


def _ranks(scores):
    """Rank of each entry within its row (0 = smallest; ties by position): a random
    permutation without a sort, which XLA CPU runs slowly on tiny arrays."""
    a, b = scores[:, :, None], scores[:, None, :]
    pos = jnp.arange(scores.shape[1])
    before = (b < a) | ((b == a) & (pos[None, None, :] < pos[None, :, None]))
    return jnp.sum(before, axis=2)


def spawn(key, sc: Scenario) -> Spawn:
    k_nav, k_nhdv, k_perm, k_order, k_noise, k_speed = jax.random.split(key, 6)
    n_avs = jax.random.randint(k_nav, (), sc.av_count[0], sc.av_count[1] + 1)
    n_hdvs = jax.random.randint(k_nhdv, (), sc.hdv_count[0], sc.hdv_count[1] + 1)
    n_main, n_ramp = len(sc.main_spawn_slots), len(sc.ramp_spawn_slots)
    width = max(n_main, n_ramp)

    # One random order of slots per lane: rank[lane, k] is when slot k is drawn on that lane.
    scores = jax.random.uniform(k_perm, (N_LANES, width))
    n_slots = jnp.asarray([n_main, n_main, n_ramp])
    scores = jnp.where(jnp.arange(width)[None, :] < n_slots[:, None], scores, 2.0)
    rank = _ranks(scores)

    # AVs: lane and rank (how many earlier vehicles took a slot on that lane).
    av = jnp.arange(sc.max_avs)
    av_lane = jnp.where(av == 0, LANE_MAIN_0, jnp.where(av == 1, LANE_MAIN_1, LANE_RAMP))
    av_rank = jnp.where(av < 2, 0, av - 2)
    # AVs already using each lane: 1 on each main lane (if present), n_avs - 2 on the ramp.
    used = jnp.stack([jnp.minimum(n_avs, 1), jnp.clip(n_avs - 1, 0, 1), jnp.maximum(n_avs - 2, 0)])

    # HDVs: dealt to lanes in a random order, round robin.
    lane_rank = _ranks(jax.random.uniform(k_order, (1, N_LANES)))[0]
    lane_order = jnp.argmax(lane_rank[None, :] == jnp.arange(N_LANES)[:, None], axis=1)
    hdv = jnp.arange(sc.max_hdvs)
    hdv_lane = lane_order[hdv % N_LANES]
    hdv_rank = used[hdv_lane] + hdv // N_LANES

    lane = jnp.concatenate([av_lane, hdv_lane]).astype(jnp.int32)
    rank_in_lane = jnp.concatenate([av_rank, hdv_rank])
    present = jnp.concatenate([av < n_avs, hdv < n_hdvs])

    # The slot drawn at position `rank` of the vehicle's lane.
    slot_index = jnp.argmax(rank[lane] == rank_in_lane[:, None], axis=1)
    main = jnp.asarray(sc.main_spawn_slots, jnp.float32)
    ramp = jnp.asarray(sc.ramp_spawn_slots, jnp.float32)
    slot_x = jnp.where(
        lane == LANE_RAMP,
        ramp[jnp.clip(slot_index, 0, n_ramp - 1)],
        main[jnp.clip(slot_index, 0, n_main - 1)],
    )
    n_v = sc.max_vehicles
    noise = jax.random.uniform(
        k_noise, (n_v,), minval=-sc.spawn_position_noise, maxval=sc.spawn_position_noise
    )
    x = slot_x + noise
    y = road.lane_center_y(sc, lane, x)
    heading = road.lane_heading(sc, lane, x)
    speed = jax.random.uniform(
        k_speed, (n_v,), minval=sc.spawn_speed[0], maxval=sc.spawn_speed[1]
    )
    x = jnp.where(present, x, FAR_AWAY - 100.0 * jnp.arange(n_v))
    y = jnp.where(present, y, 0.0)
    heading = jnp.where(present, heading, 0.0)
    speed = jnp.where(present, speed, 0.0)
    return Spawn(x, y, heading, speed, lane, present, n_avs, n_hdvs)
