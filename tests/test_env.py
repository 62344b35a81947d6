import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camappo.envs import MergeEnv, merge, wrappers
from camappo.scenario import FASTER, IDLE, LANE_RIGHT, SLOWER, ScenarioError

SOLO = dict(av_count=(1, 1), hdv_count=(0, 0))


def run(sc, state, actions_fn, steps, key=None):
    step = jax.jit(merge.step)
    key = jax.random.key(0) if key is None else key
    infos = []
    for t in range(steps):
        key, k = jax.random.split(key)
        _, state, _, done, info = step(k, state, jnp.asarray(actions_fn(t, state), jnp.int32), sc)
        infos.append(jax.device_get(info))
        if bool(done):
            break
    return state, infos


def test_always_idle_on_the_ramp_hits_the_obstacle(sc):
    solo = sc.with_overrides(**SOLO)
    state = merge.state_from_vehicles(solo, avs=[(5.0, 2, 25.0)])
    state, infos = run(solo, state, lambda t, s: [IDLE], 100)
    last = infos[-1]
    assert last["terminated"] and not last["truncated"] and last["crashed"][0]
    x = float(state.traffic.x[0])
    # the front bumper (x + 2.5) reached the obstacle's face (420 - 1) at x ~ 416.5 in one of the
    # decision's 3 frames; a crashed vehicle then brakes with a = -v and slides on (< 3.5 m)
    assert 415.0 < x < 420.0, x
    assert float(state.traffic.speed[0]) < 25.0
    assert len(infos) == pytest.approx((416.5 - 5.0) / 25.0 * 5, abs=2)
    # it followed the sine section down to the merge lane
    assert float(state.traffic.y[0]) == pytest.approx(8.0, abs=0.05)


def test_ramp_vehicle_tracks_the_sine_centre_line(sc):
    from camappo.sim import road

    solo = sc.with_overrides(**SOLO)
    state = merge.state_from_vehicles(solo, avs=[(150.0, 2, 25.0)])
    step = jax.jit(merge.step)
    worst = 0.0
    for _ in range(40):
        _, state, _, _, _ = step(jax.random.key(0), state, jnp.array([IDLE]), solo)
        x, y = float(state.traffic.x[0]), float(state.traffic.y[0])
        worst = max(worst, abs(y - float(road.ramp_center_y(solo, x))))
    assert x > 330.0 and worst < 0.35


def test_lane_change_completes(sc):
    solo = sc.with_overrides(**SOLO)
    state = merge.state_from_vehicles(solo, avs=[(50.0, 0, 25.0)])
    state, infos = run(solo, state, lambda t, s: [LANE_RIGHT if t == 0 else IDLE], 15)
    assert infos[0]["lane_change"][0] and not infos[1]["lane_change"][0]
    assert infos[0]["reward_terms"][0, 4] == -1.0
    assert int(state.traffic.lane[0]) == 1 and abs(float(state.traffic.y[0]) - 4.0) < 0.2


def test_truncation_is_not_termination(sc):
    solo = sc.with_overrides(**SOLO)
    state = merge.state_from_vehicles(solo, avs=[(10.0, 0, 25.0)])
    state, infos = run(solo, state, lambda t, s: [IDLE], 100)
    assert len(infos) == 100
    assert infos[-1]["truncated"] and not infos[-1]["terminated"] and infos[-1]["success"]
    assert not any(i["truncated"] for i in infos[:-1])


def test_action_masks_at_the_lane_edges(sc):
    avs = [(100.0, 0, 25.0), (100.0, 1, 25.0), (100.0, 2, 25.0), (350.0, 2, 25.0), (250.0, 2, 25.0)]
    state = merge.state_from_vehicles(sc, avs, speed_index=jnp.array([4, 0, 2, 2, 2, 2]))
    m = np.asarray(merge.action_mask(state, sc)).astype(int)
    #              L  I  R  F  S
    assert m[0].tolist() == [0, 1, 1, 0, 1]  # lane 0, top speed: no LEFT, no FASTER
    assert m[1].tolist() == [1, 1, 0, 1, 0]  # lane 1, lowest speed: no RIGHT, no SLOWER
    assert m[2].tolist() == [0, 1, 0, 1, 1]  # ramp straight: no lane change
    assert m[3].tolist() == [1, 1, 0, 1, 1]  # merge lane: LEFT into lane 1
    assert m[4].tolist() == [0, 1, 0, 1, 1]  # sine section: no lane change
    assert m[5].tolist() == [0, 1, 0, 0, 0]  # absent slot: IDLE only


