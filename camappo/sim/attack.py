"""The Gaussian observation attack of Eq. 13, written once.

s_noise = s + K * N(0, sigma^2) on x, y, vx, vy of every row of the attacked AV's observation,
in physical units before normalisation (sigma = 10 m, 1 m, 2 m/s, 0.2 m/s). Presence is never
perturbed; rows with presence 0 (padding) stay zero unless ``attack_absent_rows``. Only the
attacked AV's policy input changes: the world, the other AVs' observations and all rewards use the
true state.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from camappo.scenario import (
    ATTACK_ALL, ATTACK_EITHER, ATTACK_FIRST, ATTACK_NONE, ATTACK_RANDOM, ATTACK_SECOND, Scenario,
)


def attacked_avs(key, target, av_present):
    """[A] bool: which AVs are attacked this episode for the (possibly traced) target code.

    first-straight / second-straight: the AV that spawned on lane 0 / 1 (AV 0 / AV 1);
    random: one present AV drawn uniformly; all: every present AV; either-straight: AV 0 or AV 1
    with probability 1/2 each (a training attack covering both test scenarios); none: nobody.
    """
    n_av = av_present.shape[0]
    idx = jnp.arange(n_av)
    logits = jnp.where(av_present, 0.0, -jnp.inf)
    pick = jax.random.categorical(key, logits)
    side = jax.random.bernoulli(jax.random.fold_in(key, 1)).astype(jnp.int32)  # 0: AV 0, 1: AV 1
    mask = jnp.select(
        [target == ATTACK_FIRST, target == ATTACK_SECOND, target == ATTACK_RANDOM,
         target == ATTACK_EITHER],
        [idx == 0, idx == 1, idx == pick, idx == side],
        target == ATTACK_ALL,
    )
    return mask & av_present


def noise(sc: Scenario, key, obs, attacked, k):
    """K * N(0, sigma^2) for features x, y, vx, vy of the attacked AVs' rows, else 0: [A, N, 4].

    obs: [A, N, 5] in physical units; attacked: [A] bool; k: noise intensity (may be traced)."""
    sigma = jnp.asarray(sc.attack_sigma, obs.dtype)
    eps = jax.random.normal(key, obs.shape[:-1] + (4,), obs.dtype)
    rows = attacked[:, None]
    if not sc.attack_absent_rows:
        rows = rows & (obs[..., 0] > 0)
    return jnp.where(rows[..., None], eps * sigma * k, 0.0)


def perturb(sc: Scenario, key, obs, attacked, k, target=None):
    """The attacked observation s + K N(0, sigma^2) (Eq. 13); presence untouched.

    When ``target`` (the scenario's attack_target) is given, the random draw is skipped with a
    real branch while nobody can be attacked (target none or K = 0): under vmap with shared
    scenario parameters the condition is not batched, so the ideal scenario pays nothing.
    """
    if target is None:
        return obs.at[..., 1:].add(noise(sc, key, obs, attacked, k))
    active = (target != ATTACK_NONE) & (k > 0)
    return jax.lax.cond(
        active,
        lambda o: o.at[..., 1:].add(noise(sc, key, o, attacked, k)),
        lambda o: o,
        obs,
    )
