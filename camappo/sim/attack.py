"""Observation attacks: the paper's Gaussian noise (Eq. 13) and stronger ones, written once.

Every attack perturbs x, y, vx, vy of the rows of the attacked AVs' observations, in physical
units before normalisation. Presence is never perturbed; rows with presence 0 (padding) stay zero
unless ``attack_absent_rows``. Only the attacked AVs' policy inputs change: the world, the other
AVs' observations and all rewards use the true state. ``Scenario.attack_kind`` names the attack:

- ``gaussian``: s + K N(0, sigma^2), Eq. 13 (unbounded; the paper's attack and the default);
- ``uniform``: s + U(-eps, eps) with the box eps = K sigma per feature;
- ``mad``: projected gradient ascent on the KL divergence between the victim's action
  distributions on the clean and the perturbed observation (maximal action difference, SA-PPO's
  MAD attack), inside the box;
- ``critic``: the same, descending the victim critic's value of the perturbed observation;
- ``learned``: the same, ascending the victim's log-probability of an action that a trained
  adversary policy chooses per AV and decision (``camappo.algos.adversary``; PA-AD's split of
  a learned "director" and a gradient "actor", Sun et al. 2022).

``attack_drift`` < 2 couples these three in time (GRAD's temporally coupled perturbations,
Liang et al. 2024): each observed vehicle's perturbation starts where it was at the last
decision and moves at most ``attack_drift`` eps per feature (``pgd``'s ``prev``; the episode
runner carries it).

Persistent faults remember across decisions; the environment carries their ``Fault`` state:

- ``correlated``: AR(1) noise, u_t = rho u_(t-1) + sqrt(1 - rho^2) z_t with z_t ~ N(0, 1) and
  the perturbation K sigma u_t, one u per observer and observed vehicle; its marginal at every
  decision is Eq. 13's K N(0, sigma^2), and rho = 0 (``attack_correlation``) is Eq. 13 exactly;
- ``bias``: the same with rho = 1, an offset drawn once per episode;
- ``missing``: another vehicle goes undetected (the next nearest fill the rows, as in an object
  list that lacks it), a two-state Markov chain per observer and vehicle with stationary share
  ``attack_drop`` and mean run ``attack_drop_run`` decisions (occlusion; ``hidden``);
- ``stale``: the attacked AV receives its observation of ``attack_delay`` decisions ago
  (latency, a dropped link), with the time it was sensed (``age``).

K > 0 switches missing and stale detections on; their size is set by their own fields.

sigma = (10 m, 1 m, 2 m/s, 0.2 m/s) for every kind, so K keeps its meaning across attacks. The
drawn kinds (gaussian, uniform and the persistent ones) come from the key alone (``perturb``,
``persist``, applied by the environment); the others need the victim network (``adaptive``,
applied by the evaluation, which knows the victim); with an adaptive kind the environment
itself leaves the observation clean.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

from camappo.scenario import (
    ADAPTIVE_ATTACKS, ATTACK_ALL, ATTACK_ALL_OR_NONE, ATTACK_EITHER, ATTACK_FIRST, ATTACK_NONE,
    ATTACK_RANDOM, ATTACK_SECOND, FEATURES, PERSISTENT_ATTACKS, Scenario,
)
from camappo.sim.observation import normalise

# victim(obs_normalised [A, N, 5]) -> (masked logits [A, 5], values [A]): impossible actions
# carry the policy's large negative logit, so they get no probability
Victim = Callable[[jnp.ndarray], tuple[jnp.ndarray, jnp.ndarray]]


def attacked_avs(key, target, av_present):
    """[A] bool: which AVs are attacked this episode for the (possibly traced) target code.

    first-straight / second-straight: the AV that spawned on lane 0 / 1 (AV 0 / AV 1);
    random: one present AV drawn uniformly; all: every present AV; either-straight: AV 0 or AV 1
    with probability 1/2 each (a training attack covering both test scenarios); all-or-none:
    every AV in half of the episodes, nobody in the others (a training attack that keeps clean
    observations in the training data); none: nobody.
    """
    n_av = av_present.shape[0]
    idx = jnp.arange(n_av)
    logits = jnp.where(av_present, 0.0, -jnp.inf)
    pick = jax.random.categorical(key, logits)
    side = jax.random.bernoulli(jax.random.fold_in(key, 1)).astype(jnp.int32)  # 0: AV 0, 1: AV 1
    everyone = jax.random.bernoulli(jax.random.fold_in(key, 2))
    mask = jnp.select(
        [target == ATTACK_FIRST, target == ATTACK_SECOND, target == ATTACK_RANDOM,
         target == ATTACK_EITHER, target == ATTACK_ALL_OR_NONE],
        [idx == 0, idx == 1, idx == pick, idx == side, jnp.broadcast_to(everyone, idx.shape)],
        target == ATTACK_ALL,
    )
    return mask & av_present


def rows(sc: Scenario, obs, attacked):
    """[A, N] bool: the observation rows an attack may change."""
    out = jnp.broadcast_to(attacked[:, None], obs.shape[:-1])
    if not sc.attack_absent_rows:
        out = out & (obs[..., 0] > 0)
    return out


def box(sc: Scenario, k, dtype=jnp.float32):
    """[4] the per-feature bound eps = K sigma of the bounded attacks (m, m, m/s, m/s)."""
    return jnp.asarray(sc.attack_sigma, dtype) * k


def noise(sc: Scenario, key, obs, attacked, k):
    """K * N(0, sigma^2) for features x, y, vx, vy of the attacked AVs' rows, else 0: [A, N, 4].

    obs: [A, N, 5] in physical units; attacked: [A] bool; k: noise intensity (may be traced)."""
    eps = jax.random.normal(key, obs.shape[:-1] + (4,), obs.dtype)
    return jnp.where(rows(sc, obs, attacked)[..., None], eps * box(sc, k, obs.dtype), 0.0)


def uniform_noise(sc: Scenario, key, obs, attacked, k):
    """U(-K sigma, K sigma) per feature of the attacked rows, else 0: [A, N, 4]."""
    u = jax.random.uniform(key, obs.shape[:-1] + (4,), obs.dtype, -1.0, 1.0)
    return jnp.where(rows(sc, obs, attacked)[..., None], u * box(sc, k, obs.dtype), 0.0)


def project(sc: Scenario, delta, obs, attacked, k, prev=None, free=None):
    """``delta`` [A, N, 4] clipped into the box and zeroed outside the attacked rows (and
    outside ``free`` [A, N], where given); with the previous decision's perturbation ``prev``
    [A, N, 4] also into ``attack_drift`` eps of it (a temporally coupled attack)."""
    eps = box(sc, k, delta.dtype)
    lo, hi = -eps, eps
    if prev is not None:
        step = sc.attack_drift * eps
        lo, hi = jnp.maximum(lo, prev - step), jnp.minimum(hi, prev + step)
    may = rows(sc, obs, attacked) if free is None else rows(sc, obs, attacked) & free
    return jnp.where(may[..., None], jnp.clip(delta, lo, hi), 0.0)


def apply(obs, delta):
    """The perturbed observation: ``delta`` added to x, y, vx, vy; the presence flag
    untouched."""
    return obs.at[..., 1:5].add(delta)


@struct.dataclass
class Fault:
    """What a persistent fault remembers between decisions (empty arrays for other kinds)."""

    noise: jnp.ndarray  # [A, V, 4] unit-normal u per observer and observed vehicle
    missing: jnp.ndarray  # [A, V] bool: the observer misses that vehicle now
    history: jnp.ndarray  # [d, A, N, 5] the observer's last d clean rows, oldest first
    history_ids: jnp.ndarray  # [d, A, N] the vehicle slots of those rows


def init_fault(sc: Scenario, key) -> Fault:
    """The fault state at an episode's start: u from the stationary N(0, 1), missing from the
    stationary share; the history is filled by the episode's first observation."""
    kind, n_av, n_v = sc.attack_kind, sc.max_avs, sc.max_vehicles
    empty = jnp.zeros((0,), jnp.float32)
    noise = jax.random.normal(key, (n_av, n_v, 4)) if kind in ("correlated", "bias") else empty
    missing = (jax.random.bernoulli(jax.random.fold_in(key, 1), sc.attack_drop, (n_av, n_v))
               if kind == "missing" else jnp.zeros((0,), bool))
    stale = kind == "stale"
    # the clean rows' own five columns (``v2v_check`` appends its columns afterwards)
    history = (jnp.zeros((sc.attack_delay, n_av, sc.obs_vehicles, len(FEATURES)), jnp.float32)
               if stale else empty)
    history_ids = jnp.zeros((sc.attack_delay, n_av, sc.obs_vehicles) if stale else (0,),
                            jnp.int32)
    return Fault(noise, missing, history, history_ids)


