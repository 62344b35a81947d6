"""Where and when a trained policy's episodes end in a collision.

    python benchmarks/diagnose_crashes.py RUN_DIR [greedy] [K TARGET]   # a trained run
    python benchmarks/diagnose_crashes.py scripted                      # SLOWER, ramp AVs merge

400 episodes of the default scenario (a trained run: the scenario it trained in, so that its
observation options hold; or the attack TARGET, e.g. second-straight, at K) from
the evaluation's episode runner (``make_evaluator(record=True)``) on keys from jax.random.key(1)
(not the training stream). Prints the success rate, a histogram of the decision of the first AV
collision, how many crashed episodes involve the attacked AV, the crashed AVs by (spawn lane,
lane, x bin of 50 m, whether an HDV crashed too), what each crashed AV ran into (the nearest
other crashed vehicle: an HDV or AV ahead in the same lane, during a lane change, or the
merge-lane obstacle), the action mix, and for the first crashes that end an episode (up to
12) the last decisions before it: both vehicles' speeds, their gap along x and the AV's
actions (0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER).
"""
import sys
from collections import Counter

import jax
import jax.numpy as jnp
import numpy as np

from camappo.algos import ppo
from camappo.experiments import evaluate as ev
from camappo.experiments.rundir import load_policy
from camappo.scenario import ATTACK_TARGETS, Scenario

sc = Scenario()
if len(sys.argv) > 4:
    sc = sc.replace(attack_k=float(sys.argv[3]), attack_target=ATTACK_TARGETS.index(sys.argv[4]))


def run(act, params, n=400, seed=1, window=1):
    out = jax.device_get(ev.make_evaluator(act, n, sc.horizon, record=True, window=window)(
        jax.random.key(seed), params, sc))
    A = sc.max_avs
    tr, length = out["trace"], out["length"]
    crashed = out["crashed"] > 0
    print(f"success {out['success'].mean():.3f} of {n} episodes")
    print("first collision at decision (histogram, 10 bins):",
          np.histogram(length[crashed], bins=10, range=(0, 100))[0])
    kinds, where, hit, lines = Counter(), Counter(), 0, []
    for e in np.flatnonzero(crashed):
        t = length[e] - 1
        traffic = jax.tree_util.tree_map(lambda x: x[e, t], tr["state"].traffic)
        before = jax.tree_util.tree_map(lambda x: x[e, max(t - 1, 0)], tr["state"].traffic)
        spawn, attacked = tr["state0"].spawn_lane[e], tr["state0"].attacked[e]
        down = np.flatnonzero(traffic.crashed & traffic.present)
        hit += bool((traffic.crashed[:A] & attacked).any())
        hdv = bool((down >= A).any())
        for i in down[down < A]:
            where[(int(spawn[i]), int(traffic.lane[i]), int(traffic.x[i] // 50 * 50),
                   "HDV crashed too" if hdv else "")] += 1
            others = [j for j in down if j != i]
            if not others:
                kinds["merge-lane obstacle"] += 1
                continue
            j = min(others, key=lambda j: abs(traffic.x[j] - traffic.x[i]))
            who = "an AV" if j < A else "an HDV"
            changing = (before.target_lane[i] != before.lane[i]) or (
                before.target_lane[j] != before.lane[j])
            rel = "ahead" if traffic.x[j] > traffic.x[i] else "behind"
            kinds[f"{who} {rel}" + (", during a lane change" if changing else ", same lane")] += 1
            past = slice(max(t - 5, 0), t)
            speed, x = tr["state"].traffic.speed[e, past], tr["state"].traffic.x[e, past]
            def r(v):
                return " ".join(f"{float(u):.1f}" for u in v)
            lines.append(f"  episode {e}, decision {t}: AV {i} (lane {int(traffic.lane[i])}, "
                         f"x {traffic.x[i]:.0f} m) into {who} {rel}; speeds AV [{r(speed[:, i])}]"
                         f", other [{r(speed[:, j])}] m/s, gap [{r(x[:, j] - x[:, i])}] m, AV "
                         f"actions {tr['actions'][e, past.start:t + 1, i].tolist()}")
    print(f"crashed episodes: {int(crashed.sum())}, {hit} with the attacked AV crashed")
    print("what the crashed AVs ran into:")
    for k, v in kinds.most_common():
        print(f"  {k}: {v}")
    print("the last 5 decisions before a crash (oldest first):")
    print("\n".join(lines[:12]))
    print("crashed AVs by (spawn lane, lane, x bin, HDV):")
    for k, v in where.most_common(15):
        print(f"  {k}: {v}")
    alive = tr["alive"][..., None] & tr["state"].traffic.present[..., :A]
    actions = tr["actions"]
    print("action mix (LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER):",
          np.round(np.bincount(actions[alive], minlength=5) / alive.sum(), 4))
    if sc.attack_k > 0 and int(sc.attack_target) != 0:  # 0: ATTACK_NONE
        att = alive & tr["state0"].attacked[:, None, :]
        speed = tr["state"].traffic.speed[..., :A]
        print("attacked AV: action mix", np.round(np.bincount(actions[att], minlength=5)
                                                  / max(att.sum(), 1), 4),
              f"mean speed {speed[att].mean():.2f} m/s (other AVs {speed[alive & ~att].mean():.2f})")
    return out


if __name__ == "__main__":
    if sys.argv[1] == "scripted":
        def act(p, k, obs, mask):
            return jnp.where(mask[:, 0] & (obs[:, 0, 2] > 0.6), 0, 4)
        run(act, None)
    else:
        net, params, conf = load_policy(sys.argv[1])
        sc = ev.scenario_of(conf).replace(attack_k=sc.attack_k, attack_target=sc.attack_target)
        run(ppo.policy_fn(net, greedy=len(sys.argv) > 2 and sys.argv[2] == "greedy"), params,
            window=net.window)  # a policy with memory gets its stack
