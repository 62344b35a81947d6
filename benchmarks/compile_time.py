"""Compile time and speed of a simulator rollout: the cost every program with the simulator in it
(training rollouts, evaluations, the planner) pays before its first step.

    python benchmarks/compile_time.py [--envs 256] [--decisions 50] [--save rewards.npy]

Compiles one jitted ``lax.scan`` of the vmapped ``merge.step`` under random actions (the
persistent compilation cache off, so every run compiles), then times a second call. ``--save``
writes the rewards of the timed call, so that two versions of the simulator can be compared
for identical episodes (``numpy.array_equal`` of the two files). To time an older commit, run
this file with that commit's package first on the path, e.g.
``git archive COMMIT camappo | tar -x -C /tmp/old && PYTHONPATH=/tmp/old python -P
benchmarks/compile_time.py``.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from camappo.envs import merge
from camappo.scenario import Scenario


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", type=int, default=256)
    p.add_argument("--decisions", type=int, default=50)
    p.add_argument("--save", metavar="PATH", help="write the timed call's rewards (.npy)")
    args = p.parse_args()
    jax.config.update("jax_enable_compilation_cache", False)
    sc, n = Scenario(), args.envs
    _, state = jax.vmap(merge.reset, in_axes=(0, None))(jax.random.split(jax.random.key(0), n), sc)

    def rollout(state, key):
        def body(state, k):
            actions = jax.random.randint(k, (n, sc.max_avs), 0, 5)
            _, state, reward, _, _ = jax.vmap(merge.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k, n), state, actions, sc)
            return state, reward

        return jax.lax.scan(body, state, jax.random.split(key, args.decisions))

    t0 = time.perf_counter()
    compiled = jax.jit(rollout).lower(state, jax.random.key(1)).compile()
    t1 = time.perf_counter()
    jax.block_until_ready(compiled(state, jax.random.key(1)))
    t2 = time.perf_counter()
    _, rewards = jax.block_until_ready(compiled(state, jax.random.key(2)))
    t3 = time.perf_counter()
    steps = n * args.decisions
    print(f"trace + compile {t1 - t0:.2f} s; {steps} env steps in {t3 - t2:.3f} s "
          f"({steps / (t3 - t2):,.0f} env steps/s)")
    if args.save:
        np.save(args.save, np.asarray(rewards))


if __name__ == "__main__":
    main()