def persist(sc: Scenario, key, obs, ids, fault: Fault, attacked, k, target, fresh):
    """(observation [A, N, 5] in physical units, the fault's next state, the vehicle slots
    [A, N] of its rows) under the scenario's correlated noise, bias or stale observations
    (missing detections: ``hidden``).

    ``ids`` [A, N]: the vehicle slot of each row (row 0 the observer itself; -1 none);
    ``fresh``: the episode's first observation. Skipped, state kept, while nobody can be
    attacked (target none or K = 0)."""
    kind = sc.attack_kind
    n_av, n_v = obs.shape[0], fault.noise.shape[1] if fault.noise.ndim == 3 else 0
    observer = jnp.arange(n_av)[:, None]
    seen = ids >= 0

    def correlated(o, f):
        rho = 1.0 if kind == "bias" else float(sc.attack_correlation)
        z = jax.random.normal(key, o.shape[:-1] + (4,), o.dtype)  # noise()'s draw
        prev = f.noise[observer, jnp.clip(ids, 0)]
        # rho 0 draws afresh, Eq. 13's very operations (no 0 * u + 1 * z, which XLA may round
        # differently once fused)
        u = z if rho == 0.0 else jnp.where(seen[..., None],
                                           rho * prev + (1.0 - rho * rho) ** 0.5 * z, z)
        delta = jnp.where(rows(sc, o, attacked)[..., None], u * box(sc, k, o.dtype), 0.0)
        slot = jnp.where(seen, ids, n_v)  # rows of nobody write nowhere
        return (apply(o, delta), f.replace(noise=f.noise.at[observer, slot].set(u, mode="drop")),
                ids)

    def stale(o, f):
        hist = jnp.where(fresh, jnp.broadcast_to(o, f.history.shape), f.history)
        hist_ids = jnp.where(fresh, jnp.broadcast_to(ids, f.history_ids.shape), f.history_ids)
        out = jnp.where(attacked[:, None, None], hist[0], o)
        out_ids = jnp.where(attacked[:, None], hist_ids[0], ids)
        return out, f.replace(history=jnp.concatenate([hist[1:], o[None]]),
                              history_ids=jnp.concatenate([hist_ids[1:], ids[None]])), out_ids

    fn = {"correlated": correlated, "bias": correlated, "stale": stale}.get(kind)
    if fn is None:  # missing detections act on who is seen (``hidden``), not on the rows
        return obs, fault, ids
    active = (target != ATTACK_NONE) & (k > 0)
    return jax.lax.cond(active, fn, lambda o, f: (o, f, ids), obs, fault)


