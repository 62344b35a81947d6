"""Where and when a trained policy's episodes end in a collision (the tuning runs of the README).

    python benchmarks/diagnose_crashes.py RUN_DIR [greedy] [K TARGET]   # a trained run
    python benchmarks/diagnose_crashes.py scripted                      # SLOWER, ramp AVs merge

400 episodes with the default scenario (or the attack TARGET, e.g. second-straight, at K) on keys
from jax.random.key(1) (not the training stream); prints the success rate, a histogram of the
decision at which an AV collided, how many crashed episodes involve the attacked AV, the
collisions by (spawn lane, lane, x bin of 50 m, whether an HDV crashed too) and the action mix.
This is the script behind the "success (sampled / greedy)" column of the README's tuning table
and its crash breakdown (`RUN_DIR sample 5 second-straight`).
"""
import sys

import jax
import jax.numpy as jnp
import numpy as np
from camappo.envs import merge
from camappo.scenario import Scenario
from camappo.experiments.train import load_policy
from camappo.algos import ppo
sc = Scenario()
if len(sys.argv) > 4:
    from camappo.scenario import ATTACK_TARGETS
    sc = sc.replace(attack_k=float(sys.argv[3]), attack_target=ATTACK_TARGETS.index(sys.argv[4]))
def run(act, params, n=400, seed=1):
    def ep(key):
        k0, k1 = jax.random.split(key)
        obs, st = merge.reset(k0, sc); mask = merge.action_mask(st, sc)
        def body(c, k):
            obs, st, mask, alive, rec = c
            ka, ke = jax.random.split(k)
            a = act(params, ka, obs, mask)
            obs2, st2, _, done, info = merge.step(ke, st, a, sc)
            tr = st2.traffic
            newcrash = alive & info["terminated"]
            rec = jax.tree_util.tree_map(lambda old, new: jnp.where(newcrash, new, old), rec,
                 dict(t=st2.t, x=tr.x[:sc.max_avs], lane=tr.lane[:sc.max_avs], crashed=info["crashed"], spawn=st.spawn_lane,
                      hx=tr.x[sc.max_avs:], hlane=tr.lane[sc.max_avs:], hcr=tr.crashed[sc.max_avs:] & tr.present[sc.max_avs:], speed=tr.speed[:sc.max_avs]))
            return (obs2, st2, info["action_mask"], alive & ~done, rec), (a, info["av_mask"] & alive, info["lane"], tr.x[:sc.max_avs], tr.speed[:sc.max_avs])
        A=sc.max_avs; H=sc.max_vehicles-A
        rec0 = dict(t=jnp.int32(0), x=jnp.zeros(A), lane=jnp.zeros(A,jnp.int32), crashed=jnp.zeros(A,bool), spawn=jnp.zeros(A,jnp.int32),
                    hx=jnp.zeros(H), hlane=jnp.zeros(H,jnp.int32), hcr=jnp.zeros(H,bool), speed=jnp.zeros(A))
        (o,s,m,alive,rec), traj = jax.lax.scan(body, (obs, st, mask, jnp.array(True), rec0), jax.random.split(k1, sc.horizon))
        return rec, traj
    rec, traj = jax.jit(jax.vmap(ep))(jax.random.split(jax.random.key(seed), n))
    rec = jax.device_get(rec)
    crashed_eps = rec["t"] > 0
    print("success", 1 - crashed_eps.mean())
    from collections import Counter
    c = Counter(); ts=[]
    for e in np.nonzero(crashed_eps)[0]:
        ts.append(rec["t"][e])
        for i in np.nonzero(rec["crashed"][e])[0]:
            c[(int(rec["spawn"][e][i]), int(rec["lane"][e][i]), int(rec["x"][e][i]//50*50), "hdvcr" if rec["hcr"][e].any() else "")] += 1
    print("crash t hist", np.histogram(ts, bins=10, range=(0,100))[0])
    attacked = np.asarray(jax.vmap(lambda k: merge.reset(jax.random.split(k)[0], sc)[1].attacked)(
        jax.random.split(jax.random.key(seed), n)))
    hit = sum(bool((rec["crashed"][e] & attacked[e]).any()) for e in np.nonzero(crashed_eps)[0])
    print(f"crashed episodes: {int(crashed_eps.sum())} of {n}, {hit} with the attacked AV crashed")
    for k, v in sorted(c.items(), key=lambda kv: -kv[1])[:25]: print(k, v)
    a, am = np.asarray(traj[0]), np.asarray(traj[1])
    print("action freq", np.bincount(a[am], minlength=5) / am.sum())
    if sc.attack_k > 0 and int(sc.attack_target) != 0:  # 0: ATTACK_NONE
        att = am & attacked[:, None, :]  # [n, T, A]: the attacked AV's decisions while alive
        spd = np.asarray(traj[4])
        print("attacked AV: action freq", np.bincount(a[att], minlength=5) / max(att.sum(), 1),
              f"mean speed {spd[att].mean():.2f} m/s (other AVs {spd[am & ~attacked[:, None, :]].mean():.2f})")
    return rec, traj
if __name__ == "__main__":
    if sys.argv[1] == "scripted":
        def act(p, k, obs, mask):
            return jnp.where(mask[:, 0] & (obs[:, 0, 2] > 0.6), 0, 4)
        run(act, None)
    else:
        net, params, conf = load_policy(sys.argv[1])
        greedy = len(sys.argv) > 2 and sys.argv[2] == "greedy"
        run(ppo.policy_fn(net, greedy=greedy), params)
