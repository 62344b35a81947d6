"""The obs_stack option: policies that read their last S observations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camappo.algos import ppo
from camappo.algos.actor_critic import advance_stack, make_network, make_rollout, stacked
from camappo.scenario import IDLE, SLOWER, Scenario, ScenarioError


def test_advance_stack_shifts_frames_and_restarts_fresh_episodes():
    n = 2
    frame = lambda v: jnp.full((3, n, 5), float(v))  # noqa: E731 [A, N, 5]
    s = stacked(frame(1), 3)  # a fresh episode: its first observation three times
    assert s.shape == (3, 3 * n, 5)
    s = advance_stack(s, frame(2), False)
    s = advance_stack(s, frame(3), False)
    np.testing.assert_array_equal(s[0, :, 0], [1, 1, 2, 2, 3, 3])  # oldest first, newest last
    s = advance_stack(s, frame(4), False)
    np.testing.assert_array_equal(s[0, :, 0], [2, 2, 3, 3, 4, 4])
    np.testing.assert_array_equal(advance_stack(s, frame(9), True)[0, :, 0], [9] * 6)
    # per environment: only the one whose episode restarted forgets its frames
    both = advance_stack(jnp.stack([s, s]), jnp.stack([frame(5), frame(5)]),
                         jnp.array([True, False]))
    np.testing.assert_array_equal(both[:, 0, :, 0], [[5] * 6, [3, 3, 4, 4, 5, 5]])
    # one frame: the observation itself (the memoryless policy)
    np.testing.assert_array_equal(advance_stack(frame(1), frame(2), False), frame(2))


def test_rollout_feeds_the_learner_its_last_frames():
    sc = Scenario()
    n = sc.obs_vehicles
    cfg = ppo.PPOConfig(num_envs=8, num_steps=40, hidden=(8,), obs_stack=3)
    net = make_network(cfg)
    reset, rollout = make_rollout(cfg, net, sc)
    params = net.init(jax.random.key(0), ppo.init_obs(sc, 3))
    _, ro = jax.jit(rollout)(reset(jax.random.key(1), params, None), sc)
    obs, done = np.asarray(ro.traj.obs), np.asarray(ro.traj.done) > 0  # [T, E, A, 3N, 5], [T, E]
    assert obs.shape[-2] == 3 * n and done.any() and (~done).any()
    frames = obs.reshape(obs.shape[:3] + (3, n, 5))
    np.testing.assert_array_equal(frames[0, :, :, 0], frames[0, :, :, 2])  # fresh at reset
    later, earlier = frames[1:], frames[:-1]
    cont = ~done[:-1]
    # an episode that goes on: its frames move one back ...
    np.testing.assert_array_equal(later[cont][:, :, :2], earlier[cont][:, :, 1:])
    assert not np.array_equal(later[cont][:, :, 2], earlier[cont][:, :, 2])
    # ... a fresh one repeats its first observation
    restarted = later[done[:-1]]
    np.testing.assert_array_equal(restarted[:, :, 0], restarted[:, :, 2])


@pytest.mark.slow  # its own evaluator to compile; make test-all
def test_evaluator_gives_policy_and_victim_the_stack():
    from camappo.experiments import evaluate as ev

    sc = Scenario(av_count=(3, 3))
    n = sc.obs_vehicles

    def act(params, key, obs, mask):  # IDLE while the oldest frame equals the newest
        same = jnp.all(obs[:, :n] == obs[:, -n:], axis=(-1, -2))
        return jnp.where(same, IDLE, SLOWER)

    run = ev.make_evaluator(act, 2, 4, record=True, window=2)
    actions = np.asarray(jax.device_get(run(jax.random.key(0), None, sc))["trace"]["actions"])
    assert (actions[:, 0] == IDLE).all()  # first decision: a fresh stack
    assert (actions[:, 1:] == SLOWER).all()  # afterwards the two frames differ
    # the adaptive attacks call the victim on the stack too (a 2-frame network's input)
    net = ppo.ActorCritic((8,), obs_stack=2)
    params = net.init(jax.random.key(0), jnp.zeros((3, 2 * n, 5)))
    mad = ev.make_evaluator(ppo.policy_fn(net), 2, 2, victim=net.apply, window=2)
    out = jax.device_get(mad(jax.random.key(0), params, ev.eval_scenario(
        sc.replace(attack_steps=1), "attack-second", 5.0, "mad")))
    assert out["length"].shape == (2,) and (out["length"] >= 1).all()


def test_numpy_policy_keeps_its_stack_per_episode():
    from camappo.envs.single import make_core

    sc = Scenario(av_count=(3, 3))
    n = sc.obs_vehicles
    net = ppo.ActorCritic((8,), obs_stack=2)
    params = net.init(jax.random.key(0), jnp.zeros((3, 2 * n, 5)))
    core = make_core("jax", sc)
    obs0, _ = core.reset(seed=3)
    obs1 = core.step(np.full(3, IDLE))[0]
    mask = {"action_mask": np.ones((3, 5), bool)}

    def expected(*frames):  # the greedy action of the network on a stack built by hand
        stack = jnp.concatenate([jnp.asarray(f) for f in frames], axis=-2)
        return np.argmax(np.asarray(net.apply(params, stack)[0]), -1)

    greedy = ppo.numpy_policy(net, params, greedy=True)
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(greedy(0, obs0, mask, rng), expected(obs0, obs0))
    np.testing.assert_array_equal(greedy(1, obs1, mask, rng), expected(obs0, obs1))
    np.testing.assert_array_equal(greedy(0, obs1, mask, rng), expected(obs1, obs1))  # new episode
    # the check bites: the network tells the two-frame inputs apart
    assert not np.allclose(net.apply(params, jnp.concatenate([obs0, obs1], -2))[0],
                           net.apply(params, jnp.concatenate([obs1, obs1], -2))[0])


def test_obs_stack_settings_are_validated_and_name_the_variant():
    from camappo.experiments.summary import variant_of
    from camappo.experiments.train import config_from_args

    with pytest.raises(ScenarioError, match="obs_stack=0"):
        ppo.PPOConfig(obs_stack=0)
    with pytest.raises(ScenarioError, match="obs_stack=2 is invalid for algo='adversary'"):
        config_from_args("adversary", 5.0, overrides=["obs_stack=2"], victim="somewhere")
    assert variant_of({"algo": "ca-mappo", "ppo": {"obs_stack": 4}}) == "obs_stack=4"
    assert variant_of({"algo": "maacktr", "acktr": {"obs_stack": 2}}) == "obs_stack=2"
    assert variant_of({"algo": "mappo", "ppo": {"obs_stack": 1}}) == ""
    # a weight typed as 16 or as 16.0 is one setting, one label
    assert variant_of({"algo": "mappo", "ppo": {"merge_weight": 16.0}}) == \
        variant_of({"algo": "mappo", "ppo": {"merge_weight": 16}}) == "merge_weight=16"
    assert variant_of({"algo": "mappo", "ppo": {"headway_weight": 12.0}}) == "headway_weight=12"
    # the run's options are named from the run's record, after the learner's
    assert variant_of({"algo": "mappo", "ppo": {"obs_stack": 4}, "select_every": 20,
                       "select_score": "worst"}) == "obs_stack=4, select_every=20, select_score=worst"
    assert ppo.PPOConfig(obs_stack=4).window == 4


@pytest.mark.slow  # its own update to compile; make test-all
def test_smoothness_regulariser_perturbs_the_newest_frame_of_a_stack():
    """With memory SA-PPO's penalty perturbs the newest frame alone: a policy that reads only
    the older frame is untouched (penalty exactly 0), one that reads only the newest gets the
    memoryless penalty of that frame (the same search, the same key), and the option trains."""
    from camappo.algos.actor_critic import ActorCritic
    from camappo.envs import merge
    from camappo.sim.observation import normalise

    sc = Scenario()
    n = sc.obs_vehicles
    keys = jax.random.split(jax.random.key(5), 6)
    frames = [jnp.stack([normalise(sc, merge.physical_rows(merge.reset_state(k, sc), None, sc))
                         for k in ks]) for ks in (keys[:3], keys[3:])]  # 2 x [3, A, N, 5]
    obs = jnp.concatenate(frames, axis=-2)  # [3, A, 2N, 5]: older frame, newest frame
    mask = jnp.stack([merge.action_mask(merge.reset_state(k, sc), sc) for k in keys[3:]])
    w = (frames[1][..., 0, 0] > 0).astype(jnp.float32)
    net = ActorCritic((32,))
    params = jax.tree_util.tree_map(lambda x: 6.0 * x, net.init(jax.random.key(1), obs[0, :, :n]))
    reads = {"older": lambda o: net.apply(params, o[..., :n, :])[0],
             "newest": lambda o: net.apply(params, o[..., n:, :])[0]}
    penalty = {name: float(ppo.smoothness_penalty(
        sc, f, obs, jnp.where(mask, f(obs), -1e9), mask, w, jax.random.key(0), 3.0))
        for name, f in reads.items()}
    memoryless = lambda o: net.apply(params, o)[0]  # noqa: E731
    alone = float(ppo.smoothness_penalty(sc, memoryless, frames[1], jnp.where(
        mask, memoryless(frames[1]), -1e9), mask, w, jax.random.key(0), 3.0))
    assert penalty["older"] == 0.0
    assert alone > 1e-4 and penalty["newest"] == pytest.approx(alone, rel=1e-5)

    cfg = ppo.PPOConfig(num_envs=4, num_steps=8, total_env_steps=4 * 8 * 2, num_minibatches=2,
                        update_epochs=1, hidden=(16,), smooth_coef=1.0, smooth_k=2.0,
                        obs_stack=2)
    _, _, init, update = ppo.make_update(cfg, sc)
    _, m = update(init(jax.random.key(0)), sc)
    assert np.isfinite(float(m["smoothness"])) and float(m["smoothness"]) > 0


def test_network_settings_come_back_from_a_stored_config():
    from camappo.experiments.rundir import network_fields

    stored = {"hidden": [8, 8], "obs_norm": True, "value_norm": True, "obs_stack": 3,
              "learning_rate": 1.0}
    assert network_fields(stored) == {"hidden": (8, 8), "obs_norm": True, "value_norm": True,
                                      "obs_stack": 3, "lane_features": False,
                                      "lane_by_road": False}
    net = make_network(ppo.PPOConfig(**network_fields(stored)))
    assert (net.hidden, net.obs_norm, net.obs_stack, net.window) == ((8, 8), True, 3, 3)
    # a run stored before a field existed had that option off, whatever today's default is
    old = network_fields({"hidden": [8]})
    assert ppo.PPOConfig().value_norm and ppo.PPOConfig().obs_norm
    assert (old["value_norm"], old["obs_norm"], old["obs_stack"]) == (False, False, 1)


def test_learned_adversary_trains_against_the_victims_stack():
    from camappo.algos import adversary

    sc = Scenario().replace(attack_k=5.0, attack_target="second-straight")
    n = sc.obs_vehicles
    victim = ppo.ActorCritic((8,), obs_stack=2)
    v_params = victim.init(jax.random.key(0), ppo.init_obs(sc, 2))
    cfg = ppo.PPOConfig(num_envs=4, num_steps=8, hidden=(8,), num_minibatches=2)
    net = make_network(cfg)
    reset, rollout = adversary.rollout_against(victim, v_params)(cfg, net, sc)
    runner = reset(jax.random.key(1), net.init(jax.random.key(2), ppo.init_obs(sc)), None)
    runner, ro = jax.jit(rollout)(runner, sc)
    _, stack, fresh = jax.device_get(runner.memory)
    assert stack.shape == (4, sc.max_avs, 2 * n, 5) and ro.traj.obs.shape[-2] == n
    going = ~fresh  # the victim's two frames are two decisions of one episode
    assert going.any() and not np.allclose(stack[going][..., :n, :], stack[going][..., n:, :])


def test_summaries_keep_runs_of_other_settings_apart():
    # three runs under one label: seeds 0 and 1 with the defaults (seed 1's config predates
    # ent_anneal_frac), seed 0 again with another entropy schedule; the odd one gets its own
    # variant, the seed never counts
    from camappo.experiments.summary import tell_apart

    def run(seed, **ppo):
        train = {"algo": "mappo", "k_target": None, "seed": seed, "ppo": {"obs_stack": 4, **ppo}}
        if seed == 0:  # a field seed 1's config predates, at its default
            train["hardening_round"] = 0
        return train, [{"algo": "mappo", "k_target": None, "train_attack": None,
                        "variant": "obs_stack=4"} for _ in range(2)]

    runs = [run(0, ent_anneal_frac=1.0), run(1), run(0, ent_anneal_frac=0.6)]
    tell_apart(runs)
    assert [rows[0]["variant"] for _, rows in runs] == [
        "obs_stack=4, ent_anneal_frac=1", "obs_stack=4, ent_anneal_frac=1",
        "obs_stack=4, ent_anneal_frac=0.6"]
    assert all(r["variant"] == rows[0]["variant"] for _, rows in runs for r in rows)
    same = [run(0), run(1)]
    tell_apart(same)
    assert [rows[0]["variant"] for _, rows in same] == ["obs_stack=4", "obs_stack=4"]
    typed = [run(0, huber_delta=2), run(1, huber_delta=2.0)]  # 2 and 2.0: one setting
    tell_apart(typed)
    assert [rows[0]["variant"] for _, rows in typed] == ["obs_stack=4", "obs_stack=4"]
    # a run trained in another scenario (here another reward weight) is another configuration;
    # a stored scenario at the defaults (or none stored) is the same one
    other = [run(0), run(1), run(2)]
    other[0][0]["scenario"] = {"w_merge": 16.0}
    other[1][0]["scenario"] = {"w_merge": 4.0, "horizon": 100}
    tell_apart(other)
    assert [rows[0]["variant"] for _, rows in other] == [
        "obs_stack=4, w_merge=16", "obs_stack=4, w_merge=4", "obs_stack=4, w_merge=4"]


def test_summaries_name_the_settings_every_run_of_a_row_shares():
    # two MAPPO seeds both trained with another entropy schedule and merging cost: tell_apart
    # leaves the row "mappo" (nothing differs between them), shared_settings names both; a
    # CA-MAPPO run at its own defaults (curriculum included) has nothing to add
    from camappo.experiments.summary import shared_settings, tell_apart
    from camappo.experiments.train import TrainConfig

    def row(algo, k_target):
        return [{"algo": algo, "k_target": k_target, "train_attack": None, "variant": ""}]

    def mappo(seed):
        return ({"algo": "mappo", "k_target": None, "seed": seed,
                 "ppo": {"ent_anneal_frac": 0.6, "merge_weight": 16.0}}, row("mappo", None))

    ca = TrainConfig(algo="ca-mappo", k_target=5.0, seed=1).to_dict()
    runs = [mappo(0), mappo(1), (ca, row("ca-mappo", 5.0))]
    tell_apart(runs)
    assert [rows[0]["variant"] for _, rows in runs] == ["", "", ""]
    assert shared_settings(runs) == ["- mappo: ent_anneal_frac=0.6, merge_weight=16"]
    assert runs[0][1][0]["settings"] == {"ent_anneal_frac": 0.6, "merge_weight": 16.0}
    assert runs[2][1][0]["settings"] == {}
    # a setting the label already names is not repeated; one the runs disagree on is the label's
    runs = [mappo(0), mappo(1)]
    runs[1][0]["ppo"]["merge_weight"] = 8.0
    tell_apart(runs)
    assert shared_settings(runs) == ["- mappo, merge_weight=16: ent_anneal_frac=0.6",
                                     "- mappo, merge_weight=8: ent_anneal_frac=0.6"]
    # a hardened run (whose TrainConfig needs a victim) against the PPO defaults; its victim's
    # path and the option its label names are not repeated
    atla = {"algo": "atla", "k_target": 5.0, "seed": 0, "train_attack": "all-or-none",
            "victim": "../aon4_s0", "ppo": {"obs_stack": 4, "learning_rate": 0.0002}}
    runs = [(atla, [{"algo": "atla", "k_target": 5.0, "train_attack": "all-or-none",
                     "variant": "obs_stack=4, hardening_round=1"}])]
    assert shared_settings(runs) == [
        "- atla (K_target 5), trained vs all-or-none, obs_stack=4, hardening_round=1: "
        "learning_rate=0.0002"]
    # a mixed round's label names its population's share: not repeated in the settings
    mixed = {**atla, "population": ["a", "b"], "population_share": 0.3}
    label = "obs_stack=4, hardening_round=1, population=2@0.3"
    runs = [(mixed, [{"algo": "atla", "k_target": 5.0, "train_attack": "all-or-none",
                      "variant": label}])]
    assert shared_settings(runs) == [
        f"- atla (K_target 5), trained vs all-or-none, {label}: learning_rate=0.0002"]
    # nor does "gaussian_share=G" repeat its option
    mixed = {**mixed, "gaussian_share": 0.3}
    label += ", gaussian_share=0.3"
    runs = [(mixed, [{"algo": "atla", "k_target": 5.0, "train_attack": "all-or-none",
                      "variant": label}])]
    assert shared_settings(runs) == [
        f"- atla (K_target 5), trained vs all-or-none, {label}: learning_rate=0.0002"]
