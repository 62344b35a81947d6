"""Results from run directories: evaluations cached per run, per-seed rows, cells over seeds.

- ``evaluate_run``: one run's evaluation at K (``camappo evaluate``'s protocol), written into the
  run directory and reused;
- ``rows_of``: one row per run and scenario (algo, k_target, train_attack, variant, seed,
  scenario, k,
  episodes, policy, success_rate, avg_speed, avg_reward, collision_rate, episode_length, each
  with its within-seed 95% interval: Wilson for rates, t for means) and the training time;
- ``cells``: the rows of ``summary.json``, one per cell (algo, k_target, train_attack, variant,
  k, scenario, policy): each metric's mean over seeds with its Student-t 95% interval across seeds
  (``*_ci95``; null for one seed) and the per-seed values.

The markdown tables are written by ``camappo.experiments.report`` only (``report`` for a
reproduction, ``summarize`` for any run directories).
"""

from __future__ import annotations

import json
import math
import os
from collections import defaultdict
from typing import Any

from camappo import stats
from camappo.scenario import ATTACK_TARGETS, PAPER_TRAIN_ATTACK, TEST_SCENARIOS, ScenarioError
from camappo.util import atomic_write_text

FIELDS = ("success_rate", "avg_speed", "avg_reward", "collision_rate")
ALGO_ORDER = ("mappo", "maacktr", "ad-mappo", "ca-mappo", "atla")
SCENARIO_ORDER = tuple(TEST_SCENARIOS)
TARGET_OF = {name: ATTACK_TARGETS[code] for name, code in TEST_SCENARIOS.items()}  # ideal: none
ADVERSARY_STEPS = 1_000_000  # default training budget of a learned adversary (env decisions)
# The learner options that add to the paper's method (a training stage or a loss term), with
# their "off" value: a run with one of them on is another learner (``variant``), never averaged
# with, or compared to the paper beside, the runs without. obs_stack and obs_stride change the
# policy's input.
METHOD_OPTIONS = {"distill_decisions": 0, "smooth_coef": 0.0, "obs_stack": 1, "obs_stride": 1,
                  "merge_weight": None, "lane_change_weight": None, "headway_weight": None,
                  "speed_weight": None, "speed_weight_late": None, "late_frac": 0.6,
                  "lane_features": False, "critic_lane_features": False,
                  "lane_by_road": False, "lane_frames": None, "select_every": 0,
                  "select_from": 0.5, "select_episodes": 256, "select_min_speed": 0.0,
                  "select_score": "mean", "average_from": None}


# The scenario fields that change what the policy observes (options of the project, off as in
# the paper): like METHOD_OPTIONS, a run with one on is another learner.
OBSERVATION_OPTIONS = {"obs_is_av": False}

_EVALUATORS: dict[tuple, Any] = {}


# The weights a finished run keeps, by name: the policy it stands for (its last, or what
# checkpoint selection or weight averaging chose) and, beside it, what those options set aside.
WEIGHT_FILES = {"kept": "policy.msgpack", "last": "policy_last.msgpack",
                "average": "policy_average.msgpack"}


def eval_path(run_dir: str, k: float, policy: str, attack: str = "gaussian",
              weights: str = "kept") -> str:
    """Where a run's evaluation at K is cached (the paper's Gaussian attack: eval_k5_sample.json;
    another attack kind: eval_mad_k5_sample.json; weights other than the kept policy's:
    eval_k5_sample_last.json)."""
    kind = "" if attack == "gaussian" else f"{attack}_"
    which = "" if weights == "kept" else f"_{weights}"
    return os.path.join(run_dir, f"eval_{kind}k{k:g}_{policy}{which}.json")