def age(sc: Scenario, t, attacked, k, target):
    """[A] how many decisions old the rows each AV receives at decision ``t`` are: under stale
    observations min(t, attack_delay) for the attacked AVs (the first observation is repeated
    until the delay is reached), else 0. Perception data carries the time it was sensed, so a
    stale view can know it is stale (``v2v_check``'s ``age``)."""
    if sc.attack_kind != "stale":
        return jnp.zeros(attacked.shape, jnp.int32)
    active = (target != ATTACK_NONE) & (k > 0)
    return jnp.where(attacked & active, jnp.minimum(t, sc.attack_delay), 0)


def hidden(sc: Scenario, key, fault: Fault, attacked, k, target):
    """[A, V] bool, the vehicles each attacked AV misses this decision (kind ``missing``), and
    the fault's next state: each (observer, vehicle) pair leaves the missing state with
    probability 1 / attack_drop_run and enters it with the probability that keeps the share
    missing at attack_drop. Nobody is hidden while nobody can be attacked (target none, K = 0)."""
    leave = 1.0 / sc.attack_drop_run
    enter = sc.attack_drop * leave / (1.0 - sc.attack_drop)
    draw = jax.random.uniform(key, fault.missing.shape)
    gone = jnp.where(fault.missing, draw >= leave, draw < enter)
    active = (target != ATTACK_NONE) & (k > 0)
    return gone & attacked[:, None] & active, fault.replace(missing=gone)


def perturb(sc: Scenario, key, obs, attacked, k, target=None):
    """The observation under the scenario's drawn attack (gaussian: Eq. 13, or uniform).

    Adaptive kinds (mad, critic, learned) return ``obs`` unchanged: they are applied by
    ``adaptive`` where the victim is known; so do the persistent ones (``persist``). When ``target`` (the scenario's attack_target) is given, the
    random draw is skipped with a real branch while nobody can be attacked (target none or
    K = 0): under vmap with shared scenario parameters the condition is not batched, so the
    ideal scenario pays nothing.
    """
    if sc.attack_kind in ADAPTIVE_ATTACKS or sc.attack_kind in PERSISTENT_ATTACKS:
        return obs
    draw = uniform_noise if sc.attack_kind == "uniform" else noise
    if target is None:
        return apply(obs, draw(sc, key, obs, attacked, k))
    active = (target != ATTACK_NONE) & (k > 0)
    return jax.lax.cond(active, lambda o: apply(o, draw(sc, key, o, attacked, k)),
                        lambda o: o, obs)


def kl(logits_p, logits_q, mask):
    """[A] KL(p || q) of two categorical distributions given by masked logits, summed over the
    possible actions (``mask``)."""
    lp, lq = jax.nn.log_softmax(logits_p), jax.nn.log_softmax(logits_q)
    return jnp.sum(jnp.where(mask, jnp.exp(lp) * (lp - lq), 0.0), axis=-1)


