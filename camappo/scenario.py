"""The multi-lane on-ramp merge scenario, as data.

Every constant of the simulation is a field of :class:`Scenario`. Defaults follow
``shared/reference/scenario.md``: the paper's Table 1 where it speaks, otherwise highway-env 1.12
and MARL_CAVs (the public code the paper builds on). Fields marked *decision* are choices of this
project where neither source fixes a value.

``Scenario`` is a JAX pytree (a ``flax.struct`` dataclass). Almost every field is *static*: it is
baked into the compiled program and changing it recompiles. Two fields are *dynamic* leaves, so
they can change inside or between jitted calls without recompiling: ``attack_k`` (the noise
intensity K, which the CA-MAPPO curriculum raises during training) and ``attack_target`` (which
AV is attacked, so one compiled evaluator serves all test scenarios).

Construction validates every field and raises :class:`ScenarioError` naming the field, the value
and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from flax import struct

# Attack targets (Section 4.2 / 5.2.1). Stored as ints so that the target can be a traced value.
ATTACK_TARGETS: tuple[str, ...] = ("none", "first-straight", "second-straight", "random", "all",
                                   "either-straight", "all-or-none")
(ATTACK_NONE, ATTACK_FIRST, ATTACK_SECOND, ATTACK_RANDOM, ATTACK_ALL,
 ATTACK_EITHER, ATTACK_ALL_OR_NONE) = range(len(ATTACK_TARGETS))
# Whose observation Ad-/CA-MAPPO may be trained against (the paper: the first straight).
TRAIN_ATTACK_TARGETS: tuple[str, ...] = ("first-straight", "second-straight", "either-straight",
                                         "random", "all", "all-or-none")
PAPER_TRAIN_ATTACK = TRAIN_ATTACK_TARGETS[0]  # the paper's numbers are for this one only
# Test scenarios of the evaluation: the paper's three (Section 5.2), then the attack on one AV
# drawn at random and on every AV; each names its attack target.
TEST_SCENARIOS: dict[str, int] = {"ideal": ATTACK_NONE, "attack-first": ATTACK_FIRST,
                                  "attack-second": ATTACK_SECOND, "attack-random": ATTACK_RANDOM,
                                  "attack-all": ATTACK_ALL}
# Attack kinds (camappo.sim.attack): drawn from a key alone, or adaptive (need the victim).
# learned: a trained adversary (camappo.algos.adversary) chooses the action to push the victim to.
# Persistent faults remember across decisions (correlated noise, a per-episode bias, missing
# detections, stale observations): the environment carries their state.
ATTACK_KINDS: tuple[str, ...] = ("gaussian", "uniform", "mad", "critic", "learned",
                                 "correlated", "bias", "missing", "stale")
ADAPTIVE_ATTACKS: tuple[str, ...] = ("mad", "critic", "learned")
PERSISTENT_ATTACKS: tuple[str, ...] = ("correlated", "bias", "missing", "stale")
# Evaluation attacks beyond the kinds: an adaptive kind coupled in time, each vehicle's
# perturbation moving at most COUPLED_DRIFT * K * sigma per decision (``attack_drift``).
COUPLED_ATTACKS: dict[str, str] = {"mad-coupled": "mad", "learned-coupled": "learned"}
COUPLED_DRIFT = 0.2
# ... or one that perturbs only what no teammate observes (``attack_unshared``)
UNSHARED_ATTACKS: dict[str, str] = {"mad-unshared": "mad"}
EVAL_ATTACKS: tuple[str, ...] = ATTACK_KINDS + tuple(COUPLED_ATTACKS) + tuple(UNSHARED_ATTACKS)

# Meta-actions (highway-env DiscreteMetaAction order).
ACTIONS: tuple[str, ...] = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(len(ACTIONS))
N_ACTIONS = len(ACTIONS)

# Logical lanes of the fast simulator: the two main lanes and the whole ramp (straight, sine
# section and merge lane, one lane whose centre line is a function of x).
LANE_MAIN_0, LANE_MAIN_1, LANE_RAMP = 0, 1, 2
N_LANES = 3
LANE_NAMES: tuple[str, ...] = ("first-straight", "second-straight", "ramp")

# Traffic modes: named densities, each the HDV count and the spawn slots that fit it (the AVs stay
# the paper's 4-6). "paper" is the default; "mixture" draws one of the others per episode.
@dataclasses.dataclass(frozen=True)
class TrafficMode:
    hdv_count: tuple[int, int]  # HDVs per episode, uniform in [lo, hi]
    main_spawn_slots: tuple[float, ...]  # m, x of the slots on each main lane
    ramp_spawn_slots: tuple[float, ...]  # m, x of the slots on the ramp
    about: str
    mixture_share: float  # of the episodes under "mixture"


def _slots(first: float, gap: float, n: int) -> tuple[float, ...]:
    return tuple(float(first + gap * i) for i in range(n))


PAPER_MAIN_SLOTS = _slots(10.0, 40.0, 6)  # m: MARL_CAVs' slots
PAPER_RAMP_SLOTS = _slots(5.0, 40.0, 6)  # m
TRAFFIC_MODES: dict[str, TrafficMode] = {
    "sparse": TrafficMode((1, 3), PAPER_MAIN_SLOTS, PAPER_RAMP_SLOTS,
                          "1-3 HDVs on the paper's slots", 0.1),
    "paper": TrafficMode((4, 6), PAPER_MAIN_SLOTS, PAPER_RAMP_SLOTS,
                         "the paper's 4-6 HDVs (Table 1, MARL_CAVs' slots)", 0.2),
    # 3 HDVs a lane at most beside one AV a main lane and 4 ramp AVs: 7 slots, 32 m apart
    "dense": TrafficMode((7, 9), _slots(10.0, 32.0, 7), _slots(5.0, 32.0, 7),
                         "7-9 HDVs, 7 slots a lane 32 m apart", 0.3),
    # 4 HDVs a lane: 8 slots, 28 m apart (a 1.1 s headway at the spawn speed)
    "congested": TrafficMode((10, 12), _slots(10.0, 28.0, 8), _slots(5.0, 28.0, 8),
                             "10-12 HDVs, 8 slots a lane 28 m apart", 0.4),
}
TRAFFIC_MIXTURE = "mixture"  # beyond the paper: each episode in one of TRAFFIC_MODES, by share
TRAFFIC_NAMES: tuple[str, ...] = tuple(TRAFFIC_MODES) + (TRAFFIC_MIXTURE,)
DEFAULT_TRAFFIC = "paper"


@dataclasses.dataclass(frozen=True)
class DriverType:
    """One kind of human driver: each HDV of the kind draws its parameters uniformly in these
    ranges (lo == hi: a constant)."""

    share: float  # of the HDVs
    desired_speed: tuple[float, float]  # m/s, IDM's v0 (the lane limit still clips it)
    time_wanted: tuple[float, float]  # s, IDM's desired time gap T
    politeness: tuple[float, float]  # MOBIL's politeness p


# HDV driver populations. "identical": every HDV has the Scenario's IDM / MOBIL constants and its
# spawn speed as v0 (the paper's). "mixed" (beyond the paper): cautious, normal and aggressive.
DRIVER_POPULATIONS: dict[str, dict[str, DriverType]] = {
    "identical": {},
    "mixed": {
        "cautious": DriverType(0.3, (14.0, 18.0), (1.8, 2.5), (0.3, 0.6)),
        "normal": DriverType(0.4, (18.0, 20.0), (1.2, 1.8), (0.0, 0.2)),
        "aggressive": DriverType(0.3, (20.0, 20.0), (0.6, 1.0), (0.0, 0.0)),
    },
}


def traffic_overrides(name: str) -> dict[str, Any]:
    """The Scenario fields of the traffic mode ``name`` (``--traffic NAME``), for
    ``Scenario.with_overrides``; an unknown name raises ScenarioError naming the allowed ones.
    "mixture" spans every mode: the most HDVs of any and the longest slot rows (spawn draws
    each episode's mode and uses its own slots)."""
    if name not in TRAFFIC_NAMES:
        raise ScenarioError(f"traffic={name!r} is invalid: allowed: {', '.join(TRAFFIC_NAMES)}")
    if name == TRAFFIC_MIXTURE:
        modes = TRAFFIC_MODES.values()
        mode = max(modes, key=lambda m: len(m.main_spawn_slots))
        hdv = (min(m.hdv_count[0] for m in modes), max(m.hdv_count[1] for m in modes))
    else:
        mode = TRAFFIC_MODES[name]
        hdv = mode.hdv_count
    return {"traffic": name, "hdv_count": hdv, "main_spawn_slots": mode.main_spawn_slots,
            "ramp_spawn_slots": mode.ramp_spawn_slots}


# Observation features (Section 3.2).
FEATURES: tuple[str, ...] = ("presence", "x", "y", "vx", "vy")
# the columns ``v2v_check`` appends (observation.check): a teammate observes the row's vehicle,
# this AV's estimate of it minus the teammates' mean, normalised like x, y, vx, vy, and (row 0)
# how many vehicles the teammates see where this AV should but does not, and how many decisions
# old this AV's rows are (their time stamp)
CHECK_FEATURES: tuple[str, ...] = ("checked", "dx", "dy", "dvx", "dvy", "unseen", "age")


class ScenarioError(ValueError):
    """A scenario field has a value outside what is allowed."""


def require_ints(obj: Any, names: tuple[str, ...] | list[str], minimum: int = 1) -> None:
    """Raise ScenarioError unless each named attribute of ``obj`` is an int >= ``minimum``."""
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
            raise ScenarioError(f"{name}={value!r} is invalid: must be an integer >= {minimum}")


def static(default: Any) -> Any:
    """A field that is part of the compiled program (changing it recompiles)."""
    return struct.field(pytree_node=False, default=default)


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


@struct.dataclass
class Scenario:
    """Every parameter of the merge scenario. Units in the comments; see the module docstring."""

    # --- Road geometry (highway-env merge-v0 layout, MARL_CAVs / paper lengths) -------------
    lane_width: float = static(4.0)  # m, all lanes (highway-env DEFAULT_WIDTH)
    main_lane_y: tuple[float, float] = static((0.0, 4.0))  # m, centre lines of lanes 0 and 1
    road_length: float = static(520.0)  # m, Table 1; main lanes continue past it (decision)
    ramp_y: float = static(14.5)  # m, centre of the straight part of the ramp
    ramp_straight_length: float = static(220.0)  # m, ramp straight x in [0, 220]
    sine_length: float = static(100.0)  # m, sine section x in [220, 320]
    sine_amplitude: float = static(3.25)  # m, brings the ramp down by 2 * amplitude
    merge_lane_length: float = static(100.0)  # m, Table 1: merge lane x in [320, 420]
    obstacle_length: float = static(2.0)  # m, highway-env RoadObject at the merge-lane end
    obstacle_width: float = static(2.0)  # m

    # --- Vehicles and spawning (Table 1, Fig. 4, Section 5.2.1, MARL_CAVs) -----------------
    vehicle_length: float = static(5.0)  # m
    vehicle_width: float = static(2.0)  # m
    av_count: tuple[int, int] = static((4, 6))  # AVs per episode, uniform in [lo, hi]
    hdv_count: tuple[int, int] = static((4, 6))  # HDVs per episode, uniform in [lo, hi]
    main_spawn_slots: tuple[float, ...] = static(PAPER_MAIN_SLOTS)  # m
    ramp_spawn_slots: tuple[float, ...] = static(PAPER_RAMP_SLOTS)  # m
    traffic: str = static(DEFAULT_TRAFFIC)
    # ^ the traffic mode's name (TRAFFIC_NAMES): set with the fields above by traffic_overrides;
    #   "mixture" makes spawn draw each episode's mode (its HDV count and slots)
    spawn_position_noise: float = static(1.5)  # m, x noise U[-a, a]
    spawn_speed: tuple[float, float] = static((25.0, 27.0))  # m/s, U[lo, hi]

    # --- Time ------------------------------------------------------------------------------
    simulation_frequency: int = static(15)  # Hz
    policy_frequency: int = static(5)  # Hz; simulation frames per decision = 15 / 5 = 3
    horizon: int = static(100)  # decisions per episode (20 s); reaching it is truncation

    # --- AV control (highway-env MDPVehicle / ControlledVehicle 1.12) ----------------------
    target_speeds: tuple[float, ...] = static((10.0, 15.0, 20.0, 25.0, 30.0))  # m/s
    initial_target_speed_index: int = static(3)  # index into target_speeds: 25 m/s
    tau_acc: float = static(0.6)  # s, speed controller a = (v* - v) / tau_acc
    tau_heading: float = static(0.2)  # s, heading controller gain 1 / tau_heading
    tau_lateral: float = static(0.6)  # s, lateral controller gain 1 / tau_lateral
    tau_pursuit: float = static(0.1)  # s, look-ahead of the lane heading (0.5 * tau_heading)
    max_steering: float = static(math.pi / 3)  # rad
    max_speed: float = static(40.0)  # m/s, |v| clip of the kinematic model

    # --- HDVs: IDM and MOBIL (highway-env IDMVehicle; MARL_CAVs MOBIL thresholds) ----------
    idm_acc_max: float = static(6.0)  # m/s^2, clip of the IDM command
    idm_comfort_acc: float = static(3.0)  # m/s^2, a in IDM
    idm_comfort_dec: float = static(5.0)  # m/s^2, b in IDM (highway-env COMFORT_ACC_MIN = -5)
    idm_distance_wanted: float = static(10.0)  # m, jam distance 5 m + vehicle length 5 m
    idm_time_wanted: float = static(1.5)  # s, desired time gap
    idm_delta: float = static(4.0)  # acceleration exponent
    hdv_speed_limit: float = static(20.0)  # m/s, lane speed limit clipping IDM's v0 (highway-env)
    mobil_politeness: float = static(0.0)
    mobil_min_acc_gain: float = static(0.1)  # m/s^2 (decision: MARL_CAVs; highway-env 1.12: 0.2)
    mobil_max_braking: float = static(9.0)  # m/s^2 (decision: MARL_CAVs; highway-env 1.12: 2.0)
    mobil_delay: float = static(1.0)  # s between lane-change decisions (LANE_CHANGE_DELAY)
    hdv_drivers: str = static("identical")
    # ^ DRIVER_POPULATIONS: "identical" (the constants above for every HDV) or "mixed" (beyond
    #   the paper: each HDV's v0, time gap and politeness drawn per episode from its kind)

    # --- Observation (Section 3.2, highway-env KinematicObservation) -----------------------
    obs_vehicles: int = static(8)  # N rows: ego + N-1 nearest vehicles (Fig. 3 sweeps it)
    perception_distance: float = static(150.0)  # m
    v2v_fusion: bool = static(False)
    # ^ beyond the paper: cooperative perception over a trusted V2V channel; each AV's rows are
    #   the median of what the AVs observe of those vehicles (observation.fuse)
    v2v_check: bool = static(False)
    # ^ beyond the paper: each row also says whether a connected teammate observes that vehicle
    #   and how far this AV's estimate is from the teammates' (CHECK_FEATURES,
    #   observation.check): an attack on one view shows as disagreement
    v2v_repair: bool = static(False)
    # ^ beyond the paper: an AV whose view disagrees with the team's (observation.trusted) reads
    #   the trusted teammates' estimates of the vehicles they also observe (observation.repair)
    obs_range: tuple[float, float, float, float] = static((200.0, 12.0, 80.0, 80.0))
    # ^ x m, y m, vx m/s, vy m/s: feature / range maps highway-env's ranges onto [-1, 1]
    obs_clip: float = static(5.0)  # clip of normalised features (the ego's absolute x reaches ~4)

    # --- Reward (Eqs. 1-6, MARL_CAVs weights) ---------------------------------------------
    w_collision: float = static(200.0)
    w_speed: float = static(1.0)
    w_headway: float = static(4.0)
    w_merge: float = static(4.0)
    w_lane_change: float = static(1.0)  # decision: the paper gives no value; = w_speed
    reward_speed_range: tuple[float, float] = static((10.0, 30.0))  # m/s, v_min, v_max of Eq. 3
    headway_time: float = static(1.2)  # s, t_h of Eq. 4
    headway_cap: float = static(60.0)  # m, headway distance when nobody is ahead (MARL_CAVs)

    # --- Observation attack (Eq. 13) -------------------------------------------------------
    attack_sigma: tuple[float, float, float, float] = static((10.0, 1.0, 2.0, 0.2))
    # ^ x m, y m, vx m/s, vy m/s
    attack_absent_rows: bool = static(False)  # decision: padding rows (presence 0) stay zero
    attack_kind: str = static("gaussian")  # one of ATTACK_KINDS; gaussian is Eq. 13
    attack_steps: int = static(3)  # projected-gradient steps of the adaptive attacks
    # ^ decision: 3 steps hurt about as much as 10 at a third of the gradient steps
    #   (docs/experiments.md)
    attack_drift: float = static(2.0)
    # ^ mad, critic, learned: the most a vehicle's perturbation may change from one decision
    #   to the next, in units of the box eps = K sigma, in (0, 2]. 2 (the default) reaches the
    #   whole box from anywhere (a fresh search per decision); below, the perturbation persists
    #   (temporally coupled, as in GRAD, Liang et al. 2024)
    attack_unshared: bool = static(False)
    # ^ mad, critic, learned: perturb only the rows of vehicles no connected teammate observes
    #   (the attack that a V2V cross-check or repair cannot see; the other rows stay clean)
    attack_correlation: float = static(0.9)
    # ^ correlated: AR(1) coefficient of the noise from one decision to the next, in [0, 1]
    #   (0: Eq. 13 exactly; 1: a bias drawn once per episode, the kind ``bias``)
    attack_drop: float = static(0.3)  # missing: share of decisions a detection is missing, [0, 1)
    attack_drop_run: float = static(5.0)  # missing: mean run of a missing detection, decisions >= 1
    attack_delay: int = static(3)  # stale: decisions the attacked AVs' observation lags, >= 1
    attack_k: float = 0.0  # dynamic: noise intensity K >= 0
    attack_target: int | str = ATTACK_NONE  # dynamic: index into ATTACK_TARGETS (or its name)

    # ------------------------------------------------------------------------------------
    def __post_init__(self) -> None:
        target = self.attack_target
        if isinstance(target, str):
            if target not in ATTACK_TARGETS:
                raise ScenarioError(
                    f"attack_target={target!r} is not a known attack target; "
                    f"allowed: {', '.join(ATTACK_TARGETS)}"
                )
            object.__setattr__(self, "attack_target", ATTACK_TARGETS.index(target))
        _validate(self)

    # Derived quantities (static: plain Python numbers) ------------------------------------
    @property
    def max_avs(self) -> int:
        return int(self.av_count[1])

    @property
    def max_hdvs(self) -> int:
        return int(self.hdv_count[1])

    @property
    def max_vehicles(self) -> int:
        return self.max_avs + self.max_hdvs

    @property
    def frames_per_decision(self) -> int:
        return self.simulation_frequency // self.policy_frequency

    @property
    def dt(self) -> float:
        return 1.0 / self.simulation_frequency

    @property
    def sine_start(self) -> float:
        return self.ramp_straight_length

    @property
    def merge_start(self) -> float:
        return self.ramp_straight_length + self.sine_length

    @property
    def merge_end(self) -> float:
        """x of the static obstacle closing the merge lane (420 m by default)."""
        return self.merge_start + self.merge_lane_length

    @property
    def merge_lane_y(self) -> float:
        return self.ramp_y - 2.0 * self.sine_amplitude

    @property
    def features(self) -> tuple[str, ...]:
        """The observation's columns: the paper's five (and ``CHECK_FEATURES`` with
        ``v2v_check``)."""
        return FEATURES + CHECK_FEATURES if self.v2v_check else FEATURES

    @property
    def obs_shape(self) -> tuple[int, int]:
        return (self.obs_vehicles, len(self.features))

    def with_overrides(self, **overrides: Any) -> "Scenario":
        """A copy with some fields changed; unknown field names raise ScenarioError.
        ``traffic=NAME`` brings the mode's fields (``traffic_overrides``), which the other
        overrides may change."""
        names = {f.name for f in dataclasses.fields(self)}
        for key in overrides:
            if key not in names:
                raise ScenarioError(
                    f"unknown scenario field {key!r}; known fields: {', '.join(sorted(names))}"
                )
        if "traffic" in overrides:
            overrides = {**traffic_overrides(overrides["traffic"]), **overrides}
        return self.replace(**overrides)


def _fail(field: str, value: Any, allowed: str) -> None:
    raise ScenarioError(f"{field}={value!r} is invalid: {allowed}")


def _validate(sc: Scenario) -> None:
    """Check every concrete field. Traced values (inside jit) are skipped."""

    def finite(name: str, positive: bool = False, nonneg: bool = False) -> None:
        value = getattr(sc, name)
        if not _is_number(value) or not math.isfinite(value):
            _fail(name, value, "must be a finite number")
        if positive and value <= 0:
            _fail(name, value, "must be > 0")
        if nonneg and value < 0:
            _fail(name, value, "must be >= 0")

    for name in (
        "lane_width", "road_length", "ramp_straight_length", "sine_length", "merge_lane_length",
        "obstacle_length", "obstacle_width", "vehicle_length", "vehicle_width", "tau_acc",
        "tau_heading", "tau_lateral", "max_steering", "max_speed", "idm_acc_max",
        "idm_comfort_acc", "idm_comfort_dec", "idm_time_wanted", "idm_delta", "hdv_speed_limit",
        "mobil_delay", "perception_distance", "obs_clip", "headway_time", "headway_cap",
    ):
        finite(name, positive=True)
    for name in (
        "ramp_y", "sine_amplitude", "spawn_position_noise", "tau_pursuit", "idm_distance_wanted",
        "mobil_politeness", "mobil_min_acc_gain", "mobil_max_braking",
        "w_collision", "w_speed", "w_headway", "w_merge", "w_lane_change",
    ):
        finite(name, nonneg=True)

    require_ints(sc, ("simulation_frequency", "policy_frequency", "horizon", "obs_vehicles"))
    if sc.simulation_frequency % sc.policy_frequency != 0:
        _fail(
            "policy_frequency", sc.policy_frequency,
            f"must divide simulation_frequency={sc.simulation_frequency}",
        )

    def pair(name: str, ints: bool) -> tuple[float, float]:
        value = getattr(sc, name)
        ok = isinstance(value, tuple) and len(value) == 2
        ok = ok and all((isinstance(v, int) if ints else _is_number(v)) for v in value)
        if not ok or value[0] > value[1]:
            _fail(name, value, f"must be a pair ({'integers' if ints else 'numbers'}) lo <= hi")
        return value

    av_lo, av_hi = pair("av_count", ints=True)
    hdv_lo, hdv_hi = pair("hdv_count", ints=True)
    if av_lo < 1:
        _fail("av_count", sc.av_count, "needs at least 1 AV per episode")
    if hdv_lo < 0:
        _fail("hdv_count", sc.hdv_count, "must be >= 0")
    v_lo, v_hi = pair("spawn_speed", ints=False)
    if v_lo < 0:
        _fail("spawn_speed", sc.spawn_speed, "speeds must be >= 0")
    r_lo, r_hi = pair("reward_speed_range", ints=False)
    if r_lo >= r_hi:
        _fail("reward_speed_range", sc.reward_speed_range, "needs v_min < v_max")

    for name in ("main_spawn_slots", "ramp_spawn_slots"):
        slots = getattr(sc, name)
        if not isinstance(slots, tuple) or not slots or not all(_is_number(s) for s in slots):
            _fail(name, slots, "must be a non-empty tuple of x positions in m")
        gaps = [b - a for a, b in zip(slots, slots[1:])]
        min_gap = sc.vehicle_length + 2 * sc.spawn_position_noise
        if any(g < min_gap for g in gaps):
            _fail(name, slots, f"must be increasing and at least {min_gap} m apart")
    if sc.ramp_spawn_slots[-1] + sc.spawn_position_noise > sc.merge_end - sc.vehicle_length:
        _fail("ramp_spawn_slots", sc.ramp_spawn_slots, "must lie before the merge-lane end")

    if sc.traffic not in TRAFFIC_NAMES:
        _fail("traffic", sc.traffic, f"allowed: {', '.join(TRAFFIC_NAMES)}")
    if sc.hdv_drivers not in DRIVER_POPULATIONS:
        _fail("hdv_drivers", sc.hdv_drivers, f"allowed: {', '.join(DRIVER_POPULATIONS)}")
    _check_spawn(sc.av_count, sc.hdv_count, len(sc.main_spawn_slots), len(sc.ramp_spawn_slots))
    if sc.traffic == TRAFFIC_MIXTURE:  # every mode's layout is drawn: each must fit
        for name, mode in TRAFFIC_MODES.items():
            if mode.hdv_count[1] > hdv_hi or len(mode.main_spawn_slots) > len(
                    sc.main_spawn_slots) or len(mode.ramp_spawn_slots) > len(sc.ramp_spawn_slots):
                _fail("traffic", sc.traffic, f"the {name} mode needs hdv_count up to "
                      f"{mode.hdv_count[1]} and {len(mode.main_spawn_slots)} slots a lane: set "
                      "the mixture with traffic_overrides('mixture')")
            _check_spawn(sc.av_count, mode.hdv_count, len(mode.main_spawn_slots),
                         len(mode.ramp_spawn_slots))

    if not isinstance(sc.main_lane_y, tuple) or len(sc.main_lane_y) != 2:
        _fail("main_lane_y", sc.main_lane_y, "must be a pair (y of lane 0, y of lane 1)")
    if not sc.main_lane_y[0] < sc.main_lane_y[1] < sc.merge_lane_y:
        _fail("main_lane_y", sc.main_lane_y, f"needs y0 < y1 < merge lane y={sc.merge_lane_y}")

    speeds = sc.target_speeds
    if (
        not isinstance(speeds, tuple) or len(speeds) < 2
        or not all(_is_number(s) for s in speeds)
        or any(b <= a for a, b in zip(speeds, speeds[1:]))
    ):
        _fail("target_speeds", speeds, "must be at least two increasing speeds in m/s")
    if not isinstance(sc.initial_target_speed_index, int) or not (
        0 <= sc.initial_target_speed_index < len(speeds)
    ):
        _fail("initial_target_speed_index", sc.initial_target_speed_index,
              f"must be an integer in [0, {len(speeds) - 1}]")

    for name in ("attack_absent_rows", "v2v_fusion", "v2v_check", "v2v_repair",
                 "attack_unshared"):
        if not isinstance(getattr(sc, name), bool):
            _fail(name, getattr(sc, name), "must be True or False")
    if sc.v2v_check and sc.v2v_fusion:
        _fail("v2v_check", sc.v2v_check, "must be False with v2v_fusion=True (the fused rows "
              "are the team's already; one of the two)")
    if sc.v2v_repair and sc.v2v_fusion:
        _fail("v2v_repair", sc.v2v_repair, "must be False with v2v_fusion=True (the fused rows "
              "are the team's already; one of the two)")
    for name in ("obs_range", "attack_sigma"):
        value = getattr(sc, name)
        if (
            not isinstance(value, tuple) or len(value) != 4
            or not all(_is_number(v) and math.isfinite(v) and v >= 0 for v in value)
        ):
            _fail(name, value, "must be 4 finite numbers >= 0 for (x, y, vx, vy)")
    if any(v == 0 for v in sc.obs_range):
        _fail("obs_range", sc.obs_range, "ranges must be > 0")

    if sc.attack_kind not in ATTACK_KINDS:
        _fail("attack_kind", sc.attack_kind, f"allowed: {', '.join(ATTACK_KINDS)}")
    for name in ("attack_steps", "attack_delay"):
        value = getattr(sc, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            _fail(name, value, "must be an integer >= 1")
    if not (_is_number(sc.attack_drift) and 0.0 < sc.attack_drift <= 2.0):
        _fail("attack_drift", sc.attack_drift, "must be a number in (0, 2] (units of K sigma)")
    if not (_is_number(sc.attack_correlation) and 0.0 <= sc.attack_correlation <= 1.0):
        _fail("attack_correlation", sc.attack_correlation, "must be a number in [0, 1]")
    if not (_is_number(sc.attack_drop) and 0.0 <= sc.attack_drop < 1.0):
        _fail("attack_drop", sc.attack_drop, "must be a number in [0, 1)")
    if not (_is_number(sc.attack_drop_run) and sc.attack_drop_run >= 1.0):
        _fail("attack_drop_run", sc.attack_drop_run, "must be a number of decisions >= 1")
    if _is_number(sc.attack_k) and not (math.isfinite(sc.attack_k) and sc.attack_k >= 0):
        _fail("attack_k", sc.attack_k, "noise intensity K must be a finite number >= 0")
    if isinstance(sc.attack_target, int) and not isinstance(sc.attack_target, bool):
        if not 0 <= sc.attack_target < len(ATTACK_TARGETS):
            _fail("attack_target", sc.attack_target,
                  f"allowed: {', '.join(ATTACK_TARGETS)} (or 0..{len(ATTACK_TARGETS) - 1})")


def _check_spawn(av_count, hdv_count, n_main: int, n_ramp: int) -> None:
    """Spawn rule: AV 0 on lane 0, AV 1 on lane 1, other AVs on the ramp; HDVs are spread over
    the three lanes in turn, so each lane receives at most ceil(hdv_hi / 3) of them."""
    av_hi, hdv_hi = av_count[1], hdv_count[1]
    per_lane_hdv = -(-hdv_hi // N_LANES)
    if max(av_hi - 2, 0) + per_lane_hdv > n_ramp:
        raise ScenarioError(
            f"av_count={av_count} with hdv_count={hdv_count} is invalid: "
            f"{max(av_hi - 2, 0)} ramp AVs plus up to {per_lane_hdv} ramp HDVs exceed the "
            f"{n_ramp} ramp spawn slots"
        )
    if 1 + per_lane_hdv > n_main:
        _fail(
            "hdv_count", hdv_count,
            f"up to {per_lane_hdv} HDVs per main lane plus one AV exceed the {n_main} slots",
        )


DEFAULT = Scenario()
