"""Does the fast backend behave like highway-env? (``camappo fidelity``)

Two checks, both from :mod:`camappo.envs.single` cores so that the two backends share the
spawn, observation, reward and masks and differ only in their dynamics:

- deterministic: from the same initial state and scripted AV actions, both backends are stepped
  for up to 100 decisions; per case we report the largest position and speed differences, the
  share of vehicle-steps on different lanes, and the decision at which the first AV collision
  happens on each (compared until the earlier end);
- statistical: the same policy on many episodes of each backend (independent draws of the same
  spawn distribution): crash rate, success rate (Wilson 95% intervals), mean AV speed, episode
  length and return (t intervals), and whether the two means agree (Welch's 95% interval of
  their difference contains 0).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from camappo import stats
from camappo.envs import merge
from camappo.envs import single
from camappo.experiments.evaluate import RATES  # 0/1 per episode: Wilson intervals
from camappo.scenario import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, Scenario
from camappo.util import markdown_table

Policy = single.Policy

# Tolerances of the deterministic check (see the README's fidelity section for why).
TOL_POSITION = 1.0  # m, largest |dx|, |dy| of any vehicle while neither run has crashed
TOL_SPEED = 0.5  # m/s
TOL_LANE_SHARE = 0.02  # share of vehicle-steps on different lanes
TOL_CRASH_STEPS = 2  # decisions between the first AV collisions


@dataclasses.dataclass
class Trajectory:
    x: np.ndarray  # [T, V]
    y: np.ndarray
    speed: np.ndarray
    lane: np.ndarray
    present: np.ndarray  # [V]
    crash_step: int | None  # first decision (1-based) that ended with an AV collision
    steps: int


def rollout(backend: str, params: Scenario, initial, policy: Policy, seed: int = 0,
            horizon: int | None = None) -> Trajectory:
    """One episode from ``initial`` on ``backend`` (``single.run_episodes``), as a Trajectory."""
    t = single.run_episodes(backend, params, policy, 1, seed, initial=initial, record=True,
                            horizon=horizon)["trajectories"][0]
    return Trajectory(**t, steps=len(t["x"]))


# -- scripted policies -------------------------------------------------------------------------
def idle(t, obs, info, rng):
    return np.full(info["action_mask"].shape[0], IDLE, np.int32)


def speed_up(t, obs, info, rng):
    a = idle(t, obs, info, rng)
    if t < 2:
        a[:] = FASTER
    return a


def merge_at(step: int) -> Policy:
    """Ramp AVs (slots >= 2) ask for LANE_LEFT from ``step`` on whenever it is available."""

    def policy(t, obs, info, rng):
        a = idle(t, obs, info, rng)
        if t >= step:
            ok = info["action_mask"][:, LANE_LEFT].astype(bool)
            ok[:2] = False
            a[ok] = LANE_LEFT
        return a

    return policy


def main_lane_change(step: int) -> Policy:
    """AV 0 moves right to lane 1 at ``step`` and back left ten decisions later."""

    def policy(t, obs, info, rng):
        a = idle(t, obs, info, rng)
        if t == step:
            a[0] = LANE_RIGHT
        if t == step + 10:
            a[0] = LANE_LEFT
        return a

    return policy


def random_valid(t, obs, info, rng):
    mask = info["action_mask"].astype(bool)
    return np.array([rng.choice(np.flatnonzero(m)) for m in mask], np.int32)


def always_merge(t, obs, info, rng):
    """IDLE, except that an AV on the merge lane changes lane as soon as it can."""
    a = idle(t, obs, info, rng)
    a[info["action_mask"][:, LANE_LEFT].astype(bool) & (np.arange(a.size) >= 2)] = LANE_LEFT
    return a


# -- deterministic cases -----------------------------------------------------------------------
def _hdv_only(sc: Scenario) -> dict[str, np.ndarray]:
    """HDVs as spawned, one AV parked far ahead of everybody (av_count needs >= 1)."""
    import jax

    initial = merge.initial_conditions(jax.random.key(11), sc)
    n_av = sc.max_avs
    initial["present"][1:n_av] = False
    initial["x"][0], initial["lane"][0], initial["y"][0] = 1500.0, 0, sc.main_lane_y[0]
    return initial


def deterministic_cases(sc: Scenario) -> list[tuple[str, dict[str, np.ndarray], Policy]]:
    import jax

    def spawn(seed):
        return merge.initial_conditions(jax.random.key(seed), sc)

    return [
        ("HDVs only (IDM + MOBIL)", _hdv_only(sc), idle),
        ("AVs keep lane (IDLE)", spawn(1), idle),
        ("AVs speed up (FASTER x2)", spawn(2), speed_up),
        ("ramp AVs merge from step 25", spawn(3), merge_at(25)),
        ("AV 0 changes lane at step 5 and back at 15", spawn(11), main_lane_change(5)),
    ]


def compare(a: Trajectory, b: Trajectory) -> dict[str, Any]:
    """Differences over the decisions both runs completed before either had an AV collision."""
    n = min(a.steps, b.steps)
    if a.crash_step is not None or b.crash_step is not None:
        first = min(s for s in (a.crash_step, b.crash_step) if s is not None)
        n = min(n, first - 1)
    pres = a.present & b.present
    if n <= 0:
        dpos = dspeed = lane_share = 0.0
    else:
        dx = np.abs(a.x[:n, pres] - b.x[:n, pres])
        dy = np.abs(a.y[:n, pres] - b.y[:n, pres])
        dpos = float(max(dx.max(initial=0.0), dy.max(initial=0.0)))
        dspeed = float(np.abs(a.speed[:n, pres] - b.speed[:n, pres]).max(initial=0.0))
        lane_share = float((a.lane[:n, pres] != b.lane[:n, pres]).mean()) if pres.any() else 0.0
    crash_a, crash_b = a.crash_step, b.crash_step
    if crash_a is None and crash_b is None:
        crash_diff = 0
    elif crash_a is None or crash_b is None:
        crash_diff = math.inf
    else:
        crash_diff = abs(crash_a - crash_b)
    ok = (dpos <= TOL_POSITION and dspeed <= TOL_SPEED and lane_share <= TOL_LANE_SHARE
          and crash_diff <= TOL_CRASH_STEPS)
    return {"steps_compared": n, "max_position_diff_m": dpos, "max_speed_diff_mps": dspeed,
            "lane_mismatch_share": lane_share, "crash_step_jax": crash_a,
            "crash_step_highway_env": crash_b, "crash_step_diff": crash_diff, "within_tolerance": ok}


def deterministic(sc: Scenario) -> list[dict[str, Any]]:
    rows = []
    for name, initial, policy in deterministic_cases(sc):
        fast = rollout("jax", sc, initial, policy)
        ref = rollout("highway-env", sc, initial, policy)
        rows.append({"case": name} | compare(fast, ref))
    return rows


# -- statistical check -------------------------------------------------------------------------
METRICS = single.METRICS
episodes = single.run_episodes


def agreement(a: np.ndarray, b: np.ndarray, rate: bool = False) -> dict[str, Any]:
    """Means of the two backends with their intervals (Wilson's half-width for a ``rate`` of 0/1
    outcomes, else t), and Welch's interval of the difference: they agree when that interval
    contains 0 (``camappo.stats``)."""
    if rate:
        ra, rb = stats.rate_summary(a), stats.rate_summary(b)
        (ma, ca), (mb, cb) = (ra["mean"], ra["ci95"]), (rb["mean"], rb["ci95"])
    else:
        (ma, ca), (mb, cb) = stats.t_interval(a), stats.t_interval(b)
    diff, half = stats.difference_interval(a, b)
    return {"jax": ma, "jax_ci95": ca, "highway_env": mb, "highway_env_ci95": cb,
            "difference": diff, "difference_ci95": half, "agree": abs(diff) <= half + 1e-12}


def statistical(sc: Scenario, n: int = 200, seed: int = 0, progress=None) -> list[dict[str, Any]]:
    rows = []
    for name, policy in (("random valid actions", random_valid), ("always merge", always_merge)):
        fast = episodes("jax", sc, policy, n, seed, progress)
        ref = episodes("highway-env", sc, policy, n, seed, progress)
        for m in METRICS:
            rows.append({"policy": name, "metric": m, "episodes": n}
                        | agreement(fast[m], ref[m], rate=m in RATES))
    return rows


def format_deterministic(rows) -> str:
    return "\n".join(markdown_table(
        ["case", "steps", "max pos. diff m", "max speed diff m/s", "lane mismatch",
         "first crash jax / hw", "ok"],
        [[r["case"], r["steps_compared"], f"{r['max_position_diff_m']:.3f}",
          f"{r['max_speed_diff_mps']:.3f}", f"{r['lane_mismatch_share']:.3f}",
          f"{r['crash_step_jax']} / {r['crash_step_highway_env']}",
          "yes" if r["within_tolerance"] else "NO"] for r in rows]))


def format_statistical(rows) -> str:
    return "\n".join(markdown_table(
        ["policy", "metric", "jax (95% CI)", "highway-env (95% CI)", "difference (95% CI)",
         "agree"],
        [[r["policy"], r["metric"], f"{r['jax']:.3f} ± {r['jax_ci95']:.3f}",
          f"{r['highway_env']:.3f} ± {r['highway_env_ci95']:.3f}",
          f"{r['difference']:+.3f} ± {r['difference_ci95']:.3f}",
          "yes" if r["agree"] else "NO"] for r in rows]))


def evaluate_backends(run_dir: str, scenario: str, k: float, episodes: int,
                      policy: str = "sample", seed: int = 0, attack: str = "gaussian",
                      overrides: dict[str, Any] | None = None, progress=None,
                      weights: str = "kept") -> dict[str, Any]:
    """A trained policy on both backends from the same initial states (episode i of either
    starts from the same spawn; ``envs.single.run_episodes``), in one scenario: per metric the
    two means with their intervals (``fidelity.agreement``: Wilson for the rates, t for the
    others) and Welch's interval of their difference (policy transfer from the fast backend,
    where it was trained, to highway-env). Drawn attacks only: the adaptive ones need the
    jitted evaluation."""
    from camappo.algos.ppo import numpy_policy
    from camappo.experiments import evaluate as ev
    from camappo.experiments.rundir import load_policy
    from camappo.scenario import ADAPTIVE_ATTACKS, ScenarioError

    ev.check_attack(attack, k, (scenario,))
    if attack in ADAPTIVE_ATTACKS:
        raise ScenarioError(f"attack={attack!r} is invalid with the highway-env backend: the "
                            "adaptive attacks run in the fast backend's jitted evaluation; "
                            "allowed: gaussian, uniform")
    net, params, conf = load_policy(run_dir, weights)
    sc = ev.eval_scenario(ev.scenario_of(conf, overrides), scenario, k,
                          attack)
    play = numpy_policy(net, params, policy == "greedy")
    # evaluation seeds: the stream's seed shifted past anything training draws from
    per = {b: single.run_episodes(b, sc, play, episodes, ev.EVAL_STREAM + seed, progress)
           for b in ("jax", "highway-env")}
    return {"scenario": scenario, "k": k, "attack": attack, "policy": policy,
            "episodes": episodes, "seed": seed,
            "metrics": {m: agreement(per["jax"][m], per["highway-env"][m],
                                     rate=m in ev.RATES)
                        for m in single.METRICS}}
