import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camappo.algos import ppo
from camappo.algos.actor_critic import make_rollout
from camappo.algos.curriculum import Curriculum, CurriculumConfig
from camappo.scenario import Scenario, ScenarioError


def test_gae_hand_computed_with_termination():
    # 3 steps, gamma 0.9, lambda 0.5; the episode terminates at t = 1 (no bootstrap there)
    r = jnp.array([1.0, 2.0, 3.0])
    v = jnp.array([0.5, 1.0, 1.5])
    nv = jnp.array([1.0, 1.5, 2.0])  # V(s_{t+1}); after t = 1 it is a new episode's value
    done = jnp.array([0.0, 1.0, 0.0])
    zeros = jnp.zeros(3)
    adv, ret = ppo.gae(r, v, nv, done, zeros, zeros, 0.9, 0.5)
    d2 = 3.0 + 0.9 * 2.0 - 1.5
    d1 = 2.0 - 1.0  # terminated: no bootstrap
    d0 = 1.0 + 0.9 * 1.0 - 0.5
    a2, a1 = d2, d1  # the recursion is cut at the terminal step
    a0 = d0 + 0.9 * 0.5 * a1
    assert np.allclose(adv, [a0, a1, a2]) and np.allclose(ret, adv + v)


def test_gae_bootstraps_through_truncation_only():
    r, v, nv = jnp.array([1.0]), jnp.array([0.0]), jnp.array([9.0])  # nv: next episode, ignored
    done, fv = jnp.array([1.0]), jnp.array([4.0])
    term, _ = ppo.gae(r, v, nv, done, fv, jnp.array([0.0]), 0.9, 0.95)
    trunc, _ = ppo.gae(r, v, nv, done, fv, jnp.array([1.0]), 0.9, 0.95)
    assert float(term[0]) == pytest.approx(1.0)
    assert float(trunc[0]) == pytest.approx(1.0 + 0.9 * 4.0)


def test_truncation_bootstrap_is_the_value_where_truncated_and_zero_elsewhere():
    from camappo.algos.actor_critic import make_network, truncation_bootstrap

    net = make_network(ppo.PPOConfig(hidden=(8,)))
    inputs = jax.random.normal(jax.random.key(3), (4, 2, 8, 5))
    params = net.init(jax.random.key(0), inputs[:1])
    full = np.asarray(net.apply(params, inputs)[1])
    trunc = jnp.array([False, True, False, True])
    got = np.asarray(truncation_bootstrap(net, params, inputs, trunc))
    np.testing.assert_allclose(got[[1, 3]], full[[1, 3]], rtol=1e-6)
    assert np.all(got[[0, 2]] == 0.0) and np.all(full[[0, 2]] != 0.0)


def test_clipped_objective_on_known_numbers():
    w = jnp.ones(2)
    # ratio e^0.5 = 1.6487 > 1.2 with A > 0: clipped to 1.2; ratio e^-0.5 < 0.8 with A < 0: min
    # picks the clipped 0.8 * A (more pessimistic)
    loss = ppo.clipped_policy_loss(jnp.array([0.5, -0.5]), jnp.zeros(2), jnp.array([2.0, -1.0]), 0.2, w)
    assert float(loss) == pytest.approx(-(1.2 * 2.0 + 0.8 * -1.0) / 2, rel=1e-6)
    unclipped = ppo.clipped_policy_loss(jnp.array([0.1]), jnp.zeros(1), jnp.array([1.0]), 0.2, jnp.ones(1))
    assert float(unclipped) == pytest.approx(-math.exp(0.1), rel=1e-6)


def test_huber_loss_on_known_numbers():
    w = jnp.ones(3)
    loss = ppo.huber_value_loss(jnp.array([0.0, 0.0, 0.0]), jnp.array([0.5, 2.0, -3.0]), 1.0, w)
    assert float(loss) == pytest.approx((0.5 * 0.25 + (2.0 - 0.5) + (3.0 - 0.5)) / 3)


def test_absent_agents_contribute_nothing():
    logp, old, adv = jnp.array([0.1, 0.7]), jnp.zeros(2), jnp.array([1.0, 5.0])
    w = jnp.array([1.0, 0.0])
    a = ppo.clipped_policy_loss(logp, old, adv, 0.2, w)
    b = ppo.clipped_policy_loss(logp.at[1].set(-3.0), old, adv.at[1].set(-100.0), 0.2, w)
    assert float(a) == float(b) == pytest.approx(-math.exp(0.1))


