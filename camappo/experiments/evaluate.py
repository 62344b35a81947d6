"""The paper's evaluation protocol (Section 5.2) on the fast backend, jitted and vmapped.

A policy is run for whole episodes (no auto-reset) in a test scenario: ideal (no attack), attack on
the AV of the first straight, attack on the AV of the second straight, at a given K. Metrics per
episode: success (100 decisions without an AV collision), collision, avg. speed (mean AV speed over
the episode's decisions), avg. reward (episode sum of the mean AV reward, unscaled) and length;
summarised with 95% intervals (``camappo.stats``: Wilson for rates, t for means). Evaluation keys
come from their own stream (``EVAL_STREAM``), separate from the training stream.

``evaluate_run`` evaluates a trained run directory (``camappo evaluate``) and caches the result
beside it; ``run_evaluator`` is the compiled evaluator of a network, shared by every run of its
shape.
"""

from __future__ import annotations

import json
import math
import os
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from camappo import stats
from camappo.algos.actor_critic import advance_stack, masked_logits, policy_fn, stacked
from camappo.envs import merge
from camappo.experiments.rundir import eval_path, load_adversary, load_policy
from camappo.scenario import (
    ADAPTIVE_ATTACKS, ATTACK_KINDS, ATTACK_TARGETS, COUPLED_ATTACKS, COUPLED_DRIFT, EVAL_ATTACKS,
    TEST_SCENARIOS, UNSHARED_ATTACKS, Scenario, ScenarioError,
)
from camappo.sim import attack, observation
from camappo.util import atomic_write_text

# A scenario's index seeds its episodes: every attack kind and K of one scenario starts from the
# same initial states (paired comparisons).
SCENARIOS = TEST_SCENARIOS
PAPER_SCENARIOS = ("ideal", "attack-first", "attack-second")
EVAL_STREAM = 0x5EED_E7A1  # folded into the seed's key: evaluation draws never reuse training's
TRAIN_STREAM = 0x7EA1_0000


def eval_key(seed: int):
    return jax.random.fold_in(jax.random.key(seed), EVAL_STREAM)


def train_key(seed: int):
    return jax.random.fold_in(jax.random.key(seed), TRAIN_STREAM)


def scenario_of(conf: dict[str, Any], overrides: dict[str, Any] | None = None) -> Scenario:
    """The scenario a run was trained in (its config.json), without its attack settings, with
    ``overrides``; they may not change the network's input (``v2v_check``)."""
    trained = Scenario().with_overrides(**{
        k: tuple(v) if isinstance(v, list) else v for k, v in conf["scenario"].items()
        if k not in ("attack_k", "attack_target")
    })
    sc = trained.with_overrides(**overrides) if overrides else trained
    if sc.v2v_check != trained.v2v_check:
        raise ScenarioError(f"v2v_check={sc.v2v_check!r} is invalid for this run: its network "
                            f"reads the columns of v2v_check={trained.v2v_check!r}")
    return sc


