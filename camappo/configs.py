"""The named configurations of camappo, each defined here and nowhere else (plain data:
the command line lists them without importing JAX programs).

- ``recommended``: what to train for a policy that drives well and holds under the paper's
  noise: CA-MAPPO (K_target 5, trained against the attack on either straight AV) with the
  method options that measured best on the 10-minute budget (memory, each lane's nearest
  vehicles, an entropy cost late in training, a training reward with dearer merging, short
  headways and collisions, 64 x 64 units) and checkpoint selection with a speed floor. The
  learner of ``results/`` (its MAPPO and Ad-MAPPO rows take the same options).
- ``paper``: the paper's method, CA-MAPPO (Algorithm 1, K_target 5, trained against the attack
  on the first-straight AV) with this project's defaults; the learners of ``results/paper``.
- ``traffic-mixture``: the recommended configuration trained in every traffic mode (each
  episode's drawn) with mixed drivers, its checkpoints scored by their mean success over the
  modes and action choices: the learner of ``results/traffic`` that generalises.
- ``defence``: the policy that holds against adaptive attacks: Ad-MAPPO with 4 frames of memory
  trained under the paper's noise on every AV or none, then hardened in seven ATLA rounds
  (``DEFENCE``), the later ones against a population of the earlier rounds' learned
  adversaries, the last two with SA-PPO's smoothness regulariser. The defended rows of
  ``results/robustness``.
- ``gate``: the V2V consistency gate (``camappo.algos.gate``, ``GATE``): each AV follows MAPPO
  (the recommended options) while its view agrees with its teammates', else the recommended
  CA-MAPPO trained against a per-episode bias on every AV or none (this configuration), both
  on the repaired rows (``Scenario.v2v_repair``: an outvoted view reads its teammates'
  estimates); the defence of ``results/robustness`` that drives at MAPPO's speed noise-free.

``camappo train --config NAME`` trains one (``defence``: all its rounds; ``gate``: both its
parts; resumable),
``camappo reproduce`` grids them (presets ``results``, ``paper``, ``defence``). Measurements
behind each choice: docs/experiments.md.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Config:
    """One learner: the algorithm and its training attack, and the options beyond the paper."""

    algo: str
    """mappo, ad-mappo, ca-mappo, maacktr, or atla (a hardening round)."""
    k_target: float | None
    """K_target of the training attack (None: trained without noise)."""
    train_attack: str
    """Whose observation the training attack perturbs (TrainConfig.train_attack)."""
    total_env_steps: int
    """Training budget in environment decisions."""
    options: tuple[str, ...] = ()
    """PPOConfig FIELD=VALUE overrides: the method options beyond the paper (the paper: none)."""
    run: tuple[str, ...] = ()
    """TrainConfig FIELD=VALUE overrides of the run: checkpoint selection."""
    about: str = ""
    """What it is for, one line (``camappo train --help``)."""
    scenario: tuple[str, ...] = ()
    """Scenario FIELD=VALUE overrides of the training (the paper's scenario: none)."""
    traffic: str = "paper"
    """The traffic mode it trains in (``camappo.scenario.TRAFFIC_NAMES``)."""


@dataclasses.dataclass(frozen=True)
class Round:
    """One ATLA hardening round of the defence (``camappo train --algo atla``)."""

    seeds: tuple[int, ...]
    """The training seed of this round in the defence chains of seed 0, 1, 2 (the seeds its
    committed runs trained with); a chain of seed s >= 3 uses ``seeds[0] + 100 + s``."""
    train_attack: str
    """Whose observation the learned adversary (and the Gaussian episodes) attack."""
    population_share: float = 0.0
    """Share of episodes attacked by a frozen learned adversary of an earlier round (drawn
    uniformly among all earlier rounds')."""
    gaussian_share: float = 0.0
    """Share of episodes attacked by the paper's Gaussian noise at K_target instead."""
    options: tuple[str, ...] = ()
    """PPOConfig overrides beyond ``Defence.round_options``."""

    def seed(self, chain: int) -> int:
        return self.seeds[chain] if chain < len(self.seeds) else self.seeds[0] + 100 + chain


@dataclasses.dataclass(frozen=True)
class Defence:
    """The defence: a base learner, then hardening rounds, each starting from the last."""

    base: Config
    """The policy the first round hardens (memory: its network is every round's)."""
    rounds: tuple[Round, ...]
    round_options: tuple[str, ...]
    """PPOConfig overrides of every round (a smaller step size and entropy bonus: fine-tuning)."""
    round_steps: int
    """Training budget of each round in environment decisions."""
    k_target: float
    """The attack box of the rounds' adversaries, K sigma per feature (and the Gaussian K)."""
    adversary_target: str
    """Whom the learned adversary trained after each round attacks (it joins the population)."""
    adversary_steps: int
    """Training budget of each such adversary."""
    adversary_options: tuple[str, ...] = ()
    """PPOConfig overrides of those adversaries (their rollout size; the network stays
    ``camappo attack``'s, which the rounds' population requires)."""


_RECOMMENDED_OPTIONS = (
    "obs_stack=4", "merge_weight=16", "ent_anneal_frac=0.6", "ent_coef_final=-0.01",
    "lane_features=True", "headway_weight=12", "collision_weight=2000", "lane_by_road=True",
    "update_epochs=2", "hidden=(64,64)", "learning_rate=0.001",
)

CONFIGS: dict[str, Config] = {
    "recommended": Config(
        "ca-mappo", 5.0, "either-straight", 3_800_000, _RECOMMENDED_OPTIONS,
        run=("select_every=20", "select_min_speed=22", "select_score=worst"),
        about="CA-MAPPO on the best-measured options: drives well, holds under the paper's noise"),
    # The recommended learner trained on every traffic mode (one per episode) with mixed drivers
    "traffic-mixture": Config(
        "ca-mappo", 5.0, "either-straight", 3_800_000, _RECOMMENDED_OPTIONS,
        run=("select_every=20", "select_min_speed=22", "select_score=mean"),
        about="the recommended CA-MAPPO trained on a mixture of traffic modes and drivers",
        scenario=("hdv_drivers=mixed",), traffic="mixture"),
    "paper": Config("ca-mappo", 5.0, "first-straight", 3_200_000,
                    about="the paper's method (CA-MAPPO, K_target 5) with the defaults"),
    "defence": Config("ad-mappo", 5.0, "all-or-none", 3_200_000, ("obs_stack=4",),
                      about="memory + seven ATLA rounds: holds against adaptive attacks"),
    # The gate's robust part (GATE); ``camappo train --config gate`` trains both parts
    "gate": Config(
        "ca-mappo", 5.0, "all-or-none", 3_800_000, _RECOMMENDED_OPTIONS,
        run=("select_every=20", "select_min_speed=22", "select_score=worst"),
        about="MAPPO while the V2V views agree, else a bias-trained CA-MAPPO: fast and robust",
        scenario=("attack_kind=bias",)),
}


@dataclasses.dataclass(frozen=True)
class Gate:
    """The V2V consistency gate (``camappo.algos.gate``): two learners trained apart, composed."""

    fast: Config
    """The learner each AV follows while its view agrees with its teammates'."""
    robust: Config
    """The learner it follows once it does not."""
    threshold: float
    """Disagreement, in sigma of any feature, that raises the alarm."""


GATE = Gate(
    fast=dataclasses.replace(CONFIGS["recommended"], algo="mappo", k_target=None,
                             train_attack="first-straight", about="the gate's fast part"),
    robust=CONFIGS["gate"],
    threshold=0.5,
)

DEFENCE = Defence(
    base=CONFIGS["defence"],
    rounds=(
        Round((0, 1, 2), "all-or-none"),
        Round((3, 4, 5), "all-or-none"),
        Round((6, 7, 8), "all-or-none"),
        Round((12, 13, 14), "all-or-none", population_share=0.3, gaussian_share=0.3),
        Round((15, 16, 17), "either-straight", population_share=0.5, gaussian_share=0.2),
        Round((18, 19, 20), "either-straight", population_share=0.5, gaussian_share=0.2,
              options=("smooth_coef=0.1",)),
        Round((21, 25, 26), "either-straight", population_share=0.5, gaussian_share=0.2,
              options=("smooth_coef=0.1",)),
    ),
    round_options=("obs_stack=4", "learning_rate=0.0002", "ent_coef=0.005"),
    round_steps=1_000_000,
    k_target=5.0,
    adversary_target="second-straight",
    adversary_steps=1_000_000,
)


def config_named(name: str) -> Config:
    """The configuration ``name``; an unknown name fails, naming the allowed ones."""
    from camappo.scenario import ScenarioError

    if name not in CONFIGS:
        raise ScenarioError(f"config={name!r} is invalid: allowed {', '.join(CONFIGS)}")
    return CONFIGS[name]
