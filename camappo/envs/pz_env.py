"""PettingZoo parallel API on either backend.

    from camappo.envs import parallel_env
    env = parallel_env(backend="jax", av_count=(5, 5))
    obs, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: env.action_space(a).sample(infos[a]["action_mask"]) for a in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)

Agents are ``av_0 .. av_{A-1}``; those present in an episode are in ``agents`` and leave it when
the episode ends (any AV collision terminates every AV; the horizon truncates them). Each info has
the agent's ``action_mask`` (int8 [5]); ``state()`` is the global state for a centralised critic:
every vehicle slot's (presence, x, y, vx, vy, is_av, crashed), normalised like the observation.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from camappo.envs.single import make_core, resolve
from camappo.render import render_state
from camappo.scenario import N_ACTIONS, Scenario, ScenarioError

STATE_FEATURES = ("presence", "x", "y", "vx", "vy", "is_av", "crashed")


class MergeParallelEnv(ParallelEnv):
    metadata = {"name": "camappo_merge_v0", "render_modes": ["rgb_array"], "render_fps": 5,
                "is_parallelizable": True}

    def __init__(self, backend: str = "jax", render_mode: str | None = None,
                 scenario: Scenario | None = None, **overrides: Any) -> None:
        self.params = resolve(scenario, overrides, render_mode)
        self.backend = backend
        self.core = make_core(backend, self.params)
        self.render_mode = render_mode
        self.possible_agents = [f"av_{i}" for i in range(self.params.max_avs)]
        self.agents: list[str] = []
        clip = self.params.obs_clip
        self.state_space = spaces.Box(
            -clip, clip, (self.params.max_vehicles * len(STATE_FEATURES),), np.float32
        )
        self._seed_rng = np.random.default_rng()

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Space:
        clip = self.params.obs_clip
        return spaces.Box(-clip, clip, self.params.obs_shape, np.float32)

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Space:
        return spaces.Discrete(N_ACTIONS)

    def _index(self, agent: str) -> int:
        try:
            return self.possible_agents.index(agent)
        except ValueError:
            raise ScenarioError(
                f"agent {agent!r} is unknown; agents are {', '.join(self.possible_agents)}"
            ) from None

    def _infos(self, info: dict[str, Any]) -> dict[str, dict[str, Any]]:
        out = {}
        for agent in self.agents:
            i = self._index(agent)
            out[agent] = {"action_mask": info["action_mask"][i].astype(np.int8)}
            for key in ("speed", "crashed", "lane", "lane_change", "spawn_lane", "attacked",
                        "reward_terms", "local_reward"):
                if key in info:
                    out[agent][key] = info[key][i]
            for key in ("mean_reward", "mean_speed", "success"):
                if key in info:
                    out[agent][key] = info[key]
        return out

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._seed_rng = np.random.default_rng(seed)
        core_seed = int(self._seed_rng.integers(2**31 - 1))
        obs, info = self.core.reset(seed=core_seed, initial=(options or {}).get("initial"))
        self.agents = [a for a, present in zip(self.possible_agents, info["av_mask"]) if present]
        return {a: obs[self._index(a)] for a in self.agents}, self._infos(info)

    def step(self, actions: dict[str, int]):
        if not self.agents:
            raise ScenarioError("step() called with no agents left: call reset() first")
        unknown = set(actions) - set(self.agents)
        if unknown:
            raise ScenarioError(
                f"actions for {sorted(unknown)} who are not playing; agents: {self.agents}"
            )
        joint = np.ones(self.params.max_avs, np.int32)  # IDLE for absent / missing agents
        for agent, a in actions.items():
            joint[self._index(agent)] = int(a)
        obs, reward, terminated, truncated, info = self.core.step(joint)
        agents = self.agents
        observations = {a: obs[self._index(a)] for a in agents}
        rewards = {a: float(reward[self._index(a)]) for a in agents}
        terminations = {a: bool(terminated) for a in agents}
        truncations = {a: bool(truncated) for a in agents}
        infos = self._infos(info)
        if terminated or truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        a = self.core.arrays()
        sc = self.params
        n_v = sc.max_vehicles
        vx, vy = a["speed"] * np.cos(a["heading"]), a["speed"] * np.sin(a["heading"])
        present = a["present"].astype(np.float32)
        rx, ry, rvx, rvy = sc.obs_range
        feats = np.stack([
            present, a["x"] / rx, a["y"] / ry, vx / rvx, vy / rvy,
            (np.arange(n_v) < sc.max_avs).astype(np.float32), a["crashed"].astype(np.float32),
        ], axis=1) * present[:, None]
        return np.clip(feats, -sc.obs_clip, sc.obs_clip).astype(np.float32).ravel()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return render_state(self.params, self.core.arrays())

    def close(self) -> None:
        pass


def parallel_env(backend: str = "jax", render_mode: str | None = None, **scenario_overrides):
    """A PettingZoo ParallelEnv of the merge scenario on ``backend`` ("jax" or "highway-env")."""
    return MergeParallelEnv(backend=backend, render_mode=render_mode, **scenario_overrides)
