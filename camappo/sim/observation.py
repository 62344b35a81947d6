"""The AV observation (Section 3.2; highway-env ``KinematicObservation``), written once.

Per AV: N rows x (presence, x, y, vx, vy). Row 0 is the
ego in absolute coordinates; rows 1..N-1 are the nearest other vehicles within
``perception_distance`` (Euclidean, nearest first), relative to the ego; rows beyond what is
seen are zero with presence 0. The merge-end obstacle is not a vehicle and is not observed.
Features are built in physical units (so that the attack of Eq. 13 adds noise in metres and
m/s) and then normalised by ``normalise``.

These functions take plain arrays (NumPy or JAX) so that every backend calls the same code.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from camappo.scenario import Scenario


class Seen(NamedTuple):
    index: jnp.ndarray  # [A, N-1] int32 vehicle index of each observed row, -1 if none
    valid: jnp.ndarray  # [A, N-1] bool


def nearest_vehicles(sc: Scenario, x, y, present, n_observers: int, hidden=None) -> Seen:
    """The N-1 nearest present vehicles within range of each of the first ``n_observers``;
    ``hidden`` [n_observers, V] (missing detections) takes vehicles out of an observer's
    candidates, so the next nearest fill its rows, as in an object list that lacks them."""
    n_v = x.shape[0]
    k = sc.obs_vehicles - 1
    ox, oy = x[:n_observers], y[:n_observers]
    dist2 = (x[None, :] - ox[:, None]) ** 2 + (y[None, :] - oy[:, None]) ** 2  # [A, V]
    visible = (
        present[None, :]
        & (jnp.arange(n_v)[None, :] != jnp.arange(n_observers)[:, None])
        & (dist2 < sc.perception_distance**2)
    )
    if hidden is not None:
        visible = visible & ~hidden
    score = jnp.where(visible, -dist2, -jnp.inf)
    k_eff = min(k, n_v - 1)
    if k_eff > 0:
        top, index = jax.lax.top_k(score, k_eff)
        valid = jnp.isfinite(top) & present[:n_observers, None]
    else:
        index = jnp.zeros((n_observers, 0), jnp.int32)
        valid = jnp.zeros((n_observers, 0), bool)
    pad = k - k_eff
    if pad:
        index = jnp.pad(index, ((0, 0), (0, pad)))
        valid = jnp.pad(valid, ((0, 0), (0, pad)))
    index = jnp.where(valid, index, -1).astype(jnp.int32)
    return Seen(index, valid)


def kinematic_rows(x, y, vx, vy, present, seen: Seen):
    """[A, N, 5] observation in physical units (m, m/s), before noise and normalisation."""
    n_obs = seen.index.shape[0]
    feats = jnp.stack([x, y, vx, vy], axis=-1)  # [V, 4]
    ego = feats[:n_obs]  # [A, 4]
    others = feats[jnp.clip(seen.index, 0)] - ego[:, None, :]  # [A, N-1, 4]
    others = jnp.where(seen.valid[..., None], others, 0.0)
    ego_present = present[:n_obs]
    ego = jnp.where(ego_present[:, None], ego, 0.0)
    rows = jnp.concatenate([ego[:, None, :], others], axis=1)  # [A, N, 4]
    presence = jnp.concatenate([ego_present[:, None], seen.valid], axis=1).astype(rows.dtype)
    return jnp.concatenate([presence[..., None], rows], axis=-1)


def feature_scale(sc: Scenario, dtype=jnp.float32):
    """[5] what each column is divided by to normalise it: highway-env's ranges for x, y, vx,
    vy; 1 for the presence flag."""
    return jnp.asarray((1.0,) + tuple(sc.obs_range), dtype)


def normalise(sc: Scenario, obs):
    """Map x, y, vx, vy by highway-env's feature ranges onto [-1, 1] (clip at +-obs_clip); the
    presence flag stays as it is."""
    out = jnp.clip(obs[..., 1:5] / feature_scale(sc, obs.dtype)[1:5], -sc.obs_clip, sc.obs_clip)
    return jnp.concatenate([obs[..., :1], out, obs[..., 5:]], -1)


def seen_avs(seen: Seen, av_present):
    """[A, A] bool: AV i observes AV j (i sees itself), for the regional reward of Eq. 7."""
    n_av = av_present.shape[0]
    hits = (seen.index[:, :, None] == jnp.arange(n_av)[None, None, :]) & seen.valid[:, :, None]
    return (jnp.any(hits, axis=1) | jnp.eye(n_av, dtype=bool)) & av_present[None, :]


def row_ids(seen: Seen, present_av):
    """[A, N] the vehicle slot of each observation row: row 0 the AV itself, -1 for none."""
    n_av = present_av.shape[0]
    ego = jnp.where(present_av, jnp.arange(n_av), -1)[:, None]
    return jnp.concatenate([ego, seen.index], axis=1)


def absolute(rows):
    """[..., N, 4] each row's x, y, vx, vy as absolute values (the ego's row 0 plus the relative
    row; row 0 itself), from rows [..., N, 5] in physical units."""
    ego = rows[..., :1, 1:5]
    first = jnp.arange(rows.shape[-2])[:, None] == 0
    return jnp.where(first, ego, ego + rows[..., 1:5])


def estimates(rows, ids, n_vehicles: int):
    """(estimate [A, V, 4], sees [A, V] bool): each AV's estimate of each vehicle's absolute
    state (``absolute`` of its rows [A, N, 5] of vehicle slots ``ids`` [A, N]; 0 where it has
    none), and which vehicles it observes (in one row at most); rows of nobody write nowhere."""
    n_av = ids.shape[0]
    observer = jnp.arange(n_av)[:, None]
    slot = jnp.where(ids >= 0, ids, n_vehicles)
    estimate = jnp.zeros((n_av, n_vehicles, 4), rows.dtype).at[observer, slot].set(
        absolute(rows), mode="drop")
    sees = jnp.zeros((n_av, n_vehicles), bool).at[observer, slot].set(True, mode="drop")
    return estimate, sees


def fuse(sc: Scenario, rows, ids, n_vehicles: int):
    """Cooperative perception (``Scenario.v2v_fusion``): the rows [A, N, 5] (physical units,
    as each AV perceives them, attacked or not) of vehicle slots ``ids`` [A, N] become what
    the team perceives. Every AV's estimate of a vehicle's absolute state (``absolute``) is
    fused over the AVs that observe it by their median, each AV's sensor noise being
    independent and the channel trusted (one faulty sensor among three observers is
    outvoted); each AV's rows are then its N-1 nearest among the vehicles anyone observes,
    relative to its own fused state (``nearest_vehicles``, ``kinematic_rows``). Without noise
    they are the AV's own rows."""
    estimate, sees = estimates(rows, ids, n_vehicles)
    known = jnp.any(sees, axis=0)  # [V]: somebody observes it
    median = jnp.nanmedian(jnp.where(sees[..., None], estimate, jnp.nan), axis=0)
    fx, fy, fvx, fvy = jnp.moveaxis(jnp.where(known[:, None], median, 0.0), -1, 0)
    return kinematic_rows(fx, fy, fvx, fvy, known,
                          nearest_vehicles(sc, fx, fy, known, ids.shape[0]))


