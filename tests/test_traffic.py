"""Traffic modes and driver populations: spawn layouts, the default's bits, the drivers' draws,
both backends, the errors."""

import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camappo.envs import merge
from camappo.scenario import (
    DRIVER_POPULATIONS, LANE_RAMP, TRAFFIC_MODES, DriverType, Scenario, ScenarioError,
    traffic_overrides,
)
from camappo.sim import behaviour, road
from camappo.sim.spawn import spawn


def _spawns(sc, n=300, seed=0):
    sp = jax.jit(jax.vmap(lambda k: spawn(k, sc)))(jax.random.split(jax.random.key(seed), n))
    return jax.tree.map(np.asarray, sp)


@pytest.mark.parametrize("mode", list(TRAFFIC_MODES) + ["mixture"])
def test_each_modes_spawn_puts_every_vehicle_on_its_lane_without_overlap(mode):
    sc = Scenario().with_overrides(traffic=mode)
    sp = _spawns(sc)
    layouts = [TRAFFIC_MODES[mode]] if mode != "mixture" else list(TRAFFIC_MODES.values())
    lo = min(m.hdv_count[0] for m in layouts)
    hi = max(m.hdv_count[1] for m in layouts)
    assert set(sp.n_hdvs.tolist()) == set(range(lo, hi + 1))  # every count of the range drawn
    a = sc.max_avs
    for b in range(len(sp.x)):
        present = sp.present[b]
        idx = np.flatnonzero(present)
        x, y, lane = sp.x[b, idx], sp.y[b, idx], sp.lane[b, idx]
        # on its lane: the centre line there, and the lane the simulator assigns to that point
        assert np.allclose(y, road.lane_center_y(sc, lane, x), atol=1e-5)
        assert (np.asarray(road.closest_lane(sc, x, y, sp.heading[b, idx])) == lane).all()
        # one of its layout's slots (+- the spawn noise): the mixture's episode uses one mode's
        fits = []
        for m in layouts:
            if not m.hdv_count[0] <= sp.n_hdvs[b] <= m.hdv_count[1]:
                continue
            ok = True
            for xi, li in zip(x, lane):
                slots = np.asarray(m.ramp_spawn_slots if li == LANE_RAMP else m.main_spawn_slots)
                ok &= np.min(np.abs(slots - xi)) <= sc.spawn_position_noise + 1e-4
            fits.append(ok)
        assert any(fits)
        # no two vehicles of a lane overlap: at least a car length and a metre apart
        for li in range(3):
            xs = np.sort(x[lane == li])
            assert (np.diff(xs) >= sc.vehicle_length + 1.0).all()
        assert present[:a].sum() == sp.n_avs[b] and present[a:].sum() == sp.n_hdvs[b]


def test_the_densest_mode_has_at_least_ten_hdvs_and_the_mixture_draws_every_mode():
    assert TRAFFIC_MODES["congested"].hdv_count == (10, 12)
    sp = _spawns(Scenario().with_overrides(traffic="mixture"), n=400)
    for m in TRAFFIC_MODES.values():  # each mode's episodes in its share
        share = np.mean([m.hdv_count[0] <= n <= m.hdv_count[1] for n in sp.n_hdvs])
        assert abs(share - m.mixture_share) < 0.05, (m, share)
    assert sum(m.mixture_share for m in TRAFFIC_MODES.values()) == pytest.approx(1.0)


def _fingerprint(sc: Scenario) -> str:
    """Positions and speeds (to the mm), lanes and crashes after 40 decisions of scripted
    actions from 8 spawns."""
    step = jax.jit(merge.step, static_argnums=3)
    h = hashlib.sha256()
    for s in range(8):
        key = jax.random.key(s)
        state = merge.reset_state(key, sc)
        for t in range(40):
            state = step(jax.random.fold_in(key, t), state, (jnp.arange(sc.max_avs) + t) % 5,
                         sc)[1]
        tr = state.traffic
        h.update(np.round(np.asarray(tr.x, np.float64), 3).tobytes())
        h.update(np.round(np.asarray(tr.speed, np.float64), 3).tobytes())
        h.update(np.asarray(tr.lane, np.int32).tobytes())
        h.update(np.asarray(tr.crashed).tobytes())
    return h.hexdigest()[:16]


def test_the_paper_mode_is_the_default_and_todays_traffic():
    assert Scenario().with_overrides(traffic="paper") == Scenario()
    # recorded with the code before traffic modes and drivers existed (commit 9dc187b)
    assert _fingerprint(Scenario()) == "d4d04b6fd6ca92d8"


