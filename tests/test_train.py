import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from camappo import cli
from camappo.algos.actor_critic import OBS_COUNT0
from camappo.algos.ppo import PPOConfig
from camappo.experiments.evaluate import evaluate_run
from camappo.experiments.train import CheckpointError, Run, TrainConfig, load_policy
from camappo.scenario import Scenario, ScenarioError

TINY = PPOConfig(num_envs=4, num_steps=16, total_env_steps=4 * 16 * 5, num_minibatches=2,
                 update_epochs=1, hidden=(16, 16))


def cfg(**kw):
    base = dict(algo="ca-mappo", k_target=3.0, ppo=TINY, test_every=2, test_episodes=2,
                test_av_counts=(4,), checkpoint_every=2)
    return TrainConfig(**(base | kw))


def lines(path):
    return [json.loads(l) for l in open(path)]


def train_until_killed(run, update: int) -> None:
    """Train ``run`` and kill it (KeyboardInterrupt) during its ``update``-th update call."""
    real, calls = run._update, [0]

    def flaky(runner, sc):
        calls[0] += 1
        if calls[0] == update:
            raise KeyboardInterrupt
        return real(runner, sc)

    run._update = flaky
    with pytest.raises(KeyboardInterrupt):
        run.train()


def test_interrupted_run_resumes_without_losing_or_repeating_work(tmp_path):
    out = str(tmp_path / "run")
    run = Run(cfg(), out, progress=False)
    train_until_killed(run, 4)  # killed during update 4 (checkpoint at 2)
    assert [l["update"] for l in lines(f"{out}/metrics.jsonl")] == [1, 2, 3]
    # resuming under other settings (another override, a changed default) is refused by name
    changed = r"ppo\.learning_rate: 0\.0005 in the run, 0\.001 now"
    with pytest.raises(ScenarioError, match=changed):
        Run(cfg(ppo=dataclasses.replace(TINY, learning_rate=1e-3)), out, resume=True,
            progress=False)
    # a field added since the run was recorded (absent from its config.json) means its default:
    # the run resumes; set to another value, it is refused
    conf = json.load(open(f"{out}/config.json"))
    del conf["train"]["ppo"]["smooth_coef"], conf["scenario"]["attack_kind"]
    with open(f"{out}/config.json", "w") as f:
        json.dump(conf, f)
    with pytest.raises(ScenarioError, match=r"ppo\.smooth_coef: 0\.0 in the run, 0\.5 now"):
        Run(cfg(ppo=dataclasses.replace(TINY, smooth_coef=0.5)), out, resume=True,
            progress=False)
    before = lines(f"{out}/metrics.jsonl")[1]["wall_s"]  # update 2, the checkpoint's
    last = Run(cfg(), out, resume=True, progress=False).train()
    updates = [l["update"] for l in lines(f"{out}/metrics.jsonl")]
    assert updates == [1, 2, 3, 4, 5] and last["update"] == 5
    # the resumed updates' wall_s goes on from the checkpoint's (the run's training time)
    walls = [l["wall_s"] for l in lines(f"{out}/metrics.jsonl")]
    assert walls[1] == before and all(w > before for w in walls[2:]) and walls == sorted(walls)
    # the curriculum tested at updates 2 and 4 and K never left [K0, K_target]
    ks = [l["k"] for l in lines(f"{out}/metrics.jsonl")]
    assert all(0.0 <= k <= 3.0 for k in ks)
    # the first test is always a new best: the updates after it train at K0 + dK = 0 + 3 / 5
    assert ks[:4] == pytest.approx([0.0, 0.0, 0.6, 0.6])  # K is logged as float32
    assert [l["test_reward"] is not None for l in lines(f"{out}/metrics.jsonl")] == [
        False, True, False, True, False]


