"""Run directories: what a finished run holds and how it is read back.

A run directory holds ``config.json`` (everything resolved: ``{"train": ..., "scenario":
...}``), ``metrics.jsonl`` (one line per update), ``checkpoints/latest.msgpack`` and, at the
end, ``policy.msgpack`` (network parameters; flax's msgpack, which executes no code when
loaded). Evaluations are cached beside them (``eval_path``), learned adversaries below them
(``adversary_dir``). Below training, evaluation and summaries: every module that reads runs
reads them here.
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import jax.numpy as jnp
from flax import serialization

from camappo.algos import ppo
from camappo.algos.actor_critic import RolloutConfig, make_network
from camappo.scenario import Scenario, ScenarioError


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or does not match the run."""


# the PPOConfig fields that shape the network: a hardened policy keeps its victim's
NETWORK_FIELDS = ("hidden", "obs_norm", "value_norm", "obs_stack", "lane_features",
                  "lane_by_road")


RUN_PATHS = ("victim", "population")  # fields naming other run directories


def each_path(value, fn):
    """``fn`` applied to a RUN_PATHS value: a path, a list of paths, or None."""
    if value is None:
        return None
    if isinstance(value, (list, tuple)):
        return [fn(p) for p in value]
    return fn(value)


def recorded_path(run_dir: str, path: str) -> str:
    """The absolute path of a run directory (``RUN_PATHS``) as ``run_dir/config.json`` records
    it (relative to the run directory; runs trained before that recorded an absolute path)."""
    return os.path.normpath(os.path.join(os.path.abspath(run_dir), path))


def round_of(run_dir: str) -> int:
    """How many ATLA rounds made the policy of ``run_dir`` (0 for a plain run; a run trained
    before rounds were recorded counts as one round; an unreadable run as 0: loading its policy
    names the problem)."""
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            train = json.load(f)["train"]
        return int(train.get("hardening_round", train["algo"] == "atla"))
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def network_fields(learner: dict[str, Any]) -> dict[str, Any]:
    """The network's settings in a learner's stored config. A field that an older run's
    config.json lacks was not there when it trained: it takes RolloutConfig's value (the
    option off), the network such runs had."""
    off = RolloutConfig()
    fields = {n: learner.get(n, getattr(off, n)) for n in NETWORK_FIELDS}
    return {**fields, "hidden": tuple(fields["hidden"])}