def test_mixed_drivers_draw_within_their_kinds_ranges_and_shares():
    sc = Scenario().with_overrides(hdv_drivers="mixed")
    sp = _spawns(sc, n=500)
    a = sc.max_avs
    v0, t, p = (getattr(sp, f)[:, a:].ravel() for f in ("desired_speed", "time_wanted",
                                                         "politeness"))
    kinds = DRIVER_POPULATIONS["mixed"]
    # the kinds' time gaps do not overlap: each draw names its kind
    kind = np.where(t >= 1.8, "cautious", np.where(t >= 1.2, "normal", "aggressive"))
    for name, d in kinds.items():
        m = kind == name
        assert abs(m.mean() - d.share) < 0.03, (name, m.mean())
        for values, (lo, hi) in ((v0[m], d.desired_speed), (t[m], d.time_wanted),
                                 (p[m], d.politeness)):
            assert values.min() >= lo - 1e-6 and values.max() <= hi + 1e-6
            if hi > lo:  # uniform: the mean in the middle, the range covered
                assert abs(values.mean() - (lo + hi) / 2) < 0.05 * (hi - lo) + 0.01
                assert values.max() - values.min() > 0.9 * (hi - lo)
    # AVs keep the constants; identical drivers are the Scenario's, v0 the spawn speed
    assert np.all(sp.time_wanted[:, :a] == sc.idm_time_wanted)
    plain = _spawns(Scenario(), n=50)
    assert np.array_equal(plain.desired_speed, plain.speed)
    assert np.all(plain.time_wanted == 1.5) and np.all(plain.politeness == 0.0)


def test_drivers_equal_to_the_constants_drive_as_identical_drivers(monkeypatch):
    # every HDV drawn with the Scenario's T and politeness and v0 = the lane limit (to which IDM
    # clips the spawn speed anyway): the per-vehicle path must give the identical traffic
    monkeypatch.setitem(DRIVER_POPULATIONS, "same",
                        {"one": DriverType(1.0, (20.0, 20.0), (1.5, 1.5), (0.0, 0.0))})
    assert _fingerprint(Scenario().with_overrides(hdv_drivers="same")) == "d4d04b6fd6ca92d8"


def test_a_longer_time_gap_brakes_harder_by_the_idm_formula(sc):
    speed, v0, gap, dv = 18.0, 20.0, 30.0, 2.0
    got = np.asarray(behaviour.idm_acceleration(sc, jnp.asarray([speed, speed]), v0, True, gap,
                                                dv, jnp.asarray([1.5, 2.5])))
    for acc, t in zip(got, (1.5, 2.5)):
        d_star = 10.0 + speed * t + speed * dv / (2 * np.sqrt(3.0 * 5.0))
        want = 3.0 * (1 - (speed / v0) ** 4) - 3.0 * (d_star / gap) ** 2
        assert acc == pytest.approx(want, rel=1e-5)
    assert got[1] < got[0]


def test_both_backends_agree_in_congested_traffic_with_mixed_drivers():
    from camappo.experiments import fidelity

    sc = Scenario().with_overrides(traffic="congested", hdv_drivers="mixed")
    initial = merge.initial_conditions(jax.random.key(3), sc)
    assert initial["present"][sc.max_avs:].sum() >= 10
    assert np.ptp(initial["time_wanted"][sc.max_avs:][initial["present"][sc.max_avs:]]) > 0.3
    fast = fidelity.rollout("jax", sc, initial, fidelity.idle)
    ref = fidelity.rollout("highway-env", sc, initial, fidelity.idle)
    row = fidelity.compare(fast, ref)
    assert row["within_tolerance"], row
    assert row["steps_compared"] >= 20


def test_unknown_modes_and_populations_are_refused_by_name():
    with pytest.raises(ScenarioError, match=r"traffic='jam' is invalid: allowed: sparse, paper"):
        traffic_overrides("jam")
    with pytest.raises(ScenarioError, match=r"traffic='jam' is invalid"):
        Scenario().with_overrides(traffic="jam")
    with pytest.raises(ScenarioError, match=r"hdv_drivers='wild' is invalid: allowed: identical"):
        Scenario(hdv_drivers="wild")
    # the mixture needs every mode's room: its HDV count cannot be narrowed below the densest
    with pytest.raises(ScenarioError, match=r"traffic='mixture' is invalid: the congested mode"):
        Scenario().with_overrides(traffic="mixture", hdv_count=(1, 9))


def test_the_command_line_and_the_constructors_take_the_mode(capsys):
    from camappo.cli import main
    from camappo.envs import parallel_env

    assert main(["plan", "--traffic", "jam", "--episodes", "1"]) == 2
    assert "traffic='jam' is invalid: allowed: sparse, paper, dense, congested, mixture" in \
        capsys.readouterr().err
    env = parallel_env(traffic="congested", hdv_drivers="mixed")
    assert env.params.hdv_count == (10, 12) and len(env.params.ramp_spawn_slots) == 8
    env.reset(seed=0)
    assert env.core.arrays()["present"][env.params.max_avs:].sum() >= 10
    import gymnasium as gym

    g = gym.make("camappo/MultiLaneMerge-v0", backend="jax", traffic="sparse")
    assert g.unwrapped.params.hdv_count == (1, 3)


def _eval(run, learner, mode, drivers, policy, success):
    r = {"success_rate": success, "avg_speed": 20.0, "collision_rate": 1 - success,
         "episodes": 1000}
    return {"run": run, "learner": learner, "traffic": mode, "drivers": drivers,
            "policy": policy, "results": {"ideal": r}}


