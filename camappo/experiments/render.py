"""``camappo render RUN_DIR --scenario S --k K --out episode.gif``: one episode of a trained policy.

The episode runs on the fast backend; every decision becomes one frame (5 frames per second of
simulated time at the default ``fps``). With an attack, the attacked AV is outlined and the
vehicles as its noisy observation places them are drawn as magenta ghosts: the observation's
rows turned back into metres (the ego row is absolute, the others relative to it).
"""

from __future__ import annotations

import os

import jax
import numpy as np

from camappo.algos.actor_critic import policy_fn
from camappo.experiments import evaluate as ev
from camappo.render import render_frame
from camappo.scenario import Scenario, ScenarioError, traffic_overrides
from camappo.sim import observation

FORMATS = (".gif", ".mp4")


def believed_positions(sc: Scenario, obs_row_block) -> np.ndarray:
    """[G, 2] (x, y) in metres of the vehicles an AV observes, from its normalised rows [N, 5]."""
    rows = np.asarray(obs_row_block, np.float32) * np.asarray(observation.feature_scale(sc))
    seen = rows[1:, 0] > 0.5
    return np.asarray(observation.absolute(rows))[1:, :2][seen]


_TRACERS: dict = {}


def episode_trace(net, params, sc: Scenario, key, greedy: bool = False):
    """[(state, obs)] at the start and after every decision of one episode, and its outcome,
    from the evaluation's episode runner (episode 0 of ``key``'s evaluation).

    The initial state depends on ``key`` only, not on the attack: the same key gives the same
    traffic in every test scenario (Fig. 5)."""
    cache_key = (net, greedy, sc.horizon)
    if cache_key not in _TRACERS:  # one compilation for every scenario and K (dynamic leaves)
        _TRACERS[cache_key] = ev.make_evaluator(policy_fn(net, greedy), 1, sc.horizon,
                                                record=True, window=net.window)
    runner = _TRACERS[cache_key]
    out = jax.device_get(runner(key, params, sc))
    tr = jax.tree_util.tree_map(lambda x: x[0], out["trace"])
    n = int(out["length"][0])
    trace = [(tr["state0"], tr["obs0"])] + [
        (jax.tree_util.tree_map(lambda x, t=t: x[t], tr["state"]), tr["obs"][t]) for t in range(n)]
    outcome = "collision" if out["crashed"][0] else (
        "success" if out["success"][0] else "truncated")
    return trace, outcome


def record_episode(net, params, sc: Scenario, key, greedy: bool = False):
    """Frames [T, H, W, 3] of one episode and its outcome."""
    is_av = np.arange(sc.max_vehicles) < sc.max_avs
    trace, outcome = episode_trace(net, params, sc, key, greedy)
    frames = []
    for t, (state, obs) in enumerate(trace):
        tr = jax.device_get(state.traffic)
        attacked = np.asarray(state.attacked)
        ghosts = None
        if sc.attack_k > 0 and attacked.any():
            ghosts = believed_positions(sc, np.asarray(obs)[int(np.argmax(attacked))])
        caption = f"t = {t / sc.policy_frequency:4.1f} s   K = {float(sc.attack_k):g}"
        frames.append(render_frame(sc, tr.x, tr.y, tr.heading, tr.present, is_av, tr.crashed,
                                   attacked, ghosts=ghosts, caption=caption))
    return np.stack(frames), outcome


def render_run(run_dir: str, out: str, scenario: str = "ideal", k: float = 1.0, seed: int = 0,
               greedy: bool = False, fps: int = 5, traffic: str | None = None) -> dict:
    """Write the GIF (or MP4, with imageio-ffmpeg installed) of one evaluation episode (in the
    run's traffic, or the mode ``traffic``)."""
    import imageio.v2 as imageio

    from camappo.experiments.rundir import load_policy

    ext = os.path.splitext(out)[1].lower()
    if ext not in FORMATS:
        raise ScenarioError(f"out={out!r} is invalid: the file must end in {' or '.join(FORMATS)}")
    parent = os.path.dirname(os.path.abspath(out))
    above = parent
    while not os.path.exists(above):  # the nearest existing folder on the way to ``out``
        above = os.path.dirname(above)
    if not os.path.isdir(above):
        raise ScenarioError(f"out={out!r} is invalid: {above!r} is a file, not a folder; allowed "
                            "a path whose folders are folders (or do not exist yet)")
    if os.path.isdir(out):
        raise ScenarioError(f"out={out!r} is invalid: it is a folder; allowed a file path "
                            f"ending in {' or '.join(FORMATS)}")
    ev.eval_scenario(Scenario(), scenario, k)  # bad input fails before the run is loaded
    modes = traffic_overrides(traffic) if traffic else {}
    net, params, conf = load_policy(run_dir)
    sc = ev.eval_scenario(ev.scenario_of(conf).with_overrides(**modes), scenario, k)
    frames, outcome = record_episode(net, params, sc, jax.random.fold_in(ev.eval_key(seed), 99),
                                     greedy)
    os.makedirs(parent, exist_ok=True)
    tmp = out + ".tmp" + ext
    if ext == ".gif":
        imageio.mimsave(tmp, list(frames), duration=1000 / fps, loop=0)
    else:
        try:
            imageio.mimsave(tmp, list(frames), fps=fps)
        except Exception as err:  # no ffmpeg backend
            raise ScenarioError(f"out={out!r}: MP4 needs imageio-ffmpeg "
                                f"(pip install imageio-ffmpeg): {err}") from None
    os.replace(tmp, out)
    return {"frames": int(frames.shape[0]), "outcome": outcome, "out": out,
            "size": (int(frames.shape[2]), int(frames.shape[1]))}
