"""``camappo reproduce --preset {quick,paper} --out DIR``: the paper's study as a grid of trials.

A trial is (algorithm, K_target, seed[, N observed vehicles]); each trains into its own run
directory ``DIR/trials/<name>`` (resuming from its checkpoint if one is there), is evaluated in
the three test scenarios at every evaluation K (cached next to the run) and, with everything
written atomically, is marked finished by ``DIR/trials/<name>/done.json``. Rerunning the same
command skips finished trials and resumes the interrupted one; a trial that fails is recorded in
``DIR/failures.json`` and the others go on. At the end ``report`` rebuilds ``DIR/summary.json``,
``DIR/REPORT.md`` and the figures from the run directories alone.

The grid (``paper``): MAPPO and MAACKTR without noise, Ad-MAPPO and CA-MAPPO at K_target in
{1, 3, 5}, three seeds; evaluations at K in {1, 3, 5}; the observation-size sweep of Fig. 3
(MAPPO, N in 4..10, one seed); Fig. 5 from the MAPPO and CA-MAPPO runs. ``quick`` is the same
pipeline with small budgets, one seed and fewer episodes (``make run``).

Executors: ``local`` (default, no server) runs the trials on this machine: with ``jobs=1`` one
after another in this process (XLA spreads one training over all cores), with ``jobs=J`` in J
worker processes at a time, each pinned to its own 1/J of the cores. One training does not fill
two cores (XLA parallelises the large matrix products, not the environment steps nor the many
small operations of an update), so two pinned trials at once finish a grid sooner on 2 cores
than one trial at a time (BENCHMARKS.md). A trial's
numbers depend on the cores XLA sees (the order of floating-point sums in its matrix products),
so the same seed is bit-identical between runs with the same cores per trial, not between
``jobs=1`` and ``jobs=2``. ``ray`` runs the same trial function under Ray Tune (``tune.Tuner``, one trial per grid
point, ``cpus_per_trial`` CPUs each, results under ``DIR/ray``), on a local Ray started on demand
or on the cluster named by ``RAY_ADDRESS``; every trial still writes into ``DIR/trials`` (on a
cluster, DIR must be a shared filesystem), so skipping, resuming and the report are the same.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import datetime
import json
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
from typing import Any

from camappo.scenario import (
    COUPLED_ATTACKS, PAPER_TRAIN_ATTACK, PERSISTENT_ATTACKS, UNSHARED_ATTACKS, Scenario,
    ScenarioError,
)
from camappo.util import atomic_write_text

EXECUTORS = ("local", "ray")


@dataclasses.dataclass(frozen=True)
class Preset:
    name: str
    seeds: tuple[int, ...]
    """Training seeds of every grid point."""
    algos: tuple[str, ...] = ("mappo", "maacktr", "ad-mappo", "ca-mappo")
    """Algorithms of the grid (Ad-/CA-MAPPO once per K_target and training attack)."""
    train_attacks: tuple[str, ...] = (PAPER_TRAIN_ATTACK,)
    """Whose observation Ad-/CA-MAPPO train against (the paper: the first straight)."""
    variant_algos: tuple[str, ...] = ("ad-mappo", "ca-mappo")
    """Which of Ad-/CA-MAPPO train against the other ``train_attacks`` too (the first is
    trained by both)."""
    k_targets: tuple[float, ...] = (1.0, 3.0, 5.0)
    """K_target of Ad-MAPPO and CA-MAPPO."""
    eval_ks: tuple[float, ...] = (1.0, 3.0, 5.0)
    """Noise intensities of the evaluations (Tables 3-5)."""
    episodes: int = 1000
    """Evaluation episodes per scenario, K, seed and action choice (the fast backend makes
    1,000 cheap; a Wilson interval near a rate of 0.9 is then about +-0.02)."""
    policies: tuple[str, ...] = ("sample", "greedy")
    """Action choices evaluated: sampled from the policy, and its argmax."""
    mpc_plans: int = 64
    """Plans per decision of the planner row (``camappo plan``); 0 skips the planner. 64 x 8,
    not ``camappo plan``'s 128 x 10: as safe at a fraction of the cost (BENCHMARKS.md), one
    ceiling row for every preset."""
    mpc_horizon: int = 8
    """Decisions per plan of the planner row."""
    mpc_episodes: int | None = None
    """Episodes of the planner row (None: ``episodes``)."""
    attacks: tuple[str, ...] = ()
    """Attack kinds (``camappo.sim.attack``) evaluated besides the paper's Gaussian noise, at
    every evaluation K, in the ``attack_targets`` scenarios: the robustness table."""
    attack_targets: tuple[str, ...] = ()
    """Test scenarios of the robustness table (attack-first, attack-second, attack-random,
    attack-all); the Gaussian attack is evaluated in them too."""
    attack_ks: tuple[float, ...] | None = None
    """The K of the ``attacks`` (None: every evaluation K); the other ``eval_ks`` are then the
    paper's Gaussian noise alone."""
    baseline_attacks: tuple[str, ...] | None = None
    """The attack kinds of the trials that are no defence (not ``DEFENCES``), which are then
    evaluated at ``attack_ks`` only (the K sweep is the defences'); None: all trials alike."""
    learned_targets: tuple[str, ...] | None = None
    """The scenarios of ``attack_targets`` in which the learned attack is evaluated (one
    adversary trained per run, target and action choice); None: all of them."""
    adversary_steps: int = 300_000
    """Training budget (env decisions) of each learned adversary, one per run, attacked target
    and K, where ``attacks`` has "learned"."""
    ppo_steps: int = 3_200_000
    """Training budget of the PPO family (env decisions; PPOConfig.total_env_steps)."""
    acktr_steps: int = 2_000_000
    """Training budget of MAACKTR."""
    obs_sweep: tuple[int, ...] = (4, 5, 6, 7, 8, 9, 10)
    """N of the Fig. 3 sweep (MAPPO, first seed); () skips it."""
    sweep_steps: int = 2_000_000
    """Training budget of each sweep run."""
    num_envs: int | None = None
    """Override of the learners' num_envs (small budgets need small rollouts)."""
    num_steps: int | None = None
    """Override of the learners' num_steps."""
    config: str = "paper"
    """The named configuration (``camappo.configs``) whose method and run options the
    PPO-family learners train with; MAACKTR takes none. "paper": the paper's method."""
    traffic: str = "paper"
    """The traffic mode every trial trains and is evaluated in, and the planner row's
    (``camappo.scenario.TRAFFIC_NAMES``; ``--traffic``)."""


