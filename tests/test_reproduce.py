"""The reproduction pipeline on a tiny grid: interrupted and rerun, it finishes without redoing
finished trials, and its report has the paper's tables and the figures."""

import dataclasses
import json
import os
import subprocess
import sys
import time

import pytest

from camappo import cli
from camappo.experiments import reproduce as rp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Sampled and greedy evaluations, and a planner row of 4 plans x 2 decisions
TINY = rp.Preset("tiny", seeds=(0,), k_targets=(1.0,), eval_ks=(1.0,), episodes=2,
                 ppo_steps=4 * 16 * 2, acktr_steps=4 * 16 * 2, obs_sweep=(), num_envs=4,
                 num_steps=16, mpc_plans=4, mpc_horizon=2)
THREE = rp.dataclasses.replace(TINY, algos=("mappo", "ad-mappo", "ca-mappo"))
FEW = dict(policies=("sample",), mpc_plans=0)  # the other tests: sampled only, no planner
STEPS = TINY.ppo_steps  # one budget: the learning-rate schedule's update count is compiled in
# The tests that train TINY's MAPPO trial run in one pytest worker (make test's --dist
# loadgroup): there the trial's update is traced and compiled once (ppo.make_update keeps it).
TRIAL_GROUP = pytest.mark.xdist_group("tiny-trial")


@TRIAL_GROUP
def test_killed_reproduction_resumes_and_reports(tmp_path, monkeypatch):
    # three learners: MAACKTR's trial is the same run_trial (its Run: test_train), and its
    # compilation cost a fifth of this test
    monkeypatch.setitem(rp.PRESETS, "tiny", THREE)
    out = str(tmp_path / "repro")
    trained = []
    real = rp.run_trial

    def killed_at_third(trial, root, preset, progress=True):
        if len(trained) == 2:
            raise KeyboardInterrupt  # the process dies during the third trial
        trained.append(trial.name)
        return real(trial, root, preset, progress)

    monkeypatch.setattr(rp, "run_trial", killed_at_third)
    with pytest.raises(KeyboardInterrupt):
        rp.reproduce("tiny", out, progress=False)
    finished = sorted(os.listdir(os.path.join(out, "trials")))
    assert finished == sorted(trained) and len(trained) == 2
    stamps = {n: os.path.getmtime(os.path.join(out, "trials", n, "done.json")) for n in finished}
    killed = json.load(open(os.path.join(out, "timing.json")))["invocations"]
    assert len(killed) == 1 and killed[0]["wall_s"] > 0  # the killed invocation's time is kept

    monkeypatch.setattr(rp, "run_trial", real)
    result = rp.reproduce("tiny", out, progress=False)
    assert result["failures"] == {} and result["trials"] == 3
    for n, t in stamps.items():  # finished trials were not redone
        assert os.path.getmtime(os.path.join(out, "trials", n, "done.json")) == t
    rows = json.load(open(os.path.join(out, "summary.json")))
    assert len(rows) == 3 * 3 * 2 and {r["algo"] for r in rows} == {"mappo", "ad-mappo",
                                                                     "ca-mappo"}
    assert {r["policy"] for r in rows} == {"sample", "greedy"}
    assert json.load(open(os.path.join(out, "mpc.json")))["episodes"] == 2
    runs = json.load(open(os.path.join(out, "timing.json")))["invocations"]
    assert len(runs) == 2 and runs[0]["wall_s"] == killed[0]["wall_s"]
    report = open(os.path.join(out, "REPORT.md")).read()
    assert "over 2 invocation(s)" in report
    assert "## Table 2" in report and "## Table 3" in report and "(paper 0.72)" in report
    assert "greedy actions (argmax)" in report and "| mpc planner, true state (4 plans x 2)" in report
    assert "## CA-MAPPO against the 0.70 success bar" in report and "finished trials" in report
    curves = json.load(open(os.path.join(out, "curves.json")))
    assert set(curves) == set(os.listdir(os.path.join(out, "trials")))
    assert all(len(c["env_steps"]) == 2 == len(c["episode_return"]) for c in curves.values())
    for png in ("fig6_reward.png", "fig7_speed.png", "fig5_speeds.png"):
        assert os.path.getsize(os.path.join(out, png)) > 1000
    # a grid whose settings changed since (here the PPO budget) refuses the old trials up front
    monkeypatch.setitem(rp.PRESETS, "tiny", rp.dataclasses.replace(THREE, ppo_steps=4 * 16 * 3))
    with pytest.raises(rp.ScenarioError, match=r"ppo\.total_env_steps: 128 in the run, 192 now"):
        rp.reproduce("tiny", out, progress=False)
    # the report is rebuilt from the run directories alone, with its preset's K only: an
    # evaluation at another K (a trial reused from another preset) stays out of it
    os.remove(os.path.join(out, "REPORT.md"))
    mappo = os.path.join(out, "trials", "mappo_s0")
    other = json.load(open(os.path.join(mappo, "eval_k1_sample.json")))
    json.dump({**other, "k": 3.0}, open(os.path.join(mappo, "eval_k3_sample.json"), "w"))
    assert cli.main(["report", out]) == 0 and os.path.exists(os.path.join(out, "REPORT.md"))
    assert "## Table 4" not in open(os.path.join(out, "REPORT.md")).read()
    assert {r["k"] for r in json.load(open(os.path.join(out, "summary.json")))} == {1.0}


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return "\tZ" not in next(l for l in f if l.startswith("State:"))
    except (FileNotFoundError, StopIteration):
        return False


