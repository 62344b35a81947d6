import math

import pytest

from camappo.scenario import (
    ATTACK_FIRST, ATTACK_TARGETS, Scenario, ScenarioError,
)


def test_defaults_follow_scenario_md(sc):
    assert sc.main_lane_y == (0.0, 4.0) and sc.ramp_y == 14.5
    assert (sc.sine_start, sc.merge_start, sc.merge_end) == (220.0, 320.0, 420.0)
    assert sc.merge_lane_y == 8.0
    assert sc.av_count == (4, 6) and sc.hdv_count == (4, 6)
    assert sc.max_avs == 6 and sc.max_vehicles == 12
    assert sc.frames_per_decision == 3 and math.isclose(sc.dt, 1 / 15)
    assert sc.horizon == 100 and sc.obs_vehicles == 8 and sc.perception_distance == 150.0
    assert sc.target_speeds == (10.0, 15.0, 20.0, 25.0, 30.0)
    assert sc.attack_sigma == (10.0, 1.0, 2.0, 0.2)
    assert (sc.w_collision, sc.w_speed, sc.w_headway, sc.w_merge) == (200.0, 1.0, 4.0, 4.0)
    assert (sc.mobil_min_acc_gain, sc.mobil_max_braking, sc.hdv_speed_limit) == (0.1, 9.0, 20.0)


@pytest.mark.parametrize(
    "overrides, field",
    [
        ({"attack_k": -1.0}, "attack_k"),
        ({"obs_vehicles": 0}, "obs_vehicles"),
        ({"av_count": (4, 9)}, "av_count"),
        ({"av_count": (0, 3)}, "av_count"),
        ({"hdv_count": (4, 30)}, "hdv_count"),
        ({"attack_target": "third-straight"}, "attack_target"),
        ({"policy_frequency": 4}, "policy_frequency"),
        ({"w_collision": float("nan")}, "w_collision"),
        ({"w_speed": float("inf")}, "w_speed"),
        ({"horizon": 0}, "horizon"),
        ({"target_speeds": (30.0, 10.0)}, "target_speeds"),
        ({"attack_sigma": (1.0, 1.0, 1.0)}, "attack_sigma"),
        ({"main_spawn_slots": (10.0, 12.0)}, "main_spawn_slots"),
    ],
)
def test_bad_fields_name_the_field(overrides, field):
    with pytest.raises(ScenarioError, match=field) as err:
        Scenario().with_overrides(**overrides)
    assert "invalid" in str(err.value) or "not a known" in str(err.value) or "exceed" in str(err.value)


def test_unknown_field_is_rejected():
    with pytest.raises(ScenarioError, match="unknown scenario field 'n_avs'"):
        Scenario().with_overrides(n_avs=3)


def test_attack_target_by_name_and_code():
    assert Scenario(attack_target="first-straight").attack_target == ATTACK_FIRST
    assert ATTACK_TARGETS[Scenario(attack_target=4).attack_target] == "all"
    with pytest.raises(ScenarioError, match="attack_target"):
        Scenario(attack_target=7)


def test_scenario_is_hashable_static_and_k_dynamic(sc):
    import jax

    leaves, treedef = jax.tree_util.tree_flatten(sc.replace(attack_k=2.0))
    assert leaves == [2.0, 0]  # only attack_k and attack_target are traced leaves
    assert hash(treedef) == hash(jax.tree_util.tree_structure(sc))
