"""The highway-env reference backend, the one-env cores, Gymnasium and PettingZoo views."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

from camappo import render
from camappo.envs import merge, parallel_env
from camappo.envs.gym_env import ENV_ID
from camappo.envs.single import make_core
from camappo.experiments import fidelity
from camappo.scenario import IDLE, ScenarioError

BACKENDS = ["jax", "highway-env"]


@pytest.mark.parametrize("backend", BACKENDS)
def test_parallel_api(backend):
    parallel_api_test(parallel_env(backend=backend), num_cycles=60)


@pytest.mark.parametrize("backend", BACKENDS)
def test_pettingzoo_episode_and_state(backend):
    env = parallel_env(backend=backend, render_mode="rgb_array", av_count=(5, 5))
    obs, infos = env.reset(seed=3)
    assert env.agents == [f"av_{i}" for i in range(5)]
    assert infos["av_0"]["action_mask"].tolist() == [0, 1, 1, 1, 1]  # lane 0, 25 m/s
    assert env.observation_space("av_0") is env.observation_space("av_0")  # cached
    state = env.state()
    assert state.shape == env.state_space.shape and env.state_space.contains(state)
    frame = env.render()
    assert frame.shape == (render.HEIGHT, render.WIDTH, 3) and frame.dtype == np.uint8
    steps = 0
    while env.agents:
        _, rewards, terms, truncs, infos = env.step({a: IDLE for a in env.agents})
        steps += 1
    # everyone left together; IDLE at 25 m/s behind 20 m/s HDVs ends in a collision
    assert all(terms.values()) and not any(truncs.values()) and steps < 100
    with pytest.raises(ScenarioError, match="reset"):
        env.step({"av_0": IDLE})
    env.reset(seed=3)
    with pytest.raises(ScenarioError, match="not playing"):
        env.step({"av_5": IDLE})


def test_gymnasium_registration_and_checker():
    env = gym.make(ENV_ID)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    _, reward, *_ , info = env.step(np.ones(6, np.int64))
    assert isinstance(reward, float) and info["agent_rewards"].shape == (6,)


def test_same_start_same_episode_on_both_backends(sc):
    solo = sc.with_overrides(av_count=(1, 1), hdv_count=(0, 0))
    state = merge.state_from_vehicles(solo, avs=[(5.0, 2, 25.0)])
    tr = state.traffic
    initial = {k: np.asarray(getattr(tr, k)) for k in ("x", "y", "heading", "speed", "lane", "present")}
    for backend in BACKENDS:
        core = make_core(backend, solo)
        core.reset(seed=0, initial=initial)
        for t in range(100):
            *_, terminated, truncated, info = core.step(np.array([IDLE]))
            if terminated:
                break
        assert terminated and info["crashed"][0], backend
        assert 415.0 < core.arrays()["x"][0] < 420.0, backend


def test_initial_state_is_validated(sc):
    core = make_core("jax", sc)
    with pytest.raises(ScenarioError, match="one per vehicle slot"):
        core.reset(seed=0, initial={k: np.zeros(3) for k in ("x", "y", "heading", "speed", "lane", "present")})
    with pytest.raises(ScenarioError, match="backend='carla'"):
        make_core("carla", sc)


def test_deterministic_fidelity(sc):
    rows = fidelity.deterministic(sc)
    assert len(rows) == 5
    for row in rows:
        assert row["within_tolerance"], row
    # the HDV-only case runs the whole episode without a collision on both backends
    assert rows[0]["steps_compared"] == 100 and rows[0]["crash_step_jax"] is None


@pytest.mark.slow
def test_statistical_fidelity(sc):
    rows = fidelity.statistical(sc, n=200)
    bad = [r for r in rows if not r["agree"]]
    assert not bad, bad
