"""``camappo report DIR``: REPORT.md, summary.json and figures from a reproduction's run dirs.

Everything is read from ``DIR/trials/*`` (config.json, metrics.jsonl, eval_k*_sample.json), so
the report can be rebuilt at any time, also from a partly finished grid:

- Table 2: MAPPO (trained without noise) at K = 1 in the three scenarios;
- Tables 3-5: the four algorithms at K = 1, 3, 5 (Ad-MAPPO and CA-MAPPO trained at that K),
  mean ± 95% interval over seeds, each cell beside the paper's number;
- Fig. 3: MAPPO's success rate, speed and reward against N (observed vehicles), ideal scenario;
- Fig. 5: the speed of each AV over one episode, ideal and attacked, same initial state;
- Figs. 6 and 7: training reward and average speed against env steps, mean and band over seeds,
  one panel per K_target;
- the CA-MAPPO cells below a 0.70 success rate, and when each curriculum reached K_target;
- the wall time and env steps/s of the reproduction and of each trial;
- ``curves.json``: every run's learning curve (env steps, wall time, episode reward, speed,
  success, K per update).
"""

from __future__ import annotations

import glob
import json
import os
import re
from collections import Counter, defaultdict
from typing import Any

import numpy as np

from camappo import stats
from camappo.experiments.evaluate import evaluate_run, kept_evaluation
from camappo.experiments.rundir import eval_path
from camappo.experiments.summary import (
    ALGO_ORDER, FIELDS, PAPER_TRAIN_ATTACK, SCENARIO_ORDER, cell, cells, group, learner_label,
    learner_suffix, load_paper, rows_of, shared_settings, tell_apart, timing_table,
    trained_against, variant_of,
)
from camappo.scenario import COUPLED_DRIFT, EVAL_ATTACKS
from camappo.stats import fmt_rate
from camappo.util import atomic_write_text, markdown_table

PAPER_ALGOS = ("mappo", "maacktr", "ad-mappo", "ca-mappo")  # the paper's four, in its order

PAPER_TABLES = {"table2_k1": 1.0, "table3_k1": 1.0, "table4_k3": 3.0, "table5_k5": 5.0}
CELLS = ("Cells: mean over seeds ± the 95% Student-t interval across seeds (\"—\" where one "
         "seed gives no spread), then the paper's number.")
NAMES = {"success_rate": "success rate", "avg_speed": "avg. speed [m/s]",
         "avg_reward": "avg. reward", "collision_rate": "collision rate"}


def load_trials(out: str) -> list[dict[str, Any]]:
    trials = []
    for run_dir in sorted(glob.glob(os.path.join(out, "trials", "*"))):
        cfg_path = os.path.join(run_dir, "config.json")
        if not os.path.exists(cfg_path):
            continue
        with open(cfg_path) as f:
            conf = json.load(f)
        metrics = []
        path = os.path.join(run_dir, "metrics.jsonl")
        if os.path.exists(path):
            with open(path) as f:
                metrics = [json.loads(line) for line in f if line.strip()]
        evals = []
        for e in sorted(glob.glob(os.path.join(run_dir, "eval_*k*_*.json"))):
            with open(e) as f:
                record = json.load(f)
            if "weights" not in record:  # the run's kept policy (not ``--weights last``)
                evals.append(record)
        # Fig. 3's sweep runs are named ..._n<N>_s<seed> (reproduce.Trial.name): their budget is
        # the sweep's, so they stay out of the tables and curves of the main grid
        trials.append({"dir": run_dir, "conf": conf, "metrics": metrics, "evals": evals,
                       "obs_vehicles": conf["scenario"]["obs_vehicles"],
                       "sweep": re.search(r"_n\d+_s\d+$", os.path.basename(run_dir)) is not None})
    return trials


