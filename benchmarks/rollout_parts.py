"""Where a rollout of the recommended configuration spends its time.

    python benchmarks/rollout_parts.py [REPEATS]

One process, the `recommended` configuration's MAPPO (128 environments x 64 decisions), the
CA-MAPPO training scenario (attack on the first straight at K = 5), after 6 rollouts so that the
episodes no longer end together. Times (seconds per 64 decisions, mean of 5 calls, REPEATS
alternations, default 3):
- `sim`: the vmapped auto-resetting step and the stack update alone (fixed actions);
- `forward`: one pass of the actor-critic over the batch, per decision;
- `rollout`: the rollout as training runs it (with 64 decisions <= the 100-decision horizon it
  values the truncated environments once, after the loop).

A dropped candidate, the bootstrap computed only for the environments that reached the time
limit, is in this script's history (`git show 8ab9bd4:benchmarks/rollout_parts.py`): its
gain was as large as the machine's noise (BENCHMARKS.md), and the rollout no longer runs a
bootstrap pass per decision for it to save.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import jax
import jax.numpy as jnp

from camappo.algos import actor_critic as ac
from camappo.algos import ppo
from camappo.configs import CONFIGS
from camappo.envs import wrappers
from camappo.scenario import ATTACK_FIRST, Scenario
from camappo.util import parse_overrides


def _time(fn, *args, calls=5):
    jax.block_until_ready(fn(*args))  # compile
    t0 = time.perf_counter()
    for _ in range(calls):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / calls


def main() -> None:
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 3
    cfg = dataclasses.replace(ppo.PPOConfig(),
                              **parse_overrides(list(CONFIGS["recommended"].options)))
    sc = Scenario().replace(attack_k=5.0, attack_target=ATTACK_FIRST)
    train_sc = ac.training_scenario(cfg, sc)
    net, _, init, _ = ppo.make_update(cfg, sc)
    _, rollout = ac.make_rollout(cfg, net, sc)
    plain = jax.jit(lambda r, s: rollout(r, s))

    runner = init(jax.random.key(0))
    for _ in range(6):
        runner, _ = plain(runner, sc)

    v_step = jax.vmap(wrappers.step, in_axes=(0, 0, 0, None))
    num_envs, n_av = cfg.num_envs, sc.max_avs

    def sim_body(r, _):
        key, k = jax.random.split(r.key)
        obs, state, _, done, _ = v_step(jax.random.split(k, num_envs), r.env_state,
                                        jnp.ones((num_envs, n_av), jnp.int32), train_sc)
        return r._replace(env_state=state, key=key, obs=ac.advance_stack(r.obs, obs, done)), None

    def fwd_body(r, _):
        logits, value = net.apply(r.params, r.obs)
        # feed the outputs back so that the pass is not hoisted out of the loop
        nudge = 1e-6 * (value[..., None, None] + logits.sum(-1)[..., None, None])
        return r._replace(obs=r.obs + nudge), None

    sim = jax.jit(lambda r: jax.lax.scan(sim_body, r, None, length=cfg.num_steps)[0])
    fwd = jax.jit(lambda r: jax.lax.scan(fwd_body, r, None, length=cfg.num_steps)[0])
    print(f"road-lanes-fast: {num_envs} envs x {cfg.num_steps} decisions; seconds per rollout")
    for i in range(repeats):
        print(f"[{i + 1}] sim {_time(sim, runner):.3f}  forward {_time(fwd, runner):.3f}  "
              f"rollout {_time(plain, runner, sc):.3f}", flush=True)


if __name__ == "__main__":
    main()
