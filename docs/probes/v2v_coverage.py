"""How often a connected teammate also observes what the attacked AV observes (the rows
``v2v_check`` marks ``checked``): the share of the attacked AV's row 0 and of its other rows,
and the same for its teammates, over the decisions of greedy episodes under Eq. 13's noise.

    python docs/probes/v2v_coverage.py RUN_DIR [EPISODES]   # a run trained with v2v_check
"""

import sys

import jax
import numpy as np

from camappo.algos.actor_critic import policy_fn
from camappo.experiments.evaluate import (
    eval_scenario, evaluator_input, make_evaluator, scenario_of,
)
from camappo.experiments.rundir import load_policy
from camappo.scenario import CHECK_FEATURES, FEATURES


def main(run: str, episodes: int = 200) -> None:
    net, params, conf = load_policy(run)
    base = scenario_of(conf)
    if not base.v2v_check:
        raise SystemExit(f"run={run!r} is invalid: allowed a run with v2v_check (a gate)")
    def act(p, k, obs, mask):
        return policy_fn(net, p["greedy"])(p["policy"], k, obs, mask)

    run_episodes = make_evaluator(act, episodes, base.horizon, record=True, window=net.window)
    checked = len(FEATURES) + CHECK_FEATURES.index("checked")
    for name in ("attack-first", "attack-second"):
        out = run_episodes(jax.random.key(7), evaluator_input(params, "greedy"),
                           eval_scenario(base, name, 5.0, "gaussian"))
        obs = np.asarray(out["trace"]["obs"])  # [E, T, A, N, F]
        alive = np.asarray(out["trace"]["alive"])[..., None, None]
        attacked = np.asarray(out["trace"]["state"].attacked)[..., None]
        for part, rows in (("row 0", slice(0, 1)), ("other rows", slice(1, None))):
            o = obs[..., rows, :]
            present, seen = o[..., 0] > 0, o[..., checked] > 0.5
            mine = alive & attacked & present
            theirs = alive & ~attacked & present
            print(f"{name}, {part}: attacked AV {seen[mine].mean():.3f}, "
                  f"teammates {seen[theirs].mean():.3f}")


if __name__ == "__main__":
    main(sys.argv[1], *(int(a) for a in sys.argv[2:3]))
