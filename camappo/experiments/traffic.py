"""``camappo reproduce --preset traffic``: do the learners drive in traffic they were not
trained in?

Conditions: every traffic mode (``TRAFFIC_MODES``), with the paper's identical drivers and with
mixed drivers (``DRIVER_POPULATIONS["mixed"]``). In each:

- the planner row (true state, 64 plans x 8 decisions, ``planner_episodes`` ideal episodes of
  seed 0's evaluation stream): what is possible there;
- every learner of the README's tables (the committed runs, trained in the paper's traffic) and
  the ``traffic-mixture`` configuration (trained here, one run per seed), each run evaluated
  ideal and attack-second (the paper's Gaussian noise at K = 5) on ``episodes`` episodes of its
  evaluation stream, with sampled actions (and greedy ones for the learners marked so).

Every evaluation is written atomically to ``OUT/evals/<learner>/<run>/<condition>_<policy>.json``
and reused on a rerun; trainings resume from their checkpoints. ``summary.json`` holds one row
per (learner, traffic, drivers, scenario, action choice): the mean success over seeds with the
Student-t interval across seeds, and one planner row per condition (a Wilson interval);
``summary.md`` the tables.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Any

from camappo import stats
from camappo.scenario import TRAFFIC_MODES
from camappo.util import atomic_write_text, markdown_table

DRIVERS = ("identical", "mixed")
SCENARIOS = ("ideal", "attack-second")
K = 5.0
MIXTURE = "traffic-mixture"  # the named configuration trained here


@dataclasses.dataclass(frozen=True)
class Learner:
    label: str
    runs: tuple[str, ...]
    """Run directories (relative to the repository root), one per seed; for the mixture, the
    folder names under OUT/trials."""
    greedy: bool = False
    """Also evaluated with greedy actions."""
    trained: bool = False
    """Trained by this preset (the mixture), not committed."""


def _seeds(pattern: str) -> tuple[str, ...]:
    return tuple(pattern.format(s) for s in (0, 1, 2))


LEARNERS = (
    Learner("MAPPO", _seeds("results/trials/mappo_s{}")),
    Learner("MAACKTR", _seeds("results/trials/maacktr_s{}")),
    Learner("Ad-MAPPO (vs either straight)",
            _seeds("results/trials/ad-mappo_k5_vs-either-straight_s{}")),
    Learner("CA-MAPPO (`recommended`)",
            _seeds("results/trials/ca-mappo_k5_vs-either-straight_s{}"), greedy=True),
    Learner("CA-MAPPO (vs the first straight)", _seeds("results/trials/ca-mappo_k5_s{}")),
    Learner("MAPPO (paper grid)", _seeds("results/paper/trials/mappo_s{}")),
    Learner("Ad-MAPPO (K_target 5, paper grid)", _seeds("results/paper/trials/ad-mappo_k5_s{}")),
    Learner("CA-MAPPO (`paper`)", _seeds("results/paper/trials/ca-mappo_k5_s{}")),
    Learner("defence", _seeds("results/robustness/trials/defence_s{}"), greedy=True),
    Learner(f"CA-MAPPO (`{MIXTURE}`)", _seeds("traffic-mixture_s{}"), greedy=True,
            trained=True),
)


@dataclasses.dataclass(frozen=True)
class TrafficPreset:
    """What the study evaluates and trains (the defaults are ``results/traffic``'s)."""

    episodes: int = 1000
    """Evaluation episodes per run, condition, scenario and action choice."""
    planner_episodes: int = 200
    """Episodes of each condition's planner row."""
    mpc_plans: int = 64
    """Plans per decision of the planner rows (the other presets' 64 x 8)."""
    mpc_horizon: int = 8
    """Decisions per plan."""
    learners: tuple[Learner, ...] = LEARNERS
    """The learners evaluated (and the mixture, trained)."""
    modes: tuple[str, ...] = tuple(TRAFFIC_MODES)
    """Traffic modes of the conditions."""
    drivers: tuple[str, ...] = DRIVERS
    """Driver populations of the conditions (each with every mode)."""
    train_steps: int | None = None
    """The mixture's training budget (None: the configuration's)."""
    train_overrides: tuple[str, ...] = ()
    """PPOConfig / run overrides of the mixture's training (tests: tiny rollouts)."""


def condition_name(mode: str, drivers: str) -> str:
    return mode if drivers == "identical" else f"{mode}+{drivers}"


def _overrides(mode: str, drivers: str) -> dict[str, Any]:
    return {"traffic": mode, "hdv_drivers": drivers}


def train_mixture(out: str, seed: int, preset: TrafficPreset, progress: bool = True) -> str:
    """Train (or resume) the traffic-mixture learner of ``seed`` into OUT/trials; its folder."""
    from camappo.configs import CONFIGS
    from camappo.experiments.train import Run, config_from_args, config_scenario

    named = CONFIGS[MIXTURE]
    run_dir = os.path.join(out, "trials", f"{MIXTURE}_s{seed}")
    if os.path.exists(os.path.join(run_dir, "policy.msgpack")):
        return run_dir
    cfg = config_from_args(named.algo, named.k_target, seed,
                           preset.train_steps or named.total_env_steps,
                           list(preset.train_overrides), named.train_attack, config=MIXTURE)
    resume = os.path.exists(os.path.join(run_dir, "checkpoints", "latest.msgpack"))
    Run(cfg, run_dir, config_scenario(MIXTURE), resume=resume, progress=progress).train()
    return run_dir


def _run_dir(out: str, learner: Learner, run: str) -> str:
    return os.path.join(out, "trials", run) if learner.trained else run


def eval_file(out: str, run: str, mode: str, drivers: str, policy: str) -> str:
    """Where one run's evaluation in one condition is kept: the run's whole path names its
    folder (the paper grid's mappo_s0 is not results/'s)."""
    return os.path.join(out, "evals", os.path.normpath(run).replace(os.sep, "__"),
                        f"{condition_name(mode, drivers)}_{policy}.json")


def evaluate_condition(out: str, learner: Learner, run: str, mode: str, drivers: str,
                       policy: str, episodes: int) -> dict[str, Any]:
    """One run's evaluation in one condition (cached in OUT/evals)."""
    from camappo.experiments.evaluate import evaluate_run

    path = eval_file(out, run, mode, drivers, policy)
    if os.path.exists(path):
        with open(path) as f:
            kept = json.load(f)
        if kept.get("episodes") == episodes:
            return kept
    result = evaluate_run(_run_dir(out, learner, run), K, episodes, policy, cache=False,
                          scenarios=SCENARIOS, overrides=_overrides(mode, drivers))
    record = {"run": run, "traffic": mode, "drivers": drivers, **result}
    atomic_write_text(path, json.dumps(record, indent=2) + "\n")
    return record


def planner_condition(out: str, mode: str, drivers: str, preset: TrafficPreset,
                      progress: bool = True) -> dict[str, Any]:
    """The planner's row in one condition (cached in OUT/planner)."""
    from camappo.algos.mpc import MPCConfig
    from camappo.experiments.plan import run_planner
    from camappo.scenario import Scenario

    path = os.path.join(out, "planner", f"{condition_name(mode, drivers)}.json")
    cfg = MPCConfig(n_plans=preset.mpc_plans, horizon=preset.mpc_horizon)
    if os.path.exists(path):
        with open(path) as f:
            kept = json.load(f)
        if kept.get("episodes") == preset.planner_episodes and kept.get("planner") == \
                json.loads(json.dumps(dataclasses.asdict(cfg))):
            return kept
    sc = Scenario().with_overrides(**_overrides(mode, drivers))
    result = run_planner(sc, cfg, preset.planner_episodes, seed=0, progress=progress)
    record = {**result, "traffic": mode, "drivers": drivers}
    atomic_write_text(path, json.dumps(record, indent=2) + "\n")
    return record


def _train_times(out: str, learner: Learner) -> list[float | None]:
    from camappo.experiments.rundir import training_time

    return [training_time(_run_dir(out, learner, r))["train_wall_s"] for r in learner.runs]


def summarize(out: str, preset: TrafficPreset, evals: list[dict[str, Any]],
              planners: list[dict[str, Any]]) -> dict[str, Any]:
    """summary.json's content: a row per learner, condition, scenario and action choice (mean
    over seeds, t interval across them), a planner row per condition, and the training time
    of each seed of the learners trained here."""
    rows = []
    by_key: dict[tuple, list[dict[str, Any]]] = {}
    for e in evals:
        for sc, r in e["results"].items():
            by_key.setdefault((e["learner"], e["traffic"], e["drivers"], sc, e["policy"]),
                              []).append({"run": e["run"], **r})
    for (label, mode, drivers, sc, policy), group in by_key.items():
        row = {"learner": label, "traffic": mode, "drivers": drivers, "scenario": sc, "k": K,
               "attack": "gaussian", "policy": policy, "runs": [g["run"] for g in group],
               "episodes_per_seed": group[0]["episodes"]}
        for name in ("success_rate", "avg_speed", "collision_rate"):
            values = [g[name] for g in group]
            mean, half = stats.t_interval(values)
            row[name], row[name + "_ci95"] = mean, None if math.isnan(half) else half
            row.setdefault("per_seed", {})[name] = values
        rows.append(row)
    planner_rows = [{"learner": "planner", "traffic": p["traffic"], "drivers": p["drivers"],
                     "scenario": "ideal", "episodes": p["episodes"],
                     "planner": p["planner"], "wall_s": p["wall_s"],
                     **{k: p[k] for k in p if k.startswith(("success_rate", "avg_speed",
                                                            "collision_rate"))}}
                    for p in planners]
    times = {learner.label: _train_times(out, learner) for learner in preset.learners
             if learner.trained}  # the committed learners' times are in their own reports
    return {"k": K, "attack": "gaussian", "conditions": [
        {"traffic": m, "drivers": d, "hdv_count": list(TRAFFIC_MODES[m].hdv_count)}
        for d in preset.drivers for m in preset.modes],
        "planner": planner_rows, "rows": rows, "train_wall_s": times}


def summary_markdown(summary: dict[str, Any]) -> str:
    """summary.md: success per condition, ideal and attack-second, for each learner."""
    conds = [(c["traffic"], c["drivers"]) for c in summary["conditions"]]
    head = ["learner", "actions", "scenario"] + [condition_name(*c) for c in conds]
    plan = {(p["traffic"], p["drivers"]): p for p in summary["planner"]}
    body = [["planner (64 × 8, true state)", "–", "ideal"]
            + [stats.fmt_rate(plan[c]["success_rate"], plan[c]["success_rate_ci95_lo"],
                              plan[c]["success_rate_ci95_hi"]) if c in plan else "–"
               for c in conds]]
    cell = {(r["learner"], r["policy"], r["scenario"], r["traffic"], r["drivers"]): r
            for r in summary["rows"]}
    labels = list(dict.fromkeys(r["learner"] for r in summary["rows"]))
    for label in labels:
        for policy in ("sample", "greedy"):
            for sc in SCENARIOS:
                got = [cell.get((label, policy, sc) + c) for c in conds]
                if not any(got):
                    continue
                body.append([label, policy, sc] + [
                    stats.fmt(r["success_rate"], r["success_rate_ci95"] or float("nan"))
                    if r else "–" for r in got])
    lines = ["# Traffic that varies: success rate per traffic condition", "",
             f"Gaussian attack at K = {summary['k']:g} on the second-straight AV; learners: mean "
             "over 3 seeds ± the 95% Student-t interval across seeds (1,000 episodes each); "
             "planner: Wilson 95% interval. HDVs per mode: " + ", ".join(
                 f"{c['traffic']} {c['hdv_count'][0]}-{c['hdv_count'][1]}"
                 for c in summary["conditions"] if c["drivers"] == "identical") + ".", ""]
    lines += markdown_table(head, body)
    lines += ["", "Training wall time per seed of the learners trained here [s]: " + "; ".join(
        f"{k}: {', '.join('—' if t is None else f'{t:.0f}' for t in v)}"
        for k, v in summary["train_wall_s"].items())]
    return "\n".join(lines) + "\n"


def traffic_study(out: str, preset: TrafficPreset | None = None,
                  progress: bool = True) -> dict[str, Any]:
    """Run (or resume) the study into ``out``: the mixture's trainings, the planner rows, every
    evaluation; then summary.json and summary.md."""
    preset = preset or TrafficPreset()
    t0 = time.perf_counter()
    for learner in preset.learners:
        if learner.trained:
            for run in learner.runs:
                train_mixture(out, int(run.rsplit("_s", 1)[1]), preset, progress)
    conditions = [(m, d) for d in preset.drivers for m in preset.modes]
    evals = []
    for mode, drivers in conditions:
        if progress:
            print(f"traffic {condition_name(mode, drivers)}: evaluating "
                  f"{sum(len(x.runs) for x in preset.learners)} runs "
                  f"({time.perf_counter() - t0:.0f} s so far)", flush=True)
        for learner in preset.learners:
            for run in learner.runs:
                for policy in ("sample", "greedy") if learner.greedy else ("sample",):
                    e = evaluate_condition(out, learner, run, mode, drivers, policy,
                                           preset.episodes)
                    evals.append({**e, "learner": learner.label})
    planners = [planner_condition(out, m, d, preset, progress) for m, d in conditions
                if preset.planner_episodes]
    summary = summarize(out, preset, evals, planners)
    atomic_write_text(os.path.join(out, "summary.json"), json.dumps(summary, indent=2) + "\n")
    atomic_write_text(os.path.join(out, "summary.md"), summary_markdown(summary))
    if progress:
        print(f"traffic study done in {time.perf_counter() - t0:.0f} s: {out}/summary.md",
              flush=True)
    return summary
