"""A learned adversary against a frozen victim policy (the ``learned`` attack).

PA-AD's split (Sun et al. 2022, "Who Is the Strongest Enemy?"): a *director* learned by RL
chooses, per attacked AV and decision, the action the victim should be pushed to; an *actor*
finds the perturbation that does it, by projected gradient ascent of the victim's
log-probability of that action inside the same box K·σ as every other attack
(``attack.adaptive`` with ``attack_kind="learned"``). The director sees what the attacked AV
sees (its clean observation) and is the project's actor-critic, trained with the project's PPO
(``ppo.make_update`` with the rollout below) on the negated team reward: it learns which wrong
action, pushed where, costs the team most. The victim's parameters are fixed; its actions are
sampled from its policy, as in the evaluations. A victim with memory (``obs_stack``) keeps the
stack of what it saw, perturbed frames included, exactly as in the evaluations.

``camappo attack RUN_DIR --target T --k K`` trains one director per victim run, target and K
into ``RUN_DIR/adversary/<target>_k<K>`` (a run directory: config.json, metrics.jsonl,
checkpoints, policy.msgpack; resumable); ``camappo evaluate RUN_DIR --attack learned`` uses it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from camappo.algos.actor_critic import (
    ActorCritic, RolloutConfig, RunnerState, Transition, advance_stack, log_prob, masked_logits,
    stacked, training_scenario, with_advantages,
)
from camappo.envs import wrappers
from camappo.scenario import Scenario
from camappo.sim import attack
from camappo.sim.observation import normalise


def rollout_against(victim_net: ActorCritic, victim_params):
    """``rollout_of`` for ``ppo.make_update``: the director's experience against the frozen
    victim. The director's agents are the attacked AV slots (``Transition.agent``: attacked and
    present); each is rewarded with minus the team's mean reward of the decision (the
    learner's training scenario, so its collision weight). The scenario's ``attack_target``
    and ``attack_k`` say whom it attacks and the box."""

    def rollout_of(cfg: RolloutConfig, net: ActorCritic, env_params: Scenario):
        n_av = env_params.max_avs
        v_reset = jax.vmap(lambda k, p: wrappers.reset(k, p, rows=True), in_axes=(0, None))
        v_step = jax.vmap(lambda k, s, a, p: wrappers.step(k, s, a, p, rows=True),
                          in_axes=(0, 0, 0, None))
        v_mask = jax.vmap(wrappers.action_mask, in_axes=(0, None))

        def agents(env_state):
            return env_state.env.traffic.present[:, :n_av] & env_state.env.attacked

        def reset(key, params, opt_state) -> RunnerState:
            sc = training_scenario(cfg, env_params)
            k_env, k_run = jax.random.split(key)
            rows, env_state = v_reset(jax.random.split(k_env, cfg.num_envs), sc)
            memory = (stacked(normalise(sc, rows), victim_net.obs_stack),
                      jnp.ones((cfg.num_envs,), bool))
            return RunnerState(params, opt_state, env_state, rows, v_mask(env_state, sc),
                               agents(env_state), k_run, jnp.zeros((), jnp.int32), memory)

        def rollout(runner: RunnerState, scenario: Scenario):
            sc = training_scenario(cfg, scenario)

            def victim(mask, stack, fresh):  # the victim's view: its stack ending in o
                def apply(o):
                    logits, value = victim_net.apply(victim_params, advance_stack(stack, o, fresh))
                    return masked_logits(logits, mask), value
                return apply

            learned = sc.replace(attack_kind="learned")

            def push(key, rows, attacked, mask, goal, stack, fresh):  # the evaluations' attack
                return attack.adaptive(learned, key, rows, attacked, sc.attack_k,
                                       victim(mask, stack, fresh), mask, goal=goal)

            def env_step(r: RunnerState, _):
                key, k_goal, k_pgd, k_act, k_env = jax.random.split(r.key, 5)
                clean = normalise(sc, r.obs)  # r.obs: the clean rows in physical units
                logits, value = net.apply(r.params, clean)
                logits = masked_logits(logits, r.mask)
                goal = jax.random.categorical(k_goal, logits)
                stack, fresh = r.memory
                seen = jax.vmap(push)(jax.random.split(k_pgd, cfg.num_envs), r.obs,
                                      r.env_state.env.attacked, r.mask, goal, stack, fresh)
                stack = advance_stack(stack, normalise(sc, seen), fresh)
                v_logits, _ = victim_net.apply(victim_params, stack)
                action = jax.random.categorical(k_act, masked_logits(v_logits, r.mask))
                rows, env_state, _, done, info = v_step(
                    jax.random.split(k_env, cfg.num_envs), r.env_state, action, sc)
                _, final_value = net.apply(r.params, normalise(sc, info["final_obs"]))
                reward = -jnp.broadcast_to(info["mean_reward"][:, None], goal.shape)
                t = Transition(
                    obs=clean, mask=r.mask, agent=r.agent, action=goal,
                    logp=log_prob(logits, goal), value=value, reward=reward / cfg.reward_scale,
                    done=done.astype(jnp.float32), trunc=info["truncated"].astype(jnp.float32),
                    final_value=final_value, episode=info["episode"],
                )
                r = r._replace(env_state=env_state, obs=rows, mask=info["action_mask"],
                               agent=agents(env_state), key=key, memory=(stack, done))
                return r, t

            runner, traj = jax.lax.scan(env_step, runner, None, length=cfg.num_steps)
            return runner, with_advantages(cfg, net, runner.params, traj,
                                           normalise(sc, runner.obs))

        return reset, rollout

    return rollout_of
