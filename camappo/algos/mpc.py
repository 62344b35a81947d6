"""A model-predictive planner on the true simulator state: the ceiling the learners are measured
against (``camappo plan``), in one file.

At every decision the planner draws ``n_plans`` joint plans (``horizon`` meta-actions for every
AV), simulates each on a copy of the *true* state with the fast backend's deterministic
transition (vmapped over plans, ``lax.scan`` over the horizon), scores it by the team's reward
(the mean over present AVs of Eq. 1, summed over the plan) and takes the first joint action of the
best collision-free plan; if every plan collides, the one that collides latest. The best plan,
shifted by one decision, is kept as a candidate for the next decision (warm start), and two
fixed candidates are always scored: every AV keeping its lane and speed (IDLE), and every AV
slowing down (SLOWER).

It acts on the simulator state, not on an observation, so the observation attacks of Eq. 13 do
not reach it: its numbers under attack equal its ideal ones by construction. It knows the HDVs'
model exactly (IDM and MOBIL are deterministic here), which no learner does. The information
ceiling (``observing_policy``) lets the attacked AV plan on what it observes instead.

Random plans draw each AV's action per decision from ``action_probs`` over the available
actions (a lane change that cannot be made acts as IDLE in the simulator).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from camappo.envs import merge
from camappo.sim import observation
from camappo.scenario import IDLE, N_ACTIONS, SLOWER, Scenario, ScenarioError, require_ints

CRASH_SCORE = -1e6  # below any reward sum: a plan that collides loses to every one that doesn't


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """The planner's settings (``camappo plan --plans N --horizon H``)."""

    n_plans: int = 128
    """Candidate joint plans scored per decision (including the warm start and the two fixed
    plans)."""
    horizon: int = 10
    """Decisions per plan (10 decisions = 2 s at 5 Hz)."""
    action_probs: tuple[float, ...] = (0.1, 0.4, 0.1, 0.2, 0.2)
    """Sampling weights of LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER in random plans
    (renormalised over the actions available at the plan's start)."""
    gamma: float = 1.0
    """Discount of the reward within a plan."""

    def __post_init__(self) -> None:
        require_ints(self, ("n_plans", "horizon"))
        if self.n_plans < 3:
            raise ScenarioError(f"n_plans={self.n_plans!r} is invalid: must be >= 3 (the warm "
                                "start, IDLE and SLOWER plans are always scored)")
        p = self.action_probs
        if (len(p) != N_ACTIONS or any(not isinstance(v, (int, float)) or not math.isfinite(v)
                                       or v < 0 for v in p) or sum(p) <= 0):
            raise ScenarioError(f"action_probs={p!r} is invalid: {N_ACTIONS} finite weights >= 0, "
                                "not all 0")
        if not 0.0 < self.gamma <= 1.0:
            raise ScenarioError(f"gamma={self.gamma!r} is invalid: must be in (0, 1]")


def plan_score(state: merge.EnvState, plan, params: Scenario, gamma: float):
    """Score of one joint plan [H, A] from ``state``: the discounted sum of the team reward
    (mean Eq. 1 over present AVs) until an AV collides, or CRASH_SCORE + the decisions survived
    if one does. Past the episode's horizon nothing counts."""

    def body(carry, actions):
        st, alive, total, survived, discount = carry
        nxt, _, _, info, _ = merge.transition(None, st, actions, params)
        live = alive & (st.t < params.horizon)
        total = total + jnp.where(live, discount * info["mean_reward"], 0.0)
        crash = live & info["terminated"]
        survived = survived + live.astype(jnp.float32) * (~crash)
        return (nxt, alive & ~crash, total, survived, discount * gamma), None

    init = (state, jnp.array(True), jnp.float32(0.0), jnp.float32(0.0), jnp.float32(1.0))
    (_, alive, total, survived, _), _ = jax.lax.scan(body, init, plan)
    return jnp.where(alive, total, CRASH_SCORE + survived)


def random_plans(key, cfg: MPCConfig, mask):
    """[P, H, A] random joint plans, each AV's actions drawn from ``action_probs`` restricted to
    its currently available actions ``mask`` [A, 5]."""
    logits = jnp.where(mask, jnp.log(jnp.asarray(cfg.action_probs, jnp.float32) + 1e-12), -jnp.inf)
    shape = (cfg.n_plans, cfg.horizon, mask.shape[0])
    return jax.random.categorical(key, logits, shape=shape).astype(jnp.int32)


def initial_carry(cfg: MPCConfig, params: Scenario):
    """The warm-start plan before the first decision: every AV IDLE."""
    return jnp.full((cfg.horizon, params.max_avs), IDLE, jnp.int32)


def plan(key, state: merge.EnvState, mask, carry, cfg: MPCConfig, params: Scenario):
    """One decision: (joint action [A], next warm-start plan [H, A], best score)."""
    n_av = params.max_avs
    plans = random_plans(key, cfg, mask)
    fixed = jnp.stack([carry, jnp.full((cfg.horizon, n_av), IDLE, jnp.int32),
                       jnp.full((cfg.horizon, n_av), SLOWER, jnp.int32)])
    plans = plans.at[:3].set(fixed)
    scores = jax.vmap(plan_score, in_axes=(None, 0, None, None))(state, plans, params, cfg.gamma)
    best = jnp.argmax(scores)
    chosen = plans[best]
    nxt = jnp.concatenate([chosen[1:], jnp.full((1, n_av), IDLE, jnp.int32)])
    return chosen[0], nxt, scores[best]


