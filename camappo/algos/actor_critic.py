"""What every learner here shares: the networks, the rollout, GAE and the episode metrics.

MAPPO (``ppo.py``) and MAACKTR (``acktr.py``) differ only in how they turn a rollout into a
parameter update; the actor-critic they train, the way they collect experience from the vmapped
auto-resetting fast environment and the advantages they compute are defined once, here.

- ``ActorCritic``: one actor and one critic shared by all AVs (parameter sharing), each AV acting
  on its own observation [N, 5] (decentralised execution; the critic reads the same input).
- ``make_rollout``: ``num_steps`` decisions of ``num_envs`` environments under ``lax.scan``, with
  action masks on the logits, rewards scaled for learning only, the bootstrap value of the final
  observation at truncations (time limits) but not at collisions, and GAE (Eq. 12).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from camappo.envs import wrappers
from camappo.scenario import N_ACTIONS, Scenario, ScenarioError, require_ints


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Fields every learner has (its own dataclass inherits them, with its own defaults)."""

    num_envs: int = 64
    """Environments stepped in parallel (vmapped)."""
    num_steps: int = 128
    """Decisions per environment per rollout (the rollout is num_envs * num_steps decisions)."""
    total_env_steps: int = 2_000_000
    """Training budget in environment decisions (all environments together)."""
    gamma: float = 0.99
    """Discount factor per decision (5 a second: a horizon of ~20 s)."""
    gae_lambda: float = 0.95
    """GAE lambda (Eq. 12); 1 gives Monte-Carlo / n-step returns."""
    reward_scale: float = 20.0
    """Rewards are divided by this for learning only (MARL_CAVs); reports stay unscaled."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer widths of the actor and of the critic."""
    obs_norm: bool = False
    """Standardise the networks' input feature by feature with the running mean and variance of
    the present AVs' observations seen in training (updated after each update from its rollout,
    stored with the parameters, no gradient). The environment's observation is unchanged."""
    collision_weight: float | None = 1000.0
    """Weight of the collision term (Eq. 2) in the reward the learner trains on; None keeps the
    scenario's ``w_collision`` (200, MARL_CAVs'). A decision of this project (the paper gives no
    weights): with 200 a collision costs about as much as 30 decisions of tailgating under the
    headway term, and the learned AVs ran into slower leaders (docs/experiments.md).
    Evaluations always score with the scenario's weights, so reported rewards stay comparable."""
    merge_weight: float | None = None
    """Weight of the merging cost (Eq. 5) in the reward the learner trains on; None keeps the
    scenario's ``w_merge`` (4, MARL_CAVs'). A method option: a dearer merge makes ramp AVs merge
    instead of driving into the end of the merge lane; evaluations score with the scenario's."""
    headway_weight: float | None = None
    """Weight of the headway cost (Eq. 4) in the reward the learner trains on; None keeps the
    scenario's ``w_headway`` (4, MARL_CAVs'). A method option aimed at the crashes the best
    policies keep (an AV running into the vehicle ahead in its lane); evaluations score with the
    scenario's."""
    value_norm: bool = False
    """The critic predicts standardised returns: its output is scaled back with the running
    mean and variance of the value targets (updated from each rollout before the epochs, stored
    with the parameters, no gradient), and its loss is computed on the standardised scale (Yu et
    al. 2022's ValueNorm)."""
    obs_stack: int = 1
    """Observations the networks read per AV: its last ``obs_stack`` observations, newest last,
    stacked along the rows ([A, obs_stack * N, 5]); the older frames of a fresh episode repeat
    its first observation. 1 is the paper's memoryless policy; more lets the policy average the
    noise that an attack draws afresh at every decision (a method option, off by default)."""
    lane_features: bool = False
    """Besides each observation's rows, the networks read per lane (the ego's and its two
    neighbours) the observed vehicle nearest ahead and the one nearest behind: whether there is
    one, the gap and the closing speed, and the closing speed over the gap (``lane_neighbours``,
    24 inputs a frame, not standardised by ``obs_norm``). The same information as the rows,
    which come nearest first whatever their lane, so the network need not learn which row is
    the leader. Computed from the observation the policy receives (attacked or not); a method
    option, off by default."""
    lane_by_road: bool = False
    """With ``lane_features``: a row's lane is the road's lane whose centre line passes nearest
    to the row's absolute position (the ego row's absolute x, y plus the row's offsets, on the
    scenario's road), and its lane offset that lane's index minus the ego's, instead of its
    relative y over the lane width, rounded. On the ramp's curve (x 220-320 m, 6.5 m down)
    relative y reads a ramp vehicle 40 m ahead as one lane over, and noise on y moves rows
    between lanes (docs/experiments.md). A method option, off by default."""

    def __post_init__(self) -> None:
        require_ints(self, ("num_envs", "num_steps", "total_env_steps", "obs_stack"))
        for name in ("gamma", "gae_lambda"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ScenarioError(f"{name}={value!r} is invalid: must be in [0, 1]")
        positive(self, ("reward_scale",))
        for name in ("obs_norm", "value_norm", "lane_features", "lane_by_road"):
            if not isinstance(getattr(self, name), bool):
                raise ScenarioError(f"{name}={getattr(self, name)!r} is invalid: must be True or "
                                    "False")
        if self.lane_by_road and not self.lane_features:
            raise ScenarioError("lane_by_road=True is invalid without lane_features=True: it "
                                "sets how their lanes are found")
        for name in ("collision_weight", "merge_weight", "headway_weight"):
            if getattr(self, name) is not None:
                positive(self, (name,), allow_zero=True)
        if not self.hidden or any(not isinstance(h, int) or h < 1 for h in self.hidden):
            raise ScenarioError(f"hidden={self.hidden!r} is invalid: positive integer widths")

    @property
    def window(self) -> int:
        """Observations each policy keeps: the oldest it reads is ``window`` - 1 decisions old."""
        return self.obs_stack

    @property
    def steps_per_update(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def num_updates(self) -> int:
        return max(1, self.total_env_steps // self.steps_per_update)


def positive(cfg, names, allow_zero: bool = False) -> None:
    """Validate finite numbers > 0 (>= 0 with ``allow_zero``), naming the field."""
    for name in names:
        value = getattr(cfg, name)
        ok = isinstance(value, (int, float)) and math.isfinite(value)
        ok = ok and (value >= 0 if allow_zero else value > 0)
        if not ok:
            bound = ">= 0" if allow_zero else "> 0"
            raise ScenarioError(f"{name}={value!r} is invalid: must be a finite number {bound}")


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------
class MLP(nn.Module):
    hidden: tuple[int, ...]
    out: int
    out_scale: float

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.tanh(nn.Dense(width, kernel_init=nn.initializers.orthogonal(math.sqrt(2)))(x))
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


OBS_COUNT0 = 1e-4  # prior count of the running statistics (mean 0, variance 1), as gymnasium's
OBS_NORM_CLIP = 10.0  # standardised inputs are clipped to +-10 (CleanRL / gymnasium's wrappers)


class ActorCritic(nn.Module):
    """Actor logits [.., A, 5] and critic values [.., A] from the AVs' observations [.., A, N, 5]
    (with ``obs_stack`` S > 1 the policy's memory of its last S observations, [.., A, S * N, 5]:
    ``advance_stack``). Both networks read each AV's own rows (the paper's decentralised critic);
    ``lane_features`` adds each frame's ``lane_neighbours`` to both inputs.
    """

    hidden: tuple[int, ...]
    obs_norm: bool = False
    value_norm: bool = False
    obs_stack: int = 1
    lane_features: bool = False
    lane_by_road: bool = False
    obs_range: tuple[float, ...] = Scenario.obs_range
    """The scenario's normalisation (x, y, vx, vy) and lane width, for ``lane_features``."""
    lane_width: float = Scenario.lane_width
    road: tuple[float, ...] = ()
    """The scenario's road shape for ``lane_by_road`` (``road_shape``); () the default's."""

    @property
    def window(self) -> int:
        return self.obs_stack

    def inputs(self, obs):
        """[.., A, S * N * 5] the policy input [.., A, S * N, 5] flattened: what ``obs_norm``
        standardises."""
        return obs.reshape(obs.shape[:-2] + (-1,))

    def lanes(self, obs):
        """[.., A, S * 24] the ``lane_neighbours`` of each of the S frames (``lane_features``),
        oldest first. They join the input after the standardisation: they are scaled already,
        and a rare one (a closing rate that is 0 in most states) standardised by its tiny
        variance would turn noise in the rows into inputs of many standard deviations."""
        frames = obs.reshape(obs.shape[:-2] + (self.obs_stack, -1, obs.shape[-1]))
        lanes = lane_neighbours(frames, self.obs_range, self.lane_width,
                                self.lane_by_road, self.road)  # [.., A, S, 24]
        return lanes.reshape(lanes.shape[:-2] + (-1,))

    @property
    def reads_lanes(self) -> bool:
        """Whether the networks' input includes ``lanes``."""
        return self.lane_features

    @nn.compact
    def __call__(self, obs, lanes=None):
        """``lanes``: ``self.lanes(obs)`` when the caller has them already (PPO's epochs read
        each rollout's many times and compute them once); None computes them here."""
        if lanes is None and self.reads_lanes:
            lanes = self.lanes(obs)
        own = self.inputs(obs)
        if self.obs_norm:
            # Running statistics live with the parameters (so checkpoints and evaluation carry
            # them) but get no gradient: update_obs_stats sets them between updates.
            dim = own.shape[-1]
            mean = self.param("obs_mean", nn.initializers.zeros, (dim,))
            var = self.param("obs_var", nn.initializers.ones, (dim,))
            self.param("obs_count", nn.initializers.constant(OBS_COUNT0), ())
            own = (own - jax.lax.stop_gradient(mean)) / jnp.sqrt(jax.lax.stop_gradient(var) + 1e-8)
            own = jnp.clip(own, -OBS_NORM_CLIP, OBS_NORM_CLIP)
        if self.lane_features:
            own = jnp.concatenate([own, lanes], axis=-1)
        logits = MLP(self.hidden, N_ACTIONS, 0.01, name="actor")(own)
        value = MLP(self.hidden, 1, 1.0, name="critic")(own)[..., 0]
        if self.value_norm:  # the head predicts standardised returns; scale them back
            mean = self.param("ret_mean", nn.initializers.zeros, ())
            var = self.param("ret_var", nn.initializers.ones, ())
            self.param("ret_count", nn.initializers.constant(OBS_COUNT0), ())
            value = value * jnp.sqrt(jax.lax.stop_gradient(var) + 1e-8) + \
                jax.lax.stop_gradient(mean)
        return logits, value


def make_network(cfg: RolloutConfig, scenario: Scenario | None = None) -> ActorCritic:
    """The actor-critic of ``cfg`` for observations of ``scenario`` (its normalisation and lane
    width matter with ``lane_features`` only; None: the default scenario's)."""
    sc = Scenario() if scenario is None else scenario
    return ActorCritic(tuple(cfg.hidden), bool(cfg.obs_norm), bool(cfg.value_norm),
                       int(cfg.obs_stack), bool(cfg.lane_features), bool(cfg.lane_by_road),
                       tuple(float(v) for v in sc.obs_range), float(sc.lane_width),
                       road_shape(sc))


LANE_OFFSETS = (-1, 0, 1)  # the lanes of lane_neighbours, relative to the ego's
MAX_INV_TTC = 2.0  # 1/s: closing speed over gap is capped (a time to collision under 0.5 s)


ROAD_FIELDS = ("main_lane_y", "ramp_y", "ramp_straight_length", "sine_length", "sine_amplitude")


def road_shape(sc: Scenario) -> tuple[float, ...]:
    """The Scenario fields that place the lanes' centre lines, flattened (a network field)."""
    y0, y1 = sc.main_lane_y
    return (float(y0), float(y1)) + tuple(float(getattr(sc, f)) for f in ROAD_FIELDS[1:])


def road_lane(x, y, shape: tuple[float, ...] = ()):
    """The lane (0, 1 the main lanes, 2 the ramp) whose centre line at x passes nearest to y
    (m), on the road of ``road_shape`` (() the default scenario's): the lane a position is on,
    as far as the road's shape tells."""
    from camappo.sim import road

    sc = Scenario()
    if shape:
        sc = sc.replace(main_lane_y=tuple(shape[:2]),
                        **dict(zip(ROAD_FIELDS[1:], shape[2:])))
    centres = jnp.stack([road.lane_center_y(sc, jnp.full_like(x, k, jnp.int32), x)
                         for k in range(3)], axis=-1)
    return jnp.argmin(jnp.abs(centres - y[..., None]), axis=-1)


def lane_neighbours(rows, obs_range, lane_width: float, by_road: bool = False,
                    road: tuple[float, ...] = ()):
    """[.., 24] from normalised observations [.., N, 5] (row 0 the ego, the others relative to
    it): for each lane in ``LANE_OFFSETS`` (a row's lane is its relative y over the lane width,
    rounded; with ``by_road`` its ``road_lane`` minus the ego's, from their absolute positions),
    the observed vehicle nearest ahead (relative x > 0), then the one nearest behind,
    each as (found 0/1, gap |x| / x range, closing speed / vx range, closing speed / max(gap,
    1 m) in 1/s capped at ``MAX_INV_TTC``; closing speed in m/s, positive when the two draw
    closer). Lanes without one: (0, 1, 0, 0). Centre-to-centre gaps, as the headway of Eq. 4."""
    x_range, y_range, vx_range = obs_range[0], obs_range[1], obs_range[2]
    present = rows[..., 1:, 0] > 0.5
    dx = rows[..., 1:, 1] * x_range  # m
    dy = rows[..., 1:, 2] * y_range  # m
    if by_road:  # the ego row is absolute: the others' positions are the ego's plus theirs
        ex, ey = rows[..., 0, 1] * x_range, rows[..., 0, 2] * y_range
        lane = (road_lane(ex[..., None] + dx, ey[..., None] + dy, road)
                - road_lane(ex, ey, road)[..., None]).astype(rows.dtype)
    else:
        lane = jnp.round(dy / lane_width)
    dvx = rows[..., 1:, 3] * vx_range  # m/s, the other's speed minus the ego's
    out = []
    for k in LANE_OFFSETS:
        for ahead in (True, False):
            cand = present & (lane == k) & ((dx > 0) if ahead else (dx <= 0))
            j = jnp.argmin(jnp.where(cand, jnp.abs(dx), jnp.inf), axis=-1)[..., None]
            found = jnp.any(cand, axis=-1)
            gap = jnp.take_along_axis(jnp.abs(dx), j, axis=-1)[..., 0]
            closing = jnp.take_along_axis(dvx, j, axis=-1)[..., 0] * (-1.0 if ahead else 1.0)
            gap = jnp.where(found, gap, x_range)
            closing = jnp.where(found, closing, 0.0)
            inv_ttc = jnp.minimum(jnp.maximum(closing, 0.0) / jnp.maximum(gap, 1.0), MAX_INV_TTC)
            out += [found.astype(rows.dtype), gap / x_range, closing / vx_range, inv_ttc]
    return jnp.stack(out, axis=-1)


def stacked(obs, frames: int):
    """A fresh episode's policy input: the observation [.., A, N, 5] repeated ``frames`` times
    along the rows, [.., A, frames * N, 5]."""
    return jnp.tile(obs, (1,) * (obs.ndim - 2) + (frames, 1))


def advance_stack(stack, obs, fresh):
    """The policy input after observing ``obs`` [.., A, N, 5]: ``stack`` [.., A, S * N, 5] (the
    last S observations, newest last) shifted by one frame, or, where ``fresh`` [..] (a new
    episode; broadcast over the leading axes of ``obs``), ``obs`` repeated S times. With S = 1
    it is ``obs``: the memoryless policy's input, so callers need no special case."""
    n = obs.shape[-2]
    shifted = jnp.concatenate([stack[..., n:, :], obs], axis=-2)
    fresh = jnp.asarray(fresh)
    fresh = fresh.reshape(fresh.shape + (1,) * (obs.ndim - fresh.ndim))
    return jnp.where(fresh, stacked(obs, stack.shape[-2] // n), shifted)


def running_moments(mean, var, count, x, weight):
    """Fold the rows of ``x`` [M, D] weighted 0/1 by ``weight`` [M] into running (mean, var,
    count) (Chan et al.'s parallel update)."""
    w = weight.reshape(-1).astype(x.dtype)[:, None]
    n = jnp.sum(w)
    batch_mean = jnp.sum(w * x, axis=0) / jnp.maximum(n, 1.0)
    batch_var = jnp.sum(w * (x - batch_mean) ** 2, axis=0) / jnp.maximum(n, 1.0)
    total = count + n
    delta = batch_mean - mean
    new_mean = mean + delta * n / total
    new_var = (var * count + batch_var * n + delta**2 * count * n / total) / total
    return new_mean, new_var, total


def update_obs_stats(params, obs, weight, net: "ActorCritic"):
    """Fold a batch of policy inputs [.., window * N, 5] (rows where ``weight`` [..] is 1), as
    ``net`` reads them, into the running mean and variance of ``params``; other parameters
    unchanged."""
    p = params["params"]
    x = net.inputs(obs).reshape((-1, p["obs_mean"].shape[0]))
    mean, var, total = running_moments(p["obs_mean"], p["obs_var"], p["obs_count"], x, weight)
    return {**params, "params": {**p, "obs_mean": mean, "obs_var": var, "obs_count": total}}


def update_return_stats(params, targets, weight):
    """Fold value targets [..] (where ``weight`` is 1) into the critic's return statistics."""
    p = params["params"]
    mean, var, total = running_moments(p["ret_mean"][None], p["ret_var"][None], p["ret_count"],
                                       targets.reshape(-1, 1), weight)
    return {**params, "params": {**p, "ret_mean": mean[0], "ret_var": var[0],
                                 "ret_count": total}}


def standardised_value(params, value):
    """A critic output on the scale its loss uses: (value - mean) / std of the return
    statistics (value_norm), with no gradient through the statistics."""
    p = jax.lax.stop_gradient(params["params"])
    return (value - p["ret_mean"]) / jnp.sqrt(p["ret_var"] + 1e-8)


def masked_logits(logits, mask):
    """Impossible actions get a logit of -1e9: never sampled, no gradient."""
    return jnp.where(mask, logits, -1e9)


def log_prob(logits, action):
    return jnp.take_along_axis(jax.nn.log_softmax(logits), action[..., None], -1)[..., 0]


def weighted_mean(x, weight):
    return jnp.sum(x * weight) / jnp.maximum(jnp.sum(weight), 1.0)


def entropy(logits, mask):
    logp = jax.nn.log_softmax(logits)
    return -jnp.sum(jnp.where(mask, jnp.exp(logp) * logp, 0.0), axis=-1)


def normalised(adv, weight):
    """Advantages standardised over the present AVs of a batch."""
    mean = weighted_mean(adv, weight)
    std = jnp.sqrt(weighted_mean((adv - mean) ** 2, weight) + 1e-8)
    return (adv - mean) / std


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


# ---------------------------------------------------------------------------------------------
# Rollout
# ---------------------------------------------------------------------------------------------
class Transition(NamedTuple):
    obs: jnp.ndarray  # [E, A, N, 5] the policy input ([E, A, window * N, 5] with memory)
    mask: jnp.ndarray  # [E, A, 5] action masks
    agent: jnp.ndarray  # [E, A] AV present
    action: jnp.ndarray  # [E, A]
    logp: jnp.ndarray  # [E, A]
    value: jnp.ndarray  # [E, A]
    reward: jnp.ndarray  # [E, A] scaled regional reward
    done: jnp.ndarray  # [E]
    trunc: jnp.ndarray  # [E]
    final_value: jnp.ndarray  # [E, A] V(final observation) where truncated, else 0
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
    memory: Any = None  # the learned adversary's: the frozen victim's stack and fresh flags


class Rollout(NamedTuple):
    traj: Transition  # [T, E, ...]
    advantages: jnp.ndarray  # [T, E, A]
    targets: jnp.ndarray  # [T, E, A] value targets


def training_scenario(cfg: RolloutConfig, scenario: Scenario) -> Scenario:
    """The scenario the learner collects experience in: ``scenario`` with the learner's
    collision, headway and merging weights, where it sets them."""
    weights = {field: float(w) for field, w in (("w_collision", cfg.collision_weight),
                                                 ("w_headway", cfg.headway_weight),
                                                 ("w_merge", cfg.merge_weight))
               if w is not None}
    return scenario.replace(**weights) if weights else scenario


class Decision(NamedTuple):
    """What a learner decided at one decision of a rollout (``collect``'s ``decide``)."""

    obs: jnp.ndarray  # [E, A, ...] the learner's input
    logits: jnp.ndarray  # [E, A, 5] its masked logits
    value: jnp.ndarray  # [E, A] its critic's value
    action: jnp.ndarray  # [E, A] its action (what the loss scores)
    env_action: jnp.ndarray  # [E, A] the AVs' actions the environments take
    env_key: jnp.ndarray  # the key of this decision's environment step
    extra: Any = None  # what the learner's ``advance`` needs besides


def collect(cfg: RolloutConfig, net: ActorCritic, runner: RunnerState, scenario: Scenario, v_step,
            decide, advance, final_input, last_input, reward_of=None):
    """One rollout of ``cfg.num_steps`` decisions of the vmapped auto-resetting environments
    (``lax.scan``): the one collector of every learner (the AVs' own, the learned adversary's
    and ATLA's), which differ in what they decide and observe.

    ``decide(r) -> (Decision, r)``: the learner's decision (``r`` with its key advanced);
    ``advance(r, d, out, env_state, done, info) -> r``: the runner after the environments' step
    (``out``: what they returned as observation); ``final_input(r, d, info)``: the learner's
    input of each environment's final observation; ``last_input(runner)``: its input after the
    last decision (GAE's bootstrap); ``reward_of(reward, info, d)``: its reward [E, A] (default:
    the AVs' own). With no more decisions per rollout than per episode, an environment reaches
    the time limit at most once in a rollout: its final input is kept and valued once, after the
    loop, instead of a critic pass over the whole batch at every decision."""
    once = cfg.num_steps <= scenario.horizon

    def env_step(carry, _):
        r, final_in = carry
        d, r = decide(r)
        out, env_state, reward, done, info = v_step(
            jax.random.split(d.env_key, cfg.num_envs), r.env_state, d.env_action, scenario)
        final = final_input(r, d, info)
        trunc = info["truncated"]
        if once:
            final_in = jnp.where(trunc.reshape(trunc.shape + (1,) * (final.ndim - 1)), final,
                                 final_in)
            final_value = jnp.zeros(d.value.shape, d.value.dtype)  # filled in after the loop
        else:
            final_value = truncation_bootstrap(net, r.params, final, trunc)
        if reward_of is not None:
            reward = reward_of(reward, info, d)
        t = Transition(
            obs=d.obs, mask=r.mask, agent=r.agent, action=d.action,
            logp=log_prob(d.logits, d.action), value=d.value, reward=reward / cfg.reward_scale,
            done=done.astype(jnp.float32), trunc=trunc.astype(jnp.float32),
            final_value=final_value, episode=info["episode"],
        )
        return (advance(r, d, out, env_state, done, info), final_in), t

    (runner, final_in), traj = jax.lax.scan(env_step, (runner, runner.obs), None,
                                            length=cfg.num_steps)
    if once:
        per_env = truncation_bootstrap(net, runner.params, final_in,
                                       jnp.ones((cfg.num_envs,), bool))
        traj = traj._replace(final_value=jnp.where(traj.trunc[..., None] > 0,
                                                   per_env[None], 0.0))
    return runner, with_advantages(cfg, net, runner.params, traj, last_input(runner))


def make_rollout(cfg: RolloutConfig, net: ActorCritic, env_params: Scenario):
    """(reset(key, params, opt_state) -> RunnerState, rollout(runner, scenario) -> (runner, Rollout)):
    the AVs driving on their own (stacked) observations.

    Neither function is jitted here: each learner jits them inside its own update.
    """
    n_av = env_params.max_avs
    env_params = training_scenario(cfg, env_params)
    v_reset = jax.vmap(wrappers.reset, in_axes=(0, None))
    v_step = jax.vmap(wrappers.step, in_axes=(0, 0, 0, None))
    v_mask = jax.vmap(wrappers.action_mask, in_axes=(0, None))

    def reset(key, params, opt_state) -> RunnerState:
        k_env, k_run = jax.random.split(key)
        obs, env_state = v_reset(jax.random.split(k_env, cfg.num_envs), env_params)
        agent = env_state.env.traffic.present[:, :n_av]
        return RunnerState(params, opt_state, env_state, stacked(obs, cfg.window),
                           v_mask(env_state, env_params), agent, k_run, jnp.zeros((), jnp.int32))

    def decide(r: RunnerState):
        key, k_act, k_env = jax.random.split(r.key, 3)
        logits, value = net.apply(r.params, r.obs)
        logits = masked_logits(logits, r.mask)
        action = jax.random.categorical(k_act, logits)
        return Decision(r.obs, logits, value, action, action, k_env), r._replace(key=key)

    def advance(r: RunnerState, d, obs, env_state, done, info):
        # r.obs is the policy input (the stacked frames): a fresh episode starts its own
        return r._replace(env_state=env_state, obs=advance_stack(r.obs, obs, done),
                          mask=info["action_mask"], agent=env_state.env.traffic.present[:, :n_av])

    def final_input(r: RunnerState, d, info):  # the final observation extends the episode's stack
        return advance_stack(r.obs, info["final_obs"], False)

    def rollout(runner: RunnerState, scenario: Scenario):
        return collect(cfg, net, runner, training_scenario(cfg, scenario), v_step, decide,
                       advance, final_input, lambda r: r.obs)

    return reset, rollout


def truncation_bootstrap(net: ActorCritic, params, final_input, trunc):
    """[E, A] the value of each environment's final policy input where it reached the time limit
    (``trunc`` [E]), 0 elsewhere: GAE bootstraps through those only. ``collect`` calls it once
    per rollout where an environment can reach the limit at most once in it (no more decisions
    than the horizon), else at every decision."""
    return jnp.where(trunc[:, None], net.apply(params, final_input)[1], 0.0)


def with_advantages(cfg: RolloutConfig, net: ActorCritic, params, traj: Transition, last_obs
                    ) -> Rollout:
    """The rollout with its GAE advantages and value targets, bootstrapped from the value of
    the observation after its last step."""
    _, last_value = net.apply(params, last_obs)
    next_values = jnp.concatenate([traj.value[1:], last_value[None]], axis=0)
    adv, targets = gae(traj.reward, traj.value, next_values, traj.done[..., None],
                       traj.final_value, traj.trunc[..., None], cfg.gamma, cfg.gae_lambda)
    return Rollout(traj, adv, targets)


def episode_metrics(traj: Transition, scenario: Scenario) -> dict[str, jnp.ndarray]:
    """Means over the episodes that finished during a rollout (unscaled), and the current K."""
    ep = traj.episode
    finished = ep["done"].astype(jnp.float32)
    n_done = jnp.sum(finished)

    def mean(x):
        return jnp.sum(x * finished) / jnp.maximum(n_done, 1)

    return {
        "episodes": n_done,
        "episode_return": mean(ep["return"]),
        "episode_avg_speed": mean(ep["avg_speed"]),
        "episode_success": mean(ep["success"]),
        "episode_length": mean(ep["length"]),
        "k": jnp.asarray(scenario.attack_k, jnp.float32),
    }


def policy_fn(net: ActorCritic, greedy: bool = False):
    """act(params, key, obs [.., A, N, 5], mask [.., A, 5]) -> actions [.., A]: a sample from
    the masked logits, or with ``greedy`` (a bool, or a traced one: ``choose``) the most
    probable available action (key unused)."""

    def act(params, key, obs, mask):
        return choose(masked_logits(net.apply(params, obs)[0], mask), key, greedy)

    return act


def choose(logits, key, greedy):
    """The action of masked ``logits`` [.., 5]: the most probable with ``greedy`` (a Python or a
    traced bool: one compiled evaluation serves both choices), else a sample drawn with ``key``."""
    if isinstance(greedy, bool):
        return jnp.argmax(logits, axis=-1) if greedy else jax.random.categorical(key, logits)
    return jnp.where(greedy, jnp.argmax(logits, axis=-1), jax.random.categorical(key, logits))
