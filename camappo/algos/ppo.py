"""MAPPO (Section 4.1.1), the learner of MAPPO, Ad-MAPPO and CA-MAPPO, in one file.

One actor and one critic shared by all AVs (parameter sharing), each AV acting on its own
observation (decentralised execution; the critic also sees only the AV's observation, the
paper's default). PPO's clipped objective (Eq. 10), the
Huber critic loss (Eq. 11), GAE (Eq. 12), an entropy bonus, Adam, several epochs of minibatches
per rollout. Action masks are applied to the logits, absent AV slots are masked out of every loss,
rewards are scaled for learning only, and the value bootstraps through truncation (the time
limit) but not through collisions (the rollout, networks and GAE are shared with MAACKTR:
``actor_critic.py``).

The rollout-and-update is one jitted function over vmapped auto-resetting environments
(``lax.scan`` over steps). The noise intensity K is part of the scenario pytree passed to it, a
dynamic leaf, so the curriculum changes it without recompiling.

Read top to bottom: config -> losses -> update.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from camappo.algos.actor_critic import (
    ActorCritic, RolloutConfig, RunnerState, Transition, advance_stack, entropy, episode_metrics,
    gae, log_prob, make_network, make_rollout, masked_logits, normalised, policy_fn, positive,
    stacked, standardised_value, update_obs_stats, update_return_stats, weighted_mean,
)
from camappo.scenario import Scenario, ScenarioError, require_ints
from camappo.sim import attack
from camappo.sim.observation import feature_scale, normalise


# ---------------------------------------------------------------------------------------------
# Hyperparameters
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class PPOConfig(RolloutConfig):
    """PPO's hyperparameters (the rollout fields are documented on RolloutConfig). The defaults
    are the paper's method as this project trains it (``camappo.configs``: ``paper``); the
    measurements behind them are in docs/experiments.md."""

    num_envs: int = 128
    """Environments stepped in parallel (vmapped)."""
    num_steps: int = 64
    """Decisions per environment per rollout (8,192 decisions per update with num_envs)."""
    total_env_steps: int = 3_200_000
    """Training budget in environment decisions: a run within 10 minutes on 2 CPU cores."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer widths of the actor and of the critic."""
    obs_norm: bool = True
    """Standardise the networks' input with running statistics (RolloutConfig.obs_norm): relative
    speeds reach the network divided by 80 m/s, too small to learn from otherwise. MAACKTR keeps
    False (K-FAC registers dense layers only)."""
    value_norm: bool = True
    """The critic learns standardised returns (RolloutConfig.value_norm, Yu et al. 2022's
    ValueNorm). MAACKTR keeps False (K-FAC registers dense layers only)."""
    learning_rate: float = 5e-4
    """Adam step size (at the start; see anneal_lr)."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over training."""
    clip_eps: float = 0.2
    """PPO ratio clip epsilon (Eq. 10)."""
    ent_coef: float = 0.03
    """Entropy bonus weight (0.01 lets the merge-lane LANE_LEFT die out before it pays off)."""
    ent_coef_final: float | None = 0.0
    """Entropy weight at the end of training, reached linearly from ent_coef (None: constant):
    explore early, then let the policy sharpen (0.03 throughout leaves it dithering). A
    negative value turns the bonus into an entropy cost once the schedule crosses 0, which
    pushes the policy towards decisive actions, so that sampling it acts as the argmax does
    (the default 0 only stops rewarding entropy)."""
    ent_anneal_frac: float = 1.0
    """Share of training over which the entropy weight falls from ent_coef to ent_coef_final;
    it stays there for the rest (1: the whole run). Below 1 the policy has the last part of
    training to sharpen, which narrows the gap between sampled and greedy actions."""
    vf_coef: float = 0.5
    """Critic (Huber, Eq. 11) loss weight."""
    huber_delta: float = 1.0
    """Huber threshold of the critic loss (Eq. 11 uses 1)."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    update_epochs: int = 4
    """Passes over each rollout."""
    num_minibatches: int = 4
    """Minibatches per pass (the rollout is split over environments)."""
    smooth_coef: float = 0.0
    """Weight of SA-PPO's smoothness regulariser (Zhang et al. 2020; an option, 0 = off as in
    the paper): the KL between the policy on each observation and on its worst perturbation
    within the attack box K = ``smooth_k`` (found by the MAD attack's projected gradient
    steps, ``Scenario.attack_steps``), so that no perturbation in the box moves the policy
    much. With memory (``obs_stack``) the newest frame is perturbed against the policy's view of
    the whole stack, as the mad attack does at evaluation."""
    smooth_k: float = 5.0
    """Noise intensity K of the box of the smoothness regulariser (eps = K sigma per feature)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        require_ints(self, ("update_epochs", "num_minibatches"))
        if self.num_envs % self.num_minibatches:
            raise ScenarioError(
                f"num_minibatches={self.num_minibatches} is invalid: must divide "
                f"num_envs={self.num_envs}"
            )
        positive(self, ("learning_rate", "clip_eps", "huber_delta", "max_grad_norm"))
        positive(self, ("ent_coef", "vf_coef", "smooth_coef"), allow_zero=True)
        positive(self, ("smooth_k",))
        final = self.ent_coef_final
        if final is not None and not (isinstance(final, (int, float)) and math.isfinite(final)
                                      and final >= -1.0):
            raise ScenarioError(f"ent_coef_final={final!r} is invalid: allowed a finite number "
                                ">= -1 (negative: an entropy cost), or None (constant)")
        if not 0.0 < self.ent_anneal_frac <= 1.0:
            raise ScenarioError(f"ent_anneal_frac={self.ent_anneal_frac!r} is invalid: allowed "
                                "0 < ent_anneal_frac <= 1 (a share of training)")

    def entropy_weight(self, update):
        """The entropy bonus weight at ``update`` (0-based) of ``num_updates``."""
        if self.ent_coef_final is None:
            return jnp.asarray(self.ent_coef, jnp.float32)
        span = max(self.ent_anneal_frac * (self.num_updates - 1), 1.0)
        frac = jnp.minimum(update / span, 1.0)
        return self.ent_coef + frac * (self.ent_coef_final - self.ent_coef)