def test_masked_action_is_never_sampled():
    logits = jnp.zeros((20000, 5)).at[:, 2].set(5.0)  # the most likely action is impossible
    mask = jnp.array([True, True, False, True, False])
    a = jax.random.categorical(jax.random.key(0), ppo.masked_logits(logits, mask))
    assert set(np.unique(a).tolist()) == {0, 1, 3}


def test_a_traced_action_choice_gives_the_fixed_choices_actions():
    """One compiled evaluation serves sampled and greedy actions: the traced flag picks exactly
    what the fixed choices pick, with the same key."""
    from camappo.algos.actor_critic import choose

    logits = jnp.array([[0.0, 2.0, -1.0, 0.5, -9.0], [1.0, 0.0, 3.0, 0.0, 0.0]] * 500)
    key = jax.random.key(3)
    pick = jax.jit(choose)
    for greedy in (True, False):
        assert np.array_equal(pick(logits, key, jnp.asarray(greedy)), choose(logits, key, greedy))
    assert np.array_equal(choose(logits, key, True)[:2], [1, 2])
    sampled = np.asarray(choose(logits, key, False))
    assert 0.1 < np.mean(sampled[0::2] != 1) < 0.5  # not the argmax: a draw (p(1) = 0.72)


def test_curriculum_rule():
    c = Curriculum(CurriculumConfig(k0=1.0, k_step=1.5, k_target=5.0))
    ks = [c.update(r) for r in [10.0, 5.0, 11.0, 11.0, 12.0, 13.0, 14.0, 2.0]]
    # rises only on a new best, never past the target
    assert ks == [2.5, 2.5, 4.0, 4.0, 5.0, 5.0, 5.0, 5.0]
    assert c.best_reward == 14.0 and c.k >= 1.0
    with pytest.raises(ScenarioError, match="k0"):
        CurriculumConfig(k0=6.0, k_target=5.0)
    with pytest.raises(ScenarioError, match="k_step"):
        CurriculumConfig(k_step=-1.0)


def test_default_curriculum_reaches_k_target_in_five_raises_from_zero():
    from camappo.algos.curriculum import default_curriculum

    for k_target in (1.0, 3.0, 5.0):
        c = Curriculum(default_curriculum(k_target))
        assert c.k == 0.0  # noise-free at first, so even K_target 1 is a curriculum
        ks = [c.update(float(r)) for r in range(6)]
        # 3 / 5 added five times is 2.9999999999999996 in floating point: K_target is reached
        assert ks[4] == ks[5] == k_target and ks[3] < k_target
        assert ks[0] == pytest.approx(k_target / 5)


def test_config_is_validated():
    with pytest.raises(ScenarioError, match="num_minibatches"):
        ppo.PPOConfig(num_envs=6, num_minibatches=4)
    with pytest.raises(ScenarioError, match="gamma"):
        ppo.PPOConfig(gamma=1.5)
    with pytest.raises(ScenarioError, match="obs_norm='yes'"):
        ppo.PPOConfig(obs_norm="yes")
    from camappo.algos.acktr import ACKTRConfig
    with pytest.raises(ScenarioError, match="obs_norm=True is invalid for maacktr"):
        ACKTRConfig(obs_norm=True)
    with pytest.raises(ScenarioError, match="ent_anneal_frac=0.0 is invalid"):
        ppo.PPOConfig(ent_anneal_frac=0.0)