def test_the_traffic_summary_gives_each_condition_its_mean_and_t_interval_over_seeds(tmp_path):
    from camappo.experiments import traffic as tf

    preset = tf.TrafficPreset(learners=(tf.Learner("A", ("a0", "a1", "a2"), trained=True),),
                              modes=("paper", "dense"), drivers=("identical",))
    evals = [_eval(f"a{i}", "A", "dense", "identical", "sample", s)
             for i, s in enumerate((0.90, 0.95, 1.00))]
    evals.append(_eval("a0", "A", "paper", "identical", "sample", 0.97))
    planner = {"traffic": "dense", "drivers": "identical", "episodes": 200, "planner": {},
               "wall_s": 1.0, "success_rate": 0.99, "success_rate_ci95_lo": 0.96,
               "success_rate_ci95_hi": 1.0}
    out = tf.summarize(str(tmp_path), preset, evals, [planner])
    rows = {(r["traffic"], r["scenario"]): r for r in out["rows"]}
    dense = rows[("dense", "ideal")]
    assert dense["success_rate"] == pytest.approx(0.95)
    # Student-t with 2 degrees of freedom: 4.303 x sd 0.05 / sqrt(3)
    assert dense["success_rate_ci95"] == pytest.approx(4.303 * 0.05 / 3 ** 0.5, rel=1e-3)
    assert dense["runs"] == ["a0", "a1", "a2"]
    assert rows[("paper", "ideal")]["success_rate_ci95"] is None  # one seed: no spread
    assert out["planner"][0]["traffic"] == "dense" and out["train_wall_s"] == {
        "A": [None, None, None]}
    md = tf.summary_markdown(out)
    assert "| planner (64 × 8, true state) | – | ideal | – | 0.990 [0.960, 1.000] |" in md
    assert "| A | sample | ideal | 0.97 (—) | 0.95 ± 0.12 |" in md


@pytest.mark.slow
def test_the_traffic_study_trains_the_mixture_evaluates_every_condition_and_resumes(
        tmp_path, monkeypatch):
    from camappo.experiments import evaluate
    from camappo.experiments import traffic as tf

    preset = tf.TrafficPreset(
        episodes=4, planner_episodes=2, mpc_plans=4, mpc_horizon=2,
        learners=(tf.Learner("MAPPO", ("results/trials/mappo_s0",)),
                  tf.Learner("mix", ("traffic-mixture_s0",), greedy=True, trained=True)),
        modes=("sparse", "congested"), train_steps=1024,
        train_overrides=("num_envs=8", "num_steps=16", "select_every=0", "select_min_speed=0",
                         "select_score=mean"))
    out = tf.traffic_study(str(tmp_path), preset, progress=False)
    with open(tmp_path / "trials" / "traffic-mixture_s0" / "config.json") as f:
        import json

        scenario = json.load(f)["scenario"]
    assert scenario["traffic"] == "mixture" and scenario["hdv_drivers"] == "mixed"
    keys = {(r["learner"], r["traffic"], r["drivers"], r["scenario"], r["policy"])
            for r in out["rows"]}
    assert len(keys) == 2 * 4 * 2 + 4 * 2  # mix: 2 policies; MAPPO: sampled; 4 conditions
    assert {(p["traffic"], p["drivers"]) for p in out["planner"]} == {
        (m, d) for m in ("sparse", "congested") for d in ("identical", "mixed")}
    # a rerun evaluates nothing again
    monkeypatch.setattr(evaluate, "evaluate_run", lambda *a, **k: pytest.fail("re-evaluated"))
    again = tf.traffic_study(str(tmp_path), preset, progress=False)
    assert again["rows"] == out["rows"]


def test_a_reproduction_trains_and_plans_in_its_traffic_mode(tmp_path):
    import dataclasses

    from camappo.experiments import reproduce as rp

    preset = dataclasses.replace(rp.PRESETS["quick"], traffic="dense")
    sc = rp.trial_scenario(rp.grid(preset)[0], preset)
    assert sc.traffic == "dense" and sc.hdv_count == (7, 9) and len(sc.main_spawn_slots) == 7
    assert rp.trial_scenario(rp.grid(preset)[0]) == Scenario()  # no preset: the paper's
    with pytest.raises(ScenarioError, match="traffic='jam' is invalid"):
        rp.reproduce("quick", str(tmp_path / "q"), traffic="jam")
    with pytest.raises(ScenarioError, match="preset='traffic' takes only --out"):
        rp.reproduce("traffic", str(tmp_path / "t"), traffic="dense")
    assert not (tmp_path / "q").exists()  # refused before any work


def test_runs_of_the_same_name_in_two_grids_keep_their_own_evaluations():
    from camappo.experiments.traffic import eval_file

    a = eval_file("out", "results/trials/mappo_s0", "dense", "mixed", "sample")
    b = eval_file("out", "results/paper/trials/mappo_s0", "dense", "mixed", "sample")
    assert a != b and a.endswith("dense+mixed_sample.json")
