"""The learned attack: an adversary trained with PPO against a frozen victim run."""

import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camappo import cli
from camappo.algos import adversary, ppo
from camappo.algos.ppo import PPOConfig
from camappo.experiments.summary import variant_of
from camappo.experiments.train import (Run, TrainConfig, config_from_args, load_policy,
                                       require_same_config)
from camappo.scenario import SLOWER, Scenario, ScenarioError

# test_train's tiny learner: the victim's compiled update comes from the compilation cache
TINY = PPOConfig(num_envs=4, num_steps=16, total_env_steps=4 * 16 * 5, num_minibatches=2,
                 update_epochs=1, hidden=(16, 16))
TINY_HP = ["--hp", "num_envs=4", "--hp", "num_steps=16", "--hp", "num_minibatches=2",
           "--hp", "update_epochs=1", "--hp", "hidden=(16, 16)"]


# One pytest worker trains the victim and runs every test of this module (make test's
# --dist loadgroup), instead of each worker training its own.
pytestmark = pytest.mark.xdist_group("adversary")


@pytest.fixture(scope="module")
def victim(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("victim") / "mappo")
    Run(TrainConfig(algo="mappo", ppo=TINY), out, progress=False).train()
    return out


def test_rollout_rewards_the_attacked_avs_with_minus_the_team_reward(victim):
    net_v, params_v, _ = load_policy(victim)
    sc = Scenario().replace(attack_k=5.0, attack_target="second-straight")
    rollout_of = adversary.rollout_against(net_v, params_v)
    net = ppo.make_network(TINY)
    reset, rollout = rollout_of(TINY, net, sc)
    params = net.init(jax.random.key(0), ppo.init_obs(sc))
    runner, ro = jax.jit(rollout)(reset(jax.random.key(1), params, None), sc)
    t = ro.traj
    # the director acts for the second-straight AV (slot 1) only
    assert bool(jnp.all(t.agent[..., 1])) and not bool(jnp.any(t.agent[..., [0, 2, 3, 4, 5]]))
    # every slot gets minus the team's mean reward (scaled), the same for all AVs
    assert np.allclose(t.reward, t.reward[..., :1])
    # its actions are the victim's possible actions, chosen by the director
    assert bool(jnp.all(jnp.take_along_axis(t.mask, t.action[..., None], -1)))
    # observations are the clean ones, normalised: what the attacked AV would see unattacked
    assert float(jnp.max(jnp.abs(t.obs))) <= sc.obs_clip


@pytest.mark.slow  # two victims' rollouts and an adversary run to compile; make test-all
def test_an_adversary_trains_against_the_greedy_victim_when_asked(victim, capsys):
    # a victim that prefers SLOWER by a hair: sampled, it acts nearly uniformly; greedy, it
    # always slows down, so the attacked AV (slot 1) falls to the lowest target speed, 10 m/s
    net_v, params_v, _ = load_policy(victim)
    actor = dict(params_v["params"]["actor"])
    last = sorted(actor)[-1]
    actor[last] = {"bias": jnp.zeros_like(actor[last]["bias"]).at[SLOWER].set(0.05),
                   "kernel": jnp.zeros_like(actor[last]["kernel"])}
    slow = {"params": {**params_v["params"], "actor": actor}}
    sc = Scenario().replace(attack_k=5.0, attack_target="second-straight")
    net = ppo.make_network(TINY)
    params = net.init(jax.random.key(0), ppo.init_obs(sc))
    vx = {}
    for greedy in (False, True):
        reset, rollout = adversary.rollout_against(net_v, slow, greedy)(TINY, net, sc)
        _, ro = jax.jit(rollout)(reset(jax.random.key(1), params, None), sc)
        vx[greedy] = np.asarray(ro.traj.obs[:, :, 1, 0, 3]) * sc.obs_range[2]  # [T, E] m/s
    assert np.all(np.diff(vx[True], axis=0) < 0.05) and np.all(vx[True][-1] < 11.0)
    assert np.all(vx[False].max(axis=0) > 20.0)
    # the command: --policy greedy trains into its own folder, which evaluate --policy greedy
    # uses; without it, the message says how to train it
    hp = ["--total-env-steps", str(4 * 16 * 2)] + TINY_HP
    ev = ["evaluate", victim, "--attack", "learned", "--target", "first-straight", "--k", "5",
          "--episodes", "3", "--policy", "greedy"]
    assert cli.main(ev) == 2 and "--policy greedy" in capsys.readouterr().err
    assert cli.main(["attack", victim, "--target", "first-straight", "--k", "5", "--policy",
                     "greedy"] + hp) == 0
    out = os.path.join(victim, "adversary", "first-straight_k5_greedy")
    assert json.load(open(os.path.join(out, "config.json")))["train"]["victim_policy"] == "greedy"
    assert cli.main(ev) == 0 and "| attack-first |" in capsys.readouterr().out
    with pytest.raises(ScenarioError, match="victim_policy='best' is invalid: allowed sample"):
        TrainConfig(algo="adversary", k_target=5.0, victim=victim, victim_policy="best")
    with pytest.raises(ScenarioError, match="victim_policy='greedy' is invalid for algo='atla'"):
        TrainConfig(algo="atla", k_target=5.0, victim=victim, victim_policy="greedy")


