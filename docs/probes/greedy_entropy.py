"""How random a hardened policy is where the paper's noise attacks it, beside the policy it
started from: the mean entropy of its action distribution and how often its most likely
action is the start's, over the attacked AV's decisions.

    python docs/probes/greedy_entropy.py START RUN [RUN ...] [--episodes 256] [--decisions 30]

Episodes of the default scenario with Eq. 13's noise at K = 5 on the first-straight AV, driven
by START's sampled actions (so every run is asked about the same inputs); decisions after an
episode's end are left out. Keys: 123 (resets), 1000 + t (noise), t (actions).
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from camappo.algos.actor_critic import advance_stack, masked_logits, stacked
from camappo.envs import merge
from camappo.experiments.rundir import load_policy
from camappo.scenario import Scenario


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("start")
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--decisions", type=int, default=30)
    args = ap.parse_args()
    paths = [args.start] + args.runs
    nets = [load_policy(p)[:2] for p in paths]
    window = nets[0][0].window
    sc = Scenario().replace(attack_kind="gaussian", attack_k=5.0, attack_target="first-straight")
    n = args.episodes
    keys = jax.random.split(jax.random.key(123), n)
    obs, state = jax.vmap(merge.reset, in_axes=(0, None))(keys, sc)
    stack = jax.vmap(lambda o: stacked(o, window))(obs)
    mask_of = jax.jit(jax.vmap(merge.action_mask, in_axes=(0, None)), static_argnums=1)
    step = jax.jit(jax.vmap(merge.step, in_axes=(0, 0, 0, None)), static_argnums=3)
    mask, alive = mask_of(state, sc), np.ones(n, bool)
    ent = [[] for _ in paths]
    same = [[] for _ in paths]
    for t in range(args.decisions):
        seen = np.asarray(state.traffic.present[:, :sc.max_avs] & state.attacked) & alive[:, None]
        dists = []
        for i, (net, params) in enumerate(nets):
            lp = jax.nn.log_softmax(masked_logits(net.apply(params, stack)[0], mask))
            dists.append(lp)
            h = -jnp.sum(jnp.where(mask, jnp.exp(lp) * lp, 0.0), -1)
            ent[i].append(np.asarray(h)[seen])
            same[i].append(np.asarray(jnp.argmax(lp, -1) == jnp.argmax(dists[0], -1))[seen])
        action = jax.random.categorical(jax.random.key(t), dists[0])
        obs, state, _, done, _ = step(jax.random.split(jax.random.key(1000 + t), n), state,
                                      action, sc)
        alive &= ~np.asarray(done)
        stack = jax.vmap(advance_stack)(stack, obs, jnp.zeros(n, bool))
        mask = mask_of(state, sc)
    for p, e, s in zip(paths, ent, same):
        e, s = np.concatenate(e), np.concatenate(s)
        print(f"{p}: mean entropy {e.mean():.3f} nats, most likely action the start's in "
              f"{s.mean():.3f} of {e.size} decisions")


if __name__ == "__main__":
    main()
