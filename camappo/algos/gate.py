"""The V2V consistency gate: a defence beyond the paper, composed of two trained policies.

Each AV acts by a *fast* policy (one that drives well noise-free) while its cross-checked view
(``Scenario.v2v_check``) agrees with its connected teammates' over the frames of its memory,
and by a *robust* policy (one trained under the faults, cautious) once it does not: a vehicle
whose estimate differs from the teammates' by more than ``threshold`` sigma in any feature, or a
vehicle that the teammates see where this AV should (a missing detection), or rows older than
the decision (their time stamp: a lag common to every view shows no disagreement). Clean views
agree to rounding, so noise-free the team drives as the fast policy does; an attack that hides
from the gate must stay below the threshold on every vehicle a teammate also sees. Both
policies read the paper's five columns, repaired (``Scenario.v2v_repair``: an outvoted view
reads its teammates' estimates); the alarm reads the views as perceived. Nothing is trained
here. ``camappo gate FAST ROBUST --out DIR``
writes the composed run directory (``rundir.write_gate``); it is evaluated and attacked like
any other run.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from camappo.algos.actor_critic import ActorCritic
from camappo.scenario import CHECK_FEATURES, FEATURES, Scenario
from camappo.sim.observation import REPAIR_THRESHOLD

DEFAULT_THRESHOLD = REPAIR_THRESHOLD  # sigma: the views agree as the repair's trust has it


def tolerance(sc: Scenario, threshold: float) -> tuple[float, ...]:
    """[4] the normalised differences (x, y, vx, vy) of ``threshold`` sigma: ``attack_sigma`` /
    ``obs_range`` times the threshold."""
    return tuple(threshold * s / r for s, r in zip(sc.attack_sigma, sc.obs_range))


class Gated(nn.Module):
    """Actor logits [.., A, 5] and values [.., A] from cross-checked observations
    [.., A, S * N, 12]: the robust policy's where ``alarm``, else the fast policy's."""

    fast: ActorCritic
    robust: ActorCritic
    tolerance: tuple[float, ...]
    """[4] the normalised difference in x, y, vx, vy beyond which a view disagrees."""

    @property
    def window(self) -> int:
        return self.fast.window

    def alarm(self, obs):
        """[.., A] bool: some row of the memory disagrees with the teammates', misses a
        vehicle they see, or is stale."""
        col = {name: len(FEATURES) + i for i, name in enumerate(CHECK_FEATURES)}
        diff = obs[..., col["dx"]:col["dvy"] + 1]
        differs = jnp.abs(diff) > jnp.asarray(self.tolerance, obs.dtype)
        unseen, stale = obs[..., col["unseen"]] > 0, obs[..., col["age"]] > 0
        return jnp.any(differs, axis=(-2, -1)) | jnp.any(unseen | stale, axis=-1)

    @nn.compact
    def __call__(self, obs):
        paper = obs[..., :len(FEATURES)]
        fast_logits, fast_value = self.fast(paper)
        robust_logits, robust_value = self.robust(paper)
        alarm = self.alarm(obs)
        return (jnp.where(alarm[..., None], robust_logits, fast_logits),
                jnp.where(alarm, robust_value, fast_value))
