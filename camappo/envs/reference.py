"""The reference backend: the same scenario on highway-env's own classes.

Vehicles are highway-env ``MDPVehicle`` (AVs) and ``IDMVehicle`` (HDVs) on a highway-env ``Road``
with its lanes, its ``Obstacle`` and its collision checks; highway-env moves them. Everything
else is the project's single definition, shared with the fast backend: the spawn rule
(:func:`camappo.sim.spawn.spawn`), the observation, the reward, the attack and the action masks.

Road layout (chosen so that highway-env's lane-change rules give the scenario's):
- road ("a", "b"): lane 0 (y = 0) and lane 1 (y = 4), single straight lanes of ``MAIN_LENGTH``
  (one lane each, so leaders are never hidden by segment ends), and lane 2, the merge lane
  (y = 8, x in [320, 420]), marked forbidden so that nothing changes lane *onto* it;
- road ("j", "k"): the ramp straight, and road ("k", "a"): highway-env's ``SineLane``, both
  forbidden; following the road from the sine lane leads onto the merge lane (the closest lane
  of road ("a", "b") at its end).
- IDM/MOBIL constants and the lane speed limit are set from the Scenario; drivers of their own
  (``hdv_drivers``) get their v0, time gap and politeness on the instance.
- highway-env searches neighbours lane segment by lane segment; the ramp is three segments here,
  so :class:`RampRoad` searches the three together (by x), as the fast backend's single ramp lane
  does. That is the only highway-env method this module changes.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

from camappo.scenario import (
    ACTIONS, LANE_MAIN_0, LANE_MAIN_1, LANE_RAMP, Scenario, ScenarioError,
)

MAIN_LENGTH = 2000.0  # m: far beyond where any vehicle gets in 20 s
RAMP_SEGMENTS = (("j", "k", 0), ("k", "a", 0), ("a", "b", 2))


def _hw():
    """Import highway-env lazily: only this backend needs it."""
    try:
        from highway_env.road.lane import LineType, SineLane, StraightLane
        from highway_env.road.road import Road, RoadNetwork
        from highway_env.vehicle.behavior import IDMVehicle
        from highway_env.vehicle.controller import MDPVehicle
        from highway_env.vehicle.objects import Obstacle
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the highway-env backend needs highway-env: pip install 'highway-env>=1.10,<2'"
        ) from err
    return dict(LineType=LineType, SineLane=SineLane, StraightLane=StraightLane, Road=Road,
                RoadNetwork=RoadNetwork, IDMVehicle=IDMVehicle, MDPVehicle=MDPVehicle,
                Obstacle=Obstacle)


@functools.lru_cache(maxsize=None)
def _classes(sc: Scenario):
    """highway-env vehicle and road classes carrying the scenario's constants."""
    hw = _hw()

    class RampRoad(hw["Road"]):
        def neighbour_vehicles(self, vehicle, lane_index=None):
            lane_index = lane_index or vehicle.lane_index
            if lane_index not in RAMP_SEGMENTS:
                return super().neighbour_vehicles(vehicle, lane_index)
            # The ramp as one lane: on any of its segments (margin 1 m), ordered by x.
            lanes = [self.network.get_lane(i) for i in RAMP_SEGMENTS]
            x = vehicle.position[0]
            front = rear = None
            for v in self.vehicles + self.objects:
                if v is vehicle:
                    continue
                on = False
                for lane in lanes:
                    s_v, r_v = lane.local_coordinates(v.position)
                    if lane.on_lane(v.position, s_v, r_v, margin=1):
                        on = True
                        break
                if not on:
                    continue
                xv = v.position[0]
                if x <= xv and (front is None or xv <= front.position[0]):
                    front = v
                if xv < x and (rear is None or xv > rear.position[0]):
                    rear = v
            return front, rear

    # Constants of every controlled vehicle (highway-env ControlledVehicle / Vehicle).
    common = {
        "LENGTH": sc.vehicle_length, "WIDTH": sc.vehicle_width,
        "MAX_SPEED": sc.max_speed, "MIN_SPEED": -sc.max_speed,
        "TAU_ACC": sc.tau_acc, "TAU_HEADING": sc.tau_heading, "TAU_LATERAL": sc.tau_lateral,
        "TAU_PURSUIT": sc.tau_pursuit, "KP_A": 1 / sc.tau_acc, "KP_HEADING": 1 / sc.tau_heading,
        "KP_LATERAL": 1 / sc.tau_lateral, "MAX_STEERING_ANGLE": sc.max_steering,
    }
    # IDM and MOBIL (highway-env IDMVehicle).
    behaviour = {
        "ACC_MAX": sc.idm_acc_max, "COMFORT_ACC_MAX": sc.idm_comfort_acc,
        "COMFORT_ACC_MIN": -sc.idm_comfort_dec, "DISTANCE_WANTED": sc.idm_distance_wanted,
        "TIME_WANTED": sc.idm_time_wanted, "DELTA": sc.idm_delta,
        "POLITENESS": sc.mobil_politeness, "LANE_CHANGE_MIN_ACC_GAIN": sc.mobil_min_acc_gain,
        "LANE_CHANGE_MAX_BRAKING_IMPOSED": sc.mobil_max_braking,
        "LANE_CHANGE_DELAY": sc.mobil_delay,
    }
    HDV = type("HDV", (hw["IDMVehicle"],), common | behaviour)
    AV = type("AV", (hw["MDPVehicle"],), common)
    Obstacle = type("Obstacle", (hw["Obstacle"],),
                    {"LENGTH": sc.obstacle_length, "WIDTH": sc.obstacle_width})
    return RampRoad, HDV, AV, Obstacle


