"""Training runs: ``camappo train --algo {mappo,ad-mappo,ca-mappo} --k-target K --seed S --out DIR``.

A run directory holds ``config.json`` (everything resolved), ``metrics.jsonl`` (one line per
update), ``checkpoints/latest.msgpack`` (written atomically every ``checkpoint_every`` updates;
msgpack via flax.serialization, which executes no code when loaded) and, at the end,
``policy.msgpack`` (network parameters only). ``--resume`` continues from the latest checkpoint,
dropping metric lines written after it, so no finished work is lost or counted twice.

- MAPPO trains without noise; Ad-MAPPO with the attack on the first-straight AV at K_target from
  the start; CA-MAPPO with that attack at the curriculum's K (Algorithm 1): every
  ``test_every`` updates the greedy policy is tested for ``test_episodes`` episodes with each
  number of AVs in ``test_av_counts`` at the current K, and K rises on a new best average reward.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from camappo.algos import ppo
from camappo.algos.curriculum import Curriculum, CurriculumConfig
from camappo.experiments import evaluate as ev
from camappo.scenario import ATTACK_FIRST, ATTACK_NONE, Scenario, ScenarioError, require_ints
from camappo.util import atomic_write_bytes, atomic_write_text

ALGOS = ("mappo", "ad-mappo", "ca-mappo")


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or does not match the run."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    algo: str = "mappo"
    """mappo (no noise), ad-mappo (attack at K_target throughout), ca-mappo (curriculum)."""
    k_target: float | None = None
    """Target noise intensity (required for ad-mappo and ca-mappo; must be None for mappo)."""
    seed: int = 0
    """Seed of the training stream (network init, environments, sampling)."""
    ppo: ppo.PPOConfig = ppo.PPOConfig()
    curriculum: CurriculumConfig | None = None
    """CA-MAPPO's K0 and dK (k_target is taken from k_target)."""
    test_every: int = 10
    """Updates between curriculum tests (T_testing)."""
    test_episodes: int = 16
    """Episodes per AV count in each curriculum test (c)."""
    test_av_counts: tuple[int, ...] = (4, 5, 6)
    """AV counts tested in each curriculum test."""
    checkpoint_every: int = 10
    """Updates between checkpoints."""

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ScenarioError(f"algo={self.algo!r} is invalid: allowed {', '.join(ALGOS)}")
        if self.algo == "mappo" and self.k_target is not None:
            raise ScenarioError("k_target is invalid for mappo (it trains without noise): omit it")
        if self.algo != "mappo":
            k = self.k_target
            if not isinstance(k, (int, float)) or not math.isfinite(k) or k < 0:
                raise ScenarioError(f"k_target={k!r} is invalid: {self.algo} needs a finite K >= 0")
        require_ints(self, ("seed",), minimum=0)
        require_ints(self, ("test_every", "test_episodes", "checkpoint_every"))

    def curriculum_config(self) -> CurriculumConfig:
        base = self.curriculum or CurriculumConfig(k0=min(1.0, self.k_target), k_step=1.0,
                                                   k_target=self.k_target)
        return dataclasses.replace(base, k_target=float(self.k_target))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _training_scenario(cfg: TrainConfig, base: Scenario, k: float) -> Scenario:
    if cfg.algo == "mappo":
        return base.replace(attack_k=0.0, attack_target=ATTACK_NONE)
    return base.replace(attack_k=float(k), attack_target=ATTACK_FIRST)


