"""Training runs: ``camappo train --algo {mappo,ad-mappo,ca-mappo,maacktr} [--k-target K] --seed S --out DIR``.

A run directory holds ``config.json`` (everything resolved), ``metrics.jsonl`` (one line per
update), ``checkpoints/latest.msgpack`` (written atomically every ``checkpoint_every`` updates;
msgpack via flax.serialization, which executes no code when loaded) and, at the end,
``policy.msgpack`` (network parameters only). ``--resume`` continues from the latest checkpoint,
dropping metric lines written after it, so no finished work is lost or counted twice.

- MAPPO trains without noise; Ad-MAPPO with the attack on the first-straight AV at K_target from
  the start; CA-MAPPO with that attack at the curriculum's K (Algorithm 1): every
  ``test_every`` updates the greedy policy is tested for ``test_episodes`` episodes with each
  number of AVs in ``test_av_counts`` at the current K, and K rises on a new best average reward.
- MAACKTR trains without noise, with the K-FAC learner of ``camappo.algos.acktr``; everything
  else (run directory, metrics, checkpoints, resume, evaluation) is the same code.
- ATLA (``--algo atla --victim RUN_DIR``, an option beyond the paper) hardens a trained PPO-family
  policy: it trains on from that policy while a learned adversary trains against it, one update
  each in turn (``camappo.algos.adversary.make_atla_update``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from camappo.algos import acktr, ppo
from camappo.algos.actor_critic import RunnerState, make_network
from camappo.algos.curriculum import Curriculum, CurriculumConfig, default_curriculum
from camappo.experiments import evaluate as ev
from camappo.experiments.evaluate import TARGET_OF, evaluator_input, run_evaluator
from camappo.experiments.rundir import (
    NETWORK_FIELDS, RUN_PATHS, WEIGHT_FILES, CheckpointError, adversary_dir, each_path,
    load_policy, network_fields, recorded_path, round_of,
)
from camappo.scenario import (
    ADAPTIVE_ATTACKS, ATTACK_KINDS,
    ATTACK_NONE, ATTACK_TARGETS, PAPER_TRAIN_ATTACK, TRAFFIC_MIXTURE, TRAFFIC_MODES,
    TRAIN_ATTACK_TARGETS, Scenario, ScenarioError, require_ints,
)
from camappo.util import atomic_write_bytes, atomic_write_text

ALGOS = ("mappo", "ad-mappo", "ca-mappo", "maacktr", "adversary", "atla")
PPO_FAMILY = ("mappo", "ad-mappo", "ca-mappo", "atla")  # policies atla can harden
NOISELESS = ("mappo", "maacktr")  # trained in the ideal environment
TRAIN_ATTACKS = {name: ATTACK_TARGETS.index(name) for name in TRAIN_ATTACK_TARGETS}


# Checkpoint selection (TrainConfig.select_every): validation episodes per action choice (a
# run in the traffic mixture: half as many in each of its modes), and the share of the updates
# after which the validations start.
SELECT_EPISODES, SELECT_FROM = 256, 0.5
# TrainConfig.select_score: how a validation's success rates make its score
SELECT_SCORES = {"mean": np.mean, "worst": np.min}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    algo: str = "mappo"
    """mappo, maacktr (no noise), ad-mappo (attack at K_target throughout), ca-mappo (curriculum);
    adversary: the learned attack's director against the frozen policy of ``victim``
    (``camappo.algos.adversary``; ``camappo attack``); atla: the policy of ``victim`` trained
    on against a director that learns beside it (ATLA-style hardening)."""
    k_target: float | None = None
    """Target noise intensity (required for ad-mappo and ca-mappo; None for mappo and maacktr);
    for adversary and atla, the K of the director's box."""
    seed: int = 0
    """Seed of the training stream (network init, environments, sampling)."""
    ppo: ppo.PPOConfig = ppo.PPOConfig()
    """Hyperparameters of the PPO family (mappo, ad-mappo, ca-mappo)."""
    acktr: acktr.ACKTRConfig = acktr.ACKTRConfig()
    """Hyperparameters of maacktr."""
    curriculum: CurriculumConfig | None = None
    """CA-MAPPO's K0 and dK (k_target is taken from k_target)."""
    test_every: int = 10
    """Updates between curriculum tests (T_testing)."""
    test_episodes: int = 16
    """Episodes per AV count in each curriculum test (c)."""
    test_av_counts: tuple[int, ...] = (4, 5, 6)
    """AV counts tested in each curriculum test."""
    test_policy: str = "greedy"
    """Action choice in the curriculum tests: "greedy" (the runs in results/) or "sample" (what
    the evaluation uses; for policies whose greedy choice is much worse than sampling)."""
    checkpoint_every: int = 10
    """Updates between checkpoints."""
    train_attack: str = PAPER_TRAIN_ATTACK
    """Whose observation Ad-/CA-MAPPO's training attack (or the adversary) perturbs: the paper
    trains against the attack that hurt its noise-free MAPPO most (Table 2: the first straight);
    "second-straight",
    "either-straight" (AV 0 or AV 1, 1/2 each per episode), "random" (one present AV drawn
    per episode), "all" (every AV's observation attacked) and "all-or-none" (every AV in half of
    the episodes, nobody in the others) are the alternatives. The kind of
    the training attack is the scenario's ``attack_kind`` (gaussian, Eq. 13, or uniform)."""
    victim: str | None = None
    """The run directory of the policy an adversary attacks, or that atla hardens (algos
    adversary and atla only; atla starts from its policy.msgpack and keeps its network).
    ``config.json`` records it relative to the run directory, so results stay valid when moved."""
    population: tuple[str, ...] = ()
    """atla only, an option beyond ATLA (mixed hardening): run directories of learned
    adversaries (e.g. those ``camappo attack`` trained against the earlier rounds) kept frozen;
    an episode of the policy's rollout is attacked by one of them (uniformly) with probability
    ``population_share``. Recorded relative to the run directory, like ``victim``."""
    population_share: float = 0.0
    """atla only: the probability that an episode's attacker is a frozen director of
    ``population`` rather than the director learning beside the policy (0: ATLA)."""
    gaussian_share: float = 0.0
    """atla only: the probability that an episode is attacked by the paper's Gaussian noise
    (Eq. 13) at K = k_target instead of a director, on the same AVs (0: ATLA)."""
    victim_policy: str = "sample"
    """adversary only: how the frozen victim chooses its action while the adversary trains:
    ``sample`` (from its masked logits, as evaluations do by default) or ``greedy`` (the most
    likely action: the adversary for a greedy evaluation)."""
    hardening_round: int = 0
    """atla only, derived from the victim when left 0: 1 for a hardened plain run, 1 + the
    victim's round for a hardened atla run (summaries never average two rounds)."""
    select_every: int = 0
    """Checkpoint selection, a run option (0 = off: the run keeps its last policy, as in the
    paper): from half of the updates on, every ``select_every`` updates and after the last one
    the policy plays 256 validation episodes with sampled and again with greedy actions in the
    scenario it trains in at that moment (a run in the traffic mixture: 128 in each of its
    modes, so that a rare mode counts as much as a common one), and ``policy.msgpack`` is the
    policy of the best validation (``select_min_speed``, then ``select_score``; a tie keeps
    the later). The validation episodes are the same at every validation, so that policies are
    compared on the same traffic, and their keys come from the training stream, never the
    evaluation's. The last policy is kept beside it (``policy_last.msgpack``); the validations
    run inside the run's time. The PPO family only."""
    select_min_speed: float = 0.0
    """Speed floor of checkpoint selection, m/s (0 = none): a validation whose mean speed (of
    its sampled and greedy episodes) is below it ranks after every one that reaches it, so the
    run keeps the most successful of the checkpoints that drive at least this fast, and the
    most successful of all only when none does. Success and speed trade against each other
    late in training; the floor says which speed a user asks for."""
    select_score: str = "mean"
    """How a validation's success rates (sampled and greedy; in each mode of the traffic
    mixture) make its score: ``mean`` (their mean) or ``worst`` (the lowest: the kept policy
    must be safe whichever way its actions are chosen, in whichever traffic)."""

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ScenarioError(f"algo={self.algo!r} is invalid: allowed {', '.join(ALGOS)}")
        if self.algo in NOISELESS and self.k_target is not None:
            raise ScenarioError(f"k_target is invalid for {self.algo} (it trains without noise): "
                                "omit it")
        if self.algo not in NOISELESS:
            k = self.k_target
            if not isinstance(k, (int, float)) or not math.isfinite(k) or k < 0:
                raise ScenarioError(f"k_target={k!r} is invalid: {self.algo} needs a finite K >= 0")
        if (self.algo in ("adversary", "atla")) != (self.victim is not None):
            raise ScenarioError(f"victim={self.victim!r} is invalid for algo={self.algo!r}: "
                                "adversary and atla need the victim's run directory, the "
                                "others none")
        if self.train_attack not in TRAIN_ATTACKS:
            raise ScenarioError(f"train_attack={self.train_attack!r} is invalid: allowed "
                                f"{', '.join(TRAIN_ATTACKS)}")
        if self.test_policy not in ("greedy", "sample"):
            raise ScenarioError(f"test_policy={self.test_policy!r} is invalid: allowed greedy, "
                                "sample")
        require_ints(self, ("select_every",), minimum=0)
        if self.select_every and self.algo in ("maacktr", "adversary", "atla"):
            raise ScenarioError(f"select_every={self.select_every!r} is invalid for algo="
                                f"{self.algo!r}: checkpoint selection keeps the best AV policy "
                                "of mappo, ad-mappo and ca-mappo only; allowed 0")
        floor = self.select_min_speed
        if not (isinstance(floor, (int, float)) and not isinstance(floor, bool)
                and math.isfinite(floor) and floor >= 0.0):
            raise ScenarioError(f"select_min_speed={floor!r} is invalid: allowed a speed in m/s "
                                ">= 0 (0: no floor)")
        if self.select_score not in SELECT_SCORES:
            raise ScenarioError(f"select_score={self.select_score!r} is invalid: allowed "
                                f"{', '.join(SELECT_SCORES)}")
        if not self.select_every and (self.select_min_speed or self.select_score != "mean"):
            raise ScenarioError("select_min_speed and select_score are invalid without "
                                "select_every: they set checkpoint selection; allowed their "
                                "defaults (0, mean) or a select_every > 0")
        if self.algo == "adversary" and self.ppo.obs_stack != 1:
            raise ScenarioError(f"obs_stack={self.ppo.obs_stack} is invalid for algo='adversary':"
                                " the adversary reads the attacked AV's current observation; "
                                "allowed 1")
        if isinstance(self.population, str):  # tuple() would split it into characters
            raise ScenarioError(f"population={self.population!r} is invalid: allowed a list of "
                                "run directories")
        object.__setattr__(self, "population", tuple(self.population))
        for name in ("population_share", "gaussian_share"):
            v = getattr(self, name)
            if (not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v)
                    or not 0 <= v <= 1):
                raise ScenarioError(f"{name}={v!r} is invalid: allowed a probability in [0, 1]")
            if v and self.algo != "atla":
                raise ScenarioError(f"{name}={v!r} is invalid for algo={self.algo!r}: only atla "
                                    "mixes attackers; allowed 0")
        if self.victim_policy not in ("sample", "greedy"):
            raise ScenarioError(f"victim_policy={self.victim_policy!r} is invalid: allowed "
                                "sample, greedy")
        if self.victim_policy != "sample" and self.algo != "adversary":
            raise ScenarioError(f"victim_policy={self.victim_policy!r} is invalid for algo="
                                f"{self.algo!r}: only an adversary has a frozen victim; "
                                "allowed sample")
        if self.population_share + self.gaussian_share > 1:
            raise ScenarioError(f"population_share={self.population_share!r} + gaussian_share="
                                f"{self.gaussian_share!r} is invalid: allowed a sum <= 1")
        if bool(self.population) != bool(self.population_share):
            raise ScenarioError(f"population_share={self.population_share!r} is invalid with "
                                f"{len(self.population)} frozen directors in population: "
                                "allowed > 0 with a population, 0 without")
        require_ints(self, ("seed", "hardening_round"), minimum=0)
        if self.algo != "atla" and self.hardening_round:
            raise ScenarioError(f"hardening_round={self.hardening_round!r} is invalid for "
                                f"algo={self.algo!r}: only atla hardens; allowed 0")
        if self.algo == "atla" and not self.hardening_round:
            object.__setattr__(self, "hardening_round", round_of(self.victim) + 1)
        require_ints(self, ("test_every", "test_episodes", "checkpoint_every"))

    def curriculum_config(self) -> CurriculumConfig:
        base = self.curriculum or default_curriculum(self.k_target)
        return dataclasses.replace(base, k_target=float(self.k_target))

    @property
    def learner(self):
        """The active learner's hyperparameters."""
        return self.acktr if self.algo == "maacktr" else self.ppo

    def make_update(self, scenario: Scenario):
        """The learner's (net, optimizer, init, update) in ``scenario``."""
        if self.algo == "maacktr":
            return acktr.make_update(self.acktr, scenario)
        if self.algo == "adversary":
            from camappo.algos.adversary import rollout_against

            victim_net, victim_params, _ = load_policy(self.victim)
            # its first episodes attacked too: it learns nothing where nobody is attacked
            attacked = _training_scenario(self, scenario, float(self.k_target))
            # the director reads the paper's five columns, a cross-checked victim its own
            return ppo.make_update(self.ppo, attacked.replace(v2v_check=False), rollout_against(
                victim_net, victim_params, greedy=self.victim_policy == "greedy",
                v2v={"v2v_check": scenario.v2v_check, "v2v_repair": scenario.v2v_repair}))
        if self.algo == "atla":
            from camappo.algos.adversary import make_atla_update

            victim_net, victim_params, conf = load_policy(self.victim)
            require_ppo_victim(self.victim, conf)
            differ = [f"{n}={getattr(self.ppo, n)!r} (the victim's: {getattr(victim_net, n)!r})"
                      for n in NETWORK_FIELDS
                      if _as_json(getattr(self.ppo, n)) != _as_json(getattr(victim_net, n))]
            if differ:
                raise ScenarioError(f"{', '.join(differ)} is invalid for algo='atla': the "
                                    "hardened policy keeps the victim's network")
            attacked = _training_scenario(self, scenario, float(self.k_target))
            population = None
            if self.population:  # one pytree, the directors stacked on a leading axis
                members = [load_director(self, path) for path in self.population]
                population = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *members)
            return make_atla_update(self.ppo, attacked, victim_params, population,
                                    self.population_share, self.gaussian_share)
        return ppo.make_update(self.ppo, scenario)

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out.pop("ppo" if self.algo == "maacktr" else "acktr")  # only the learner that runs
        if self.algo == "ca-mappo":  # the K0 / dK in force, not "defaults" that may change
            out["curriculum"] = dataclasses.asdict(self.curriculum_config())
        return out


