import os

# Tests run tiny programs, so XLA's compile time dominates them: at the lowest LLVM optimisation
# level the training tests took 200 s instead of 329 s (compiling and running, one core).
# Set before JAX starts; the spawned workers of the reproduction tests inherit it.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               " --xla_backend_optimization_level=0").strip()
# XLA's CPU fusion emitters compile a fusion about twice as slowly as its classic emitters (a
# test of two rollouts: 12.7 s against 22.7-27.4 s); the tests use the classic ones.
if "xla_cpu_use_fusion_emitters" not in os.environ["XLA_FLAGS"]:
    os.environ["XLA_FLAGS"] += " --xla_cpu_use_fusion_emitters=false"

import jax
import pytest

# A persistent compilation cache: programs compiled once (also by the spawned workers of the
# reproduction tests, which set the same variable) are read back instead of compiled again.
_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
# Every program, however small: the two pytest workers run many of the same small ones (the
# tests' eagerly run operations), and reading one back is faster than compiling it again.
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

from camappo.scenario import Scenario


@pytest.fixture(scope="session")
def sc() -> Scenario:
    return Scenario()


@pytest.fixture(scope="session")
def jstep():
    from camappo.envs import merge

    return jax.jit(merge.step)


@pytest.fixture(scope="session")
def jreset():
    from camappo.envs import merge

    return jax.jit(merge.reset)