def make_evaluator(act: Callable, episodes: int, horizon: int, carry0: Any = None,
                   chunk: int | None = None, desc: str | None = None, record: bool = False,
                   victim: Callable | None = None, single_target: bool = False,
                   director: Callable | None = None, window: int = 1):
    """A jitted (key, net_params, scenario) -> per-episode metrics: the one episode runner.

    ``act(net_params, key, obs [A, N, 5], mask [A, 5]) -> actions [A]`` is the policy; with
    ``carry0`` the policy is stateful and sees the true simulator state (the planner):
    ``act(net_params, key, obs, mask, state, carry) -> (actions, carry)``, starting from
    ``carry0`` in every episode. Episode i always starts from the i-th split of the key, so
    ``chunk`` (episodes per compiled call, for slow policies; ``desc`` shows a progress bar)
    changes nothing but memory and progress output. With ``record`` the result also holds
    ``trace``: the initial ``state0`` / ``obs0`` and per decision [T, ...] the ``state`` and
    ``obs`` after it, the ``actions`` and whether the episode was still running (``alive``) when
    it was taken (render and the crash diagnostics read it). ``victim(net_params, obs) ->
    (logits, values)`` is the network the adaptive attacks (``Scenario.attack_kind`` mad or
    critic) perturb the observation against; it is required for them. With ``single_target``
    (for scenarios where at most one AV is attacked, and a victim whose outputs for one AV
    depend on that AV's rows only) the adaptive attack runs on the attacked AV's rows alone:
    the same perturbation at a fraction of the cost. ``director(net_params, obs) -> logits``
    is the learned attack's adversary (``camappo.algos.adversary``), required for it: its most
    likely action per attacked AV is what the perturbation pushes the victim to. With
    ``window`` W > 1 the policy (and the victim of an adaptive attack) is given its last W
    observations (``actor_critic.advance_stack``; a network with memory reads its frames from
    them): an attack perturbs the newest, the older ones stay as they were seen. A coupled
    adaptive attack (``Scenario.attack_drift`` < 2) carries each (observer, vehicle)'s
    perturbation from one decision to the next (a vehicle's first starts at 0)."""
    stateful = carry0 is not None

    def one_episode(key, net_params, scenario: Scenario):
        adaptive = scenario.attack_kind in ADAPTIVE_ATTACKS
        if adaptive and victim is None:
            raise ScenarioError(f"attack_kind={scenario.attack_kind!r} needs the victim network: "
                                "this policy has none (allowed here: "
                                f"{', '.join(a for a in ATTACK_KINDS if a not in ADAPTIVE_ATTACKS)})")
        if adaptive and scenario.v2v_fusion:
            raise ScenarioError(f"v2v_fusion=True with attack_kind={scenario.attack_kind!r} is "
                                "invalid: cooperative perception fuses the drawn attacks "
                                f"only ({', '.join(a for a in ATTACK_KINDS if a not in ADAPTIVE_ATTACKS)})")
        if attack.coupled(scenario) and not adaptive:
            raise ScenarioError(f"attack_drift={scenario.attack_drift!r} is invalid with "
                                f"attack_kind={scenario.attack_kind!r}: it couples the adaptive "
                                f"attacks ({', '.join(ADAPTIVE_ATTACKS)}); allowed 2 here")
        if scenario.attack_unshared and not adaptive:
            raise ScenarioError(f"attack_unshared=True is invalid with attack_kind="
                                f"{scenario.attack_kind!r}: it restricts the adaptive attacks "
                                f"({', '.join(ADAPTIVE_ATTACKS)})")
        if scenario.attack_kind == "learned" and director is None:
            raise ScenarioError("attack_kind='learned' needs a trained adversary (camappo "
                                "attack RUN_DIR)")
        k_reset, k_run = jax.random.split(key)
        obs, state = merge.reset(k_reset, scenario)
        mask = merge.action_mask(state, scenario)
        if adaptive:  # the carry holds the clean rows in physical units, attacked per decision
            obs = merge.physical_rows(state, None, scenario)

        def observe(k_env, state2, seen):
            if adaptive:
                return merge.physical_rows(state2, seen, scenario), state2
            return merge.observation_of(k_env, state2, seen, scenario)  # as merge.step does

        coupled = adaptive and attack.coupled(scenario)

        def policy_input(k, rows, state, mask, history, fresh, drift):
            """The adaptive attack on the attacked AVs' rows, normalised (and perceived through
            ``v2v_check`` / ``v2v_repair``: the attack then sees the disagreement it causes and
            the repair; with ``attack_unshared`` it perturbs only the rows no teammate
            observes), and the perturbation of each (observer, vehicle) [A, V, 4] a coupled
            attack remembers."""
            k_att = jax.random.fold_in(k, 1)
            view_all = lambda r: observation.normalise(scenario, r)  # noqa: E731
            v2v = scenario.v2v_check or scenario.v2v_repair
            unshared = scenario.attack_unshared
            ids = merge.row_ids(state, scenario) if v2v or coupled or unshared else None
            free = None
            if unshared:  # the rows no teammate observes
                sees = observation.estimates(rows, ids, scenario.max_vehicles)[1]
                free = ~observation.shared(ids, sees)
            if v2v:
                view_all = lambda r: observation.normalise(  # noqa: E731
                    scenario, observation.perceive(scenario, r, ids))
            prev = None
            if coupled:  # each row's vehicle's last perturbation (0 for a new one, each episode)
                observer = jnp.arange(rows.shape[0])[:, None]
                prev = jnp.where((ids >= 0)[..., None], drift[observer, jnp.clip(ids, 0)], 0.0)

            def attacked_rows(rows, attacked, m, index, goal, hist, view, prev, free):
                def against(o):
                    logits, values = victim(net_params, advance_stack(hist, o, fresh))
                    return masked_logits(logits, m), values

                return attack.adaptive(scenario, k_att, rows, attacked, scenario.attack_k,
                                       against, m, index, goal, view, prev, free)

            goal = None
            if scenario.attack_kind == "learned":
                logits = director(net_params, observation.normalise(scenario, rows))
                goal = jnp.argmax(masked_logits(logits, mask), -1)
            if single_target:
                i = jnp.argmax(state.attacked)
                # the attacked AV's input given its perturbed rows, the teammates' clean
                view_i = lambda o: view_all(rows.at[i].set(o[0]))[i][None]  # noqa: E731
                one = attacked_rows(rows[i][None], state.attacked[i][None], mask[i][None],
                                    i[None], None if goal is None else goal[i][None],
                                    history[i][None], view_i,
                                    None if prev is None else prev[i][None],
                                    None if free is None else free[i][None])
                seen = rows.at[i].set(one[0])
            else:
                seen = attacked_rows(rows, state.attacked, mask, None, goal, history, view_all,
                                     prev, free)
            if coupled:
                slot = jnp.where(ids >= 0, ids, drift.shape[1])  # rows of nobody write nowhere
                drift = drift.at[observer, slot].set(seen[..., 1:5] - rows[..., 1:5],
                                                     mode="drop")
            return view_all(seen), drift

        def body(carry, k):
            (obs, state, mask, pcarry, history, drift, alive, ret, speed, length, crashed,
             success) = carry
            k_act, k_env = jax.random.split(k)
            fresh = length == 0
            seen_obs = obs
            if adaptive:
                seen_obs, drift = policy_input(k, obs, state, mask, history, fresh, drift)
            history = advance_stack(history, seen_obs, fresh)
            if stateful:
                actions, pcarry = act(net_params, k_act, history, mask, state, pcarry)
            else:
                actions = act(net_params, k_act, history, mask)
            state2, _, done, info, seen = merge.transition(k_env, state, actions, scenario)
            obs2, state2 = observe(k_env, state2, seen)
            live = alive.astype(jnp.float32)
            ret = ret + live * info["mean_reward"]
            speed = speed + live * info["mean_speed"]
            length = length + alive.astype(jnp.int32)
            crashed = crashed | (alive & info["terminated"])
            success = success | (alive & info["success"])
            step_out = ({"state": state2, "actions": actions, "alive": alive,
                         "obs": observation.normalise(scenario, obs2) if adaptive else obs2}
                        if record else None)
            alive = alive & ~done
            return (obs2, state2, info["action_mask"], pcarry, history, drift, alive, ret, speed,
                    length, crashed, success), step_out

        n_av = scenario.max_avs
        init = (obs, state, mask, carry0 if stateful else jnp.zeros(()),
                stacked(jnp.zeros((n_av,) + scenario.obs_shape, obs.dtype), window),
                jnp.zeros((n_av, scenario.max_vehicles, 4) if coupled else ()),
                jnp.array(True), 0.0, 0.0, jnp.int32(0), jnp.array(False), jnp.array(False))
        out, steps = jax.lax.scan(body, init, jax.random.split(k_run, horizon))
        ret, speed, length, crashed, success = out[-5:]
        result = {"return": ret, "avg_speed": speed / jnp.maximum(length, 1), "length": length,
                  "crashed": crashed.astype(jnp.float32),
                  "success": success.astype(jnp.float32)}
        if record:
            result["trace"] = dict(steps, state0=state,
                                   obs0=observation.normalise(scenario, obs) if adaptive else obs)
        return result

    on_keys = jax.jit(jax.vmap(one_episode, in_axes=(0, None, None)))
    if chunk is None:
        return jax.jit(lambda key, net_params, scenario: on_keys(
            jax.random.split(key, episodes), net_params, scenario))
    chunk = min(chunk, episodes)

    def evaluate(key, net_params, scenario):
        from tqdm import tqdm

        keys = jax.random.split(key, episodes)
        parts = []
        with tqdm(total=episodes, desc=desc, unit="episode", disable=desc is None) as bar:
            for start in range(0, episodes, chunk):
                n = min(chunk, episodes - start)
                ks = keys[start:start + n]
                if n < chunk:  # pad the last chunk: one compiled shape
                    ks = jnp.concatenate([ks, keys[:chunk - n]])
                t0 = time.perf_counter()
                part = jax.device_get(on_keys(ks, net_params, scenario))
                evaluate.chunk_seconds.append(time.perf_counter() - t0)  # the first compiles
                parts.append(jax.tree_util.tree_map(lambda x: x[:n], part))
                bar.update(n)
        return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)

    evaluate.chunk_seconds = []
    return evaluate