# ---------------------------------------------------------------------------------------------
# Losses (each a plain function of arrays, so that tests can check them on known numbers)
# ---------------------------------------------------------------------------------------------
def clipped_policy_loss(logp, old_logp, adv, clip_eps, weight):
    """-E[min(r A, clip(r, 1 - eps, 1 + eps) A)] (Eq. 10), averaged with ``weight``."""
    ratio = jnp.exp(logp - old_logp)
    obj = jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * adv)
    return -weighted_mean(obj, weight)


def huber_value_loss(value, target, delta, weight):
    """Eq. 11: 1/2 e^2 if |e| < delta else delta (|e| - delta / 2), averaged with ``weight``."""
    return weighted_mean(optax.huber_loss(value, target, delta=delta), weight)


def smoothness_penalty(sc: Scenario, logits_of, obs, logits, mask, weight, key, k: float):
    """SA-PPO's regulariser: mean over present AVs of KL(pi(s) || pi(s + delta)), delta the MAD
    attack's worst perturbation within K sigma of each AV's normalised observation ``obs``
    [..., A, N, 5] (a policy with memory: its input [..., A, W * N, 5], of which the newest N
    rows are perturbed and the older frames kept). ``logits``: the policy's masked logits on
    ``obs`` (the loss's, so the clean side costs no second forward pass); ``logits_of``: the
    policy's raw logits of a normalised input. The perturbation is searched on the observation
    in physical units (``attack.pgd``) and is a constant for the gradient."""
    scale = feature_scale(sc, obs.dtype)
    lead = obs.shape[:-3]
    flat = lambda x: x.reshape((-1,) + x.shape[len(lead):])  # noqa: E731
    keys = jax.random.split(key, int(np.prod(lead)) if lead else 1)
    n = sc.obs_vehicles

    def one(key, o, lg, m):  # one environment's decision: o [A, W * N, 5] normalised
        past, phys = o[:, :-n], o[:, -n:] * scale
        present = phys[:, 0, 0] > 0
        view = lambda x: jnp.concatenate([past, normalise(sc, x)], axis=-2)  # noqa: E731
        clean = jax.lax.stop_gradient(lg)
        f = lambda x: attack.kl(clean, masked_logits(logits_of(view(x)), m), m)  # noqa: E731
        delta = jax.lax.stop_gradient(attack.pgd(sc, key, phys, present, k, f, sc.attack_steps))
        return attack.kl(lg, masked_logits(logits_of(view(attack.apply(phys, delta))), m), m)

    kls = jax.vmap(one)(keys, flat(obs), flat(logits), flat(mask))  # [M, A]
    return weighted_mean(kls, flat(weight))


