"""``camappo bench``: policy steps per second of the fast backend.

One policy step = one decision of every AV in one environment (3 simulation frames of the whole
traffic, observation, reward). The policy picks uniformly random *available* actions. Two loops
are measured at each batch size, both one jitted ``lax.scan`` over vmapped environments:

- ``step``: the bare ``merge.step`` (environments keep running past their end);
- ``autoreset``: the auto-resetting wrapper that training uses (a fresh episode is drawn every
  step and selected where one ended, so it also pays for ``reset``).

Compilation is timed separately and excluded from throughput; each measurement is the best of
``repeats`` runs (these machines are noisy: compare ratios from one run). ``--compare`` also
times this project's highway-env backend; highway-env's own multi-agent pipelines, the speed
references of BENCHMARKS.md, are measured by ``benchmarks/native_highway_env.py``.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import platform
import resource
import statistics
import time
from typing import Any

import jax
import numpy as np

from camappo.envs import merge, wrappers
from camappo.scenario import Scenario, ScenarioError, require_ints
from camappo.util import atomic_write_text, markdown_table

MODES = ("step", "autoreset")


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    batches: tuple[int, ...] = (1, 64, 1024)
    """Batch sizes (environments per vmapped call)."""
    steps: int = 100
    """Decisions per timed run (one episode's worth by default)."""
    repeats: int = 3
    """Timed runs per measurement; the best is reported, with the median beside it."""
    modes: tuple[str, ...] = MODES
    """Which loops to measure: step, autoreset."""
    seed: int = 0
    """PRNG seed of the scenario draws and the random policy."""
    devices: tuple[int, ...] = (1,)
    """Device counts to shard the batch over, each measured (``camappo bench`` asks XLA for as
    many CPU devices as the largest before JAX starts; each device runs on its own core)."""

    def __post_init__(self) -> None:
        if not self.batches or any(not isinstance(b, int) or b < 1 for b in self.batches):
            raise ScenarioError(f"batches={self.batches!r} is invalid: integers >= 1")
        require_ints(self, ("steps", "repeats"))
        if not self.devices or any(not isinstance(d, int) or d < 1 for d in self.devices):
            raise ScenarioError(f"devices={self.devices!r} is invalid: integers >= 1")
        if any(b % d for b in self.batches if b > 1 for d in self.devices):
            raise ScenarioError(
                f"batches={self.batches!r} is invalid with devices={self.devices}: every batch "
                "larger than 1 must divide evenly over the devices"
            )
        unknown = [m for m in self.modes if m not in MODES]
        if unknown or not self.modes:
            raise ScenarioError(f"modes={self.modes!r} is invalid: allowed {', '.join(MODES)}")


def _loop(params: Scenario, batch: int, steps: int, mode: str):
    env_reset, env_step, env_mask = (
        (merge.reset, merge.step, merge.action_mask)
        if mode == "step"
        else (wrappers.reset, wrappers.step, wrappers.action_mask)
    )
    v_reset = jax.vmap(env_reset, in_axes=(0, None))
    v_step = jax.vmap(env_step, in_axes=(0, 0, 0, None))
    v_mask = jax.vmap(env_mask, in_axes=(0, None))

    def init(key):
        _, state = v_reset(jax.random.split(key, batch), params)
        return state, v_mask(state, params)

    def run(key, state, mask):
        def body(carry, k):
            state, mask, total = carry
            k_act, k_env = jax.random.split(k)
            actions = merge.random_actions(k_act, mask)
            obs, state, reward, done, info = v_step(
                jax.random.split(k_env, batch), state, actions, params
            )
            # Consume the outputs so that none of the step's work is dead code.
            total = total + obs.sum() + reward.sum() + done.sum()
            return (state, info["action_mask"], total), None

        (state, mask, total), _ = jax.lax.scan(
            body, (state, mask, 0.0), jax.random.split(key, steps)
        )
        return state, mask, total

    return jax.jit(init), jax.jit(run)


def machine_info() -> dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
    }


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _shard(tree, batch: int, n_devices: int):
    """Spread the leading (batch) axis over the first ``n_devices`` devices."""
    devices = jax.devices()[:n_devices]
    if n_devices == 1 or batch == 1:
        return tree
    if len(devices) < n_devices:
        raise ScenarioError(
            f"devices={n_devices} is invalid: JAX sees {len(jax.devices())} device(s); on CPU "
            "start the process with XLA_FLAGS=--xla_force_host_platform_device_count=N "
            "(camappo bench --devices does this)"
        )
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    return jax.device_put(tree, sharding)