CURRICULUM_FIELDS = ("k0", "k_step", "test_every", "test_episodes", "test_av_counts",
                     "test_policy")


RUN_OPTIONS = ("select_every", "select_min_speed", "select_score")
"""TrainConfig fields that ``--hp FIELD=VALUE`` (``overrides``) may set beside the learner's."""


def config_scenario(config, items=(), traffic: str | None = None) -> Scenario:
    """The scenario a configuration (its name, or a ``camappo.configs.Config``) trains in (its
    traffic mode and Scenario overrides; None: the paper's), then ``--traffic`` and ``--set``
    ``items`` on top."""
    from camappo.configs import config_named
    from camappo.util import scenario_overrides

    base: dict[str, Any] = {}
    if config is not None:
        named = config_named(config) if isinstance(config, str) else config
        base = scenario_overrides(list(named.scenario), named.traffic)
    return Scenario().with_overrides(**{**base, **scenario_overrides(items, traffic)})


def config_from_args(algo: str, k_target, seed: int = 0, total_env_steps: int | None = None,
                     overrides=(), train_attack: str = PAPER_TRAIN_ATTACK,
                     curriculum=(), victim: str | None = None, population=(),
                     population_share: float = 0.0, gaussian_share: float = 0.0,
                     victim_policy: str = "sample", config: str | None = None) -> TrainConfig:
    """A TrainConfig from command-line style values; ``overrides`` are FIELD=VALUE strings for
    the learner's config (PPOConfig, or ACKTRConfig for maacktr) or for the run's options
    (``RUN_OPTIONS``: checkpoint selection), ``curriculum`` for CA-MAPPO's Algorithm 1
    (CURRICULUM_FIELDS: K0, dK, T_testing in updates, c, the tested AV counts and the tests'
    action choice). ``config`` names a configuration of ``camappo.configs`` whose method and run
    options apply before ``overrides`` (its algorithm and budget are the caller's to take)."""
    from camappo.configs import config_named
    from camappo.util import parse_overrides

    if config is not None:
        named = config_named(config)
        if algo not in PPO_FAMILY or algo == "atla":
            raise ScenarioError(f"config={config!r} is invalid for algo={algo!r}: its options "
                                "are for mappo, ad-mappo and ca-mappo (atla keeps its victim's "
                                "network; maacktr has no such options)")
        overrides = list(named.options) + list(named.run) + list(overrides)

    cur = parse_overrides(list(curriculum))
    for name in cur:
        if name not in CURRICULUM_FIELDS:
            raise ScenarioError(f"{name}=...: unknown curriculum field; known: "
                                f"{', '.join(CURRICULUM_FIELDS)}")
    if cur and algo != "ca-mappo":
        raise ScenarioError(f"curriculum settings are invalid for algo={algo!r}: only ca-mappo "
                            "has a curriculum")
    over = parse_overrides(list(overrides))
    run = {n: over.pop(n) for n in RUN_OPTIONS if n in over}
    base = TrainConfig(algo=algo, k_target=k_target, seed=seed, train_attack=train_attack,
                       victim=victim, population=tuple(population),
                       population_share=population_share, gaussian_share=gaussian_share,
                       victim_policy=victim_policy,
                       **{n: cur[n] for n in CURRICULUM_FIELDS[2:] if n in cur}, **run)
    if algo == "atla":  # the network of the policy it hardens
        conf = load_policy(victim)[2]
        require_ppo_victim(victim, conf)
        stored = conf["train"]["ppo"]
        base = dataclasses.replace(base, ppo=dataclasses.replace(base.ppo,
                                                                 **network_fields(stored)))
    steps = {n: cur[n] for n in ("k0", "k_step") if n in cur}
    if steps:  # on top of the default K0 / dK (curriculum_config)
        base = dataclasses.replace(
            base, curriculum=dataclasses.replace(base.curriculum_config(), **steps))
    learner = base.learner
    known = {f.name for f in dataclasses.fields(learner)}
    for name in over:
        if name not in known:
            raise ScenarioError(f"{name}=...: unknown {type(learner).__name__} field; known: "
                                f"{', '.join(sorted(known))} (and the run's "
                                f"{', '.join(RUN_OPTIONS)})")
    if total_env_steps:
        over["total_env_steps"] = total_env_steps
    field = "acktr" if algo == "maacktr" else "ppo"
    cfg = dataclasses.replace(base, **{field: dataclasses.replace(learner, **over)})
    for path in cfg.population:
        load_director(cfg, path)  # a missing or unfit adversary fails here, not after compiling
    return cfg


