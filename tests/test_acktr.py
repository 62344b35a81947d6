"""MAACKTR: the K-FAC step (kfac-jax) against the plain gradient, the KL clip, and where the
curvature statistics come from."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camappo.algos import acktr
from camappo.algos.actor_critic import make_network
from camappo.scenario import Scenario, ScenarioError

SC = Scenario()
CFG = acktr.ACKTRConfig(num_envs=4, num_steps=8, total_env_steps=4 * 8 * 50, hidden=(16, 16),
                        burnin_steps=0, inverse_update_period=1, anneal_lr=False)


def toy_batch(key, n=256):
    """A batch of AV decisions with a clear signal: action 3 has advantage +1, others -1."""
    k1, k2, k3 = jax.random.split(key, 3)
    obs = jax.random.normal(k1, (n, SC.obs_vehicles, 5))
    action = jax.random.randint(k2, (n,), 0, 5)
    return {
        "obs": obs, "mask": jnp.ones((n, 5), bool), "agent": jnp.ones(n),
        "action": action, "adv": jnp.where(action == 3, 1.0, -1.0),
        "target": jax.random.normal(k3, (n,)),
    }


def flat(tree):
    return jnp.concatenate([x.ravel() for x in jax.tree_util.tree_leaves(tree)])


def one_step(cfg, batch, key=jax.random.key(0)):
    net = make_network(cfg)
    loss = acktr.make_loss(cfg, net)
    opt = acktr.make_optimizer(cfg, loss)
    params = net.init(key, batch["obs"][:1])
    state = opt.init(params, key, batch)
    kept = jax.tree_util.tree_map(np.array, params)  # kfac-jax donates what step() is given
    new, state2, stats = opt.step(params, state, jax.random.key(1), batch=batch)
    return net, loss, kept, new, state2, stats


def test_preconditioned_step_differs_from_gradient_and_reduces_loss():
    batch = toy_batch(jax.random.key(3))
    net, loss, params, new, _, _ = one_step(CFG, batch)
    delta = flat(new) - flat(params)
    grad = flat(jax.grad(lambda p: loss(p, batch)[0])(params))
    cos = float(jnp.dot(-grad, delta) / (jnp.linalg.norm(grad) * jnp.linalg.norm(delta)))
    assert 0.0 < cos < 0.95  # a descent direction, but not the gradient's
    assert float(loss(new, batch)[0]) < float(loss(params, batch)[0])


def test_kl_clip_bounds_the_step():
    batch = toy_batch(jax.random.key(4))
    sizes = {}
    for clip in (1e-6, 1e-4, 1e2):
        cfg = acktr.ACKTRConfig(**{**CFG.__dict__, "kl_clip": clip, "momentum": 0.0})
        _, _, params, new, _, _ = one_step(cfg, batch)
        sizes[clip] = float(jnp.linalg.norm(flat(new) - flat(params)))
    # the step's Fisher norm is lr^2 d'Fd <= clip, so its length scales with sqrt(clip) while
    # the clip binds and stops growing once it does not
    assert sizes[1e-4] / sizes[1e-6] == pytest.approx(10.0, rel=0.05)
    assert sizes[1e2] < sizes[1e-4] * 1e3


def test_curvature_statistics_come_only_from_training_batches():
    net, opt, init, update = acktr.make_update(CFG, SC)
    runner = init(jax.random.key(0))
    before = [np.array(x) for x in jax.tree_util.tree_leaves(runner.opt_state)]
    # a rollout (forward passes of the policy) leaves the optimizer state untouched
    from camappo.algos.actor_critic import make_rollout

    _, rollout = make_rollout(CFG, net, SC)
    after_rollout, _ = jax.jit(rollout)(runner, SC)
    for a, b in zip(before, jax.tree_util.tree_leaves(after_rollout.opt_state)):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    # ... while a training step does change them (so the check above can fail)
    runner2, metrics = update(runner, SC)
    changed = [not np.array_equal(np.asarray(a), np.asarray(b))
               for a, b in zip(before, jax.tree_util.tree_leaves(runner2.opt_state))]
    assert any(changed) and np.isfinite(float(metrics["loss"]))


def test_short_maacktr_run_changes_parameters():
    # test_train's tiny MAACKTR run: its compiled programs come from the compilation cache
    cfg = acktr.ACKTRConfig(num_envs=4, num_steps=8, total_env_steps=4 * 8 * 4, hidden=(16,),
                            burnin_steps=1)
    net, opt, init, update = acktr.make_update(cfg, SC)
    runner = init(jax.random.key(0))
    p0 = flat(runner.params)
    losses = []
    for _ in range(cfg.num_updates):
        runner, m = update(runner, SC)
        losses.append(float(m["value_loss"]))
    assert int(runner.update) == 4 and not np.allclose(p0, flat(runner.params))
    assert all(np.isfinite(losses)) and len(set(np.round(losses, 6))) > 1


def test_config_is_validated():
    with pytest.raises(ScenarioError, match="kl_clip"):
        acktr.ACKTRConfig(kl_clip=0.0)
    with pytest.raises(ScenarioError, match="momentum"):
        acktr.ACKTRConfig(momentum=1.0)
