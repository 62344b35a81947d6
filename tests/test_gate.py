"""The V2V consistency gate (camappo.algos.gate): two policies behind a disagreement detector."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camappo.algos.actor_critic import ActorCritic
from camappo.algos.gate import Gated, tolerance
from camappo.scenario import Scenario, ScenarioError


def _nets():
    fast, robust = ActorCritic((8,)), ActorCritic((8,))
    obs = jnp.zeros((3, 4, 5))
    return fast, robust, fast.init(jax.random.key(0), obs), robust.init(jax.random.key(1), obs)


def test_the_gate_follows_the_fast_policy_until_a_view_disagrees_or_misses_a_vehicle():
    fast, robust, pf, pr = _nets()
    tol = tolerance(Scenario(), 0.5)
    # 0.5 sigma of (10 m, 1 m, 2 m/s, 0.2 m/s) over the ranges (200 m, 12 m, 80 m/s, 80 m/s)
    np.testing.assert_allclose(tol, (0.025, 0.5 / 12, 0.0125, 0.00125))
    gate = Gated(fast, robust, tol)
    params = {"params": {"fast": pf["params"], "robust": pr["params"]}}
    rng = np.random.default_rng(0)
    obs = np.zeros((3, 4, 11), np.float32)
    obs[..., :5] = rng.normal(size=(3, 4, 5))
    obs[..., 5] = 1.0  # every row checked
    obs[1, 2, 6] = 0.026  # AV 1: x differs by 0.52 sigma from the teammates'
    obs[0, 3, 9] = 0.0012  # AV 0: vy differs by 0.48 sigma: below the threshold
    obs[2, 0, 10] = 1.0  # AV 2: one vehicle the teammates see is missing from its rows
    logits, values = gate.apply(params, jnp.asarray(obs))
    lf, vf = fast.apply(pf, jnp.asarray(obs[..., :5]))
    lr, vr = robust.apply(pr, jnp.asarray(obs[..., :5]))
    assert np.asarray(gate.apply(params, jnp.asarray(obs), method=Gated.alarm)).tolist() == [
        False, True, True]
    np.testing.assert_array_equal(logits[0], lf[0])
    np.testing.assert_array_equal(logits[1:], lr[1:])
    np.testing.assert_array_equal(values, jnp.stack([vf[0], vr[1], vr[2]]))


def test_a_gated_run_drives_as_its_fast_run_without_attack_and_names_bad_parts(tmp_path):
    from camappo.algos.ppo import PPOConfig
    from camappo.experiments.evaluate import evaluate_run
    from camappo.experiments.rundir import load_policy, write_gate
    from camappo.experiments.train import Run, TrainConfig

    tiny = PPOConfig(num_envs=4, num_steps=16, total_env_steps=4 * 16 * 2, num_minibatches=2,
                     update_epochs=1, hidden=(16, 16))
    runs = [str(tmp_path / f"s{s}") for s in (0, 1)]
    for s, out in enumerate(runs):
        Run(TrainConfig(algo="mappo", ppo=tiny, seed=s), out, progress=False).train()
    gated = str(tmp_path / "gate")
    conf = write_gate(runs[0], runs[1], gated)
    assert conf["train"] == {"algo": "gate", "fast": "../s0", "robust": "../s1",
                             "threshold": 0.5}
    assert conf["scenario"]["v2v_check"] is True
    net, params, _ = load_policy(gated)
    assert isinstance(net, Gated) and set(params["params"]) == {"fast", "robust"}
    # noise-free the views agree: the same episodes, action for action, as the fast run
    mine = evaluate_run(gated, 5.0, 8, scenarios=("ideal",))["results"]["ideal"]
    theirs = evaluate_run(runs[0], 5.0, 8, scenarios=("ideal",))["results"]["ideal"]
    for m in ("success_rate", "avg_reward", "avg_speed"):
        assert mine[m] == pytest.approx(theirs[m], rel=1e-6)
    with pytest.raises(ScenarioError, match="already holds a run"):
        write_gate(runs[0], runs[1], gated)
    with pytest.raises(ScenarioError, match="robust=.* is invalid: allowed a PPO-family run"):
        write_gate(runs[0], gated, str(tmp_path / "g2"))
    with pytest.raises(ScenarioError, match="threshold=0 is invalid"):
        write_gate(runs[0], runs[1], str(tmp_path / "g3"), 0)