@pytest.mark.slow  # the local pool (make run uses it); make test-all
def test_parallel_jobs_pin_trials_to_their_cores_and_record_failures(tmp_path, monkeypatch,
                                                                       capfd):
    # a sweep point with N = 0 observed vehicles fails inside its worker; the others go on
    tiny2 = rp.dataclasses.replace(TINY, name="tiny2", algos=("mappo", "ad-mappo", "ca-mappo"),
                                   obs_sweep=(0,), **FEW)
    monkeypatch.setitem(rp.PRESETS, "tiny2", tiny2)
    out = str(tmp_path / "repro")
    if sys.platform.startswith("linux"):  # killed while both workers train: they end with it
        code = ("from camappo.experiments import reproduce as rp\n"
                f"rp.PRESETS['tiny2'] = rp.preset_from_dict({rp.dataclasses.asdict(tiny2)!r})\n"
                f"rp.reproduce('tiny2', {out!r}, jobs=2)\n")
        proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
        pids = []
        for line in proc.stdout:
            if "started" in line:
                pids.append(int(line.rsplit("pid ", 1)[1].rstrip(")\n")))
                if len(pids) == 2:
                    break
        proc.kill()
        proc.wait()
        deadline = time.time() + 20
        while any(map(_alive, pids)) and time.time() < deadline:
            time.sleep(0.2)
        assert not any(map(_alive, pids))
    result = rp.reproduce("tiny2", out, progress=False, jobs=2)
    assert result["trials"] == 4 and list(result["failures"]) == ["mappo_n0_s0"]
    assert "obs_vehicles=0" in result["failures"]["mappo_n0_s0"]
    done = sorted(os.listdir(os.path.join(out, "trials")))
    records = [json.load(open(os.path.join(out, "trials", n, "done.json")))
               for n in done if n != "mappo_n0_s0"]
    assert len(records) == 3
    ca = json.load(open(os.path.join(out, "trials", "ca-mappo_k1_s0", "config.json")))
    # K0 = 0: CA-MAPPO at K_target 1 is a curriculum of its own, trained, not Ad-MAPPO's copy
    assert "same_as" not in ca and ca["train"]["curriculum"]["k0"] == 0.0
    groups = rp.cpu_groups(2)
    if groups is not None:  # each trial ran on one worker's half of the cores
        assert all(r["cpus"] in groups for r in records)
    rows = json.load(open(os.path.join(out, "summary.json")))
    assert len(rows) == 3 * 3
    assert json.load(open(os.path.join(out, "failures.json"))) == result["failures"]
    assert json.load(open(os.path.join(out, "timing.json")))["invocations"][-1]["jobs"] == 2
    assert "Trials at a time per invocation: 2, 2" in open(os.path.join(out, "REPORT.md")).read()
    # rerun: nothing left but the failing trial, which fails again; finished ones are kept
    stamps = [os.path.getmtime(os.path.join(out, "trials", r["name"], "done.json"))
              for r in records]
    assert list(rp.reproduce("tiny2", out, progress=False, jobs=2)["failures"]) == ["mappo_n0_s0"]
    assert stamps == [os.path.getmtime(os.path.join(out, "trials", r["name"], "done.json"))
                      for r in records]
    # a finished trial that lacks an evaluation gets it from a worker, not from the parent
    lost = os.path.join(out, "trials", "mappo_s0", "eval_k1_sample.json")
    os.remove(lost)
    capfd.readouterr()
    rp.reproduce("tiny2", out, progress=True, jobs=2)
    said = capfd.readouterr().out
    assert os.path.exists(lost) and "started mappo_s0" in said and "evaluations only" in said
    assert "mappo_s0 evaluated" in said


def test_invocation_time_is_kept_between_trials_too(tmp_path):
    invocation = rp._Invocation(str(tmp_path), trials=3, jobs=2, heartbeat_s=0.05)
    time.sleep(0.5)  # a long trial, with no trial finishing
    entry = json.load(open(tmp_path / "timing.json"))["invocations"][0]
    assert entry["wall_s"] >= 0.3 and entry["jobs"] == 2  # written by the heartbeat
    invocation.close(failed=1)
    assert not invocation._beat.is_alive()
    entry = json.load(open(tmp_path / "timing.json"))["invocations"][0]
    assert entry["failed"] == 1 and entry["wall_s"] >= 0.5


def test_parallel_progress_says_how_long_the_rest_takes():
    from camappo.experiments.reproduce import eta_text

    # 4 trials left at the mean of 600 s and 1,200 s, two at a time: 4 * 900 / 2 = 1,800 s
    assert eta_text([600.0, 1200.0], 4, 2) == \
        "; 4 left, about 30 min to go at the mean trial time so far (2 at a time)"
    assert eta_text([40.0], 1, 1) == \
        "; 1 left, about 40 s to go at the mean trial time so far (1 at a time)"
    assert "about 2.5 h" in eta_text([3000.0], 6, 2)  # 9,000 s
    assert eta_text([], 3, 2) == "" and eta_text([100.0], 0, 2) == ""


def test_cpu_groups_split_the_cores_evenly(monkeypatch):
    monkeypatch.setattr(rp.os, "sched_getaffinity", lambda pid: {4, 0, 1, 2, 3}, raising=False)
    monkeypatch.setattr(rp.os, "sched_setaffinity", lambda pid, cpus: None, raising=False)
    assert rp.cpu_groups(1) == [[0, 1, 2, 3, 4]]
    assert rp.cpu_groups(2) == [[0, 1, 2], [3, 4]]
    assert rp.cpu_groups(5) == [[0], [1], [2], [3], [4]]
    assert rp.cpu_groups(6) is None  # more jobs than cores: not pinned


def test_a_maacktr_trial_trains_with_its_own_budget_and_the_presets_rollout():
    # the killed reproduction above runs three learners; MAACKTR's trial differs only here
    preset = rp.dataclasses.replace(TINY, acktr_steps=4 * 16 * 7)
    acktr = rp.train_config(rp.Trial("maacktr", None, 0), preset, "x")
    assert acktr.algo == "maacktr" and acktr.acktr.total_env_steps == 4 * 16 * 7
    assert (acktr.acktr.num_envs, acktr.acktr.num_steps) == (4, 16)
    assert rp.train_config(rp.Trial("mappo", None, 0), preset, "x").ppo.total_env_steps == STEPS