def evaluate_run(run_dir: str, k: float, episodes: int, policy: str = "sample",
                 seed: int = 0, cache: bool = True, attack: str = "gaussian",
                 scenarios: tuple[str, ...] | None = None,
                 overrides: dict[str, Any] | None = None,
                 weights: str = "kept") -> dict[str, Any]:
    """The evaluation of one run at K under ``attack`` in ``scenarios`` (default: the paper's
    three) on the fast backend, kept in ``eval_path`` in the run directory together with the
    other scenarios evaluated there. With ``cache``, scenarios already there with the same
    episodes and seed are reused and only the missing ones run; without, the requested ones are
    evaluated again. ``overrides`` (Scenario fields) evaluate in a changed scenario: nothing is
    read from or written to the run directory then. ``weights``: which of the run's weights
    (``WEIGHT_FILES``; the kept policy by default)."""
    from camappo.experiments import evaluate as ev
    from camappo.experiments.train import load_policy

    scenarios = tuple(scenarios or ev.PAPER_SCENARIOS)
    ev.check_attack(attack, k, scenarios)
    if policy not in ("sample", "greedy"):
        raise ScenarioError(f"policy={policy!r} is invalid: allowed sample, greedy")
    if attack == "learned" and weights != "kept":
        raise ScenarioError(f"weights={weights!r} is invalid with attack='learned': the "
                            "adversaries were trained against the kept policy; allowed: kept")
    path = eval_path(run_dir, k, policy, attack, weights)
    out = {"k": k, "episodes": episodes, "policy": policy, "seed": seed, "attack": attack,
           "results": {}}
    if weights != "kept":
        out["weights"] = weights
    kept = None if overrides else kept_evaluation(path, episodes, seed)
    if kept:
        out["results"] = kept["results"]
    todo = tuple(s for s in scenarios if not cache or s not in out["results"])
    if not todo:
        return out
    net, params, conf = load_policy(run_dir, weights)
    base = ev.scenario_of(conf)
    if overrides:
        base = base.with_overrides(**overrides)
    evaluator = run_evaluator(net, episodes, base.horizon)
    single = None if net.central_critic else run_evaluator(net, episodes, base.horizon,
                                                           single_target=True)
    inputs = evaluator_input(params, policy)
    if attack == "learned":  # each target has its own adversary; nobody attacks "ideal"
        for name in todo:
            target = TARGET_OF[name]
            if target == "none":
                out["results"].update(ev.evaluate_scenarios(evaluator, inputs, base, k, seed,
                                                            (name,), "gaussian"))
                continue
            director, d_params, _ = load_adversary(run_dir, target, k, policy)
            run = run_evaluator(net, episodes, base.horizon, director=director)
            one = None if net.central_critic else run_evaluator(
                net, episodes, base.horizon, single_target=True, director=director)
            out["results"].update(ev.evaluate_scenarios(
                run, evaluator_input(params, policy, d_params), base, k, seed, (name,), attack,
                one))
    else:
        out["results"].update(ev.evaluate_scenarios(evaluator, inputs, base, k, seed, todo,
                                                    attack, single))
    if not overrides:
        atomic_write_text(path, json.dumps(out, indent=2) + "\n")
    return out


def kept_evaluation(path: str, episodes: int, seed: int = 0) -> dict[str, Any] | None:
    """The evaluation stored at ``path`` if it was made with these episodes and evaluation
    seed (the same initial states), else None."""
    if not os.path.exists(path):
        return None
    with open(path) as f:
        kept = json.load(f)
    return kept if kept.get("episodes") == episodes and kept.get("seed", 0) == seed else None


def evaluate_backends(run_dir: str, scenario: str, k: float, episodes: int,
                      policy: str = "sample", seed: int = 0, attack: str = "gaussian",
                      overrides: dict[str, Any] | None = None, progress=None,
                      weights: str = "kept") -> dict[str, Any]:
    """A trained policy on both backends from the same initial states (episode i of either
    starts from the same spawn; ``envs.single.run_episodes``), in one scenario: per metric the
    two means with their intervals (``fidelity.agreement``: Wilson for the rates, t for the
    others) and Welch's interval of their difference (policy transfer from the fast backend,
    where it was trained, to highway-env). Drawn attacks only: the adaptive ones need the
    jitted evaluation."""
    from camappo.algos.ppo import numpy_policy
    from camappo.envs import single
    from camappo.experiments import evaluate as ev
    from camappo.experiments.fidelity import agreement
    from camappo.experiments.train import load_policy
    from camappo.scenario import ADAPTIVE_ATTACKS

    ev.check_attack(attack, k, (scenario,))
    if attack in ADAPTIVE_ATTACKS:
        raise ScenarioError(f"attack={attack!r} is invalid with the highway-env backend: the "
                            "adaptive attacks run in the fast backend's jitted evaluation; "
                            "allowed: gaussian, uniform")
    net, params, conf = load_policy(run_dir, weights)
    sc = ev.eval_scenario(ev.scenario_of(conf).with_overrides(**(overrides or {})), scenario, k,
                          attack)
    play = numpy_policy(net, params, policy == "greedy")
    # evaluation seeds: the stream's seed shifted past anything training draws from
    per = {b: single.run_episodes(b, sc, play, episodes, ev.EVAL_STREAM + seed, progress)
           for b in ("jax", "highway-env")}
    return {"scenario": scenario, "k": k, "attack": attack, "policy": policy,
            "episodes": episodes, "seed": seed,
            "metrics": {m: agreement(per["jax"][m], per["highway-env"][m],
                                     rate=m in ev.RATES)
                        for m in single.METRICS}}


