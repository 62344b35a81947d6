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