def test_paper_grid_runs_the_hardest_level_first():
    trials = rp.grid(rp.PRESETS["paper"])
    # 24 grid points + the sweep over N = 4..10 (with its own budget, so N = 8 included)
    assert len(trials) == 3 * (2 + 2 * 3) + 7
    assert len({t.name for t in trials}) == len(trials)
    first = trials[:12]  # every seed's mappo, maacktr, ad-mappo K5, ca-mappo K5: Table 5
    assert {(t.algo, t.k_target) for t in first} == {
        ("mappo", None), ("maacktr", None), ("ad-mappo", 5.0), ("ca-mappo", 5.0)}
    assert [t.k_target for t in trials[12:24]] == [3.0] * 6 + [1.0] * 6
    assert all(t.sweep for t in trials[24:]) and not any(t.sweep for t in trials[:24])
    assert [t.name for t in trials[24:]][:5] == [f"mappo_n{n}_s0" for n in range(4, 9)]
    assert [t.obs_vehicles for t in trials[24:]] == list(range(4, 11))
    same = rp.dataclasses.replace(rp.PRESETS["paper"], sweep_steps=rp.PRESETS["paper"].ppo_steps)
    assert [t.obs_vehicles for t in rp.grid(same) if t.sweep] == [4, 5, 6, 7, 9, 10]
    # the results preset: the PPO family on the recommended configuration's options, Ad-/CA-MAPPO
    # against either straight, CA-MAPPO also against the paper's first straight; MAACKTR (no
    # options) is the paper's
    results = rp.grid(rp.PRESETS["results"])
    assert len(results) == 3 * 5
    assert {t.name for t in results if t.seed == 0} == {
        "mappo_s0", "maacktr_s0", "ad-mappo_k5_vs-either-straight_s0",
        "ca-mappo_k5_vs-either-straight_s0", "ca-mappo_k5_s0"}
    from camappo.configs import CONFIGS

    options = dict(o.split("=", 1) for o in CONFIGS["recommended"].options
                   + CONFIGS["recommended"].run)
    for t in results:
        config = rp.train_config(t, rp.PRESETS["results"], "somewhere")
        if t.algo == "maacktr":  # the paper grid's run, reusable there and here
            assert config == rp.train_config(t, rp.PRESETS["paper"], "somewhere")
        else:
            assert config.ppo.update_epochs == int(options["update_epochs"]) == 2
            assert config.ppo.lane_features and config.ppo.obs_stack == 4
            assert config.select_every == int(options["select_every"]) == 20
            assert config.ppo.hidden == (64, 64) and config.select_min_speed == 22
            assert config.select_score == "worst"
            assert config.ppo.total_env_steps == 3_800_000 == CONFIGS["recommended"].total_env_steps


@TRIAL_GROUP
def test_a_trial_finished_by_another_preset_gets_the_missing_evaluations(tmp_path):
    one = rp.Preset("one", seeds=(0,), algos=("mappo",), eval_ks=(1.0,), episodes=2,
                    ppo_steps=STEPS, obs_sweep=(), num_envs=4, num_steps=16, **FEW)
    trial = rp.Trial("mappo", None, 0)
    rp.run_trial(trial, str(tmp_path), one, progress=False)
    run_dir = tmp_path / "trials" / trial.name
    assert sorted(p.name for p in run_dir.glob("eval_*.json")) == ["eval_k1_sample.json"]
    stamp = (run_dir / "done.json").stat().st_mtime
    rp.run_trial(trial, str(tmp_path), rp.dataclasses.replace(one, eval_ks=(1.0, 3.0)),
                 progress=False)
    assert sorted(p.name for p in run_dir.glob("eval_*.json")) == [
        "eval_k1_sample.json", "eval_k3_sample.json"]
    assert (run_dir / "done.json").stat().st_mtime == stamp  # not retrained


def test_a_configuration_trains_the_ppo_family_and_a_run_of_another_refuses_reuse(
        tmp_path, monkeypatch):
    from camappo.configs import CONFIGS
    from camappo.experiments.train import config_record
    from camappo.scenario import ScenarioError

    plain = rp.PRESETS["quick"]
    rec = rp.dataclasses.replace(plain, config="recommended")
    mappo, acktr = rp.Trial("mappo", None, 0), rp.Trial("maacktr", None, 0)
    here = str(tmp_path)
    with_, without = rp.train_config(mappo, rec, here), rp.train_config(mappo, plain, here)
    assert (with_.ppo.update_epochs, with_.ppo.lane_features, with_.ppo.collision_weight,
            with_.select_every) == (2, True, 2000, 20)
    assert (without.ppo.update_epochs, without.ppo.lane_features, without.select_every) == \
        (4, False, 0)
    fields = [o.split("=")[0] for o in CONFIGS["recommended"].options]
    # nothing but the configuration's fields differs
    assert rp.dataclasses.replace(with_.ppo, **{f: getattr(without.ppo, f) for f in fields}) \
        == without.ppo
    assert rp.train_config(acktr, rec, here) == rp.train_config(acktr, plain, here)  # none there
    # a run trained without the options is not reused by the preset with them, before any work
    run_dir = tmp_path / "trials" / mappo.name
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps(config_record(
        rp.train_config(mappo, plain, str(run_dir)), rp.trial_scenario(mappo)), default=str))
    monkeypatch.setitem(rp.PRESETS, "quick-rec", rp.dataclasses.replace(rec, name="quick-rec"))
    with pytest.raises(ScenarioError, match="collision_weight: 1000.0 in the run, 2000 now"):
        rp.reproduce("quick-rec", str(tmp_path), progress=False)
    assert not (tmp_path / "preset.json").exists()


def test_bad_preset_and_executor_are_named(tmp_path):
    from camappo.scenario import ScenarioError

    with pytest.raises(ScenarioError, match="preset"):
        rp.reproduce("huge", str(tmp_path))
    with pytest.raises(ScenarioError, match="executor"):
        rp.reproduce("quick", str(tmp_path), executor="slurm")
    for jobs in (0, -1, 1.5):
        with pytest.raises(ScenarioError, match=f"jobs={jobs!r} is invalid"):
            rp.reproduce("quick", str(tmp_path), jobs=jobs)
    with pytest.raises(ScenarioError, match="jobs=2 is invalid with executor='ray'"):
        rp.reproduce("quick", str(tmp_path), executor="ray", jobs=2)
    for ks in ((), (-1.0,), (float("inf"),)):
        with pytest.raises(ScenarioError, match="eval_ks=.* is invalid"):
            rp.reproduce("quick", str(tmp_path / "ks"), eval_ks=ks)
    assert not (tmp_path / "ks").exists()  # refused before any work
    with pytest.raises(SystemExit) as exit_:  # argparse: "argument --jobs: 0 is invalid"
        cli.main(["reproduce", "--jobs", "0", "--out", str(tmp_path / "x")])
    assert exit_.value.code == 2
    assert cli.main(["report", str(tmp_path / "nothing")]) == 2