# The defences: named configurations trained in their own way (all the rounds; both parts)
DEFENCES = ("defence", "gate")
# The attack suite of the robustness presets besides the paper's Gaussian noise: bounded,
# adaptive, learned, the faults that persist across decisions (camappo.sim.attack), and the
# adaptive ones coupled in time.
SUITE = (("uniform", "mad", "critic", "learned") + PERSISTENT_ATTACKS + tuple(COUPLED_ATTACKS)
         + tuple(UNSHARED_ATTACKS))

PRESETS = {
    "paper": Preset("paper", seeds=(0, 1, 2)),
    # What results/ holds: the hardest level only, the PPO family on the recommended
    # configuration's options and budget (a run within 10 minutes on 2 cores, BENCHMARKS.md).
    # Ad- and CA-MAPPO train against either straight (does the curriculum help?), CA-MAPPO also
    # against the paper's first straight alone.
    "results": Preset("results", seeds=(0, 1, 2),
                      algos=("mappo", "maacktr", "ad-mappo", "ca-mappo"),
                      train_attacks=("either-straight", PAPER_TRAIN_ATTACK),
                      variant_algos=("ca-mappo",),
                      k_targets=(5.0,), eval_ks=(5.0,), obs_sweep=(), ppo_steps=3_800_000,
                      config="recommended"),
    # Does the curriculum help at K_target 3? Ad- and CA-MAPPO tested at K = 3 (Table 4's
    # setting); K_target 5 is the results preset's.
    "curriculum": Preset("curriculum", seeds=(0, 1, 2), algos=("ad-mappo", "ca-mappo"),
                         k_targets=(3.0,), eval_ks=(3.0,), obs_sweep=(), mpc_plans=0),
    # The robustness table: the four learners at K_target 5 under every attack kind and target.
    "robustness": Preset("robustness", seeds=(0, 1, 2), k_targets=(5.0,), eval_ks=(5.0, 3.0, 1.0),
                         policies=("sample",), obs_sweep=(), mpc_plans=0, attacks=SUITE,
                         attack_targets=("attack-first", "attack-second", "attack-random",
                                         "attack-all")),
    # The defences (camappo.configs: the ATLA defence, every round of it, and the gate, both
    # parts) under the robustness table's attacks at K = 5 with sampled and greedy actions, the
    # paper's noise at K = 1, 3, 5; their learned adversaries (1M steps, one per seed and
    # action choice) attack the second straight, the defence's weakest target. Beside them, at
    # K = 5 under the paper's noise and the faults that persist: MAPPO and CA-MAPPO of the
    # recommended configuration and the paper's CA-MAPPO ("paper": the paper's method).
    "defence": Preset("defence", seeds=(0, 1, 2),
                      algos=("defence", "gate", "mappo", "ca-mappo", "paper"),
                      train_attacks=("either-straight",), variant_algos=(), k_targets=(5.0,),
                      eval_ks=(5.0, 3.0, 1.0), attack_ks=(5.0,), obs_sweep=(), mpc_plans=0,
                      attacks=SUITE, baseline_attacks=PERSISTENT_ATTACKS,
                      attack_targets=("attack-first", "attack-second", "attack-all"),
                      learned_targets=("attack-second",), adversary_steps=1_000_000,
                      ppo_steps=3_800_000, config="recommended"),
    # The main job's (camappo run): the paper grid's committed policies (results/paper/trials),
    # evaluated afresh on fewer episodes, sampled actions; nothing is trained.
    "main": Preset("main", seeds=(0, 1, 2), episodes=200, policies=("sample",), mpc_plans=64,
                   mpc_horizon=8, mpc_episodes=50),
    "quick": Preset("quick", seeds=(0,), episodes=20, ppo_steps=49_152, acktr_steps=49_152,
                    obs_sweep=(4, 8), sweep_steps=24_576, num_envs=32, num_steps=64,
                    mpc_plans=32, mpc_horizon=6),
}