def test_faster_and_slower_move_from_the_current_speed(sc):
    solo = sc.with_overrides(**SOLO)
    state = merge.state_from_vehicles(solo, avs=[(10.0, 0, 25.0)])
    state, _ = run(solo, state, lambda t, s: [FASTER], 1)
    assert int(state.speed_index[0]) == 4
    state, _ = run(solo, state, lambda t, s: [IDLE], 20)
    assert float(state.traffic.speed[0]) == pytest.approx(30.0, abs=0.05)
    state, _ = run(solo, state, lambda t, s: [SLOWER], 1)
    assert int(state.speed_index[0]) == 3


def test_identical_keys_give_identical_trajectories(sc):
    def trajectory(seed):
        key = jax.random.key(seed)
        _, state = merge.reset(key, sc)
        step = jax.jit(merge.step)
        xs = []
        for _ in range(30):
            key, ka, ks = jax.random.split(key, 3)
            a = merge.random_actions(ka, merge.action_mask(state, sc))
            obs, state, r, _, _ = step(ks, state, a, sc)
            xs.append(np.concatenate([np.asarray(obs).ravel(), np.asarray(r)]))
        return np.stack(xs)

    a, b, c = trajectory(5), trajectory(5), trajectory(6)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("batch", [1, 8])
def test_jit_vmap_step_shapes(sc, batch):
    keys = jax.random.split(jax.random.key(0), batch)
    obs, state = jax.jit(jax.vmap(merge.reset, in_axes=(0, None)))(keys, sc)
    assert obs.shape == (batch, 6, 8, 5) and obs.dtype == jnp.float32
    actions = jnp.ones((batch, 6), jnp.int32)
    obs, state, reward, done, info = jax.jit(jax.vmap(merge.step, in_axes=(0, 0, 0, None)))(
        keys, state, actions, sc
    )
    assert obs.shape == (batch, 6, 8, 5)
    assert reward.shape == (batch, 6) and done.shape == (batch,)
    assert info["action_mask"].shape == (batch, 6, 5) and info["reward_terms"].shape == (batch, 6, 5)
    assert state.traffic.x.shape == (batch, 12)


def test_observation_rows(sc):
    avs = [(100.0, 0, 25.0), (110.0, 1, 20.0)]
    state = merge.state_from_vehicles(sc, avs, hdvs=[(130.0, 0, 22.0), (400.0, 0, 20.0)])
    obs = np.asarray(merge.observe(jax.random.key(0), state, sc)[0])
    ego, first = obs[0, 0], obs[0, 1]
    assert ego.tolist() == pytest.approx([1.0, 100 / 200, 0.0, 25 / 80, 0.0])
    # nearest first: AV 1 (dx 10, dy 4), then the HDV at 130; the HDV at 400 is out of range
    assert first.tolist() == pytest.approx([1.0, 10 / 200, 4 / 12, -5 / 80, 0.0])
    assert obs[0, 2].tolist() == pytest.approx([1.0, 30 / 200, 0.0, -3 / 80, 0.0])
    assert (obs[0, 3:] == 0).all() and (obs[2:] == 0).all()


def test_merge_env_validates_actions(sc):
    env = MergeEnv()
    _, state = env.reset(jax.random.key(0))
    with pytest.raises(ScenarioError, match="allowed: 0..4"):
        env.step(jax.random.key(1), state, np.array([1, 1, 5, 1, 1, 1]))
    with pytest.raises(ScenarioError, match="expected"):
        env.step(jax.random.key(1), state, np.array([1, 1]))
    with pytest.raises(ScenarioError, match="AV and"):
        merge.state_from_vehicles(sc, avs=[(0.0, 0, 20.0)] * 7)


def test_autoreset_keeps_final_obs_and_episode_stats(sc):
    solo = sc.with_overrides(**SOLO)
    _, state = wrappers.reset(jax.random.key(0), solo)
    step = jax.jit(wrappers.step)
    total = 0.0
    for t in range(100):
        obs, state, _, done, info = step(jax.random.key(t), state, jnp.array([IDLE]), solo)
        total += float(info["mean_reward"])
        if bool(done):
            break
    ep = info["episode"]
    assert bool(ep["done"]) and int(ep["length"]) == t + 1
    assert float(ep["return"]) == pytest.approx(total, rel=1e-5)
    assert int(state.env.t) == 0  # a fresh episode started
    assert not np.array_equal(np.asarray(info["final_obs"]), np.asarray(obs))