@pytest.mark.slow
def test_ray_executor_gives_the_local_executors_tables(tmp_path, monkeypatch):
    pytest.importorskip("ray")
    # MAPPO, Ad-MAPPO and CA-MAPPO at K_target 1 under both executors: the same tables
    small = rp.Preset("two", seeds=(0,), algos=("mappo", "ad-mappo", "ca-mappo"),
                      k_targets=(1.0,), eval_ks=(1.0,), episodes=2, ppo_steps=STEPS,
                      acktr_steps=STEPS, obs_sweep=(), num_envs=4, num_steps=16, **FEW)
    monkeypatch.setitem(rp.PRESETS, "two", small)
    results = {}
    for executor in ("local", "ray"):
        out = str(tmp_path / executor)
        assert rp.reproduce("two", out, executor=executor, progress=False)["failures"] == {}
        rows = json.load(open(os.path.join(out, "summary.json")))
        table = [l for l in open(os.path.join(out, "REPORT.md")) if l.startswith("|")]
        results[executor] = (rows, table)
        ca = json.load(open(os.path.join(out, "trials", "ca-mappo_k1_s0", "config.json")))
        assert "same_as" not in ca and ca["train"]["curriculum"]["k0"] == 0.0  # trained itself
    (lrows, ltab), (rrows, rtab) = results["local"], results["ray"]
    key = lambda r: (r["algo"], r["scenario"])  # noqa: E731
    assert sorted(map(key, lrows)) == sorted(map(key, rrows)) and len(lrows) == 3 * 3
    assert [set(r) for r in sorted(lrows, key=key)] == [set(r) for r in sorted(rrows, key=key)]
    # same table layout (headers and row labels); the same seeds give the same numbers
    assert [l.split("|")[1:4] for l in ltab if "---" not in l][:7] == \
        [l.split("|")[1:4] for l in rtab if "---" not in l][:7]
    for a, b in zip(sorted(lrows, key=key), sorted(rrows, key=key)):
        assert a["success_rate"] == b["success_rate"] and a["avg_reward"] == pytest.approx(
            b["avg_reward"], rel=1e-4)


def test_report_names_the_configuration_and_each_of_its_options():
    from camappo.configs import CONFIGS
    from camappo.experiments.report import config_text

    text = config_text("recommended")
    assert "`recommended`" in text
    named = CONFIGS["recommended"]
    assert all(f"--hp {o}" in text for o in named.options + named.run)
    assert config_text("paper") == config_text(None) == ""  # the paper's method: nothing to say


def test_report_lists_the_ca_mappo_cells_below_the_bar():
    from camappo.experiments.report import robustness_check

    def row(algo, sc, success, seed, kt=5.0, k=5.0):
        return {"algo": algo, "k_target": kt, "train_attack": "first-straight", "k": k,
                "scenario": sc, "success_rate": success, "seed": seed}

    rows = [row("ca-mappo", "ideal", s, i) for i, s in enumerate((0.75, 0.71, 0.70))]
    rows += [row("ca-mappo", "attack-second", s, i) for i, s in enumerate((0.72, 0.60, 0.66))]
    rows += [row("mappo", "attack-first", 0.1, 0, kt=None)]  # not CA-MAPPO: never listed
    lines = robustness_check(rows)
    short = [l for l in lines if l.startswith("- ")]
    assert short == ["- K_target 5, evaluated at K = 5, attack-second: 0.66 (3 seeds) (a cell "
                     "of the paper's tables)"]
    assert "1 of 2 CA-MAPPO cells fall short (1 of the 2 that the paper's tables hold, " \
        "K_target = the evaluated K) (mean over seeds):" in lines
    # a K_target tested at another K is listed, but not counted as a cell of the tables
    off = robustness_check(rows[:3] + [row("ca-mappo", "ideal", 0.5, 0, kt=1.0)])
    assert "- K_target 1, evaluated at K = 5, ideal: 0.50 (1 seed)" in off
    assert "1 of 2 CA-MAPPO cells fall short (0 of the 1 that" in off[2]
    assert "All 1 CA-MAPPO cells" in robustness_check(rows[:3])[2]
    assert robustness_check(rows[-1:]) == []


def test_report_says_when_each_curriculum_reached_k_target():
    from camappo.experiments.report import curriculum_lines

    def trial(k_target, ks, algo="ca-mappo"):
        metrics = [{"env_steps": 100 * (i + 1), "k": k} for i, k in enumerate(ks)]
        return {"conf": {"train": {"algo": algo, "k_target": k_target,
                                   "train_attack": "first-straight"}},
                "metrics": metrics, "obs_vehicles": 8, "sweep": False}

    trials = [trial(5.0, [1, 1, 3, 5, 5]), trial(5.0, [1, 2, 3, 4, 4]), trial(1.0, [1, 1]),
              trial(5.0, [5, 5], algo="ad-mappo")]
    lines = curriculum_lines(trials)
    five = next(l for l in lines if l.startswith("| 5 "))
    assert "| 2 | 1 | 400, not reached (of 500) |" in five and "Ad-MAPPO" not in five
    one = next(l for l in lines if l.startswith("| 1 "))
    assert "100 (of 200)" in one and "exactly as Ad-MAPPO's" in one
    assert curriculum_lines(trials[-1:]) == []
    # K0 comes from config.json where recorded (a test after the first update may already
    # have raised K by then)
    recorded = trial(3.0, [1, 2, 3])
    recorded["conf"]["train"]["curriculum"] = {"k0": 0.0, "k_step": 1.0, "k_target": 3.0}
    three = next(l for l in curriculum_lines([recorded]) if l.startswith("| 3 "))
    assert three.startswith("| 3 | 1 | 0 | 300 (of 300) |")


