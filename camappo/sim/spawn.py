"""Where vehicles start (Table 1, Fig. 4, Section 5.2.1; slots of MARL_CAVs).

Vehicle slots are fixed: AVs first (``max_avs`` slots), then HDVs (``max_hdvs``); ``present``
masks the slots unused in this episode. AV 0 spawns on the first straight (lane 0), AV 1 on the
second straight (lane 1), the other AVs on the ramp. HDVs are dealt to the three lanes in turn,
in a random lane order, so that they spread over all lanes (at most one more on any lane than on
another), each on a free slot. Within a lane slots are drawn without replacement; positions get
U[-1.5, 1.5] m of noise and speeds U[25, 27] m/s.

The traffic mode (``Scenario.traffic``) sets the HDV count and the slots; under "mixture" each
episode first draws its mode, then spawns with that mode's count and slots. The driver population
(``Scenario.hdv_drivers``) gives each HDV its IDM v0, time gap and MOBIL politeness; "identical"
is the paper's (v0 = the spawn speed, the Scenario's constants). Both draw from keys of their own,
so the paper's traffic keeps its draws.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from camappo.scenario import (
    DRIVER_POPULATIONS, LANE_MAIN_0, LANE_MAIN_1, LANE_RAMP, N_LANES, TRAFFIC_MIXTURE,
    TRAFFIC_MODES, Scenario,
)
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
    desired_speed: jnp.ndarray  # [V] m/s, IDM's v0 of the HDVs (AV slots: their speed, unused)
    time_wanted: jnp.ndarray  # [V] s, IDM's desired time gap
    politeness: jnp.ndarray  # [V] MOBIL politeness


def _ranks(scores):
    """Rank of each entry within its row (0 = smallest; ties by position): a random
    permutation without a sort, which XLA CPU runs slowly on tiny arrays."""
    a, b = scores[:, :, None], scores[:, None, :]
    pos = jnp.arange(scores.shape[1])
    before = (b < a) | ((b == a) & (pos[None, None, :] < pos[None, :, None]))
    return jnp.sum(before, axis=2)


class Layout(NamedTuple):
    """An episode's HDV count range and slots: Python values, or traced ones under "mixture"."""

    hdv_lo: Any
    hdv_hi: Any  # inclusive
    main: Any  # [W] m, slot x (padded past n_main)
    ramp: Any  # [W] m
    n_main: Any
    n_ramp: Any
    width: int  # static


def layout(key, sc: Scenario) -> Layout:
    """The slots and HDV count range of this episode: the Scenario's, or under "mixture" those
    of a mode drawn from ``key`` by the modes' ``mixture_share``."""
    if sc.traffic != TRAFFIC_MIXTURE:
        n_main, n_ramp = len(sc.main_spawn_slots), len(sc.ramp_spawn_slots)
        return Layout(sc.hdv_count[0], sc.hdv_count[1], jnp.asarray(sc.main_spawn_slots,
                      jnp.float32), jnp.asarray(sc.ramp_spawn_slots, jnp.float32), n_main,
                      n_ramp, max(n_main, n_ramp))
    modes = list(TRAFFIC_MODES.values())
    width = max(max(len(m.main_spawn_slots), len(m.ramp_spawn_slots)) for m in modes)

    def table(rows):
        return jnp.asarray([r + (r[-1],) * (width - len(r)) for r in rows], jnp.float32)

    edges = jnp.cumsum(jnp.asarray([x.mixture_share for x in modes], jnp.float32))
    m = jnp.minimum(jnp.sum(jax.random.uniform(key, (), maxval=edges[-1]) >= edges),
                    len(modes) - 1)
    pick = lambda values: jnp.asarray(values)[m]  # noqa: E731
    return Layout(pick([x.hdv_count[0] for x in modes]), pick([x.hdv_count[1] for x in modes]),
                  table([x.main_spawn_slots for x in modes])[m],
                  table([x.ramp_spawn_slots for x in modes])[m],
                  pick([len(x.main_spawn_slots) for x in modes]),
                  pick([len(x.ramp_spawn_slots) for x in modes]), width)


def drivers(key, sc: Scenario, speed):
    """(desired_speed, time_wanted, politeness) [V] of every slot: each HDV's kind drawn by the
    population's shares, then each parameter uniformly in the kind's range. "identical": v0 =
    ``speed`` (the spawn speed) and the Scenario's constants."""
    n_v = sc.max_vehicles
    kinds = list(DRIVER_POPULATIONS[sc.hdv_drivers].values())
    if not kinds:
        return (speed, jnp.full((n_v,), sc.idm_time_wanted, jnp.float32),
                jnp.full((n_v,), sc.mobil_politeness, jnp.float32))
    k_kind, k_v0, k_t, k_p = jax.random.split(key, 4)
    shares = jnp.asarray([d.share for d in kinds], jnp.float32)
    edges = jnp.cumsum(shares) / jnp.sum(shares)
    kind = jnp.minimum(jnp.sum(jax.random.uniform(k_kind, (n_v,))[:, None] >= edges[None, :],
                               axis=1), len(kinds) - 1)

    def draw(k, name):
        lo = jnp.asarray([getattr(d, name)[0] for d in kinds], jnp.float32)[kind]
        hi = jnp.asarray([getattr(d, name)[1] for d in kinds], jnp.float32)[kind]
        return lo + jax.random.uniform(k, (n_v,)) * (hi - lo)

    is_av = jnp.arange(n_v) < sc.max_avs
    v0 = jnp.where(is_av, speed, draw(k_v0, "desired_speed"))
    t = jnp.where(is_av, sc.idm_time_wanted, draw(k_t, "time_wanted"))
    p = jnp.where(is_av, sc.mobil_politeness, draw(k_p, "politeness"))
    return v0, t, p


def spawn(key, sc: Scenario) -> Spawn:
    k_nav, k_nhdv, k_perm, k_order, k_noise, k_speed = jax.random.split(key, 6)
    lay = layout(jax.random.fold_in(key, 7), sc)
    n_avs = jax.random.randint(k_nav, (), sc.av_count[0], sc.av_count[1] + 1)
    n_hdvs = jax.random.randint(k_nhdv, (), lay.hdv_lo, lay.hdv_hi + 1)
    n_main, n_ramp, width = lay.n_main, lay.n_ramp, lay.width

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
    slot_x = jnp.where(
        lane == LANE_RAMP,
        lay.ramp[jnp.clip(slot_index, 0, n_ramp - 1)],
        lay.main[jnp.clip(slot_index, 0, n_main - 1)],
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
    v0, time_wanted, politeness = drivers(jax.random.fold_in(key, 8), sc, speed)
    return Spawn(x, y, heading, speed, lane, present, n_avs, n_hdvs, v0, time_wanted, politeness)