@dataclasses.dataclass(frozen=True)
class Trial:
    algo: str
    k_target: float | None
    seed: int
    obs_vehicles: int = 8
    train_attack: str = PAPER_TRAIN_ATTACK
    sweep: bool = False
    """A run of Fig. 3's sweep over N (the sweep's budget; named ..._n<N>_s<seed>)."""

    @property
    def name(self) -> str:
        k = "" if self.k_target is None else f"_k{self.k_target:g}"
        n = f"_n{self.obs_vehicles}" if self.sweep else ""
        a = "" if self.train_attack == PAPER_TRAIN_ATTACK else f"_vs-{self.train_attack}"
        return f"{self.algo}{k}{a}{n}_s{self.seed}"


def grid(preset: Preset) -> list[Trial]:
    """The preset's trials, hardest level first: the noise-free learners and Ad-/CA-MAPPO at the
    largest K_target for every seed (Table 5, and what ``results/`` holds), then each smaller
    K_target, then the Fig. 3 sweep; so a reproduction run in parts fills whole tables early."""
    trials = []
    for level, k in enumerate(sorted(preset.k_targets, reverse=True)):
        for seed in preset.seeds:
            for algo in preset.algos:
                if algo in ("mappo", "maacktr") + DEFENCES + ("paper",):
                    if level == 0:
                        trials.append(Trial(algo, None, seed))
                else:
                    trials.extend(Trial(algo, k, seed, train_attack=a)
                                  for a in preset.train_attacks
                                  if a == preset.train_attacks[0] or algo in preset.variant_algos)
    for n in preset.obs_sweep:
        # N = 8 is the main grid's MAPPO run, unless the sweep's budget differs from it: every
        # point of Fig. 3 is then trained with the sweep's budget
        if n != 8 or preset.sweep_steps != preset.ppo_steps:
            trials.append(Trial("mappo", None, preset.seeds[0], n, sweep=True))
    return trials


def train_config(trial: Trial, preset: Preset, run_dir: str):
    """The TrainConfig of a trial trained into ``run_dir`` (the defence: its last round's; the
    gate: its robust part's; "paper": the paper's CA-MAPPO, ``camappo.configs``' "paper")."""
    from camappo.configs import CONFIGS, DEFENCE
    from camappo.experiments.train import (
        PPO_FAMILY, config_from_args, defence_config, gate_config,
    )

    if trial.algo == "defence":
        return defence_config(trial.seed, len(DEFENCE.rounds), run_dir)
    if trial.algo == "gate":
        return gate_config(trial.seed, "robust", _rollout_overrides(preset))
    if trial.algo == "paper":
        named = CONFIGS["paper"]
        return config_from_args(named.algo, named.k_target, trial.seed, named.total_env_steps,
                                _rollout_overrides(preset), named.train_attack, config="paper")
    steps = preset.acktr_steps if trial.algo == "maacktr" else preset.ppo_steps
    if trial.sweep:
        steps = preset.sweep_steps
    config = preset.config if trial.algo in PPO_FAMILY else None
    return config_from_args(trial.algo, trial.k_target, trial.seed, steps,
                            _rollout_overrides(preset), trial.train_attack, config=config)