@pytest.mark.slow  # Fig. 3's sweep: the paper preset only (make test-all)
def test_obs_sweep_trains_every_n_with_its_budget_and_stays_out_of_the_tables(tmp_path,
                                                                              monkeypatch):
    sweep = rp.Preset("sweep", seeds=(0,), algos=("mappo",), k_targets=(1.0,), eval_ks=(1.0,),
                      episodes=2, ppo_steps=4 * 16 * 2, obs_sweep=(4, 8),
                      sweep_steps=4 * 16, num_envs=4, num_steps=16, **FEW)
    monkeypatch.setitem(rp.PRESETS, "sweep", sweep)
    out = str(tmp_path / "sweep")
    assert rp.reproduce("sweep", out, progress=False)["failures"] == {}
    assert sorted(os.listdir(os.path.join(out, "trials"))) == [
        "mappo_n4_s0", "mappo_n8_s0", "mappo_s0"]
    steps = {n: json.load(open(os.path.join(out, "trials", n, "config.json")))["train"]["ppo"][
        "total_env_steps"] for n in ("mappo_n8_s0", "mappo_s0")}
    assert steps == {"mappo_n8_s0": 4 * 16, "mappo_s0": 4 * 16 * 2}
    rows = json.load(open(os.path.join(out, "summary.json")))
    assert len(rows) == 3 and {tuple(r["seeds"]) for r in rows} == {(0,)}  # the main run only
    assert os.path.getsize(os.path.join(out, "fig3_obs_sweep.png")) > 1000


def test_robustness_table_takes_the_worst_attack_per_seed():
    from camappo.experiments.report import robustness_tables

    def row(attack, sc, success, seed, algo="mappo"):
        return {"algo": algo, "k_target": None, "train_attack": None, "k": 5.0, "seed": seed,
                "scenario": sc, "attack": attack, "policy": "sample", "success_rate": success}

    rows = [row("gaussian", "ideal", 0.9, s) for s in (0, 1, 2)]
    rows += [row("gaussian", "attack-all", v, s) for s, v in enumerate((0.5, 0.4, 0.6))]
    rows += [row("mad", "attack-all", v, s) for s, v in enumerate((0.2, 0.5, 0.1))]
    lines = robustness_tables(rows)
    assert "### K = 5 (sampled actions)" in lines
    line = next(l for l in lines if l.startswith("| mappo | attack-all"))
    # per seed the lower of the two: 0.2, 0.4, 0.1 -> mean 0.2333, t interval 4.303 * s / sqrt 3
    half = 4.302653 * 0.152753 / 3 ** 0.5
    assert line == (f"| mappo | attack-all | 0.90 ± 0.00 | 0.50 ± {4.302653 * 0.1 / 3 ** 0.5:.2f}"
                    f" | 0.27 ± {4.302653 * 0.208167 / 3 ** 0.5:.2f} | mad 0.23 ± {half:.2f} |")
    assert robustness_tables(rows[:6]) == []  # one attack kind: no robustness table


def test_robustness_table_worst_case_covers_the_kinds_evaluated_for_the_cell():
    from camappo.experiments.report import robustness_tables

    def row(attack, sc, success, seed):
        return {"algo": "mappo", "k_target": None, "train_attack": None, "k": 5.0, "seed": seed,
                "scenario": sc, "attack": attack, "policy": "sample", "success_rate": success}

    rows = [row("gaussian", sc, 0.8, s) for sc in ("attack-first", "attack-all") for s in (0, 1)]
    rows += [row("mad", sc, 0.3, s) for sc in ("attack-first", "attack-all") for s in (0, 1)]
    rows += [row("learned", "attack-first", 0.1, s) for s in (0, 1)]  # one target only
    lines = robustness_tables(rows)
    first = next(l for l in lines if l.startswith("| mappo | attack-first"))
    every = next(l for l in lines if l.startswith("| mappo | attack-all"))
    assert first.endswith("| 0.30 ± 0.00 | 0.10 ± 0.00 | learned 0.10 ± 0.00 |")
    assert every.endswith("| 0.30 ± 0.00 | – | mad 0.30 ± 0.00 |")  # no learned cell there


def test_curriculum_effect_is_the_paired_difference_per_seed():
    from camappo.experiments.report import curriculum_effect_lines

    def row(algo, success, seed):
        return {"algo": algo, "k_target": 5.0, "train_attack": "first-straight", "k": 5.0,
                "seed": seed, "scenario": "ideal", "policy": "sample",
                "success_rate": success}

    rows = [row("ca-mappo", v, s) for s, v in enumerate((0.90, 0.80, 0.70))]
    rows += [row("ad-mappo", v, s) for s, v in enumerate((0.85, 0.80, 0.60))]
    (line,) = [l for l in curriculum_effect_lines(rows) if l.startswith("| 5 |")]
    # differences 0.05, 0.00, 0.10: mean 0.05, s = 0.05, half = 4.302653 * 0.05 / sqrt(3)
    assert line == f"| 5 | 5 | ideal | sample | 3 | 0.050 ± {4.302653 * 0.05 / 3 ** 0.5:.3f} |"
    assert curriculum_effect_lines(rows[:3]) == []  # no Ad-MAPPO: nothing to compare


@TRIAL_GROUP
def test_robustness_preset_evaluates_every_attack_and_target(tmp_path):
    few = rp.Preset("atk", seeds=(0,), algos=("mappo",), eval_ks=(2.0,), episodes=2,
                    ppo_steps=STEPS, obs_sweep=(), num_envs=4, num_steps=16, **FEW,
                    attacks=("mad",), attack_targets=("attack-first", "attack-all"))
    trial = rp.Trial("mappo", None, 0)
    rp.run_trial(trial, str(tmp_path), few, progress=False)
    run_dir = tmp_path / "trials" / trial.name
    assert sorted(p.name for p in run_dir.glob("eval_*.json")) == [
        "eval_k2_sample.json", "eval_mad_k2_sample.json"]
    gauss = json.load(open(run_dir / "eval_k2_sample.json"))["results"]
    assert sorted(gauss) == ["attack-all", "attack-first", "attack-second", "ideal"]
    mad = json.load(open(run_dir / "eval_mad_k2_sample.json"))
    assert mad["attack"] == "mad" and sorted(mad["results"]) == ["attack-all", "attack-first"]
    from camappo.experiments.report import report

    report(str(tmp_path), progress=False)
    rows = json.load(open(tmp_path / "summary.json"))
    assert {(r["attack"], r["target"]) for r in rows} >= {
        ("mad", "all"), ("mad", "first-straight"), ("gaussian", "none"), ("gaussian", "all")}
    assert "## Robustness: success rate under each attack" in open(tmp_path / "REPORT.md").read()


