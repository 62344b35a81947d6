"""Gymnasium view: one environment, all AVs controlled jointly.

Registered as ``camappo/MultiLaneMerge-v0`` (highway-env backend by default; pass
``backend="jax"`` for the fast one). Observation: the [A, N, 5] stack of every AV slot's
observation (zero rows for absent AVs); action: ``MultiDiscrete([5] * A)``; reward: the mean
regional reward of the AVs present (per-AV rewards in ``info["agent_rewards"]``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from camappo.envs.single import make_core, resolve
from camappo.render import render_state
from camappo.scenario import N_ACTIONS, Scenario

ENV_ID = "camappo/MultiLaneMerge-v0"


class MultiLaneMergeEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, backend: str = "highway-env", render_mode: str | None = None,
                 scenario: Scenario | None = None, **overrides: Any) -> None:
        self.params = resolve(scenario, overrides, render_mode)
        self.core = make_core(backend, self.params)
        self.render_mode = render_mode
        n_av, clip = self.params.max_avs, self.params.obs_clip
        self.observation_space = gym.spaces.Box(
            -clip, clip, (n_av,) + self.params.obs_shape, dtype=np.float32
        )
        self.action_space = gym.spaces.MultiDiscrete([N_ACTIONS] * n_av)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**31 - 1))
        initial = (options or {}).get("initial")
        obs, info = self.core.reset(seed=seed, initial=initial)
        return obs.astype(np.float32), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.core.step(np.asarray(action))
        info["agent_rewards"] = reward
        mask = info["av_mask"]
        team = float(reward[mask].mean()) if mask.any() else 0.0
        return obs.astype(np.float32), team, terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return render_state(self.params, self.core.arrays())


def register() -> None:
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="camappo.envs.gym_env:MultiLaneMergeEnv")