# Without standardised inputs (not the default) the same round trip runs in make test-all only.
@pytest.mark.parametrize("obs_norm", [pytest.param(False, marks=pytest.mark.slow), True])
def test_checkpoint_round_trip_and_policy(tmp_path, obs_norm, capsys):
    out = str(tmp_path / "run")
    c = cfg(algo="mappo", k_target=None, ppo=dataclasses.replace(TINY, obs_norm=obs_norm))
    run = Run(c, out, progress=False)
    run.train()
    template = run._init(jax.random.key(1))
    restored = Run(c, out, resume=True, progress=False)._load(template)
    assert int(restored.update) == 5
    net, params, conf = load_policy(out)
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(restored.params)):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    if obs_norm:
        # the statistics folded in exactly the 5 rollouts' present AV decisions (4 to 6 AVs per
        # decision), untouched by the optimiser
        p = params["params"]
        n = float(p["obs_count"]) - OBS_COUNT0
        decisions = 5 * TINY.num_envs * TINY.num_steps
        assert n == pytest.approx(round(n), abs=1e-2) and 4 * decisions <= n <= 6 * decisions
        presence = np.asarray(p["obs_mean"]).reshape(-1, 5)[:, 0]
        assert presence[0] == pytest.approx(1.0)  # the ego row is always present
        assert np.all(np.asarray(p["obs_var"]) >= 0)
    else:
        assert "obs_mean" not in params["params"]
    assert conf["train"]["algo"] == "mappo"
    # the evaluation protocol on it: three scenarios, every metric with an interval
    assert cli.main(["evaluate", out, "--k", "2", "--episodes", "3", "--policy", "greedy"]) == 0
    res = json.load(open(f"{out}/eval_k2_greedy.json"))
    assert res["policy"] == "greedy"
    assert set(res["results"]) == {"ideal", "attack-first", "attack-second"}
    for r in res["results"].values():
        assert r["episodes"] == 3 and 0 <= r["success_rate"] <= 1
        # successful episodes last the 100 decisions, crashed ones end earlier
        assert 100 * r["success_rate"] <= r["episode_length"] <= 100
        assert {"avg_speed_ci95", "avg_reward_ci95", "episode_length"} <= set(r)
    if obs_norm:  # any attack and target, and the highway-env backend, from the command line
        assert cli.main(["evaluate", out, "--k", "2", "--episodes", "3", "--attack", "mad",
                         "--target", "all", "random"]) == 0
        mad = json.load(open(f"{out}/eval_mad_k2_sample.json"))
        assert mad["attack"] == "mad" and set(mad["results"]) == {
            "ideal", "attack-all", "attack-random"}
        # MAD coupled in time: MAD at attack_drift 0.2, kept under its own name
        assert cli.main(["evaluate", out, "--k", "2", "--episodes", "3", "--attack",
                         "mad-coupled", "--target", "all"]) == 0
        coupled = json.load(open(f"{out}/eval_mad-coupled_k2_sample.json"))
        from camappo.experiments.evaluate import evaluate_run

        same = evaluate_run(out, 2.0, 3, attack="mad", scenarios=("ideal", "attack-all"),
                            overrides={"attack_drift": 0.2})
        assert coupled["attack"] == "mad-coupled" and coupled["results"] == same["results"]
        capsys.readouterr()
        assert cli.main(["evaluate", out, "--k", "2", "--episodes", "2", "--backend",
                         "highway-env", "--target", "second-straight"]) == 0
        text = capsys.readouterr().out
        assert "| ideal | success |" in text and "| attack-second | crashed |" in text
        for argv, message in ((["--attack", "fgsm"], "attack='fgsm' is invalid"),
                              (["--target", "third"], "target='third' is invalid"),
                              (["--attack", "mad", "--backend", "highway-env"],
                               "attack='mad' is invalid with the highway-env backend")):
            assert cli.main(["evaluate", out] + argv) == 2
            assert message in capsys.readouterr().err
    # summary rows in the results format, the table beside the paper
    from camappo.experiments.report import summarize

    rows = summarize([out, str(tmp_path / "unfinished")], 2.0, str(tmp_path / "res"), episodes=3,
                     policies=("sample",), progress=False)
    gauss = [r for r in rows if r["attack"] == "gaussian"]
    assert len(gauss) == 3 and {r["scenario"] for r in gauss} == {"ideal", "attack-first",
                                                                  "attack-second"}
    # greedy (above) and sampled actions were one compiled program (per attack kind)
    from camappo.experiments.evaluate import run_evaluator

    # gaussian, mad, mad coupled
    assert run_evaluator(net, 3, 100)._cache_size() == (3 if obs_norm else 1)
    # the MAD evaluation kept in the run above (the same K and episodes) joins them
    assert {r["scenario"] for r in rows if r["attack"] == "mad"} == (
        {"ideal", "attack-all", "attack-random"} if obs_norm else set())
    assert {r["scenario"] for r in rows if r["attack"] == "mad-coupled"} == (
        {"ideal", "attack-all"} if obs_norm else set())
    if obs_norm:  # ... but not when it was made from other initial states (another seed)
        kept = Path(out) / "eval_mad_k2_sample.json"
        mad = kept.read_text()
        kept.write_text(json.dumps({**json.loads(mad), "seed": 1}))
        other = summarize([out], 2.0, str(tmp_path / "res1"), episodes=3, policies=("sample",),
                          progress=False)
        assert {r["attack"] for r in other} == {"gaussian", "mad-coupled"}
        kept.write_text(mad)
    for r in rows:
        assert {"algo", "k_target", "seed", "scenario", "k", "episodes", "success_rate",
                "avg_speed", "avg_reward", "collision_rate"} <= set(r)
        assert r["algo"] == "mappo" and r["k_target"] is None and r["k"] == 2.0
        assert r["episodes"] == 3 and r["train_env_steps"] == 4 * 16 * 5
    assert json.load(open(tmp_path / "res" / "runs.json")) == rows
    cells = json.load(open(tmp_path / "res" / "summary.json"))  # one seed: no spread
    assert len(cells) == (8 if obs_norm else 3) and all(
        c["seeds"] == [0] and c["success_rate_ci95"] is None for c in cells)
    md = open(tmp_path / "res" / "summary.md").read()
    # the same tables as REPORT.md: K = 2 is none of the paper's, so a table of its own
    assert "## K = 2 (actions sampled from the policy)" in md and "env steps/s" in md
    row = md.split("| mappo | ideal | 1 | ")[1].split("\n")[0]
    assert "± " not in row and float(row.split(" ")[0]) == round(rows[0]["success_rate"], 2)
    # an animation of one attacked episode: one frame per decision (plus the start), all one size
    from PIL import Image

    gif = str(tmp_path / "ep.gif")
    assert cli.main(["render", out, "--scenario", "attack-first", "--k", "5", "--out", gif]) == 0
    with Image.open(gif) as im:
        n_frames, size = im.n_frames, im.size
    from camappo.render import HEIGHT, WIDTH

    assert size == (WIDTH, HEIGHT) and 2 <= n_frames <= 101
    assert cli.main(["render", out, "--out", str(tmp_path / "ep.avi")]) == 2


