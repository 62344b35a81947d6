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

ATLA-style hardening (Zhang et al. 2021, "Robust Reinforcement Learning on State Observations
with Learned Optimal Adversary"; ``make_atla_update``, ``camappo train --algo atla --victim
RUN_DIR``): a trained policy goes on learning while a director learns against it. Each update
is one PPO update of a director (fresh at the round's start) against the current policy,
then one PPO update of the policy on experience in which the attacked AVs see the
director's perturbations (``rollout_under``). The policy keeps its network (memory included);
the hardened run is a run directory like any other, to be attacked afresh (``camappo
attack``) to measure it. Mixed hardening (an option beyond ATLA; ``--population``,
``--population-share``, ``--gaussian-share``): each episode of the policy's rollout is
attacked by the learning director, by one of a population of frozen directors (the
adversaries trained against earlier rounds, so that a round does not forget them), or by the
paper's Gaussian noise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from camappo.algos import ppo
from camappo.algos.actor_critic import (
    ActorCritic, Decision, RolloutConfig, RunnerState, advance_stack, collect, make_network,
    masked_logits, stacked, training_scenario,
)
from camappo.envs import merge, wrappers
from camappo.scenario import Scenario
from camappo.sim import attack
from camappo.sim.observation import normalise, perceive


def row_envs():
    """(reset, step, action_mask), vmapped over environments, of the auto-resetting
    environments that observe the clean physical rows (the attack is applied by the caller)."""
    return (jax.vmap(lambda k, p: wrappers.reset(k, p, rows=True), in_axes=(0, None)),
            jax.vmap(lambda k, s, a, p: wrappers.step(k, s, a, p, rows=True),
                     in_axes=(0, 0, 0, None)),
            jax.vmap(wrappers.action_mask, in_axes=(0, None)))


def victim_view(sc: Scenario, rows, ids=None):
    """The victim's input [.., A, N, F] of physical rows [.., A, N, 5]: normalised, and
    perceived through ``sc``'s V2V options (``observation.perceive``) when ``ids`` [.., A, N]
    are given (a victim trained with ``v2v_check`` or evaluated with ``v2v_repair``)."""
    if ids is None:
        return normalise(sc, rows)
    one = lambda r, i: normalise(sc, perceive(sc, r, i))  # noqa: E731
    for _ in range(rows.ndim - 3):
        one = jax.vmap(one)
    return one(rows, ids)


def pushed_stack(sc: Scenario, key, victim_net: ActorCritic, victim_params, rows, attacked,
                 mask, goal, stack, fresh, ids=None):
    """The victim's inputs [E, A, S * N, F] after this decision's observation under the learned
    attack (the evaluations' ``attack.adaptive``): the director's ``goal`` actions [E, A] pushed
    by PGD on the clean physical ``rows`` [E, A, N, 5] of the ``attacked`` AVs, against the
    victim's view of its previous ``stack`` extended by the perturbed frame (a fresh stack
    where ``fresh`` [E]); ``ids`` [E, A, N]: the rows' vehicles, for a cross-checked victim
    (``victim_view``)."""
    learned = sc.replace(attack_kind="learned")

    def push(key, rows, attacked, mask, goal, stack, fresh, ids):  # one environment
        def victim(o):  # the victim's view: its stack ending in o
            logits, value = victim_net.apply(victim_params, advance_stack(stack, o, fresh))
            return masked_logits(logits, mask), value

        view = lambda r: victim_view(sc, r, ids)  # noqa: E731
        return attack.adaptive(learned, key, rows, attacked, sc.attack_k, victim, mask,
                               goal=goal, view=view)

    seen = jax.vmap(push, in_axes=(0,) * 7 + (None if ids is None else 0,))(
        jax.random.split(key, rows.shape[0]), rows, attacked, mask, goal, stack, fresh, ids)
    return advance_stack(stack, victim_view(sc, seen, ids), fresh)


def rollout_against(victim_net: ActorCritic, victim_params, greedy: bool = False,
                    v2v: dict | None = None):
    """``rollout_of`` for ``ppo.make_update``: the director's experience against the frozen
    victim. The director's agents are the attacked AV slots (``Transition.agent``: attacked and
    present); each is rewarded with minus the team's mean reward of the decision (the
    learner's training scenario, so its collision weight). The scenario's ``attack_target``
    and ``attack_k`` say whom it attacks and the box. The victim's parameters travel in
    ``RunnerState.memory`` (with its stack and fresh flags), ``victim_params`` from the reset
    on: hardening (``make_atla_update``) replaces them before each update. ``greedy``: the
    victim takes its most likely action instead of sampling one (the adversary of a victim
    evaluated greedily: one trained against sampling meets another policy there). ``v2v``: the
    victim's V2V options (``v2v_check``, ``v2v_repair``: what it reads; the director reads
    the paper's five columns of the clean rows)."""
    v2v = {k: v for k, v in (v2v or {}).items() if v}

    def rollout_of(cfg: RolloutConfig, net: ActorCritic, env_params: Scenario):
        n_av = env_params.max_avs
        v_reset, v_step, v_mask = row_envs()
        ids_of = jax.vmap(merge.row_ids, in_axes=(0, None))

        def ids(sc, env_state):
            return ids_of(env_state.env, sc) if v2v else None

        def agents(env_state):
            return env_state.env.traffic.present[:, :n_av] & env_state.env.attacked

        def reset(key, params, opt_state) -> RunnerState:
            sc = training_scenario(cfg, env_params)
            k_env, k_run = jax.random.split(key)
            rows, env_state = v_reset(jax.random.split(k_env, cfg.num_envs), sc)
            memory = (victim_params,
                      stacked(victim_view(sc.replace(**v2v), rows, ids(sc, env_state)),
                              victim_net.window),
                      jnp.ones((cfg.num_envs,), bool))
            return RunnerState(params, opt_state, env_state, rows, v_mask(env_state, sc),
                               agents(env_state), k_run, jnp.zeros((), jnp.int32), memory)

        def rollout(runner: RunnerState, scenario: Scenario):
            sc = training_scenario(cfg, scenario)

            def decide(r: RunnerState):
                key, k_goal, k_pgd, k_act, k_env = jax.random.split(r.key, 5)
                clean = normalise(sc, r.obs)  # r.obs: the clean rows in physical units
                logits, value = net.apply(r.params, clean)
                logits = masked_logits(logits, r.mask)
                goal = jax.random.categorical(k_goal, logits)
                victim_params, stack, fresh = r.memory
                stack = pushed_stack(sc.replace(**v2v), k_pgd, victim_net, victim_params, r.obs,
                                     r.env_state.env.attacked, r.mask, goal, stack, fresh,
                                     ids(sc, r.env_state))
                v_logits, _ = victim_net.apply(victim_params, stack)
                v_logits = masked_logits(v_logits, r.mask)
                action = (jnp.argmax(v_logits, -1) if greedy
                          else jax.random.categorical(k_act, v_logits))
                return Decision(clean, logits, value, goal, action, k_env, stack), \
                    r._replace(key=key)

            def advance(r: RunnerState, d, rows, env_state, done, info):
                return r._replace(env_state=env_state, obs=rows, mask=info["action_mask"],
                                  agent=agents(env_state), memory=(r.memory[0], d.extra, done))

            return collect(cfg, net, runner, sc, v_step, decide, advance,
                           lambda r, d, info: normalise(sc, info["final_obs"]),
                           lambda r: normalise(sc, r.obs),
                           # minus the team's reward, for each attacked AV
                           lambda reward, info, d: -jnp.broadcast_to(
                               info["mean_reward"][:, None], d.action.shape))

        return reset, rollout

    return rollout_of


def attackers(key, n_envs: int, population_size: int, population_share, gaussian_share):
    """[E] int: who attacks each new episode under the mixed hardening: 0 the director that
    learns beside the policy, 1..P one of the P frozen directors of the population (uniformly),
    P + 1 the paper's Gaussian noise (Eq. 13); with probability ``gaussian_share`` Gaussian
    noise, ``population_share`` a frozen director, the rest the learning director."""
    k_kind, k_member = jax.random.split(key)
    u = jax.random.uniform(k_kind, (n_envs,))
    member = 1 + jax.random.randint(k_member, (n_envs,), 0, max(population_size, 1))
    return jnp.where(u < gaussian_share, population_size + 1,
                     jnp.where(u < gaussian_share + population_share, member, 0))


def goals(key, director_net: ActorCritic, params, population, who, clean, mask):
    """[E, A] the action each environment's director wants of each AV: sampled from the
    learning director (``params``) where ``who`` [E] is 0, from frozen director ``who`` of the
    stacked ``population`` (or None) where it is 1..P (the Gaussian episodes' goals are unused);
    ``clean`` [E, A, N, 5] normalised, ``mask`` [E, A, 5] the possible actions."""
    logits = masked_logits(director_net.apply(params, clean)[0], mask)
    if population is not None:  # every frozen director's choice, then each environment's own
        n_pop = jax.tree_util.tree_leaves(population)[0].shape[0]
        frozen = jax.vmap(lambda p: director_net.apply(p, clean)[0])(population)
        mine = frozen[jnp.clip(who - 1, 0, n_pop - 1), jnp.arange(clean.shape[0])]
        logits = jnp.where(((who >= 1) & (who <= n_pop))[:, None, None],
                           masked_logits(mine, mask), logits)
    return jax.random.categorical(key, logits)


def rollout_under(director_net: ActorCritic, director_init, population=None,
                  population_share: float = 0.0, gaussian_share: float = 0.0):
    """``rollout_of`` for ``ppo.make_update``: the AVs' experience while the attacked AVs see
    the learned attack of a director whose runner (``RunnerState`` of its own PPO) travels in
    ``RunnerState.memory`` with the clean physical rows, the fresh flags and each
    environment's attacker (``attackers``); ``director_init`` (key -> that runner) makes it at
    the reset. ``RunnerState.obs`` is the policy's input of the last decision (its stack); the
    director samples a goal per attacked AV from the clean observation and PGD pushes the
    current policy to it, exactly as in the evaluations. The value after the rollout
    bootstraps on the clean next observation.

    ``population``: the parameters of P frozen directors stacked on a leading axis (or None):
    an episode is attacked by one of them with probability ``population_share`` (so the policy
    keeps resisting the adversaries of earlier rounds), by the paper's Gaussian noise at the
    same K with probability ``gaussian_share`` (on the same attacked AVs), by the learning
    director otherwise."""
    n_pop = 0 if population is None else jax.tree_util.tree_leaves(population)[0].shape[0]
    if population_share and not n_pop:
        raise ValueError("population_share > 0 needs a population")
    mixed = bool(n_pop or gaussian_share)  # off: plain ATLA, its keys and cost as they were

    def rollout_of(cfg: RolloutConfig, net: ActorCritic, env_params: Scenario):
        n_av = env_params.max_avs
        v_reset, v_step, v_mask = row_envs()

        def draw(key):  # the mix's keys are folded off the others, so plain ATLA's stay
            if not mixed:
                return jnp.zeros((cfg.num_envs,), jnp.int32)
            return attackers(jax.random.fold_in(key, 1), cfg.num_envs, n_pop, population_share,
                             gaussian_share)

        def reset(key, params, opt_state) -> RunnerState:
            sc = training_scenario(cfg, env_params)
            k_env, k_dir, k_run = jax.random.split(key, 3)
            rows, env_state = v_reset(jax.random.split(k_env, cfg.num_envs), sc)
            memory = (director_init(k_dir), rows, jnp.ones((cfg.num_envs,), bool), draw(k_run))
            return RunnerState(params, opt_state, env_state,
                               stacked(normalise(sc, rows), net.window),
                               v_mask(env_state, sc), env_state.env.traffic.present[:, :n_av],
                               k_run, jnp.zeros((), jnp.int32), memory)

        def noisy_stack(sc, key, rows, attacked, stack, fresh):
            def one(key, rows, attacked):
                return attack.apply(rows, attack.noise(sc, key, rows, attacked, sc.attack_k))

            seen = jax.vmap(one)(jax.random.split(key, rows.shape[0]), rows, attacked)
            return advance_stack(stack, normalise(sc, seen), fresh)

        def rollout(runner: RunnerState, scenario: Scenario):
            sc = training_scenario(cfg, scenario)

            def decide(r: RunnerState):
                key, k_goal, k_pgd, k_act, k_env = jax.random.split(r.key, 5)
                director, rows, fresh, who = r.memory
                goal = goals(k_goal, director_net, director.params, population, who,
                             normalise(sc, rows), r.mask)
                attacked = r.env_state.env.attacked
                obs = pushed_stack(sc, k_pgd, net, r.params, rows, attacked, r.mask, goal,
                                   r.obs, fresh)
                if gaussian_share:
                    noisy = noisy_stack(sc, jax.random.fold_in(k_pgd, 1), rows, attacked,
                                        r.obs, fresh)  # PGD ran there too: per-environment
                    obs = jnp.where((who == n_pop + 1)[:, None, None, None], noisy, obs)
                logits, value = net.apply(r.params, obs)
                logits = masked_logits(logits, r.mask)
                action = jax.random.categorical(k_act, logits)
                return Decision(obs, logits, value, action, action, k_env), r._replace(key=key)

            def advance(r: RunnerState, d, rows, env_state, done, info):
                director, _, _, who = r.memory
                who = jnp.where(done, draw(d.env_key), who)  # a new episode, a new attacker
                return r._replace(env_state=env_state, obs=d.obs, mask=info["action_mask"],
                                  agent=env_state.env.traffic.present[:, :n_av],
                                  memory=(director, rows, done, who))

            def last_input(r: RunnerState):
                _, rows, fresh, _ = r.memory
                return advance_stack(r.obs, normalise(sc, rows), fresh)

            return collect(cfg, net, runner, sc, v_step, decide, advance,
                           lambda r, d, info: advance_stack(
                               d.obs, normalise(sc, info["final_obs"]), False),
                           last_input)

        return reset, rollout

    return rollout_of


def director_config(cfg: ppo.PPOConfig) -> ppo.PPOConfig:
    """The director's PPO settings while it hardens a policy of settings ``cfg``: the defaults
    of ``camappo attack`` (a memoryless 128 x 128 actor-critic), with the policy's rollout
    size and as many updates (its learning-rate and entropy schedules span the hardening)."""
    return ppo.PPOConfig(num_envs=cfg.num_envs, num_steps=cfg.num_steps,
                         num_minibatches=cfg.num_minibatches,
                         total_env_steps=cfg.num_updates * cfg.steps_per_update)


def make_atla_update(cfg: ppo.PPOConfig, env_params: Scenario, start_params, population=None,
                     population_share: float = 0.0, gaussian_share: float = 0.0):
    """``ppo.make_update``'s (network, optimizer, init, update) for hardening the policy
    ``start_params`` (a network of ``cfg``): each update is one director update against the
    current policy, then one update of the policy under the director's attack. The director
    starts fresh. ``population``, ``population_share``, ``gaussian_share``: the mixed hardening
    of ``rollout_under`` (frozen directors of ``director_config``'s network).
    ``env_params``: the training scenario (its attack target and K set the director's box and
    whom it attacks). The director's runner lives in the policy runner's memory, so the
    checkpoints of the run hold both and resume both."""
    dcfg = director_config(cfg)
    victim_net = make_network(cfg, env_params)
    director_net = make_network(dcfg, env_params)
    _, _, d_init, d_update = ppo.make_update(dcfg, env_params,
                                                 rollout_against(victim_net, start_params))

    net, tx, v_init, v_update = ppo.make_update(cfg, env_params,
                                                rollout_under(director_net, d_init, population,
                                                              population_share, gaussian_share))

    def init(key):
        runner = v_init(key)  # fresh network: replaced by the policy being hardened
        return runner._replace(params=start_params, opt_state=tx.init(start_params))

    def update(runner: RunnerState, scenario: Scenario):
        director, *rest = runner.memory
        director = director._replace(memory=(runner.params,) + director.memory[1:])
        director, d_metrics = d_update(director, scenario)
        runner, metrics = v_update(runner._replace(memory=(director, *rest)), scenario)
        metrics.update({f"adversary_{name}": d_metrics[name]
                        for name in ("episode_return", "episode_success")})
        return runner, metrics

    return net, tx, jax.jit(init), jax.jit(update)