def run_evaluator(net, episodes: int, horizon: int, single_target: bool = False,
                  director=None):
    """The compiled evaluator of a trained network: one per network shape and episode count
    (not per run, action choice, K or attack); it takes ``evaluator_input(params, policy)``.
    ``single_target``: the cheaper one for the adaptive attacks on one AV (a network whose
    outputs per AV read that AV's rows only). With a learned adversary's network ``director``
    the input also holds the adversary's parameters."""
    from camappo.algos.actor_critic import policy_fn
    from camappo.experiments import evaluate as ev

    key = (net, episodes, horizon, single_target, director)
    if key not in _EVALUATORS:
        def act(p, k, obs, mask):  # the action choice is an input: one program serves both
            return policy_fn(net, p["greedy"])(p["policy"], k, obs, mask)

        _EVALUATORS[key] = ev.make_evaluator(
            act, episodes, horizon, victim=lambda p, o: net.apply(p["policy"], o),
            single_target=single_target, window=net.window,
            director=None if director is None else (
                lambda p, o: director.apply(p["director"], o)[0]))
    return _EVALUATORS[key]


def evaluator_input(params, policy: str, director_params=None) -> dict[str, Any]:
    """What ``run_evaluator``'s evaluators take: the policy's parameters, the action choice
    (sample | greedy) and a learned adversary's parameters, if any."""
    import numpy as np

    out = {"policy": params, "greedy": np.asarray(policy == "greedy")}
    if director_params is not None:
        out["director"] = director_params
    return out


def adversary_dir(run_dir: str, target: str, k: float, policy: str = "sample") -> str:
    """Where ``camappo attack`` keeps the learned adversary of a run for a target and K,
    trained against the victim's ``policy`` (sample | greedy: ``..._greedy``)."""
    return os.path.join(run_dir, "adversary",
                        f"{target}_k{k:g}" + ("_greedy" if policy == "greedy" else ""))


def train_adversary(run_dir: str, target: str, k: float, steps: int = ADVERSARY_STEPS,
                    seed: int = 0, overrides=(), resume: bool = False,
                    progress: bool = True, policy: str = "sample") -> dict[str, Any]:
    """Train the learned adversary of ``run_dir`` (the frozen victim, acting by ``policy``) for
    ``target`` at K into ``adversary_dir``; returns its last metrics line."""
    from camappo.experiments import evaluate as ev
    from camappo.experiments.train import Run, config_from_args, load_policy

    allowed = [t for t in TARGET_OF.values() if t != "none"]
    if target not in allowed:
        raise ScenarioError(f"target={target!r} is invalid: allowed {', '.join(allowed)}")
    conf = load_policy(run_dir)[2]  # a clear error for a missing or unfinished victim
    if conf["train"]["algo"] == "adversary":
        raise ScenarioError(f"run_dir={run_dir!r} is invalid: it is an adversary; name the "
                            "victim's run directory")
    cfg = config_from_args("adversary", k, seed, steps, list(overrides), target,
                           victim=os.path.abspath(run_dir), victim_policy=policy)
    return Run(cfg, adversary_dir(run_dir, target, k, policy), ev.scenario_of(conf),
               resume=resume,
               progress=progress).train()


def load_adversary(run_dir: str, target: str, k: float, policy: str = "sample"):
    """(net, params, config) of the learned adversary of ``run_dir`` for ``target`` at K,
    trained against the victim acting by ``policy``."""
    from camappo.experiments.train import CheckpointError, load_policy

    path = adversary_dir(run_dir, target, k, policy)
    if not os.path.exists(os.path.join(path, "policy.msgpack")):
        how = " --policy greedy" if policy == "greedy" else ""
        raise CheckpointError(f"{run_dir!r} has no learned adversary for target={target!r} at "
                              f"K = {k:g} against the {policy} policy ({path}): train it with "
                              f"camappo attack {run_dir} --target {target} --k {k:g}{how}")
    return load_policy(path)


