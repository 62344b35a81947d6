"""One environment at a time, NumPy in and out, on either backend.

``make_core(backend, params)`` gives an object with the same small interface for the fast JAX
backend and the highway-env reference backend:

    obs, info = core.reset(seed, initial=None)     # obs [A, N, 5]
    obs, reward, terminated, truncated, info = core.step(actions)   # reward [A]
    core.arrays()                                   # per-slot state, for rendering / state()

Rewards, info, observations and masks come from the same function (:func:`merge.score`,
:func:`merge.observation_of`) on both backends; only the dynamics differ. The Gymnasium and
PettingZoo environments, the fidelity check and cross-backend evaluation are built on it.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from camappo.envs import merge
from camappo.envs.reference import ReferenceSim, check_backend
from camappo.scenario import ADAPTIVE_ATTACKS, ATTACK_KINDS, Scenario, ScenarioError
from camappo.sim.traffic import Traffic


def _np(tree):
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


@jax.jit
def _score_and_observe(key, state, lane_change, params):
    state, reward, done, info, seen = merge.score(state, lane_change, params)
    obs, state = merge.observation_of(key, state, seen, params)
    return obs, reward, info, state.fault


@jax.jit
def _observe(key, state, params):
    obs, state = merge.observe(key, state, params)
    return obs, merge.action_mask(state, params), state.fault


class _Core:
    backend: str

    def __init__(self, params: Scenario) -> None:
        self.params = params
        self._key = jax.random.key(0)
        self.t = 0

    def _next_key(self):
        self._key, key = jax.random.split(self._key)
        return key

    def _start(self, seed: int | None, initial: dict[str, Any] | None):
        if seed is not None:
            if not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ScenarioError(f"seed={seed!r} is invalid: must be an integer >= 0")
            self._key = jax.random.key(int(seed))
        if initial is None:
            initial = merge.initial_conditions(self._next_key(), self.params)
        self.t = 0
        return initial

    def _reset_info(self, state) -> dict[str, Any]:
        obs, mask, self._fault = _observe(self._next_key(), state, self.params)
        n_av = self.params.max_avs
        info = {
            "action_mask": np.asarray(mask),
            "av_mask": np.asarray(state.traffic.present[:n_av]),
            "spawn_lane": np.asarray(state.spawn_lane),
            "attacked": np.asarray(state.attacked),
        }
        return np.asarray(obs), info

    def _check(self, actions) -> np.ndarray:
        merge.check_actions(actions, self.params)
        return np.asarray(actions, np.int32)


class FastCore(_Core):
    """The fast backend, one environment, jitted."""

    backend = "jax"

    def __init__(self, params: Scenario) -> None:
        super().__init__(params)
        self._step = jax.jit(merge.step)
        self.state: merge.EnvState | None = None

    def reset(self, seed=None, initial=None):
        initial = self._start(seed, initial)
        self.state = merge.state_from_initial(self.params, initial, self._next_key())
        out = self._reset_info(self.state)
        self.state = self.state.replace(fault=self._fault)
        return out

    def step(self, actions):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        actions = self._check(actions)
        obs, self.state, reward, done, info = self._step(
            self._next_key(), self.state, jnp.asarray(actions), self.params
        )
        self.t += 1
        info = _np(info)
        return np.asarray(obs), np.asarray(reward), bool(info["terminated"]), bool(
            info["truncated"]), info

    def arrays(self) -> dict[str, np.ndarray]:
        tr = _np(self.state.traffic)
        return {k: getattr(tr, k) for k in Traffic._fields} | {"attacked": np.asarray(self.state.attacked)}


class ReferenceCore(_Core):
    """The highway-env backend, one environment."""

    backend = "highway-env"

    def __init__(self, params: Scenario) -> None:
        super().__init__(params)
        self.sim = ReferenceSim(params)
        self._attacked = None
        self._spawn_lane = None
        self._fault = None

    def _state(self) -> merge.EnvState:
        a = self.sim.arrays()
        n_v = self.params.max_vehicles
        tr = Traffic(
            x=a["x"], y=a["y"], heading=a["heading"], speed=a["speed"], lane=a["lane"],
            target_lane=a["target_lane"], target_speed=np.zeros(n_v, np.float32),
            crashed=a["crashed"], present=a["present"], timer=np.zeros(n_v, np.float32),
            time_wanted=np.zeros(n_v, np.float32), politeness=np.zeros(n_v, np.float32),
        )
        return merge.EnvState(tr, self.sim.speed_index(), self._attacked, self._spawn_lane,
                              np.int32(self.sim.t), self._fault)

    def reset(self, seed=None, initial=None):
        initial = self._start(seed, initial)
        state = merge.state_from_initial(self.params, initial, self._next_key())
        self._attacked = np.asarray(state.attacked)
        self._spawn_lane = np.asarray(state.spawn_lane)
        self._fault = state.fault
        self.sim.reset(initial)
        return self._reset_info(self._state())

    def step(self, actions):
        if self.sim.road is None:
            raise RuntimeError("call reset() before step()")
        actions = self._check(actions)
        lane_change = self.sim.step(actions)  # False for absent slots
        self.t += 1
        obs, reward, info, self._fault = _score_and_observe(
            self._next_key(), self._state(), jnp.asarray(lane_change), self.params
        )
        info = _np(info)
        return np.asarray(obs), np.asarray(reward), bool(info["terminated"]), bool(
            info["truncated"]), info

    def arrays(self) -> dict[str, np.ndarray]:
        return self.sim.arrays() | {"attacked": self._attacked}


def resolve(scenario: Scenario | None, overrides: dict[str, Any], render_mode=None) -> Scenario:
    """The scenario of an environment constructor (base + overrides), checking render_mode."""
    if render_mode not in (None, "rgb_array"):
        raise ScenarioError(f"render_mode={render_mode!r} is invalid: allowed None, 'rgb_array'")
    base = scenario if scenario is not None else Scenario()
    out = base.with_overrides(**overrides) if overrides else base
    if out.attack_kind in ADAPTIVE_ATTACKS:  # the environment cannot know the victim policy
        raise ScenarioError(f"attack_kind={out.attack_kind!r} is invalid for an environment: "
                            "adaptive attacks are applied by the evaluation (camappo evaluate "
                            "--attack); allowed here: the drawn kinds, "
                            f"{', '.join(a for a in ATTACK_KINDS if a not in ADAPTIVE_ATTACKS)}")
    return out


def make_core(backend: str, params: Scenario) -> _Core:
    check_backend(backend)
    return FastCore(params) if backend == "jax" else ReferenceCore(params)


METRICS = ("crashed", "success", "avg_speed", "length", "return")
Policy = Callable[[int, np.ndarray, dict[str, Any], np.random.Generator], np.ndarray]


def run_episodes(backend: str, sc: Scenario, policy: Policy, n: int, seed: int = 0,
                 progress: Callable[[int], None] | None = None, initial=None,
                 record: bool = False, horizon: int | None = None) -> dict[str, Any]:
    """Roll ``policy(t, obs, info, rng) -> actions`` out for ``n`` episodes on ``backend``: the
    one NumPy episode loop (cross-backend evaluation, the fidelity checks).

    The same call serves both backends (and trained policies: ``obs`` is the [A, N, 5]
    observation, ``info["action_mask"]`` the [A, 5] mask). Returns per-episode arrays of
    ``crashed``, ``success``, ``avg_speed`` (mean AV speed over decisions), ``length`` and
    ``return`` (sum of the mean AV reward). Episode k uses seed ``seed * 100003 + k`` on either
    backend, so the two see the same initial states; ``initial`` (an initial-condition dict,
    ``merge.initial_conditions``) starts every episode from that state instead. With ``record``
    the result also has ``trajectories``: per episode the per-decision ``x``, ``y``, ``speed``,
    ``lane`` [T, V], ``present`` [V] and ``crash_step`` (the decision, 1-based, that ended in an
    AV collision, or None). ``horizon`` caps the decisions (default: the scenario's).
    """
    core = make_core(backend, sc)
    rng = np.random.default_rng(seed)
    out: dict[str, list] = {m: [] for m in METRICS}
    trajectories = []
    horizon = horizon or sc.horizon
    for ep in range(n):
        obs, info = core.reset(seed=seed * 100_003 + ep, initial=initial)
        ret, speeds, steps, crashed, success = 0.0, [], 0, False, False
        rows: dict[str, list] = {"x": [], "y": [], "speed": [], "lane": []}
        while steps < horizon:
            obs, _, terminated, truncated, info = core.step(policy(steps, obs, info, rng))
            steps += 1
            ret += float(info["mean_reward"])
            speeds.append(float(info["mean_speed"]))
            if record:
                a = core.arrays()
                for k in rows:
                    rows[k].append(np.asarray(a[k], np.float64))
            if terminated or truncated:
                crashed, success = bool(terminated), bool(info["success"])
                break
        for m, v in zip(METRICS, (crashed, success, np.mean(speeds), steps, ret)):
            out[m].append(float(v))
        if record:
            trajectories.append({**{k: np.stack(v) for k, v in rows.items()},
                                 "present": core.arrays()["present"],
                                 "crash_step": steps if crashed else None})
        if progress:
            progress(ep + 1)
    result: dict[str, Any] = {m: np.asarray(v) for m, v in out.items()}
    if record:
        result["trajectories"] = trajectories
    return result