def test_attack_command_trains_resumes_and_evaluates(victim, capsys):
    argv = ["attack", victim, "--target", "first-straight", "--k", "5",
            "--total-env-steps", str(4 * 16 * 3)] + TINY_HP
    assert cli.main(argv) == 0
    out = os.path.join(victim, "adversary", "first-straight_k5")
    conf = json.load(open(os.path.join(out, "config.json")))
    assert conf["train"]["algo"] == "adversary" and conf["train"]["k_target"] == 5.0
    assert conf["train"]["victim"] == os.path.join("..", "..")  # relative: the folder can move
    assert conf["train"]["train_attack"] == "first-straight"
    assert len(open(os.path.join(out, "metrics.jsonl")).readlines()) == 3
    # a second training into the same folder must be asked for; --resume checks the recorded
    # settings (victim included) and continues (here: nothing left to train)
    assert cli.main(argv) == 2 and "--resume" in capsys.readouterr().err
    assert cli.main(argv + ["--resume"]) == 0
    assert len(open(os.path.join(out, "metrics.jsonl")).readlines()) == 3
    assert cli.main(argv[:-2] + ["--resume", "--hp", "hidden=(8,)"]) == 2  # other settings
    assert "other settings" in capsys.readouterr().err
    # evaluation under the learned attack: the ideal scenario and the trained target
    assert cli.main(["evaluate", victim, "--attack", "learned", "--target", "first-straight",
                     "--k", "5", "--episodes", "3"]) == 0
    table = capsys.readouterr().out
    assert "| attack-first |" in table and "| ideal |" in table
    # a target without an adversary: the message says how to train it
    assert cli.main(["evaluate", victim, "--attack", "learned", "--target", "second-straight",
                     "--k", "5", "--episodes", "3"]) == 2
    assert "camappo attack" in capsys.readouterr().err


def test_attack_command_names_bad_input(victim, tmp_path, capsys):
    assert cli.main(["attack", victim, "--target", "third-straight"]) == 2
    assert "target='third-straight'" in capsys.readouterr().err
    assert cli.main(["attack", str(tmp_path / "nothing")]) == 2
    assert "not a run directory" in capsys.readouterr().err
    with pytest.raises(ScenarioError, match="victim"):
        TrainConfig(algo="adversary", k_target=5.0)
    with pytest.raises(ScenarioError, match="victim"):
        TrainConfig(algo="mappo", victim=victim)


@pytest.mark.slow
def test_adversary_training_lowers_the_team_reward(tmp_path):
    # a victim that drives, then an adversary against it: the team's training return under
    # the attack falls from the first updates to the last
    victim = str(tmp_path / "mappo")
    Run(TrainConfig(algo="mappo", ppo=dataclasses.replace(
        TINY, num_envs=32, num_steps=64, total_env_steps=32 * 64 * 60, update_epochs=4,
        hidden=(64, 64))), victim, progress=False).train()
    assert cli.main(["attack", victim, "--target", "all", "--k", "5", "--total-env-steps",
                     str(32 * 64 * 30), "--hp", "num_envs=32", "--hp", "num_steps=64",
                     "--hp", "hidden=(64, 64)"]) == 0
    m = [json.loads(l) for l in open(os.path.join(victim, "adversary", "all_k5",
                                                  "metrics.jsonl"))]
    first = np.mean([x["episode_return"] for x in m[:5]])
    last = np.mean([x["episode_return"] for x in m[-5:]])
    assert last < first


