"""Held-out evaluation of committed policies under the persistent faults (camappo.sim.attack):
correlated noise, a bias, missing and stale detections, on one AV and on every AV, at K = 5.

    python docs/probes/faults.py OUT [RUN ...] [--greedy | --greedy-only] [--fusion]
                                 [--adaptive]
    python docs/probes/faults.py --join OUT OUT_A OUT_B   # one summary of several OUTs
    python docs/probes/faults.py --learned OUT   # adds the runs' learned-attack evaluations

Each RUN (default: the recommended CA-MAPPO and MAPPO of results/trials and the paper's
CA-MAPPO of results/paper/trials, 3 seeds each) is copied to OUT (its config and policy only)
and evaluated there on 1,000 episodes per scenario, sampled (and greedy with ``--greedy``); OUT/summary.json has
the rates per run and kind, and the mean ± t across seeds per learner. Evaluation keys are the
evaluator's (seed 0), disjoint from training. ``--fusion`` evaluates with cooperative
perception (``Scenario.v2v_fusion``); nothing is then kept in the run folders. A gated run
(``camappo gate``) is evaluated where it is (its parts are found from there). ``--adaptive``
adds the gradient attack (``mad``) and the same coupled in time (``mad_coupled``: the suite's
``mad-coupled``, each vehicle's perturbation moving at most ``COUPLED_DRIFT`` K sigma per
decision).
``--learned OUT`` adds to OUT/summary.json the sampled learned-attack success of each run
(``camappo evaluate RUN --attack learned --target T``, read from the runs' cached
eval_learned_k5_sample.json).
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import sys

import numpy as np

from camappo import stats
from camappo.experiments.evaluate import evaluate_run
from camappo.scenario import PERSISTENT_ATTACKS

SCENARIOS = ("attack-first", "attack-second", "attack-all")
DEFAULT = sorted(glob.glob("results/trials/ca-mappo_k5_vs-either-straight_s*")
                 + glob.glob("results/trials/mappo_s*")
                 + glob.glob("results/paper/trials/ca-mappo_k5_s*"))


ADAPTIVE = {"mad": "mad", "mad_coupled": "mad-coupled"}  # summary key: the suite's attack


def main(out: str, runs: list[str], policies=("sample",), fusion: bool = False,
         adaptive: bool = False) -> None:
    overrides = {"v2v_fusion": True} if fusion else None
    rows = []
    for run in runs:
        with open(os.path.join(run, "config.json")) as f:
            gated = json.load(f)["train"]["algo"] == "gate"
        dst = run
        if not gated:
            dst = os.path.join(out, os.path.relpath(run).replace(os.sep, "+"))
            os.makedirs(dst, exist_ok=True)
            for f in ("config.json", "policy.msgpack"):
                shutil.copy(os.path.join(run, f), dst)
        for policy in policies:
            base = evaluate_run(dst, 5.0, 1000, policy, scenarios=("ideal",) + SCENARIOS,
                                overrides=overrides)
            row = {"run": run, "policy": policy, "v2v_fusion": fusion,
                   "gaussian": {s: base["results"][s]["success_rate"] for s in base["results"]},
                   "ideal_speed": base["results"]["ideal"]["avg_speed"]}
            for kind in PERSISTENT_ATTACKS:
                res = evaluate_run(dst, 5.0, 1000, policy, attack=kind, scenarios=SCENARIOS,
                                   overrides=overrides)
                row[kind] = {s: res["results"][s]["success_rate"] for s in SCENARIOS}
            for name, kind in (ADAPTIVE.items() if adaptive else ()):
                res = evaluate_run(dst, 5.0, 1000, policy, attack=kind, scenarios=SCENARIOS,
                                   overrides=overrides)
                row[name] = {s: res["results"][s]["success_rate"] for s in SCENARIOS}
            rows.append(row)
            print(json.dumps(row), flush=True)
    write_summary(out, rows)


def add_learned(out: str) -> None:
    """OUT/summary.json with each sampled run's learned-attack rates (its cached evaluation)
    and their mean ± t per learner."""
    path = os.path.join(out, "summary.json")
    with open(path) as f:
        summary = json.load(f)
    rates = {}
    for row in summary["runs"]:
        done = os.path.join(row["run"], "eval_learned_k5_sample.json")
        if row["policy"] != "sample" or not os.path.exists(done):
            continue
        with open(done) as f:
            res = json.load(f)["results"]
        row["learned"] = {s: res[s]["success_rate"] for s in SCENARIOS if s in res}
        learner = row["run"].rstrip("/").rsplit("_s", 1)[0]
        for s, v in row["learned"].items():
            rates.setdefault((learner, s), []).append(v)
    for cell in summary["learners"]:
        if cell["policy"] == "sample":
            for (learner, s), v in rates.items():
                if learner == cell["learner"]:
                    cell[f"learned/{s}"] = stats.fmt_across(np.array(v))
    with open(path, "w") as f:
        json.dump(summary, f, indent=1)


def write_summary(out: str, rows: list[dict]) -> None:
    """OUT/summary.json: the runs' rows and, per learner and action choice, mean ± t across
    its seeds (rows of several OUT folders may be joined: ``--join OUT A B``)."""
    learners = {}
    for row in rows:
        learner = row["run"].rstrip("/").rsplit("_s", 1)[0]
        learners.setdefault((learner, row["policy"], row.get("v2v_fusion", False)),
                            []).append(row)
    means = []
    for (learner, policy, fusion), group in sorted(learners.items()):
        cell = {"learner": learner, "policy": policy, "v2v_fusion": fusion, "seeds": len(group)}
        for kind in ("gaussian",) + PERSISTENT_ATTACKS + tuple(ADAPTIVE):
            if not all(kind in g for g in group):
                continue
            for s in group[0][kind]:
                v = np.array([g[kind][s] for g in group])
                cell[f"{kind}/{s}"] = stats.fmt_across(v)
        if all("ideal_speed" in g for g in group):  # m/s, noise-free
            cell["ideal_speed"] = stats.fmt_across(np.array([g["ideal_speed"] for g in group]))
        means.append(cell)
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump({"runs": rows, "learners": means}, f, indent=1)


if __name__ == "__main__":
    if sys.argv[1] == "--learned":
        add_learned(sys.argv[2])
    elif sys.argv[1] == "--join":
        write_summary(sys.argv[2], [r for d in sys.argv[3:] for r in
                                    json.load(open(os.path.join(d, "summary.json")))["runs"]])
    else:
        flags = ("--greedy", "--greedy-only", "--fusion", "--adaptive")
        args = [a for a in sys.argv[2:] if a not in flags]
        main(sys.argv[1], args or DEFAULT,
             ("greedy",) if "--greedy-only" in sys.argv else
             ("sample", "greedy") if "--greedy" in sys.argv else ("sample",),
             "--fusion" in sys.argv, "--adaptive" in sys.argv)
