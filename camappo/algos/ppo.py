"""MAPPO (Section 4.1.1), the learner of MAPPO, Ad-MAPPO and CA-MAPPO, in one file.

One actor and one critic shared by all AVs (parameter sharing), each AV acting on its own
observation (decentralised execution; the critic also sees only the AV's observation, the paper's
default). PPO's clipped objective (Eq. 10), the Huber critic loss (Eq. 11), GAE (Eq. 12), an
entropy bonus, Adam, several epochs of minibatches per rollout. Action masks are applied to the
logits, absent AV slots are masked out of every loss, rewards are scaled for learning only, and
the value bootstraps through truncation (the time limit) but not through collisions.

The rollout-and-update is one jitted function over vmapped auto-resetting environments
(``lax.scan`` over steps). The noise intensity K is part of the scenario pytree passed to it, a
dynamic leaf, so the curriculum changes it without recompiling.

Read top to bottom: config -> networks -> losses -> rollout -> update -> training state.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from camappo.envs import wrappers
from camappo.scenario import N_ACTIONS, Scenario, ScenarioError, require_ints


# ---------------------------------------------------------------------------------------------
# Hyperparameters
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class PPOConfig:
    num_envs: int = 64
    """Environments stepped in parallel (vmapped)."""
    num_steps: int = 128
    """Decisions per environment per rollout (the rollout is num_envs * num_steps decisions)."""
    total_env_steps: int = 2_000_000
    """Training budget in environment decisions (all environments together)."""
    learning_rate: float = 3e-4
    """Adam step size."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over training."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda (Eq. 12)."""
    clip_eps: float = 0.2
    """PPO ratio clip epsilon (Eq. 10)."""
    ent_coef: float = 0.01
    """Entropy bonus weight."""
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
    reward_scale: float = 20.0
    """Rewards are divided by this for learning only (MARL_CAVs); reports stay unscaled."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer widths of the actor and of the critic."""

    def __post_init__(self) -> None:
        require_ints(self, ("num_envs", "num_steps", "total_env_steps", "update_epochs",
                            "num_minibatches"))
        if self.num_envs % self.num_minibatches:
            raise ScenarioError(
                f"num_minibatches={self.num_minibatches} is invalid: must divide "
                f"num_envs={self.num_envs}"
            )
        for name, lo, hi in (("gamma", 0.0, 1.0), ("gae_lambda", 0.0, 1.0)):
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise ScenarioError(f"{name}={value!r} is invalid: must be in [{lo}, {hi}]")
        for name in ("learning_rate", "clip_eps", "huber_delta", "max_grad_norm", "reward_scale"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ScenarioError(f"{name}={value!r} is invalid: must be a finite number > 0")
        for name in ("ent_coef", "vf_coef"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ScenarioError(f"{name}={value!r} is invalid: must be a finite number >= 0")
        if not self.hidden or any(not isinstance(h, int) or h < 1 for h in self.hidden):
            raise ScenarioError(f"hidden={self.hidden!r} is invalid: positive integer widths")

    @property
    def num_updates(self) -> int:
        return max(1, self.total_env_steps // (self.num_envs * self.num_steps))


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------
class MLP(nn.Module):
    hidden: tuple[int, ...]
    out: int
    out_scale: float

    @nn.compact
    def __call__(self, x):
        x = x.reshape(x.shape[:-2] + (-1,))  # [.., N, 5] -> [.., N * 5]
        for width in self.hidden:
            x = nn.tanh(nn.Dense(width, kernel_init=nn.initializers.orthogonal(math.sqrt(2)))(x))
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


class ActorCritic(nn.Module):
    """Actor logits [.., 5] and critic value [..] from one AV's observation [.., N, 5]."""

    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, obs):
        logits = MLP(self.hidden, N_ACTIONS, 0.01, name="actor")(obs)
        value = MLP(self.hidden, 1, 1.0, name="critic")(obs)[..., 0]
        return logits, value


def masked_logits(logits, mask):
    """Impossible actions get a logit of -1e9: never sampled, no gradient."""
    return jnp.where(mask, logits, -1e9)


# ---------------------------------------------------------------------------------------------
# Losses (each a plain function of arrays, so that tests can check them on known numbers)
# ---------------------------------------------------------------------------------------------
def gae(rewards, values, next_values, dones, truncated_values, truncs, gamma, lam):
    """Generalised advantage estimation over a [T, ...] rollout (Eq. 12).

    ``values[t]`` is V(s_t); ``next_values[t]`` V(s_{t+1}) (the next state in the rollout, which
    is a fresh episode after a done); ``dones[t]`` ends the episode at t (terminated or
    truncated); ``truncated_values[t]`` is V(final observation) and ``truncs[t]`` flags a time
    limit, through which the target bootstraps. Returns (advantages, returns).
    """
    not_done = 1.0 - dones
    bootstrap = gamma * (not_done * next_values + truncs * truncated_values)
    deltas = rewards + bootstrap - values

    def back(carry, x):
        delta, nd = x
        carry = delta + gamma * lam * nd * carry
        return carry, carry

    _, adv = jax.lax.scan(back, jnp.zeros_like(deltas[0]), (deltas, not_done), reverse=True)
    return adv, adv + values


def clipped_policy_loss(logp, old_logp, adv, clip_eps, weight):
    """-E[min(r A, clip(r, 1 - eps, 1 + eps) A)] (Eq. 10), averaged with ``weight``."""
    ratio = jnp.exp(logp - old_logp)
    obj = jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * adv)
    return -weighted_mean(obj, weight)


def huber_value_loss(value, target, delta, weight):
    """Eq. 11: 1/2 e^2 if |e| < delta else delta (|e| - delta / 2), averaged with ``weight``."""
    return weighted_mean(optax.huber_loss(value, target, delta=delta), weight)


def weighted_mean(x, weight):
    return jnp.sum(x * weight) / jnp.maximum(jnp.sum(weight), 1.0)


def entropy(logits, mask):
    logp = jax.nn.log_softmax(logits)
    return -jnp.sum(jnp.where(mask, jnp.exp(logp) * logp, 0.0), axis=-1)


# ---------------------------------------------------------------------------------------------
# Rollout and update
# ---------------------------------------------------------------------------------------------
class Transition(NamedTuple):
    obs: jnp.ndarray  # [E, A, N, 5]
    mask: jnp.ndarray  # [E, A, 5] action masks
    agent: jnp.ndarray  # [E, A] AV present
    action: jnp.ndarray  # [E, A]
    logp: jnp.ndarray  # [E, A]
    value: jnp.ndarray  # [E, A]
    reward: jnp.ndarray  # [E, A] scaled regional reward
    done: jnp.ndarray  # [E]
    trunc: jnp.ndarray  # [E]
    final_value: jnp.ndarray  # [E, A] V(final observation)
    episode: dict  # finished-episode statistics (wrappers.step)


class RunnerState(NamedTuple):
    params: Any
    opt_state: Any
    env_state: Any
    obs: jnp.ndarray
    mask: jnp.ndarray
    agent: jnp.ndarray
    key: jnp.ndarray
    update: jnp.ndarray  # int, updates done


def make_update(cfg: PPOConfig, env_params: Scenario):
    """(network, optimizer, init(key) -> RunnerState, update(runner, env_params) -> (runner, metrics))."""
    net = ActorCritic(cfg.hidden)
    n_av = env_params.max_avs

    def lr_schedule(count):
        frac = 1.0 - (count // (cfg.update_epochs * cfg.num_minibatches)) / cfg.num_updates
        return cfg.learning_rate * (frac if cfg.anneal_lr else 1.0)

    tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                     optax.adam(lr_schedule, eps=1e-5))
    v_reset = jax.vmap(wrappers.reset, in_axes=(0, None))
    v_step = jax.vmap(wrappers.step, in_axes=(0, 0, 0, None))
    v_mask = jax.vmap(wrappers.action_mask, in_axes=(0, None))

    def init(key) -> RunnerState:
        k_net, k_env, k_run = jax.random.split(key, 3)
        obs, env_state = v_reset(jax.random.split(k_env, cfg.num_envs), env_params)
        params = net.init(k_net, obs[0, 0])
        agent = env_state.env.traffic.present[:, :n_av]
        return RunnerState(params, tx.init(params), env_state, obs, v_mask(env_state, env_params),
                           agent, k_run, jnp.zeros((), jnp.int32))

    def update(runner: RunnerState, scenario: Scenario):
        def env_step(r: RunnerState, _):
            key, k_act, k_env = jax.random.split(r.key, 3)
            logits, value = net.apply(r.params, r.obs)
            logits = masked_logits(logits, r.mask)
            action = jax.random.categorical(k_act, logits)
            logp = jnp.take_along_axis(jax.nn.log_softmax(logits), action[..., None], -1)[..., 0]
            obs, env_state, reward, done, info = v_step(
                jax.random.split(k_env, cfg.num_envs), r.env_state, action, scenario
            )
            _, final_value = net.apply(r.params, info["final_obs"])
            t = Transition(
                obs=r.obs, mask=r.mask, agent=r.agent, action=action, logp=logp, value=value,
                reward=reward / cfg.reward_scale, done=done.astype(jnp.float32),
                trunc=info["truncated"].astype(jnp.float32), final_value=final_value,
                episode=info["episode"],
            )
            agent = env_state.env.traffic.present[:, :n_av]
            r = r._replace(env_state=env_state, obs=obs, mask=info["action_mask"], agent=agent,
                           key=key)
            return r, t

        runner, traj = jax.lax.scan(env_step, runner, None, length=cfg.num_steps)
        _, last_value = net.apply(runner.params, runner.obs)
        next_values = jnp.concatenate([traj.value[1:], last_value[None]], axis=0)
        adv, targets = gae(traj.reward, traj.value, next_values, traj.done[..., None],
                           traj.final_value, traj.trunc[..., None], cfg.gamma, cfg.gae_lambda)

        def loss_fn(params, batch):
            t, adv, target = batch
            logits, value = net.apply(params, t.obs)
            logits = masked_logits(logits, t.mask)
            logp_all = jax.nn.log_softmax(logits)
            logp = jnp.take_along_axis(logp_all, t.action[..., None], -1)[..., 0]
            w = t.agent.astype(jnp.float32)
            mean = weighted_mean(adv, w)
            std = jnp.sqrt(weighted_mean((adv - mean) ** 2, w) + 1e-8)
            adv_n = (adv - mean) / std
            pg = clipped_policy_loss(logp, t.logp, adv_n, cfg.clip_eps, w)
            vf = huber_value_loss(value, target, cfg.huber_delta, w)
            ent = weighted_mean(entropy(logits, t.mask), w)
            total = pg + cfg.vf_coef * vf - cfg.ent_coef * ent
            approx_kl = weighted_mean((jnp.exp(logp - t.logp) - 1) - (logp - t.logp), w)
            return total, {"policy_loss": pg, "value_loss": vf, "entropy": ent,
                           "approx_kl": approx_kl}

        def epoch(carry, _):
            params, opt_state, key = carry
            key, k_perm = jax.random.split(key)
            perm = jax.random.permutation(k_perm, cfg.num_envs)  # split over environments

            def to_minibatches(x):
                x = jnp.swapaxes(x, 0, 1)[perm]  # [E, T, ...]
                return x.reshape((cfg.num_minibatches, -1) + x.shape[2:])

            data = jax.tree_util.tree_map(
                to_minibatches, (traj._replace(episode={}), adv, targets)
            )

            def minibatch(carry, batch):
                params, opt_state = carry
                (_, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch)
                updates, opt_state = tx.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), stats

            (params, opt_state), stats = jax.lax.scan(minibatch, (params, opt_state), data)
            return (params, opt_state, key), stats

        key, k_epochs = jax.random.split(runner.key)
        (params, opt_state, _), stats = jax.lax.scan(
            epoch, (runner.params, runner.opt_state, k_epochs), None, length=cfg.update_epochs
        )
        runner = runner._replace(params=params, opt_state=opt_state, key=key,
                                 update=runner.update + 1)
        ep = traj.episode
        finished = ep["done"].astype(jnp.float32)
        n_done = jnp.sum(finished)
        metrics = {k: jnp.mean(v) for k, v in stats.items()}
        metrics.update({
            "episodes": n_done,
            "episode_return": jnp.sum(ep["return"] * finished) / jnp.maximum(n_done, 1),
            "episode_avg_speed": jnp.sum(ep["avg_speed"] * finished) / jnp.maximum(n_done, 1),
            "episode_success": jnp.sum(ep["success"] * finished) / jnp.maximum(n_done, 1),
            "episode_length": jnp.sum(ep["length"] * finished) / jnp.maximum(n_done, 1),
            "k": jnp.asarray(scenario.attack_k, jnp.float32),
        })
        return runner, metrics

    return net, tx, jax.jit(init), jax.jit(update)


def policy_fn(net: ActorCritic, greedy: bool = False):
    """act(params, key, obs [.., N, 5], mask [.., 5]) -> actions: a sample from the masked
    logits, or with ``greedy`` the most probable available action (the key is then unused)."""

    def act(params, key, obs, mask):
        logits = masked_logits(net.apply(params, obs)[0], mask)
        if greedy:
            return jnp.argmax(logits, axis=-1)
        return jax.random.categorical(key, logits)

    return act


def numpy_policy(net: ActorCritic, params, greedy: bool = False):
    """A policy(t, obs, info, rng) for :func:`camappo.envs.single.run_episodes` (either backend)."""
    act = jax.jit(policy_fn(net, greedy))

    def policy(t, obs, info, rng):
        key = jax.random.key(int(rng.integers(2**31 - 1)))
        mask = jnp.asarray(info["action_mask"], bool)
        return np.asarray(act(params, key, jnp.asarray(obs), mask), np.int32)

    return policy


__all__ = ["PPOConfig", "ActorCritic", "make_update", "gae", "clipped_policy_loss",
           "huber_value_loss", "masked_logits", "policy_fn", "numpy_policy"]
