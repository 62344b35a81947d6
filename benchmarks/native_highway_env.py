"""highway-env's own multi-agent pipelines as speed references for the fast backend.

    python benchmarks/native_highway_env.py [--steps 200] [--batch 1024] [--json PATH]

Measures, at batch 1 with random actions: highway-env's multi-agent pipeline on ``highway-v0``
(5 controlled vehicles and 5 others on 2 lanes) and on its merge road made multi-agent the way
the paper's code (MARL_CAVs) does it; then the fast backend's bare step loop at ``--batch`` on
one device and on all cores (``camappo.experiments.bench.run_bench``) in the same run, and
prints the ratios. These references measure highway-env's per-step machinery, not our scenario.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import numpy as np


def _native_config(n_avs: int, rows: int) -> dict[str, Any]:
    """highway-env's multi-agent configuration: MultiAgentAction of DiscreteMetaAction and
    MultiAgentObservation of (pandas-built) Kinematics with ``rows`` rows, 15 Hz / 5 Hz, 20 s."""
    return {
        "controlled_vehicles": n_avs, "simulation_frequency": 15, "policy_frequency": 5,
        "duration": 20,
        "observation": {"type": "MultiAgentObservation", "observation_config": {
            "type": "Kinematics", "vehicles_count": rows,
            "features": ["presence", "x", "y", "vx", "vy"]}},
        "action": {"type": "MultiAgentAction", "action_config": {"type": "DiscreteMetaAction"}},
    }


def _time_env(env, steps: int, seed: int) -> float:
    """Policy steps per second of a gymnasium env under random actions (reset when done)."""
    env.reset(seed=seed)
    env.action_space.seed(seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - t0
    env.close()
    return steps / elapsed


def native_highway_env_steps_per_s(steps: int = 100, seed: int = 0) -> dict[str, Any]:
    """highway-env's own multi-agent pipeline on its straight highway: ``highway-v0`` with 5
    controlled vehicles and 5 others on 2 lanes; random actions."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (importing it registers highway-v0)

    config = _native_config(5, 8) | {"vehicles_count": 5, "lanes_count": 2}
    env = gym.make("highway-v0", config=config)
    return {"backend": "highway-env native (highway-v0, 5 AVs + 5 HDVs)", "batch": 1,
            "steps": steps, "steps_per_s": _time_env(env, steps, seed)}


def _native_merge_env(n_avs: int = 5, n_hdvs: int = 5, rows: int = 8):
    """highway-env's ``merge-v0`` made multi-agent the way the paper's code (MARL_CAVs) does it:
    highway-env's merge road, ``n_avs`` controlled MDPVehicles (one on each main lane, the rest
    on the ramp, as the scenario's spawn rule) and ``n_hdvs`` IDM vehicles, highway-env's
    multi-agent action and observation types, and a per-AV reward computed in Python
    (speed, headway to the leader, collision; the scenario's Eq. 3-5 shape). A benchmark
    reference only: it measures highway-env's per-step machinery on a merge, not our scenario."""
    from highway_env import utils
    from highway_env.envs.merge_env import MergeEnv

    class MultiAgentMerge(MergeEnv):
        @classmethod
        def default_config(cls) -> dict:
            return super().default_config() | _native_config(n_avs, rows)

        def _make_vehicles(self) -> None:
            road, net = self.road, self.road.network
            other = utils.class_from_path(self.config["other_vehicles_type"])
            ramp = [("j", "k", 0)] * max(n_avs - 2, 0)
            av_lanes = [("a", "b", 0), ("a", "b", 1)][:n_avs] + ramp
            hdv_lanes = [("a", "b", i % 2) for i in range(n_hdvs - n_hdvs // 3)] + [
                ("j", "k", 0)] * (n_hdvs // 3)
            slots: dict[Any, list[float]] = {}
            self.controlled_vehicles = []
            for lanes, make in ((av_lanes, self.action_type.vehicle_class), (hdv_lanes, other)):
                for lane_index in lanes:
                    taken = slots.setdefault(lane_index, [])
                    x = 10.0 + 35.0 * len(taken) + self.np_random.uniform(-1.5, 1.5)
                    taken.append(x)
                    v = make(road, net.get_lane(lane_index).position(x, 0.0),
                             speed=self.np_random.uniform(25.0, 27.0))
                    road.vehicles.append(v)
                    if make is not other:
                        self.controlled_vehicles.append(v)

        def _agent_reward(self, v) -> float:
            speed = utils.lmap(v.speed, [10.0, 30.0], [0, 1])
            front, _ = self.road.neighbour_vehicles(v, v.lane_index)
            gap = front.position[0] - v.position[0] if front is not None else 60.0
            headway = np.log(max(gap, 1e-3) / (1.2 * max(v.speed, 1e-3)))
            return -200.0 * v.crashed + speed + 4.0 * headway

        def _reward(self, action) -> float:
            return float(np.mean([self._agent_reward(v) for v in self.controlled_vehicles]))

        def _rewards(self, action) -> dict[str, float]:
            return {}  # MergeEnv's terms read the single ego vehicle (``_info`` calls this)

        def _is_terminated(self) -> bool:
            return any(v.crashed for v in self.controlled_vehicles)

        def _is_truncated(self) -> bool:
            return self.time >= self.config["duration"]

    return MultiAgentMerge()


def native_merge_steps_per_s(steps: int = 100, seed: int = 0) -> dict[str, Any]:
    """highway-env's multi-agent pipeline on its merge road (5 AVs + 5 HDVs), random actions: the
    pipeline behind the "~18 policy steps/s" of the reference notes (:func:`_native_merge_env`)."""
    return {"backend": "highway-env native merge (merge-v0 road, 5 AVs + 5 HDVs)", "batch": 1,
            "steps": steps, "steps_per_s": _time_env(_native_merge_env(), steps, seed)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200, help="decisions timed per reference")
    parser.add_argument("--batch", type=int, default=1024, help="fast backend's batch")
    parser.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    args = parser.parse_args(argv)
    from camappo.cli import use_host_devices

    cores = os.cpu_count() or 1
    if cores > 1:
        use_host_devices(cores)
    from camappo.experiments import bench
    from camappo.scenario import Scenario

    refs = {"native": native_highway_env_steps_per_s(args.steps),
            "native_merge": native_merge_steps_per_s(args.steps)}
    fast = bench.run_bench(Scenario(), bench.BenchConfig(
        batches=(args.batch,), steps=100, repeats=3, modes=("step",),
        devices=tuple(sorted({1, cores}))), progress=lambda *a, **k: None)
    rows = bench.compare_rows(fast, refs)
    for name, ref in refs.items():
        print(f"{ref['backend']}: {ref['steps_per_s']:.1f} policy steps/s")
    print("| loop | batch | devices | steps/s | x highway-v0 | x native merge |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['mode']} | {r['batch']} | {r['devices']} | {r['steps_per_s']:,.0f} | "
              f"{r['ratio_to_native']:,.0f} | {r['ratio_to_native_merge']:,.0f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"references": refs, "fast": fast, "comparison": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
