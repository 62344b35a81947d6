"""Planner distillation: labels from the planner's first-action values, the loss, the option."""

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camappo.algos import distill, mpc
from camappo.algos.ppo import PPOConfig
from camappo.envs import merge
from camappo.experiments.train import Run, TrainConfig
from camappo.scenario import (IDLE, LANE_LEFT, LANE_MAIN_1, LANE_RAMP, LANE_RIGHT, Scenario,
                              ScenarioError)

SC = Scenario(av_count=(1, 1), hdv_count=(1, 1))
# test_mpc's state: a ramp AV with an HDV right beside it on lane 1; LANE_LEFT now collides
# within 2 decisions, keeping the lane is safe for the next 10.
START = merge.state_from_vehicles(SC, avs=[(350.0, LANE_RAMP, 25.0)],
                                  hdvs=[(352.0, LANE_MAIN_1, 22.0)])


def test_first_action_values_put_no_probability_on_the_colliding_lane_change():
    cfg = distill.DistillConfig(n_plans=64, horizon=6)
    mask = merge.action_mask(START, SC)
    assert bool(mask[0, LANE_LEFT]) and not bool(mask[0, LANE_RIGHT])  # the ramp's left is lane 1
    values = jax.jit(distill.first_action_values, static_argnums=(3, 4))(
        jax.random.key(0), START, mask, cfg, SC)
    assert values.shape == (1, 5)
    assert float(values[0, LANE_LEFT]) < mpc.CRASH_SCORE + 10  # every such plan collides
    assert float(values[0, IDLE]) > -100  # a collision-free plan's reward sum
    assert float(values[0, LANE_RIGHT]) == -math.inf  # unavailable: no plan starts with it
    labels = distill.soft_labels(values, mask, 1.0)
    assert float(labels[0, LANE_LEFT]) < 1e-6 and float(labels[0, LANE_RIGHT]) == 0.0
    assert float(labels[0, IDLE]) > 0.05
    np.testing.assert_allclose(float(labels.sum()), 1.0, rtol=1e-6)


def test_soft_labels_are_the_softmax_of_the_values_over_the_known_actions():
    values = jnp.array([[1.0, 2.0, -jnp.inf, 0.0, 5.0], [-jnp.inf] * 5])
    mask = jnp.array([[True, True, True, True, False], [True, False, True, False, False]])
    labels = np.asarray(distill.soft_labels(values, mask, 2.0))
    e = np.exp(np.array([1.0, 2.0, 0.0]) / 2.0)
    np.testing.assert_allclose(labels[0], [e[0] / e.sum(), e[1] / e.sum(), 0, e[2] / e.sum(), 0],
                               rtol=1e-6)  # unsampled and unavailable actions: 0
    np.testing.assert_allclose(labels[1], [0.5, 0, 0.5, 0, 0])  # nothing sampled: uniform


def test_cross_entropy_weights_present_avs_only():
    logits = jnp.log(jnp.array([[[0.5, 0.25, 0.25, 1e-30, 1e-30], [0.2, 0.2, 0.2, 0.2, 0.2]]]))
    target = jnp.array([[[1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0]]])
    both = float(distill.cross_entropy(logits, target, jnp.array([[1.0, 1.0]])))
    first = float(distill.cross_entropy(logits, target, jnp.array([[1.0, 0.0]])))
    assert first == pytest.approx(math.log(2), rel=1e-5)
    assert both == pytest.approx((math.log(2) + math.log(5)) / 2, rel=1e-5)


TINY_DISTILL = dict(num_envs=4, num_steps=4, n_plans=8, horizon=3, minibatch=16, epochs=2)
# test_train's tiny learner (its compiled update is in the compilation cache), distilled first
TINY = PPOConfig(num_envs=4, num_steps=16, total_env_steps=4 * 16 * 5, num_minibatches=2,
                 update_epochs=1, hidden=(16, 16), distill_decisions=32)


@pytest.mark.slow  # ~70 s: compiles the labelling rollout and the update (make test-all)
def test_distilled_run_records_the_pretraining_and_reuses_it_when_restarted(tmp_path,
                                                                             monkeypatch):
    real_config = distill.DistillConfig
    monkeypatch.setattr(distill, "DistillConfig", lambda **kw: real_config(**(TINY_DISTILL | kw)))
    calls = []
    real = distill.pretrain
    monkeypatch.setattr(distill, "pretrain", lambda *a, **k: calls.append(1) or real(*a, **k))
    out = str(tmp_path / "run")
    Run(TrainConfig(algo="mappo", ppo=TINY), out, progress=False).train()
    record = json.load(open(os.path.join(out, "distill.json")))
    assert record["config"]["decisions"] == 32 and len(record["iterations"]) == 2  # 32 / 16
    assert record["config"]["num_envs"] == 4
    assert len(calls) == 1
    # restarted before its first checkpoint (the checkpoint removed): the distilled network
    # is read back, not trained again
    os.remove(os.path.join(out, "checkpoints", "latest.msgpack"))
    Run(TrainConfig(algo="mappo", ppo=TINY), out, resume=True, progress=False).train()
    assert len(calls) == 1
    # a fresh run of other settings in that folder (checkpoint removed again) must not take the
    # leftover distilled network for its own
    os.remove(os.path.join(out, "checkpoints", "latest.msgpack"))
    Run(TrainConfig(algo="mappo", seed=1, ppo=TINY), out, progress=False).train()
    assert len(calls) == 2


@pytest.mark.parametrize("kw,field", [({"decisions": 0}, "decisions"),
                                      ({"temperature": 0.0}, "temperature"),
                                      ({"teacher_iterations": -1}, "teacher_iterations"),
                                      ({"n_plans": 1.5}, "n_plans")])
def test_bad_distill_settings_name_the_field(kw, field):
    with pytest.raises(ScenarioError, match=field):
        distill.DistillConfig(**kw)


def test_distillation_is_refused_where_it_has_no_policy_to_pretrain():
    with pytest.raises(ScenarioError, match="distill_decisions=10 is invalid for algo='maacktr'"):
        TrainConfig(algo="maacktr", ppo=PPOConfig(distill_decisions=10))
    with pytest.raises(ScenarioError, match="distill_decisions"):
        PPOConfig(distill_decisions=-1)


def test_training_time_includes_the_distillation(tmp_path):
    from camappo.experiments.rundir import training_time

    (tmp_path / "metrics.jsonl").write_text(
        json.dumps({"update": 1, "env_steps": 8192, "wall_s": 100.0, "steps_per_s": 81.92}) + "\n")
    assert training_time(str(tmp_path))["train_wall_s"] == 100.0
    (tmp_path / "distill.json").write_text(json.dumps({"wall_s": 250.5, "iterations": []}))
    timing = training_time(str(tmp_path))
    assert timing["train_wall_s"] == 350.5 and timing["train_steps_per_s"] == 81.92
