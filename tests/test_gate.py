"""The V2V consistency gate (camappo.algos.gate): two policies behind a disagreement detector."""

import dataclasses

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


def test_the_gate_follows_the_fast_policy_until_a_view_disagrees_misses_a_vehicle_or_is_old():
    fast, robust, pf, pr = _nets()
    tol = tolerance(Scenario(), 0.5)
    # 0.5 sigma of (10 m, 1 m, 2 m/s, 0.2 m/s) over the ranges (200 m, 12 m, 80 m/s, 80 m/s)
    np.testing.assert_allclose(tol, (0.025, 0.5 / 12, 0.0125, 0.00125))
    gate = Gated(fast, robust, tol)
    params = {"params": {"fast": pf["params"], "robust": pr["params"]}}
    rng = np.random.default_rng(0)
    obs = np.zeros((4, 4, 12), np.float32)
    obs[..., :5] = rng.normal(size=(4, 4, 5))
    obs[..., 5] = 1.0  # every row checked
    obs[1, 2, 6] = 0.026  # AV 1: x differs by 0.52 sigma from the teammates'
    obs[0, 3, 9] = 0.0012  # AV 0: vy differs by 0.48 sigma: below the threshold
    obs[2, 0, 10] = 1.0  # AV 2: one vehicle the teammates see is missing from its rows
    obs[3, 0, 11] = 1.0  # AV 3: its rows are one decision old
    logits, values = gate.apply(params, jnp.asarray(obs))
    lf, vf = fast.apply(pf, jnp.asarray(obs[..., :5]))
    lr, vr = robust.apply(pr, jnp.asarray(obs[..., :5]))
    assert np.asarray(gate.apply(params, jnp.asarray(obs), method=Gated.alarm)).tolist() == [
        False, True, True, True]
    np.testing.assert_array_equal(logits[0], lf[0])
    np.testing.assert_array_equal(logits[1:], lr[1:])
    np.testing.assert_array_equal(values, jnp.stack([vf[0], vr[1], vr[2], vr[3]]))


def test_a_trained_gate_drives_as_its_fast_part_without_attack_and_names_bad_parts(tmp_path):
    import json
    import os

    from camappo.configs import Config, Gate
    from camappo.experiments.evaluate import evaluate_run
    from camappo.experiments.rundir import load_policy, write_gate
    from camappo.experiments.train import train_gate

    net = ("hidden=(16, 16)", "num_envs=4", "num_steps=16", "num_minibatches=2",
           "update_epochs=1")
    tiny = Gate(fast=Config("mappo", None, "first-straight", 128, net),
                robust=Config("mappo", None, "first-straight", 128, net,
                              scenario=("attack_kind=bias",)), threshold=0.5)
    gated = str(tmp_path / "gate")
    train_gate(0, gated, progress=False, gate=tiny)
    runs = [os.path.join(gated, p) for p in ("fast", "robust")]
    conf = json.load(open(os.path.join(gated, "config.json")))
    assert conf["train"] == {"algo": "gate", "fast": "fast", "robust": "robust",
                             "threshold": 0.5, "k_target": None, "seed": 0}
    assert conf["scenario"]["v2v_check"] is conf["scenario"]["v2v_repair"] is True
    robust = json.load(open(os.path.join(runs[1], "config.json")))
    # each part in its own scenario
    assert (robust["train"]["algo"], robust["scenario"]["attack_kind"]) == ("mappo", "bias")
    assert json.load(open(os.path.join(runs[0], "config.json")))["scenario"]["attack_kind"] == \
        "gaussian"
    # a rerun trains nothing; a part of other settings is named, not reused
    stamps = [os.stat(os.path.join(r, "policy.msgpack")).st_mtime_ns for r in runs]
    train_gate(0, gated, progress=False, gate=tiny)
    assert stamps == [os.stat(os.path.join(r, "policy.msgpack")).st_mtime_ns for r in runs]
    other = Gate(tiny.fast, dataclasses.replace(tiny.robust, total_env_steps=256), 0.5)
    with pytest.raises(ScenarioError, match="total_env_steps: 128 in the run, 256 now"):
        train_gate(0, gated, progress=False, gate=other)
    net, params, _ = load_policy(gated)
    assert isinstance(net, Gated) and set(params["params"]) == {"fast", "robust"}
    # noise-free the views agree: the same episodes, action for action, as the fast run
    mine = evaluate_run(gated, 5.0, 8, scenarios=("ideal",))["results"]["ideal"]
    theirs = evaluate_run(runs[0], 5.0, 8, scenarios=("ideal",))["results"]["ideal"]
    for m in ("success_rate", "avg_reward", "avg_speed"):
        assert mine[m] == pytest.approx(theirs[m], rel=1e-6)
    # its row: the gate's seed is the fast part's, its training time the two parts' sum
    from camappo.experiments.summary import rows_of
    from camappo.experiments.rundir import training_time

    parts = [training_time(r)["train_wall_s"] for r in runs]
    row = rows_of(gated, evaluate_run(gated, 5.0, 8, scenarios=("ideal",)))[0]
    assert (row["algo"], row["seed"], row["k_target"], row["train_parts_wall_s"]) == \
        ("gate", 0, None, parts)
    assert row["train_wall_s"] == pytest.approx(parts[0] + parts[1]) and parts[0] > 0
    with pytest.raises(ScenarioError, match="already holds a run"):
        write_gate(runs[0], runs[1], gated)
    with pytest.raises(ScenarioError, match="robust=.* is invalid: allowed a PPO-family run"):
        write_gate(runs[0], gated, str(tmp_path / "g2"))
    with pytest.raises(ScenarioError, match="threshold=0 is invalid"):
        write_gate(runs[0], runs[1], str(tmp_path / "g3"), 0)