def test_rollout_under_the_director_perturbs_only_the_attacked_avs_inside_the_box():
    # the hardening rollout: the second-straight AV's newest frame is the clean one moved by at
    # most K sigma per feature (presence untouched); every other AV sees the clean frame
    sc = Scenario().replace(attack_k=2.0, attack_target="second-straight")
    cfg = PPOConfig(num_envs=3, num_steps=6, hidden=(8,), num_minibatches=1)
    director = ppo.make_network(TINY)
    d_params = director.init(jax.random.key(0), ppo.init_obs(sc))
    net = ppo.make_network(cfg)
    runner_of = lambda key: ppo.RunnerState(d_params, None, None, None, None, None, key, 0)  # noqa: E731
    reset, rollout = adversary.rollout_under(director, runner_of)(cfg, net, sc)
    runner = reset(jax.random.key(1), net.init(jax.random.key(2), ppo.init_obs(sc)), None)
    _, rows0, _, who = runner.memory
    assert not bool(jnp.any(who))  # no mixing asked: the learning director attacks everywhere
    runner1, ro = jax.jit(rollout)(runner, sc)
    seen = np.asarray(ro.traj.obs[0])  # the first decision's inputs, normalised [E, A, N, 5]
    clean = np.asarray(jax.device_get(adversary.normalise(sc, rows0)))
    scale = np.asarray((1.0,) + tuple(sc.obs_range))
    diff = (seen - clean) * scale  # back to physical units
    others = [0, 2, 3, 4, 5]
    assert np.allclose(diff[:, others], 0.0, atol=1e-4)
    assert np.allclose(diff[..., 0], 0.0)  # presence
    eps = np.asarray(sc.attack_sigma) * 2.0
    assert np.all(np.abs(diff[:, 1, :, 1:]) <= eps + 1e-3)
    present = clean[:, 1, :, 0] > 0
    assert np.abs(diff[:, 1, :, 1:][present]).max() > 0.1 * eps.min()  # it does push
    # the director's parameters ride along unchanged
    assert jax.tree_util.tree_all(jax.tree_util.tree_map(
        lambda a, b: bool(jnp.all(a == b)), runner1.memory[0].params, d_params))