def shared(ids, sees):
    """[A, N] bool: a connected teammate also observes the vehicle of each row, given the rows'
    vehicle slots ``ids`` [A, N] and which vehicles each AV ``sees`` [A, V] (``estimates``)."""
    seen = sees.astype(jnp.int32)
    by_team = jnp.sum(seen, axis=0)[None] - seen  # [A, V]
    return (ids >= 0) & (by_team[jnp.arange(ids.shape[0])[:, None], jnp.clip(ids, 0)] > 0)


def check(sc: Scenario, rows, ids, n_vehicles: int, age=None, known=None):
    """Cross-checked perception (``Scenario.v2v_check``): the rows [A, N, 5] (physical units,
    as each AV perceives them, attacked or not) of vehicle slots ``ids`` [A, N], with the
    columns of ``CHECK_FEATURES`` appended: [A, N, 12]. Per row: whether a connected teammate
    also observes that vehicle, and this AV's estimate of its absolute state (``absolute``)
    minus the mean of the teammates' estimates, divided by the feature ranges like x, y, vx, vy
    (0 where no teammate observes it). Row 0 also counts the vehicles it should see but does
    not (``unseen``): those a teammate observes, within range and nearer (by the teammates'
    estimate) than this AV's farthest row, or anywhere in range while it has an empty row;
    the other rows carry 0 there. Row 0 carries, last, how many decisions old the AV's rows
    are (``age`` [A], from their time stamp: ``attack.age``; None: fresh), since a lag common
    to every view shows as no disagreement. Without a fault every difference, count and age is
    0 (up to rounding), so a fault on one view shows as disagreement; the channel is trusted,
    and unlike ``fuse`` the AV keeps its own rows. ``known``: ``estimates`` of the rows, if
    the caller has them."""
    observer = jnp.arange(ids.shape[0])[:, None]
    estimate, sees = estimates(rows, ids, n_vehicles) if known is None else known
    seen = sees.astype(rows.dtype)
    # the teammates' count and mean estimate of each vehicle, per observer [A, V]: everyone's
    # less the observer's own
    by_team = jnp.sum(seen, axis=0)[None] - seen
    team = ((jnp.sum(estimate, axis=0)[None] - estimate)
            / jnp.maximum(by_team, 1.0)[..., None])  # [A, V, 4]
    own = absolute(rows)  # [A, N, 4]
    at = jnp.clip(ids, 0)
    checked = shared(ids, sees)
    diff = (own - team[observer, at]) / feature_scale(sc, rows.dtype)[1:5]
    diff = jnp.where(checked[..., None], jnp.clip(diff, -sc.obs_clip, sc.obs_clip), 0.0)
    # unseen: vehicles the teammates see, this AV not, within what its own rows reach
    gap = jnp.hypot(team[..., 0] - own[:, :1, 0], team[..., 1] - own[:, :1, 1])  # [A, V]
    filled = rows[:, 1:, 0] > 0
    farthest = jnp.where(jnp.all(filled, axis=1),
                         jnp.max(jnp.hypot(rows[:, 1:, 1], rows[:, 1:, 2]), axis=1),
                         sc.perception_distance)
    reach = jnp.minimum(farthest, sc.perception_distance)[:, None]
    unseen = jnp.sum((by_team > 0) & ~sees & (gap < reach), axis=1).astype(rows.dtype)
    unseen = jnp.where(ids[:, 0] >= 0, unseen, 0.0)  # absent AVs count nothing
    first = jnp.arange(rows.shape[1])[None, :] == 0
    age = jnp.zeros(ids.shape[0], rows.dtype) if age is None else age.astype(rows.dtype)
    return jnp.concatenate([rows, checked[..., None].astype(rows.dtype), diff,
                            jnp.where(first, unseen[:, None], 0.0)[..., None],
                            jnp.where(first, age[:, None], 0.0)[..., None]], axis=-1)