def load_director(cfg: TrainConfig, path: str, field: str = "population"):
    """The parameters of the learned adversary in ``path``, checked to fit atla's director;
    errors name ``field``."""
    from camappo.algos.adversary import director_config

    try:
        net, params, conf = load_policy(path)
    except CheckpointError as err:
        raise ScenarioError(f"{field}={path!r} is invalid: {err}") from None
    if conf["train"]["algo"] != "adversary":
        raise ScenarioError(f"{field}={path!r} is invalid: its algo is "
                            f"{conf['train']['algo']!r}; allowed: a learned adversary's run "
                            "directory (camappo attack RUN_DIR writes RUN_DIR/adversary/...)")
    want = make_network(director_config(cfg.ppo))
    differ = [f"{n}={getattr(net, n)!r} (atla's director: {getattr(want, n)!r})"
              for n in NETWORK_FIELDS if _as_json(getattr(net, n)) != _as_json(getattr(want, n))]
    if differ:
        raise ScenarioError(f"{field}={path!r} is invalid: {', '.join(differ)}")
    return params


def require_ppo_victim(run_dir: str, conf: dict[str, Any]) -> None:
    """Fail unless the run of ``conf`` trained a PPO-family policy (what atla hardens)."""
    algo = conf["train"]["algo"]
    if algo not in PPO_FAMILY:
        raise ScenarioError(f"victim={run_dir!r} is invalid for algo='atla': its algo is "
                            f"{algo!r}; allowed: runs of {', '.join(PPO_FAMILY)}")


