"""Probe: the team's success when the second-straight AV ignores its observation and keeps its
lane at a fixed target speed (SLOWER until its own speed is at most CAP m/s, then IDLE; CAP =
inf: always IDLE), the other AVs driven by a trained policy (sampled, clean observations).

What an observation attack on that AV cannot take away from a policy that would ignore its
input there (docs/experiments.md, 2026-12-17 late). Usage:

    python docs/probes/lane_keeping.py results/memory/trials/aon4_s0 1000

(that run folder is in the history: check out 8f53e11, or pass any run directory)
"""
import json
import math
import sys

import jax
import jax.numpy as jnp
import numpy as np

from camappo.algos import ppo
from camappo.experiments import evaluate as ev
from camappo.experiments.rundir import load_policy
from camappo.scenario import IDLE, SLOWER

run, episodes = sys.argv[1], int(sys.argv[2])
net, params, conf = load_policy(run)
sc = ev.scenario_of(conf)
policy = ppo.policy_fn(net, greedy=False)
n = sc.obs_vehicles
out = {}
for cap in (12.5, 17.5, 22.5, math.inf):
    def act(p, key, obs, mask, cap=cap):
        actions = policy(p, key, obs, mask)
        speed = obs[1, -n, 3] * sc.obs_range[2]  # AV 1's own speed in its newest frame, m/s
        return actions.at[1].set(jnp.where((speed > cap) & mask[1, SLOWER], SLOWER, IDLE))

    evaluator = ev.make_evaluator(act, episodes, sc.horizon, obs_stack=net.obs_stack)
    r = jax.device_get(evaluator(ev.eval_key(0), params, sc))
    out[str(cap)] = {"success": float(np.mean(r["success"])),
                     "avg_speed": float(np.mean(r["avg_speed"])), "episodes": episodes}
    print(cap, out[str(cap)], flush=True)
print(json.dumps(out, indent=1))