def test_atla_hardens_a_policy_keeps_its_network_and_resumes(victim, tmp_path, capsys):
    out = str(tmp_path / "hardened")
    argv = ["train", "--algo", "atla", "--victim", victim, "--k-target", "5",
            "--train-attack", "second-straight", "--out", out,
            "--total-env-steps", str(4 * 16 * 3), "--hp", "num_envs=4", "--hp", "num_steps=16",
            "--hp", "num_minibatches=2", "--hp", "update_epochs=1"]
    assert cli.main(argv) == 0
    conf = json.load(open(os.path.join(out, "config.json")))["train"]
    assert conf["algo"] == "atla" and conf["victim"] == os.path.relpath(victim, out)
    assert conf["hardening_round"] == 1
    assert conf["ppo"]["hidden"] == [16, 16]  # the victim's network, not the default 128 x 128
    lines = [json.loads(l) for l in open(os.path.join(out, "metrics.jsonl"))]
    assert len(lines) == 3 and all("adversary_episode_return" in l for l in lines)
    # it started from the victim's policy and moved away from it
    _, start, _ = load_policy(victim)
    _, hardened, _ = load_policy(out)
    moved = jax.tree_util.tree_map(lambda a, b: float(jnp.max(jnp.abs(a - b))), start, hardened)
    assert 0 < max(jax.tree_util.tree_leaves(moved["params"]["actor"])) < 1.0
    # the checkpoint holds the director's runner too (its PRNG key included) and resumes
    run = Run(TrainConfig(algo="atla", k_target=5.0, victim=os.path.abspath(victim),
                          train_attack="second-straight", ppo=dataclasses.replace(
                              TINY, total_env_steps=4 * 16 * 3)), out, resume=True,
              progress=False)
    template = run._init(jax.random.key(7))
    loaded = run._load(template)
    assert int(loaded.update) == 3 and int(loaded.memory[0].update) == 3
    assert jax.dtypes.issubdtype(loaded.memory[0].key.dtype, jax.dtypes.prng_key)
    assert cli.main(argv + ["--resume"]) == 0  # nothing left: no line added
    assert len(open(os.path.join(out, "metrics.jsonl")).readlines()) == 3
    # a network other than the victim's, an adversary as victim, no victim: named errors
    capsys.readouterr()
    assert cli.main(argv[:-8] + ["--out", str(tmp_path / "x"), "--hp", "hidden=(8,)"]) == 2
    assert "hidden=(8,) (the victim's: (16, 16)) is invalid" in capsys.readouterr().err
    adv_dir = os.path.join(victim, "adversary", "first-straight_k5")
    if not os.path.exists(os.path.join(adv_dir, "policy.msgpack")):
        Run(TrainConfig(algo="adversary", k_target=5.0, victim=os.path.abspath(victim),
                        ppo=TINY), adv_dir, progress=False).train()
    bad = argv.copy()
    bad[bad.index(victim)] = adv_dir
    assert cli.main(bad + ["--out", str(tmp_path / "y")]) == 2
    assert "its algo is 'adversary'" in capsys.readouterr().err
    with pytest.raises(ScenarioError, match="victim=None is invalid for algo='atla'"):
        TrainConfig(algo="atla", k_target=5.0)
    # hardening the hardened run is a second round, and summaries keep the rounds apart
    again = TrainConfig(algo="atla", k_target=5.0, victim=out)
    assert again.hardening_round == 2
    assert variant_of(again.to_dict()) == "hardening_round=2"
    assert variant_of(conf) == "hardening_round=1"
    with pytest.raises(ScenarioError, match="hardening_round=1 is invalid for algo='mappo'"):
        TrainConfig(algo="mappo", hardening_round=1)
    # the run and its victim moved together still resume; another victim is refused
    moved = str(tmp_path / "moved" / "a" / "hardened")  # as deep as out below their root
    moved_victim = os.path.normpath(os.path.join(moved, conf["victim"]))
    shutil.copytree(out, moved)
    shutil.copytree(victim, moved_victim)
    cfg = config_from_args("atla", 5.0, victim=moved_victim, overrides=argv[-7::2],
                           total_env_steps=4 * 16 * 3, train_attack="second-straight")
    require_same_config(moved, cfg, Scenario())
    with pytest.raises(ScenarioError, match="victim: '.*' in the run"):
        require_same_config(moved, dataclasses.replace(cfg, victim=victim), Scenario())


def _peaked(net, params, action):
    """``params`` with the actor's last layer replaced so that it always wants ``action``."""
    actor = dict(params["params"]["actor"])
    last = sorted(actor)[-1]
    bias = jnp.zeros_like(actor[last]["bias"]).at[action].set(50.0)
    actor[last] = {"bias": bias, "kernel": jnp.zeros_like(actor[last]["kernel"])}
    return {"params": {**params["params"], "actor": actor}}


def test_mixed_hardening_draws_each_episodes_attacker_and_applies_it():
    # the shares of the attackers over many episodes: 0.5 learning / 0.3 frozen / 0.2 Gaussian,
    # the frozen ones uniformly among the 3 of the population
    who = np.asarray(adversary.attackers(jax.random.key(0), 20000, 3, 0.3, 0.2))
    share = np.bincount(who, minlength=5) / who.size
    assert np.allclose(share, [0.5, 0.1, 0.1, 0.1, 0.2], atol=0.015)
    assert not np.any(np.asarray(adversary.attackers(jax.random.key(1), 100, 0, 0.0, 0.0)))
    # the goals: where the environment's attacker is frozen director j, director j's choice;
    # where it is the learning one, the learning one's
    sc = Scenario().replace(attack_k=2.0, attack_target="all")
    d_net = ppo.make_network(TINY)
    base = d_net.init(jax.random.key(0), ppo.init_obs(sc))
    live, one, two = (_peaked(d_net, base, a) for a in (1, 3, 4))
    population = jax.tree_util.tree_map(lambda *x: jnp.stack(x), one, two)
    clean = jnp.zeros((3, sc.max_avs) + ppo.init_obs(sc).shape[-2:])
    mask = jnp.ones((3, sc.max_avs, 5), bool)
    g = adversary.goals(jax.random.key(2), d_net, live, population, jnp.array([0, 1, 2]), clean,
                        mask)
    assert np.array_equal(np.asarray(g), np.repeat([[1], [3], [4]], sc.max_avs, axis=1))
    # Gaussian episodes (share 1): the attacked AV sees Eq. 13's unbounded noise, not the box
    sc = sc.replace(attack_target="second-straight")
    cfg = PPOConfig(num_envs=3, num_steps=4, hidden=(8,), num_minibatches=1)
    net = ppo.make_network(cfg)
    runner_of = lambda key: ppo.RunnerState(base, None, None, None, None, None, key, 0)  # noqa: E731
    reset, rollout = adversary.rollout_under(d_net, runner_of, gaussian_share=1.0)(cfg, net, sc)
    runner = reset(jax.random.key(1), net.init(jax.random.key(2), ppo.init_obs(sc)), None)
    _, rows0, _, who = runner.memory
    assert np.all(np.asarray(who) == 1)  # P + 1 with no population
    _, ro = jax.jit(rollout)(runner, sc)
    scale = np.asarray((1.0,) + tuple(sc.obs_range))
    clean = np.asarray(adversary.normalise(sc, rows0))
    diff = (np.asarray(ro.traj.obs[0]) - clean) * scale
    assert np.allclose(diff[:, [0, 2, 3, 4, 5]], 0.0, atol=1e-4)
    present = clean[:, 1, :, 0] > 0
    z = diff[:, 1, :, 1:][present] / (np.asarray(sc.attack_sigma) * 2.0)  # N(0, 1) if Eq. 13
    assert np.mean(np.abs(z) > 1.0) > 0.15 and 0.6 < np.std(z) < 1.5
    with pytest.raises(ValueError, match="needs a population"):
        adversary.rollout_under(d_net, runner_of, population_share=0.5)