class Run:
    """One training run in ``out``: fresh or resumed."""

    def __init__(self, cfg: TrainConfig, out: str, scenario: Scenario | None = None,
                 resume: bool = False, progress: bool = True) -> None:
        self.cfg, self.out, self.progress = cfg, out, progress
        self.scenario = scenario or Scenario()
        self.ckpt_path = os.path.join(out, "checkpoints", "latest.msgpack")
        self.metrics_path = os.path.join(out, "metrics.jsonl")
        if resume and not os.path.exists(self.ckpt_path):
            raise CheckpointError(f"--resume: no checkpoint at {self.ckpt_path}")
        if not resume and os.path.exists(self.ckpt_path):
            raise ScenarioError(f"out={out!r} already holds a run: pass --resume or a new folder")
        self.resume = resume
        self.net, _, self._init, self._update = ppo.make_update(cfg.ppo, self.scenario)
        self.curriculum = Curriculum(cfg.curriculum_config()) if cfg.algo == "ca-mappo" else None
        self._testers = None

    # -- persistence ------------------------------------------------------------------------
    def _save(self, runner: ppo.RunnerState) -> None:
        state = {
            "runner": serialization.to_state_dict(runner._replace(key=jax.random.key_data(runner.key))),
            "curriculum": self.curriculum.state_dict() if self.curriculum else {},
        }
        atomic_write_bytes(self.ckpt_path, serialization.msgpack_serialize(jax.device_get(state)))

    def _load(self, template: ppo.RunnerState) -> ppo.RunnerState:
        try:
            with open(self.ckpt_path, "rb") as f:
                raw = serialization.msgpack_restore(f.read())
            shaped = template._replace(key=jax.random.key_data(template.key))
            runner = serialization.from_state_dict(shaped, raw["runner"])
        except FileNotFoundError:
            raise CheckpointError(f"checkpoint {self.ckpt_path} is missing") from None
        except Exception as err:  # msgpack / structure errors: say which file and why
            raise CheckpointError(
                f"checkpoint {self.ckpt_path} is corrupt or from another configuration: {err}"
            ) from None
        if self.curriculum and raw.get("curriculum"):
            self.curriculum.load_state_dict(raw["curriculum"])
        return runner._replace(key=jax.random.wrap_key_data(jnp.asarray(runner.key)))

    def _trim_metrics(self, upto: int) -> None:
        if not os.path.exists(self.metrics_path):
            return
        with open(self.metrics_path) as f:
            lines = [l for l in f if l.strip() and json.loads(l)["update"] <= upto]
        atomic_write_text(self.metrics_path, "".join(lines))

    # -- curriculum tests ---------------------------------------------------------------------
    def _test_reward(self, params, k: float, index: int) -> float:
        if self._testers is None:
            self._testers = {
                n: ev.make_evaluator(ppo.policy_fn(self.net, greedy=True),
                                     self.cfg.test_episodes, self.scenario.horizon)
                for n in self.cfg.test_av_counts
            }
        rewards = []
        for n, evaluator in self._testers.items():
            sc = _training_scenario(self.cfg, self.scenario.with_overrides(av_count=(n, n)), k)
            key = jax.random.fold_in(ev.train_key(self.cfg.seed), 1_000_000 + index * 16 + n)
            rewards.append(float(np.mean(jax.device_get(evaluator(key, params, sc))["return"])))
        return float(np.mean(rewards))

    # -- the loop ---------------------------------------------------------------------------
    def train(self) -> dict[str, Any]:
        cfg = self.cfg
        os.makedirs(self.out, exist_ok=True)
        atomic_write_text(os.path.join(self.out, "config.json"),
                          json.dumps({"train": cfg.to_dict(),
                                      "scenario": dataclasses.asdict(self.scenario)},
                                     indent=2, default=str) + "\n")
        runner = self._init(ev.train_key(cfg.seed))
        if self.resume:
            runner = self._load(runner)
            self._trim_metrics(int(runner.update))
        k = self.curriculum.k if self.curriculum else (cfg.k_target or 0.0)
        steps_per_update = cfg.ppo.num_envs * cfg.ppo.num_steps
        start, total = int(runner.update), cfg.ppo.num_updates
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=total * steps_per_update, initial=start * steps_per_update,
                       unit="step", unit_scale=True, desc=f"{cfg.algo} seed {cfg.seed}")
        t0 = time.perf_counter()
        last: dict[str, Any] = {}
        for u in range(start, total):
            runner, metrics = self._update(runner, _training_scenario(cfg, self.scenario, k))
            metrics = {name: float(v) for name, v in jax.device_get(metrics).items()}
            done = u + 1
            elapsed = time.perf_counter() - t0
            test_reward = None
            if self.curriculum and done % cfg.test_every == 0:
                test_reward = self._test_reward(runner.params, k, done)
                k = self.curriculum.update(test_reward)
            line = {"update": done, "env_steps": done * steps_per_update, "wall_s": elapsed,
                    "steps_per_s": (done - start) * steps_per_update / max(elapsed, 1e-9),
                    "k": metrics.pop("k"), "test_reward": test_reward, **metrics}
            with open(self.metrics_path, "a") as f:
                f.write(json.dumps(line) + "\n")
            if done % cfg.checkpoint_every == 0 or done == total:
                self._save(runner)
            if bar is not None:
                bar.update(steps_per_update)
                bar.set_postfix(reward=f"{line['episode_return']:.1f}",
                                success=f"{line['episode_success']:.2f}", K=f"{line['k']:.2f}")
            last = line
        if bar is not None:
            bar.close()
        atomic_write_bytes(os.path.join(self.out, "policy.msgpack"),
                           serialization.to_bytes(jax.device_get(runner.params)))
        return last


def load_policy(run_dir: str, hidden: tuple[int, ...] | None = None):
    """(net, params) of a finished run's ``policy.msgpack`` (or its latest checkpoint)."""
    cfg_path = os.path.join(run_dir, "config.json")
    if not os.path.exists(cfg_path):
        raise CheckpointError(f"{run_dir!r} is not a run directory: no config.json")
    with open(cfg_path) as f:
        conf = json.load(f)
    hidden = tuple(hidden or conf["train"]["ppo"]["hidden"])
    net = ppo.ActorCritic(hidden)
    template = net.init(jax.random.key(0), jnp.zeros((conf["scenario"]["obs_vehicles"], 5)))
    path = os.path.join(run_dir, "policy.msgpack")
    if not os.path.exists(path):
        raise CheckpointError(f"{path} is missing: the run has not finished (resume it first)")
    try:
        with open(path, "rb") as f:
            params = serialization.from_bytes(template, f.read())
    except Exception as err:
        raise CheckpointError(f"{path} is corrupt: {err}") from None
    return net, params, conf