def objective(sc: Scenario, kind: str, victim: Victim, obs, mask, goal=None, view=None):
    """f(perturbed physical obs) -> [A], what the adaptive attack ``kind`` maximises per AV:
    mad, the KL between the victim's clean and perturbed action distributions; critic, minus the
    victim's value; learned, the victim's log-probability of the action ``goal`` [A] (int).
    ``view`` maps the physical rows to the victim's input (default ``normalise``; with
    ``Scenario.v2v_check`` it appends the cross-check, so the attack sees its own
    disagreement)."""
    view = (lambda o: normalise(sc, o)) if view is None else view
    if kind == "mad":
        clean = jax.lax.stop_gradient(victim(view(obs))[0])
        return lambda o: kl(clean, victim(view(o))[0], mask)
    if kind == "critic":
        return lambda o: -victim(view(o))[1]
    if kind == "learned":
        if goal is None:
            raise ValueError("attack_kind='learned' needs the adversary's goal actions")

        def log_p(o):
            logp = jax.nn.log_softmax(victim(view(o))[0])
            return jnp.take_along_axis(logp, goal[:, None], axis=-1)[:, 0]

        return log_p
    raise ValueError(f"attack_kind={kind!r} is not adaptive; adaptive: {ADAPTIVE_ATTACKS}")


def pgd(sc: Scenario, key, obs, attacked, k, f, steps: int, index=None, prev=None, free=None):
    """Projected sign-gradient ascent of ``f`` (per AV, [A]) over the box, from a uniform start.

    Step size 2.5 eps / steps (Madry et al. 2018: any box corner is reachable); each AV keeps
    the perturbation of its best iterate. The start of AV slot j is drawn from
    ``fold_in(key, j)``; ``index`` [A] names the slots of the rows given (default 0..A-1), so an
    AV's perturbation is the same whether the rows of the others are given or not. With
    ``prev`` [A, N, 4], the rows' perturbations of the last decision, the search starts there
    and stays within ``attack_drift`` eps of it (``project``; step 2.5 min(1, attack_drift) eps
    / steps). ``free`` [A, N]: the only rows it may change (``attack_unshared``). Returns delta
    [A, N, 4] (zero outside the attacked rows)."""
    width = 1.0 if prev is None else min(1.0, sc.attack_drift)
    alpha = 2.5 * width * box(sc, k, obs.dtype) / steps
    grad = jax.grad(lambda d: jnp.sum(jnp.where(attacked, f(apply(obs, d)), 0.0)))

    def per_av(d):
        return jnp.where(attacked, f(apply(obs, d)), -jnp.inf)

    def body(carry, _):
        d, best_d, best_v = carry
        d = project(sc, d + alpha * jnp.sign(grad(d)), obs, attacked, k, prev, free)
        v = per_av(d)
        better = v > best_v
        return (d, jnp.where(better[:, None, None], d, best_d), jnp.maximum(v, best_v)), None

    index = jnp.arange(obs.shape[0]) if index is None else index
    start = jax.vmap(lambda j, o, a: uniform_noise(sc, jax.random.fold_in(key, j), o[None],
                                                   a[None], k)[0])
    d0 = project(sc, start(index, obs, attacked) if prev is None else prev, obs, attacked, k,
                 free=free)  # the uniform start is inside the box already
    (_, best, _), _ = jax.lax.scan(body, (d0, d0, per_av(d0)), None, length=steps)
    return best


def coupled(sc: Scenario) -> bool:
    """Whether the scenario's adaptive attack is temporally coupled (``attack_drift`` < 2):
    its episode runner then carries each vehicle's perturbation (``pgd``'s ``prev``)."""
    return sc.attack_drift < 2.0


def adaptive(sc: Scenario, key, obs, attacked, k, victim: Victim, mask, index=None, goal=None,
             view=None, prev=None, free=None):
    """The observation [A, N, 5] (physical units) under the scenario's adaptive attack.

    ``victim`` maps the victim's input (``view`` of the physical rows; default ``normalise``)
    to its (masked logits, values); ``mask`` [A, 5] are the actions available now; ``index``:
    the AV slots of the rows (see ``pgd``); ``goal`` [A]: the actions the learned attack pushes
    the victim to; ``prev`` [A, N, 4]: the rows' perturbations of the last decision, for a
    coupled attack; ``free`` [A, N]: the only rows it may change (``attack_unshared``: those no
    teammate observes). Rows nobody attacks, and K = 0, get a zero perturbation (the box and
    the rows mask it)."""
    f = objective(sc, sc.attack_kind, victim, obs, mask, goal, view)
    return apply(obs, pgd(sc, key, obs, attacked, k, f, sc.attack_steps, index, prev, free))
