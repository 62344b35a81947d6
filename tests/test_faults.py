"""Persistent observation faults (camappo.sim.attack.persist): correlated noise, a bias, missing
detections and stale observations, against Eq. 13 and hand-built cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camappo.envs import merge, wrappers
from camappo.envs.single import make_core
from camappo.scenario import ATTACK_ALL, ATTACK_FIRST, ATTACK_SECOND, Scenario, ScenarioError
from camappo.sim import attack

A, N = 2, 4  # two observers, four rows each (the observer, three others)


def _rows(value=0.0):
    """[A, N, 5] rows, all present, features ``value``."""
    return jnp.zeros((A, N, 5)).at[..., 0].set(1.0).at[..., 1:].set(value)


def _ids(*others):
    """[A, N]: row 0 the observer itself, then the vehicle slots ``others`` (per observer)."""
    return jnp.array([[a] + list(o) for a, o in enumerate(others)], jnp.int32)


def _small(sc):
    """``sc`` with A AV slots and rows of N vehicles, as the hand-built rows."""
    return sc.replace(av_count=(A, A), hdv_count=(4, 4), obs_vehicles=N)


def _run(sc, obs_seq, ids_seq, attacked, key=0, k=5.0, target=ATTACK_ALL):
    """The perturbed rows of a sequence of decisions, the fault state carried between them."""
    sc = _small(sc)
    fault = attack.init_fault(sc, jax.random.key(key + 1000))
    out = []
    for t, (obs, ids) in enumerate(zip(obs_seq, ids_seq)):
        o, fault, _ = attack.persist(sc, jax.random.key(key * 1000 + t), obs, ids, fault,
                                  jnp.asarray(attacked), k, target, t == 0)
        out.append(np.asarray(o))
    return np.stack(out)


def test_correlated_noise_at_correlation_zero_is_eq13_bit_for_bit():
    # the same episodes, keys and actions: every observation of every AV is the same bits
    base = Scenario().replace(attack_k=5.0, attack_target=ATTACK_FIRST)
    corr = base.replace(attack_kind="correlated", attack_correlation=0.0)

    def episode(sc):
        def body(carry, key):
            obs, state = carry
            obs, state, _, _, _ = wrappers.step(key, state, jnp.ones(sc.max_avs, jnp.int32), sc)
            return (obs, state), obs

        first = wrappers.reset(jax.random.key(4), sc)
        return jax.lax.scan(body, first, jax.random.split(jax.random.key(5), 30))[1]

    gauss, zero = jax.jit(episode, static_argnums=0)(base), jax.jit(episode, static_argnums=0)(corr)
    assert np.array_equal(np.asarray(gauss), np.asarray(zero))
    assert not np.array_equal(np.asarray(gauss)[:, 0], np.asarray(gauss)[:, 1])  # it attacks


@pytest.mark.parametrize("rho", [0.5, 0.9])
def test_correlated_noise_keeps_eq13s_marginal_and_its_lag_correlation(rho):
    sc = _small(Scenario().replace(attack_kind="correlated", attack_correlation=rho))
    obs, ids = _rows(), _ids([2, 3, 4], [0, 3, 5])

    def episode(key):
        fault = attack.init_fault(sc, jax.random.fold_in(key, 99))
        out = []
        for t in range(4):
            o, fault, _ = attack.persist(sc, jax.random.fold_in(key, t), obs, ids, fault,
                                      jnp.array([True, False]), 5.0, ATTACK_FIRST, t == 0)
            out.append(o)
        return jnp.stack(out)

    d = np.asarray(jax.jit(jax.vmap(episode))(jax.random.split(jax.random.key(0), 4000)))
    u = d[:, :, 0, :, 1:] / (5.0 * np.array(sc.attack_sigma))  # [E, T, N, 4] in sigma units
    assert np.allclose(u.std(axis=(0, 2)), 1.0, atol=0.04)  # K N(0, sigma^2) at every decision
    lag = np.mean(u[:, 1:] * u[:, :-1]) / np.mean(u[:, 1:] ** 2)
    assert abs(lag - rho) < 0.03
    assert (d[:, :, 1] == np.asarray(obs[1])).all() and (d[..., 0] == 1).all()  # AV 1 clean


def test_a_bias_follows_its_vehicle_from_row_to_row_for_the_whole_episode():
    sc = Scenario().replace(attack_kind="bias")
    # AV 0 sees vehicles 2, 3, 4, then the same ones in another order, then 4 alone
    ids = [_ids([2, 3, 4], [0, 3, 5]), _ids([4, 2, 3], [0, 3, 5]), _ids([4, -1, -1], [0, 3, 5])]
    obs = [_rows(), _rows(), _rows().at[0, 2:, 0].set(0.0)]
    d = _run(sc, obs, ids, [True, False])[..., 1:]  # [T, A, N, 4]
    assert np.array_equal(d[1, 0, 1], d[0, 0, 3]) and np.array_equal(d[1, 0, 2], d[0, 0, 1])
    assert np.array_equal(d[2, 0, 1], d[0, 0, 3])  # vehicle 4's offset, wherever it is seen
    assert np.array_equal(d[2, 0, 0], d[0, 0, 0])  # the observer's own offset stays too
    assert (d[2, 0, 2:] == 0).all()  # rows of nobody stay zero
    assert (np.abs(d[0, 0]) > 0).all() and (d[:, 1] == 0).all()


def test_missing_detections_keep_their_share_and_run_length_for_the_attacked_avs_only():
    share, run = 0.3, 4.0
    sc = _small(Scenario().replace(attack_kind="missing", attack_drop=share,
                                   attack_drop_run=run))

    def episode(key):
        def body(fault, t):
            gone, fault = attack.hidden(sc, jax.random.fold_in(key, t), fault,
                                        jnp.array([True, False]), 5.0, ATTACK_FIRST)
            return fault, gone

        return jax.lax.scan(body, attack.init_fault(sc, jax.random.fold_in(key, 99)),
                            jnp.arange(200))[1]

    gone = np.asarray(jax.jit(jax.vmap(episode))(jax.random.split(jax.random.key(1), 200)))
    mine = gone[:, :, 0]  # [E, T, V] what AV 0 misses
    assert abs(mine.mean() - share) < 0.02
    starts = (mine[:, 1:] & ~mine[:, :-1]).sum()
    assert abs(mine[:, 1:].sum() / starts - run) < 0.25  # mean run ~ attack_drop_run decisions
    assert not gone[:, :, 1].any()  # AV 1 is not attacked


def test_a_missing_vehicle_leaves_the_object_list_and_the_next_nearest_takes_its_row():
    sc = Scenario().replace(attack_kind="missing", attack_k=5.0, attack_target=ATTACK_FIRST,
                            av_count=(1, 1), hdv_count=(3, 3), obs_vehicles=3)
    state = merge.state_from_vehicles(sc, [(100.0, 0, 20.0)],
                                      hdvs=[(120.0, 0, 20.0), (140.0, 0, 20.0), (170.0, 0, 20.0)])
    clean, _ = merge.observe(jax.random.key(0), state, sc.replace(attack_k=0.0))
    # the HDV 20 m ahead (slot 1) is missed: the HDVs 40 m and 70 m ahead fill the two rows
    state = state.replace(fault=state.fault.replace(missing=jnp.array([[False, True, False, False]])))
    sc = sc.replace(attack_drop_run=1e9)  # it stays missed
    obs, after = merge.observe(jax.random.key(0), state, sc)
    x = np.asarray(obs[0, 1:, 1]) * sc.obs_range[0]
    assert np.allclose(np.asarray(clean[0, 1:, 1]) * sc.obs_range[0], [20.0, 40.0], atol=1e-3)
    assert np.allclose(x, [40.0, 70.0], atol=1e-3) and (np.asarray(obs[0, :, 0]) == 1).all()
    assert np.array_equal(obs[0, 0], clean[0, 0])  # its own row is its own
    assert bool(after.fault.missing[0, 1])


def test_stale_observations_lag_by_the_delay_from_the_first_observation_on():
    sc = Scenario().replace(attack_kind="stale", attack_delay=2)
    ids = [_ids([2, 3, 4], [0, 3, 5])] * 5
    seq = [_rows(float(t)) for t in range(5)]
    out = _run(sc, seq, ids, [False, True])[..., 1]  # x of every row: the decision it came from
    assert out[:, 1, 0].tolist() == [0.0, 0.0, 0.0, 1.0, 2.0]  # AV 1: t - 2, the first at first
    assert out[:, 0, 0].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]  # AV 0: now
    # nobody attacked (K = 0): the rows as they are, the state untouched
    assert _run(sc, seq, ids, [False, True], k=0.0)[:, 1, 0, 1].tolist() == [0, 1, 2, 3, 4]
    # their time stamp: AV 1's rows are t - max(t - 2, 0) decisions old; nobody's at K = 0 or
    # under another kind
    age = lambda s, k: [attack.age(s, t, jnp.array([False, True]), k, ATTACK_ALL).tolist()  # noqa: E731
                        for t in range(5)]
    assert age(sc, 5.0) == [[0, 0], [0, 1], [0, 2], [0, 2], [0, 2]]
    assert age(sc, 0.0) == age(sc.replace(attack_kind="bias"), 5.0) == [[0, 0]] * 5


def test_a_stale_view_carries_its_age_where_the_cross_check_shows_no_disagreement(jstep):
    # every AV stale: all views are equally old, so they agree; only the time stamp tells
    sc = Scenario().replace(attack_kind="stale", attack_delay=3, attack_k=5.0,
                            attack_target=ATTACK_ALL, v2v_check=True)
    obs, state = merge.reset(jax.random.key(4), sc)
    ages, diffs = [], []
    for t in range(5):
        ages.append(np.asarray(obs[:, 0, 11]))
        diffs.append(np.abs(np.asarray(obs[..., 6:10])).max())
        obs, state, _, _, _ = jstep(jax.random.key(20 + t), state, jnp.ones(sc.max_avs, jnp.int32), sc)
    present = np.asarray(state.traffic.present[:sc.max_avs])
    assert present.sum() >= 2
    assert [a[present].tolist() for a in ages] == [[d] * present.sum() for d in (0, 1, 2, 3, 3)]
    assert max(diffs) < 1e-5 and all((a[~present] == 0).all() for a in ages)


@pytest.mark.parametrize("kind", ["correlated", "bias", "missing", "stale"])
def test_every_fault_changes_only_the_attacked_avs_input_in_the_environment(kind, jstep):
    sc = Scenario().replace(attack_kind=kind, attack_k=5.0, attack_target=ATTACK_SECOND)
    clean = sc.replace(attack_k=0.0)
    actions = jnp.ones(sc.max_avs, jnp.int32)
    seen = []
    for s in (clean, sc):
        obs, state = merge.reset(jax.random.key(3), s)
        frames = [np.asarray(obs)]
        for t in range(6):
            obs, state, _, _, _ = jstep(jax.random.key(10 + t), state, actions, s)
            frames.append(np.asarray(obs))
        seen.append(np.stack(frames))
    a, b = seen
    assert not np.array_equal(a[:, 1], b[:, 1])
    assert np.array_equal(np.delete(a, 1, axis=1), np.delete(b, 1, axis=1))


def test_the_highway_env_backend_carries_a_stale_observation_as_the_fast_one():
    sc = Scenario().replace(attack_kind="stale", attack_delay=3, attack_k=5.0,
                            attack_target=ATTACK_FIRST)
    for backend in ("jax", "highway-env"):
        core = make_core(backend, sc)
        first, _ = core.reset(seed=2)
        obs = [core.step(np.ones(sc.max_avs, np.int32))[0] for _ in range(4)]
        assert all(np.array_equal(o[0], first[0]) for o in obs[:3]), backend  # decisions 1-3
        assert not np.array_equal(obs[3][0], first[0]) and not np.array_equal(obs[0][1], first[1])


@pytest.mark.parametrize("field, value, allowed", [
    ("attack_correlation", 1.5, r"\[0, 1\]"), ("attack_drop", 1.0, r"\[0, 1\)"),
    ("attack_drop_run", 0.5, ">= 1"), ("attack_delay", 0, ">= 1"), ("attack_kind", "lag", "stale")])
def test_fault_fields_are_checked(field, value, allowed):
    with pytest.raises(ScenarioError, match=f"{field}.*{allowed}"):
        Scenario().replace(**{field: value})


# -- cooperative perception (Scenario.v2v_fusion) ----------------------------------------------
from camappo.sim import observation  # noqa: E402


def test_fusion_takes_the_median_of_every_avs_estimate_of_a_vehicle_by_hand():
    # AV 0 sees itself at x 104 (true 100), AV 1 at +8 (true +10), the HDV at +26 (true +20);
    # AV 1 sees itself at 110, AV 0 at -10 and the HDV at +10, all true
    rows = np.zeros((2, 3, 5), np.float32)
    rows[..., 0] = 1.0
    rows[0, :, 1] = [104.0, 8.0, 26.0]
    rows[1, :, 1] = [110.0, -10.0, 10.0]
    ids = jnp.array([[0, 1, 2], [1, 0, 2]])
    sc = Scenario().replace(obs_vehicles=3)
    out = np.asarray(observation.fuse(sc, jnp.asarray(rows), ids, 3))
    # fused absolute x (two observers: the median is the mean): AV 0 (104 + 100) / 2 = 102,
    # AV 1 (110 + 112) / 2 = 111, the HDV (130 + 120) / 2 = 125
    assert out[0, :, 1].tolist() == [102.0, 9.0, 23.0]
    assert out[1, :, 1].tolist() == [111.0, -9.0, 14.0]
    assert (out[..., 0] == 1).all() and (out[..., 2:] == 0).all()


def test_fusion_leaves_clean_observations_as_they_are_and_shrinks_one_avs_noise():
    base = Scenario().replace(attack_target=ATTACK_FIRST)
    keys = jax.random.split(jax.random.key(0), 300)
    reset = jax.jit(jax.vmap(merge.reset, in_axes=(0, None)), static_argnums=1)
    clean, state = reset(keys, base)
    fused, _ = reset(keys, base.replace(v2v_fusion=True))
    np.testing.assert_allclose(np.asarray(fused), np.asarray(clean), atol=1e-5)
    truth = np.asarray(clean)[:, 0, 1:, 1]  # AV 0's x of the others, normalised
    errors = []
    for fuse in (False, True):
        noisy, _ = reset(keys, base.replace(attack_k=5.0, v2v_fusion=fuse))
        both = np.asarray(noisy)[:, 0, 0, 0] > 0  # episodes where AV 0 is present
        errors.append(np.abs(np.asarray(noisy)[:, 0, 1:, 1] - truth)[both].mean())
    assert errors[1] < 0.6 * errors[0]  # the teammates' clean views pull AV 0's toward truth


# -- cross-checked perception (Scenario.v2v_check) ---------------------------------------------
def _three_views():
    """Three AVs' rows (x only, physical) and ids: AV 0 sees itself at 104, AV 1 at +8, HDV 3 at
    +26 and HDV 4 at +40; AV 1 sees itself at 110, AV 0 at -10, HDV 3 at +10 (its last row
    empty); AV 2 sees itself at 200 and HDV 3 at -75."""
    rows = np.zeros((3, 4, 5), np.float32)
    rows[0, :, :2] = [[1, 104], [1, 8], [1, 26], [1, 40]]
    rows[1, :3, :2] = [[1, 110], [1, -10], [1, 10]]
    rows[2, :2, :2] = [[1, 200], [1, -75]]
    ids = jnp.array([[0, 1, 3, 4], [1, 0, 3, -1], [2, 3, -1, -1]])
    return jnp.asarray(rows), ids


def test_the_cross_check_is_each_estimate_minus_the_teammates_mean_by_hand():
    rows, ids = _three_views()
    sc = Scenario().replace(obs_vehicles=4)
    out = np.asarray(observation.check(sc, rows, ids, 5, jnp.array([0, 3, 0])))
    assert out.shape == (3, 4, 12)
    np.testing.assert_array_equal(out[..., :5], np.asarray(rows))  # the AV keeps its own rows
    # absolute x: AV 0 sees 104, 112, 130, 144; AV 1 110, 100, 120; AV 2 200, 125. HDV 3 by
    # AV 0: 130 - (120 + 125) / 2 = 7.5 m; by AV 2: 125 - (130 + 120) / 2 = 0; nobody else
    # sees HDV 4 or AV 2. Divided by the x range 200 m.
    checked = [[1, 1, 1, 0], [1, 1, 1, 0], [0, 1, 0, 0]]
    dx = np.array([[4, 2, 7.5, 0], [-2, -4, -7.5, 0], [0, 0, 0, 0]]) / 200.0
    assert out[..., 5].tolist() == checked
    np.testing.assert_allclose(out[..., 6], dx, atol=1e-7)
    assert (out[..., 7:10] == 0).all()  # y, vx, vy agree everywhere
    # unseen (row 0): AV 0's rows are full, reaching 40 m; AV 2 (200, 96 m away) is beyond.
    # AV 1 has an empty row, so its whole range counts: AV 2 (90 m) and HDV 4 (144, 34 m).
    # AV 2: AV 0 (96 m), AV 1 (the mean of 112 and 110, 89 m) and HDV 4 (56 m).
    assert out[..., 10].tolist() == [[0, 0, 0, 0], [2, 0, 0, 0], [3, 0, 0, 0]]
    assert out[..., 11].tolist() == [[0, 0, 0, 0], [3, 0, 0, 0], [0, 0, 0, 0]]  # AV 1's age


def test_the_cross_check_is_silent_without_attack_and_shows_a_bias_on_one_view():
    base = Scenario().replace(attack_target=ATTACK_FIRST, v2v_check=True)
    keys = jax.random.split(jax.random.key(3), 200)
    reset = jax.jit(jax.vmap(merge.reset, in_axes=(0, None)), static_argnums=1)
    paper, _ = reset(keys, base.replace(v2v_check=False))
    clean, _ = reset(keys, base)
    clean, paper = np.asarray(clean), np.asarray(paper)
    np.testing.assert_array_equal(clean[..., :5], paper)
    assert clean[..., 5].mean() > 0.2  # teammates often see the same vehicles
    assert np.abs(clean[..., 6:]).max() < 1e-5  # and agree on them, and miss nobody
    missing, _ = reset(keys, base.replace(attack_kind="missing", attack_k=5.0))
    unseen = np.asarray(missing)[:, :, 0, 10]
    assert unseen[:, 0].mean() > 0.5 and (unseen[:, 1:] == 0).all()  # only AV 0 misses some
    biased, _ = reset(keys, base.replace(attack_kind="bias", attack_k=5.0))
    biased = np.asarray(biased)
    scale = np.asarray(observation.feature_scale(base))[1:5]
    seen = biased[:, 0, :, 5] > 0  # AV 0's rows of vehicles a teammate sees too
    assert seen.sum() > 100 and (np.abs(biased[:, 0, :, 6:10])[seen] > 0).all()
    # the clean teammates' mean is the truth: AV 0's estimate minus its difference restores it
    own = np.asarray(observation.absolute(biased[:, 0, :, :5] * np.r_[1.0, scale]))
    truth = np.asarray(observation.absolute(paper[:, 0] * np.r_[1.0, scale]))
    np.testing.assert_allclose((own - biased[:, 0, :, 6:10] * scale)[seen], truth[seen],
                               rtol=1e-4, atol=1e-2)


def test_an_adaptive_attack_sees_the_disagreement_it_causes():
    # a victim that reads only the cross-check: its action changes only through the
    # disagreement, so MAD moves it only if the attack differentiates through the check
    rows, ids = _three_views()
    sc = Scenario().replace(obs_vehicles=4, attack_kind="mad", attack_steps=10)
    mask = jnp.ones((3, 5), bool)

    def victim(o):
        assert o.shape == (3, 4, 12)  # the checked input, not the paper's five columns
        return jnp.zeros((3, 5)).at[:, 0].set(50.0 * o[:, 2, 6]), jnp.zeros(3)

    view = lambda r: observation.normalise(sc, observation.check(sc, r, ids, 5))  # noqa: E731
    attacked = jnp.array([True, False, False])
    seen = attack.adaptive(sc, jax.random.key(0), rows, attacked, 5.0, victim, mask, view=view)
    f = attack.objective(sc, "mad", victim, rows, mask, view=view)
    assert float(f(seen)[0]) > 0.5  # AV 0's action distribution moved
    assert (np.asarray(seen)[1:] == np.asarray(rows)[1:]).all()  # the others' rows are clean


# -- repaired perception (Scenario.v2v_repair) --------------------------------------------------
def _line(shift=0.0):
    """Three AVs in a line at x = 100, 110, 120 and HDV 3 at 130, each seeing the other three
    (x only, physical); AV 0's every estimate ``shift`` m off (its row 0)."""
    rows = np.zeros((3, 4, 5), np.float32)
    rows[..., 0] = 1.0
    rows[0, :, 1] = [100 + shift, 10, 20, 30]
    rows[1, :, 1] = [110, -10, 10, 20]
    rows[2, :, 1] = [120, -10, 10, -20]
    ids = jnp.array([[0, 1, 2, 3], [1, 0, 2, 3], [2, 1, 3, 0]])
    return jnp.asarray(rows), ids


