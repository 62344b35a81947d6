"""Named bundles of PPOConfig overrides (``camappo train --recipe NAME``), plain data.

Kept apart from the learners so that the command line lists them without importing JAX
programs; :func:`camappo.algos.ppo.recipe_options` resolves a name.
"""

from __future__ import annotations

# Method options that were measured together, spelled once. A run stores the fields they set,
# not the name; a ``--hp`` given beside a recipe overrides its value of that field.
# 4 frames of memory, lane features with lanes found from the road's shape, an entropy cost
# after 60 % of training, dearer merging, short headways and collisions. MAPPO, 3 seeds: 0.962 /
# 0.946 noise-free success sampled / greedy at 21.0 m/s, 0.85 with one AV under the paper's
# noise; ~1.5x the defaults' time per update (BENCHMARKS.md; docs/experiments.md, 2026-12-21).
_ROAD_LANES = ("obs_stack=4", "merge_weight=16", "ent_anneal_frac=0.6", "ent_coef_final=-0.01",
               "lane_features=True", "headway_weight=12", "collision_weight=2000",
               "lane_by_road=True")
RECIPES: dict[str, tuple[str, ...]] = {
    "road-lanes": _ROAD_LANES,
    # The same on 2 epochs per rollout: about the defaults' time per update. 3 seeds: MAPPO
    # 0.955 / 0.946 at 19.5 m/s, 0.81-0.86 under noise; CA-MAPPO (K_target 5, either straight)
    # 0.93-0.97 sampled and greedy in all three test scenarios at 17.9 m/s (2026-12-21).
    "road-lanes-fast": _ROAD_LANES + ("update_epochs=2",),
    # The same keeping the best of its late checkpoints (11 validations of 256 + 256 episodes,
    # ~30 s of a run on 2 cores; every 10 would cost twice that). The former results/ (3 seeds,
    # both cores, 2026-12-23): MAPPO 0.951 / 0.959 at 19.2 m/s, CA-MAPPO (K_target 5, either
    # straight) 0.973 / 0.967 / 0.931 sampled; its runs took 535-632 s.
    "road-lanes-select": _ROAD_LANES + ("update_epochs=2", "select_every=20"),
    # The same on 64 x 64 units (an update ~0.58x the time of 128 x 128: 4M env steps in about
    # the 3.2M's time), twice the step size, and a speed floor of 22 m/s on the selection.
    # MAPPO, 3 seeds, 4M env steps, one core each (results/probes/narrow_fast): 0.951 / 0.944
    # sampled / greedy at 22.6 m/s; the results preset's 3.8M, alone on both cores
    # (results/, scoring the mean): 0.953 / 0.947 at 22.4 m/s. The selection scores a
    # validation by the worse of its sampled and greedy success rates, since both are reported
    # and both must hold: 0.951 / 0.956 at 22.3 m/s (results/), runs of 453-518 s.
    "road-lanes-narrow": _ROAD_LANES + ("update_epochs=2", "select_every=20", "hidden=(64,64)",
                                        "learning_rate=0.001", "select_min_speed=22",
                                        "select_score=worst"),
}