def test_entropy_weight_falls_linearly_then_stays():
    # 10 updates (num_envs 8 x num_steps 10 x 10): over the whole run 0.03 -> 0 at update 9;
    # with ent_anneal_frac 0.5 the span is 4.5 updates, 0 from there on
    cfg = ppo.PPOConfig(num_envs=8, num_steps=10, total_env_steps=800, num_minibatches=2)
    assert cfg.num_updates == 10
    assert [round(float(cfg.entropy_weight(u)), 6) for u in (0, 3, 9)] == [0.03, 0.02, 0.0]
    half = dataclasses.replace(cfg, ent_anneal_frac=0.5)
    assert [round(float(half.entropy_weight(u)), 6) for u in (0, 3, 4.5, 7, 9)] == \
        [0.03, 0.01, 0.0, 0.0, 0.0]
    constant = dataclasses.replace(cfg, ent_coef_final=None)
    assert float(constant.entropy_weight(9)) == pytest.approx(0.03)
    # a negative end is an entropy cost: 0.03 -> -0.01 over 4.5 updates crosses 0 at 3.375
    cost = dataclasses.replace(half, ent_coef_final=-0.01)
    assert [round(float(cost.entropy_weight(u)), 6) for u in (0, 2.25, 4.5, 9)] == \
        [0.03, 0.01, -0.01, -0.01]
    for bad in (-2.0, float("nan"), "low"):
        with pytest.raises(ScenarioError, match="ent_coef_final=.* is invalid"):
            dataclasses.replace(cfg, ent_coef_final=bad)