def run_bench(params: Scenario, cfg: BenchConfig, progress=print) -> dict[str, Any]:
    rows = []
    key = jax.random.key(cfg.seed)
    cases = [
        (mode, batch, 1 if batch == 1 else n_dev)
        for mode in cfg.modes for batch in cfg.batches for n_dev in cfg.devices
    ]
    for mode, batch, n_dev in dict.fromkeys(cases):  # batch 1 runs once, unsharded
        init, run = _loop(params, batch, cfg.steps, mode)
        state, mask = _shard(jax.block_until_ready(init(key)), batch, n_dev)
        t0 = time.perf_counter()
        compiled = run.lower(key, state, mask).compile()
        compile_s = time.perf_counter() - t0
        mem = compiled.memory_analysis()
        temp_mb = getattr(mem, "temp_size_in_bytes", 0) / 2**20 if mem is not None else None
        jax.block_until_ready(compiled(key, state, mask))  # warm-up
        times = []
        for r in range(cfg.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(jax.random.fold_in(key, r), state, mask))
            times.append(time.perf_counter() - t0)
        best, median = min(times), statistics.median(times)
        row = {
            "mode": mode,
            "batch": batch,
            "devices": n_dev,
            "steps": cfg.steps,
            "steps_per_s": batch * cfg.steps / best,
            "steps_per_s_median": batch * cfg.steps / median,
            "compile_s": compile_s,
            "xla_temp_mb": temp_mb,
            "peak_rss_mb": _peak_rss_mb(),
        }
        rows.append(row)
        progress(format_row(row))
    return {
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "config": dataclasses.asdict(cfg),
        "scenario": {"max_avs": params.max_avs, "max_hdvs": params.max_hdvs,
                     "obs_vehicles": params.obs_vehicles},
        "results": rows,
    }


def reference_steps_per_s(params: Scenario, steps: int = 200, seed: int = 0) -> dict[str, Any]:
    """Policy steps per second of the highway-env backend (one environment, random available
    actions, a new episode whenever one ends), with the same observation and reward code."""
    from camappo.envs.single import make_core

    core = make_core("highway-env", params)
    rng = np.random.default_rng(seed)
    _, info = core.reset(seed=seed)
    core.step(np.ones(params.max_avs, np.int32))  # compile the shared scoring first
    _, info = core.reset(seed=seed + 1)
    episodes = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        mask = info["action_mask"].astype(bool)
        actions = np.array([rng.choice(np.flatnonzero(m)) for m in mask], np.int32)
        _, _, terminated, truncated, info = core.step(actions)
        if terminated or truncated:
            episodes += 1
            _, info = core.reset()
    elapsed = time.perf_counter() - t0
    return {"backend": "highway-env", "batch": 1, "steps": steps, "episodes": episodes,
            "steps_per_s": steps / elapsed}


REFERENCE_LABELS = {
    "reference": "reference backend (highway-env dynamics, shared scoring)",
}


def references(params: Scenario, steps: int = 200, seed: int = 0) -> dict[str, dict[str, Any]]:
    """The batch-1 reference of ``bench --compare``: this project's highway-env backend.
    highway-env's own pipelines are measured by ``benchmarks/native_highway_env.py``."""
    return {"reference": reference_steps_per_s(params, steps=steps, seed=seed)}


def compare_rows(result: dict[str, Any], references: dict[str, dict[str, Any]]):
    rows = []
    for r in result["results"]:
        row = {"mode": r["mode"], "batch": r["batch"], "devices": r["devices"],
               "steps_per_s": r["steps_per_s"]}
        for name, ref in references.items():
            row[f"ratio_to_{name}"] = r["steps_per_s"] / ref["steps_per_s"]
        rows.append(row)
    return rows


HEADINGS = ("loop", "batch", "devices", "steps/s best", "steps/s med.", "compile s",
            "XLA temp MB", "peak RSS MB")


def format_row(row: dict[str, Any]) -> str:
    """One row of the table under ``HEADER`` (printed as each batch size is measured)."""
    temp = "-" if row["xla_temp_mb"] is None else f"{row['xla_temp_mb']:.1f}"
    return markdown_table(HEADINGS, [[
        row["mode"], row["batch"], row["devices"], f"{row['steps_per_s']:,.0f}",
        f"{row['steps_per_s_median']:,.0f}", f"{row['compile_s']:.2f}", temp,
        f"{row['peak_rss_mb']:.0f}"]])[2]


HEADER = "\n".join(markdown_table(HEADINGS, []))


def write_json(result: dict[str, Any], path: str) -> None:
    atomic_write_text(path, json.dumps(result, indent=2) + "\n")