REPAIR_THRESHOLD = 0.5  # sigma: far above rounding (~1e-5 sigma), far below K = 1 noise


def _pairs(sc: Scenario, estimate, sees, threshold: float):
    """([A, A] disagree, [A, A] agree): two AVs disagree when their estimates of some vehicle
    they both observe differ by more than ``threshold`` ``attack_sigma`` in any feature, and
    agree when they observe a vehicle in common and do not disagree."""
    n_av = sees.shape[0]
    sigma = jnp.asarray(sc.attack_sigma, estimate.dtype)
    common = sees[:, None, :] & sees[None, :, :]  # [A, A, V]
    gap = jnp.max(jnp.abs(estimate[:, None] - estimate[None, :]) / sigma, axis=-1)
    other = ~jnp.eye(n_av, dtype=bool)
    disagree = jnp.any(common & (gap > threshold), axis=-1) & other
    return disagree, jnp.any(common, axis=-1) & other & ~disagree


def trusted(sc: Scenario, estimate, sees, age=None, threshold: float = REPAIR_THRESHOLD):
    """[A] bool: the AVs whose view the team trusts, given each AV's estimates [A, V, 4] of
    the vehicles it ``sees`` [A, V] (``estimates``) and how old its rows are (``age`` [A]).

    The fewest faulty views that explain every disagreement (``_pairs``) are the smallest set
    of AVs touching every disagreeing pair; it is approximated greedily: the AVs with the most
    disagreements among those still trusted (ties broken by the fewest agreements) lose trust,
    all of them when they tie, until no two trusted AVs disagree. A lone pair that disagrees
    loses both: nobody can tell which is right. Old rows (``age`` > 0) are never trusted.
    Without a fault every AV is trusted."""
    return _vote(*_pairs(sc, estimate, sees, threshold), age)