def _rollout_overrides(preset: Preset) -> list[str]:
    """The preset's num_envs / num_steps as learner overrides (victims' and adversaries')."""
    return [f"{name}={getattr(preset, name)}" for name in ("num_envs", "num_steps")
            if getattr(preset, name)]


def trial_scenario(trial: Trial, preset: Preset | None = None):
    """The scenario a trial trains in (the default, or the preset's traffic mode, with the
    sweep's N)."""
    traffic = preset.traffic if preset is not None else "paper"
    return Scenario().with_overrides(traffic=traffic, obs_vehicles=trial.obs_vehicles)


def run_trial(trial: Trial, root: str, preset: Preset, progress: bool = True) -> dict[str, Any]:
    """Train (or resume) and evaluate one trial; returns its done.json record."""
    from camappo.experiments.evaluate import PAPER_SCENARIOS, evaluate_run
    from camappo.experiments.train import Run, train_defence, train_gate

    run_dir = os.path.join(root, "trials", trial.name)
    done_path = os.path.join(run_dir, "done.json")
    finished = os.path.exists(done_path)  # perhaps by another preset sharing the trial
    t0 = time.perf_counter()
    if not finished and not os.path.exists(os.path.join(run_dir, "policy.msgpack")):
        if trial.algo == "defence":
            train_defence(trial.seed, run_dir, trial_scenario(trial, preset), progress)
        elif trial.algo == "gate":
            train_gate(trial.seed, run_dir, traffic=preset.traffic, progress=progress,
                       overrides=_rollout_overrides(preset))
        else:
            resume = os.path.exists(os.path.join(run_dir, "checkpoints", "latest.msgpack"))
            Run(train_config(trial, preset, run_dir), run_dir, trial_scenario(trial, preset),
                resume=resume, progress=progress).train()
    baseline = preset.baseline_attacks is not None and trial.algo not in DEFENCES
    attack_ks = preset.eval_ks if preset.attack_ks is None else preset.attack_ks
    for k in attack_ks if baseline else preset.eval_ks:  # cached per K and episodes: only
        attacks = () if k not in attack_ks else (       # what this preset lacks runs
            preset.baseline_attacks if baseline else preset.attacks)
        for policy in preset.policies:
            evaluate_run(run_dir, k, preset.episodes, policy,
                         scenarios=PAPER_SCENARIOS + tuple(
                             s for s in preset.attack_targets if s not in PAPER_SCENARIOS))
            for attack in attacks:
                targets = preset.attack_targets
                if COUPLED_ATTACKS.get(attack, attack) == "learned":
                    targets = _learned_targets(preset)
                    _train_adversaries(run_dir, k, preset, progress, policy)
                evaluate_run(run_dir, k, preset.episodes, policy, attack=attack,
                             scenarios=targets)
    if finished:
        with open(done_path) as f:
            return json.load(f)
    record = {"trial": dataclasses.asdict(trial), "name": trial.name,
              "wall_s": time.perf_counter() - t0, "cpus": _cpus()}
    atomic_write_text(done_path, json.dumps(record, indent=2) + "\n")
    return record


def _train_adversaries(run_dir: str, k: float, preset: Preset, progress: bool,
                       policy: str = "sample") -> None:
    """The learned adversaries of one run at K the preset's targets lack, against the victim
    acting by ``policy`` (resuming any that an interruption left unfinished); the victims are
    frozen, so MAACKTR gets one too."""
    from camappo.experiments.evaluate import TARGET_OF
    from camappo.experiments.rundir import adversary_dir
    from camappo.experiments.train import train_adversary

    for name in _learned_targets(preset):
        if TARGET_OF[name] == "none":  # nobody is attacked in "ideal"
            continue
        out = adversary_dir(run_dir, TARGET_OF[name], k, policy)
        if os.path.exists(os.path.join(out, "policy.msgpack")):
            continue
        interrupted = os.path.exists(os.path.join(out, "checkpoints", "latest.msgpack"))
        train_adversary(run_dir, TARGET_OF[name], k, preset.adversary_steps,
                        overrides=_rollout_overrides(preset), resume=interrupted,
                        progress=progress, policy=policy)


def _learned_targets(preset: Preset) -> tuple[str, ...]:
    return preset.attack_targets if preset.learned_targets is None else preset.learned_targets


def _unfinished(trials: list[Trial], root: str, preset: Preset) -> list[Trial]:
    """The trials without done.json; the finished ones get only the evaluations they lack, here."""
    todo = []
    for t in trials:
        if os.path.exists(os.path.join(root, "trials", t.name, "done.json")):
            run_trial(t, root, preset, progress=False)
        else:
            todo.append(t)
    return todo


