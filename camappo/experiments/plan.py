"""The planner baseline: ``camappo plan [--episodes 1000] [--plans 128] [--horizon 10]``.

Runs :mod:`camappo.algos.mpc` for whole episodes with the evaluation's episode runner, on the
evaluation's keys of the ideal scenario (``evaluate.eval_key(seed)`` folded with 0), so its
episodes start from the same initial states as a learner's ideal evaluation with the same seed.
The planner reads the true state, so the observation attacks do not change its numbers. Reports
success, collision, speed, reward and length with 95% intervals (``camappo.stats``), and the
planning cost per decision.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from camappo import stats
from camappo.algos import mpc
from camappo.experiments import evaluate as ev
from camappo.scenario import Scenario, ScenarioError
from camappo.util import markdown_table

# The attack kinds whose rows show the clean observation's vehicles (mpc.belief)
NOISE_KINDS = ("gaussian", "uniform", "correlated", "bias")


def run_planner(params: Scenario, cfg: mpc.MPCConfig, episodes: int, seed: int = 0,
                chunk: int = 50, progress: bool = True,
                observed: str | None = None, window: int = 1) -> dict[str, Any]:
    """Evaluate the planner on ``episodes`` ideal episodes; the result of ``evaluate.summarize``
    plus ``ms_per_decision`` (wall time / decisions of the chunks after the first, which compiles).
    ``observed`` (a test scenario that attacks one AV, e.g. "attack-second"): the information
    ceiling instead, the attacked AV planning on its observation under ``params``' attack kind
    at its ``attack_k`` (``mpc.observing_policy``; ``window`` > 1: through the estimator over
    its last ``window`` observations), on that scenario's evaluation keys."""
    name = observed or "ideal"
    if observed is not None:
        if observed not in ("attack-first", "attack-second", "attack-random"):
            raise ScenarioError(f"observed={observed!r} is invalid: allowed attack-first, "
                                "attack-second, attack-random (one attacked AV)")
        if params.attack_kind not in NOISE_KINDS:
            raise ScenarioError(f"attack_kind={params.attack_kind!r} is invalid for the "
                                f"information ceiling: allowed {', '.join(NOISE_KINDS)}")
        for name in ("v2v_fusion", "v2v_check", "v2v_repair"):
            if getattr(params, name):
                raise ScenarioError(f"{name}=True is invalid for the information ceiling: the "
                                    "belief is built from the AV's own rows")
        act, carry0 = mpc.observing_policy(cfg, params, window)
        scenario = params.replace(attack_target=ev.SCENARIOS[observed])
    else:
        act, carry0 = mpc.policy(cfg, params)
        scenario = params.replace(attack_k=0.0, attack_target=ev.SCENARIOS["ideal"])
    chunk = min(chunk, episodes)
    runner = ev.make_evaluator(act, episodes, params.horizon, carry0, chunk=chunk,
                               desc="mpc" if progress else None)
    key = jax.random.fold_in(ev.eval_key(seed), list(ev.SCENARIOS).index(name))
    per_episode = runner(key, None, scenario)
    out = ev.summarize(per_episode)
    # planning cost: the chunks after the first (which includes compilation)
    secs = runner.chunk_seconds
    lengths = np.asarray(per_episode["length"], np.float64)
    timed = slice(chunk, None) if len(secs) > 1 else slice(None)
    wall = float(sum(secs[1:])) if len(secs) > 1 else float(sum(secs))
    decisions = float(lengths[timed].sum())
    out.update(ms_per_decision=1000.0 * wall / decisions, wall_s=float(sum(secs)), seed=seed,
               planner=dataclasses.asdict(cfg), scenario=name, algo="mpc")
    if observed is not None:
        out.update(attack=params.attack_kind, k=float(params.attack_k), observed=True,
                   window=window)
    return out


def format_report(r: dict[str, Any]) -> str:
    p = r["planner"]
    what = (f"{r['episodes']} ideal episodes (evaluation seed {r['seed']}); acts on the true "
            "state, so the observation attacks do not reach it" if not r.get("observed") else
            f"{r['episodes']} {r['scenario']} episodes (evaluation seed {r['seed']}) under "
            f"{r['attack']} at K = {r['k']:g}; the attacked AV plans on what it observes" +
            (f" (estimated over its last {r['window']})" if r.get("window", 1) > 1 else ""))
    return "\n".join([
        f"mpc planner: {p['n_plans']} plans x {p['horizon']} decisions, {what}",
        "",
        *markdown_table(
            ["success rate", "collision rate", "avg. speed [m/s]", "avg. reward",
             "ms per decision"],
            [[stats.fmt_rate(r["success_rate"], r["success_rate_ci95_lo"],
                             r["success_rate_ci95_hi"]),
              stats.fmt_rate(r["collision_rate"], r["collision_rate_ci95_lo"],
                             r["collision_rate_ci95_hi"]),
              stats.fmt(r["avg_speed"], r["avg_speed_ci95"]),
              stats.fmt(r["avg_reward"], r["avg_reward_ci95"]), f"{r['ms_per_decision']:.1f}"]]),
        "",
        "Rates: Wilson 95% interval in brackets; means: ± the 95% t interval over episodes. "
        "ms per decision: all episodes planned together (vmapped), wall time / decisions.",
    ])