def build_road(sc: Scenario, np_random=None):
    """The highway-env road network and road (without vehicles) of the scenario."""
    hw = _hw()
    RampRoad, _, _, Obstacle = _classes(sc)
    StraightLane, SineLane, LineType = hw["StraightLane"], hw["SineLane"], hw["LineType"]
    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    limit = sc.hdv_speed_limit
    net = hw["RoadNetwork"]()
    y0, y1 = sc.main_lane_y
    w = sc.lane_width
    net.add_lane("a", "b", StraightLane([0, y0], [MAIN_LENGTH, y0], width=w, line_types=[c, s],
                                        speed_limit=limit))
    net.add_lane("a", "b", StraightLane([0, y1], [MAIN_LENGTH, y1], width=w, line_types=[n, c],
                                        speed_limit=limit))
    merge = StraightLane([sc.merge_start, sc.merge_lane_y], [sc.merge_end, sc.merge_lane_y],
                         width=w, line_types=[s, c], forbidden=True, speed_limit=limit)
    net.add_lane("a", "b", merge)
    ramp = StraightLane([0, sc.ramp_y], [sc.sine_start, sc.ramp_y], width=w, line_types=[c, c],
                        forbidden=True, speed_limit=limit)
    net.add_lane("j", "k", ramp)
    mid = sc.ramp_y - sc.sine_amplitude
    sine = SineLane([sc.sine_start, mid], [sc.merge_start, mid], sc.sine_amplitude,
                    2 * math.pi / (2 * sc.sine_length), math.pi / 2, width=w, line_types=[c, c],
                    forbidden=True, speed_limit=limit)
    net.add_lane("k", "a", sine)
    road = RampRoad(network=net, np_random=np_random or np.random.RandomState(0))
    road.objects.append(Obstacle(road, merge.position(sc.merge_lane_length, 0)))
    return road


def logical_lane(lane_index) -> int:
    """The fast backend's lane id of a highway-env lane index."""
    if lane_index == ("a", "b", 0):
        return LANE_MAIN_0
    if lane_index == ("a", "b", 1):
        return LANE_MAIN_1
    return LANE_RAMP


def _lane_index_at(sc: Scenario, lane: int, x: float):
    if lane == LANE_MAIN_0:
        return ("a", "b", 0)
    if lane == LANE_MAIN_1:
        return ("a", "b", 1)
    if x < sc.sine_start:
        return RAMP_SEGMENTS[0]
    if x < sc.merge_start:
        return RAMP_SEGMENTS[1]
    return RAMP_SEGMENTS[2]