def load_policy(run_dir: str, weights: str = "kept"):
    """(net, params, config dict) of a finished run's ``policy.msgpack``, or of the weights
    ``WEIGHT_FILES`` names (``last``: written by runs with checkpoint selection,
    ``select_every``)."""
    if weights not in WEIGHT_FILES:
        raise ScenarioError(f"weights={weights!r} is invalid: allowed "
                            f"{', '.join(WEIGHT_FILES)}")
    cfg_path = os.path.join(run_dir, "config.json")
    if not os.path.exists(cfg_path):
        raise CheckpointError(f"{run_dir!r} is not a run directory: no config.json")
    try:
        with open(cfg_path) as f:
            conf = json.load(f)
        train = conf["train"]
        gated = train["algo"] == "gate"
    except (ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{cfg_path} is corrupt: {err!r}") from None
    if gated:
        return _load_gate(run_dir, conf, weights)
    try:
        learner = train["acktr"] if train["algo"] == "maacktr" else train["ppo"]
        sc = conf["scenario"]
        # the fields the network and its input shape depend on (a run's other fields may
        # predate the current Scenario)
        shape = Scenario(obs_range=tuple(sc.get("obs_range", Scenario.obs_range)),
                         lane_width=sc.get("lane_width", Scenario.lane_width),
                         # a learned adversary reads the paper's columns, whatever its victim
                         v2v_check=sc.get("v2v_check", False) and train["algo"] != "adversary")
        net = make_network(ppo.PPOConfig(**network_fields(learner)), shape)
        obs = jnp.zeros((sc["av_count"][1], net.window * sc["obs_vehicles"],
                         shape.obs_shape[1]))
    except (ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{cfg_path} is corrupt: {err!r}") from None
    template = net.init(jax.random.key(0), obs)
    path = os.path.join(run_dir, WEIGHT_FILES[weights])
    if not os.path.exists(path):
        if weights != "kept" and os.path.exists(os.path.join(run_dir, WEIGHT_FILES["kept"])):
            allowed = [w for w, f in WEIGHT_FILES.items()
                       if os.path.exists(os.path.join(run_dir, f))]
            raise ScenarioError(f"weights={weights!r} is invalid for {run_dir!r}: it has no "
                                f"{WEIGHT_FILES[weights]} (only runs with checkpoint selection, "
                                "select_every, write it); "
                                f"allowed: {', '.join(allowed)}")
        raise CheckpointError(f"{path} is missing: the run has not finished (resume it first)")
    try:
        with open(path, "rb") as f:
            params = serialization.from_bytes(template, f.read())
    except Exception as err:
        raise CheckpointError(f"{path} is corrupt: {err}") from None
    return net, params, conf


def _load_gate(run_dir: str, conf: dict[str, Any], weights: str):
    """(net, params, config) of a gated run (``write_gate``): its two policies composed."""
    from camappo.algos.gate import Gated, tolerance

    train = conf["train"]
    parts = {name: load_policy(recorded_path(run_dir, train[name]), weights)
             for name in ("fast", "robust")}
    shape = Scenario(attack_sigma=tuple(conf["scenario"]["attack_sigma"]),
                     obs_range=tuple(conf["scenario"]["obs_range"]))
    net = Gated(parts["fast"][0], parts["robust"][0], tolerance(shape, train["threshold"]))
    return net, {"params": {n: p[1]["params"] for n, p in parts.items()}}, conf


def write_gate(fast: str, robust: str, out: str, threshold: float | None = None) -> dict:
    """A gated run directory ``out`` (``camappo.algos.gate``): the run directories ``fast``
    and ``robust`` (recorded relative to ``out``) behind the V2V consistency gate at
    ``threshold`` sigma; its scenario is the fast run's with ``v2v_check`` and ``v2v_repair``,
    its seed the fast run's. Returns its config."""
    from camappo.algos.gate import DEFAULT_THRESHOLD
    from camappo.util import atomic_write_text

    threshold = DEFAULT_THRESHOLD if threshold is None else threshold
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or \
            not 0 < threshold < float("inf"):
        raise ScenarioError(f"threshold={threshold!r} is invalid: allowed a number of sigma > 0")
    confs = {}
    for name, path in (("fast", fast), ("robust", robust)):
        net, _, conf = load_policy(path)
        if conf["train"]["algo"] in ("gate", "adversary", "maacktr") or \
                conf["scenario"].get("v2v_check", False):
            raise ScenarioError(f"{name}={path!r} is invalid: allowed a PPO-family run on the "
                                "paper's five columns (not a gate, an adversary, MAACKTR or a "
                                "v2v_check run)")
        confs[name] = (net, conf)
    (f_net, f_conf), (r_net, r_conf) = confs["fast"], confs["robust"]
    if f_net.window != r_net.window:
        raise ScenarioError(f"robust={robust!r} is invalid: its memory is {r_net.window} frames, "
                            f"the fast policy's {f_net.window}; allowed the same")
    same = ("obs_vehicles", "obs_range", "attack_sigma", "av_count", "horizon")
    differ = [n for n in same if f_conf["scenario"].get(n) != r_conf["scenario"].get(n)]
    if differ:
        raise ScenarioError(f"robust={robust!r} is invalid: its {', '.join(differ)} differ "
                            "from the fast run's; allowed runs of one scenario")
    if os.path.exists(os.path.join(out, "config.json")):
        raise ScenarioError(f"out={out!r} already holds a run: allowed a new folder")
    rel = lambda p: os.path.relpath(os.path.abspath(p), os.path.abspath(out))  # noqa: E731
    conf = {"train": {"algo": "gate", "fast": rel(fast), "robust": rel(robust),
                      "threshold": float(threshold), "k_target": None,
                      "seed": f_conf["train"]["seed"]},
            "scenario": {**f_conf["scenario"], "v2v_check": True, "v2v_repair": True}}
    os.makedirs(out, exist_ok=True)
    atomic_write_text(os.path.join(out, "config.json"), json.dumps(conf, indent=2) + "\n")
    return conf


# The weights a finished run keeps, by name: the policy it stands for (its last, or what
# checkpoint selection chose) and, beside it, the last update's where selection set it aside.
WEIGHT_FILES = {"kept": "policy.msgpack", "last": "policy_last.msgpack"}


def eval_path(run_dir: str, k: float, policy: str, attack: str = "gaussian",
              weights: str = "kept") -> str:
    """Where a run's evaluation at K is cached (the paper's Gaussian attack: eval_k5_sample.json;
    another attack kind: eval_mad_k5_sample.json; weights other than the kept policy's:
    eval_k5_sample_last.json)."""
    kind = "" if attack == "gaussian" else f"{attack}_"
    which = "" if weights == "kept" else f"_{weights}"
    return os.path.join(run_dir, f"eval_{kind}k{k:g}_{policy}{which}.json")


def adversary_dir(run_dir: str, target: str, k: float, policy: str = "sample") -> str:
    """Where ``camappo attack`` keeps the learned adversary of a run for a target and K,
    trained against the victim's ``policy`` (sample | greedy: ``..._greedy``)."""
    return os.path.join(run_dir, "adversary",
                        f"{target}_k{k:g}" + ("_greedy" if policy == "greedy" else ""))


def load_adversary(run_dir: str, target: str, k: float, policy: str = "sample"):
    """(net, params, config) of the learned adversary of ``run_dir`` for ``target`` at K,
    trained against the victim acting by ``policy``."""
    path = adversary_dir(run_dir, target, k, policy)
    if not os.path.exists(os.path.join(path, "policy.msgpack")):
        how = " --policy greedy" if policy == "greedy" else ""
        raise CheckpointError(f"{run_dir!r} has no learned adversary for target={target!r} at "
                              f"K = {k:g} against the {policy} policy ({path}): train it with "
                              f"camappo attack {run_dir} --target {target} --k {k:g}{how}")
    return load_policy(path)


def training_time(run_dir: str) -> dict[str, float]:
    """Wall time, env steps and env steps/s of a run (its last metrics line; a resumed run's
    wall time goes on from its last logged line)."""
    last: dict[str, Any] = {}
    path = os.path.join(run_dir, "metrics.jsonl")
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                if line.strip():
                    last = json.loads(line)
    return {"train_env_steps": last.get("env_steps"), "train_wall_s": last.get("wall_s"),
            "train_steps_per_s": last.get("steps_per_s")}