def _cpus() -> list[int] | None:
    """The cores this process may run on (None where the OS does not say)."""
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None


def cpu_groups(jobs: int) -> list[list[int]] | None:
    """This process's cores split into ``jobs`` contiguous groups (as even as possible), one per
    worker; None where the OS cannot pin processes or there are fewer cores than jobs."""
    cpus = _cpus()
    if cpus is None or not hasattr(os, "sched_setaffinity") or len(cpus) < jobs:
        return None
    size, extra = divmod(len(cpus), jobs)
    groups, start = [], 0
    for j in range(jobs):
        end = start + size + (j < extra)
        groups.append(cpus[start:end])
        start = end
    return groups


def _pin_worker(groups, counter) -> None:
    """Pool initializer: pin this worker to the next group of cores, before JAX starts (XLA sizes
    its thread pool by the cores it may use); on Linux, also end it with its parent, so that a
    killed reproduction leaves no trial running (the checkpoint lets the rerun resume it)."""
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL(None).prctl(pr_set_pdeathsig, signal.SIGTERM)
    with counter.get_lock():
        index = counter.value
        counter.value += 1
    if groups:
        os.sched_setaffinity(0, groups[index % len(groups)])


def _say(line: str) -> None:
    """One write per line: the workers and the parent share stdout, and ``print`` writes the
    text and its newline separately, which interleaves them."""
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def eta_text(walls: list[float], left: int, jobs: int) -> str:
    """"; N left, about T to go ..." for a progress line: ``left`` trials at the mean of the
    finished trials' ``walls`` (seconds), ``jobs`` at a time (trials differ, so it is rough);
    "" while none has finished or none is left."""
    if not walls or left <= 0:
        return ""
    s = left * sum(walls) / len(walls) / jobs
    rest = f"{s:.0f} s" if s < 90 else f"{s / 60:.0f} min" if s < 5400 else f"{s / 3600:.1f} h"
    return f"; {left} left, about {rest} to go at the mean trial time so far ({jobs} at a time)"


def _pool_trial(trial: dict[str, Any], root: str, preset: dict[str, Any]) -> dict[str, Any]:
    """A worker's trial (dicts in and out: what crosses the process boundary is plain data):
    its done.json record, with ``call_s`` (this call's seconds) and ``trained`` (False for a
    trial that was finished already and got only the evaluations it lacked)."""
    t = Trial(**trial)
    trained = not os.path.exists(os.path.join(root, "trials", t.name, "done.json"))
    _say(f"  started {t.name} on cores {_cpus()} (pid {os.getpid()})"
         + ("" if trained else ": evaluations only"))
    t0 = time.perf_counter()
    record = run_trial(t, root, preset_from_dict(preset), progress=False)
    return {**record, "call_s": time.perf_counter() - t0, "trained": trained}


TRIAL_ERRORS = (ScenarioError, RuntimeError, ValueError, FloatingPointError)
"""What a failing trial raises: recorded in failures.json, and the other trials go on."""


def _run_local_pool(trials: list[Trial], out: str, preset: Preset, jobs: int, progress: bool,
                    invocation: "_Invocation") -> dict[str, str]:
    """The local executor with ``jobs`` pinned worker processes (spawned: JAX must not fork).
    Finished trials go to the workers too: a preset that reuses another's trials (robustness
    on results') is all evaluations, which would otherwise run one at a time."""
    ctx = multiprocessing.get_context("spawn")
    groups = cpu_groups(jobs)
    if groups is None and progress:
        print(f"  note: {jobs} jobs share the cores unpinned (fewer cores than jobs, or an OS "
              "without process affinity)", flush=True)
    failures: dict[str, str] = {}
    pool = concurrent.futures.ProcessPoolExecutor(
        max_workers=jobs, mp_context=ctx, initializer=_pin_worker,
        initargs=(groups, ctx.Value("i", 0)))
    root, pdict = os.path.abspath(out), dataclasses.asdict(preset)
    futures: dict[concurrent.futures.Future, Trial] = {}

    def submit(t: Trial) -> None:
        futures[pool.submit(_pool_trial, dataclasses.asdict(t), root, pdict)] = t

    try:
        for t in trials:  # in grid order (hardest level first)
            submit(t)
        n, walls = 0, []
        while futures:
            finished, _ = concurrent.futures.wait(
                futures, return_when=concurrent.futures.FIRST_COMPLETED)
            for future in finished:
                trial, n = futures.pop(future), n + 1
                try:
                    record = future.result()
                    walls.append(record["call_s"])
                    if progress:
                        what = "finished" if record["trained"] else "evaluated"
                        _say(f"[{n}/{len(trials)}] {trial.name} {what} "
                             f"({record['call_s']:.0f} s){eta_text(walls, len(futures), jobs)}")
                except (*TRIAL_ERRORS, concurrent.futures.process.BrokenProcessPool) as err:
                    failures[trial.name] = f"{type(err).__name__}: {err}"
                    if progress:
                        _say(f"[{n}/{len(trials)}] {trial.name} failed: {failures[trial.name]}")
                invocation.record(len(failures))
    finally:  # on an interrupt, don't wait for queued trials (the running ones resume later)
        pool.shutdown(wait=True, cancel_futures=True)
    return failures


