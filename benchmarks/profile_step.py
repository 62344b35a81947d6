"""Where one vmapped decision spends its time: a jax.profiler trace, summed per XLA fusion.

    python benchmarks/profile_step.py [step|autoreset] [TOP] [BATCH]

Prints the total time of the XLA CPU operations of one decision at batch BATCH (default 1024)
and the TOP most expensive ones (fusion names as XLA gives them; `iota_reduce_fusion*` are the
min/argmin reductions of the neighbour search, `slice_or_fusion*` the collision test, `custom-call`
TopK). Machines here are noisy: compare operations within one run.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import sys
import tempfile

import jax
import jax.numpy as jnp

from camappo.envs import merge, wrappers
from camappo.scenario import Scenario


def main() -> None:
    mode = sys.argv[1] if len(sys.argv) > 1 else "step"
    top = int(sys.argv[2]) if len(sys.argv) > 2 else 15
    batch = int(sys.argv[3]) if len(sys.argv) > 3 else 1024
    env = merge if mode == "step" else wrappers
    sc = Scenario()
    keys = jax.random.split(jax.random.key(0), batch)
    _, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, sc)
    vstep = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    actions = jnp.ones((batch, sc.max_avs), jnp.int32)

    @jax.jit
    def one(s, k):
        obs, s, reward, done, info = vstep(jax.random.split(k, batch), s, actions, sc)
        return s, obs.sum() + reward.sum() + done.sum() + info["action_mask"].sum()

    jax.block_until_ready(one(state, jax.random.key(1)))
    reps = 10
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            for i in range(reps):
                state, _ = one(state, jax.random.key(i))
            jax.block_until_ready(state)
        trace = json.load(gzip.open(sorted(glob.glob(f"{tmp}/**/*.json.gz", recursive=True))[-1]))
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    dur: collections.Counter = collections.Counter()
    skip = ("ThunkExecutor", "$", "Pjit", "PjRt", "CommonPjRt", "Execute")
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(skip) and "wait" not in e["name"]:
            dur[e["name"]] += e.get("dur", 0)
    total = sum(dur.values()) / reps
    print(f"{mode}: {total:.0f} us per decision at batch {batch} = {total / batch:.2f} us per env")
    for name, us in dur.most_common(top):
        print(f"{us / reps:9.1f} us  {100 * us / reps / total:5.1f} %  {name}")


if __name__ == "__main__":
    main()