def _training_scenario(cfg: TrainConfig, base: Scenario, k: float) -> Scenario:
    if cfg.algo in NOISELESS:
        return base.replace(attack_k=0.0, attack_target=ATTACK_NONE)
    return base.replace(attack_k=float(k), attack_target=TRAIN_ATTACKS[cfg.train_attack])


class Run:
    """One training run in ``out``: fresh or resumed."""

    def __init__(self, cfg: TrainConfig, out: str, scenario: Scenario | None = None,
                 resume: bool = False, progress: bool = True) -> None:
        self.cfg, self.out, self.progress = cfg, out, progress
        self.scenario = scenario or Scenario()
        if self.scenario.attack_kind in ADAPTIVE_ATTACKS:
            raise ScenarioError(
                f"attack_kind={self.scenario.attack_kind!r} is invalid for training: the "
                "adaptive attacks need a fixed victim and are evaluation attacks (camappo "
                "evaluate --attack); training attacks allowed: "
                f"{', '.join(k for k in ATTACK_KINDS if k not in ADAPTIVE_ATTACKS)}")
        for name in ("v2v_check", "v2v_repair"):
            if getattr(self.scenario, name) and cfg.algo == "atla":
                raise ScenarioError(f"{name}=True is invalid for algo='atla': the hardened "
                                    "policy's rollouts build the five paper columns only")
        if self.scenario.v2v_check and cfg.algo != "maacktr" and cfg.ppo.smooth_coef > 0:
            raise ScenarioError(f"smooth_coef={cfg.ppo.smooth_coef!r} is invalid with "
                                "v2v_check=True: the regulariser perturbs the five paper "
                                "columns only; allowed 0")
        self.ckpt_path = os.path.join(out, "checkpoints", "latest.msgpack")
        self.metrics_path = os.path.join(out, "metrics.jsonl")
        if os.path.exists(out) and not os.path.isdir(out):
            raise ScenarioError(f"out={out!r} is invalid: it is a file, not a run directory")
        if resume and not os.path.exists(self.ckpt_path):
            if not os.path.exists(os.path.join(out, "config.json")):
                raise CheckpointError(f"--resume: {out!r} holds no run (no config.json, no "
                                      f"checkpoint at {self.ckpt_path})")
            # killed before its first checkpoint: nothing to continue, so it starts over
            require_same_config(out, cfg, self.scenario)
            if progress:
                print(f"--resume: {out!r} has no checkpoint yet (killed before the first); "
                      "starting it over")
            resume = False
        elif not resume and os.path.exists(self.ckpt_path):
            raise ScenarioError(f"out={out!r} already holds a run: pass --resume or a new folder")
        elif resume:  # a checkpoint of other settings would train on under the new ones, silently
            require_same_config(out, cfg, self.scenario)
        self.resume = resume
        self.net, _, self._init, self._update = cfg.make_update(self.scenario)
        self.curriculum = Curriculum(cfg.curriculum_config()) if cfg.algo == "ca-mappo" else None
        # checkpoint selection (TrainConfig.select_every): the best validation so far
        self.selecting = bool(cfg.select_every)
        self.best: dict[str, Any] = {"update": None, "score": -math.inf, "fast": False,
                                     "params": None}

    # -- persistence ------------------------------------------------------------------------
    def _save(self, runner: RunnerState) -> None:
        # The runner as its list of leaves (works for any optimizer state, kfac-jax's included;
        # PRNG keys as their data, wherever they are); msgpack executes no code when loaded.
        leaves = [jax.random.key_data(leaf) if _is_key(leaf) else leaf
                  for leaf in jax.tree_util.tree_leaves(runner)]
        state = {
            "leaves": {str(i): np.asarray(leaf) for i, leaf in enumerate(jax.device_get(leaves))},
            "curriculum": self.curriculum.state_dict() if self.curriculum else {},
        }
        if self.selecting and self.best["params"] is not None:
            state["selection"] = {
                "update": self.best["update"], "score": self.best["score"],
                "fast": self.best["fast"], "leaves": {str(i): np.asarray(leaf) for i, leaf in
                           enumerate(jax.tree_util.tree_leaves(self.best["params"]))}}
        atomic_write_bytes(self.ckpt_path, serialization.msgpack_serialize(state))

    def _load(self, template: RunnerState) -> RunnerState:
        t_leaves, treedef = jax.tree_util.tree_flatten(template)
        try:
            with open(self.ckpt_path, "rb") as f:
                raw = serialization.msgpack_restore(f.read())
            stored = raw["leaves"]
            if len(stored) != len(t_leaves):
                raise ValueError(f"{len(stored)} arrays, this configuration has {len(t_leaves)}")
            leaves = []
            for i, t in enumerate(t_leaves):
                value = np.asarray(stored[str(i)])
                data = jax.random.key_data(t) if _is_key(t) else t
                if value.shape != np.shape(data):
                    raise ValueError(f"array {i} has shape {value.shape}, expected "
                                     f"{np.shape(data)}")
                value = jnp.asarray(value, dtype=jnp.asarray(data).dtype)
                leaves.append(jax.random.wrap_key_data(value) if _is_key(t) else value)
        except FileNotFoundError:
            raise CheckpointError(f"checkpoint {self.ckpt_path} is missing") from None
        except Exception as err:  # msgpack / structure errors: say which file and why
            raise CheckpointError(
                f"checkpoint {self.ckpt_path} is corrupt or from another configuration: {err}"
            ) from None
        if self.curriculum and raw.get("curriculum"):
            self.curriculum.load_state_dict(raw["curriculum"])
        runner = jax.tree_util.tree_unflatten(treedef, leaves)
        p_leaves, p_def = jax.tree_util.tree_flatten(runner.params)
        if self.selecting and raw.get("selection"):
            sel = raw["selection"]
            best = [np.asarray(sel["leaves"][str(i)], dtype=np.asarray(t).dtype)
                    for i, t in enumerate(p_leaves)]
            self.best = {"update": int(sel["update"]), "score": float(sel["score"]),
                         "fast": bool(sel.get("fast", True)),  # written before the floor
                         "params": jax.tree_util.tree_unflatten(p_def, best)}
        return runner

    def _trim_metrics(self, upto: int) -> float:
        """Drop the metrics lines after update ``upto`` (written after the last checkpoint);
        returns the wall_s of the last line kept (0 without one)."""
        if not os.path.exists(self.metrics_path):
            return 0.0
        with open(self.metrics_path) as f:
            rows = [json.loads(l) for l in f if l.strip()]
        kept = [r for r in rows if r["update"] <= upto]
        atomic_write_text(self.metrics_path, "".join(json.dumps(r) + "\n" for r in kept))
        return float(kept[-1]["wall_s"]) if kept else 0.0

    # -- curriculum tests ---------------------------------------------------------------------
    def _test_reward(self, params, k: float, index: int) -> float:
        # the evaluation's own compiled program (one per network and episode count), the
        # action choice an input: a run's tests and its final evaluation compile once
        evaluator = run_evaluator(self.net, self.cfg.test_episodes, self.scenario.horizon)
        inputs = evaluator_input(params, self.cfg.test_policy)
        rewards = []
        for n in self.cfg.test_av_counts:
            sc = _training_scenario(self.cfg, self.scenario.with_overrides(av_count=(n, n)), k)
            key = jax.random.fold_in(ev.train_key(self.cfg.seed), 1_000_000 + index * 16 + n)
            rewards.append(float(np.mean(jax.device_get(evaluator(key, inputs, sc))["return"])))
        return float(np.mean(rewards))

    # -- checkpoint selection -----------------------------------------------------------------
    def _validate(self, params, k: float) -> dict[str, list[float]]:
        """Success rates and mean speeds (m/s), [sampled, greedy], of ``params`` on the run's
        validation episodes: the same keys at every validation (from the training stream, apart
        from the curriculum tests' and the evaluation's), in the scenario the run trains in at
        K. A run in the traffic mixture validates in each of its modes apart: [sampled in each
        mode (``TRAFFIC_MODES``' order), then greedy in each]. Selection scores the success
        rates; the speeds are logged beside them."""
        scenarios, episodes = self._validation_scenarios(k)
        evaluator = run_evaluator(self.net, episodes, self.scenario.horizon)
        key = jax.random.fold_in(ev.train_key(self.cfg.seed), 2_000_000)
        out = {"success": [], "avg_speed": []}
        for policy in ("sample", "greedy"):
            for one in scenarios:
                played = jax.device_get(evaluator(key, evaluator_input(params, policy), one))
                for name in out:
                    out[name].append(float(np.mean(played[name])))
        return out

    def _validation_scenarios(self, k: float) -> tuple[list[Scenario], int]:
        """The scenarios of a validation at K and its episodes in each."""
        sc = _training_scenario(self.cfg, self.scenario, k)
        if sc.traffic != TRAFFIC_MIXTURE:
            return [sc], SELECT_EPISODES
        # each mode apart: under the mixture's shares a rare mode would weigh little
        return [sc.with_overrides(traffic=m) for m in TRAFFIC_MODES], SELECT_EPISODES // 2

    def _selects_at(self, done: int) -> bool:
        # the last policy always competes, whatever the spacing
        last = self.cfg.learner.num_updates
        return (self.selecting and (done % self.cfg.select_every == 0 or done == last)
                and done > SELECT_FROM * last)

    # -- the loop ---------------------------------------------------------------------------
    def train(self) -> dict[str, Any]:
        cfg = self.cfg
        os.makedirs(self.out, exist_ok=True)
        atomic_write_text(os.path.join(self.out, "config.json"),
                          json.dumps(config_record(cfg, self.scenario, self.out), indent=2,
                                     default=str) + "\n")
        runner = self._init(ev.train_key(cfg.seed))
        logged_wall = 0.0
        if self.resume:
            runner = self._load(runner)
            logged_wall = self._trim_metrics(int(runner.update))
        elif os.path.exists(self.metrics_path):  # lines of a run killed before its checkpoint
            os.remove(self.metrics_path)
        k = self.curriculum.k if self.curriculum else (cfg.k_target or 0.0)
        steps_per_update = cfg.learner.steps_per_update
        start, total = int(runner.update), cfg.learner.num_updates
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=total * steps_per_update, initial=start * steps_per_update,
                       unit="step", unit_scale=True, desc=f"{cfg.algo} seed {cfg.seed}")
        # a resumed run's wall_s goes on from its last logged line, so that it is the training
        # time of the whole run (the time lost between the checkpoint and the kill excepted)
        t0 = time.perf_counter() - logged_wall
        t_start = time.perf_counter()
        last: dict[str, Any] = {}
        for u in range(start, total):
            runner, metrics = self._update(runner, _training_scenario(cfg, self.scenario, k))
            metrics = {name: float(v) for name, v in jax.device_get(metrics).items()}
            done = u + 1
            elapsed = time.perf_counter() - t0
            test_reward = None
            if self.curriculum and done % cfg.test_every == 0:
                test_reward = self._test_reward(runner.params, k, done)
                k = self.curriculum.update(test_reward)
            validation = None
            if self._selects_at(done):
                validation = self._validate(runner.params, k)
                fast, score = selection_rank(validation, cfg.select_min_speed, cfg.select_score)
                if (fast, score) >= (self.best["fast"], self.best["score"]):
                    self.best = {"update": done, "score": score, "fast": fast,
                                 "params": jax.device_get(runner.params)}
                elapsed = time.perf_counter() - t0
            line = {"update": done, "env_steps": done * steps_per_update, "wall_s": elapsed,
                    "steps_per_s": (done - start) * steps_per_update
                    / max(time.perf_counter() - t_start, 1e-9),
                    "k": metrics.pop("k"), "test_reward": test_reward, **metrics}
            if self.selecting:
                line["validation_success"] = None if validation is None else validation["success"]
                line["validation_speed"] = None if validation is None else validation["avg_speed"]
            with open(self.metrics_path, "a") as f:
                f.write(json.dumps(line) + "\n")
            if done % cfg.checkpoint_every == 0 or done == total:
                self._save(runner)
            if bar is not None:
                bar.update(steps_per_update)
                bar.set_postfix(reward=f"{line['episode_return']:.1f}",
                                success=f"{line['episode_success']:.2f}", K=f"{line['k']:.2f}")
            last = line
        if bar is not None:
            bar.close()
        final = jax.device_get(runner.params)
        if self.selecting:
            atomic_write_bytes(os.path.join(self.out, WEIGHT_FILES["last"]),
                               serialization.to_bytes(final))
            if self.best["params"] is not None:  # no validation: a run shorter than its period
                final = self.best["params"]
            atomic_write_text(os.path.join(self.out, "selection.json"), json.dumps(
                {"update": self.best["update"], "score": self.best["score"],
                 "last_update": total, "episodes": self._validation_scenarios(0.0)[1],
                 "min_speed": cfg.select_min_speed, "reaches_min_speed": self.best["fast"],
                 "score_of": cfg.select_score},
                indent=1) + "\n")
        atomic_write_bytes(os.path.join(self.out, "policy.msgpack"),
                           serialization.to_bytes(final))
        return last


