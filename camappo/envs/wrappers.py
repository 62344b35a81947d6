"""Auto-reset with episode statistics, for training loops that scan over steps.

``reset`` / ``step`` have the same signatures as :mod:`camappo.envs.merge`. When an episode ends
the next state is a fresh episode; ``info["final_obs"]`` keeps the last observation of the
finished one (for bootstrapping through truncation), and ``info["episode"]`` carries the
statistics of the most recently finished episode plus a ``done`` flag marking the steps at which
one finished:

- ``return``: sum over decisions of the mean AV reward (unscaled; the paper's "avg. reward"),
- ``length``: decisions, ``avg_speed``: mean over decisions of the mean AV speed (m/s),
- ``success``: 1 if it reached the horizon without an AV collision, ``crashed``: 1 if it ended in
  one.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from camappo.envs import merge
from camappo.scenario import Scenario


@struct.dataclass
class EpisodeStats:
    running_return: jnp.ndarray
    running_length: jnp.ndarray
    running_speed: jnp.ndarray
    last_return: jnp.ndarray
    last_length: jnp.ndarray
    last_avg_speed: jnp.ndarray
    last_success: jnp.ndarray
    last_crashed: jnp.ndarray

    @classmethod
    def zeros(cls) -> "EpisodeStats":
        f, i = jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32)
        return cls(f, i, f, f, i, f, f, f)


@struct.dataclass
class AutoResetState:
    env: merge.EnvState
    stats: EpisodeStats


def reset(key, params: Scenario, rows: bool = False):
    """(obs, state); with ``rows`` the observation is the clean physical rows
    (``merge.physical_rows``: for a caller that perturbs them itself)."""
    obs, env_state = merge.reset(key, params)
    if rows:
        obs = merge.physical_rows(env_state, None, params)
    return obs, AutoResetState(env_state, EpisodeStats.zeros())


def step(key, state: AutoResetState, actions, params: Scenario, rows: bool = False):
    k_step, k_reset, k_obs = jax.random.split(key, 3)
    env_step, reward, done, info, seen = merge.transition(k_step, state.env, actions, params)
    if rows:
        obs_step = merge.physical_rows(env_step, seen, params)
    else:
        obs_step, env_step = merge.observation_of(k_step, env_step, seen, params)
    env_reset = merge.reset_state(k_reset, params)

    def pick(fresh, cont):
        return jnp.where(done, fresh, cont)

    # Select the state first and observe only what is kept (selecting observations would make
    # XLA fuse, and repeat, the whole reset into every observation entry).
    env_state = jax.tree_util.tree_map(pick, env_reset, env_step)
    if rows:
        fresh = merge.physical_rows(env_state, None, params)
    else:  # a continuing episode keeps its fault state as its own observation left it
        fresh, observed = merge.observation_of(k_obs, env_state, None, params)
        env_state = env_state.replace(fault=jax.tree_util.tree_map(pick, observed.fault,
                                                                   env_step.fault))
    obs = pick(fresh, obs_step)

    s = state.stats
    ret = s.running_return + info["mean_reward"]
    length = s.running_length + 1
    speed = s.running_speed + info["mean_speed"]
    stats = EpisodeStats(
        running_return=pick(0.0, ret),
        running_length=pick(0, length),
        running_speed=pick(0.0, speed),
        last_return=pick(ret, s.last_return),
        last_length=pick(length, s.last_length),
        last_avg_speed=pick(speed / length, s.last_avg_speed),
        last_success=pick(info["success"].astype(jnp.float32), s.last_success),
        last_crashed=pick(info["terminated"].astype(jnp.float32), s.last_crashed),
    )
    info = dict(info)
    info["final_obs"] = obs_step
    info["action_mask"] = merge.action_mask(env_state, params)
    info["episode"] = {
        "done": done,
        "return": stats.last_return,
        "length": stats.last_length,
        "avg_speed": stats.last_avg_speed,
        "success": stats.last_success,
        "crashed": stats.last_crashed,
    }
    return obs, AutoResetState(env_state, stats), reward, done, info


def action_mask(state: AutoResetState, params: Scenario):
    return merge.action_mask(state.env, params)