RATES = ("success", "crashed")  # 0/1 per episode: Wilson intervals (camappo.stats)


def summarize(per_episode: dict[str, Any]) -> dict[str, float]:
    """Means over the episodes with 95% intervals: Wilson for the success and collision rates
    (also as ``*_ci95_lo`` / ``*_ci95_hi``), t for the others (``*_ci95`` half-widths)."""
    out: dict[str, float] = {}
    names = {"success": "success_rate", "crashed": "collision_rate", "avg_speed": "avg_speed",
             "return": "avg_reward", "length": "episode_length"}
    for k, name in names.items():
        v = np.asarray(per_episode[k], np.float64)
        if k in RATES:
            r = stats.rate_summary(v)
            out[name], out[name + "_ci95"] = r["mean"], r["ci95"]
            out[name + "_ci95_lo"], out[name + "_ci95_hi"] = r["lo"], r["hi"]
        else:
            mean, half = stats.t_interval(v)
            out[name], out[name + "_ci95"] = mean, (None if math.isnan(half) else half)
    out["episodes"] = int(np.asarray(per_episode["success"]).size)
    return out


def check_attack(attack_kind: str, k: float, scenarios=PAPER_SCENARIOS,
                 allowed=ATTACK_KINDS) -> None:
    """Raise ScenarioError naming the field unless the attack, K and scenarios are valid."""
    if attack_kind not in allowed:
        raise ScenarioError(f"attack={attack_kind!r} is invalid: allowed {', '.join(allowed)}")
    if not (isinstance(k, (int, float)) and not isinstance(k, bool) and math.isfinite(k)
            and k >= 0):
        raise ScenarioError(f"k={k!r} is invalid: noise intensity must be a finite number >= 0")
    for name in scenarios:
        if name not in SCENARIOS:
            raise ScenarioError(f"scenario={name!r} is invalid: allowed {', '.join(SCENARIOS)}")