def training_time(run_dir: str) -> dict[str, float]:
    """Wall time, env steps and env steps/s of a run (its last metrics line; a resumed run's
    wall time counts its last invocation only); the wall time includes the planner
    distillation before PPO, if the run had one (``distill.json``)."""
    last: dict[str, Any] = {}
    path = os.path.join(run_dir, "metrics.jsonl")
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                if line.strip():
                    last = json.loads(line)
    wall = last.get("wall_s")
    distilled = os.path.join(run_dir, "distill.json")
    if wall is not None and os.path.exists(distilled):
        with open(distilled) as f:
            wall += json.load(f)["wall_s"]
    return {"train_env_steps": last.get("env_steps"), "train_wall_s": wall,
            "train_steps_per_s": last.get("steps_per_s")}


def variant_of(train: dict[str, Any], scenario: dict[str, Any] | None = None) -> str:
    """The method options a run's ``config.json`` ("train") turned on, as "field=value, ..."
    ("" for the paper's learner; fields a config predates count as off), the observation
    options of its ``scenario`` (OBSERVATION_OPTIONS), and a hardened run's ATLA round (and
    whether its director started from a trained adversary)."""
    learner = train.get("acktr" if train.get("algo") == "maacktr" else "ppo") or {}
    options = [f"{name}={_shown(learner[name])}" for name, off in METHOD_OPTIONS.items()
               if learner.get(name, off) != off]
    options += [f"{name}={_shown(scenario[name])}" for name, off in OBSERVATION_OPTIONS.items()
                if (scenario or {}).get(name, off) != off]
    if train.get("algo") == "atla":  # a second round is another learner than the first
        options.append(f"hardening_round={train.get('hardening_round', 1)}")
        if train.get("director") is not None:
            options.append("director=trained")
        if train.get("population"):
            options.append(f"population={len(train['population'])}"
                           f"@{_shown(train.get('population_share', 0.0))}")
        if train.get("gaussian_share"):
            options.append(f"gaussian_share={_shown(train['gaussian_share'])}"
                           + (" on every AV" if train.get("gaussian_every_av") else ""))
    return ", ".join(options)


def _canon(value: Any) -> str:
    """A setting's value as text to compare by: 16 and 16.0 (typed with or without the point,
    stored as JSON int or float) are one setting."""
    def num(v):
        if isinstance(v, (list, tuple)):
            return [num(x) for x in v]
        if isinstance(v, dict):
            return {k: num(x) for k, x in v.items()}
        return float(v) if isinstance(v, int) and not isinstance(v, bool) else v
    return json.dumps(num(value), sort_keys=True)


def _shown(value: Any) -> str:
    """A setting's value in a label: floats as %g (16.0 reads 16)."""
    return f"{value:g}" if isinstance(value, float) else f"{value}"


def tell_apart(runs: list[tuple[dict[str, Any], list[dict[str, Any]]]]) -> None:
    """Runs summarised together that would share a learner label but were trained with other
    settings (a hyperparameter, the curriculum, the budget, a scenario field such as a reward
    weight: anything but the seed) get those settings added to their rows' ``variant``, so that
    no cell averages two configurations. ``runs``: (the "train" part of each run's config.json,
    with its "scenario" under that key, and that run's rows), changed in place."""
    by_label: dict[tuple, list[int]] = defaultdict(list)
    for i, (_, rows) in enumerate(runs):
        if rows:
            r = rows[0]
            by_label[(r["algo"], r["k_target"], r["train_attack"], r["variant"])].append(i)
    for members in by_label.values():
        settings = [_settings(runs[i][0]) for i in members]
        differ = sorted(n for n in set().union(*settings)
                        if len({_canon(s.get(n)) for s in settings}) > 1)
        for i, own in zip(members, settings):
            extra = ", ".join(f"{n}={_shown(own.get(n))}" for n in differ)
            for row in runs[i][1]:
                row["variant"] = ", ".join(v for v in (row["variant"], extra) if v)


