"""The fast backend: the multi-lane on-ramp merge as pure, jittable JAX functions.

    obs, state = reset(key, params)
    obs, state, reward, done, info = step(key, state, actions, params)

``params`` is a :class:`camappo.scenario.Scenario`. Shapes are static: ``A = max_avs`` AV slots
and ``max_hdvs`` HDV slots, with masks for the slots unused in an episode. ``actions`` is an int
array [A] of meta-actions (0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER); actions of
absent AVs are ignored. Both functions vmap over a batch of environments.

``reward`` is the regional reward of Eq. 7 per AV slot (unscaled, 0 for absent AVs); ``done`` is
``terminated | truncated``: terminated when any AV has collided, truncated after ``horizon``
decisions without one (a time limit, so learners bootstrap through it). ``info`` holds the rest,
see :func:`step`.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from camappo.scenario import N_ACTIONS, PERSISTENT_ATTACKS, Scenario, ScenarioError
from camappo.sim import attack, control, observation, reward, road
from camappo.sim.spawn import spawn
from camappo.sim.traffic import Traffic, frame


@struct.dataclass
class EnvState:
    traffic: Traffic  # per-vehicle world state, [V] arrays
    speed_index: jnp.ndarray  # [A] int32, index of each AV's target speed
    attacked: jnp.ndarray  # [A] bool, AVs whose observation is perturbed this episode
    spawn_lane: jnp.ndarray  # [A] int32, lane each AV spawned on (0 first straight, 1 second)
    t: jnp.ndarray  # int32, decisions taken in this episode
    fault: attack.Fault  # what a persistent observation fault remembers (attack.persist)


def is_av_mask(sc: Scenario) -> np.ndarray:
    """Static [V] mask: the first max_avs slots are AVs."""
    return np.arange(sc.max_vehicles) < sc.max_avs


def action_mask(state: EnvState, params: Scenario):
    """[A, 5] bool: meta-actions available to each AV now (absent AVs: IDLE only)."""
    tr, n_av = state.traffic, params.max_avs
    return control.available_actions(
        params, tr.lane[:n_av], tr.x[:n_av], tr.y[:n_av], state.speed_index, tr.present[:n_av]
    )


def make_state(params: Scenario, key, traffic: Traffic, speed_index=None, spawn_lane=None):
    """An EnvState from an explicit traffic snapshot (tests, cross-backend starts)."""
    n_av = params.max_avs
    if speed_index is None:
        speed_index = jnp.full((n_av,), params.initial_target_speed_index, jnp.int32)
    if spawn_lane is None:
        spawn_lane = traffic.lane[:n_av]
    attacked = attack.attacked_avs(key, params.attack_target, traffic.present[:n_av])
    return EnvState(traffic, jnp.asarray(speed_index, jnp.int32), attacked,
                    jnp.asarray(spawn_lane, jnp.int32), jnp.zeros((), jnp.int32),
                    attack.init_fault(params, jax.random.fold_in(key, 3)))


def initial_traffic(params: Scenario, sp) -> Traffic:
    """Traffic at spawn: target lane = spawn lane, AVs at the initial target speed, HDVs' target
    speed = their initial speed (IDM clips it to the lane limit), MOBIL timers as highway-env."""
    is_av = is_av_mask(params)
    av_target = params.target_speeds[params.initial_target_speed_index]
    target_speed = jnp.where(is_av, av_target, sp.desired_speed)
    # highway-env: timer = (sum(position) * pi) % LANE_CHANGE_DELAY.
    timer = jnp.mod((sp.x + sp.y) * np.pi, params.mobil_delay)
    return Traffic(
        x=sp.x, y=sp.y, heading=sp.heading, speed=sp.speed, lane=sp.lane, target_lane=sp.lane,
        target_speed=target_speed.astype(jnp.float32), crashed=jnp.zeros_like(sp.present),
        present=sp.present, timer=timer, time_wanted=sp.time_wanted, politeness=sp.politeness,
    )


def state_from_vehicles(params: Scenario, avs, hdvs=(), key=None, speed_index=None) -> EnvState:
    """An EnvState from explicit vehicles, for tests and for starting two backends alike.

    ``avs`` and ``hdvs`` are sequences of ``(x, lane, speed)`` or ``(x, lane, speed, y)``: the
    vehicle sits on the lane's centre line (or at ``y``), heading along the lane. They fill the
    first AV / HDV slots; the remaining slots are absent.
    """
    return state_from_initial(params, vehicles_to_initial(params, avs, hdvs),
                              jax.random.key(0) if key is None else key, speed_index)


def vehicles_to_initial(params: Scenario, avs, hdvs=()) -> dict[str, np.ndarray]:
    """The initial-condition dict (see initial_conditions) of explicit vehicles."""
    from camappo.sim.spawn import FAR_AWAY

    n_av, n_hdv = params.max_avs, params.max_hdvs
    if len(avs) > n_av or len(hdvs) > n_hdv:
        raise ScenarioError(
            f"{len(avs)} AVs / {len(hdvs)} HDVs given; the scenario has {n_av} AV and "
            f"{n_hdv} HDV slots (av_count / hdv_count upper bounds)"
        )
    n_v = params.max_vehicles
    init = {"x": np.zeros(n_v, np.float32), "y": np.zeros(n_v, np.float32),
            "speed": np.zeros(n_v, np.float32), "lane": np.zeros(n_v, np.int32),
            "present": np.zeros(n_v, bool)}
    for offset, vehicles in ((0, avs), (n_av, hdvs)):
        for k, v in enumerate(vehicles):
            i = offset + k
            init["x"][i], init["lane"][i], init["speed"][i] = v[0], v[1], v[2]
            init["y"][i] = v[3] if len(v) > 3 else float(
                road.lane_center_y(params, np.int32(v[1]), v[0]))
            init["present"][i] = True
    present = init["present"]
    init["x"] = np.where(present, init["x"], FAR_AWAY - 100.0 * np.arange(n_v)).astype(np.float32)
    init["heading"] = np.where(
        present, np.asarray(road.lane_heading(params, init["lane"], init["x"])), 0.0
    ).astype(np.float32)
    return init


INITIAL_FIELDS = ("x", "y", "heading", "speed", "lane", "present")
DRIVER_FIELDS = ("desired_speed", "time_wanted", "politeness")
"""Optional in an initial-condition dict: absent, the drivers are identical (the paper's)."""


def initial_conditions(key, params: Scenario) -> dict[str, np.ndarray]:
    """A spawn drawn by the shared rule, as NumPy arrays over the vehicle slots (AVs first):
    ``x, y, heading, speed, lane, present`` and the drivers' ``desired_speed, time_wanted,
    politeness``. Both backends start from such a dict."""
    sp = jax.device_get(spawn(key, params))
    return {name: np.array(getattr(sp, name)) for name in INITIAL_FIELDS + DRIVER_FIELDS}


def state_from_initial(params: Scenario, initial: dict[str, Any], key,
                       speed_index=None) -> EnvState:
    """The fast backend's EnvState for an initial-condition dict (see initial_conditions)."""
    from camappo.sim.spawn import Spawn

    arrays = {k: jnp.asarray(initial[k]) for k in INITIAL_FIELDS}
    n_v = params.max_vehicles
    for name, value in arrays.items():
        if value.shape != (n_v,):
            raise ScenarioError(
                f"initial[{name!r}] has shape {value.shape}; expected ({n_v},), one per vehicle slot"
            )
    present = arrays["present"].astype(bool)
    speed = arrays["speed"].astype(jnp.float32)
    if all(k in initial for k in DRIVER_FIELDS):
        drivers = [jnp.asarray(initial[k], jnp.float32) for k in DRIVER_FIELDS]
    else:
        drivers = [speed, jnp.full((n_v,), params.idm_time_wanted, jnp.float32),
                   jnp.full((n_v,), params.mobil_politeness, jnp.float32)]
    sp = Spawn(arrays["x"].astype(jnp.float32), arrays["y"].astype(jnp.float32),
               arrays["heading"].astype(jnp.float32), speed,
               arrays["lane"].astype(jnp.int32), present,
               jnp.sum(present[: params.max_avs]), jnp.sum(present[params.max_avs:]), *drivers)
    return make_state(params, key, initial_traffic(params, sp), speed_index=speed_index)


def observe(key, state: EnvState, params: Scenario):
    """(policy observation [A, N, 5], state) of ``state`` (attack applied as configured; the
    state carries a persistent fault on)."""
    tr = state.traffic
    seen = observation.nearest_vehicles(params, tr.x, tr.y, tr.present, params.max_avs)
    return observation_of(key, state, seen, params)


def reset_state(key, params: Scenario) -> EnvState:
    """Draw an episode's initial state (no observation). ``reset`` = this + ``observe``."""
    k_spawn, k_attack = jax.random.split(key)
    return make_state(params, k_attack, initial_traffic(params, spawn(k_spawn, params)))


def reset(key, params: Scenario):
    """Draw an episode's initial state. Returns (obs [A, N, 5], state)."""
    k_state, k_obs = jax.random.split(key)
    return observe(k_obs, reset_state(k_state, params), params)


def transition(key, state: EnvState, actions, params: Scenario):
    """``step`` without building the observation: (state, reward, done, info, seen).

    ``seen`` (who each AV observes) is what the regional reward needed; ``observation_of`` turns
    it into the observation. Wrappers that pick between this state and a fresh one observe only
    the state they keep.
    """
    del key  # the transition is deterministic; the key only drives the attack noise
    return _transition(state, actions, params)


def physical_rows(state: EnvState, seen, params: Scenario):
    """The clean observation [A, N, 5] of ``state`` in physical units (before attack and
    normalisation), given who each AV sees (``seen``; None: computed here)."""
    tr = state.traffic
    if seen is None:
        seen = observation.nearest_vehicles(params, tr.x, tr.y, tr.present, params.max_avs)
    vx, vy = tr.speed * jnp.cos(tr.heading), tr.speed * jnp.sin(tr.heading)
    return observation.kinematic_rows(tr.x, tr.y, vx, vy, tr.present, seen)


def row_ids(state: EnvState, params: Scenario):
    """[A, N] the vehicle slot of each row of ``state``'s clean observation (-1 none): what
    ``observation.check`` needs of rows that a caller perturbs itself (nobody hidden)."""
    tr = state.traffic
    n_av = params.max_avs
    seen = observation.nearest_vehicles(params, tr.x, tr.y, tr.present, n_av)
    return observation.row_ids(seen, tr.present[:n_av])


def observation_of(key, state: EnvState, seen, params: Scenario):
    """(policy observation [A, N, F], state) of ``state`` given who each AV sees. A drawn
    attack (gaussian, uniform, a persistent fault, whose state the returned state carries on)
    is applied here; an adaptive one (mad, critic, learned) is not: it needs the victim, and
    the episode runner that knows the victim applies it (``attack.adaptive``)."""
    tr = state.traffic
    n_av, fault = params.max_avs, state.fault
    gone = None
    if params.attack_kind == "missing":  # the attacked AVs' object lists lack some vehicles
        gone, fault = attack.hidden(params, key, fault, state.attacked, params.attack_k,
                                    params.attack_target)
    if seen is None or gone is not None:
        seen = observation.nearest_vehicles(params, tr.x, tr.y, tr.present, n_av, hidden=gone)
    rows = physical_rows(state, seen, params)
    ids = observation.row_ids(seen, tr.present[:n_av])
    if params.attack_kind in ("correlated", "bias", "stale"):
        rows, fault, ids = attack.persist(params, key, rows, ids, fault, state.attacked,
                                          params.attack_k, params.attack_target, state.t == 0)
    elif params.attack_kind not in PERSISTENT_ATTACKS:
        rows = attack.perturb(params, key, rows, state.attacked, params.attack_k,
                              params.attack_target)
    age = None  # the rows' time stamp: only the V2V options read it
    if params.v2v_check or params.v2v_repair:
        age = attack.age(params, state.t, state.attacked, params.attack_k, params.attack_target)
    rows = observation.perceive(params, rows, ids, age)
    return observation.normalise(params, rows), state.replace(fault=fault)


def step(key, state: EnvState, actions, params: Scenario):
    """One decision: apply the AVs' meta-actions, simulate ``frames_per_decision`` frames.

    Returns (obs, state, reward, done, info). ``info`` (all arrays, per AV slot unless noted):
    ``speed`` (m/s), ``crashed``, ``lane``, ``lane_change`` (started a lane change this decision),
    ``spawn_lane``, ``attacked``, ``av_mask``, ``action_mask`` [A, 5] for the next decision,
    ``reward_terms`` [A, 5] unscaled (collision, speed, headway, merge, lane_change),
    ``local_reward`` (Eq. 1), and scalars ``mean_reward`` (mean local reward over present AVs,
    the quantity whose episode sum the paper reports as avg. reward), ``mean_speed``,
    ``terminated``, ``truncated``, ``success`` (the horizon reached without an AV collision).
    """
    state, reward_, done, info, seen = _transition(state, actions, params)
    obs, state = observation_of(key, state, seen, params)
    return obs, state, reward_, done, info


def _transition(state: EnvState, actions, params: Scenario):
    sc = params
    n_av = sc.max_avs
    tr = state.traffic
    is_av = is_av_mask(sc)
    actions = jnp.asarray(actions, jnp.int32)

    # Decision: new target lanes / speeds for the AVs.
    av = slice(0, n_av)
    av_target_lane, speed_index, lane_change = control.apply_meta_action(
        sc, actions, tr.x[av], tr.y[av], tr.lane[av], tr.target_lane[av], tr.speed[av],
        state.speed_index,
    )
    lane_change = lane_change & tr.present[av]
    tr = tr._replace(
        target_lane=tr.target_lane.at[av].set(av_target_lane),
        target_speed=tr.target_speed.at[av].set(control.index_to_speed(sc, speed_index)),
    )
    # a loop, not unrolled: every program with the simulator in it traces and compiles one frame
    tr = jax.lax.fori_loop(0, sc.frames_per_decision, lambda _, t: frame(sc, t, is_av), tr)

    state = state.replace(traffic=tr, speed_index=speed_index, t=state.t + 1)
    return score(state, lane_change, sc)


def score(state: EnvState, lane_change, params: Scenario):
    """Reward, done, info and who-sees-whom of a state reached by a decision.

    Shared by both backends (the highway-env one builds an EnvState from its vehicles):
    ``lane_change`` flags the AVs whose decision started a lane change. Returns
    (state, reward, done, info, seen) like :func:`transition`.
    """
    sc = params
    n_av = sc.max_avs
    tr = state.traffic
    av = slice(0, n_av)
    av_present = tr.present[av]
    crashed = tr.crashed[av] & av_present
    terminated = jnp.any(crashed)
    truncated = (state.t >= sc.horizon) & ~terminated

    seen = observation.nearest_vehicles(sc, tr.x, tr.y, tr.present, n_av)
    headway = reward.headway_distance(sc, tr.x, tr.lane, tr.present, n_av)
    terms = reward.reward_terms(
        sc, tr.speed[av], crashed, headway, road.on_merge_lane(sc, tr.lane[av], tr.x[av]),
        tr.x[av], lane_change,
    )
    terms = jnp.where(av_present[:, None], terms, 0.0)
    local = reward.local_reward(sc, terms)
    regional = reward.regional_reward(local, observation.seen_avs(seen, av_present))
    n_present = jnp.maximum(jnp.sum(av_present), 1)
    info: dict[str, Any] = {
        "speed": jnp.where(av_present, tr.speed[av], 0.0),
        "crashed": crashed,
        "lane": jnp.where(av_present, tr.lane[av], -1),
        "lane_change": lane_change,
        "spawn_lane": state.spawn_lane,
        "attacked": state.attacked,
        "av_mask": av_present,
        "action_mask": action_mask(state, sc),
        "reward_terms": terms,
        "local_reward": local,
        "mean_reward": jnp.sum(local) / n_present,
        "mean_speed": jnp.sum(jnp.where(av_present, tr.speed[av], 0.0)) / n_present,
        "terminated": terminated,
        "truncated": truncated,
        "success": truncated,
    }
    return state, regional, terminated | truncated, info, seen


def check_actions(actions, params: Scenario) -> None:
    """Raise ScenarioError unless ``actions`` is an int array [..., A] with values in 0..4.

    For user-facing entry points; skipped for traced values (inside jit)."""
    if isinstance(actions, jax.core.Tracer):
        return
    arr = np.asarray(actions)
    if arr.ndim == 0 or arr.shape[-1] != params.max_avs:
        raise ScenarioError(
            f"actions has shape {arr.shape}; expected (..., {params.max_avs}), one per AV slot"
        )
    if not np.issubdtype(arr.dtype, np.integer):
        raise ScenarioError(f"actions has dtype {arr.dtype}; expected integers 0..{N_ACTIONS - 1}")
    bad = (arr < 0) | (arr >= N_ACTIONS)
    if bad.any():
        raise ScenarioError(
            f"actions contains {arr[bad].ravel()[:5].tolist()}; allowed: 0..{N_ACTIONS - 1} "
            "(0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER)"
        )


def random_actions(key, mask):
    """A uniformly random *available* meta-action per AV, from an [..., A, 5] mask."""
    return jax.random.categorical(key, jnp.where(mask, 0.0, -jnp.inf)).astype(jnp.int32)


class MergeEnv:
    """Convenience object around the pure functions: a fixed scenario, jitted calls, checks.

        env = MergeEnv(av_count=(5, 5))
        obs, state = env.reset(jax.random.key(0))
        obs, state, reward, done, info = env.step(key, state, actions)

    ``step`` validates concrete actions (shape and range) before calling the jitted function;
    training code that traces its own loop should call :func:`step` directly.
    """

    def __init__(self, scenario: Scenario | None = None, **overrides: Any) -> None:
        base = scenario if scenario is not None else Scenario()
        self.params = base.with_overrides(**overrides) if overrides else base
        self._reset = jax.jit(reset)
        self._step = jax.jit(step)

    @property
    def n_agents(self) -> int:
        return self.params.max_avs

    def reset(self, key):
        return self._reset(key, self.params)

    def step(self, key, state: EnvState, actions):
        check_actions(actions, self.params)
        return self._step(key, state, jnp.asarray(actions, jnp.int32), self.params)

    def action_mask(self, state: EnvState):
        return action_mask(state, self.params)