class ReferenceSim:
    """The scenario on highway-env, stepped decision by decision (not vectorised).

    ``reset(initial)`` places vehicles from an initial-condition dict (``x, y, heading, speed,
    lane, present`` arrays over the vehicle slots, AV slots first, as from
    :func:`camappo.envs.common.initial_conditions`); ``step(actions)`` applies the AVs'
    meta-actions and simulates ``frames_per_decision`` highway-env frames.
    """

    def __init__(self, params: Scenario) -> None:
        self.params = params
        self.road = None
        self.slots: list[Any] = []

    # -- state --------------------------------------------------------------------------
    def reset(self, initial: dict[str, np.ndarray]) -> None:
        from camappo.envs.merge import DRIVER_FIELDS

        sc = self.params
        _, HDV, AV, _ = _classes(sc)
        self.road = build_road(sc)
        n_av = sc.max_avs
        self.slots = [None] * sc.max_vehicles
        present = np.asarray(initial["present"], bool)
        order = list(range(sc.max_vehicles))  # AVs first, as highway-env checks pairs in order
        for i in order:
            if not present[i]:
                continue
            x, y = float(initial["x"][i]), float(initial["y"][i])
            lane = int(initial["lane"][i])
            speed, heading = float(initial["speed"][i]), float(initial["heading"][i])
            lane_index = _lane_index_at(sc, lane, x)
            if i < n_av:
                v = AV(self.road, [x, y], heading=heading, speed=speed,
                       target_lane_index=lane_index,
                       target_speed=sc.target_speeds[sc.initial_target_speed_index],
                       target_speeds=np.asarray(sc.target_speeds))
            elif sc.hdv_drivers == "identical" or not all(k in initial for k in DRIVER_FIELDS):
                v = HDV(self.road, [x, y], heading=heading, speed=speed,
                        target_lane_index=lane_index)
            else:  # drivers of their own: highway-env reads these constants from the instance
                v = HDV(self.road, [x, y], heading=heading, speed=speed,
                        target_lane_index=lane_index,
                        target_speed=float(initial["desired_speed"][i]))
                v.TIME_WANTED = float(initial["time_wanted"][i])
                v.POLITENESS = float(initial["politeness"][i])
            self.road.vehicles.append(v)
            self.slots[i] = v
        self.t = 0

    def arrays(self) -> dict[str, np.ndarray]:
        """Per-slot arrays of the current state (absent slots far away, as the fast backend)."""
        from camappo.sim.spawn import FAR_AWAY

        n = self.params.max_vehicles
        out = {
            "x": FAR_AWAY - 100.0 * np.arange(n, dtype=np.float32),
            "y": np.zeros(n, np.float32), "heading": np.zeros(n, np.float32),
            "speed": np.zeros(n, np.float32), "lane": np.zeros(n, np.int32),
            "target_lane": np.zeros(n, np.int32), "crashed": np.zeros(n, bool),
            "present": np.zeros(n, bool),
        }
        for i, v in enumerate(self.slots):
            if v is None:
                continue
            out["x"][i], out["y"][i] = v.position
            out["heading"][i], out["speed"][i] = v.heading, v.speed
            out["lane"][i] = logical_lane(v.lane_index)
            out["target_lane"][i] = logical_lane(v.target_lane_index)
            out["crashed"][i], out["present"][i] = v.crashed, True
        return out

    def speed_index(self) -> np.ndarray:
        sc = self.params
        idx = np.full(sc.max_avs, sc.initial_target_speed_index, np.int32)
        for i, v in enumerate(self.slots[: sc.max_avs]):
            if v is not None:
                idx[i] = v.speed_index
        return idx

    # -- dynamics -----------------------------------------------------------------------
    def step(self, actions) -> np.ndarray:
        """Apply meta-actions (ints, one per AV slot) and simulate one decision.

        Returns the per-AV flag "started a lane change" (its target lane moved)."""
        sc = self.params
        started = np.zeros(sc.max_avs, bool)
        for i, v in enumerate(self.slots[: sc.max_avs]):
            if v is None:
                continue
            before = v.target_lane_index
            v.act(ACTIONS[int(actions[i])])
            started[i] = v.target_lane_index != before
        for _ in range(sc.frames_per_decision):
            self.road.act()
            self.road.step(sc.dt)
        self.t += 1
        return started


def check_backend(name: str) -> str:
    if name not in ("jax", "highway-env"):
        raise ScenarioError(f"backend={name!r} is invalid: allowed jax, highway-env")
    return name
