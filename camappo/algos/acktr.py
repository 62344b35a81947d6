"""MAACKTR: multi-agent ACKTR (Wu et al. 2017), the paper's second baseline, in one file.

The same shared-parameter actor-critic, observation, rollout and GAE as MAPPO
(``actor_critic.py``); one update per rollout, an advantage actor-critic step whose gradient is
preconditioned by K-FAC from kfac-jax:

- loss = policy-gradient loss - ent_coef * entropy + vf_coef * 1/2 (V - target)^2, absent AV
  slots masked out;
- curvature: the Fisher of the policy's categorical log-likelihood (targets sampled from the
  policy by kfac-jax's estimator) plus the critic's Gaussian likelihood (ACKTR's "vf_fisher");
  the Dense layers are found by kfac-jax's automatic layer registration;
- damping, momentum and a KL trust region: kfac-jax's ``norm_constraint`` scales the step so
  that lr^2 g^T F^-1 g <= kl_clip, ACKTR's step-size rule eta = min(lr, sqrt(2 delta / g^T F^-1 g));
- curvature statistics come only from training batches: the rollout's forward passes are plain
  ``net.apply`` calls that never touch the optimizer state, and the first step's burn-in uses the
  first training batch.

kfac-jax compiles its own step (its docs: do not wrap it in ``jit``), so an update is a jitted
rollout followed by the optimizer's step, instead of one jitted function as in ``ppo.py``.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import warnings

import jax
import jax.numpy as jnp

from camappo.algos import _kfac_compat
from camappo.algos.actor_critic import (
    RolloutConfig, RunnerState, entropy, episode_metrics, log_prob, make_network, make_rollout,
    masked_logits, normalised, positive, weighted_mean,
)
from camappo.algos.ppo import init_obs
from camappo.scenario import Scenario, ScenarioError, require_ints

kfac_jax = _kfac_compat.load()
# kfac-jax donates the batch buffers; on CPU XLA cannot always reuse them and says so each step.
warnings.filterwarnings("ignore", message="Some donated buffers were not usable")


@dataclasses.dataclass(frozen=True)
class ACKTRConfig(RolloutConfig):
    """ACKTR's hyperparameters (the rollout fields are documented on RolloutConfig)."""

    num_steps: int = 32
    """Decisions per environment per rollout (ACKTR takes one step per short rollout)."""
    learning_rate: float = 0.25
    """K-FAC step size before the KL clip (ACKTR: 0.25)."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over training."""
    kl_clip: float = 0.001
    """Trust region: the step is scaled so that lr^2 g^T F^-1 g <= kl_clip (ACKTR: 0.001)."""
    damping: float = 0.01
    """Tikhonov damping added to the Kronecker factors (ACKTR: 0.01)."""
    momentum: float = 0.9
    """Momentum of the preconditioned step (ACKTR's K-FAC: 0.9)."""
    curvature_ema: float = 0.99
    """Decay of the curvature statistics' moving average (ACKTR: 0.99)."""
    inverse_update_period: int = 10
    """Steps between recomputations of the factors' inverses (ACKTR: 10)."""
    burnin_steps: int = 5
    """Curvature-only passes over the first training batch before the first step."""
    ent_coef: float = 0.01
    """Entropy bonus weight."""
    vf_coef: float = 0.5
    """Critic (squared error) loss weight."""
    vf_fisher_coef: float = 1.0
    """Weight of the critic's Gaussian likelihood in the curvature (ACKTR: 1)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        require_ints(self, ("inverse_update_period",))
        require_ints(self, ("burnin_steps",), minimum=0)
        positive(self, ("learning_rate", "kl_clip", "damping", "vf_fisher_coef"))
        positive(self, ("ent_coef", "vf_coef"), allow_zero=True)
        if self.obs_norm:
            raise ScenarioError("obs_norm=True is invalid for maacktr: K-FAC registers only the "
                                "dense layers (use the PPO family)")
        if self.value_norm:
            raise ScenarioError("value_norm=True is invalid for maacktr: K-FAC registers only "
                                "the dense layers (use the PPO family)")
        if self.lane_features:
            raise ScenarioError("lane_features=True is invalid for maacktr: a method option of "
                                "the PPO family")
        for name in ("momentum", "curvature_ema"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ScenarioError(f"{name}={value!r} is invalid: must be in [0, 1)")


def flat_batch(ro):
    """The rollout as one batch of AV decisions [T * E * A, ...] (what K-FAC averages over)."""
    t = ro.traj

    def flat(x, keep):
        return x.reshape((-1,) + x.shape[x.ndim - keep:])

    return {
        "obs": flat(t.obs, 2),  # [T * E * A, N, 5]: K-FAC wants the batch as the leading axis
        "mask": flat(t.mask, 1),
        "agent": flat(t.agent, 0).astype(jnp.float32),
        "action": flat(t.action, 0),
        "adv": ro.advantages.reshape(-1),
        "target": ro.targets.reshape(-1),
    }


def make_loss(cfg: ACKTRConfig, net):
    """loss(params, batch) -> (total, stats), registering what K-FAC takes the Fisher of."""

    def loss_fn(params, batch):
        logits, value = net.apply(params, batch["obs"])  # [B, 5], [B]
        logits = masked_logits(logits, batch["mask"])
        w = batch["agent"]
        # The curvature is the Fisher of the policy and of a unit-variance Gaussian on the value;
        # absent AV slots are masked (their rows contribute no curvature).
        kfac_jax.register_categorical_predictive_distribution(logits, mask=w)
        kfac_jax.register_normal_predictive_distribution(
            value * w, batch["target"] * w, variance=1.0, weight=cfg.vf_fisher_coef
        )
        logp = log_prob(logits, batch["action"])
        pg = -weighted_mean(logp * jax.lax.stop_gradient(normalised(batch["adv"], w)), w)
        vf = weighted_mean(0.5 * (value - batch["target"]) ** 2, w)
        ent = weighted_mean(entropy(logits, batch["mask"]), w)
        total = pg + cfg.vf_coef * vf - cfg.ent_coef * ent
        return total, {"policy_loss": pg, "value_loss": vf, "entropy": ent}

    return loss_fn


def make_optimizer(cfg: ACKTRConfig, loss_fn):
    """kfac-jax's optimizer with ACKTR's settings (constant damping and momentum, KL clip)."""

    def lr_schedule(step):
        frac = 1.0 - step / cfg.num_updates
        return cfg.learning_rate * (jnp.maximum(frac, 0.0) if cfg.anneal_lr else 1.0)

    return kfac_jax.Optimizer(
        value_and_grad_func=jax.value_and_grad(loss_fn, has_aux=True),
        l2_reg=0.0,
        value_func_has_aux=True,
        learning_rate_schedule=lr_schedule,
        momentum_schedule=lambda step: jnp.asarray(cfg.momentum),
        damping_schedule=lambda step: jnp.asarray(cfg.damping),
        norm_constraint=cfg.kl_clip,
        curvature_ema=cfg.curvature_ema,
        inverse_update_period=cfg.inverse_update_period,
        num_burnin_steps=cfg.burnin_steps,
        estimation_mode="fisher_curvature_prop",
        multi_device=False,
    )


@functools.lru_cache(maxsize=4)  # runs of one configuration in one process compile once
def make_update(cfg: ACKTRConfig, env_params: Scenario):
    """(network, optimizer, init(key) -> RunnerState, update(runner, scenario) -> (runner, metrics))."""
    net = make_network(cfg)
    reset, rollout = make_rollout(cfg, net, env_params)
    optimizer = make_optimizer(cfg, make_loss(cfg, net))
    first_reset = jax.jit(lambda k, p: reset(k, p, None))

    @jax.jit
    def collect(runner: RunnerState, scenario: Scenario):
        runner, ro = rollout(runner, scenario)
        return runner, flat_batch(ro), episode_metrics(ro.traj, scenario)

    def init(key) -> RunnerState:
        k_net, k_opt, k_run = jax.random.split(key, 3)
        params = net.init(k_net, init_obs(env_params, cfg.window))
        runner = first_reset(k_run, params)
        # kfac-jax needs a batch to trace the layers; a zero rollout-shaped one registers the same.
        dummy = {
            "obs": runner.obs.reshape((-1,) + runner.obs.shape[-2:]),
            "mask": runner.mask.reshape(-1, runner.mask.shape[-1]),
            "agent": runner.agent.reshape(-1).astype(jnp.float32),
            "action": jnp.ones(runner.agent.size, jnp.int32),
            "adv": jnp.zeros(runner.agent.size), "target": jnp.zeros(runner.agent.size),
        }
        return runner._replace(opt_state=optimizer.init(params, k_opt, dummy))

    def update(runner: RunnerState, scenario: Scenario):
        runner, batch, episodes = collect(runner, scenario)
        key, k_step = jax.random.split(runner.key)
        if int(runner.update) == 0 and cfg.burnin_steps:
            params, opt_state, stats = optimizer.step(
                runner.params, runner.opt_state, k_step,
                data_iterator=itertools.repeat(batch, cfg.burnin_steps + 1),
            )
        else:
            params, opt_state, stats = optimizer.step(runner.params, runner.opt_state, k_step,
                                                      batch=batch)
        runner = runner._replace(params=params, opt_state=opt_state, key=key,
                                 update=runner.update + 1)
        metrics = {k: jnp.asarray(v) for k, v in stats["aux"].items()}
        metrics["loss"] = stats["loss"]
        metrics.update(episodes)
        return runner, metrics

    return net, optimizer, init, update


__all__ = ["ACKTRConfig", "make_update", "make_loss", "make_optimizer", "flat_batch"]
