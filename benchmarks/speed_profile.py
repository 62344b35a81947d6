"""Where a policy drives how fast: the AVs' speed by spawn lane, lane and x, against the HDVs'.

    python benchmarks/speed_profile.py RUN_DIR [greedy]   # a trained run, 200 episodes
    python benchmarks/speed_profile.py mpc [PLANS HORIZON] # the planner (64 x 8), 40 episodes

Ideal scenario, the evaluation's episode runner (``make_evaluator(record=True)``) on keys from
jax.random.key(1) (not the training stream). Prints the success rate and mean speed, then per
spawn lane (0 first straight, 1 second straight, 2 ramp) the AVs' mean speed and action mix
(LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER), the share of their decisions on each lane with
the speed there, the ramp AVs' speed per 50 m of x, and the HDVs' mean speed. Speeds are
averaged over the decisions at which the AV is present and its episode still running.
"""
import sys

import jax
import numpy as np

from camappo.algos import mpc, ppo
from camappo.experiments import evaluate as ev
from camappo.experiments.rundir import load_policy
from camappo.scenario import Scenario

sc = Scenario()


def profile(out) -> None:
    tr, A = out["trace"], sc.max_avs
    traffic = tr["state"].traffic
    alive = tr["alive"][..., None] & traffic.present[..., :A]
    speed, lane, x = traffic.speed[..., :A], traffic.lane[..., :A], traffic.x[..., :A]
    spawn = np.broadcast_to(tr["state0"].spawn_lane[:, None, :], alive.shape)
    print(f"success {out['success'].mean():.3f}, AV speed {speed[alive].mean():.2f} m/s")
    for s, name in enumerate(("first straight", "second straight", "ramp")):
        m = alive & (spawn == s)
        mix = np.bincount(tr["actions"][m], minlength=5) / m.sum()
        print(f"spawned on the {name}: {speed[m].mean():.2f} m/s, actions {np.round(mix, 3)}")
        for k in range(3):
            on = m & (lane == k)
            if on.any():
                print(f"  on lane {k}: {on.sum() / m.sum():.2f} of the decisions, "
                      f"{speed[on].mean():.2f} m/s")
    ramp = alive & (spawn == 2)
    bins = [f"{b}: {speed[ramp & (x >= b) & (x < b + 50)].mean():.1f}"
            for b in range(0, int(sc.road_length), 50) if (ramp & (x >= b) & (x < b + 50)).any()]
    print("ramp AVs' speed by x [m]: m/s", ", ".join(bins))
    hdv = tr["alive"][..., None] & traffic.present[..., A:]
    print(f"HDVs: {traffic.speed[..., A:][hdv].mean():.2f} m/s")


if __name__ == "__main__":
    if sys.argv[1] == "mpc":
        plans, horizon = (int(sys.argv[2]), int(sys.argv[3])) if len(sys.argv) > 3 else (64, 8)
        act, carry0 = mpc.policy(mpc.MPCConfig(n_plans=plans, horizon=horizon), sc)
        runner = ev.make_evaluator(act, 40, sc.horizon, carry0, chunk=20, record=True)
        profile(jax.device_get(runner(jax.random.key(1), None, sc)))
    else:
        net, params, conf = load_policy(sys.argv[1])
        greedy = len(sys.argv) > 2 and sys.argv[2] == "greedy"
        runner = ev.make_evaluator(ppo.policy_fn(net, greedy=greedy), 200, sc.horizon,
                                   record=True, window=net.window)
        profile(jax.device_get(runner(jax.random.key(1), params, sc)))