def policy(cfg: MPCConfig, params: Scenario):
    """The planner as an episode-runner policy: act(_, key, obs, mask, state, carry) ->
    (actions, carry); the observation is ignored (it may be attacked; the state is not)."""

    def act(_, key, obs, mask, state, carry):
        del obs
        actions, carry, _ = plan(key, state, mask, carry, cfg, params)
        return actions, carry

    return act, initial_carry(cfg, params)


def belief(state: merge.EnvState, obs, av, params: Scenario) -> merge.EnvState:
    """The world as AV ``av`` sees it, from its policy observation ``obs`` [N, 5] (normalised,
    attacked): the vehicles of its rows at their perceived positions and velocities, itself
    at its perceived state, every other vehicle absent. Which vehicle each row is, its lane
    and the HDVs' driver model are taken as known (an optimistic belief: a ceiling). The rows'
    vehicles are the clean observation's, as under the noise kinds (gaussian, uniform,
    correlated, bias), which change the values of the rows, not who they show."""
    tr = state.traffic
    seen = observation.nearest_vehicles(params, tr.x, tr.y, tr.present, params.max_avs)
    ids = observation.row_ids(seen, tr.present[:params.max_avs])[av]  # [N]
    absolute = observation.absolute(obs * observation.feature_scale(params, obs.dtype))
    valid = (ids >= 0) & (obs[:, 0] > 0)
    slot = jnp.where(valid, ids, tr.x.shape[0])

    def put(field, values):
        return field.at[slot].set(values.astype(field.dtype), mode="drop")

    vx, vy = absolute[:, 2], absolute[:, 3]
    known = jnp.zeros_like(tr.present).at[slot].set(True, mode="drop")
    return state.replace(traffic=tr._replace(
        x=put(tr.x, absolute[:, 0]), y=put(tr.y, absolute[:, 1]),
        speed=put(tr.speed, jnp.hypot(vx, vy)), heading=put(tr.heading, jnp.arctan2(vy, vx)),
        present=tr.present & known))


def estimate(track, seen: merge.EnvState, params: Scenario):
    """A constant-velocity estimator over the last W beliefs: ``track`` [W, V, 5] (valid, x, y,
    vx, vy), newest first; each vehicle seen now is put at the mean of its past perceived
    positions carried forward by their perceived velocities to now, at the mean of its
    velocities. Returns (the estimated belief, the next track)."""
    tr = seen.traffic
    now = jnp.stack([tr.present.astype(tr.x.dtype), tr.x, tr.y, tr.speed * jnp.cos(tr.heading),
                     tr.speed * jnp.sin(tr.heading)], -1)
    track = jnp.concatenate([now[None], track[:-1]])
    valid = track[..., 0]
    age = jnp.arange(track.shape[0], dtype=tr.x.dtype)[:, None] / params.policy_frequency  # s
    count = jnp.maximum(valid.sum(0), 1.0)

    def mean(v):
        return (valid * v).sum(0) / count

    vx, vy = mean(track[..., 3]), mean(track[..., 4])
    x, y = mean(track[..., 1] + track[..., 3] * age), mean(track[..., 2] + track[..., 4] * age)
    return seen.replace(traffic=tr._replace(
        x=jnp.where(tr.present, x, tr.x), y=jnp.where(tr.present, y, tr.y),
        speed=jnp.where(tr.present, jnp.hypot(vx, vy), tr.speed),
        heading=jnp.where(tr.present, jnp.arctan2(vy, vx), tr.heading))), track


def observing_policy(cfg: MPCConfig, params: Scenario, window: int = 1):
    """The information ceiling: the planner of :func:`policy` for every AV, except the attacked
    one (the first, where several are), which acts by a plan on its :func:`belief`, or, with
    ``window`` W > 1, on its :func:`estimate` over its last W beliefs."""

    def act(_, key, obs, mask, state, carry):
        true_carry, own_carry, track = carry
        actions, true_carry, _ = plan(key, state, mask, true_carry, cfg, params)
        av = jnp.argmax(state.attacked)
        seen = belief(state, obs[av], av, params)
        if window > 1:
            seen, track = estimate(track, seen, params)
        own, own_carry, _ = plan(jax.random.fold_in(key, 1), seen, mask, own_carry, cfg, params)
        mine = state.attacked.any() & (jnp.arange(params.max_avs) == av)
        return jnp.where(mine, own, actions), (true_carry, own_carry, track)

    track = jnp.zeros((window, params.max_vehicles, 5), jnp.float32)
    return act, (initial_carry(cfg, params), initial_carry(cfg, params), track)


__all__ = ["MPCConfig", "plan", "plan_score", "random_plans", "policy", "initial_carry",
           "CRASH_SCORE", "belief", "estimate", "observing_policy"]
