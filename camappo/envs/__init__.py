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



def parallel_env(backend: str = "jax", render_mode: str | None = None, **scenario_overrides):
    """A PettingZoo ParallelEnv on ``backend`` ("jax" or "highway-env"); see envs.pz_env."""
    from camappo.envs.pz_env import parallel_env as make

    return make(backend=backend, render_mode=render_mode, **scenario_overrides)


def _register() -> None:
    try:
        from camappo.envs.gym_env import register
    except ImportError:  # gymnasium missing: the fast backend still works
        return
    register()


_register()

__all__ = [
    "parallel_env",
    "EnvState", "MergeEnv", "action_mask", "check_actions", "make_state", "observe", "random_actions",
    "reset", "state_from_vehicles", "step",
]
