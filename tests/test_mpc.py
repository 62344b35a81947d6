"""The planner baseline avoids collisions that scripted policies make, on hand-built states."""

import jax
import jax.numpy as jnp
import pytest

from camappo.algos import mpc
from camappo.cli import main
from camappo.envs import merge
from camappo.scenario import IDLE, LANE_LEFT, LANE_MAIN_1, LANE_RAMP, Scenario

SC = Scenario(av_count=(1, 1), hdv_count=(1, 1))
# A ramp AV 70 m before the merge-lane end at 25 m/s with an HDV right beside it on lane 1:
# keeping the lane hits the obstacle at x = 420 m, changing lane at once hits the HDV.
START = merge.state_from_vehicles(SC, avs=[(350.0, LANE_RAMP, 25.0)],
                                  hdvs=[(352.0, LANE_MAIN_1, 22.0)])
CFG = mpc.MPCConfig(n_plans=32, horizon=10)
STEP = jax.jit(merge.step)


def drive(policy, decisions=30):
    """(first decision with a collision or None, final AV lane)."""
    st, mask = START, merge.action_mask(START, SC)
    carry = mpc.initial_carry(CFG, SC)
    for t in range(decisions):
        actions, carry = policy(jax.random.key(t), st, mask, carry)
        _, st, _, done, info = STEP(jax.random.key(0), st, actions, SC)
        mask = info["action_mask"]
        if bool(info["terminated"]):
            return t, int(st.traffic.lane[0])
    return None, int(st.traffic.lane[0])


def test_scripted_policies_crash_and_the_planner_does_not():
    crash, _ = drive(lambda k, s, m, c: (jnp.array([IDLE], jnp.int32), c))
    assert crash is not None and float(START.traffic.x[0]) + 25.0 * 0.2 * crash < 425.0
    crash, _ = drive(lambda k, s, m, c: (jnp.where(m[:, LANE_LEFT], LANE_LEFT, IDLE)
                                         .astype(jnp.int32), c))
    assert crash is not None and crash <= 2
    plan = jax.jit(lambda k, s, m, c: mpc.plan(k, s, m, c, CFG, SC)[:2])
    crash, lane = drive(plan)
    assert crash is None and lane == LANE_MAIN_1  # merged, and survived the 30 decisions


def test_plan_score_ranks_collisions_last_and_later_collisions_higher():
    keep = jnp.full((10, 1), IDLE, jnp.int32)  # hits the obstacle after ~12 decisions
    long_keep = jnp.full((20, 1), IDLE, jnp.int32)
    now = jnp.full((10, 1), LANE_LEFT, jnp.int32)  # hits the HDV within 2 decisions
    score = jax.jit(mpc.plan_score, static_argnums=(3,))
    s_keep = float(score(START, keep, SC, 1.0))
    s_long = float(score(START, long_keep, SC, 1.0))
    s_now = float(score(START, now, SC, 1.0))
    assert s_keep > -100  # 10 decisions of IDLE are still collision-free: a reward sum
    assert mpc.CRASH_SCORE < s_now < s_long < mpc.CRASH_SCORE + 20 < s_keep


@pytest.mark.parametrize("field,value", [("n_plans", 2), ("horizon", 0),
                                         ("action_probs", (0, 0, 0, 0, 0)), ("gamma", 0.0)])
def test_bad_planner_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        mpc.MPCConfig(**{field: value})


def test_plan_command_rejects_bad_plan_count(capsys):
    assert main(["plan", "--plans", "2", "--episodes", "1"]) == 2
    assert "n_plans=2" in capsys.readouterr().err


def test_the_belief_puts_what_an_av_sees_where_it_sees_it_and_drops_the_rest():
    sc = Scenario(av_count=(2, 2), hdv_count=(2, 2), obs_vehicles=3)
    state = merge.state_from_vehicles(sc, avs=[(100.0, 0, 20.0), (110.0, 1, 20.0)],
                                      hdvs=[(130.0, 0, 22.0), (300.0, 1, 20.0)])
    obs, _ = merge.observe(jax.random.key(0), state, sc)
    # AV 0's rows: AV 1 and the HDV at 130 m; the HDV at 300 m is beyond its 3 rows' reach
    moved = obs.at[0, 2, 1].add(10.0 / sc.obs_range[0])  # it sees that HDV 10 m further on
    b = mpc.belief(state, moved[0], 0, sc).traffic
    assert b.present.tolist() == [True, True, True, False]
    assert jnp.allclose(b.x[:3], jnp.array([100.0, 110.0, 140.0]), atol=1e-3)
    assert jnp.allclose(b.speed[:3], jnp.array([20.0, 20.0, 22.0]), atol=1e-3)
    assert b.lane.tolist() == state.traffic.lane.tolist()  # lanes are taken as known


def test_the_information_ceiling_refuses_what_it_cannot_model():
    from camappo.experiments.plan import run_planner
    from camappo.scenario import ScenarioError

    with pytest.raises(ScenarioError, match="observed='attack-all' is invalid"):
        run_planner(Scenario(), CFG, 2, observed="attack-all")
    with pytest.raises(ScenarioError, match="attack_kind='missing' is invalid"):
        run_planner(Scenario().replace(attack_kind="missing"), CFG, 2, observed="attack-first")


def test_the_estimator_carries_past_sightings_forward_by_their_velocity():
    sc = Scenario(av_count=(1, 1), hdv_count=(1, 1))  # 5 decisions per second
    state = merge.state_from_vehicles(sc, avs=[(100.0, 0, 20.0)], hdvs=[(150.0, 0, 10.0)])
    track = jnp.zeros((3, sc.max_vehicles, 5))
    # the HDV seen at 147 m, then 151 m (10 m/s: 2 m a decision), then at 155 m
    for x in (147.0, 151.0, 155.0):
        seen = state.replace(traffic=state.traffic._replace(x=state.traffic.x.at[1].set(x)))
        est, track = mpc.estimate(track, seen, sc)
    # now: (155 + (151 + 2) + (147 + 4)) / 3 = 153 m; the AV at 100 m each time, carried by 20 m/s
    assert jnp.allclose(est.traffic.x, jnp.array([100.0 + (0 + 4 + 8) / 3, 153.0]), atol=1e-4)
    assert jnp.allclose(est.traffic.speed, jnp.array([20.0, 10.0]), atol=1e-4)