def _vote(disagree, agree, age=None):
    """``trusted``'s rounds, given the [A, A] pairs that disagree and agree."""
    n_av = disagree.shape[0]
    trust = jnp.ones(n_av, bool) if age is None else age <= 0
    for _ in range(n_av):  # at least one AV leaves per round until none disagree
        n_dis = jnp.sum(disagree & trust[None, :], axis=1)
        n_agr = jnp.sum(agree & trust[None, :], axis=1)
        score = jnp.where(trust & (n_dis > 0), n_dis * n_av - n_agr, -1)
        top = jnp.max(score)
        trust = trust & ~((score == top) & (top >= 0))
    return trust


def repair(sc: Scenario, rows, ids, n_vehicles: int, age=None, known=None):
    """Repaired perception (``Scenario.v2v_repair``): the rows [A, N, 5] (physical units, as
    each AV perceives them, attacked or not) of vehicle slots ``ids`` [A, N], with the rows of
    an untrusted AV (``trusted``) replaced by the mean estimate of the corroborated AVs that
    observe the same vehicle (its own row 0 too, where one observes it), relative to its own
    row 0 as repaired. Corroborated: trusted and agreeing with another trusted AV, so that when
    every view is faulty the few left trusted (disagreeing with the others, agreeing with none)
    pass on nothing. Each AV keeps the vehicles it observes; a trusted AV keeps its rows as they
    are (no faulty estimate reaches it), and a row no corroborated AV observes stays as the AV
    perceives it. Without a fault nothing changes. ``known``: ``estimates`` of the rows, if the
    caller has them."""
    estimate, sees = estimates(rows, ids, n_vehicles) if known is None else known
    disagree, agree = _pairs(sc, estimate, sees, REPAIR_THRESHOLD)
    trust = _vote(disagree, agree, age)
    source = trust & jnp.any(agree & trust[None, :], axis=1)
    by = sees & source[:, None]  # [A, V]
    count = jnp.sum(by, axis=0)
    team = jnp.sum(jnp.where(by[..., None], estimate, 0.0), axis=0) / jnp.maximum(
        count, 1)[:, None].astype(rows.dtype)  # [V, 4]
    at = jnp.clip(ids, 0)
    mend = ~trust[:, None] & (ids >= 0) & (count[at] > 0)  # [A, N]
    fixed = jnp.where(mend[..., None], team[at], absolute(rows))
    first = jnp.arange(rows.shape[1])[:, None] == 0
    moved = (mend | mend[:, :1])[..., None]  # the rest keep their bits
    return rows.at[..., 1:5].set(jnp.where(
        moved, jnp.where(first, fixed, fixed - fixed[:, :1]), rows[..., 1:5]))


def perceive(sc: Scenario, rows, ids, age=None):
    """What each AV's policy reads of the rows [A, N, 5] (physical units, as each AV perceives
    them, attacked or not) of vehicle slots ``ids`` [A, N], through the scenario's V2V
    options: fused (``fuse``), or repaired (``repair``) and cross-checked (``check``, whose
    columns compare the views as perceived, before the repair); none: the rows themselves."""
    n_vehicles = sc.max_vehicles
    if sc.v2v_fusion:
        return fuse(sc, rows, ids, n_vehicles)
    if not (sc.v2v_repair or sc.v2v_check):
        return rows
    known = estimates(rows, ids, n_vehicles)  # once, for both
    out = repair(sc, rows, ids, n_vehicles, age, known) if sc.v2v_repair else rows
    if sc.v2v_check:
        out = check(sc, rows, ids, n_vehicles, age, known).at[..., :rows.shape[-1]].set(out)
    return out