@TRIAL_GROUP
def test_robustness_preset_trains_a_learned_adversary_per_target_and_resumes_it(tmp_path):
    few = rp.Preset("lrn", seeds=(0,), algos=("mappo",), eval_ks=(2.0,), episodes=2,
                    ppo_steps=STEPS, obs_sweep=(), num_envs=4, num_steps=16, **FEW,
                    attacks=("learned",), attack_targets=("attack-first", "attack-second"),
                    adversary_steps=4 * 16 * 2)
    trial = rp.Trial("mappo", None, 0)
    run_dir = tmp_path / "trials" / trial.name
    rp.run_trial(trial, str(tmp_path), rp.dataclasses.replace(few, attacks=()), progress=False)
    # an adversary interrupted after its last checkpoint is resumed from it, not trained again
    from camappo.experiments.rundir import adversary_dir
    from camappo.experiments.train import train_adversary

    first = adversary_dir(str(run_dir), "first-straight", 2.0)
    train_adversary(str(run_dir), "first-straight", 2.0, few.adversary_steps,
                    overrides=["num_envs=4", "num_steps=16"], progress=False)
    before = open(os.path.join(first, "metrics.jsonl")).read()
    os.remove(os.path.join(first, "policy.msgpack"))
    rp.run_trial(trial, str(tmp_path), few, progress=False)
    assert open(os.path.join(first, "metrics.jsonl")).read() == before
    for target in ("first-straight", "second-straight"):
        path = adversary_dir(str(run_dir), target, 2.0)
        lines = open(os.path.join(path, "metrics.jsonl")).read().split("\n")
        assert [json.loads(l)["update"] for l in lines if l] == [1, 2]
        assert os.path.exists(os.path.join(path, "policy.msgpack"))
    learned = json.load(open(run_dir / "eval_learned_k2_sample.json"))
    assert learned["attack"] == "learned"
    assert sorted(learned["results"]) == ["attack-first", "attack-second"]


def test_an_archived_copy_of_an_identical_run_reports_no_training_time(tmp_path):
    # grids made before K0 = 0 hold CA-MAPPO runs copied from their identical Ad-MAPPO twin
    from camappo.experiments.summary import rows_of, timing_table

    run = tmp_path / "ca-mappo_k1_s0"
    run.mkdir()
    train = {"algo": "ca-mappo", "k_target": 1.0, "seed": 0, "train_attack": "first-straight"}
    (run / "config.json").write_text(json.dumps({"train": train, "same_as": "ad-mappo_k1_s0"}))
    (run / "metrics.jsonl").write_text(json.dumps(
        {"env_steps": 4096, "wall_s": 12.5, "steps_per_s": 327.7}) + "\n")
    evaluation = {"k": 1.0, "policy": "sample",
                  "results": {"ideal": {"episodes": 10, "success_rate": 0.7}}}
    rows = rows_of(str(run), evaluation)
    assert rows[0]["train_wall_s"] is None and rows[0]["same_as"] == "ad-mappo_k1_s0"
    assert rows[0]["success_rate"] == 0.7 and rows[0]["train_env_steps"] == 4096
    assert timing_table(rows).splitlines()[-1] == (
        "| ca-mappo_k1_s0 | 4,096 | not trained: a copy of ad-mappo_k1_s0 (identical) | – |")


def test_a_method_option_makes_another_learner_in_summary_and_tables(tmp_path):
    # a regularised MAPPO run is not averaged with plain MAPPO runs, nor shown beside the paper
    from camappo.experiments.report import table
    from camappo.experiments.summary import cells, rows_of

    rows = []
    for name, distill, success in (("plain_s0", 0, 0.8), ("plain_s1", 0, 0.6),
                                   ("dis_s0", 0.1, 0.9)):
        run = tmp_path / name
        run.mkdir()
        ppo = {"num_envs": 128} if name == "plain_s1" else {"smooth_coef": distill}
        train = {"algo": "mappo", "k_target": None, "seed": int(name[-1]), "ppo": ppo}
        (run / "config.json").write_text(json.dumps({"train": train}))
        evaluation = {"k": 5.0, "policy": "sample", "results": {"ideal": {
            "episodes": 10, "success_rate": success, "avg_speed": 20.0, "avg_reward": 1.0,
            "collision_rate": 1 - success, "episode_length": 100.0}}}
        rows += rows_of(str(run), evaluation)
    assert [r["variant"] for r in rows] == ["", "", "smooth_coef=0.1"]
    by_variant = {c["variant"]: c for c in cells(rows)}
    assert set(by_variant) == {"", "smooth_coef=0.1"}
    assert by_variant[""]["seeds"] == [0, 1] and by_variant[""]["success_rate"] == 0.7
    assert by_variant["smooth_coef=0.1"]["per_seed"]["success_rate"] == [0.9]
    paper = {"mappo": {"ideal": {"success_rate": 0.72}}}
    lines = table(rows, 5.0, [("mappo", None)], paper).splitlines()[2:]
    assert lines[0].startswith("| mappo | ideal | 2 | 0.70 ± ") and "(paper 0.72)" in lines[0]
    assert lines[1] == ("| mappo, smooth_coef=0.1 | ideal | 1 | 0.90 (—) | 20.00 (—) | "
                        "1.00 (—) | 0.10 (—) |")