@pytest.mark.slow  # its own MAACKTR run to compile; make test-all
def test_maacktr_uses_the_same_run_directory_checkpoints_and_evaluation(tmp_path):
    from camappo.algos.acktr import ACKTRConfig
    from camappo.experiments.train import config_from_args

    tiny = ACKTRConfig(num_envs=4, num_steps=8, total_env_steps=4 * 8 * 4, hidden=(16,),
                       burnin_steps=1)  # as test_acktr's short run: one compilation for both
    out = str(tmp_path / "acktr")
    c = TrainConfig(algo="maacktr", acktr=tiny, checkpoint_every=2)
    run = Run(c, out, progress=False)
    train_until_killed(run, 4)
    last = Run(c, out, resume=True, progress=False).train()  # K-FAC state restored from msgpack
    assert [l["update"] for l in lines(f"{out}/metrics.jsonl")] == [1, 2, 3, 4]
    assert last["update"] == 4 and np.isfinite(last["loss"])
    conf = json.load(open(f"{out}/config.json"))["train"]
    assert conf["algo"] == "maacktr" and "acktr" in conf and "ppo" not in conf
    net, params, _ = load_policy(out)
    assert cli.main(["evaluate", out, "--k", "1", "--episodes", "2"]) == 0
    # the CLI's learner overrides go to the learner of the algorithm, and are checked
    assert config_from_args("maacktr", None, 0, None, ["kl_clip=0.002"]).acktr.kl_clip == 0.002
    with pytest.raises(ScenarioError, match="clip_eps"):
        config_from_args("maacktr", None, 0, None, ["clip_eps=0.1"])
    with pytest.raises(ScenarioError, match="k_target"):
        TrainConfig(algo="maacktr", k_target=3.0)


