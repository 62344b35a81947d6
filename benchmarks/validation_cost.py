"""Cost of one checkpoint-selection validation (``select_every``) of a results/ run, and
of one curriculum test of CA-MAPPO's.

    python benchmarks/validation_cost.py [--algo mappo] [--config NAME] [--repeats 3]

Builds the run of a named configuration (default ``recommended``, results/') in a temporary
folder,
without training, and times ``Run._validate`` on its initial network: the first call compiles,
the later ones are what each of a run's validations costs (256 sampled + 256 greedy episodes
of fixed length, so the network's quality does not change the time). With ``--algo ca-mappo``
also ``Run._test_reward``, the curriculum's test (every ``test_every`` updates). The
reference, measured in the same process: one training update of the same run (8,192 env
steps; compiled first).
"""

from __future__ import annotations

import argparse
import tempfile
import time

import jax

from camappo.experiments import evaluate as ev
from camappo.experiments.train import Run, _training_scenario, config_from_args


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algo", choices=["mappo", "ad-mappo", "ca-mappo"], default="mappo")
    p.add_argument("--config", default="recommended")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    k_target = None if args.algo == "mappo" else 5.0
    extra = {} if args.algo == "mappo" else {"train_attack": "either-straight"}
    cfg = config_from_args(args.algo, k_target, 0, config=args.config, **extra)
    with tempfile.TemporaryDirectory() as out:
        run = Run(cfg, out, progress=False)
        runner = run._init(ev.train_key(0))
        params = runner.params
        k = 0.0 if args.algo == "mappo" else 5.0
        for i in range(args.repeats):
            t0 = time.perf_counter()
            rates = run._validate(params, k)["success"]
            kind = "compile + run" if i == 0 else "run"
            print(f"call {i + 1} ({kind}): {time.perf_counter() - t0:.2f} s, "
                  f"success sampled / greedy {rates[0]:.3f} / {rates[1]:.3f}", flush=True)
        if args.algo == "ca-mappo":
            for i in range(args.repeats):
                t0 = time.perf_counter()
                run._test_reward(params, k, i)
                kind = "compile + run" if i == 0 else "run"
                print(f"curriculum test {i + 1} ({kind}): {time.perf_counter() - t0:.2f} s",
                      flush=True)
        sc = _training_scenario(cfg, run.scenario, k)
        for i in range(args.repeats):
            t0 = time.perf_counter()
            runner, metrics = run._update(runner, sc)
            jax.block_until_ready(metrics)
            kind = "compile + run" if i == 0 else "run"
            print(f"update {i + 1} ({kind}): {time.perf_counter() - t0:.2f} s", flush=True)


if __name__ == "__main__":
    main()
