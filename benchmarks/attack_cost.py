"""Evaluation cost of each attack kind: 1,000 episodes of one trained run in one scenario.

    python benchmarks/attack_cost.py RUN_DIR [--episodes 1000] [--k 5]

Times one compiled call of the evaluator per kind and scenario (compilation excluded: each is
called once before it is timed) and prints a markdown table with the success rate it measured.
The adaptive kinds cost ``attack_steps`` gradient steps of the victim per decision; on the
scenarios that attack one AV they run on that AV's rows alone (``single_target``).
"""

from __future__ import annotations

import argparse
import time

import jax

from camappo.experiments import evaluate as ev
from camappo.experiments.evaluate import evaluator_input, run_evaluator
from camappo.experiments.rundir import load_policy
from camappo.scenario import ATTACK_KINDS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--k", type=float, default=5.0)
    args = p.parse_args()
    net, params, conf = load_policy(args.run_dir)
    base = ev.scenario_of(conf)
    print(f"| attack | scenario | seconds per {args.episodes} episodes | success |")
    print("|---|---|---|---|")
    for name in ("attack-first", "attack-all"):
        single = name in ev.SINGLE_TARGET
        evaluator = run_evaluator(net, args.episodes, base.horizon, single)
        inputs = evaluator_input(params, "sample")
        for kind in ATTACK_KINDS:
            sc = ev.eval_scenario(base, name, args.k, kind)
            jax.block_until_ready(evaluator(jax.random.key(0), inputs, sc))  # compile
            t0 = time.perf_counter()
            out = jax.block_until_ready(evaluator(jax.random.key(1), inputs, sc))
            print(f"| {kind} | {name} | {time.perf_counter() - t0:.1f} | "
                  f"{float(out['success'].mean()):.3f} |", flush=True)


if __name__ == "__main__":
    main()
