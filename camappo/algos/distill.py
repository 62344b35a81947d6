"""Planner distillation (DAgger) of the actor before PPO: an option of the PPO family, off by
default (``PPOConfig.distill_decisions``; the paper's learners start from a random network).

The teacher is the model-predictive planner of ``mpc.py`` acting on the true simulator state.
Cloning the first action of its best plan teaches nothing (measured: 0.03 success): among the
many safe plans the chosen one is nearly random. The labels here are the planner's *value of
each first action of each AV*: ``n_plans`` random joint plans whose first decisions are drawn
uniformly over the available actions are scored (``mpc.plan_score``), and AV i's value of
action a is the best score among the plans whose first decision gives AV i action a. The
student's target is the softmax of these values at ``temperature``: a plan that collides scores
``mpc.CRASH_SCORE`` and its first action gets (almost) no probability, the safe ones share it
by their planned reward.

DAgger (Ross et al. 2011): in the first ``teacher_iterations`` the teacher drives (each AV
takes its best-valued action); afterwards the student drives, sampling its own actions, so the
labels come from the states it visits itself. Every iteration labels ``num_envs * num_steps``
decisions, appends them to a buffer of the latest ``buffer`` decisions and trains the actor on
it (cross-entropy to the soft labels, absent AV slots masked out). The critic is left as
initialised: PPO trains it from the first rollout on.

Read top to bottom: config -> labels -> loss -> the loop.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from camappo.algos import mpc
from camappo.algos.actor_critic import advance_stack, masked_logits, stacked, update_obs_stats
from camappo.envs import wrappers
from camappo.scenario import N_ACTIONS, Scenario, ScenarioError, require_ints


@dataclasses.dataclass(frozen=True)
class DistillConfig:
    """DAgger's settings (the number of labelled decisions is ``PPOConfig.distill_decisions``)."""

    decisions: int = 60_000
    """Decisions labelled by the planner in all (all environments together)."""
    num_envs: int = 64
    """Environments stepped in parallel."""
    num_steps: int = 8
    """Decisions per environment per iteration (512 labelled decisions per iteration)."""
    n_plans: int = 32
    """Random joint plans scored per labelled decision (the planner's default is 128; 32 x 6
    labels twice as fast as 64 x 8, whose student was no better per minute of labelling:
    docs/experiments.md, 2026-12-17)."""
    horizon: int = 6
    """Decisions per plan (6 decisions = 1.2 s at 5 Hz)."""
    temperature: float = 1.0
    """Softmax temperature over the first-action values, in units of the team reward summed
    over a plan (0.2 distilled worse: sharper labels pick among safe actions by noise)."""
    teacher_iterations: int = 2
    """Iterations at the start in which the teacher drives (behaviour cloning); the student
    drives afterwards (DAgger)."""
    buffer: int = 60_000
    """Decisions kept for training (the latest)."""
    epochs: int = 4
    """Passes over the buffer per iteration."""
    minibatch: int = 2048
    """Decisions per gradient step."""
    learning_rate: float = 1e-3
    """Adam step size."""

    def __post_init__(self) -> None:
        require_ints(self, ("decisions", "num_envs", "num_steps", "n_plans", "horizon",
                            "buffer", "epochs", "minibatch"))
        require_ints(self, ("teacher_iterations",), minimum=0)
        for name in ("temperature", "learning_rate"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ScenarioError(f"{name}={value!r} is invalid: must be a finite number > 0")

    @property
    def iterations(self) -> int:
        return max(1, -(-self.decisions // (self.num_envs * self.num_steps)))


# ---------------------------------------------------------------------------------------------
# Labels
# ---------------------------------------------------------------------------------------------
def first_action_values(key, state, mask, cfg: DistillConfig, params: Scenario):
    """[A, 5]: each AV's best plan score per first action from ``state`` (merge.EnvState),
    -inf for actions no sampled plan starts with (or unavailable ones, ``mask`` [A, 5])."""
    k_plans, k_first = jax.random.split(key)
    teacher = mpc.MPCConfig(n_plans=cfg.n_plans, horizon=cfg.horizon)
    plans = mpc.random_plans(k_plans, teacher, mask)
    first = jax.random.categorical(k_first, jnp.where(mask, 0.0, -jnp.inf),
                                   shape=(cfg.n_plans, mask.shape[0]))
    plans = plans.at[:, 0].set(first)
    scores = jax.vmap(mpc.plan_score, in_axes=(None, 0, None, None))(state, plans, params, 1.0)
    starts = first[..., None] == jnp.arange(N_ACTIONS)  # [P, A, 5]
    return jnp.max(jnp.where(starts, scores[:, None, None], -jnp.inf), axis=0)


def soft_labels(values, mask, temperature: float):
    """[A, 5] target distribution: softmax(values / temperature) over the available actions
    that some plan started with (all available actions if none did)."""
    known = mask & jnp.isfinite(values)
    known = jnp.where(jnp.any(known, -1, keepdims=True), known, mask)
    scaled = jnp.where(jnp.isfinite(values), values / temperature, 0.0)
    return jax.nn.softmax(jnp.where(known, scaled, -jnp.inf), axis=-1)


def cross_entropy(logits, target, weight):
    """Mean over present AVs (``weight``) of -sum_a target(a) log pi(a) (masked logits)."""
    logp = jax.nn.log_softmax(logits)
    ce = -jnp.sum(jnp.where(target > 0, target * logp, 0.0), axis=-1)
    return jnp.sum(ce * weight) / jnp.maximum(jnp.sum(weight), 1.0)


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------
def make_collect(cfg: DistillConfig, net, scenario: Scenario):
    """collect(params, env_state, obs, key, teacher_drives) -> (env_state, obs, batch), jitted:
    ``num_steps`` labelled decisions of ``num_envs`` auto-resetting environments; batch =
    (obs, mask, present, labels, episode done, episode success), each [T, E, ...]. ``obs`` is
    the student's input: with memory (``net.obs_stack`` S > 1) its last ``net.window``
    observations (``stacked`` at the start, fresh in every new episode), stored as such; the
    labels are the teacher's for the current true state either way."""
    n_av = scenario.max_avs
    v_values = jax.vmap(first_action_values, in_axes=(0, 0, 0, None, None))
    v_step = jax.vmap(wrappers.step, in_axes=(0, 0, 0, None))
    v_mask = jax.vmap(wrappers.action_mask, in_axes=(0, None))

    def collect(params, env_state, obs, key, teacher_drives):
        def body(carry, _):
            env_state, obs, key = carry
            key, k_val, k_act, k_step = jax.random.split(key, 4)
            mask = v_mask(env_state, scenario)
            values = v_values(jax.random.split(k_val, cfg.num_envs), env_state.env, mask, cfg,
                              scenario)
            labels = soft_labels(values, mask, cfg.temperature)
            logits = masked_logits(net.apply(params, obs)[0], mask)
            # values are -inf on unavailable actions: the teacher's argmax is an available one
            action = jnp.where(teacher_drives, jnp.argmax(values, -1),
                               jax.random.categorical(k_act, logits))
            present = env_state.env.traffic.present[:, :n_av]
            nxt, env_state, _, done, info = v_step(jax.random.split(k_step, cfg.num_envs),
                                                   env_state, action, scenario)
            ep = info["episode"]
            return ((env_state, advance_stack(obs, nxt, done), key),
                    (obs, mask, present, labels, ep["done"], ep["success"]))

        (env_state, obs, _), batch = jax.lax.scan(body, (env_state, obs, key), None,
                                                  length=cfg.num_steps)
        return env_state, obs, batch

    return jax.jit(collect)


def pretrain(cfg: DistillConfig, net, params, scenario: Scenario, key, progress: bool = True):
    """The actor of ``params`` (an ActorCritic's) trained by DAgger from the planner in
    ``scenario`` (its attack, if any, is ignored: teacher and student see the clean state);
    returns (params, per-iteration records: loss and the student's episode success)."""
    scenario = scenario.replace(attack_k=0.0)
    collect = make_collect(cfg, net, scenario)
    tx = optax.adam(cfg.learning_rate)
    opt_state = tx.init(params)

    @jax.jit
    def step(params, opt_state, obs, mask, present, labels):
        def loss(p):
            logits = masked_logits(net.apply(p, obs)[0], mask)
            return cross_entropy(logits, labels, present.astype(jnp.float32))

        value, grads = jax.value_and_grad(loss)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, value

    key, k_env, k_perm = jax.random.split(key, 3)
    obs, env_state = jax.vmap(wrappers.reset, in_axes=(0, None))(
        jax.random.split(k_env, cfg.num_envs), scenario)
    obs = stacked(obs, net.window)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(k_perm)).astype(np.uint32))
    buffer, records = None, []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.iterations * cfg.num_envs * cfg.num_steps, unit="label",
                   unit_scale=True, desc="planner distillation")
    for it in range(cfg.iterations):
        key, k_collect = jax.random.split(key)
        env_state, obs, (o, m, pr, lab, done, success) = collect(
            params, env_state, obs, k_collect, it < cfg.teacher_iterations)
        if it == 0 and net.obs_norm:  # input statistics of the first states, then fixed
            params = update_obs_stats(params, o, pr, net)
        new = [np.asarray(x).reshape((-1,) + x.shape[2:]) for x in (o, m, pr, lab)]
        buffer = new if buffer is None else [np.concatenate([b, n])[-cfg.buffer:]
                                             for b, n in zip(buffer, new)]
        n = len(buffer[0])
        size = min(cfg.minibatch, n)
        for _ in range(cfg.epochs):
            perm = rng.permutation(n)
            for s in range(0, n - size + 1, size):
                idx = perm[s:s + size]
                params, opt_state, loss = step(params, opt_state, *(b[idx] for b in buffer))
        done, success = np.asarray(done), np.asarray(success)
        records.append({"iteration": it + 1, "loss": float(loss), "episodes": int(done.sum()),
                        "episode_success": float(success[done].mean()) if done.any() else None})
        if bar is not None:
            bar.update(cfg.num_envs * cfg.num_steps)
            bar.set_postfix(loss=f"{float(loss):.3f}")
    if bar is not None:
        bar.close()
    return params, records


__all__ = ["DistillConfig", "first_action_values", "soft_labels", "cross_entropy",
           "make_collect", "pretrain"]