def selection_rank(validation: dict[str, list[float]], min_speed: float,
                   score: str = "mean") -> tuple[bool, float]:
    """How checkpoint selection ranks a validation (``Run._validate``'s rates and speeds,
    [sampled, greedy], each per mode under the traffic mixture): first whether its mean speed
    reaches ``min_speed`` (m/s, TrainConfig.select_min_speed), then its success score
    (TrainConfig.select_score: the mean of the rates, or the worst); the larger pair wins."""
    return (float(np.mean(validation["avg_speed"])) >= min_speed,
            float(SELECT_SCORES[score](validation["success"])))


def _is_key(leaf) -> bool:
    dtype = getattr(leaf, "dtype", None)
    return dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)


def _as_json(value) -> Any:
    return json.loads(json.dumps(value, default=str))


def config_record(cfg: TrainConfig, scenario: Scenario, run_dir: str | None = None
                  ) -> dict[str, Any]:
    """What ``config.json`` of ``run_dir`` holds for ``cfg`` trained in ``scenario`` (the
    paths of the victim and the director relative to ``run_dir``)."""
    train = cfg.to_dict()
    if run_dir is not None:
        for name in RUN_PATHS:
            train[name] = each_path(
                train[name],
                lambda p: os.path.relpath(os.path.abspath(p), os.path.abspath(run_dir)))
    return {"train": train, "scenario": dataclasses.asdict(scenario)}