def make_update(cfg: PPOConfig, env_params: Scenario, rollout_of=make_rollout):
    """(network, optimizer, init(key) -> RunnerState, update(runner, scenario) -> (runner, metrics)),
    both jitted. ``rollout_of(cfg, net, env_params) -> (reset, rollout)`` collects the experience
    (``actor_critic.make_rollout``: the AVs driving; ``adversary`` passes its own).

    With the AVs' own rollout the functions are kept per (cfg, env_params): runs of one
    configuration in one process (MAPPO, Ad-MAPPO and CA-MAPPO trials of a reproduction, a
    resumed run) trace and compile the update once. The attack target and K are inputs of
    ``update``, not part of the key."""
    if rollout_of is make_rollout:
        return _kept_update(cfg, env_params)
    return _build_update(cfg, env_params, rollout_of)


@functools.lru_cache(maxsize=8)  # each holds one compiled training program
def _kept_update(cfg: PPOConfig, env_params: Scenario):
    return _build_update(cfg, env_params, make_rollout)


def _build_update(cfg: PPOConfig, env_params: Scenario, rollout_of):
    net = make_network(cfg, env_params)
    reset, rollout = rollout_of(cfg, net, env_params)

    def lr_schedule(count):
        frac = 1.0 - (count // (cfg.update_epochs * cfg.num_minibatches)) / cfg.num_updates
        return cfg.learning_rate * (frac if cfg.anneal_lr else 1.0)

    tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                     optax.adam(lr_schedule, eps=1e-5))

    def init(key) -> RunnerState:
        k_net, k_run = jax.random.split(key)
        params = net.init(k_net, init_obs(env_params, cfg.window))
        return reset(k_run, params, tx.init(params))

    def loss_fn(params, batch, ent_coef, key):
        t, adv, target, lanes = batch
        logits, value = net.apply(params, t.obs, lanes)
        logits = masked_logits(logits, t.mask)
        logp = log_prob(logits, t.action)
        w = t.agent.astype(jnp.float32)  # absent AV slots contribute nothing
        pg = clipped_policy_loss(logp, t.logp, normalised(adv, w), cfg.clip_eps, w)
        if cfg.value_norm:  # the loss on standardised returns (ValueNorm)
            value, target = standardised_value(params, value), standardised_value(params, target)
        vf = huber_value_loss(value, target, cfg.huber_delta, w)
        ent = weighted_mean(entropy(logits, t.mask), w)
        total = pg + cfg.vf_coef * vf - ent_coef * ent
        approx_kl = weighted_mean((jnp.exp(logp - t.logp) - 1) - (logp - t.logp), w)
        stats = {"policy_loss": pg, "value_loss": vf, "entropy": ent, "approx_kl": approx_kl}
        if cfg.smooth_coef > 0:
            smooth = smoothness_penalty(env_params, lambda o: net.apply(params, o)[0], t.obs,
                                        logits, t.mask, w, key, cfg.smooth_k)
            total = total + cfg.smooth_coef * smooth
            stats["smoothness"] = smooth
        return total, stats

    def update(runner: RunnerState, scenario: Scenario):
        runner, ro = rollout(runner, scenario)
        if cfg.value_norm:  # before the epochs: the targets are standardised by these
            runner = runner._replace(params=update_return_stats(
                runner.params, ro.targets, ro.traj.agent))
        lanes = epoch_lanes(net, ro.traj.obs)

        def epoch(carry, _):
            params, opt_state, key = carry
            key, k_perm = jax.random.split(key)
            perm = jax.random.permutation(k_perm, cfg.num_envs)  # split over environments

            def to_minibatches(x):
                x = jnp.swapaxes(x, 0, 1)[perm]  # [E, T, ...]
                return x.reshape((cfg.num_minibatches, -1) + x.shape[2:])

            data = jax.tree_util.tree_map(
                to_minibatches, (ro.traj._replace(episode={}), ro.advantages, ro.targets, lanes)
            )

            def minibatch(carry, batch_key):
                params, opt_state = carry
                batch, k_smooth = batch_key
                (_, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                    params, batch, cfg.entropy_weight(runner.update), k_smooth)
                updates, opt_state = tx.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), stats

            keys = jax.random.split(jax.random.fold_in(key, 1), cfg.num_minibatches)
            (params, opt_state), stats = jax.lax.scan(minibatch, (params, opt_state),
                                                      (data, keys))
            return (params, opt_state, key), stats

        key, k_epochs = jax.random.split(runner.key)
        (params, opt_state, _), stats = jax.lax.scan(
            epoch, (runner.params, runner.opt_state, k_epochs), None, length=cfg.update_epochs
        )
        if cfg.obs_norm:  # after the epochs, so that they saw the statistics the rollout used
            params = update_obs_stats(params, ro.traj.obs, ro.traj.agent, net)
        runner = runner._replace(params=params, opt_state=opt_state, key=key,
                                 update=runner.update + 1)
        metrics = {k: jnp.mean(v) for k, v in stats.items()}
        metrics.update(episode_metrics(ro.traj, scenario))
        return runner, metrics

    return net, tx, jax.jit(init), jax.jit(update)


