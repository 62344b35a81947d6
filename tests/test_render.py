import jax
import numpy as np

from camappo.envs import merge
from camappo.experiments.render import believed_positions
from camappo.scenario import ATTACK_FIRST, Scenario
from camappo.sim import observation


def test_ghosts_sit_on_the_vehicles_without_noise_and_move_with_it():
    sc = Scenario().replace(attack_k=0.0, attack_target=ATTACK_FIRST)
    obs, state = merge.reset(jax.random.key(2), sc)
    tr = jax.device_get(state.traffic)
    seen = observation.nearest_vehicles(sc, tr.x, tr.y, tr.present, sc.max_avs)
    idx = np.asarray(seen.index[0])[np.asarray(seen.valid[0])]
    ghosts = believed_positions(sc, obs[0])
    assert ghosts.shape == (idx.size, 2) and idx.size > 0
    assert np.allclose(ghosts, np.stack([tr.x[idx], tr.y[idx]], 1), atol=1e-3)
    noisy, _ = merge.observe(jax.random.key(3), state, sc.replace(attack_k=5.0))
    moved = believed_positions(sc, noisy[0])
    # sigma_x = 10 m at K = 5: the ghosts are tens of metres off (ego and rows both perturbed)
    assert np.abs(moved[:, 0] - ghosts[:, 0]).mean() > 5.0