def test_missing_and_corrupt_checkpoints_give_clear_errors(tmp_path, capsys):
    out = tmp_path / "run"
    with pytest.raises(CheckpointError, match="no checkpoint"):
        Run(cfg(), str(out), resume=True, progress=False)
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "latest.msgpack").write_bytes(b"\x00not msgpack")
    with pytest.raises(CheckpointError, match="corrupt"):
        Run(cfg(), str(out), resume=True, progress=False).train()
    assert cli.main(["evaluate", str(tmp_path / "nowhere")]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_out_that_is_a_file_is_a_clear_error(tmp_path, capsys):
    path = tmp_path / "a_file"
    path.write_text("x")
    assert cli.main(["train", "--algo", "mappo", "--out", str(path)]) == 2
    err = capsys.readouterr().err
    assert "is a file" in err and "Traceback" not in err


def test_run_killed_before_its_first_checkpoint_starts_over_cleanly(tmp_path):
    out = str(tmp_path / "run")
    c = cfg(algo="mappo", k_target=None, checkpoint_every=100)  # no checkpoint until the end

    class Killed(Exception):
        pass

    run = Run(c, out, progress=False)
    real, calls = run._update, []

    def killed_at_third(runner, scenario):
        calls.append(1)
        if len(calls) == 3:
            raise Killed
        return real(runner, scenario)

    run._update = killed_at_third
    with pytest.raises(Killed):
        run.train()
    assert [l["update"] for l in lines(f"{out}/metrics.jsonl")] == [1, 2]
    # --resume has no checkpoint to continue from: it starts over, and so does a plain rerun;
    # either way metrics.jsonl holds each update once, in order
    Run(c, out, resume=True, progress=False).train()
    assert [l["update"] for l in lines(f"{out}/metrics.jsonl")] == [1, 2, 3, 4, 5]


@pytest.mark.parametrize("kw, field", [
    (dict(algo="dqn"), "algo"), (dict(algo="ad-mappo", k_target=None), "k_target"),
    (dict(algo="ca-mappo", k_target=-1.0), "k_target"), (dict(seed=-3), "seed"),
    (dict(test_every=0), "test_every"), (dict(train_attack="ramp"), "train_attack"),
    (dict(test_policy="argmax"), "test_policy"),
])
def test_train_config_is_validated(kw, field):
    with pytest.raises(ScenarioError, match=field):
        cfg(**kw)


def test_evaluation_and_training_streams_differ():
    from camappo.experiments import evaluate as ev

    a = jax.random.key_data(ev.eval_key(0))
    b = jax.random.key_data(ev.train_key(0))
    assert not np.array_equal(a, b)


def test_training_attack_targets_the_chosen_av():
    from camappo.experiments.train import _training_scenario
    from camappo.scenario import ATTACK_FIRST, ATTACK_NONE, ATTACK_SECOND, ATTACK_TARGETS, Scenario

    base = Scenario()
    assert _training_scenario(cfg(algo="mappo", k_target=None), base, 3.0).attack_target == \
        ATTACK_NONE
    sc = _training_scenario(cfg(), base, 2.0)
    assert sc.attack_target == ATTACK_FIRST and float(sc.attack_k) == 2.0
    assert _training_scenario(cfg(train_attack="second-straight"), base, 2.0).attack_target == \
        ATTACK_SECOND
    assert _training_scenario(cfg(train_attack="either-straight"), base, 2.0).attack_target == \
        ATTACK_TARGETS.index("either-straight")


def test_curriculum_tests_use_the_configured_action_choice(tmp_path):
    """Same parameters, same test keys: greedy and sampled test episodes give different rewards,
    and each choice is reproducible."""
    from camappo.experiments.evaluate import run_evaluator

    rewards, runs, programs = {}, {}, []
    for policy in ("greedy", "sample"):
        run = runs[policy] = Run(cfg(test_policy=policy, test_episodes=4),
                                 str(tmp_path / policy), progress=False)
        params = run._init(jax.random.key(0)).params
        rewards[policy] = [run._test_reward(params, 1.0, 7) for _ in range(2)]
        programs.append(run_evaluator(run.net, 4, run.scenario.horizon)._cache_size())
    assert rewards["greedy"][0] == rewards["greedy"][1]
    assert rewards["sample"][0] == rewards["sample"][1]
    assert rewards["greedy"][0] != rewards["sample"][0]
    # one compiled program each: the update of one configuration (the test policy is not the
    # learner's), and the tests on the evaluation's program, the action choice an input
    assert runs["greedy"]._update is runs["sample"]._update
    assert programs[0] >= 1 and programs[1] == programs[0]  # the greedy tests' program reused
    other = Run(cfg(ppo=dataclasses.replace(TINY, learning_rate=1e-3)), str(tmp_path / "lr"),
                progress=False)
    assert other._update is not run._update


def test_curriculum_settings_from_the_command_line():
    from camappo.experiments.train import config_from_args

    c = config_from_args("ca-mappo", 5.0, curriculum=["k0=0", "k_step=0.5", "test_every=20",
                                                       "test_policy=sample"])
    assert (c.curriculum_config().k0, c.curriculum_config().k_step) == (0.0, 0.5)
    assert c.curriculum_config().k_target == 5.0
    assert (c.test_every, c.test_policy) == (20, "sample")
    # the default: K0 = 0 and five raises of dK = K_target / 5, so K_target 1 moves too
    default = config_from_args("ca-mappo", 1.0).curriculum_config()
    assert (default.k0, default.k_step, default.k_target) == (0.0, 0.2, 1.0)
    with pytest.raises(ScenarioError, match="k_stp"):
        config_from_args("ca-mappo", 5.0, curriculum=["k_stp=1"])
    with pytest.raises(ScenarioError, match="only ca-mappo"):
        config_from_args("ad-mappo", 5.0, curriculum=["test_every=5"])
    with pytest.raises(ScenarioError, match="k0"):
        config_from_args("ca-mappo", 2.0, curriculum=["k0=3"])  # K0 above K_target


def test_a_named_configuration_is_its_overrides_and_a_given_hp_wins(capsys, monkeypatch):
    from camappo.configs import CONFIGS
    from camappo.experiments.train import config_from_args

    rec = config_from_args("ca-mappo", 5.0, config="recommended")
    spelled = config_from_args("ca-mappo", 5.0, overrides=CONFIGS["recommended"].options
                               + CONFIGS["recommended"].run)
    assert rec == spelled
    p = rec.ppo
    assert (p.obs_stack, p.lane_features, p.lane_by_road, p.update_epochs, p.hidden,
            p.learning_rate, p.collision_weight, p.headway_weight, p.merge_weight,
            p.ent_coef_final, p.ent_anneal_frac) == \
        (4, True, True, 2, (64, 64), 0.001, 2000, 12, 16, -0.01, 0.6)
    # the run's options land on the run, not on the learner
    assert (rec.select_every, rec.select_min_speed, rec.select_score) == (20, 22, "worst")
    # the mixture's: the mean over its modes' rates (the worst of eight is mostly the noise of
    # the hardest mode's)
    assert config_from_args("ca-mappo", 5.0, config="traffic-mixture").select_score == "mean"
    assert config_from_args("ca-mappo", 5.0, config="paper") == config_from_args("ca-mappo", 5.0)
    mine = config_from_args("mappo", None, overrides=["update_epochs=3", "select_every=5"],
                            config="recommended")
    assert (mine.ppo.update_epochs, mine.select_every, mine.ppo.lane_features) == (3, 5, True)
    with pytest.raises(ScenarioError, match="config='fast' is invalid: allowed recommended, "
                                            "traffic-mixture, paper, defence, gate"):
        config_from_args("mappo", None, config="fast")
    with pytest.raises(ScenarioError, match="invalid for algo='maacktr'"):
        config_from_args("maacktr", None, config="recommended")
    with pytest.raises(ScenarioError, match="nonsense=...: unknown PPOConfig field.*select_every"):
        config_from_args("mappo", None, overrides=["nonsense=1"])
    # the command line lists every configuration in its help, refuses others by name, and
    # takes nothing beside the defence's own definition
    with pytest.raises(SystemExit):
        cli.main(["train", "--help"])
    helptext = " ".join(capsys.readouterr().out.split())
    assert all(name in helptext for name in CONFIGS)
    with pytest.raises(SystemExit):
        cli.main(["train", "--config", "fast", "--out", "x"])
    assert "invalid choice: 'fast'" in capsys.readouterr().err
    assert cli.main(["train", "--config", "defence", "--algo", "mappo", "--out", "x"]) == 2
    assert "--algo is invalid with --config defence" in capsys.readouterr().err
    assert cli.main(["train", "--config", "gate", "--k-target", "3", "--out", "x"]) == 2
    assert "--k-target is invalid with --config gate: the gate's parts are defined" in \
        capsys.readouterr().err
    from camappo.experiments import train as train_module

    calls = []
    monkeypatch.setattr(train_module, "train_gate", lambda *a: calls.append(a))
    assert cli.main(["train", "--config", "gate", "--seed", "2", "--out", "g", "--traffic",
                     "dense", "--set", "hdv_drivers=mixed"]) == 0
    assert calls == [(2, "g", ["hdv_drivers=mixed"], "dense")]
    assert "the gate of seed 2 in g (its parts in g/fast and g/robust)" in \
        capsys.readouterr().out
    assert cli.main(["train", "--out", "x"]) == 2
    assert "pass --config NAME (recommended, traffic-mixture, paper, defence, gate) or --algo" in \
        capsys.readouterr().err
    # a configuration's traffic and scenario options, under --traffic and --set
    from camappo.experiments.train import config_scenario

    mix = config_scenario("traffic-mixture")
    assert (mix.traffic, mix.hdv_drivers, mix.hdv_count) == ("mixture", "mixed", (1, 12))
    assert config_scenario("traffic-mixture", ["hdv_drivers=identical"]).hdv_drivers == \
        "identical"
    assert config_scenario("recommended", traffic="dense").hdv_count == (7, 9)
    assert config_scenario(None) == config_scenario("paper")


def test_config_json_records_the_curriculum_in_force():
    from camappo.experiments.train import config_from_args

    # the defaults are written out resolved, so a later change of defaults cannot reinterpret
    # an old run; an override shows up as given; other algorithms record none
    assert TrainConfig(algo="ca-mappo", k_target=5.0).to_dict()["curriculum"] == {
        "k0": 0.0, "k_step": 1.0, "k_target": 5.0}
    c = config_from_args("ca-mappo", 3.0, curriculum=["k0=0.5", "k_step=0.5"])
    assert c.to_dict()["curriculum"] == {"k0": 0.5, "k_step": 0.5, "k_target": 3.0}
    assert TrainConfig(algo="ad-mappo", k_target=3.0).to_dict()["curriculum"] is None


@pytest.mark.parametrize("kw, algo, message", [
    (dict(select_min_speed=22.0), "mappo", "select_score are invalid without select_every"),
    (dict(select_score="worst"), "mappo", "select_score are invalid without select_every"),
    (dict(select_every=2, select_score="min"), "mappo",
     "select_score='min' is invalid: allowed mean, worst"),
    (dict(select_every=2, select_min_speed=-1.0), "mappo", "select_min_speed=-1.0 is invalid"),
    (dict(select_every=2, select_min_speed=True), "mappo", "select_min_speed=True is invalid"),
    (dict(select_every=-1), "mappo", "select_every=-1 is invalid"),
    (dict(select_every=2), "atla", "select_every=2 is invalid for algo='atla'"),
    (dict(select_every=2), "maacktr", "select_every=2 is invalid for algo='maacktr'"),
])
def test_checkpoint_selection_refuses_what_it_cannot_do(kw, algo, message):
    with pytest.raises(ScenarioError, match=message):
        extra = dict(k_target=5.0, victim="somewhere") if algo == "atla" else dict(k_target=None)
        cfg(algo=algo, ppo=TINY, **extra, **kw)


def test_checkpoint_selection_keeps_the_best_validated_policy_and_resumes_with_it(
        tmp_path, monkeypatch):
    from flax import serialization

    from camappo.experiments import train

    # 6 updates, validations at updates 4 and 6 (after 0.5 of training, every 2), 2 episodes
    monkeypatch.setattr(train, "SELECT_EPISODES", 2)
    sel = dataclasses.replace(TINY, total_env_steps=4 * 16 * 6)
    c = cfg(algo="mappo", k_target=None, ppo=sel, select_every=2)
    out = str(tmp_path / "run")
    run = Run(c, out, progress=False)
    scores = iter([[0.5, 0.75], [0.25, 0.5]])  # update 4 validates best, update 6 worse
    seen = []

    def validate(params, k):
        seen.append(jax.device_get(params))
        return {"success": next(scores), "avg_speed": [20.0 + len(seen), 19.0]}

    run._validate = validate
    run.train()
    rows = lines(f"{out}/metrics.jsonl")
    assert [l["validation_success"] for l in rows] == [None] * 3 + [[0.5, 0.75], None,
                                                                     [0.25, 0.5]]
    assert [l["validation_speed"] for l in rows] == [None] * 3 + [[21.0, 19.0], None,
                                                                   [22.0, 19.0]]
    from camappo.experiments.summary import variant_of

    # a selected policy is another learner's row in the summaries
    assert variant_of(json.load(open(f"{out}/config.json"))["train"]) == "select_every=2"
    chosen = json.load(open(f"{out}/selection.json"))
    assert chosen["update"] == 4 and chosen["score"] == pytest.approx(0.625)
    as_bytes = lambda p: serialization.to_bytes(p)  # noqa: E731
    assert open(f"{out}/policy.msgpack", "rb").read() == as_bytes(seen[0])
    assert open(f"{out}/policy_last.msgpack", "rb").read() == as_bytes(seen[1])
    assert as_bytes(seen[0]) != as_bytes(seen[1])
    # the checkpoint of update 6 carries the best policy: a resumed run still knows it
    restored = Run(c, out, resume=True, progress=False)
    restored._load(restored._init(jax.random.key(1)))
    assert restored.best["update"] == 4 and restored.best["score"] == pytest.approx(0.625)
    assert as_bytes(restored.best["params"]) == as_bytes(seen[0])
    assert chosen["min_speed"] == 0.0 and chosen["reaches_min_speed"]
    # with a speed floor of 20.5 m/s the slower update 4 (mean 20.0) ranks after update 6
    # (mean 20.5), however much more it succeeds
    floor = Run(cfg(algo="mappo", k_target=None, ppo=sel, select_every=2,
                    select_min_speed=20.5),
                str(tmp_path / "floor"), progress=False)
    stand_in = iter([{"success": [0.5, 0.75], "avg_speed": [21.0, 19.0]},
                     {"success": [0.25, 0.5], "avg_speed": [22.0, 19.0]}])
    floor._validate = lambda params, k: next(stand_in)
    floor.train()
    chosen = json.load(open(tmp_path / "floor" / "selection.json"))
    assert (chosen["update"], chosen["reaches_min_speed"]) == (6, True)
    assert chosen["score"] == pytest.approx(0.375)
    # validations every 4 updates of 6: at update 4, and after the last (it always competes)
    spaced = Run(cfg(algo="mappo", k_target=None, ppo=sel, select_every=4),
                 str(tmp_path / "spaced"), progress=False)
    assert [d for d in range(1, 7) if spaced._selects_at(d)] == [4, 6]
    # without the stand-in the validation plays the same episodes each time: the chosen
    # policy scores what it scored, the success rates are shares of 2 episodes
    real = Run(c, str(tmp_path / "other"), progress=False)
    a, b = real._validate(seen[0], 0.0), real._validate(seen[0], 0.0)
    assert a == b and all(2 * v == int(2 * v) for v in a["success"])
    assert all(0.0 < v < 40.0 for v in a["avg_speed"])  # m/s, below the kinematic clip
    # the last weights are evaluated beside the kept ones, into their own file: the numbers of
    # a run whose kept policy they are. Two updates apart, this tiny run's policies drive alike: the last is made a sharp one
    import shutil

    from camappo.experiments.evaluate import evaluate_run

    sharp = jax.tree_util.tree_map(lambda x: 50.0 * x, load_policy(out)[1])
    open(f"{out}/policy_last.msgpack", "wb").write(as_bytes(sharp))
    twin = tmp_path / "twin"
    twin.mkdir()
    shutil.copy(f"{out}/config.json", twin / "config.json")
    shutil.copy(f"{out}/policy_last.msgpack", twin / "policy.msgpack")
    last = evaluate_run(out, 1.0, 4, weights="last", scenarios=("ideal",))["results"]
    assert Path(f"{out}/eval_k1_sample_last.json").exists()
    assert not Path(f"{out}/eval_k1_sample.json").exists()
    assert last == evaluate_run(str(twin), 1.0, 4, scenarios=("ideal",))["results"]
    assert last != evaluate_run(out, 1.0, 4, scenarios=("ideal",))["results"]
    with pytest.raises(ScenarioError, match="weights='average' is invalid: allowed kept, last"):
        load_policy(out, "average")
    plain = Run(cfg(algo="mappo", k_target=None, ppo=TINY), str(tmp_path / "plain"),
                progress=False)
    plain.train()
    with pytest.raises(ScenarioError, match="has no policy_last.msgpack .* allowed: kept"):
        load_policy(str(tmp_path / "plain"), "last")
    with pytest.raises(ScenarioError, match="weights='last' is invalid with attack='learned'"):
        evaluate_run(out, 1.0, 2, weights="last", attack="learned", scenarios=("attack-first",))
    # the highway-env backend plays the same weights
    from camappo.experiments.fidelity import evaluate_backends

    on_both = evaluate_backends(out, "ideal", 1.0, 1, weights="last")["metrics"]
    assert on_both == evaluate_backends(str(twin), "ideal", 1.0, 1)["metrics"]
    assert on_both != evaluate_backends(out, "ideal", 1.0, 1)["metrics"]
    # a report reads the kept policy's evaluations only
    from camappo.experiments.report import load_trials

    (tmp_path / "grid" / "trials").mkdir(parents=True)
    shutil.copytree(out, tmp_path / "grid" / "trials" / "run")
    [trial] = load_trials(str(tmp_path / "grid"))
    assert [e.get("weights") for e in trial["evals"]] == [None]


def test_selection_ranks_by_the_speed_floor_first_then_by_the_success_score():
    from camappo.experiments.train import selection_rank

    slow = {"success": [1.0, 0.9], "avg_speed": [22.5, 21.4]}  # mean 21.95 m/s
    fast = {"success": [0.8, 0.7], "avg_speed": [22.0, 22.0]}
    assert selection_rank(slow, 22.0) == (False, pytest.approx(0.95))
    assert selection_rank(fast, 22.0) == (True, pytest.approx(0.75))
    assert selection_rank(fast, 22.0) > selection_rank(slow, 22.0)
    # no floor: success alone decides
    assert selection_rank(slow, 0.0) > selection_rank(fast, 0.0)
    # the worst rate: 0.9 for slow, 0.7 for fast; a checkpoint safe only when sampled ranks low
    assert selection_rank(slow, 22.0, "worst") == (False, pytest.approx(0.9))
    lopsided = {"success": [0.99, 0.85], "avg_speed": [22.0, 22.0]}  # mean 0.92
    even = {"success": [0.91, 0.90], "avg_speed": [22.0, 22.0]}  # mean 0.905
    assert selection_rank(lopsided, 22.0) > selection_rank(even, 22.0)
    assert selection_rank(even, 22.0, "worst") > selection_rank(lopsided, 22.0, "worst")


def test_a_mixture_run_validates_in_each_traffic_mode_apart(tmp_path, monkeypatch):
    from camappo.experiments import train
    from camappo.scenario import TRAFFIC_MODES, Scenario

    monkeypatch.setattr(train, "SELECT_EPISODES", 4)
    c = cfg(algo="ca-mappo", k_target=5.0, ppo=TINY, select_every=2, select_score="worst")
    mixture = Scenario().with_overrides(traffic="mixture", hdv_drivers="mixed")
    run = Run(c, str(tmp_path / "mix"), scenario=mixture, progress=False)
    scenarios, episodes = run._validation_scenarios(3.0)
    # each mode with its own HDV count, drivers and the training attack at K; half the episodes
    assert [s.traffic for s in scenarios] == list(TRAFFIC_MODES) and episodes == 2
    assert [s.hdv_count for s in scenarios] == [m.hdv_count for m in TRAFFIC_MODES.values()]
    assert {(s.hdv_drivers, s.attack_k) for s in scenarios} == {("mixed", 3.0)}
    # a stand-in evaluator: success = the HDVs of the mode's densest episode / 100, speed = 20
    # sampled, 10 greedy, so each rate says which mode and action choice played it
    played = []

    def evaluator_of(net, n, horizon):
        def evaluate(key, inputs, sc):
            played.append((n, sc.traffic, bool(inputs["greedy"])))
            return {"success": np.full(n, sc.hdv_count[1] / 100),
                    "avg_speed": np.full(n, 10.0 if inputs["greedy"] else 20.0)}
        return evaluate

    monkeypatch.setattr(train, "run_evaluator", evaluator_of)
    v = run._validate(None, 3.0)
    hdvs = [m.hdv_count[1] / 100 for m in TRAFFIC_MODES.values()]
    assert v == {"success": hdvs + hdvs, "avg_speed": [20.0] * 4 + [10.0] * 4}
    assert played == [(2, m, g) for g in (False, True) for m in TRAFFIC_MODES]
    # the mixture configuration's mean weighs each mode alike: greedy in sparse traffic (the
    # 5th rate) at 0.6 costs 0.4 / 8, not its 0.1 share of the mixture's episodes
    weak_sparse = {"success": [1.0] * 4 + [0.6, 1.0, 1.0, 1.0], "avg_speed": [20.0] * 8}
    assert train.selection_rank(weak_sparse, 0.0, "mean") == (True, pytest.approx(0.95))
    # a run in one mode validates there only, on all the episodes
    one = Run(c, str(tmp_path / "one"), progress=False)
    assert one._validation_scenarios(3.0) == ([train._training_scenario(c, Scenario(), 3.0)], 4)


def test_a_cross_checked_run_trains_loads_and_refuses_what_it_cannot_do(tmp_path):
    sc = Scenario().replace(v2v_check=True)
    Run(cfg(), str(tmp_path / "run"), sc, progress=False).train()
    net, params, conf = load_policy(str(tmp_path / "run"))
    assert conf["scenario"]["v2v_check"] is True
    # the network reads the twelve columns of every row of its frames
    assert params["params"]["obs_mean"].shape == (net.window * sc.obs_vehicles * 12,)
    with pytest.raises(ScenarioError, match="v2v_check=False is invalid for this run"):
        evaluate_run(str(tmp_path / "run"), 5.0, 2, overrides={"v2v_check": False})
    with pytest.raises(ScenarioError, match="smooth_coef=0.1 is invalid with v2v_check=True"):
        Run(cfg(ppo=dataclasses.replace(TINY, smooth_coef=0.1)), str(tmp_path / "b"), sc)
    with pytest.raises(ScenarioError, match="v2v_check=True is invalid for algo='atla'"):
        Run(cfg(algo="atla", k_target=5.0, victim=str(tmp_path / "run")),
            str(tmp_path / "c"), sc)