def test_mixed_hardening_options_are_atlas_recorded_and_validated(victim, tmp_path):
    from camappo.experiments.train import config_record

    adv_dir = str(tmp_path / "adversary")  # a stand-in: the tiny victim's files as an adversary
    shutil.copytree(victim, adv_dir, ignore=shutil.ignore_patterns("adversary"))
    conf = json.load(open(os.path.join(adv_dir, "config.json")))
    conf["train"]["algo"] = "adversary"
    json.dump(conf, open(os.path.join(adv_dir, "config.json"), "w"))
    mixed = TrainConfig(algo="atla", k_target=5.0, victim=victim, population=[adv_dir, adv_dir],
                        population_share=0.25, gaussian_share=0.5)
    out = str(tmp_path / "hardened")
    rec = config_record(mixed, Scenario(), out)["train"]
    assert rec["population"] == [os.path.relpath(adv_dir, out)] * 2
    assert variant_of(mixed.to_dict()) == "hardening_round=1, population=2@0.25, gaussian_share=0.5"
    os.makedirs(out)
    json.dump(_as_json_record(mixed, out), open(os.path.join(out, "config.json"), "w"))
    require_same_config(out, mixed, Scenario())  # the relative paths read back as the same
    with pytest.raises(ScenarioError, match="gaussian_share: 0.5 in the run, 0.25 now"):
        require_same_config(out, dataclasses.replace(mixed, gaussian_share=0.25), Scenario())
    for kw, msg in [({"gaussian_share": 1.5}, r"gaussian_share=1.5 is invalid: allowed a "
                                              r"probability in \[0, 1\]"),
                    ({"population_share": 0.3}, "population_share=0.3 is invalid with 0 frozen"),
                    ({"population": [adv_dir]}, "population_share=0.0 is invalid with 1 frozen"),
                    ({"population": [adv_dir], "population_share": 0.7, "gaussian_share": 0.5},
                     "allowed a sum <= 1")]:
        with pytest.raises(ScenarioError, match=msg):
            TrainConfig(algo="atla", k_target=5.0, victim=victim, **kw)
    with pytest.raises(ScenarioError, match="population='d' is invalid: allowed a list"):
        TrainConfig(algo="atla", k_target=5.0, victim=victim, population="d",
                    population_share=0.5)
    with pytest.raises(ScenarioError, match="gaussian_share=0.5 is invalid for algo='mappo'"):
        TrainConfig(algo="mappo", gaussian_share=0.5)
    # a population member that is no adversary, of another network than atla's director's (the
    # tiny one), or missing, is named by the field
    with pytest.raises(ScenarioError, match="population='.*' is invalid: its algo is 'mappo'"):
        config_from_args("atla", 5.0, victim=victim, population=[victim], population_share=0.5)
    with pytest.raises(ScenarioError, match=r"hidden=\(16, 16\) \(atla's director: "
                                            r"\(128, 128\)\)"):
        config_from_args("atla", 5.0, victim=victim, population=[adv_dir], population_share=0.5)
    with pytest.raises(ScenarioError, match="population='/nowhere' is invalid: .*no config.json"):
        config_from_args("atla", 5.0, victim=victim, population=["/nowhere"],
                         population_share=0.5)


