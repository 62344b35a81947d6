"""MAPPO (Section 4.1.1), the learner of MAPPO, Ad-MAPPO and CA-MAPPO, in one file.

One actor and one critic shared by all AVs (parameter sharing), each AV acting on its own
observation (decentralised execution; the critic also sees only the AV's observation, the paper's
default, or with ``central_critic`` all AVs' observations). PPO's clipped objective (Eq. 10), the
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
from camappo.recipes import RECIPES
from camappo.scenario import Scenario, ScenarioError, require_ints
from camappo.sim import attack
from camappo.sim.observation import feature_scale, normalise


# ---------------------------------------------------------------------------------------------
# Hyperparameters
# ---------------------------------------------------------------------------------------------
_LATE_FRAC = 0.6  # the default share of training before the late speed phase
_SELECT_FROM, _SELECT_EPISODES = 0.5, 256  # checkpoint selection's defaults (select_every)
# PPOConfig.select_score: how a validation's two success rates (sampled, greedy) make its score
SELECT_SCORES = {"mean": np.mean, "worst": np.min}


@dataclasses.dataclass(frozen=True)
class PPOConfig(RolloutConfig):
    """PPO's hyperparameters (the rollout fields are documented on RolloutConfig)."""

    num_envs: int = 128
    """Environments stepped in parallel (vmapped)."""
    num_steps: int = 64
    """Decisions per environment per rollout (8,192 decisions per update with num_envs)."""
    total_env_steps: int = 3_200_000
    """Training budget in environment decisions: under 10 minutes on one CPU core (MAPPO
    ~520 s pinned to one core, two runs side by side). 4M gave 0.942 against 0.925 success
    (one seed, within the seeds' spread) but 615-740 s (docs/experiments.md, 2026-12-16 night)."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer widths of the actor and of the critic. 64 x 64 trains 1.6x faster on 2
    cores and is as good for MAPPO, but CA-MAPPO loses ~0.06 success with it
    (docs/experiments.md, "Hyperparameters"), so the default stays 128 x 128."""
    obs_norm: bool = True
    """Standardise the networks' input with running statistics (RolloutConfig.obs_norm). On by
    default: relative speeds reach the network divided by 80 m/s, and with standardised inputs
    CA-MAPPO K_target 5 keeps 0.83 / 0.78 / 0.72 success where it kept 0.72 / 0.70 / 0.64 without
    (docs/experiments.md, "Standardised network inputs"). MAACKTR keeps False (K-FAC
    registers dense layers)."""
    value_norm: bool = True
    """The critic learns standardised returns (RolloutConfig.value_norm, Yu et al. 2022's
    ValueNorm). On by default: over three seeds MAPPO's noise-free success rose from 0.930 to
    0.942 sampled and 0.950 greedy, and 0.05-0.07 under attack (docs/experiments.md,
    2026-12-16 evening). MAACKTR keeps False (K-FAC registers dense layers only)."""
    learning_rate: float = 5e-4
    """Adam step size (at the start; see anneal_lr). 1e-3 on ``road-lanes-fast`` (seed 0):
    1.7 m/s faster for 0.02-0.03 less success (results/probes/fast_learner)."""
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
    (-0.01 with ent_anneal_frac 0.6: +0.04-0.06 sampled success under attack, docs/usage.md;
    the default 0 only stops rewarding entropy)."""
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
    """Passes over each rollout. 2 costs the defaults 0.11-0.13 success (docs/experiments.md,
    2026-12-16); on the ``road-lanes`` recipe it keeps the success and drives 1.4 m/s slower in
    about half the time (``road-lanes-fast``, 3 seeds, 2026-12-21)."""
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
    distill_decisions: int = 0
    """Planner distillation before PPO (an option, 0 = off as in the paper): the actor is first
    trained by DAgger on this many decisions labelled with the planner's value of each first
    action (``camappo.algos.distill``, its other settings DistillConfig's defaults), then PPO
    trains on from it for ``total_env_steps``. With 60,000, in twice the training time
    (results/distill): CA-MAPPO K_target 5 0.95 / 0.88 / 0.64 success (ideal / attack-first /
    attack-second, +0.06 / +0.04 / -0.13) at 22.4 m/s, trained against either straight 0.93 /
    0.87 / 0.83 (+0.05 / +0.02 / +0.06) but 0.28 with every AV attacked (-0.16); MAPPO 0.89
    (-0.04) at 24.4 m/s, 0.24 under attack. Off by default: it changes the paper's method and
    helps unevenly. With ``obs_stack`` the student reads its stack of observations."""

    speed_weight_late: float | None = None
    """Eq. 3's weight in the training reward from ``late_frac`` of training on (an option, None
    = one weight throughout as in the paper): the AVs learn to merge at ``speed_weight`` (or
    the scenario's 1), then are asked for speed. The second phase is a second compiled update,
    its compilation inside the run's time. Like ``speed_weight`` a training weight only;
    evaluations score with the scenario's. Measured on ``road-lanes-fast``
    (results/probes/speed_schedule): 1 -> 2 lost 0.05 / 0.11 success (sampled / greedy); 2 -> 1
    over 3 seeds +1.2 m/s for -0.007 / -0.012, along the frontier of speed and success."""
    late_frac: float = _LATE_FRAC
    """Share of the updates after which ``speed_weight_late`` applies (0 < late_frac < 1)."""

    select_every: int = 0
    """Checkpoint selection (an option, 0 = off: the run keeps its last policy, as in the
    paper): from ``select_from`` of the updates on, every ``select_every`` updates and after
    the last one the policy plays ``select_episodes`` validation episodes with sampled and
    again with greedy actions in the scenario it trains in at that moment, and
    ``policy.msgpack`` is the policy of the best validation (score: ``select_score`` of the
    two success rates; a tie keeps the later). The
    validation episodes are the same at every validation, so that policies are compared on
    the same traffic, and their keys come from the training stream, never the evaluation's.
    The last policy is kept beside it (``policy_last.msgpack``); the validations run inside
    the run's time."""
    select_from: float = _SELECT_FROM
    """Share of the updates after which ``select_every``'s validations start (0 <= . < 1)."""
    select_episodes: int = _SELECT_EPISODES
    """Episodes per action choice of each validation of ``select_every``."""
    select_min_speed: float = 0.0
    """Speed floor of checkpoint selection, m/s (0 = none): a validation whose mean speed (of
    its sampled and greedy episodes) is below it ranks after every one that reaches it, so the
    run keeps the most successful of the checkpoints that drive at least this fast, and the
    most successful of all only when none does. Success and speed trade against each other
    late in training (docs/experiments.md); the floor says which speed a user asks for."""
    select_score: str = "mean"
    """How a validation's two success rates (sampled, greedy) make its score: ``mean`` (their
    mean) or ``worst`` (the lower of the two: the kept policy must be safe whichever way its
    actions are chosen; a checkpoint that is safe only when sampled ranks low)."""
    average_from: float | None = None
    """Weight averaging (an option, None = off, as in the paper): from this share of the updates
    on, the run keeps the mean of the parameters after each update (every update's weight
    equal, as stochastic weight averaging does) and writes it as ``policy_average.msgpack``;
    that average is the run's ``policy.msgpack`` unless ``select_every`` chooses one, and the
    last policy is kept as ``policy_last.msgpack``. The input and return statistics of
    ``obs_norm`` / ``value_norm`` are averaged with the weights."""

    def __post_init__(self) -> None:
        super().__post_init__()
        require_ints(self, ("update_epochs", "num_minibatches"))
        if self.speed_weight_late is not None:
            positive(self, ("speed_weight_late",), allow_zero=True)
        if not (isinstance(self.late_frac, (int, float)) and 0.0 < self.late_frac < 1.0):
            raise ScenarioError(f"late_frac={self.late_frac!r} is invalid: allowed 0 < late_frac "
                                "< 1 (a share of training)")
        if self.speed_weight_late is None and self.late_frac != _LATE_FRAC:
            raise ScenarioError(f"late_frac={self.late_frac!r} is invalid without "
                                "speed_weight_late: it says when that weight applies; allowed "
                                "0.6 (the default) or a speed_weight_late")
        require_ints(self, ("distill_decisions", "select_every"), minimum=0)
        require_ints(self, ("select_episodes",))
        if not (isinstance(self.select_from, (int, float)) and 0.0 <= self.select_from < 1.0):
            raise ScenarioError(f"select_from={self.select_from!r} is invalid: allowed 0 <= "
                                "select_from < 1 (a share of training)")
        avg = self.average_from
        if avg is not None and not (isinstance(avg, (int, float)) and not isinstance(avg, bool)
                                    and 0.0 <= avg < 1.0):
            raise ScenarioError(f"average_from={avg!r} is invalid: allowed 0 <= average_from "
                                "< 1 (a share of training) or None (off)")
        floor = self.select_min_speed
        if not (isinstance(floor, (int, float)) and not isinstance(floor, bool)
                and math.isfinite(floor) and floor >= 0.0):
            raise ScenarioError(f"select_min_speed={floor!r} is invalid: allowed a speed in m/s "
                                ">= 0 (0: no floor)")
        if self.select_score not in SELECT_SCORES:
            raise ScenarioError(f"select_score={self.select_score!r} is invalid: allowed "
                                f"{', '.join(SELECT_SCORES)}")
        if not self.select_every and (self.select_from != _SELECT_FROM
                                      or self.select_episodes != _SELECT_EPISODES
                                      or self.select_min_speed or self.select_score != "mean"):
            raise ScenarioError("select_from, select_episodes, select_min_speed and select_score "
                                "are invalid without select_every: they set checkpoint "
                                f"selection; allowed their defaults ({_SELECT_FROM}, "
                                f"{_SELECT_EPISODES}, 0, mean) or a select_every > 0")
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

    def late_phase(self) -> tuple[int, "PPOConfig"] | None:
        """(the first update of the late phase, the configuration it trains with), or None
        without ``speed_weight_late``. The two configurations differ in the speed weight only,
        so that the schedules of the step size and the entropy run on across the switch."""
        if self.speed_weight_late is None:
            return None
        start = min(max(round(self.late_frac * self.num_updates), 1), self.num_updates)
        return start, dataclasses.replace(self, speed_weight=self.speed_weight_late,
                                          speed_weight_late=None, late_frac=_LATE_FRAC)

    def entropy_weight(self, update):
        """The entropy bonus weight at ``update`` (0-based) of ``num_updates``."""
        if self.ent_coef_final is None:
            return jnp.asarray(self.ent_coef, jnp.float32)
        span = max(self.ent_anneal_frac * (self.num_updates - 1), 1.0)
        frac = jnp.minimum(update / span, 1.0)
        return self.ent_coef + frac * (self.ent_coef_final - self.ent_coef)


def recipe_options(name: str, allow_none: bool = False) -> tuple[str, ...]:
    """The FIELD=VALUE overrides of the recipe ``name``; with ``allow_none`` the name "none"
    (the paper's method) has none. An unknown name fails, naming the allowed ones."""
    if allow_none and name == "none":
        return ()
    if name not in RECIPES:
        allowed = ("none",) * allow_none + tuple(RECIPES)
        raise ScenarioError(f"recipe={name!r} is invalid: allowed {', '.join(allowed)}")
    return RECIPES[name]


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
