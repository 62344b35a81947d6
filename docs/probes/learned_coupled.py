"""The learned attack (second straight, K = 5) with its actor coupled in time (the suite's
``learned-coupled``) beside the plain one, on the defence (sampled and greedy) and the gates of
results/probes/gate (sampled), 1,000 episodes each; the directors are the runs' own (trained
uncoupled). Writes OUT.json.

    python docs/probes/learned_coupled.py OUT.json
"""

import json
import sys

from camappo.experiments.evaluate import evaluate_run

rows = []
runs = ([(f"results/robustness/trials/defence_s{s}", p) for s in range(3)
         for p in ("sample", "greedy")]
        + [(f"runs/gate/mappo_bias_s{s}", "sample") for s in range(3)])
for run, pol in runs:
    rate = {}
    for name, kind in (("learned", "learned"), ("learned_coupled", "learned-coupled")):
        res = evaluate_run(run, 5.0, 1000, pol, attack=kind, scenarios=("attack-second",))
        rate[name] = res["results"]["attack-second"]["success_rate"]
    rows.append({"run": run, "policy": pol, **rate})
    print(rows[-1], flush=True)
json.dump(rows, open(sys.argv[1], "w"), indent=1)
