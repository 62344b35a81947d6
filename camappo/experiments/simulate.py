"""Random-policy rollouts on the fast backend: outcome statistics and throughput.

This is the main job until training exists (``make run``): it simulates a batch of environments
with uniformly random *available* actions and reports how episodes end.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import jax
import numpy as np

from camappo import stats as st
from camappo.envs import merge, wrappers
from camappo.scenario import Scenario, require_ints


@dataclasses.dataclass(frozen=True)
class SimulateConfig:
    batch: int = 256
    """Environments simulated in parallel (vmapped)."""
    steps: int = 400
    """Decisions per environment; episodes auto-reset, so this spans several episodes."""
    seed: int = 0
    """PRNG seed of the scenario draws and the random policy."""

    def __post_init__(self) -> None:
        require_ints(self, ("batch", "steps"))
        require_ints(self, ("seed",), minimum=0)


def make_rollout(params: Scenario, batch: int, steps: int):
    """A jitted function key -> per-step episode info, for ``batch`` auto-resetting envs."""
    v_reset = jax.vmap(wrappers.reset, in_axes=(0, None))
    v_step = jax.vmap(wrappers.step, in_axes=(0, 0, 0, None))
    v_mask = jax.vmap(wrappers.action_mask, in_axes=(0, None))

    def rollout(key):
        k_reset, k_run = jax.random.split(key)
        _, state = v_reset(jax.random.split(k_reset, batch), params)

        def body(carry, k):
            state, mask = carry
            k_act, k_env = jax.random.split(k)
            actions = merge.random_actions(k_act, mask)
            _, state, _, _, info = v_step(jax.random.split(k_env, batch), state, actions, params)
            return (state, info["action_mask"]), info["episode"]

        _, episodes = jax.lax.scan(body, (state, v_mask(state, params)), jax.random.split(k_run, steps))
        return episodes

    return jax.jit(rollout)


def summarize(episodes: dict[str, Any]) -> dict[str, float]:
    """Mean and 95% interval half-width of each outcome over the finished episodes (Wilson
    for the success and collision rates, t for the others; ``camappo.stats``)."""
    done = np.asarray(episodes["done"])
    n = int(done.sum())
    out: dict[str, float] = {"episodes": n}
    for name in ("success", "crashed", "avg_speed", "return", "length"):
        values = np.asarray(episodes[name], np.float64)[done]
        if n == 0:
            out[name], out[name + "_ci95"] = math.nan, math.nan
        elif name in ("success", "crashed"):
            r = st.rate_summary(values)
            out[name], out[name + "_ci95"] = r["mean"], r["ci95"]
        else:
            out[name], out[name + "_ci95"] = st.t_interval(values)
    return out


def simulate(params: Scenario, cfg: SimulateConfig) -> dict[str, float]:
    rollout = make_rollout(params, cfg.batch, cfg.steps)
    key = jax.random.key(cfg.seed)
    t0 = time.perf_counter()
    compiled = rollout.lower(key).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    episodes = jax.block_until_ready(compiled(key))
    run_s = time.perf_counter() - t0
    stats = summarize(jax.device_get(episodes))
    stats.update(
        batch=cfg.batch, steps=cfg.steps, compile_s=compile_s, run_s=run_s,
        steps_per_s=cfg.batch * cfg.steps / run_s,
    )
    return stats


def format_report(stats: dict[str, float]) -> str:
    lines = [
        f"random valid policy: {stats['batch']} envs x {stats['steps']} decisions, "
        f"{stats['episodes']} finished episodes",
        f"throughput: {stats['steps_per_s']:,.0f} policy steps/s "
        f"(compile {stats['compile_s']:.1f} s, run {stats['run_s']:.2f} s)",
        "",
        "| outcome | mean ± 95% interval |",
        "|---|---|",
    ]
    for name, label in (
        ("success", "success rate"), ("crashed", "collision rate"),
        ("avg_speed", "avg. speed [m/s]"), ("return", "avg. reward"),
        ("length", "episode length [decisions]"),
    ):
        lines.append(f"| {label} | {st.fmt(stats[name], stats[name + '_ci95'], 3)} |")
    return "\n".join(lines)
