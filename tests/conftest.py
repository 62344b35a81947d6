import jax
import pytest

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
