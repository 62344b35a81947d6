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
model exactly (IDM and MOBIL are deterministic here), which no learner does.

Random plans draw each AV's action per decision from ``action_probs`` over the available
actions (a lane change that cannot be made acts as IDLE in the simulator).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from camappo.envs import merge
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


__all__ = ["MPCConfig", "plan", "plan_score", "random_plans", "policy", "initial_carry",
           "CRASH_SCORE"]
