"""The curriculum of CA-MAPPO (Algorithm 1 of the paper): raise the noise intensity K on a new best.

Every ``T_testing`` episodes the learner is tested; if the average test reward R_i beats the best
so far, R_best = R_i and K = clip(K + dK, K0, K_target). K never decreases and never leaves
[K0, K_target]. Ad-MAPPO is the degenerate curriculum K0 = K_target; MAPPO trains at K = 0.
"""

from __future__ import annotations

import dataclasses
import math

from camappo.scenario import ScenarioError


@dataclasses.dataclass(frozen=True)
class CurriculumConfig:
    k0: float = 0.0
    """Initial noise intensity K0 (the paper finds it matters most; its appendix is missing)."""
    k_step: float = 1.0
    """Increment dK applied on each new best test reward (training's default is
    ``default_curriculum``: K_target / 5)."""
    k_target: float = 5.0
    """Final noise intensity K_target."""

    def __post_init__(self) -> None:
        for name in ("k0", "k_step", "k_target"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ScenarioError(f"{name}={value!r} is invalid: must be a finite number >= 0")
        if self.k0 > self.k_target:
            raise ScenarioError(
                f"k0={self.k0!r} is invalid: must not exceed k_target={self.k_target!r}"
            )


CURRICULUM_STAGES = 5
"""Raises of K from K0 = 0 to K_target under the default curriculum (dK = K_target / 5)."""


def default_curriculum(k_target: float) -> CurriculumConfig:
    """K0 = 0 and dK = K_target / CURRICULUM_STAGES, whatever K_target.

    A decision of this project (the paper determines K0 and dK "experimentally" in an appendix
    that is missing): starting from noise-free training makes CA-MAPPO differ from Ad-MAPPO at
    every K_target (with K0 = 1, K_target 1 could never move K), and a step proportional to
    K_target gives every K_target the same five stages (K_target 5: K = 0, 1, 2, 3, 4, 5, as
    with the earlier K0 = 1, dK = 1 plus one noise-free stage)."""
    return CurriculumConfig(k0=0.0, k_step=float(k_target) / CURRICULUM_STAGES,
                            k_target=float(k_target))


@dataclasses.dataclass
class Curriculum:
    """Mutable curriculum state: the current K and the best test reward so far."""

    config: CurriculumConfig
    k: float = dataclasses.field(init=False)
    best_reward: float = -math.inf

    def __post_init__(self) -> None:
        self.k = float(self.config.k0)

    def update(self, test_reward: float) -> float:
        """Feed one test's average reward R_i; returns the (possibly raised) K."""
        if not math.isfinite(test_reward):
            raise ScenarioError(f"test_reward={test_reward!r} is invalid: must be finite")
        if test_reward > self.best_reward:
            self.best_reward = test_reward
            c = self.config
            self.k = max(c.k0, min(self.k + c.k_step, c.k_target))
            if c.k_target - self.k < 1e-9 * max(1.0, c.k_target):  # five raises of K_target / 5
                self.k = float(c.k_target)  # reach K_target despite rounding (3 / 5 * 5 < 3)
        return self.k

    def state_dict(self) -> dict[str, float]:
        return {"k": self.k, "best_reward": self.best_reward}

    def load_state_dict(self, d: dict[str, float]) -> None:
        self.k, self.best_reward = float(d["k"]), float(d["best_reward"])