def test_repair_replaces_the_outvoted_view_by_the_trusted_teammates_estimates():
    sc = Scenario().replace(obs_vehicles=4)
    clean, ids = _line()
    rows, _ = _line(shift=30.0)  # 3 sigma in x: AV 0 disagrees with both teammates
    est, sees = observation.estimates(rows, ids, 4)
    assert np.asarray(observation.trusted(sc, est, sees)).tolist() == [False, True, True]
    out = np.asarray(observation.repair(sc, rows, ids, 4))
    np.testing.assert_allclose(out, np.asarray(clean), atol=1e-5)  # AV 0: 100, +10, +20, +30
    # below the threshold (0.5 sigma = 5 m in x) nobody is outvoted and nothing changes
    near, _ = _line(shift=4.0)
    np.testing.assert_array_equal(np.asarray(observation.repair(sc, near, ids, 4)), near)
    # old rows are not trusted, even when they agree
    est, sees = observation.estimates(clean, ids, 4)
    assert np.asarray(observation.trusted(sc, est, sees, jnp.array([0, 2, 0]))).tolist() == [
        True, False, True]


def test_a_lone_disagreeing_pair_loses_both_and_keeps_its_rows():
    sc = Scenario().replace(obs_vehicles=4)
    rows, ids = _line(shift=30.0)
    rows = rows.at[2].set(0.0)  # AV 2 absent: AVs 0 and 1 disagree, nobody can tell who is right
    ids = ids.at[2].set(-1)
    est, sees = observation.estimates(rows, ids, 4)
    assert np.asarray(observation.trusted(sc, est, sees)).tolist() == [False, False, True]
    np.testing.assert_array_equal(np.asarray(observation.repair(sc, rows, ids, 4)), rows)


