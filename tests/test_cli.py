import json

import pytest

from camappo import cli
from camappo.util import parse_overrides


def test_bench_writes_json(tmp_path, capsys):
    path = tmp_path / "bench.json"
    rc = cli.main(["bench", "--batch", "2", "--steps", "3", "--repeats", "1", "--mode", "step",
                   "--devices", "1", "--json", str(path)])
    assert rc == 0
    data = json.loads(path.read_text())
    (row,) = data["results"]
    assert row["batch"] == 2 and row["mode"] == "step" and row["devices"] == 1
    assert row["steps_per_s"] > 0  # one timed run: its best and its median are the same run
    assert row["steps_per_s"] == pytest.approx(row["steps_per_s_median"])
    assert row["compile_s"] > 0 and data["machine"]["cores"] >= 1
    assert "steps/s" in capsys.readouterr().out


def test_simulate_reports_outcomes(tmp_path, capsys):
    path = tmp_path / "sim.json"
    rc = cli.main(["simulate", "--episodes", "16", "--json", str(path),
                   "--set", "av_count=(4, 4)", "--set", "horizon=40"])
    assert rc == 0
    stats = json.loads(path.read_text())
    assert stats["episodes"] == 16
    assert stats["collision_rate"] > 0.5  # random lane changes and speeds crash most episodes
    # an episode ends at its collision: the decisions taken are fewer than 16 full episodes
    assert stats["decisions"] < 16 * 40 and stats["episode_length"] < 40
    assert "success rate" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, message",
    [
        (["simulate", "--set", "attack_k=-1"], "attack_k=-1"),
        (["simulate", "--set", "obs_vehicles=0"], "obs_vehicles=0"),
        (["simulate", "--set", "attack_target=sideways"], "attack_target='sideways'"),
        (["simulate", "--set", "nonsense"], "FIELD=VALUE"),
        (["bench", "--set", "av_count=(2, 12)"], "av_count"),
        (["train", "--algo", "ca-mappo", "--k-target", "-1", "--out", "x"], "k_target=-1.0"),
        (["train", "--algo", "mappo", "--out", "x", "--hp", "nonsense=1"], "unknown PPOConfig"),
        (["train", "--algo", "maacktr", "--out", "x", "--hp", "kl_clip=-1"], "kl_clip=-1"),
        (["render", "nowhere", "--k", "-2"], "k=-2.0"),
    ],
)
def test_bad_input_fails_fast_with_the_field(args, message, capsys):
    assert cli.main(args) == 2
    assert message in capsys.readouterr().err


def test_render_into_a_file_fails_naming_it(tmp_path, capsys):
    blocker = tmp_path / "taken"
    blocker.write_text("a file, not a folder")
    assert cli.main(["render", "nowhere", "--out", f"{blocker}/ep.gif"]) == 2
    err = capsys.readouterr().err
    assert f"{blocker}/ep.gif" in err and "is a file, not a folder" in err
    (tmp_path / "dir.gif").mkdir()
    assert cli.main(["render", "nowhere", "--out", str(tmp_path / "dir.gif")]) == 2
    assert "it is a folder" in capsys.readouterr().err


def test_bad_batch_is_rejected_by_argparse(capsys):
    with pytest.raises(SystemExit):
        cli.main(["bench", "--batch", "0"])
    assert "must be >= 1" in capsys.readouterr().err


def test_parse_overrides():
    assert parse_overrides(["av_count=[5, 5]", "attack_target=first-straight", "attack_k=1.5"]) == {
        "av_count": (5, 5), "attack_target": "first-straight", "attack_k": 1.5,
    }


def test_bench_needs_the_devices_it_shards_over():
    import jax

    from camappo.experiments import bench
    from camappo.scenario import Scenario, ScenarioError

    n = len(jax.devices()) + 1
    cfg = bench.BenchConfig(batches=(2 * n,), steps=1, repeats=1, modes=("step",), devices=(n,))
    with pytest.raises(ScenarioError, match="xla_force_host_platform_device_count"):
        bench.run_bench(Scenario(), cfg, progress=lambda _: None)
    with pytest.raises(ScenarioError, match="divide evenly"):
        bench.BenchConfig(batches=(3,), devices=(2,))


def test_bench_compare_reports_the_highway_env_backend(tmp_path, capsys):
    path = tmp_path / "cmp.json"
    rc = cli.main(["bench", "--batch", "4", "--steps", "2", "--repeats", "1", "--mode", "step",
                   "--devices", "1", "--compare", "--reference-steps", "3", "--json", str(path)])
    assert rc == 0
    data = json.loads(path.read_text())
    refs = data["references"]
    assert set(refs) == {"reference"} and refs["reference"]["steps_per_s"] > 0
    (row,) = data["comparison"]
    assert row["ratio_to_reference"] == pytest.approx(
        row["steps_per_s"] / refs["reference"]["steps_per_s"])
    assert "x reference" in capsys.readouterr().out


def test_native_merge_reference_is_a_multi_agent_merge():
    """benchmarks/native_highway_env.py's merge reference: 5 controlled vehicles (one per main
    lane, three on the ramp), 5 HDVs, one (8, 5) Kinematics observation per AV, the episode ends
    on an AV crash."""
    import importlib.util
    import os

    path = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "native_highway_env.py")
    spec = importlib.util.spec_from_file_location("native_highway_env", path)
    native = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(native)
    env = native._native_merge_env()
    obs, _ = env.reset(seed=0)
    assert len(obs) == 5 and all(o.shape == (8, 5) for o in obs)
    lanes = [v.lane_index for v in env.controlled_vehicles]
    assert lanes[:2] == [("a", "b", 0), ("a", "b", 1)] and lanes[2:] == [("j", "k", 0)] * 3
    assert len(env.road.vehicles) == 10
    assert not env._is_terminated()
    env.controlled_vehicles[3].crashed = True
    assert env._is_terminated()
    env.close()
    assert native.native_merge_steps_per_s(steps=3)["steps_per_s"] > 0