def test_table_5_lists_hardened_runs_after_the_four_algorithms(tmp_path):
    from camappo.experiments.report import tables_lines
    from camappo.experiments.summary import rows_of

    rows = []
    for name, algo, success in (("ca_s0", "ca-mappo", 0.8), ("atla_s0", "atla", 0.6)):
        run = tmp_path / name
        run.mkdir()
        train = {"algo": algo, "k_target": 5.0, "seed": 0, "train_attack": "all-or-none",
                 "ppo": {}, **({"hardening_round": 2} if algo == "atla" else {})}
        (run / "config.json").write_text(json.dumps({"train": train}))
        evaluation = {"k": 5.0, "policy": "sample", "results": {"ideal": {
            "episodes": 10, "success_rate": success, "avg_speed": 20.0, "avg_reward": 1.0,
            "collision_rate": 1 - success, "episode_length": 100.0}}}
        rows += rows_of(str(run), evaluation)
    lines = "\n".join(tables_lines(rows, {})).splitlines()
    assert lines[0] == ("## Table 5: the four algorithms at K = 5, and the defences (actions "
                        "sampled from the policy)")
    body = [line for line in lines if line.startswith("| ") and "ideal" in line]
    assert [line.split(" | ")[0] for line in body] == [
        "| ca-mappo (K_target 5), trained vs all-or-none",
        "| atla (K_target 5), trained vs all-or-none, hardening_round=2"]
    assert body[1].split(" | ")[3].startswith("0.60")
    # without hardened runs the title is the paper's
    assert tables_lines(rows[:1], {})[0].startswith("## Table 5: the four algorithms at K = 5 (")


def test_learning_curves_keep_a_method_option_apart(tmp_path):
    from camappo.experiments.report import curves, plot_curves

    def trial(distill, seed, value):
        ppo = {"smooth_coef": distill}
        return {"conf": {"train": {"algo": "mappo", "k_target": None, "seed": seed,
                                   "ppo": ppo}},
                "metrics": [{"env_steps": 8 * i, "episode_return": value} for i in (1, 2, 3)],
                "sweep": False}

    trials = [trial(0, 0, 1.0), trial(0, 1, 3.0), trial(0.1, 0, 10.0)]
    data = curves(trials, "episode_return")
    assert set(data) == {("mappo", None), ("mappo, smooth_coef=0.1", None)}
    assert data[("mappo", None)][1].mean() == 2.0
    assert data[("mappo, smooth_coef=0.1", None)][1].shape == (1, 3)
    assert plot_curves(trials, "episode_return", "return", str(tmp_path / "c.png"), [None])


def test_summarize_takes_the_other_attack_kinds_kept_in_the_run(tmp_path):
    from camappo.experiments.report import summarize

    run = tmp_path / "ca_s0"
    run.mkdir()
    (run / "policy.msgpack").write_bytes(b"")  # finished; every evaluation below is cached
    train = {"algo": "ca-mappo", "k_target": 5.0, "seed": 0, "train_attack": "first-straight"}
    (run / "config.json").write_text(json.dumps({"train": train}))

    def result(success):
        return {"episodes": 10, "success_rate": success, "avg_speed": 20.0, "avg_reward": 1.0,
                "collision_rate": 1 - success, "episode_length": 100.0}

    for kind, values in (("gaussian", (0.9, 0.8, 0.7)), ("mad", (0.9, 0.5, 0.3))):
        name = "eval_k5_sample.json" if kind == "gaussian" else f"eval_{kind}_k5_sample.json"
        (run / name).write_text(json.dumps({
            "k": 5.0, "episodes": 10, "policy": "sample", "seed": 0, "attack": kind,
            "results": dict(zip(("ideal", "attack-first", "attack-second"),
                                map(result, values)))}))
    # a kept evaluation of another episode count is not mixed in
    (run / "eval_uniform_k5_sample.json").write_text(json.dumps({
        "k": 5.0, "episodes": 4, "policy": "sample", "seed": 0, "attack": "uniform",
        "results": {"attack-first": result(0.1)}}))
    out = tmp_path / "sum"
    rows = summarize([str(run)], 5.0, str(out), episodes=10, policies=("sample",),
                     progress=False)
    assert sorted({r["attack"] for r in rows}) == ["gaussian", "mad"]
    cells = json.load(open(out / "summary.json"))
    mad = {c["scenario"]: c["success_rate"] for c in cells if c["attack"] == "mad"}
    assert mad == {"ideal": 0.9, "attack-first": 0.5, "attack-second": 0.3}
    text = open(out / "summary.md").read()
    assert "## Robustness: success rate under each attack" in text
    assert "| ca-mappo (K_target 5) | attack-second | 0.90 (—) | 0.70 (—) | 0.30 (—) | mad " \
        "0.30 (—) |" in text


@pytest.mark.slow
def test_the_paper_grid_is_what_the_default_method_trains_now(tmp_path):
    # results/paper was trained by an earlier commit; the options added since are off by
    # default, so the paper's MAPPO (seed 0) must still make the grid's first update (the
    # learning-rate schedule's first step does not depend on the run's length). In a
    # child process without conftest's XLA flags: other optimisation levels round otherwise.
    code = (
        "import dataclasses, sys\n"
        "from camappo.experiments import reproduce as rp\n"
        "from camappo.experiments.train import Run\n"
        "preset = rp.PRESETS['paper']\n"
        "trial = next(t for t in rp.grid(preset) if t.name == 'mappo_s0')\n"
        "cfg = rp.train_config(trial, preset, sys.argv[1])\n"
        "steps = cfg.ppo.num_envs * cfg.ppo.num_steps\n"
        "cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, total_env_steps=steps))\n"
        "Run(cfg, sys.argv[1], rp.trial_scenario(trial), progress=False).train()\n")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    subprocess.run([sys.executable, "-c", code, str(tmp_path)], env=env, check=True,
                   timeout=600)
    with open(tmp_path / "metrics.jsonl") as f:
        now = json.loads(f.readline())
    root = os.path.join(os.path.dirname(__file__), "..", "results", "paper", "trials")
    with open(os.path.join(root, "mappo_s0", "metrics.jsonl")) as f:
        then = json.loads(f.readline())
    # the same update up to the last bits: another CPU model sums in another order (on the
    # same machine the code of 8f53e11 and this one give the same bits, benchmarks/identity.py)
    timing = ("wall_s", "steps_per_s")
    assert set(now) == set(then)
    for k in set(now) - set(timing):
        assert now[k] == (then[k] if then[k] is None else pytest.approx(then[k], rel=1e-5)), k