def table(rows, k: float, algos, paper_cells: dict[str, Any], policy: str = "sample",
          ceiling: dict[str, Any] | None = None) -> str:
    """One of Tables 2-5 for one action choice; ``ceiling`` (the planner's result) is its first
    row, the same in every scenario (the attacks do not reach it)."""
    groups = group(rows, policy)
    body = []
    if ceiling is not None:
        p = ceiling["planner"]
        label = f"mpc planner, true state ({p['n_plans']} plans x {p['horizon']})"
        values = [fmt_rate(ceiling[f], ceiling[f + "_ci95_lo"], ceiling[f + "_ci95_hi"])
                  if f + "_ci95_lo" in ceiling else stats.fmt(ceiling[f], ceiling[f + "_ci95"])
                  for f in FIELDS]
        body.append([label, "every scenario (unattacked by construction)", "–", *values])
    attacks = sorted({key[2] for key in groups if key[2] is not None}, key=lambda a: (
        a != PAPER_TRAIN_ATTACK, a))
    variants = sorted({key[3] for key in groups})  # "" (the paper's learner) first
    for algo, kt in algos:
        for atk in ([None] if kt is None else attacks):
            for var in variants:
                for sc in SCENARIO_ORDER[:3]:  # the paper's three test scenarios
                    g = groups.get((algo, kt, atk, var, k, sc))
                    if not g:
                        continue
                    # the paper's numbers stand beside the paper's learner only
                    ref = ({} if trained_against(atk) or var
                           else paper_cells.get(algo, {}).get(sc, {}))
                    cells = [cell([r[f] for r in g], ref.get(f)) for f in FIELDS]
                    body.append([learner_label(algo, kt, atk, var), sc, len(g), *cells])
    return "\n".join(markdown_table(["algorithm", "scenario", "seeds"]
                                    + [NAMES[f] for f in FIELDS], body))


def robustness_tables(rows) -> list[str]:
    """Markdown lines: per action choice and K, each learner's success rate under every attack
    kind in every attacked scenario (mean ± t interval across seeds), and the worst case: per
    seed the lowest success over the kinds (the attacker picks the strongest attack against
    each trained policy), then its mean ± t across seeds, with the kind that is worst on
    average. Empty unless more than one attack kind was evaluated."""
    kinds = [a for a in EVAL_ATTACKS if any(r.get("attack", "gaussian") == a for r in rows)]
    if len(kinds) < 2:
        return []
    lines = ["## Robustness: success rate under each attack", "",
             "The bounded attacks perturb x, y, vx, vy of the attacked AVs' observations within "
             "K · σ per feature (σ = 10 m, 1 m, 2 m/s, 0.2 m/s); gaussian is the paper's Eq. 13 "
             "(unbounded). mad: projected sign-gradient ascent on the KL divergence between the "
             "victim's clean and attacked action distributions; critic: descent on the victim "
             "critic's value; learned: a trained adversary's choice of action, reached by the "
             "same ascent (with greedy actions, an adversary trained against the greedy "
             "victim). The faults that persist: correlated (AR(1) over decisions with Eq. 13's "
             "marginal), bias (one draw per episode), missing (detections absent in runs), "
             "stale (the observation of some decisions ago): the scenario's fields say how "
             "much. -coupled: the adaptive kind with each vehicle's perturbation starting "
             f"from the last decision's and moving at most {COUPLED_DRIFT:g} K σ per decision. "
             "-unshared: the adaptive kind on the rows of vehicles no teammate observes only "
             "(what a V2V cross-check cannot see). Cells: mean over seeds ± the 95% t interval "
             "across seeds. Worst case: "
             "the lowest success over the kinds evaluated (–: not evaluated) per seed, averaged, "
             "after the kind that is worst on average. summary.json has the collision rates and "
             "speeds.", ""]
    targets = [s for s in SCENARIO_ORDER[1:] if any(r["scenario"] == s and r.get(
        "attack", "gaussian") != "gaussian" for r in rows)]
    learners = sorted({(r["algo"], r["k_target"], r.get("train_attack"), r.get("variant", ""))
                       for r in rows},
                      key=lambda t: (ALGO_ORDER.index(t[0]) if t[0] in ALGO_ORDER else 99,
                                     t[1] or 0.0, t[2] or "", t[3]))
    for policy in ("sample", "greedy"):
        by_kind = {a: group(rows, policy, a) for a in kinds}
        ks = sorted({key[4] for g in by_kind.values() for key in g}, reverse=True)
        for k in ks:
            body = []
            for algo, kt, atk, var in learners:
                label = learner_label(algo, kt, atk, var)
                ideal = by_kind["gaussian"].get((algo, kt, atk, var, k, "ideal"), []) \
                    if "gaussian" in by_kind else []
                for sc in targets:
                    per_kind = {a: {r["seed"]: r["success_rate"] for r in
                                    by_kind[a].get((algo, kt, atk, var, k, sc), [])}
                                for a in kinds}
                    if not any(per_kind.values()):
                        continue
                    # over the kinds evaluated for this cell (a learned adversary may exist for
                    # some runs and targets only), on the seeds that have all of them
                    per_kind = {a: v for a, v in per_kind.items() if v}
                    seeds = sorted(set.intersection(*(set(v) for v in per_kind.values())))
                    worst = "–"
                    if seeds:
                        means = {a: np.mean([v[s] for s in seeds]) for a, v in per_kind.items()}
                        worst = f"{min(means, key=means.get)} " + stats.fmt_across(
                            [min(v[s] for v in per_kind.values()) for s in seeds])
                    cells = [stats.fmt_across(list(per_kind[a].values())) if a in per_kind
                             else "–" for a in kinds]
                    body.append([label, sc, stats.fmt_across([r["success_rate"] for r in ideal])
                                 if ideal else "–", *cells, worst])
            if body:
                how = "sampled" if policy == "sample" else "greedy"
                lines += [f"### K = {k:g} ({how} actions)", ""] + markdown_table(
                    ["algorithm", "scenario", "ideal", *kinds, "worst case"], body) + [""]
    return lines