def test_running_observation_statistics():
    from camappo.algos.actor_critic import OBS_COUNT0, update_obs_stats

    rng = np.random.default_rng(0)
    net = ppo.ActorCritic((8,), obs_norm=True)
    params = net.init(jax.random.key(0), jnp.zeros((3, 2, 5)))
    batches = [rng.normal(2.0, 3.0, (7, 3, 2, 5)).astype(np.float32) for _ in range(2)]
    weights = [rng.random((7, 3)) < 0.6 for _ in range(2)]
    for obs, w in zip(batches, weights):
        params = update_obs_stats(params, jnp.asarray(obs), jnp.asarray(w), net)
    rows = np.concatenate([o[w].reshape(-1, 10) for o, w in zip(batches, weights)])
    p = params["params"]
    # pooled statistics of the present rows only (the prior of weight 1e-4 is negligible)
    assert float(p["obs_count"]) == pytest.approx(len(rows) + OBS_COUNT0)
    np.testing.assert_allclose(p["obs_mean"], rows.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(p["obs_var"], rows.var(0), rtol=1e-3, atol=1e-4)
    # the network reads the standardised input: the same dense layers without obs_norm on
    # (x - mean) / std give the same outputs
    plain = ppo.ActorCritic((8,))
    dense = {k: v for k, v in p.items() if not k.startswith("obs_")}
    x = jnp.asarray(batches[0][:2])
    z = ((x.reshape(2, 3, 10) - p["obs_mean"]) / jnp.sqrt(p["obs_var"] + 1e-8)).reshape(x.shape)
    for a, b in zip(net.apply(params, x), plain.apply({"params": dense}, z)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    # and the statistics get no gradient
    grads = jax.grad(lambda q: jnp.sum(net.apply(q, x)[0]))(params)["params"]
    assert not jnp.any(grads["obs_mean"]) and not jnp.any(grads["obs_var"])


def test_value_norm_scales_the_critic_by_running_return_statistics():
    from camappo.algos.actor_critic import (OBS_COUNT0, standardised_value,
                                            update_return_stats)

    net = ppo.ActorCritic((8,), value_norm=True)
    x = jnp.asarray(np.random.default_rng(1).normal(size=(4, 3, 2, 5)), jnp.float32)
    params = net.init(jax.random.key(0), x)
    _, v0 = net.apply(params, x)  # prior statistics: mean 0, variance 1
    targets = jnp.asarray([[1.0, 3.0, 100.0], [5.0, 7.0, 100.0]])
    present = jnp.asarray([[True, True, False], [True, True, False]])
    params = update_return_stats(params, targets, present)
    p = params["params"]
    # mean 4 and variance 5 of (1, 3, 5, 7): the absent slots (100) are ignored
    assert float(p["ret_count"]) == pytest.approx(4 + OBS_COUNT0)
    assert float(p["ret_mean"]) == pytest.approx(4.0, abs=1e-3)
    assert float(p["ret_var"]) == pytest.approx(5.0, abs=1e-3)
    _, v1 = net.apply(params, x)
    np.testing.assert_allclose(v1, v0 * np.sqrt(5.0) + 4.0, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(standardised_value(params, v1), v0, rtol=1e-3, atol=1e-3)
    grads = jax.grad(lambda q: jnp.sum(net.apply(q, x)[1]))(params)["params"]
    assert not jnp.any(grads["ret_mean"]) and not jnp.any(grads["ret_var"])


def test_short_training_changes_loss_and_reward():
    # test_train's tiny learner: one compilation of its update for both (compilation cache)
    cfg = ppo.PPOConfig(num_envs=4, num_steps=16, total_env_steps=4 * 16 * 5, num_minibatches=2,
                        update_epochs=1, hidden=(16, 16))
    sc = Scenario()
    net, tx, init, update = ppo.make_update(cfg, sc)
    runner = init(jax.random.key(0))
    params0 = runner.params
    history = []
    for _ in range(cfg.num_updates):
        runner, m = update(runner, sc)
        history.append(jax.device_get(m))
    assert int(runner.update) == cfg.num_updates
    changed = jax.tree_util.tree_map(lambda a, b: bool(jnp.any(a != b)), params0, runner.params)
    assert all(jax.tree_util.tree_leaves(changed))
    losses = [h["value_loss"] for h in history]
    assert all(np.isfinite(losses)) and len(set(np.round(losses, 6))) > 1
    assert sum(h["episodes"] for h in history) > 0
    returns = [h["episode_return"] for h in history if h["episodes"] > 0]
    assert len(set(np.round(returns, 4))) > 1
    # K is a dynamic input: another K reuses the compiled update
    runner, m = update(runner, sc.replace(attack_k=2.0, attack_target=1))
    assert float(m["k"]) == 2.0 and update._cache_size() == 1


def test_a_network_policy_runs_on_either_backend():
    from camappo.envs.single import run_episodes

    sc = Scenario(av_count=(4, 4))
    net = ppo.ActorCritic((8,))
    params = net.init(jax.random.key(0), jnp.zeros(sc.obs_shape))
    seen = []

    def policy(t, obs, info, rng, inner=ppo.numpy_policy(net, params)):
        a = inner(t, obs, info, rng)
        seen.append(bool(info["action_mask"][np.arange(a.size), a].all()))
        return a

    for backend in ("jax", "highway-env"):
        out = run_episodes(backend, sc, policy, n=2)
        assert out["length"].shape == (2,) and (out["length"] >= 1).all()
    assert seen and all(seen)  # every chosen action was available


@pytest.mark.slow  # two rollout programs to compile (~8-15 s)
def test_rollout_values_each_truncation_once_as_at_every_decision():
    # With num_steps <= horizon the rollout keeps each environment's final input and values it
    # after the loop; with one decision more it runs the critic at every decision. From the
    # same runner the first `horizon` decisions of both are the same episodes (same keys), so
    # the bootstrap values must agree: the critic's where the time limit was reached, else 0.
    from camappo.algos.actor_critic import make_network, make_rollout

    sc = Scenario().with_overrides(horizon=6)
    rollouts = {}
    for steps in (6, 7):
        cfg = ppo.PPOConfig(num_envs=4, num_steps=steps, hidden=(8,))
        net = make_network(cfg)
        reset, rollout = make_rollout(cfg, net, sc)
        rollouts[steps] = jax.jit(rollout)
    runner = reset(jax.random.key(1), net.init(jax.random.key(0), ppo.init_obs(sc)), None)
    # 14 decisions in, crashes and resets have spread the episodes' starts: the limit falls
    # mid-rollout
    for _ in range(2):
        runner, _ = rollouts[7](runner, sc)
    (_, once), (_, every) = rollouts[6](runner, sc), rollouts[7](runner, sc)
    trunc = np.asarray(once.traj.trunc)
    np.testing.assert_array_equal(trunc, np.asarray(every.traj.trunc)[:6])
    assert trunc[:-1].any()  # some episode reached the limit before the last decision
    got, want = np.asarray(once.traj.final_value), np.asarray(every.traj.final_value)[:6]
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    # (an absent AV slot's zero input may value exactly 0, so some, not all, are nonzero)
    assert np.all(got[trunc == 0] == 0.0) and np.any(got[trunc > 0] != 0.0)


@pytest.mark.slow  # two rollouts to compile; make test-all
def test_collision_weight_changes_only_the_training_reward_of_collisions():
    from camappo.algos.actor_critic import make_network, make_rollout

    sc = Scenario()
    trajs = []
    for weight in (None, 1000.0):
        cfg = ppo.PPOConfig(num_envs=8, num_steps=40, hidden=(8,), collision_weight=weight,
                            ent_coef=0.0)
        net = make_network(cfg)
        reset, rollout = make_rollout(cfg, net, sc)
        params = net.init(jax.random.key(0), ppo.init_obs(sc))
        runner = reset(jax.random.key(1), params, None)
        _, ro = jax.jit(rollout)(runner, sc)
        trajs.append(jax.device_get(ro.traj))
    base, heavy = trajs
    np.testing.assert_array_equal(base.action, heavy.action)  # same keys, same episodes
    crash = (base.done > 0) & (base.trunc == 0)  # [T, E] steps that ended in a collision
    assert crash.any()
    np.testing.assert_allclose(base.reward[~crash], heavy.reward[~crash], atol=1e-6)
    lower = heavy.reward[crash] < base.reward[crash] - 1e-3  # some AV of those saw the crash
    assert lower.any(axis=-1).all()
    with pytest.raises(ScenarioError, match="collision_weight"):
        ppo.PPOConfig(collision_weight=-1.0)


def test_merge_weight_sets_only_the_training_scenarios_merging_cost():
    from camappo.algos.actor_critic import training_scenario
    from camappo.sim import reward

    sc = Scenario()
    assert training_scenario(ppo.PPOConfig(collision_weight=None), sc) is sc
    both = training_scenario(ppo.PPOConfig(merge_weight=16.0), sc)
    assert (both.w_merge, both.w_collision, sc.w_merge) == (16.0, 1000.0, 4.0)
    assert (both.w_speed, both.w_headway, both.w_lane_change) == \
        (sc.w_speed, sc.w_headway, sc.w_lane_change)
    # Eq. 5 at the merge-lane end (x = 420 m): r_m = -1, weighted by w_merge
    terms = jnp.array([[0.0, 0.0, 0.0, -1.0, 0.0]])
    assert float(reward.local_reward(both, terms)[0]) == -16.0
    assert float(reward.local_reward(sc, terms)[0]) == -4.0
    with pytest.raises(ScenarioError, match="merge_weight=-1.0 is invalid"):
        ppo.PPOConfig(merge_weight=-1.0)


def test_headway_weight_sets_only_the_training_scenarios_headway_cost():
    from camappo.algos.actor_critic import training_scenario
    from camappo.sim import reward

    sc = Scenario()
    wary = training_scenario(ppo.PPOConfig(headway_weight=12.0), sc)
    assert (wary.w_headway, wary.w_collision, wary.w_merge, sc.w_headway) == \
        (12.0, 1000.0, sc.w_merge, 4.0)
    # Eq. 4 at 20 m/s, 12 m behind the leader: r_h = log(12 / (1.2 * 20)) = log(0.5)
    r = reward.reward_terms(sc, jnp.array([20.0]), jnp.array([False]), jnp.array([12.0]),
                            jnp.array([False]), jnp.array([100.0]), jnp.array([False]))
    assert float(r[0, 2]) == pytest.approx(math.log(0.5), rel=1e-6)
    assert float(reward.local_reward(wary, r)[0] - reward.local_reward(sc, r)[0]) == \
        pytest.approx(8.0 * math.log(0.5), rel=1e-5)
    with pytest.raises(ScenarioError, match="headway_weight=-1.0 is invalid"):
        ppo.PPOConfig(headway_weight=-1.0)


def test_smoothness_regulariser_measures_the_worst_kl_in_the_box():
    """SA-PPO's penalty: ~0 in a tiny box, above the KL of uniform noise of the same box, and
    it trains (one update with the regulariser on reports it)."""
    from camappo.algos.actor_critic import ActorCritic
    from camappo.envs import merge
    from camappo.sim import attack
    from camappo.sim.observation import normalise

    sc = Scenario()
    net = ActorCritic((32,))
    keys = jax.random.split(jax.random.key(3), 4)
    states = [merge.reset_state(k, sc) for k in keys]
    phys = jnp.stack([merge.physical_rows(s, None, sc) for s in states])  # [4, A, N, 5]
    obs = normalise(sc, phys)
    mask = jnp.stack([merge.action_mask(s, sc) for s in states])
    w = (obs[..., 0, 0] > 0).astype(jnp.float32)
    params = jax.tree_util.tree_map(lambda x: 6.0 * x, net.init(jax.random.key(1), obs[0]))
    logits_of = lambda o: net.apply(params, o)[0]  # noqa: E731
    clean = jnp.where(mask, logits_of(obs), -1e9)
    penalty = lambda k: float(ppo.smoothness_penalty(  # noqa: E731
        sc, logits_of, obs, clean, mask, w, jax.random.key(0), k))
    noise = jax.vmap(lambda key, p: attack.uniform_noise(sc, key, p, p[:, 0, 0] > 0, 2.0))(
        keys, phys)
    noisy = jnp.where(mask, logits_of(normalise(sc, attack.apply(phys, noise))), -1e9)
    uniform_kl = float(jnp.sum(attack.kl(clean, noisy, mask) * w) / jnp.sum(w))
    assert penalty(1e-4) < 1e-3 and penalty(2.0) > 2 * uniform_kl > 0

    cfg = ppo.PPOConfig(num_envs=4, num_steps=8, total_env_steps=4 * 8 * 2, num_minibatches=2,
                        update_epochs=1, hidden=(16,), smooth_coef=1.0, smooth_k=2.0)
    _, _, init, update = ppo.make_update(cfg, sc)
    _, m = update(init(jax.random.key(0)), sc)
    assert np.isfinite(float(m["smoothness"])) and float(m["smoothness"]) >= 0
    with pytest.raises(ScenarioError, match="smooth_coef"):
        ppo.PPOConfig(smooth_coef=-1.0)


def _rows(sc, *vehicles):
    """A normalised observation [N, 5] from (x, y, vx) in m and m/s: the ego (absolute) first,
    the others relative to it; rows beyond them absent."""
    scale = np.array((1.0,) + tuple(sc.obs_range))
    rows = np.zeros((sc.obs_vehicles, 5), np.float32)
    for i, (x, y, vx) in enumerate(vehicles):
        rows[i] = np.array([1.0, x, y, vx, 0.0]) / scale
    return jnp.asarray(rows)


def test_lane_neighbours_pick_the_nearest_vehicle_of_each_lane_on_hand_computed_values():
    from camappo.algos.actor_critic import lane_neighbours

    sc = Scenario()  # lanes 4 m wide; x over 200 m, vx over 80 m/s
    # ego at 25 m/s; own lane: a leader 20 m ahead 5 m/s slower and a farther one 35 m ahead;
    # the next lane at +4 m: a follower 10 m behind, 3 m/s faster, observed 0.3 m off its lane
    # centre; the lane at -4 m: a leader 50 m ahead, 2 m/s faster (drawing away)
    obs = _rows(sc, (100.0, 4.0, 25.0), (20.0, 0.0, -5.0), (35.0, 0.0, 1.0),
                (-10.0, 4.3, 3.0), (50.0, -4.0, 2.0))
    f = np.asarray(lane_neighbours(obs, sc.obs_range, sc.lane_width)).reshape(3, 2, 4)
    none = [0.0, 1.0, 0.0, 0.0]
    np.testing.assert_allclose(f[0], [[1.0, 50 / 200, -2 / 80, 0.0], none], atol=1e-6)
    np.testing.assert_allclose(f[1], [[1.0, 20 / 200, 5 / 80, 5 / 20], none], atol=1e-6)
    np.testing.assert_allclose(f[2], [none, [1.0, 10 / 200, 3 / 80, 3 / 10]], atol=1e-6)
    # a vehicle 0.5 m behind closing at 10 m/s: the rate is over max(gap, 1 m), capped at 2 / s
    close = _rows(sc, (100.0, 4.0, 25.0), (-0.5, 0.0, 10.0))
    g = np.asarray(lane_neighbours(close, sc.obs_range, sc.lane_width)).reshape(3, 2, 4)
    assert g[1, 1, 3] == pytest.approx(2.0) and g[1, 1, 1] == pytest.approx(0.5 / 200)
    # an absent row is never a neighbour, whatever its values
    ghost = obs.at[1, 0].set(0.0)
    h = np.asarray(lane_neighbours(ghost, sc.obs_range, sc.lane_width)).reshape(3, 2, 4)
    np.testing.assert_allclose(h[1, 0], [1.0, 35 / 200, -1 / 80, 0.0], atol=1e-6)


def test_lanes_by_road_follow_the_ramps_curve():
    from camappo.algos.actor_critic import lane_neighbours, make_network

    sc = Scenario()
    # the ramp's centre line on its curve: 11.25 + 3.25 cos(pi (x - 220) / 100) m
    ramp = lambda x: 11.25 + 3.25 * math.cos(math.pi * (x - 220.0) / 100.0)
    # a ramp AV at x = 230 m (y 14.34) and, relative to it, a ramp HDV 40 m ahead at 20 m/s
    # (y 11.25: 3.09 m lower, over half a lane width) and a vehicle of lane 1 (y 4) 20 m ahead
    ego = (230.0, ramp(230.0), 25.0)
    obs = _rows(sc, ego, (40.0, ramp(270.0) - ego[1], -5.0), (20.0, 4.0 - ego[1], 0.0))
    by_y = np.asarray(lane_neighbours(obs, sc.obs_range, sc.lane_width)).reshape(3, 2, 4)
    by_road = np.asarray(lane_neighbours(obs, sc.obs_range, sc.lane_width, True)).reshape(3, 2, 4)
    none = [0.0, 1.0, 0.0, 0.0]
    # rounded relative y: the HDV one lane over (-3.09 / 4 -> -1), the lane-1 car off the map
    np.testing.assert_allclose(by_y[0, 0], [1.0, 40 / 200, 5 / 80, 5 / 40], atol=1e-6)
    np.testing.assert_allclose(by_y[1, 0], none, atol=1e-6)
    # by the road: the HDV leads in the ego's lane, the lane-1 car is in the lane beside (-1)
    np.testing.assert_allclose(by_road[1, 0], [1.0, 40 / 200, 5 / 80, 5 / 40], atol=1e-6)
    np.testing.assert_allclose(by_road[0, 0], [1.0, 20 / 200, 0.0, 0.0], atol=1e-6)
    # on the straight main lanes both readings agree
    main = _rows(sc, (100.0, 0.0, 25.0), (20.0, 0.0, -5.0), (-10.0, 4.3, 3.0))
    np.testing.assert_allclose(lane_neighbours(main, sc.obs_range, sc.lane_width, True),
                               lane_neighbours(main, sc.obs_range, sc.lane_width), atol=1e-6)
    net = make_network(ppo.PPOConfig(lane_features=True, lane_by_road=True), sc)
    assert net.lane_by_road and float(net.lanes(obs[None])[0, 8]) == 1.0
    # the network's road is its scenario's: with the main lanes at y -10 / -6 the car at y 4
    # lies nearer the ramp (12.9 m at x 250) than lane 1 and becomes the ego's leader, 20 m
    far = make_network(ppo.PPOConfig(lane_features=True, lane_by_road=True),
                       sc.replace(main_lane_y=(-10.0, -6.0)))
    lanes = np.asarray(far.lanes(obs[None])[0])
    assert far.road[:2] == (-10.0, -6.0) and lanes[0] == 0.0
    assert lanes[9] == pytest.approx(20 / 200) and float(net.lanes(obs[None])[0, 9]) == \
        pytest.approx(40 / 200)
    with pytest.raises(ScenarioError, match="lane_by_road=True is invalid without"):
        ppo.PPOConfig(lane_by_road=True)


def test_lane_features_join_the_standardised_rows_unstandardised():
    from camappo.algos.actor_critic import MLP, lane_neighbours, make_network, update_obs_stats

    sc = Scenario()
    net = make_network(ppo.PPOConfig(hidden=(8,), lane_features=True, obs_stack=2), sc)
    frame = _rows(sc, (100.0, 4.0, 25.0), (20.0, 0.0, -5.0))
    older = _rows(sc, (90.0, 4.0, 25.0), (30.0, 4.0, -5.0))
    stack = jnp.concatenate([older, frame])[None]  # one AV, two frames, oldest first
    n = sc.obs_vehicles * 5
    lanes = net.lanes(stack)
    assert lanes.shape == (1, 48)
    np.testing.assert_allclose(lanes[0, 24:], lane_neighbours(frame, sc.obs_range,
                                                               sc.lane_width))
    params = net.init(jax.random.key(0), stack)
    # the running statistics are the rows' only
    assert params["params"]["obs_mean"].shape == (2 * n,)
    moved = update_obs_stats(params, jnp.stack([stack, stack]), jnp.ones((2, 1)), net)
    np.testing.assert_allclose(moved["params"]["obs_mean"], stack.reshape(-1), rtol=1e-4,
                               atol=1e-6)  # (the prior count 1e-4 of mean 0 beside 2 rows)
    # the actor reads (standardised rows, lane features as they are)
    p = {**params["params"], "obs_mean": jnp.full((2 * n,), 0.1),
         "obs_var": jnp.full((2 * n,), 4.0)}
    z = jnp.concatenate([jnp.clip((stack.reshape(1, -1) - 0.1) / jnp.sqrt(4.0 + 1e-8), -10, 10),
                         lanes], axis=-1)
    want = MLP((8,), 5, 0.01).apply({"params": p["actor"]}, z)
    np.testing.assert_allclose(net.apply({"params": p}, stack)[0], want, rtol=1e-5, atol=1e-6)
    with pytest.raises(ScenarioError, match="lane_features=1 is invalid"):
        ppo.PPOConfig(lane_features=1)
    # the lanes are the scenario's: a vehicle 1.8 m to the side, 20 m ahead, is in the ego's
    # lane where lanes are 4 m wide and in the next one where they are 3 m wide (features of a
    # frame: lanes -1, 0, +1, each ahead then behind, 4 each: "found" of +1 ahead is the 17th)
    side = _rows(sc, (100.0, 4.0, 25.0), (20.0, 1.8, 0.0))[None]
    plain = make_network(ppo.PPOConfig(lane_features=True), sc)
    narrow = make_network(ppo.PPOConfig(lane_features=True), sc.replace(lane_width=3.0))
    assert (float(plain.lanes(side)[0, 8]), float(plain.lanes(side)[0, 16])) == (1.0, 0.0)
    assert (float(narrow.lanes(side)[0, 8]), float(narrow.lanes(side)[0, 16])) == (0.0, 1.0)


def test_a_stored_policy_with_lane_features_reads_its_scenarios_lanes(tmp_path):
    import json

    from flax import serialization

    from camappo.algos.actor_critic import make_network
    from camappo.experiments.train import TrainConfig, config_record, load_policy

    sc = Scenario(lane_width=3.0)
    cfg = TrainConfig(ppo=ppo.PPOConfig(hidden=(8,), lane_features=True))
    net = make_network(cfg.ppo, sc)
    params = net.init(jax.random.key(0), jnp.zeros(sc.obs_shape))
    (tmp_path / "config.json").write_text(json.dumps(config_record(cfg, sc)))
    (tmp_path / "policy.msgpack").write_bytes(serialization.to_bytes(params))
    loaded, _, _ = load_policy(str(tmp_path))
    assert (loaded.lane_features, loaded.lane_width) == (True, 3.0)


@pytest.mark.slow  # two updates to compile; make test-all
def test_lane_features_computed_once_per_rollout_give_the_same_update(monkeypatch):
    # The epochs read lane features computed once from the rollout's observations; computed in
    # every minibatch's forward pass instead (no precomputed ones: the network computes its
    # own), one update must give the same parameters: the precomputed ones follow the
    # minibatches' permutation of the observations.
    cfg = ppo.PPOConfig(num_envs=4, num_steps=8, total_env_steps=4 * 8 * 2, num_minibatches=2,
                        update_epochs=2, hidden=(8,), obs_stack=2, lane_features=True)
    sc = Scenario()
    _, _, init, update = ppo._build_update(cfg, sc, make_rollout)
    runner = init(jax.random.key(3))
    once, m_once = update(runner, sc)
    monkeypatch.setattr(ppo, "epoch_lanes", lambda net, obs: None)
    _, _, init2, update2 = ppo._build_update(cfg, sc, make_rollout)
    every, m_every = update2(init2(jax.random.key(3)), sc)
    for a, b in zip(jax.tree_util.tree_leaves(once.params), jax.tree_util.tree_leaves(every.params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    changed = [bool(jnp.any(a != b)) for a, b in zip(jax.tree_util.tree_leaves(runner.params),
                                                     jax.tree_util.tree_leaves(once.params))]
    assert any(changed)
    np.testing.assert_allclose(float(m_once["policy_loss"]), float(m_every["policy_loss"]),
                               rtol=1e-5, atol=1e-7)


