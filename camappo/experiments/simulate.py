"""Random-policy episodes on the fast backend: outcome statistics and throughput.

``camappo simulate`` plays ``episodes`` episodes with uniformly random *available* actions
through the one episode runner (``evaluate.make_evaluator``, the loop every evaluation uses) and
reports how they end, with the decisions per second of the compiled run.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from camappo import stats as st
from camappo.envs import merge
from camappo.scenario import Scenario, require_ints
from camappo.util import markdown_table


@dataclasses.dataclass(frozen=True)
class SimulateConfig:
    episodes: int = 1000
    """Episodes played (vmapped, each from its own split of the key)."""
    seed: int = 0
    """PRNG seed of the scenario draws and the random policy."""

    def __post_init__(self) -> None:
        require_ints(self, ("episodes",))
        require_ints(self, ("seed",), minimum=0)


def random_policy(net_params, key, obs, mask):
    """Uniformly random available actions (the episode runner's policy signature)."""
    del net_params, obs
    return merge.random_actions(key, mask)


def simulate(params: Scenario, cfg: SimulateConfig) -> dict[str, float]:
    """Outcomes (``evaluate.summarize``: Wilson intervals for the rates, t for the means) and
    throughput: decisions taken (episodes end early on a collision) per second of the second,
    compiled, run; ``compile_s`` is the first call's extra time."""
    from camappo.experiments.evaluate import make_evaluator, summarize

    run = make_evaluator(random_policy, cfg.episodes, params.horizon)
    key = jax.random.key(cfg.seed)
    t0 = time.perf_counter()
    jax.block_until_ready(run(key, None, params))
    first_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    per_episode = jax.device_get(jax.block_until_ready(run(key, None, params)))
    run_s = time.perf_counter() - t0
    stats = summarize(per_episode)
    decisions = int(np.sum(per_episode["length"]))
    stats.update(decisions=decisions, compile_s=max(first_s - run_s, 0.0), run_s=run_s,
                 steps_per_s=decisions / run_s)
    return stats


def format_report(stats: dict[str, float]) -> str:
    lines = [
        f"random valid policy: {stats['episodes']} episodes, {stats['decisions']:,} decisions",
        f"throughput: {stats['steps_per_s']:,.0f} policy steps/s "
        f"(compile {stats['compile_s']:.1f} s, run {stats['run_s']:.2f} s)",
        "",
    ]
    body = [[label, st.fmt_rate(stats[name], stats[name + "_ci95_lo"], stats[name + "_ci95_hi"])]
            for name, label in (("success_rate", "success rate"),
                                ("collision_rate", "collision rate"))]
    body += [[label, st.fmt(stats[name], stats[name + "_ci95"], 3)]
             for name, label in (("avg_speed", "avg. speed [m/s]"), ("avg_reward", "avg. reward"),
                                 ("episode_length", "episode length [decisions]"))]
    return "\n".join(lines + markdown_table(["outcome", "mean, 95% interval"], body))