SINGLE_TARGET = ("attack-first", "attack-second", "attack-random")  # one AV attacked


def eval_scenario(base: Scenario, name: str, k: float, attack_kind: str = "gaussian") -> Scenario:
    """``base`` as the test scenario ``name`` at noise intensity K under ``attack_kind``
    (validated; the ideal scenario attacks nobody, so nothing couples there)."""
    check_attack(attack_kind, k, (name,))
    ideal = name == "ideal"
    if attack.coupled(base) and not ideal and attack_kind not in ADAPTIVE_ATTACKS:
        raise ScenarioError(f"attack_drift={base.attack_drift!r} is invalid with attack="
                            f"{attack_kind!r}: it couples the adaptive attacks "
                            f"({', '.join(ADAPTIVE_ATTACKS)}); allowed 2 here")
    return base.replace(attack_k=0.0 if ideal else float(k), attack_target=SCENARIOS[name],
                        attack_kind="gaussian" if ideal else attack_kind,
                        attack_drift=2.0 if ideal else base.attack_drift)


def evaluate_scenarios(evaluator, net_params, base: Scenario, k: float, seed: int,
                       scenarios=PAPER_SCENARIOS, attack_kind: str = "gaussian",
                       single_evaluator=None) -> dict[str, dict[str, float]]:
    """Summaries of the evaluator in each named scenario at K under ``attack_kind``
    (``single_evaluator``, if given, serves the adaptive attacks on one AV)."""
    check_attack(attack_kind, k, scenarios)
    results = {}
    for name in scenarios:  # (the single-target path changes nothing for the drawn attacks)
        single = attack_kind in ADAPTIVE_ATTACKS and name in SINGLE_TARGET
        run = single_evaluator if single_evaluator and single else evaluator
        sc = eval_scenario(base, name, k, attack_kind)
        key = jax.random.fold_in(eval_key(seed), list(SCENARIOS).index(name))
        results[name] = summarize(jax.device_get(run(key, net_params, sc)))
    return results


# ---------------------------------------------------------------------------------------------
# Evaluations of trained runs (cached in their run directories)
# ---------------------------------------------------------------------------------------------


TARGET_OF = {name: ATTACK_TARGETS[code] for name, code in TEST_SCENARIOS.items()}  # ideal: none


_EVALUATORS: dict[tuple, Any] = {}


