"""Tiny trainings of every kept configuration, printing a hash of each trained policy: run it
before and after a restructuring, on the same machine, to show that each configuration still
trains to byte-identical parameters.

    python benchmarks/identity.py OUT_DIR > hashes.txt

The paper's four learners, the recommended configuration's MAPPO and CA-MAPPO (with checkpoint
selection), and the defence's stages: its base learner, a hardening round, the learned
adversary trained against it, and a round with the population, the Gaussian episodes and the
smoothness regulariser. 4 updates of 8 environments x 16 decisions each (about 3 minutes on 2
cores, mostly compilation). The hashes depend on the machine (XLA's sums), not on the load.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys

from camappo.experiments.train import Run, config_from_args, train_adversary
from camappo.scenario import Scenario

TINY = ["num_envs=8", "num_steps=16"]
STEPS = 8 * 16 * 4


def digest(run_dir: str, name: str = "policy.msgpack") -> str:
    with open(os.path.join(run_dir, name), "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()[:16]


def main() -> None:
    root = sys.argv[1]
    shutil.rmtree(root, ignore_errors=True)

    def train(name, algo, k, over=(), config=None, attack="first-straight", **kw):
        cfg = config_from_args(algo, k, 0, STEPS, TINY + list(over), attack, config=config,
                               **kw)
        run_dir = os.path.join(root, name)
        Run(cfg, run_dir, Scenario(), progress=False).train()
        last = os.path.join(run_dir, "policy_last.msgpack")
        print(name, digest(run_dir) + (f" last={digest(run_dir, last)}"
                                       if os.path.exists(last) else ""), flush=True)
        return run_dir

    test = ["test_every=2", "test_episodes=2"]
    train("paper_mappo", "mappo", None)
    train("paper_ad", "ad-mappo", 5.0)
    train("paper_ca", "ca-mappo", 5.0, curriculum=test)
    train("paper_maacktr", "maacktr", None)
    train("rec_mappo", "mappo", None, ["select_every=2"], config="recommended")
    train("rec_ca", "ca-mappo", 5.0, ["select_every=2"], config="recommended",
          attack="either-straight", curriculum=test)
    base = train("def_base", "ad-mappo", 5.0, ["obs_stack=4"], attack="all-or-none")
    r1 = train("def_r1", "atla", 5.0, ["learning_rate=0.0002", "ent_coef=0.005"],
               attack="all-or-none", victim=base)
    train_adversary(r1, "second-straight", 5.0, STEPS, overrides=TINY, progress=False)
    adv = os.path.join(r1, "adversary", "second-straight_k5")
    print("def_adv1", digest(adv), flush=True)
    train("def_r7", "atla", 5.0, ["learning_rate=0.0002", "ent_coef=0.005", "smooth_coef=0.1"],
          attack="either-straight", victim=r1, population=[adv], population_share=0.5,
          gaussian_share=0.2)


if __name__ == "__main__":
    main()
