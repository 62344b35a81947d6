"""Where a policy's episodes end in a crash: the crashed vehicles' kinds and lanes, and, for
the first crash of a ramp AV alone at the merge lane's end, its lane-change probability along
the way (the hazard-rate merge of docs/experiments.md, 2026-12-25).

    python docs/probes/merge_crashes.py RUN_DIR [--traffic sparse] [--policy greedy]
        [--episodes 1000]

Noise-free, identical drivers, the evaluator's keys (seed 0). Lanes: 0 and 1 the straight
lanes, 2 the merge lane; kinds: A an AV, H an HDV.
"""

from __future__ import annotations

import argparse
import collections

import jax
import jax.numpy as jnp
import numpy as np

from camappo.algos.actor_critic import advance_stack, masked_logits, policy_fn, stacked
from camappo.envs import merge
from camappo.experiments.evaluate import eval_key, evaluator_input, make_evaluator, scenario_of
from camappo.experiments.rundir import load_policy
from camappo.scenario import LANE_LEFT, LANE_RAMP


def main(run: str, traffic: str, policy: str, episodes: int) -> None:
    net, params, conf = load_policy(run)
    sc = scenario_of(conf).with_overrides(traffic=traffic, hdv_drivers="identical")

    def act(p, k, obs, mask):
        return policy_fn(net, p["greedy"])(p["policy"], k, obs, mask)

    evaluator = make_evaluator(act, episodes, sc.horizon, record=True, window=net.window)
    out = jax.device_get(evaluator(eval_key(0), evaluator_input(params, policy), sc))
    trace, n_av = out["trace"], sc.max_avs
    print(f"{run} in {traffic} traffic, {policy}: success {out['success'].mean():.3f}, "
          f"mean speed {out['avg_speed'].mean():.1f} m/s")
    kinds, lone = collections.Counter(), None
    for e in np.nonzero(out["crashed"])[0]:
        last = int(out["length"][e]) - 1
        tr = jax.tree_util.tree_map(lambda x: x[e, last], trace["state"].traffic)
        who = np.nonzero(tr.crashed & tr.present)[0]
        key = ("".join("A" if i < n_av else "H" for i in who),
               tuple(sorted(int(tr.lane[i]) for i in who)))
        kinds[key] += 1
        if lone is None and key == ("A", (LANE_RAMP,)):
            lone = (int(e), int(who[0]), last + 1)
    print(f"{int(out['crashed'].sum())} crashes by (kinds, lanes):", kinds.most_common())
    if lone is None:
        return
    # the lone ramp AV's policy along its episode, from the recorded observations
    e, i, length = lone
    hist = stacked(jnp.asarray(trace["obs0"][e]), net.window)
    state = jax.tree_util.tree_map(lambda x: x[e], trace["state0"])
    print(f"episode {e}, AV {i}: decision, x [m], P(lane left) where allowed")
    for t in range(length):
        mask = merge.action_mask(state, sc)
        probs = jax.nn.softmax(masked_logits(net.apply(params, hist)[0], mask))[i]
        if mask[i, LANE_LEFT]:
            print(t, round(float(state.traffic.x[i])), f"{float(probs[LANE_LEFT]):.3f}")
        state = jax.tree_util.tree_map(lambda x: x[e, t], trace["state"])
        hist = advance_stack(hist, jnp.asarray(trace["obs"][e, t]), False)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--traffic", default="sparse")
    ap.add_argument("--policy", default="greedy", choices=("sample", "greedy"))
    ap.add_argument("--episodes", type=int, default=1000)
    a = ap.parse_args()
    main(a.run_dir, a.traffic, a.policy, a.episodes)