def evaluate_run(run_dir: str, k: float, episodes: int, policy: str = "sample",
                 seed: int = 0, cache: bool = True, attack: str = "gaussian",
                 scenarios: tuple[str, ...] | None = None,
                 overrides: dict[str, Any] | None = None,
                 weights: str = "kept") -> dict[str, Any]:
    """The evaluation of one run at K under ``attack`` in ``scenarios`` (default: the paper's
    three) on the fast backend, kept in ``eval_path`` in the run directory together with the
    other scenarios evaluated there. With ``cache``, scenarios already there with the same
    episodes and seed are reused and only the missing ones run; without, the requested ones are
    evaluated again. ``overrides`` (Scenario fields) evaluate in a changed scenario: nothing is
    read from or written to the run directory then. ``weights``: which of the run's weights
    (``WEIGHT_FILES``; the kept policy by default). ``attack`` may be a coupled one
    (``COUPLED_ATTACKS``: its kind at ``attack_drift`` = ``COUPLED_DRIFT``) or an unshared one
    (``UNSHARED_ATTACKS``: its kind with ``attack_unshared``), kept under its own name."""

    scenarios = tuple(scenarios or PAPER_SCENARIOS)
    check_attack(attack, k, scenarios, EVAL_ATTACKS)
    kind = {**COUPLED_ATTACKS, **UNSHARED_ATTACKS}.get(attack, attack)
    if policy not in ("sample", "greedy"):
        raise ScenarioError(f"policy={policy!r} is invalid: allowed sample, greedy")
    if kind == "learned" and weights != "kept":
        raise ScenarioError(f"weights={weights!r} is invalid with attack={attack!r}: the "
                            "adversaries were trained against the kept policy; allowed: kept")
    path = eval_path(run_dir, k, policy, attack, weights)
    out = {"k": k, "episodes": episodes, "policy": policy, "seed": seed, "attack": attack,
           "results": {}}
    if weights != "kept":
        out["weights"] = weights
    kept = None if overrides else kept_evaluation(path, episodes, seed)
    if kept:
        out["results"] = kept["results"]
    todo = tuple(s for s in scenarios if not cache or s not in out["results"])
    if not todo:
        return out
    net, params, conf = load_policy(run_dir, weights)
    drift = ({"attack_drift": COUPLED_DRIFT} if attack in COUPLED_ATTACKS else
             {"attack_unshared": True} if attack in UNSHARED_ATTACKS else {})
    base = scenario_of(conf, {**drift, **(overrides or {})} or None)
    evaluator = run_evaluator(net, episodes, base.horizon)
    single = run_evaluator(net, episodes, base.horizon, single_target=True)
    inputs = evaluator_input(params, policy)
    if kind == "learned":  # each target has its own adversary; nobody attacks "ideal"
        for name in todo:
            target = TARGET_OF[name]
            if target == "none":
                out["results"].update(evaluate_scenarios(evaluator, inputs, base, k, seed,
                                                            (name,), "gaussian"))
                continue
            director, d_params, _ = load_adversary(run_dir, target, k, policy)
            run = run_evaluator(net, episodes, base.horizon, director=director)
            one = run_evaluator(net, episodes, base.horizon, single_target=True,
                                director=director)
            out["results"].update(evaluate_scenarios(
                run, evaluator_input(params, policy, d_params), base, k, seed, (name,), kind,
                one))
    else:
        out["results"].update(evaluate_scenarios(evaluator, inputs, base, k, seed, todo,
                                                    kind, single))
    if not overrides:
        atomic_write_text(path, json.dumps(out, indent=2) + "\n")
    return out


def kept_evaluation(path: str, episodes: int, seed: int = 0) -> dict[str, Any] | None:
    """The evaluation stored at ``path`` if it was made with these episodes and evaluation
    seed (the same initial states), else None."""
    if not os.path.exists(path):
        return None
    with open(path) as f:
        kept = json.load(f)
    return kept if kept.get("episodes") == episodes and kept.get("seed", 0) == seed else None


def run_evaluator(net, episodes: int, horizon: int, single_target: bool = False,
                  director=None):
    """The compiled evaluator of a trained network: one per network shape and episode count
    (not per run, action choice, K or attack); it takes ``evaluator_input(params, policy)``.
    ``single_target``: the cheaper one for the adaptive attacks on one AV (a network whose
    outputs per AV read that AV's rows only). With a learned adversary's network ``director``
    the input also holds the adversary's parameters."""

    key = (net, episodes, horizon, single_target, director)
    if key not in _EVALUATORS:
        def act(p, k, obs, mask):  # the action choice is an input: one program serves both
            return policy_fn(net, p["greedy"])(p["policy"], k, obs, mask)

        _EVALUATORS[key] = make_evaluator(
            act, episodes, horizon, victim=lambda p, o: net.apply(p["policy"], o),
            single_target=single_target, window=net.window,
            director=None if director is None else (
                lambda p, o: director.apply(p["director"], o)[0]))
    return _EVALUATORS[key]


def evaluator_input(params, policy: str, director_params=None) -> dict[str, Any]:
    """What ``run_evaluator``'s evaluators take: the policy's parameters, the action choice
    (sample | greedy) and a learned adversary's parameters, if any."""
    out = {"policy": params, "greedy": np.asarray(policy == "greedy")}
    if director_params is not None:
        out["director"] = director_params
    return out
