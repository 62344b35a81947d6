import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camappo.envs import merge
from camappo.scenario import (
    ATTACK_ALL, ATTACK_ALL_OR_NONE, ATTACK_EITHER, ATTACK_FIRST, ATTACK_NONE, ATTACK_RANDOM,
    ATTACK_SECOND, Scenario,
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
    both = np.array([np.asarray(attack.attacked_avs(k, ATTACK_ALL_OR_NONE, present))
                     for k in jax.random.split(key, 400)])
    assert set(both.sum(1)) == {0, 4} and 0.4 < both[:, 0].mean() < 0.6  # all or none, 1/2 each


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


# -- the bounded and adaptive attacks ----------------------------------------------------------
from camappo.algos.actor_critic import ActorCritic  # noqa: E402
from camappo.envs import merge as _merge  # noqa: E402
from camappo.scenario import ScenarioError  # noqa: E402


def _victim(sc):
    """A fixed network whose actor is sensitive to its input (large output scale)."""
    net = ActorCritic((32,))
    obs = jnp.zeros((6,) + sc.obs_shape)
    params = net.init(jax.random.key(7), obs)
    params = jax.tree_util.tree_map(lambda x: x * 6.0, params)  # logits far from uniform
    return lambda o: net.apply(params, o)


def _masked(victim, mask):
    """The victim as the attacks see it: impossible actions masked out of its logits."""
    def f(o):
        logits, values = victim(o)
        return jnp.where(mask, logits, -1e9), values
    return f


def _physical_obs(sc, seed):
    state = _merge.reset_state(jax.random.key(seed), sc)
    return _merge.physical_rows(state, None, sc), _merge.action_mask(state, sc)


def _delta(sc, kind, key, obs, attacked, k, mask, goal=None):
    s = sc.replace(attack_kind=kind)
    if kind == "learned" and goal is None:  # any possible action as the adversary's choice
        goal = jax.random.categorical(jax.random.fold_in(key, 9), jnp.where(mask, 0.0, -1e9))
    if kind in ("mad", "critic", "learned"):
        return attack.adaptive(s, key, obs, attacked, k, _masked(_victim(sc), mask), mask,
                               goal=goal) - obs
    return attack.perturb(s, key, obs, attacked, k) - obs


@pytest.mark.parametrize("kind", ["uniform", "mad", "critic", "learned"])
def test_bounded_attacks_stay_in_their_box(sc, kind):
    """Over random spawns, attacked AVs and K: |delta| <= K sigma per feature, presence, the
    padding rows and the unattacked AVs untouched."""
    rng = np.random.default_rng(0)
    sig = np.array(sc.attack_sigma)
    f = jax.jit(lambda key, obs, att, k, mask: _delta(sc, kind, key, obs, att, k, mask))
    for trial in range(6):
        obs, mask = _physical_obs(sc, trial)
        present = np.asarray(obs[:, 0, 0] > 0)
        attacked = jnp.asarray(present & (rng.random(6) < 0.5))
        k = float(rng.uniform(0.1, 8.0))
        d = np.asarray(f(jax.random.key(trial), obs, attacked, k, mask))
        assert (np.abs(d[..., 1:]) <= k * sig * (1 + 1e-5) + 1e-5).all()
        assert (d[..., 0] == 0).all()  # presence
        assert (d[~np.asarray(attacked)] == 0).all()  # the other AVs see the truth
        assert (d[np.asarray(obs[..., 0]) == 0] == 0).all()  # padding rows stay zero
        if np.asarray(attacked).any():
            assert np.abs(d).max() > 0


def test_mad_raises_the_kl_it_maximises_over_uniform(sc):
    victim = _victim(sc)
    kls = {"uniform": [], "mad": []}
    for seed in range(5):
        obs, mask = _physical_obs(sc, seed)
        attacked = obs[:, 0, 0] > 0
        clean = jnp.where(mask, victim(_merge.observation.normalise(sc, obs))[0], -1e9)
        for kind in kls:
            d = _delta(sc, kind, jax.random.key(seed), obs, attacked, 2.0, mask)
            logits = jnp.where(mask, victim(_merge.observation.normalise(sc, obs + d))[0], -1e9)
            kls[kind].append(float(jnp.sum(jnp.where(attacked, attack.kl(clean, logits, mask),
                                                     0.0))))
    assert np.mean(kls["mad"]) > 2 * np.mean(kls["uniform"]) > 0


def test_critic_attack_lowers_the_value_below_uniform(sc):
    victim = _victim(sc)
    obs, mask = _physical_obs(sc, 3)
    attacked = obs[:, 0, 0] > 0
    value = lambda d: float(jnp.sum(jnp.where(
        attacked, victim(_merge.observation.normalise(sc, obs + d))[1], 0.0)))
    v_uniform = value(_delta(sc, "uniform", jax.random.key(0), obs, attacked, 2.0, mask))
    v_critic = value(_delta(sc, "critic", jax.random.key(0), obs, attacked, 2.0, mask))
    assert v_critic < v_uniform


def test_learned_attack_pushes_the_victim_to_the_adversarys_action(sc):
    # per AV the action the clean victim finds least likely among the possible ones: the
    # perturbation raises its probability far more than uniform noise in the same box does
    victim = _victim(sc)
    gains = {"uniform": [], "learned": []}
    for seed in range(4):
        obs, mask = _physical_obs(sc, seed)
        attacked = obs[:, 0, 0] > 0
        logp = lambda o: jax.nn.log_softmax(jnp.where(
            mask, victim(_merge.observation.normalise(sc, o))[0], -1e9))
        goal = jnp.argmin(jnp.where(mask, logp(obs), jnp.inf), -1)
        for kind in gains:
            d = _delta(sc, kind, jax.random.key(seed), obs, attacked, 2.0, mask, goal)
            up = jnp.take_along_axis(logp(obs + d) - logp(obs), goal[:, None], -1)[:, 0]
            gains[kind].append(float(jnp.sum(jnp.where(attacked, up, 0.0))))
    assert np.mean(gains["learned"]) > max(0.1, 10 * abs(np.mean(gains["uniform"])))
    with pytest.raises(ValueError, match="goal"):
        attack.objective(sc, "learned", victim, obs, mask)


def test_kl_of_hand_computed_distributions():
    # the third action is impossible: a masked logit of -1e9, excluded from the sum
    p = jnp.array([[np.log(0.5), np.log(0.5), -1e9]])
    q = jnp.array([[np.log(0.25), np.log(0.75), -1e9]])
    mask = jnp.array([[True, True, False]])
    expected = 0.5 * np.log(0.5 / 0.25) + 0.5 * np.log(0.5 / 0.75)
    assert np.isclose(float(attack.kl(p, q, mask)[0]), expected, rtol=1e-5)


def test_bad_attack_settings_are_named(sc):
    from camappo.experiments import evaluate as ev

    with pytest.raises(ScenarioError,
                       match="attack_kind='pgd'.*gaussian, uniform, mad, critic, learned"):
        sc.replace(attack_kind="pgd")
    with pytest.raises(ScenarioError, match="attack_steps=0"):
        sc.replace(attack_steps=0)
    with pytest.raises(ScenarioError, match="attack='fgsm'"):
        ev.check_attack("fgsm", 1.0)
    with pytest.raises(ScenarioError, match="k=-1"):
        ev.check_attack("mad", -1.0)
    with pytest.raises(ScenarioError, match="scenario='attack-third'"):
        ev.check_attack("mad", 1.0, ("attack-third",))


def test_an_adaptive_attack_needs_the_victim(sc):
    from camappo.experiments import evaluate as ev

    evaluator = ev.make_evaluator(lambda p, key, obs, mask: jnp.ones(6, jnp.int32), 2, 3)
    with pytest.raises(ScenarioError, match="needs the victim"):
        evaluator(jax.random.key(0), None, sc.replace(attack_kind="mad", attack_k=1.0,
                                                      attack_target="first-straight"))


@pytest.mark.slow  # two evaluators to compile; make test-all
def test_single_target_path_gives_the_full_paths_episodes(sc):
    """The cheaper adaptive attack on the attacked AV's rows alone changes nothing."""
    from camappo.algos.actor_critic import policy_fn
    from camappo.experiments import evaluate as ev

    net = ActorCritic((16,))
    params = jax.tree_util.tree_map(lambda x: 6.0 * x,
                                    net.init(jax.random.key(1), jnp.zeros((6,) + sc.obs_shape)))
    scenario = sc.replace(attack_kind="mad", attack_k=3.0, attack_target="second-straight")
    out = [jax.device_get(ev.make_evaluator(policy_fn(net), 3, 12, victim=net.apply,
                                            single_target=single)(
        jax.random.key(2), params, scenario)) for single in (False, True)]
    for name in ("return", "length", "success"):
        assert np.allclose(out[0][name], out[1][name], atol=1e-4)


@pytest.mark.parametrize("kind", ["mad", "learned"])
def test_a_coupled_attack_moves_each_perturbation_at_most_its_drift(sc, kind):
    """attack_drift 0.2: from the last decision's perturbation (inside the box) each feature
    moves at most 0.2 K sigma and stays in the box; the search does move it."""
    s = sc.replace(attack_kind=kind, attack_drift=0.2)
    assert attack.coupled(s) and not attack.coupled(sc)
    sig = np.array(sc.attack_sigma)
    for trial in range(4):
        obs, mask = _physical_obs(sc, trial)
        attacked = obs[:, 0, 0] > 0
        k = 3.0
        prev = attack.uniform_noise(sc, jax.random.key(50 + trial), obs, attacked, k)
        goal = jax.random.categorical(jax.random.key(trial), jnp.where(mask, 0.0, -1e9))
        d = np.asarray(attack.adaptive(s, jax.random.key(trial), obs, attacked, k,
                                       _masked(_victim(sc), mask), mask, goal=goal,
                                       prev=prev) - obs)[..., 1:]
        step = np.abs(d - np.asarray(prev))
        assert (np.abs(d) <= k * sig * (1 + 1e-5) + 1e-5).all()
        assert (step <= 0.2 * k * sig * (1 + 1e-5) + 1e-5).all()
        assert step.max() > 0.1 * k * sig.min()


@pytest.mark.parametrize("value", [0.0, 2.5, "0.5"])
def test_attack_drift_is_checked(value):
    with pytest.raises(ScenarioError, match=r"attack_drift=.* is invalid: must be a number in "
                                            r"\(0, 2\]"):
        Scenario().replace(attack_drift=value)


def test_a_drift_couples_only_the_adaptive_attacks(sc):
    from camappo.experiments import evaluate as ev

    coupled = sc.replace(attack_drift=0.5)
    assert ev.eval_scenario(coupled, "attack-all", 5.0, "mad").attack_drift == 0.5
    assert ev.eval_scenario(coupled, "ideal", 5.0, "mad").attack_drift == 2.0  # nobody attacked
    with pytest.raises(ScenarioError, match="attack_drift=0.5 is invalid with attack='bias'"):
        ev.eval_scenario(coupled, "attack-all", 5.0, "bias")

    evaluator = ev.make_evaluator(lambda p, key, obs, mask: jnp.ones(6, jnp.int32), 2, 3)
    with pytest.raises(ScenarioError, match="attack_drift=0.5 is invalid with "
                                            "attack_kind='bias'"):
        evaluator(jax.random.key(0), None, sc.replace(attack_kind="bias", attack_k=1.0,
                                                      attack_drift=0.5))
