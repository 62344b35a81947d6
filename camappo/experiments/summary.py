"""Results from run directories: per-seed rows, cells over seeds (the evaluations themselves:
``camappo.experiments.evaluate.evaluate_run``, cached in each run directory).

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
from camappo.experiments.evaluate import TARGET_OF
from camappo.experiments.rundir import training_time
from camappo.experiments.train import TrainConfig
from camappo.scenario import PAPER_TRAIN_ATTACK, TEST_SCENARIOS
from camappo.util import markdown_table

FIELDS = ("success_rate", "avg_speed", "avg_reward", "collision_rate")
ALGO_ORDER = ("mappo", "maacktr", "ad-mappo", "ca-mappo", "atla", "gate")
SCENARIO_ORDER = tuple(TEST_SCENARIOS)
# The learner options that add to the paper's method (a training stage or a loss term), with
# their "off" value: a run with one of them on is another learner (``variant``), never averaged
# with, or compared to the paper beside, the runs without. obs_stack and lane_features change
# the policy's input.
METHOD_OPTIONS = {"smooth_coef": 0.0, "obs_stack": 1, "merge_weight": None,
                  "headway_weight": None, "lane_features": False, "lane_by_road": False}
# The run's options (TrainConfig) that choose which weights it keeps: a run with one on is
# another learner too.
RUN_OPTIONS = {"select_every": 0, "select_min_speed": 0.0, "select_score": "mean"}


def variant_of(train: dict[str, Any]) -> str:
    """The method and run options a run's ``config.json`` ("train") turned on, as
    "field=value, ..." ("" for the paper's learner; fields a config predates count as off), and
    a hardened run's ATLA round."""
    learner = train.get("acktr" if train.get("algo") == "maacktr" else "ppo") or {}
    options = [f"{name}={_shown(learner[name])}" for name, off in METHOD_OPTIONS.items()
               if learner.get(name, off) != off]
    options += [f"{name}={_shown(train[name])}" for name, off in RUN_OPTIONS.items()
                if train.get(name, off) != off]
    if train.get("algo") == "atla":  # a second round is another learner than the first
        options.append(f"hardening_round={train.get('hardening_round', 1)}")
        if train.get("population"):
            options.append(f"population={len(train['population'])}"
                           f"@{_shown(train.get('population_share', 0.0))}")
        if train.get("gaussian_share"):
            options.append(f"gaussian_share={_shown(train['gaussian_share'])}")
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
    from camappo.scenario import Scenario

    acktr = train.get("algo") == "maacktr"
    top = {f.name: f.default for f in dataclasses.fields(TrainConfig)
           if f.default is not dataclasses.MISSING}
    top.update(train)
    for name in ("seed", "ppo", "acktr", "curriculum", "victim", "scenario"):
        top.pop(name, None)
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
    if train["algo"] == "gate":  # trains nothing itself: the time is its two parts'
        parts = [training_time(os.path.join(run_dir, train[p])) for p in ("fast", "robust")]
        if all(t["train_wall_s"] is not None for t in parts):
            timing.update(train_env_steps=sum(t["train_env_steps"] for t in parts),
                          train_wall_s=sum(t["train_wall_s"] for t in parts),
                          train_parts_wall_s=[t["train_wall_s"] for t in parts])
    if config.get("same_as"):  # grids made before K0 = 0 copied a CA-MAPPO run that could not
        # move its curriculum (K0 = K_target) from its identical Ad-MAPPO twin: not trained
        timing.update(train_wall_s=None, train_steps_per_s=None, same_as=config["same_as"])
    rows = []
    traffic = config.get("scenario", {}).get("traffic", "paper")
    # runs trained in another traffic are another learner: never averaged with the paper's
    variant = ", ".join(v for v in (variant_of(train),
                                    "" if traffic == "paper" else f"traffic={traffic}") if v)
    for scenario, r in evaluation["results"].items():
        row = {"algo": train["algo"], "k_target": train["k_target"], "seed": train["seed"],
               "train_attack": (train.get("train_attack", PAPER_TRAIN_ATTACK)
                                if train["k_target"] is not None else None),
               "variant": variant, "scenario": scenario,
               "attack": evaluation.get("attack", "gaussian"),
               "target": TARGET_OF[scenario], "k": evaluation["k"], "episodes": r["episodes"],
               "policy": evaluation["policy"], "run": os.path.basename(os.path.normpath(run_dir)),
               "traffic": traffic}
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
    """A learner's name in tables: "ca-mappo (K_target 5), trained vs all, obs_stack=4"."""
    return (algo if k_target is None else f"{algo} (K_target {k_target:g})") \
        + learner_suffix(attack, variant)


def learner_suffix(attack: str | None = None, variant: str = "") -> str:
    """What sets a learner apart from the paper's: ", trained vs all, obs_stack=4"."""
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
                        "policy": policy, "traffic": g[0].get("traffic", "paper"),
                        "seeds": [r["seed"] for r in g],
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
    body = []
    seen = set()
    for r in rows:
        if r["run"] in seen:
            continue
        seen.add(r["run"])
        if r.get("same_as"):
            body.append([r["run"], f"{r['train_env_steps']:,}",
                         f"not trained: a copy of {r['same_as']} (identical)", "–"])
            continue
        if r.get("train_wall_s") is None:
            continue
        if r.get("train_parts_wall_s"):  # a gate: the sum of its two parts' times
            fast, robust = r["train_parts_wall_s"]
            body.append([r["run"], f"{r['train_env_steps']:,}",
                         f"{r['train_wall_s']:.0f} (fast {fast:.0f} + robust {robust:.0f})", "–"])
            continue
        body.append([r["run"], f"{r['train_env_steps']:,}", f"{r['train_wall_s']:.0f}",
                     f"{r['train_steps_per_s']:,.0f}"])
    return "\n".join(markdown_table(["run", "env steps", "training wall time [s]",
                                     "env steps/s"], body))