def test_the_defence_is_its_definition_and_the_committed_runs_match_it():
    from camappo.configs import DEFENCE
    from camappo.experiments.train import defence_config, defence_stage_dir, require_same_config

    out = "runs/d/trials/defence_s1"
    stages = [defence_config(1, s, out) for s in range(len(DEFENCE.rounds) + 1)]
    base, rounds = stages[0], stages[1:]
    assert (base.algo, base.k_target, base.train_attack, base.ppo.obs_stack,
            base.ppo.total_env_steps) == ("ad-mappo", 5.0, "all-or-none", 4, 3_200_000)
    assert [c.seed for c in rounds] == [1, 4, 7, 13, 16, 19, 25]
    assert [c.hardening_round for c in rounds] == list(range(1, 8))
    # each round trains on from the stage before it; the mixed rounds are attacked by the
    # adversaries of every round before them
    assert [os.path.relpath(c.victim, out) for c in rounds] == [
        "stages/base"] + [f"stages/round{r}" for r in range(1, 7)]
    assert [len(c.population) for c in rounds] == [0, 0, 0, 3, 4, 5, 6]
    assert rounds[-1].population[0] == os.path.join(out, "stages", "round1", "adversary",
                                                    "second-straight_k5")
    assert [(c.population_share, c.gaussian_share, c.ppo.smooth_coef) for c in rounds][-4:] == \
        [(0.3, 0.3, 0.0), (0.5, 0.2, 0.0), (0.5, 0.2, 0.1), (0.5, 0.2, 0.1)]
    assert all((c.ppo.learning_rate, c.ppo.ent_coef, c.ppo.total_env_steps, c.ppo.obs_stack)
               == (0.0002, 0.005, 1_000_000, 4) for c in rounds)
    assert defence_stage_dir(out, 7) == out and defence_config(3, 7, out).seed == 21 + 100 + 3
    # the committed defence is this definition's last round, field by field
    for chain in (0, 1, 2):
        run_dir = os.path.join(ROOT, "results", "robustness", "trials", f"defence_s{chain}")
        require_same_config(run_dir, defence_config(chain, 7, run_dir), rp.Scenario())
    # the preset trains it by seed, one trial a chain, and evaluates the learned attack on the
    # second straight only
    preset = rp.PRESETS["defence"]
    assert [t.name for t in rp.grid(preset)][:5] == [
        "defence_s0", "gate_s0", "mappo_s0", "ca-mappo_k5_vs-either-straight_s0", "paper_s0"]
    assert len(rp.grid(preset)) == 15
    assert rp._learned_targets(preset) == ("attack-second",)
    assert preset.policies == ("sample", "greedy") and preset.episodes == 1000


def test_the_gate_is_its_definition_and_the_preset_evaluates_the_defences_deepest(monkeypatch,
                                                                                tmp_path):
    from camappo.configs import CONFIGS, GATE
    from camappo.experiments import evaluate
    from camappo.experiments.train import config_from_args, config_scenario, gate_config

    fast, robust = gate_config(2, "fast"), gate_config(2, "robust")
    # the fast part: MAPPO on the recommended options; the robust part: the recommended
    # CA-MAPPO trained against a per-episode bias on every AV or none
    assert fast == config_from_args("mappo", None, 2, 3_800_000, config="recommended")
    assert robust == config_from_args("ca-mappo", 5.0, 2, 3_800_000, train_attack="all-or-none",
                                      config="recommended")
    assert config_scenario(GATE.robust).attack_kind == "bias"
    assert config_scenario(GATE.fast) == rp.Scenario() and GATE.threshold == 0.5
    assert CONFIGS["gate"] is GATE.robust
    paper = rp.train_config(rp.Trial("paper", None, 1), rp.PRESETS["defence"], "x")
    assert paper == config_from_args("ca-mappo", 5.0, 1, 3_200_000)  # the paper's method
    # the committed gate's parts are this definition
    from camappo.experiments.train import require_same_config

    for s in (0, 1, 2):
        for part in ("fast", "robust"):
            run_dir = os.path.join(ROOT, "results", "robustness", "trials", f"gate_s{s}", part)
            require_same_config(run_dir, gate_config(s, part), config_scenario(getattr(GATE,
                                                                                        part)))
    # the defences: every attack at K = 5, the paper's noise at 1, 3, 5; the others: K = 5,
    # the paper's noise and the faults that persist
    calls = []
    monkeypatch.setattr(evaluate, "evaluate_run",
                        lambda run, k, n, policy, attack="gaussian", scenarios=None:
                        calls.append((os.path.basename(run), k, policy, attack)))
    monkeypatch.setattr(rp, "_train_adversaries", lambda *a, **k: None)
    preset = dataclasses.replace(rp.PRESETS["defence"], policies=("greedy",))
    for name in ("gate", "mappo"):
        trial = rp.Trial(name, None, 0)
        os.makedirs(tmp_path / "trials" / trial.name)
        (tmp_path / "trials" / trial.name / "done.json").write_text("{}")
        rp.run_trial(trial, str(tmp_path), preset, progress=False)
    gate = [c[1:] for c in calls if c[0] == "gate_s0"]
    assert gate == [(5.0, "greedy", "gaussian")] + [(5.0, "greedy", a) for a in rp.SUITE] + [
        (3.0, "greedy", "gaussian"), (1.0, "greedy", "gaussian")]
    assert [c[1:] for c in calls if c[0] == "mappo_s0"] == [
        (5.0, "greedy", a) for a in ("gaussian",) + rp.PERSISTENT_ATTACKS]


def test_the_main_job_reads_the_paper_grids_policies_and_names_what_is_missing(tmp_path):
    from camappo.scenario import ScenarioError

    assert {t.name for t in rp.grid(rp.PRESETS["main"])} == {
        t.name for t in rp.grid(rp.PRESETS["paper"])}
    assert all(os.path.exists(os.path.join(ROOT, rp.MAIN_SOURCE, t.name, "policy.msgpack"))
               for t in rp.grid(rp.PRESETS["main"]))
    with pytest.raises(ScenarioError, match="source='nowhere' is invalid: no such folder"):
        rp.main_job(str(tmp_path / "out"), "nowhere", progress=False)
    (tmp_path / "src" / "mappo_s0").mkdir(parents=True)
    (tmp_path / "src" / "mappo_s0" / "policy.msgpack").write_bytes(b"")
    with pytest.raises(ScenarioError, match="lacks the policies of ad-mappo_k1_s0"):
        rp.main_job(str(tmp_path / "out"), str(tmp_path / "src"), progress=False)
    assert not (tmp_path / "out").exists()
