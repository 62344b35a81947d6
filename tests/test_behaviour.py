import math

import jax
import numpy as np
import pytest

from camappo.envs import merge
from camappo.sim import behaviour
from camappo.sim.traffic import frame


def idm(sc, v, v0, gap=None, v_lead=None):
    has = gap is not None
    return float(behaviour.idm_acceleration(
        sc, np.float32(v), np.float32(v0), has, np.float32(gap or 1.0), np.float32(v - (v_lead or 0.0))
    ))


def test_idm_free_road(sc):
    # a = 3 (1 - (v / v0)^4), v0 = min(target, 20 m/s speed limit)
    assert idm(sc, 10.0, 25.0) == pytest.approx(3 * (1 - (10 / 20) ** 4))
    assert idm(sc, 20.0, 26.0) == pytest.approx(0.0, abs=1e-6)
    assert idm(sc, 15.0, 18.0) == pytest.approx(3 * (1 - (15 / 18) ** 4), rel=1e-5)


def test_idm_leader_cases(sc):
    # d* = 10 + 1.5 v + v dv / (2 sqrt(15)); a = free - 3 (d* / d)^2
    free = 3 * (1 - (10 / 20) ** 4)
    assert idm(sc, 10.0, 25.0, gap=30.0, v_lead=10.0) == pytest.approx(free - 3 * (25 / 30) ** 2, rel=1e-5)
    d_star = 25 + 10 * 5 / (2 * math.sqrt(15))
    assert idm(sc, 10.0, 25.0, gap=30.0, v_lead=5.0) == pytest.approx(free - 3 * (d_star / 30) ** 2, rel=1e-5)
    # an approaching leader close ahead brakes hard
    assert idm(sc, 25.0, 25.0, gap=12.0, v_lead=15.0) < -6.0


def _hdv_frame(sc, avs, hdvs, timer=2.0):
    state = merge.state_from_vehicles(sc, avs, hdvs)
    tr = state.traffic._replace(timer=state.traffic.timer.at[:].set(timer))
    return frame(sc, tr, merge.is_av_mask(sc))


def test_mobil_changes_lane_behind_a_slow_leader(sc):
    # HDV at 20 m/s 15 m behind a 10 m/s HDV on lane 0; lane 1 empty: a big gain, no follower.
    tr = _hdv_frame(sc, avs=[(500.0, 1, 25.0)], hdvs=[(100.0, 0, 20.0), (115.0, 0, 10.0)])
    h = sc.max_avs
    assert int(tr.target_lane[h]) == 1
    assert float(tr.timer[h]) == pytest.approx(sc.dt)  # the decision reset the timer
    # the slow leader has nobody in front: free road, it keeps its lane
    assert int(tr.target_lane[h + 1]) == 0


def test_mobil_refuses_unsafe_braking(sc):
    # Same, but an AV 5 m behind on lane 1 would have to brake far more than 9 m/s^2.
    tr = _hdv_frame(sc, avs=[(95.0, 1, 25.0)], hdvs=[(100.0, 0, 20.0), (115.0, 0, 10.0)])
    assert int(tr.target_lane[sc.max_avs]) == 0


def test_mobil_waits_for_its_timer(sc):
    tr = _hdv_frame(sc, avs=[(500.0, 1, 25.0)], hdvs=[(100.0, 0, 20.0), (115.0, 0, 10.0)], timer=0.5)
    assert int(tr.target_lane[sc.max_avs]) == 0


def test_hdv_on_merge_lane_merges_into_a_gap(sc):
    tr = _hdv_frame(sc, avs=[(200.0, 1, 25.0)], hdvs=[(380.0, 2, 20.0)])
    assert int(tr.target_lane[sc.max_avs]) == 1


def test_hdvs_alone_do_not_crash(sc):
    """IDM + MOBIL traffic without AVs interfering stays collision-free for an episode."""
    small = sc.with_overrides(av_count=(1, 1))
    step = jax.jit(merge.step)
    for seed in range(4):
        _, state = merge.reset(jax.random.key(seed), small)
        # park the single AV far ahead out of everybody's way
        tr = state.traffic
        state = state.replace(traffic=tr._replace(x=tr.x.at[0].set(5000.0)))
        for _ in range(100):
            _, state, _, _, _ = step(jax.random.key(1), state, np.ones(1, np.int32), small)
        crashed = np.asarray(state.traffic.crashed & state.traffic.present)
        assert not crashed.any(), f"seed {seed}: HDVs crashed"
