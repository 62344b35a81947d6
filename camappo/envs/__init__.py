"""Environments: the fast JAX backend (:mod:`camappo.envs.merge`) and its wrappers."""

from camappo.envs.merge import (
    EnvState,
    MergeEnv,
    action_mask,
    check_actions,
    make_state,
    observe,
    random_actions,
    reset,
    state_from_vehicles,
    step,
)

__all__ = [
    "EnvState", "MergeEnv", "action_mask", "check_actions", "make_state", "observe", "random_actions",
    "reset", "state_from_vehicles", "step",
]