def _differences(stored, wanted, path: str = "") -> list[str]:
    if isinstance(stored, dict) and isinstance(wanted, dict):
        out = []
        for name in sorted(set(stored) | set(wanted)):
            out += _differences(stored.get(name, "<absent>"), wanted.get(name, "<absent>"),
                                f"{path}.{name}" if path else name)
        return out
    return [] if stored == wanted else [f"{path}: {stored!r} in the run, {wanted!r} now"]


def require_same_config(run_dir: str, cfg: TrainConfig, scenario: Scenario) -> None:
    """Fail, naming the fields, when ``run_dir/config.json`` records other settings than
    ``cfg`` and ``scenario`` (a changed default, another override): resuming or reusing that run
    would mix two configurations. A run directory without config.json passes (nothing to say)."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        return
    try:
        with open(path) as f:
            stored = json.load(f)
        # A field added after the run was trained has a default that keeps the old behaviour:
        # absent from the run's record means that default (of the scenario, the learner's
        # config and TrainConfig).
        learner = "acktr" if cfg.algo == "maacktr" else "ppo"
        defaults = _as_json(config_record(TrainConfig(
            algo=cfg.algo, k_target=cfg.k_target, victim=cfg.victim,
            **{learner: type(getattr(cfg, learner))()}), Scenario()))
        train = {**defaults["train"], **stored["train"]}
        if isinstance(stored["train"].get(learner), dict):
            train[learner] = {**defaults["train"][learner], **stored["train"][learner]}
        stored = {"train": train, "scenario": {**defaults["scenario"], **stored["scenario"]}}
        for name in RUN_PATHS:  # the same run directory, however the path was written
            train[name] = each_path(train.get(name), lambda p: recorded_path(run_dir, p))
    except (ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{path} is corrupt: {err!r}") from None
    wanted = _as_json(config_record(cfg, scenario))
    for name in RUN_PATHS:
        wanted["train"][name] = each_path(getattr(cfg, name),
                                           lambda p: os.path.normpath(os.path.abspath(p)))
    diff = _differences(stored, wanted)
    if diff:
        shown = "; ".join(diff[:5]) + (f"; and {len(diff) - 5} more" if len(diff) > 5 else "")
        raise ScenarioError(f"{run_dir!r} was trained with other settings ({shown}): use the "
                            "same settings, or a new folder for the new ones")




ADVERSARY_STEPS = 1_000_000  # default training budget of a learned adversary (env decisions)


def train_adversary(run_dir: str, target: str, k: float, steps: int = ADVERSARY_STEPS,
                    seed: int = 0, overrides=(), resume: bool = False,
                    progress: bool = True, policy: str = "sample") -> dict[str, Any]:
    """Train the learned adversary of ``run_dir`` (the frozen victim, acting by ``policy``) for
    ``target`` at K into ``adversary_dir``; returns its last metrics line."""
    allowed = [t for t in TARGET_OF.values() if t != "none"]
    if target not in allowed:
        raise ScenarioError(f"target={target!r} is invalid: allowed {', '.join(allowed)}")
    conf = load_policy(run_dir)[2]  # a clear error for a missing or unfinished victim
    if conf["train"]["algo"] == "adversary":
        raise ScenarioError(f"run_dir={run_dir!r} is invalid: it is an adversary; name the "
                            "victim's run directory")
    cfg = config_from_args("adversary", k, seed, steps, list(overrides), target,
                           victim=os.path.abspath(run_dir), victim_policy=policy)
    return Run(cfg, adversary_dir(run_dir, target, k, policy), ev.scenario_of(conf),
               resume=resume,
               progress=progress).train()


# ---------------------------------------------------------------------------------------------
# The defence (camappo.configs.DEFENCE): a base learner, then its hardening rounds
# ---------------------------------------------------------------------------------------------
def defence_stage_dir(out: str, stage: int, defence=None) -> str:
    """Where stage ``stage`` (0: the base learner, 1..R: the hardening rounds) of the defence
    trained into ``out`` lives: the last round in ``out`` itself (the defended policy), the
    others in ``out/stages/``."""
    from camappo.configs import DEFENCE

    defence = defence or DEFENCE
    if stage == len(defence.rounds):
        return out
    return os.path.join(out, "stages", "base" if stage == 0 else f"round{stage}")


def defence_config(chain: int, stage: int, out: str, defence=None) -> TrainConfig:
    """The TrainConfig of stage ``stage`` of the defence chain of seed ``chain`` trained into
    ``out``: the base learner (``DEFENCE.base``), or hardening round ``stage``, which trains on
    from the stage before it against a director learning beside it, a population of the
    adversaries trained against the rounds before it, and the paper's noise. Built from the
    definition alone (no stage needs to exist), so that a finished defence is checked against
    it."""
    from camappo.configs import DEFENCE
    from camappo.util import parse_overrides

    defence = defence or DEFENCE
    if stage == 0:
        base = defence.base
        return config_from_args(base.algo, base.k_target, chain, base.total_env_steps,
                                base.options, base.train_attack)
    rnd = defence.rounds[stage - 1]
    learner = dataclasses.replace(ppo.PPOConfig(), total_env_steps=defence.round_steps,
                                  **parse_overrides(list(defence.round_options + rnd.options)))
    population = tuple(adversary_dir(defence_stage_dir(out, j, defence), defence.adversary_target,
                                     defence.k_target) for j in range(1, stage)
                       ) if rnd.population_share else ()
    return TrainConfig(algo="atla", k_target=defence.k_target, seed=rnd.seed(chain), ppo=learner,
                       train_attack=rnd.train_attack,
                       victim=defence_stage_dir(out, stage - 1, defence), population=population,
                       population_share=rnd.population_share, gaussian_share=rnd.gaussian_share,
                       hardening_round=stage)


def train_defence(chain: int, out: str, scenario: Scenario | None = None, progress: bool = True,
                  defence=None) -> None:
    """Train (or resume) the defence chain of seed ``chain`` into ``out``: each stage that has
    no policy yet (resumed from its checkpoint if it has one), and after each round but the last
    the learned adversary that joins the next rounds' population. Finished stages are checked
    against the definition and kept."""
    from camappo.configs import DEFENCE

    defence = defence or DEFENCE
    scenario = scenario or Scenario()
    last = len(defence.rounds)
    for stage in range(last + 1):
        run_dir = defence_stage_dir(out, stage, defence)
        cfg = defence_config(chain, stage, out, defence)
        if os.path.exists(os.path.join(run_dir, "config.json")):
            require_same_config(run_dir, cfg, scenario)
        if not os.path.exists(os.path.join(run_dir, "policy.msgpack")):
            if progress:
                print(f"defence seed {chain}: stage {stage} of {last} "
                      f"({'base' if stage == 0 else f'hardening round {stage}'})", flush=True)
            resume = os.path.exists(os.path.join(run_dir, "checkpoints", "latest.msgpack"))
            Run(cfg, run_dir, scenario, resume=resume, progress=progress).train()
        if 1 <= stage < last and any(r.population_share for r in defence.rounds[stage:]):
            adv = adversary_dir(run_dir, defence.adversary_target, defence.k_target)
            if not os.path.exists(os.path.join(adv, "policy.msgpack")):
                train_adversary(run_dir, defence.adversary_target, defence.k_target,
                                defence.adversary_steps, overrides=defence.adversary_options,
                                progress=progress,
                                resume=os.path.exists(os.path.join(adv, "checkpoints",
                                                                   "latest.msgpack")))


# The gate (camappo.configs.GATE): two learners trained apart, composed
# ---------------------------------------------------------------------------------------------
GATE_PARTS = ("fast", "robust")


def gate_config(seed: int, part: str, overrides=(), gate=None) -> TrainConfig:
    """The TrainConfig of the gate's ``part`` ("fast" or "robust") of seed ``seed``, from its
    definition (``gate``, by default ``camappo.configs.GATE``) with the rollout ``overrides``
    on top."""
    from camappo.configs import GATE

    named = getattr(gate or GATE, part)
    options = list(named.options) + list(named.run) + list(overrides)
    return config_from_args(named.algo, named.k_target, seed, named.total_env_steps, options,
                            named.train_attack)


def train_gate(seed: int, out: str, items=(), traffic: str | None = None, progress: bool = True,
               overrides=(), gate=None) -> None:
    """Train (or resume) both parts of the gate of seed ``seed`` into ``out/fast`` and
    ``out/robust`` (each in its own scenario, ``--set`` ``items`` and ``traffic`` on top), then
    compose them in ``out`` (``rundir.write_gate``). Finished parts are checked against the
    definition (``gate``, by default ``camappo.configs.GATE``) and kept."""
    from camappo.configs import GATE
    from camappo.experiments.rundir import write_gate

    gate = gate or GATE
    for part in GATE_PARTS:
        run_dir = os.path.join(out, part)
        cfg = gate_config(seed, part, overrides, gate)
        scenario = config_scenario(getattr(gate, part), items, traffic)
        if os.path.exists(os.path.join(run_dir, "config.json")):
            require_same_config(run_dir, cfg, scenario)
        if not os.path.exists(os.path.join(run_dir, "policy.msgpack")):
            if progress:
                print(f"gate seed {seed}: its {part} part ({cfg.algo})", flush=True)
            resume = os.path.exists(os.path.join(run_dir, "checkpoints", "latest.msgpack"))
            Run(cfg, run_dir, scenario, resume=resume, progress=progress).train()
    if not os.path.exists(os.path.join(out, "config.json")):
        write_gate(os.path.join(out, "fast"), os.path.join(out, "robust"), out, gate.threshold)
