import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camappo.envs import merge
from camappo.scenario import (
    ATTACK_ALL, ATTACK_EITHER, ATTACK_FIRST, ATTACK_NONE, ATTACK_RANDOM, ATTACK_SECOND,
)
from camappo.sim import attack


@pytest.mark.parametrize("k", [1.0, 3.0, 5.0])
def test_noise_statistics_equal_k_sigma(sc, k):
    obs = jnp.zeros((6, 8, 5)).at[:, :, 0].set(1.0).at[:, :, 1].set(100.0)
    attacked = jnp.array([True, False, False, False, False, False])
    draws = jax.jit(jax.vmap(lambda key: attack.perturb(sc, key, obs, attacked, k)))(
        jax.random.split(jax.random.key(0), 4000)
    )
    noise = np.asarray(draws - obs[None])
    sig = np.array(sc.attack_sigma)
    target = noise[:, 0, :, 1:].reshape(-1, 4)
    assert np.allclose(target.mean(0), 0.0, atol=0.05 * k * sig)
    assert np.allclose(target.std(0), k * sig, rtol=0.03)
    assert (noise[:, :, :, 0] == 0).all()  # presence never perturbed
    assert (noise[:, 1:] == 0).all()  # other AVs untouched


def test_padding_rows_stay_zero(sc):
    obs = jnp.zeros((2, 8, 5)).at[:, :3, 0].set(1.0)
    out = np.asarray(attack.perturb(sc, jax.random.key(1), obs, jnp.array([True, True]), 2.0))
    assert (out[:, 3:] == 0).all() and (out[:, :3, 1:] != 0).all()


def test_targets(sc):
    present = jnp.array([True, True, True, True, False, False])
    key = jax.random.key(0)
    pick = lambda t: np.asarray(attack.attacked_avs(key, t, present)).tolist()
    assert pick(ATTACK_NONE) == [False] * 6
    assert pick(ATTACK_FIRST) == [True] + [False] * 5
    assert pick(ATTACK_SECOND) == [False, True] + [False] * 4
    assert pick(ATTACK_ALL) == [True] * 4 + [False] * 2
    picks = np.array([np.asarray(attack.attacked_avs(k, ATTACK_RANDOM, present))
                      for k in jax.random.split(key, 200)])
    assert (picks.sum(1) == 1).all() and set(np.flatnonzero(picks.sum(0))) == {0, 1, 2, 3}
    either = np.array([np.asarray(attack.attacked_avs(k, ATTACK_EITHER, present))
                       for k in jax.random.split(key, 400)])
    assert (either.sum(1) == 1).all() and (either[:, 2:] == 0).all()
    assert 0.4 < either[:, 0].mean() < 0.6  # first or second straight, 1/2 each


def test_attack_only_changes_the_attacked_policy_input(sc, jstep):
    clean = sc
    noisy = sc.replace(attack_k=3.0, attack_target="first-straight")
    key = jax.random.key(3)
    _, s_clean = merge.reset(key, clean)
    _, s_noisy = merge.reset(key, noisy)
    actions = jnp.ones(6, jnp.int32)
    o1, s1, r1, _, _ = jstep(key, s_clean, actions, clean)
    o2, s2, r2, _, _ = jstep(key, s_noisy, actions, noisy)
    o1, o2 = np.asarray(o1), np.asarray(o2)
    assert not np.allclose(o1[0], o2[0])  # AV 0 sees noise
    assert np.array_equal(o1[1:], o2[1:])  # the others see the truth
    assert np.array_equal(np.asarray(r1), np.asarray(r2))  # rewards use the true state
    assert np.array_equal(np.asarray(s1.traffic.x), np.asarray(s2.traffic.x))
    assert (o1[0, :, 0] == o2[0, :, 0]).all()


def test_k_changes_without_recompiling(sc):
    f = jax.jit(merge.reset)
    for k in (0.0, 1.0, 2.5):
        f(jax.random.key(0), sc.replace(attack_k=k, attack_target=ATTACK_FIRST))
    assert f._cache_size() == 1
