"""Training throughput of the PPO update, in one process: what the grid's wall time depends on.

    python benchmarks/train_throughput.py [UPDATES]
    python benchmarks/train_throughput.py UPDATES "FIELD=VALUE;FIELD=VALUE" ...

Times UPDATES (default 5) jitted rollout-and-update steps, after one for compilation, of:
- the PPOConfig defaults (one seed), split into the rollout alone and the whole update;
- the same with hidden layers of 64 units;
- three seeds of the default in one vmapped program (jax.vmap over the runner and the scenario),
  to see whether several seeds share the cores better than one after another.
With configurations given (each a ';'-separated list of PPOConfig overrides, e.g.
"update_epochs=2;num_minibatches=8"), times the defaults and then each of them instead, all in
this one process so that their ratios are comparable.
Prints env steps per second for each (three seeds count three times the steps). The scenario is
the CA-MAPPO training one (attack on the first straight at K = 5).
"""

from __future__ import annotations

import dataclasses
import sys
import time

import jax
import jax.numpy as jnp

from camappo.algos import ppo
from camappo.algos.actor_critic import make_rollout
from camappo.scenario import ATTACK_FIRST, Scenario
from camappo.util import parse_overrides


def _time(fn, state, scenario, updates):
    state, out = fn(state, scenario)  # compile
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for _ in range(updates):
        state, out = fn(state, scenario)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / updates


def _configs(base: ppo.PPOConfig, specs: list[str]) -> list[tuple[str, ppo.PPOConfig]]:
    if not specs:
        return [(f"hidden {h}", dataclasses.replace(base, hidden=h))
                for h in sorted({base.hidden, (128, 128), (64, 64)}, reverse=True)]
    out = [("defaults", base)]
    for spec in specs:
        over = parse_overrides([item for item in spec.split(";") if item])
        out.append((spec, dataclasses.replace(base, **over)))
    return out


def main() -> None:
    updates = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    sc = Scenario().replace(attack_k=5.0, attack_target=ATTACK_FIRST)
    base = ppo.PPOConfig()
    print(f"defaults: {base.num_envs} envs x {base.num_steps} decisions per update, "
          f"{base.update_epochs} epochs x {base.num_minibatches} minibatches, hidden "
          f"{base.hidden}; {updates} updates")
    specs = sys.argv[2:]
    for label, cfg in _configs(base, specs):
        net, _, init, update = ppo.make_update(cfg, sc)
        runner = init(jax.random.key(0))
        _, rollout = make_rollout(cfg, net, sc)
        roll = jax.jit(lambda r, s: (r, rollout(r, s)))
        t_roll = _time(roll, runner, sc, updates)
        t_all = _time(update, runner, sc, updates)
        n = cfg.steps_per_update
        print(f"{label}: update {t_all:.3f} s ({n / t_all:,.0f} env steps/s), "
              f"of which rollout {t_roll:.3f} s")
        if not specs and cfg.hidden == base.hidden:
            seeds = 3
            many = jax.jit(jax.vmap(update))
            runners = jax.vmap(init)(jax.random.split(jax.random.key(0), seeds))
            scs = jax.tree_util.tree_map(lambda x: jnp.full((seeds,), x), sc)
            t_many = _time(many, runners, scs, updates)
            print(f"{label}, {seeds} seeds vmapped: update {t_many:.3f} s "
                  f"({seeds * n / t_many:,.0f} env steps/s)")


if __name__ == "__main__":
    main()