def test_repair_restores_one_biased_view_and_leaves_the_teammates_clean():
    base = Scenario().replace(attack_target=ATTACK_FIRST, v2v_check=True, v2v_repair=True)
    keys = jax.random.split(jax.random.key(3), 200)
    reset = jax.jit(jax.vmap(merge.reset, in_axes=(0, None)), static_argnums=1)
    clean, _ = reset(keys, base)
    biased, _ = reset(keys, base.replace(attack_kind="bias", attack_k=5.0))
    clean, biased = np.asarray(clean), np.asarray(biased)
    np.testing.assert_allclose(biased[:, 1:, :, :5], clean[:, 1:, :, :5], atol=1e-5)
    seen = biased[:, 0, :, 5] > 0  # AV 0's rows of vehicles a teammate sees too
    assert (np.abs(biased[:, 0, :, 6:10])[seen] > 0).all()  # the check compares the raw views
    restored = np.abs(biased[:, 0, :, :5] - clean[:, 0, :, :5]).max(-1) < 1e-4
    assert restored[seen].mean() > 0.9  # unless AV 0 and one teammate alone disagree
    # without repair the biased AV's rows are off
    plain, _ = reset(keys, base.replace(attack_kind="bias", attack_k=5.0, v2v_repair=False))
    assert (np.abs(np.asarray(plain)[:, 0, :, :5] - clean[:, 0, :, :5]).max(-1) < 1e-4)[
        seen].mean() < 0.01