def shared_settings(runs: list[tuple[dict[str, Any], list[dict[str, Any]]]]) -> list[str]:
    """Per row label, the settings every run under it shares but that differ from that learner's
    defaults (a row of runs all trained with ``--hp ent_anneal_frac=0.6`` reads "mappo" in the
    tables, since ``tell_apart`` names only what differs among runs under one label): stored in
    each row's ``settings`` ({field: value}, those the label does not name) and returned as
    markdown lines "- label: field=value, ..."; ``runs`` as for ``tell_apart``, after it."""
    from camappo.experiments.train import TrainConfig

    by_label: dict[tuple, list[int]] = defaultdict(list)
    for i, (_, rows) in enumerate(runs):
        if rows:
            r = rows[0]
            by_label[(r["algo"], r["k_target"], r["train_attack"], r["variant"])].append(i)
    lines = []
    for (algo, k_target, attack, variant), members in sorted(
            by_label.items(), key=lambda kv: json.dumps(kv[0], default=str)):
        base = {"algo": algo, "k_target": k_target, **({"train_attack": attack} if attack else {})}
        if algo == "ca-mappo":  # its default curriculum depends on K_target
            base = TrainConfig(**base).to_dict()
        default = _settings(base)  # (no TrainConfig for atla: it would want its victim)
        settings = [_settings(runs[i][0]) for i in members]
        said = {v.split("=")[0] for v in variant.split(", ")}  # already in the label
        if "population" in said:  # "population=N@P" names its share too
            said.add("population_share")
        if "on every AV" in variant:  # "gaussian_share=G on every AV" names the option
            said.add("gaussian_every_av")
        shared = {n: v for n, v in sorted(settings[0].items())
                  if n not in said and _canon(v) != _canon(default.get(n))
                  and all(_canon(s.get(n)) == _canon(v) for s in settings)}
        for i in members:
            for row in runs[i][1]:
                row["settings"] = shared
        if shared:
            lines.append(f"- {learner_label(algo, k_target, attack, variant)}: "
                         + ", ".join(f"{n}={_shown(v)}" for n, v in shared.items()))
    return lines


def _settings(train: dict[str, Any]) -> dict[str, Any]:
    """A run's training settings by field name, its scenario's among them, the seed left out (a
    field its config predates counts as its default)."""
    import dataclasses

    from camappo.algos.acktr import ACKTRConfig
    from camappo.algos.ppo import PPOConfig
    from camappo.experiments.train import TrainConfig
    from camappo.scenario import Scenario

    acktr = train.get("algo") == "maacktr"
    top = {f.name: f.default for f in dataclasses.fields(TrainConfig)
           if f.default is not dataclasses.MISSING}
    top.update(train)
    for name in ("seed", "ppo", "acktr", "curriculum", "victim", "scenario"):
        top.pop(name, None)
    top["director"] = top.get("director") is not None  # seeded or not; the path is per seed
    top["population"] = len(top.get("population") or ())  # its paths are per seed too
    learner = dataclasses.asdict(ACKTRConfig() if acktr else PPOConfig())
    learner.update(train.get("acktr" if acktr else "ppo") or {})
    # Scenario's field names are its own (none is a learner's or TrainConfig's)
    scenario = {**dataclasses.asdict(Scenario()), **(train.get("scenario") or {})}
    return json.loads(json.dumps({**scenario, **top, **learner, **(train.get("curriculum") or {})},
                                 default=str))


def rows_of(run_dir: str, evaluation: dict[str, Any]) -> list[dict[str, Any]]:
    with open(os.path.join(run_dir, "config.json")) as f:
        config = json.load(f)
    train = config["train"]
    timing = training_time(run_dir)
    if config.get("same_as"):  # grids made before K0 = 0 copied a CA-MAPPO run that could not
        # move its curriculum (K0 = K_target) from its identical Ad-MAPPO twin: not trained
        timing.update(train_wall_s=None, train_steps_per_s=None, same_as=config["same_as"])
    rows = []
    for scenario, r in evaluation["results"].items():
        row = {"algo": train["algo"], "k_target": train["k_target"], "seed": train["seed"],
               "train_attack": (train.get("train_attack", PAPER_TRAIN_ATTACK)
                                if train["k_target"] is not None else None),
               "variant": variant_of(train, config.get("scenario")), "scenario": scenario,
               "attack": evaluation.get("attack", "gaussian"),
               "target": TARGET_OF[scenario], "k": evaluation["k"], "episodes": r["episodes"],
               "policy": evaluation["policy"], "run": os.path.basename(os.path.normpath(run_dir))}
        for name in FIELDS + ("episode_length",):
            for suffix in ("", "_ci95", "_ci95_lo", "_ci95_hi"):
                if name + suffix in r:  # rates carry their Wilson bounds
                    row[name + suffix] = r[name + suffix]
        rows.append(row | timing)
    return rows


