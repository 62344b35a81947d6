import jax
import numpy as np

from camappo.scenario import LANE_MAIN_0, LANE_MAIN_1, LANE_RAMP
from camappo.sim.spawn import spawn


def test_spawn_rules_over_many_keys(sc):
    n = 400
    sp = jax.jit(jax.vmap(lambda k: spawn(k, sc)))(jax.random.split(jax.random.key(0), n))
    x, y, lane, present = map(np.asarray, (sp.x, sp.y, sp.lane, sp.present))
    speed, n_avs, n_hdvs = np.asarray(sp.speed), np.asarray(sp.n_avs), np.asarray(sp.n_hdvs)
    a = sc.max_avs
    # counts uniform over 4..6, and the present masks agree with them
    assert set(n_avs.tolist()) == {4, 5, 6} and set(n_hdvs.tolist()) == {4, 5, 6}
    assert (present[:, :a].sum(1) == n_avs).all() and (present[:, a:].sum(1) == n_hdvs).all()
    for counts in (n_avs, n_hdvs):
        freq = np.bincount(counts, minlength=7)[4:] / n
        assert np.all(np.abs(freq - 1 / 3) < 0.08)
    # AV 0 on the first straight, AV 1 on the second, the others on the ramp
    assert (lane[:, 0] == LANE_MAIN_0).all() and (lane[:, 1] == LANE_MAIN_1).all()
    assert (lane[:, 2:a][present[:, 2:a]] == LANE_RAMP).all()
    # positions: a slot of the vehicle's lane +- 1.5 m, y on the lane centre, speed in [25, 27]
    main_slots, ramp_slots = np.array(sc.main_spawn_slots), np.array(sc.ramp_spawn_slots)
    for b in range(n):
        for i in np.flatnonzero(present[b]):
            slots = ramp_slots if lane[b, i] == LANE_RAMP else main_slots
            assert np.min(np.abs(slots - x[b, i])) <= 1.5 + 1e-4
            assert y[b, i] == {0: 0.0, 1: 4.0, 2: 14.5}[int(lane[b, i])]
    assert (speed[present] >= 25.0).all() and (speed[present] <= 27.0).all()
    # no two vehicles share a slot: same lane means >= 40 - 3 m apart
    for b in range(n):
        idx = np.flatnonzero(present[b])
        for L in range(3):
            xs = np.sort(x[b, idx[lane[b, idx] == L]])
            assert (np.diff(xs) >= 37.0 - 1e-4).all()
    # HDVs spread over all three lanes: per-lane counts differ by at most one
    for b in range(n):
        hl = lane[b, a:][present[b, a:]]
        counts = np.bincount(hl, minlength=3)
        assert counts.max() - counts.min() <= 1


def test_spawn_is_deterministic_per_key(sc):
    a = spawn(jax.random.key(7), sc)
    b = spawn(jax.random.key(7), sc)
    c = spawn(jax.random.key(8), sc)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.speed, b.speed)
    assert not np.array_equal(a.x, c.x)