def test_an_adaptive_attack_on_an_outvoted_view_reaches_the_policy_repaired():
    # a victim that reads AV 0's row of HDV 3, which both teammates also see: every
    # perturbation beyond the threshold is outvoted and repaired away, so MAD cannot move it
    clean, ids = _line()
    sc = Scenario().replace(obs_vehicles=4, attack_kind="mad", attack_steps=10,
                            v2v_repair=True)
    mask = jnp.ones((3, 5), bool)

    def victim(o):
        return jnp.zeros((3, 5)).at[:, 0].set(50.0 * o[:, 3, 1]), jnp.zeros(3)

    attacked = jnp.array([True, False, False])
    for repaired, moved in ((True, False), (False, True)):
        view = lambda r: observation.normalise(  # noqa: E731
            sc, observation.perceive(sc.replace(v2v_repair=repaired), r, ids))
        seen = attack.adaptive(sc, jax.random.key(0), clean, attacked, 5.0, victim, mask,
                               view=view)
        f = attack.objective(sc, "mad", victim, clean, mask, view=view)
        assert (float(f(seen)[0]) > 0.5) == moved, repaired


def test_an_unshared_attack_moves_only_the_rows_no_teammate_observes():
    clean, ids = _line()
    ids = ids.at[0, 3].set(4)  # AV 0's last row: a vehicle nobody else sees
    free = observation.shared(ids, observation.estimates(clean, ids, 5)[1])
    assert np.asarray(free).tolist() == [[True, True, True, False], [True] * 4,
                                         [True] * 4]
    sc = Scenario().replace(obs_vehicles=4, attack_kind="mad", attack_steps=10)
    mask = jnp.ones((3, 5), bool)

    def victim(o):  # reads every row of AV 0
        return jnp.zeros((3, 5)).at[:, 0].set(50.0 * jnp.sum(o[:, :, 1], -1)), jnp.zeros(3)

    attacked = jnp.array([True, False, False])
    seen = np.asarray(attack.adaptive(sc, jax.random.key(0), clean, attacked, 5.0, victim, mask,
                                      free=~free))
    moved = np.abs(seen - np.asarray(clean)).max(-1)
    assert moved[0, 3] > 10.0 and (moved[0, :3] == 0).all() and (moved[1:] == 0).all()


@pytest.mark.parametrize("overrides, field", [
    ({"v2v_check": 1}, "v2v_check"),
    ({"v2v_check": True, "v2v_fusion": True}, "v2v_check"),
    ({"v2v_repair": "yes"}, "v2v_repair"),
    ({"v2v_repair": True, "v2v_fusion": True}, "v2v_repair"),
    ({"attack_unshared": 0}, "attack_unshared"),
])
def test_cross_check_fields_are_checked(overrides, field):
    with pytest.raises(ScenarioError, match=f"{field}=.*is invalid"):
        Scenario().replace(**overrides)
