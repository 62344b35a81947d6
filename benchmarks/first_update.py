"""Compile time and speed of the default PPO update under the XLA flags of the environment.

    python benchmarks/first_update.py
    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python benchmarks/first_update.py

XLA reads its flags once per process, so compare flags by running this file once per setting
(on one pinned core, e.g. ``taskset -c 0``, alternating the settings). Prints one JSON line:
the flags, the compile-and-run time of ``init`` and of the first update (the compile dominates
it), the mean time of four more updates and their env steps per second (PPOConfig and Scenario
defaults; the persistent compilation cache is off unless the environment turns it on).
"""

from __future__ import annotations

import json
import os
import time

import jax

from camappo.algos import ppo
from camappo.scenario import Scenario


def main() -> None:
    sc, cfg = Scenario(), ppo.PPOConfig()
    _, _, init, update = ppo.make_update(cfg, sc)
    t0 = time.perf_counter()
    runner = init(jax.random.key(0))
    jax.block_until_ready(runner.params)
    t1 = time.perf_counter()
    runner, metrics = update(runner, sc)
    jax.block_until_ready(metrics)
    t2 = time.perf_counter()
    for _ in range(4):
        runner, metrics = update(runner, sc)
    jax.block_until_ready(metrics)
    t3 = time.perf_counter()
    print(json.dumps({"xla_flags": os.environ.get("XLA_FLAGS", ""), "init_s": round(t1 - t0, 1),
                      "first_update_s": round(t2 - t1, 1), "update_s": round((t3 - t2) / 4, 2),
                      "env_steps_per_s": round(4 * cfg.num_envs * cfg.num_steps / (t3 - t2))}))


if __name__ == "__main__":
    main()