def curves(trials, metric: str):
    """{(algo, k_target): (env_steps, [seeds x points])} of the main grid (not the sweep)."""
    out: dict[tuple, list] = defaultdict(list)
    for t in trials:
        if t["sweep"] or not t["metrics"]:
            continue
        tr = t["conf"]["train"]
        label = tr["algo"]
        if tr["k_target"] is not None:
            label += trained_against(tr.get("train_attack"))
        variant = variant_of(tr)
        label += f", {variant}" if variant else ""
        out[(label, tr["k_target"])].append(
            (np.array([m["env_steps"] for m in t["metrics"]]),
             np.array([m[metric] for m in t["metrics"]])))
    result = {}
    for key, series in out.items():
        n = min(len(x) for x, _ in series)
        result[key] = (series[0][0][:n], np.stack([y[:n] for _, y in series]))
    return result


def smooth(y, width: int = 10):
    if y.shape[-1] < width:
        return y
    kernel = np.ones(width) / width
    return np.stack([np.convolve(row, kernel, mode="valid") for row in np.atleast_2d(y)])


def plot_curves(trials, metric: str, ylabel: str, path: str, k_targets) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = curves(trials, metric)
    if not data:
        return False
    k_targets = sorted({kt for (_, kt) in data if kt is not None}) or [None]
    fig, axes = plt.subplots(1, len(k_targets), figsize=(5 * len(k_targets), 3.6), squeeze=False)
    for ax, kt in zip(axes[0], k_targets):
        for (algo, akt), (x, ys) in sorted(data.items(), key=lambda kv: (
                ALGO_ORDER.index(re.split(r"[ ,]", kv[0][0])[0]), kv[0][0])):
            if akt not in (None, kt):
                continue
            ys = smooth(ys)
            xs = x[len(x) - ys.shape[1]:]
            mean = ys.mean(0)
            ax.plot(xs, mean, label=algo)
            if ys.shape[0] > 1:
                ax.fill_between(xs, ys.min(0), ys.max(0), alpha=0.2)
        ax.set_title("K_target = " + ("-" if kt is None else f"{kt:g}"))
        ax.set_xlabel("env steps")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_obs_sweep(trials, path: str) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points, steps = {}, {}
    # sweep runs first; a main-grid MAPPO run stands in for an N the sweep lacks (older grids
    # without a sweep run at N = 8), and the title then says its budget differs
    for t in sorted(trials, key=lambda t: not t["sweep"]):
        tr = t["conf"]["train"]
        if tr["algo"] != "mappo" or not t["evals"] or t["obs_vehicles"] in points:
            continue
        with_ideal = [e for e in t["evals"] if "ideal" in e["results"]]
        if not with_ideal:
            continue
        points[t["obs_vehicles"]] = min(with_ideal, key=lambda e: e["k"])["results"]["ideal"]
        steps[t["obs_vehicles"]] = tr["ppo"]["total_env_steps"]
    if len(points) < 2:
        return False
    ns = sorted(points)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, (field, label) in zip(axes, (("success_rate", "success rate"),
                                         ("avg_speed", "avg. speed [m/s]"),
                                         ("avg_reward", "avg. reward"))):
        ax.errorbar(ns, [points[n][field] for n in ns],
                    yerr=[points[n][field + "_ci95"] for n in ns], marker="o", capsize=3)
        ax.set_xlabel("N (observed vehicles)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    common = Counter(steps.values()).most_common(1)[0][0]
    odd = "".join(f"; N = {n}: {steps[n]:,} env steps" for n in ns if steps[n] != common)
    fig.suptitle(f"MAPPO, ideal scenario (Fig. 3)" +
                 (f" — budgets differ: {common:,} env steps{odd}" if odd else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_speed_trajectories(trials, path: str, k: float) -> bool:
    """Fig. 5: each AV's speed over one episode of the MAPPO run (first seed, N = 8)."""
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from camappo.experiments import evaluate as ev
    from camappo.experiments.evaluate import eval_scenario
    from camappo.experiments.render import episode_trace
    from camappo.experiments.rundir import load_policy

    runs = [t for t in trials if t["conf"]["train"]["algo"] in ("mappo", "ca-mappo")
            and not t["sweep"]
            and os.path.exists(os.path.join(t["dir"], "policy.msgpack"))]
    runs.sort(key=lambda t: (t["conf"]["train"]["algo"] != "mappo", t["conf"]["train"]["seed"]))
    if not runs:
        return False
    run = runs[0]
    net, params, conf = load_policy(run["dir"])
    base = ev.scenario_of(conf)
    key = jax.random.fold_in(ev.eval_key(0), 5)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4), sharey=True)
    for ax, name in zip(axes, SCENARIO_ORDER):
        sc = eval_scenario(base, name, k)
        trace, outcome = episode_trace(net, params, sc, key)
        speeds = np.array([np.asarray(s.traffic.speed)[: sc.max_avs] for s, _ in trace])
        present = np.asarray(trace[0][0].traffic.present)[: sc.max_avs]
        attacked = np.asarray(trace[0][0].attacked)
        t = np.arange(len(trace)) / sc.policy_frequency
        for i in np.flatnonzero(present):
            style = "--" if attacked[i] and name != "ideal" else "-"
            ax.plot(t, speeds[:, i], style, label=f"AV {i}" + (" (attacked)" if style == "--" else ""))
        ax.set_title(f"{name}" + ("" if name == "ideal" else f", K = {k:g}") + f": {outcome}")
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("speed [m/s]")
    axes[-1].legend(fontsize=7)
    fig.suptitle(f"{conf['train']['algo']} seed {conf['train']['seed']}: one episode, same "
                 "initial state (Fig. 5)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


ROBUST_SUCCESS = 0.70  # the success rate a robust learner should keep in every cell


def robustness_check(rows, threshold: float = ROBUST_SUCCESS) -> list[str]:
    """Markdown lines: every CA-MAPPO cell (K_target, training attack, evaluation K, scenario)
    whose mean success rate over seeds is below ``threshold``, or a line saying none is."""
    groups = group(rows)
    short, cells, table_cells, table_short = [], 0, 0, 0
    for (algo, kt, atk, var, k, sc), g in sorted(groups.items(), key=lambda kv: str(kv[0])):
        if algo != "ca-mappo":
            continue
        cells += 1
        in_table = kt == k  # Tables 3-5 test each K_target at its own K
        table_cells += in_table
        mean = sum(r["success_rate"] for r in g) / len(g)
        if mean < threshold:
            table_short += in_table
            who = learner_suffix(atk, var)
            where = " (a cell of the paper's tables)" if in_table else ""
            short.append(f"- K_target {kt:g}{who}, evaluated at K = {k:g}, {sc}: "
                         f"{mean:.2f} ({len(g)} seed{'' if len(g) == 1 else 's'}){where}")
    if not cells:
        return []
    head = [f"## CA-MAPPO against the {threshold:.2f} success bar", ""]
    if not short:
        return head + [f"All {cells} CA-MAPPO cells reach a mean success rate of at least "
                       f"{threshold:.2f}.", ""]
    tables = (f" ({table_short} of the {table_cells} that the paper's tables hold, K_target = "
              "the evaluated K)" if table_cells else "")
    return head + [f"{len(short)} of {cells} CA-MAPPO cells fall short{tables} (mean over "
                   "seeds):", ""] \
        + short + ["", "The README's \"Results\" section discusses why (for the runs of "
                   "`results/`; `benchmarks/diagnose_crashes.py` shows where a run crashes).", ""]


def config_text(name: str | None) -> str:
    """" The PPO family trained with the configuration ..." for a preset's line ("" for the
    paper's method)."""
    from camappo.configs import CONFIGS

    named = CONFIGS.get(name or "paper")
    if named is None or not (named.options or named.run):
        return ""
    options = " ".join(f"--hp {o}" for o in named.options + named.run)
    return (f" The PPO family trained with the options of the configuration `{name}` "
            f"(`{options}`: beyond the paper's method and training reward; MAACKTR has none).")


def curriculum_lines(trials) -> list[str]:
    """Markdown lines: when each CA-MAPPO run's curriculum reached K_target (from the K that
    metrics.jsonl logs per update), and where it could not move at all (K0 = K_target: the run
    trains exactly as Ad-MAPPO does, same keys, so its rows equal Ad-MAPPO's)."""
    groups = defaultdict(list)
    for t in trials:
        c = t["conf"]["train"]
        if c["algo"] != "ca-mappo" or not t["metrics"] or t["sweep"]:
            continue
        # K0 as config.json records it (older runs wrote null for the defaults: then the K of
        # the first update, which precedes the first test)
        k0 = (c.get("curriculum") or {}).get("k0", t["metrics"][0]["k"])
        reached = next((m["env_steps"] for m in t["metrics"] if m["k"] >= c["k_target"]), None)
        groups[(c["k_target"], c.get("train_attack", PAPER_TRAIN_ATTACK),
                variant_of(c))].append(
            (k0, reached, t["metrics"][-1]["env_steps"]))
    if not groups:
        return []
    body = []
    for (kt, atk, var), runs in sorted(groups.items(), key=lambda kv: str(kv[0])):
        label = f"{kt:g}{learner_suffix(atk, var)}"
        steps = ", ".join("not reached" if r is None else f"{r:,}" for _, r, _ in runs)
        start = sorted({k0 for k0, _, _ in runs})
        note = ("K0 = K_target: the curriculum cannot move; each run trains exactly as "
                "Ad-MAPPO's of the same seed (a grid with that Ad-MAPPO run copies it instead "
                "of training it again)" if all(k0 >= kt for k0, _, _ in runs) else "")
        body.append([label, len(runs), ", ".join(f"{k:g}" for k in start),
                     f"{steps} (of {runs[0][2]:,})", note])
    return ["## CA-MAPPO's curriculum", ""] + markdown_table(
        ["K_target", "seeds", "K at the start", "env steps until K = K_target (per seed)",
         "note"], body) + [""]


def curriculum_effect_lines(rows) -> list[str]:
    """Markdown lines: does the curriculum help? Per action choice, K_target, training attack,
    K and scenario, CA-MAPPO's success minus Ad-MAPPO's of the same seed (the same training
    stream and evaluation episodes: paired), mean ± the t interval across those seeds."""
    out = []
    for policy in ("sample", "greedy"):
        groups = group(rows, policy)
        for (algo, kt, atk, var, k, sc), ca in sorted(groups.items(), key=lambda kv: str(kv[0])):
            ad = groups.get(("ad-mappo", kt, atk, var, k, sc))
            if algo != "ca-mappo" or not ad:
                continue
            by_seed = {r["seed"]: r["success_rate"] for r in ad}
            diff = [r["success_rate"] - by_seed[r["seed"]] for r in ca if r["seed"] in by_seed]
            if diff:
                label = f"{kt:g}{learner_suffix(atk, var)}"
                out.append([label, f"{k:g}", sc, policy, len(diff),
                            stats.fmt_across(diff, digits=3)])
    if not out:
        return []
    return ["## Does the curriculum help? CA-MAPPO minus Ad-MAPPO", "",
            "Success rate of CA-MAPPO minus Ad-MAPPO's of the same seed (paired), mean ± the "
            "95% t interval across seeds.", ""] + markdown_table(
        ["K_target", "eval K", "scenario", "actions", "seeds", "CA-MAPPO − Ad-MAPPO"], out) + [""]


def tables_lines(rows, paper: dict[str, Any], ceiling: dict[str, Any] | None = None
                 ) -> list[str]:
    """Markdown lines: Table 2 and Tables 3-5 (the four algorithms at each K the rows have, beside
    the paper's numbers; any other K as a table of its own), per action choice in the rows."""
    ks = sorted({r["k"] for r in rows})
    lines: list[str] = []
    policies = [p for p in ("sample", "greedy") if any(r.get("policy", "sample") == p
                                                       for r in rows)]
    how = {"sample": "actions sampled from the policy", "greedy": "greedy actions (argmax)"}
    for policy in policies:
        suffix = f" ({how[policy]})"
        if any(r["k"] == 1.0 and r["algo"] == "mappo" and r.get("policy", "sample") == policy
               for r in rows):
            lines += ["## Table 2: MAPPO trained without noise, tested at K = 1" + suffix, "",
                      table(rows, 1.0, [("mappo", None)], paper.get("table2_k1", {}), policy,
                            ceiling), ""]
        for name, k in PAPER_TABLES.items():
            if name == "table2_k1" or k not in ks:
                continue
            algos = [("mappo", None), ("maacktr", None), ("ad-mappo", k), ("ca-mappo", k)]
            extra = [(a, kt) for a in ALGO_ORDER if a not in PAPER_ALGOS  # hardened runs
                     for kt in sorted({r["k_target"] for r in rows if r["algo"] == a},
                                      key=lambda v: v or 0)]
            more = ", and the defences" if extra else ""
            lines += [f"## Table {name[5]}: the four algorithms at K = {k:g}{more}" + suffix, "",
                      table(rows, k, algos + extra, paper.get(name, {}), policy, ceiling), ""]
        for k in ks:
            if k not in PAPER_TABLES.values():
                algos = [(a, kt) for a in ALGO_ORDER for kt in sorted(
                    {r["k_target"] for r in rows if r["algo"] == a}, key=lambda v: v or 0)]
                lines += [f"## K = {k:g}" + suffix, "", table(rows, k, algos, {}, policy,
                                                             ceiling), ""]
    return lines


def summarize(run_dirs: list[str], k: float, out: str, episodes: int = 1000,
              policies: tuple[str, ...] = ("sample", "greedy"), progress: bool = True
              ) -> list[dict[str, Any]]:
    """Evaluate finished run directories (any, not only a reproduction's) at K and write
    ``out/runs.json`` (per seed), ``out/summary.json`` (cells over seeds) and ``out/summary.md``
    (the same tables as REPORT.md, and the training times)."""
    per_run: list[tuple[dict[str, Any], list[dict[str, Any]]]] = []
    for run_dir in run_dirs:
        if not os.path.exists(os.path.join(run_dir, "policy.msgpack")):
            if progress:
                print(f"skip {run_dir}: not finished (no policy.msgpack)")
            continue
        with open(os.path.join(run_dir, "config.json")) as f:
            conf = json.load(f)
        per_run.append(({**conf["train"], "scenario": conf.get("scenario")}, []))
        rows = per_run[-1][1]
        for policy in policies:
            evaluation = evaluate_run(run_dir, k, episodes, policy)
            rows.extend(rows_of(run_dir, evaluation))
            if progress:
                print(f"{run_dir} ({policy}): " + ", ".join(
                    f"{s} {r['success_rate']:.3f}" for s, r in evaluation["results"].items()))
            # evaluations under the other attack kinds kept in the run directory (camappo
            # evaluate --attack KIND) are summarised too; they are never run here
            for kind in (a for a in EVAL_ATTACKS if a != "gaussian"):
                # evaluate_run's own episodes and seed (0): the same initial states
                kept = kept_evaluation(eval_path(run_dir, k, policy, kind), episodes)
                if kept:
                    rows.extend(rows_of(run_dir, kept))
    tell_apart(per_run)  # runs of other settings under one label stay apart
    beside = shared_settings(per_run)
    rows = [row for _, own in per_run for row in own]
    os.makedirs(out, exist_ok=True)
    atomic_write_text(os.path.join(out, "runs.json"), json.dumps(rows, indent=2) + "\n")
    atomic_write_text(os.path.join(out, "summary.json"), json.dumps(cells(rows), indent=2) + "\n")
    lines = [CELLS, ""]
    if beside:  # what the labels leave out: settings all runs of a row share
        lines += ["Settings beside the defaults that every run of a row shares:", ""] \
            + beside + [""]
    lines += tables_lines(rows, load_paper()) + robustness_tables(rows) \
        + ["## Time", "", timing_table(rows), ""]
    atomic_write_text(os.path.join(out, "summary.md"), "\n".join(lines))
    return rows


def report(out: str, progress: bool = True) -> str:
    trials = load_trials(out)
    paper = load_paper()
    preset_path = os.path.join(out, "preset.json")
    preset = None
    if os.path.exists(preset_path):
        with open(preset_path) as f:
            preset = json.load(f)
    rows = []
    for t in trials:
        if t["sweep"]:
            continue
        for e in t["evals"]:
            # a trial reused from another preset (the paper grid's in results) may carry
            # evaluations at other K: the report holds its own preset's K only
            if preset is None or e["k"] in preset["eval_ks"]:
                rows.extend(rows_of(t["dir"], e))
    # summary.json: one row per cell, mean over seeds with t intervals; runs.json: per seed
    atomic_write_text(os.path.join(out, "summary.json"),
                      json.dumps(cells(rows), indent=2) + "\n")
    atomic_write_text(os.path.join(out, "runs.json"), json.dumps(rows, indent=2) + "\n")
    ceiling = None
    if os.path.exists(os.path.join(out, "mpc.json")):
        with open(os.path.join(out, "mpc.json")) as f:
            ceiling = json.load(f)
    # The learning curves behind Figs. 6 and 7, per run, in a small file that can be committed.
    fields = ("env_steps", "wall_s", "episode_return", "episode_avg_speed", "episode_success", "k")
    curve_data = {os.path.basename(t["dir"]): {f: [m.get(f) for m in t["metrics"]] for f in fields}
                  for t in trials if t["metrics"]}
    atomic_write_text(os.path.join(out, "curves.json"), json.dumps(curve_data) + "\n")
    lines = [f"# Reproduction report: `{out}`", ""]
    if preset is not None:
        attacks = ", ".join(("gaussian",) + tuple(preset.get("attacks", ())))
        from camappo.configs import DEFENCE, GATE

        parts = []
        if "defence" in preset["algos"]:
            parts.append(f"the defence of `camappo.configs` (a base learner of "
                         f"{DEFENCE.base.total_env_steps:,} env steps, then "
                         f"{len(DEFENCE.rounds)} hardening rounds of {DEFENCE.round_steps:,}; "
                         "the rows are its last round's)")
        if "gate" in preset["algos"]:
            parts.append(f"the gate of `camappo.configs` (its fast {GATE.fast.algo} and robust "
                         f"{GATE.robust.algo} of {GATE.fast.total_env_steps:,} and "
                         f"{GATE.robust.total_env_steps:,} env steps, at {GATE.threshold:g} sigma, "
                         "on repaired rows)")
        if "paper" in preset["algos"]:
            parts.append("the paper's CA-MAPPO (`camappo.configs`' `paper`)")
        if set(preset["algos"]) - {"defence", "gate", "paper"}:
            parts.append(f"{preset['ppo_steps']:,} env steps (PPO family)"
                         + (f", {preset['acktr_steps']:,} (MAACKTR)"
                            if "maacktr" in preset["algos"] else ""))
        budget = "; ".join(parts) + "." + (config_text(preset.get("config")) if set(
            preset["algos"]) - {"defence", "gate", "paper"} else "")
        attack_ks = ", ".join(f"{k:g}" for k in preset.get("attack_ks") or preset["eval_ks"])
        if preset.get("attack_ks"):
            budget += f" The attacks besides the paper's noise at K = {attack_ks} only."
        if preset.get("baseline_attacks") is not None:
            budget += (f" The trials that are no defence: at K = {attack_ks} under gaussian, "
                       f"{', '.join(preset['baseline_attacks'])}.")
        lines += [f"Preset `{preset['name']}`: seeds {preset['seeds']}, evaluated at K = "
                  f"{', '.join(f'{k:g}' for k in preset['eval_ks'])} under {attacks}, "
                  f"{preset['episodes']} evaluation episodes per scenario, K and seed (keys "
                  f"disjoint from training's), " + budget
                  + ("" if preset.get("traffic", "paper") == "paper" else
                     f" Traffic: `{preset['traffic']}` (trained and evaluated in it)."), ""]
    lines += [CELLS + (" The planner row (`camappo plan`, one evaluation stream, Wilson "
                       "intervals) is the ceiling: it acts on the true state, so the attacks do "
                       "not reach it." if os.path.exists(os.path.join(out, "mpc.json")) else ""),
              ""]
    ks = sorted({r["k"] for r in rows})
    lines += tables_lines(rows, paper, ceiling)
    lines += robustness_tables(rows)
    lines += robustness_check(rows)
    lines += curriculum_lines(trials)
    lines += curriculum_effect_lines(rows)
    figures = []
    if plot_curves(trials, "episode_return", "training episode reward",
                   os.path.join(out, "fig6_reward.png"), None):
        figures.append(("Fig. 6: training reward", "fig6_reward.png"))
    if plot_curves(trials, "episode_avg_speed", "training avg. speed [m/s]",
                   os.path.join(out, "fig7_speed.png"), None):
        figures.append(("Fig. 7: training average speed", "fig7_speed.png"))
    if plot_obs_sweep(trials, os.path.join(out, "fig3_obs_sweep.png")):
        figures.append(("Fig. 3: MAPPO against N", "fig3_obs_sweep.png"))
    if ks and plot_speed_trajectories(trials, os.path.join(out, "fig5_speeds.png"), max(ks)):
        figures.append(("Fig. 5: AV speeds over one episode", "fig5_speeds.png"))
    for title, png in figures:
        lines += [f"## {title}", "", f"![{title}]({png})", ""]
    lines += ["## Time", ""]
    timing_path = os.path.join(out, "timing.json")
    if os.path.exists(timing_path):
        with open(timing_path) as f:
            timing = json.load(f)
        invocations = timing.get("invocations", [])
        total = sum(s["wall_s"] for s in invocations)
        parallel = [s for s in invocations if s.get("jobs", 1) > 1]
        lines += [f"Reproduction wall time: {total:,.0f} s over {len(invocations)} "
                  "invocation(s) of the command (a resumed one counts only its own time)."
                  + (" Trials at a time per invocation: "
                     f"{', '.join(str(s.get('jobs', 1)) for s in invocations)} (each pinned to "
                     "its share of the cores), so the trials' own times below overlap."
                     if parallel else ""), ""]
    done = []
    for t in trials:
        path = os.path.join(t["dir"], "done.json")
        if os.path.exists(path):
            with open(path) as f:
                done.append(json.load(f)["wall_s"])
    if done:
        lines += [f"Sum of the {len(done)} finished trials' own times (training and evaluation, "
                  f"whichever reproduction ran them): {sum(done):,.0f} s "
                  f"({sum(done) / 3600:.2f} h).", ""]
    trial_rows = []
    for t in trials:
        if t["evals"]:
            trial_rows.extend(rows_of(t["dir"], t["evals"][0])[:1])
    lines += [timing_table(trial_rows), ""]
    failures_path = os.path.join(out, "failures.json")
    if os.path.exists(failures_path):
        with open(failures_path) as f:
            failures = json.load(f)
        if failures:
            lines += ["## Failed trials", ""] + [f"- `{k}`: {v}" for k, v in failures.items()]
            lines.append("")
    text = "\n".join(lines)
    atomic_write_text(os.path.join(out, "REPORT.md"), text)
    if progress:
        print(f"wrote {out}/REPORT.md, {out}/summary.json, {out}/runs.json and {len(figures)} "
              "figures")
    return text