def preset_from_dict(d: dict[str, Any]) -> Preset:
    return Preset(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _tune_trial(config: dict[str, Any]) -> None:
    """Ray Tune's trainable: one grid point, the same function the local executor calls."""
    from ray import tune

    record = run_trial(Trial(**config["trial"]), config["root"],
                       preset_from_dict(config["preset"]), progress=False)
    tune.report({"wall_s": record["wall_s"], "done": 1})


def _run_with_ray(trials: list[Trial], out: str, preset: Preset, progress: bool,
                  cpus_per_trial: int | None) -> dict[str, str]:
    try:
        import ray
        from ray import tune
    except ImportError:
        raise ScenarioError("executor='ray' needs Ray Tune: pip install 'camappo[ray]' "
                            "(or pip install 'ray[tune]')") from None
    root = os.path.abspath(out)
    todo = _unfinished(trials, root, preset)
    if not todo:
        return {}
    if not ray.is_initialized():  # RAY_ADDRESS (if set) names a cluster; else a local Ray
        ray.init(address=os.environ.get("RAY_ADDRESS"), include_dashboard=False,
                 log_to_driver=progress)
    cpus = cpus_per_trial or os.cpu_count() or 1
    tuner = tune.Tuner(
        tune.with_resources(_tune_trial, {"cpu": cpus}),
        param_space={"trial": tune.grid_search([dataclasses.asdict(t) for t in todo]),
                     "root": root, "preset": dataclasses.asdict(preset)},
        run_config=tune.RunConfig(name="reproduce", storage_path=os.path.join(root, "ray"),
                                  verbose=1 if progress else 0),
    )
    failures = {}
    for result in tuner.fit():
        if result.error is not None:
            name = Trial(**result.config["trial"]).name
            failures[name] = f"{type(result.error).__name__}: {result.error}"
    return failures


class _Invocation:
    """This invocation's entry in ``DIR/timing.json`` ("invocations": one per run of the
    command on the folder), rewritten (atomically) after every trial and every ``heartbeat_s``
    seconds in between (a daemon thread), so that a killed invocation keeps the time it ran, to
    within a heartbeat."""

    def __init__(self, out: str, trials: int, jobs: int = 1, heartbeat_s: float = 30.0) -> None:
        self.path, self.t0 = os.path.join(out, "timing.json"), time.perf_counter()
        self.entry = {"started": datetime.datetime.now().isoformat(timespec="microseconds"),
                      "wall_s": 0.0, "trials": trials, "failed": 0, "jobs": jobs}
        self._lock, self._stop = threading.Lock(), threading.Event()
        self.record(0)
        self._beat = threading.Thread(target=self._heartbeat, args=(heartbeat_s,), daemon=True)
        self._beat.start()

    def _heartbeat(self, every: float) -> None:
        while not self._stop.wait(every):
            try:
                self.record(self.entry["failed"])
            except OSError:  # the folder went away: nothing left to keep
                return

    def record(self, failed: int) -> None:
        with self._lock:
            timing = {"invocations": []}
            if os.path.exists(self.path):
                with open(self.path) as f:
                    timing = json.load(f)
            started = self.entry["started"]
            earlier = [s for s in timing["invocations"] if s.get("started") != started]
            self.entry.update(wall_s=time.perf_counter() - self.t0, failed=failed)
            timing["invocations"] = earlier + [self.entry]
            atomic_write_text(self.path, json.dumps(timing, indent=2) + "\n")

    def close(self, failed: int) -> None:
        """Stop the heartbeat and record the invocation's final time."""
        self._stop.set()
        self._beat.join()
        self.record(failed)


def planner_row(out: str, preset: Preset, progress: bool = True) -> None:
    """``DIR/mpc.json``: the planner on the preset's ideal evaluation episodes (seed 0's
    stream), the ceiling row of the report; kept when it exists with the same settings."""
    if not preset.mpc_plans:
        return
    from camappo.algos.mpc import MPCConfig
    from camappo.experiments.plan import run_planner

    path = os.path.join(out, "mpc.json")
    cfg = MPCConfig(n_plans=preset.mpc_plans, horizon=preset.mpc_horizon)
    episodes = preset.mpc_episodes or preset.episodes
    if os.path.exists(path):
        with open(path) as f:
            kept = json.load(f)
        if kept.get("planner") == json.loads(json.dumps(dataclasses.asdict(cfg))) and \
                kept.get("episodes") == episodes and kept.get("traffic", "paper") == preset.traffic:
            return
    if progress:
        print(f"planner row: {cfg.n_plans} plans x {cfg.horizon} decisions, "
              f"{episodes} episodes", flush=True)
    result = run_planner(Scenario().with_overrides(traffic=preset.traffic), cfg, episodes, seed=0,
                         progress=progress)
    result["traffic"] = preset.traffic
    atomic_write_text(path, json.dumps(result, indent=2) + "\n")


def reproduce(preset_name: str, out: str, executor: str = "local",
              progress: bool = True, cpus_per_trial: int | None = None,
              jobs: int = 1, eval_ks: tuple[float, ...] | None = None,
              traffic: str | None = None) -> dict[str, Any]:
    """Run (or resume) the preset's grid into ``out`` and write its report; ``jobs`` trials at a
    time with the local executor, each pinned to its share of the cores; ``eval_ks`` replaces
    the preset's evaluation K, ``traffic`` its traffic mode (preset.json records what ran).
    The ``traffic`` preset is the study of ``camappo.experiments.traffic``."""
    if preset_name == "traffic":  # not a grid: the committed learners in every traffic mode
        if traffic is not None or eval_ks is not None or jobs != 1 or executor != "local":
            raise ScenarioError("preset='traffic' takes only --out: it evaluates every traffic "
                                "mode at K = 5 itself, one process")
        from camappo.experiments.traffic import traffic_study

        summary = traffic_study(out, progress=progress)
        return {"trials": len({r for row in summary["rows"] for r in row["runs"]}),
                "failures": {}}
    if preset_name not in PRESETS:
        raise ScenarioError(f"preset={preset_name!r} is invalid: allowed "
                            f"{', '.join(list(PRESETS) + ['traffic'])}")
    if traffic is not None:
        from camappo.scenario import traffic_overrides

        traffic_overrides(traffic)  # an unknown name fails here
        preset = dataclasses.replace(PRESETS[preset_name], traffic=traffic)
    else:
        preset = PRESETS[preset_name]
    if executor not in EXECUTORS:
        raise ScenarioError(f"executor={executor!r} is invalid: allowed {', '.join(EXECUTORS)}")
    if not isinstance(jobs, int) or isinstance(jobs, bool) or jobs < 1:
        raise ScenarioError(f"jobs={jobs!r} is invalid: must be an integer >= 1")
    if jobs > 1 and executor != "local":
        raise ScenarioError(f"jobs={jobs} is invalid with executor={executor!r}: the ray "
                            "executor sizes its trials with cpus_per_trial")
    if eval_ks is not None:
        ks = tuple(float(k) for k in eval_ks)
        if not ks or not all(math.isfinite(k) and k >= 0 for k in ks):
            raise ScenarioError(f"eval_ks={eval_ks!r} is invalid: one or more finite K >= 0")
        preset = dataclasses.replace(preset, eval_ks=ks)
    trials = grid(preset)
    from camappo.configs import GATE
    from camappo.experiments.train import (
        GATE_PARTS, config_scenario, gate_config, require_same_config,
    )

    for trial in trials:  # before any work: a run of other settings must not be reused or resumed
        run_dir = os.path.join(out, "trials", trial.name)
        config = train_config(trial, preset, run_dir)  # (raises for an invalid option)
        if trial.algo == "gate":  # its parts' runs
            for part in GATE_PARTS:
                if os.path.exists(os.path.join(run_dir, part, "config.json")):
                    require_same_config(
                        os.path.join(run_dir, part),
                        gate_config(trial.seed, part, _rollout_overrides(preset)),
                        config_scenario(getattr(GATE, part), traffic=preset.traffic))
        elif os.path.exists(os.path.join(run_dir, "config.json")):
            require_same_config(run_dir, config, trial_scenario(trial, preset))
    os.makedirs(out, exist_ok=True)
    atomic_write_text(os.path.join(out, "preset.json"),
                      json.dumps(dataclasses.asdict(preset), indent=2) + "\n")
    failures: dict[str, str] = {}
    invocation = _Invocation(out, len(trials), jobs)
    try:
        if executor == "ray":
            failures = _run_with_ray(trials, out, preset, progress, cpus_per_trial)
        elif jobs > 1:
            failures = _run_local_pool(trials, out, preset, jobs, progress, invocation)
        for i, trial in enumerate(trials if executor == "local" and jobs == 1 else ()):
            if progress:
                print(f"[{i + 1}/{len(trials)}] {trial.name}", flush=True)
            try:
                run_trial(trial, out, preset, progress)
            except TRIAL_ERRORS as err:
                failures[trial.name] = f"{type(err).__name__}: {err}"
                if progress:
                    print(f"  failed: {failures[trial.name]}", flush=True)
                    traceback.print_exc()
            invocation.record(len(failures))
    finally:  # also on an interrupt: the invocation keeps the time it ran
        invocation.close(len(failures))
    atomic_write_text(os.path.join(out, "failures.json"), json.dumps(failures, indent=2) + "\n")
    planner_row(out, preset, progress)
    from camappo.experiments.report import report

    report(out, progress=progress)
    return {"trials": len(trials), "failures": failures}


MAIN_SOURCE = os.path.join("results", "paper", "trials")
"""Where the main job takes its trained policies from (relative to the working directory: the
repository's root, as ``make run`` runs it)."""
MAIN_COPIED = ("config.json", "policy.msgpack", "metrics.jsonl")  # what a trial needs: no evals


def main_job(out: str = os.path.join("runs", "main"), source: str = MAIN_SOURCE,
             progress: bool = True) -> dict[str, Any]:
    """``camappo run``: the paper's Tables 2-5 and Figs. 3, 5, 6, 7 from the committed trained
    policies of ``source`` (the paper grid's, ``results/paper/trials``), evaluated afresh in
    ``out`` (the ``main`` preset: 200 sampled episodes per scenario, K and seed; the planner
    row), the GIF of one CA-MAPPO episode under attack, and one short CA-MAPPO training (the
    recommended configuration on a tiny budget) that shows the training pipeline works.
    Rerunning reuses what is there."""
    import shutil

    if not os.path.isdir(source):
        raise ScenarioError(f"source={source!r} is invalid: no such folder; run camappo run in "
                            "the repository's root (it reads the committed policies of "
                            "results/paper/trials), or train them: camappo reproduce --preset "
                            "paper")
    names = {t.name for t in grid(PRESETS["main"])}
    missing = sorted(n for n in names if not os.path.exists(
        os.path.join(source, n, "policy.msgpack")))
    if missing:
        raise ScenarioError(f"source={source!r} is invalid: it lacks the policies of "
                            f"{', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}; "
                            "allowed: a folder of the paper grid's trials")
    t0 = time.perf_counter()
    for name in sorted(names):
        dst = os.path.join(out, "trials", name)
        os.makedirs(dst, exist_ok=True)
        for f in MAIN_COPIED:
            if os.path.exists(os.path.join(source, name, f)) and not os.path.exists(
                    os.path.join(dst, f)):
                shutil.copy(os.path.join(source, name, f), os.path.join(dst, f))
    if progress:
        print(f"camappo main job: the paper grid's {len(names)} trained policies ({source}) "
              f"evaluated afresh into {out}", flush=True)
    result = reproduce("main", out, progress=progress)
    from camappo.experiments.render import render_run

    gif = os.path.join(out, "episode.gif")
    if not os.path.exists(gif):
        render_run(os.path.join(out, "trials", "ca-mappo_k5_s0"), gif, "attack-first", 3.0)
    short = os.path.join(out, "short")
    if not os.path.exists(os.path.join(short, "policy.msgpack")):
        from camappo.experiments.train import Run, config_from_args

        if progress:
            print("a short training run (the recommended CA-MAPPO on 49,152 env steps, "
                  f"into {short}): the pipeline, not a policy", flush=True)
        cfg = config_from_args("ca-mappo", 5.0, 0, 49_152,
                               ["num_envs=32", "num_steps=64", "select_every=0",
                                "select_min_speed=0", "select_score=mean"], "either-straight",
                               config="recommended")
        resume = os.path.exists(os.path.join(short, "checkpoints", "latest.msgpack"))
        Run(cfg, short, resume=resume, progress=progress).train()
    from camappo.experiments.evaluate import evaluate_run

    trained = evaluate_run(short, 5.0, 100)["results"]
    result.update(wall_s=time.perf_counter() - t0, gif=gif, short=short,
                  short_success={k: v["success_rate"] for k, v in trained.items()})
    return result