PAPER_TABLES = os.path.join(os.path.dirname(os.path.dirname(__file__)), "data",
                            "paper_tables.json")


def load_paper(path: str | None = None) -> dict[str, Any]:
    """The paper's Tables 2-5 (``camappo/data/paper_tables.json`` unless ``path``)."""
    with open(path or PAPER_TABLES) as f:
        return json.load(f)


def cell(values, ref: float | None = None) -> str:
    """Mean over seeds ± the t interval across seeds ("—" for one seed), then the paper's value
    ("(paper 0.72)")."""
    out = stats.fmt_across(values)
    return out if ref is None else out + f" (paper {ref:g})"


def learner_label(algo: str, k_target: float | None, attack: str | None = None,
                  variant: str = "") -> str:
    """A learner's name in tables: "ca-mappo (K_target 5), trained vs all, distill_decisions=60000"."""
    return (algo if k_target is None else f"{algo} (K_target {k_target:g})") \
        + learner_suffix(attack, variant)


def learner_suffix(attack: str | None = None, variant: str = "") -> str:
    """What sets a learner apart from the paper's: ", trained vs all, distill_decisions=60000"."""
    return (f", trained{trained_against(attack)}" if trained_against(attack) else "") \
        + (f", {variant}" if variant else "")


def trained_against(attack: str | None) -> str:
    """Label suffix of a training-attack variant: "" for the paper's (or no attack), else
    " vs <attack>". The paper's numbers apply only where this is ""."""
    return "" if attack in (None, PAPER_TRAIN_ATTACK) else f" vs {attack}"


def group(rows: list[dict[str, Any]], policy: str | None = "sample", attack: str = "gaussian"
          ) -> dict[tuple, list[dict[str, Any]]]:
    """Per-seed rows by (algo, k_target, train_attack, variant, k, scenario), of one action
    choice (``policy``; None: all) and one attack kind."""
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        if (policy is None or r.get("policy", "sample") == policy) and \
                r.get("attack", "gaussian") == attack:
            groups[(r["algo"], r["k_target"], r.get("train_attack"), r.get("variant", ""),
                    r["k"], r["scenario"])].append(r)
    return groups


def cells(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows of ``summary.json``: one per (algo, k_target, train_attack, variant, k,
    scenario, policy), each metric's mean over seeds with the 95% Student-t interval across seeds in
    ``*_ci95`` (None for one seed), the per-seed values in ``per_seed`` and the seeds' training
    times."""
    out = []
    for policy, attack in sorted({(r.get("policy", "sample"), r.get("attack", "gaussian"))
                                  for r in rows}):
        for (algo, kt, atk, var, k, sc), g in group(rows, policy, attack).items():
            g = sorted(g, key=lambda r: r["seed"])
            cell_row = {"algo": algo, "k_target": kt, "train_attack": atk, "variant": var, "k": k,
                        "scenario": sc, "attack": attack, "target": TARGET_OF[sc],
                        "policy": policy, "seeds": [r["seed"] for r in g],
                        "episodes_per_seed": sorted({r["episodes"] for r in g}),
                        "per_seed": {}}
            for name in FIELDS + ("episode_length",):
                values = [r[name] for r in g]
                mean, half = stats.t_interval(values)
                cell_row[name] = mean
                cell_row[name + "_ci95"] = None if math.isnan(half) else half
                cell_row["per_seed"][name] = values
            cell_row["train_wall_s"] = [r.get("train_wall_s") for r in g]
            if "settings" in g[0]:  # shared by the row's runs (shared_settings)
                cell_row["settings"] = g[0]["settings"]
            out.append(cell_row)
    return out


def timing_table(rows: list[dict[str, Any]]) -> str:
    lines = ["| run | env steps | training wall time [s] | env steps/s |", "|---|---|---|---|"]
    seen = set()
    for r in rows:
        if r["run"] in seen:
            continue
        seen.add(r["run"])
        if r.get("same_as"):
            lines.append(f"| {r['run']} | {r['train_env_steps']:,} | not trained: a copy of "
                         f"{r['same_as']} (identical) | – |")
            continue
        if r.get("train_wall_s") is None:
            continue
        lines.append(f"| {r['run']} | {r['train_env_steps']:,} | {r['train_wall_s']:.0f} | "
                     f"{r['train_steps_per_s']:,.0f} |")
    return "\n".join(lines)