def epoch_lanes(net: ActorCritic, obs):
    """The lane features of a rollout's policy inputs [T, E, A, W * N, 5] for the epochs' loss
    (None where the network reads none). They depend on the observations only, so they are
    computed once per rollout, not in every minibatch's forward pass."""
    return net.apply({}, obs, method=ActorCritic.lanes) if net.reads_lanes else None


def init_obs(env_params: Scenario, window: int = 1):
    """A zero policy input [A, window * N, F] of one environment, to initialise the network."""
    return jnp.zeros((env_params.max_avs, window * env_params.obs_vehicles,
                      env_params.obs_shape[1]), jnp.float32)


def numpy_policy(net: ActorCritic, params, greedy: bool = False):
    """A policy(t, obs, info, rng) for :func:`camappo.envs.single.run_episodes` (either backend);
    with memory (``net.obs_stack`` > 1) it keeps the last ``net.window`` observations, fresh at
    t = 0."""
    act = jax.jit(policy_fn(net, greedy))
    advance = jax.jit(advance_stack)
    memory = {"stack": None}

    def policy(t, obs, info, rng):
        key = jax.random.key(int(rng.integers(2**31 - 1)))
        mask = jnp.asarray(info["action_mask"], bool)
        obs = jnp.asarray(obs, jnp.float32)
        fresh = t == 0 or memory["stack"] is None
        memory["stack"] = advance(stacked(obs, net.window) if fresh else memory["stack"],
                                  obs, fresh)
        return np.asarray(act(params, key, memory["stack"], mask), np.int32)

    return policy


__all__ = ["PPOConfig", "ActorCritic", "RunnerState", "Transition", "make_update", "gae",
           "clipped_policy_loss", "huber_value_loss", "masked_logits", "policy_fn",
           "numpy_policy", "init_obs"]
