"""Held-out evaluation under the temporally coupled gradient attack: MAD with ``attack_drift``
D (each observed vehicle's perturbation moving at most D K sigma per decision, inside the box
K sigma) beside the per-decision MAD, at K = 5 on the first / second straight / every AV.

    python docs/probes/coupled.py OUT.json RUN ... [--drift D] [--greedy]   # D: 0.2 by default

1,000 episodes per cell, sampled (and greedy with ``--greedy``), evaluation seed 0; nothing is
written to the run folders (the coupled rows are evaluations with overrides; the uncoupled
ones are read from, or cached in, the runs' eval_mad_k5_*.json). OUT.json: a row per run and
action choice, and mean ± t across the runs of each learner (the run's name before ``_s``).
"""

from __future__ import annotations

import json
import sys

import numpy as np

from camappo import stats
from camappo.experiments.evaluate import evaluate_run
from camappo.scenario import COUPLED_DRIFT

SCENARIOS = ("attack-first", "attack-second", "attack-all")


def main(out: str, runs: list[str], drift: float, policies) -> None:
    rows = []
    for run in runs:
        for policy in policies:
            row = {"run": run, "policy": policy, "drift": drift}
            for name, extra in (("mad", None), ("mad_coupled", {"attack_drift": drift})):
                res = evaluate_run(run, 5.0, 1000, policy, attack="mad", scenarios=SCENARIOS,
                                   overrides=extra)
                row[name] = {s: res["results"][s]["success_rate"] for s in SCENARIOS}
            rows.append(row)
            print(json.dumps(row), flush=True)
    learners = {}
    for row in rows:
        learners.setdefault((row["run"].rstrip("/").rsplit("_s", 1)[0], row["policy"]),
                            []).append(row)
    means = [{"learner": name, "policy": policy, "seeds": len(group),
              **{f"{kind}/{s}": stats.fmt_across(np.array([g[kind][s] for g in group]))
                 for kind in ("mad", "mad_coupled") for s in SCENARIOS}}
             for (name, policy), group in sorted(learners.items())]
    with open(out, "w") as f:
        json.dump({"runs": rows, "learners": means}, f, indent=1)


if __name__ == "__main__":
    args = sys.argv[1:]
    drift = float(args[args.index("--drift") + 1]) if "--drift" in args else COUPLED_DRIFT
    runs = [a for i, a in enumerate(args[1:], 1)
            if not a.startswith("--") and args[i - 1] != "--drift"]
    main(args[0], runs, drift, ("sample", "greedy") if "--greedy" in args else ("sample",))