def _as_json_record(cfg, run_dir):
    from camappo.experiments.train import config_record

    return json.loads(json.dumps(config_record(cfg, Scenario(), run_dir), default=list))


@pytest.mark.slow  # a base, an adversary and two ATLA rounds to compile (~17-30 s); make test-all
def test_the_defence_trains_every_stage_into_its_layout_and_resumes_without_retraining(tmp_path):
    from camappo.configs import Config, Defence, Round
    from camappo.experiments.train import train_defence

    net = ("obs_stack=2", "hidden=(16, 16)", "num_envs=4", "num_steps=16", "num_minibatches=2",
           "update_epochs=1")
    tiny = Defence(base=Config("ad-mappo", 5.0, "all-or-none", 64, net),
                   rounds=(Round((5,), "all-or-none"),
                           Round((6,), "either-straight", population_share=0.5,
                                 gaussian_share=0.2, options=("smooth_coef=0.1",))),
                   round_options=net, round_steps=64, k_target=5.0,
                   adversary_target="second-straight", adversary_steps=64,
                   adversary_options=("num_envs=4", "num_steps=16", "num_minibatches=2"))
    out = tmp_path / "defence"
    train_defence(0, str(out), progress=False, defence=tiny)
    base, first = out / "stages" / "base", out / "stages" / "round1"
    adv = first / "adversary" / "second-straight_k5"
    for d in (base, first, adv, out):
        assert (d / "policy.msgpack").exists()
    last = json.load(open(out / "config.json"))["train"]
    assert (last["algo"], last["seed"], last["hardening_round"], last["victim"]) == \
        ("atla", 6, 2, os.path.join("stages", "round1"))
    assert last["population"] == [os.path.join("stages", "round1", "adversary",
                                               "second-straight_k5")]
    assert last["ppo"]["smooth_coef"] == 0.1 and last["gaussian_share"] == 0.2
    assert json.load(open(base / "config.json"))["train"]["train_attack"] == "all-or-none"
    # a rerun finds every stage finished: nothing is trained again
    stamps = {d: (d / "policy.msgpack").stat().st_mtime_ns for d in (base, first, adv, out)}
    train_defence(0, str(out), progress=False, defence=tiny)
    assert stamps == {d: (d / "policy.msgpack").stat().st_mtime_ns for d in stamps}
    # a stage of other settings is named, not reused
    other = dataclasses.replace(tiny, round_steps=128)
    with pytest.raises(ScenarioError, match="total_env_steps: 64 in the run, 128 now"):
        train_defence(0, str(out), progress=False, defence=other)


@pytest.mark.slow  # a cross-checked victim and the director's rollout to compile; make test-all
def test_a_cross_checked_victim_sees_the_disagreement_the_director_causes(tmp_path):
    checked = Scenario().replace(v2v_check=True)
    out = str(tmp_path / "victim")
    Run(TrainConfig(algo="mappo", ppo=TINY), out, checked, progress=False).train()
    net_v, params_v, _ = load_policy(out)
    sc = checked.replace(attack_k=5.0, attack_target="second-straight")
    net = ppo.make_network(TINY)
    reset, rollout = adversary.rollout_against(net_v, params_v, v2v={"v2v_check": True})(
        TINY, net, sc.replace(v2v_check=False))
    params = net.init(jax.random.key(0), ppo.init_obs(sc.replace(v2v_check=False)))
    runner, ro = jax.jit(rollout)(reset(jax.random.key(1), params, None), sc)
    assert ro.traj.obs.shape[-1] == 5  # the director reads the paper's columns
    stack = np.asarray(runner.memory[1])  # the victim's last input [E, A, N, 12]
    assert stack.shape[-1] == 12
    attacked, seen = stack[:, 1], stack[:, 1, :, 5] > 0
    assert (np.abs(attacked[..., 6:10]).max(-1)[seen] > 0).all()  # PGD moved the attacked view
