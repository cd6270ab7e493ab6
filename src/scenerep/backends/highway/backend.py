"""highway-env backend: the paper's scenarios on highway-env's roads, vehicles and IDM/MOBIL.

A thin adapter: it builds the road (`roads.py`), runs stochastic traffic (`traffic.py`),
drives the ego with the hybrid action, and reports poses in the right-handed world frame
(highway-env's y axis points south; here it is flipped so y points north and headings
turn counter-clockwise).
"""

from __future__ import annotations

import os

import numpy as np
from highway_env.vehicle.controller import ControlledVehicle

from scenerep.backends.base import SimError
from scenerep.backends.highway import arrival_model, junction_model, roads
from scenerep.backends.highway.traffic import DriverParams, JunctionRoad, TrafficVehicle, _update_lane
from scenerep.scenarios.catalog import SIM_DT, ScenarioSpec
from scenerep.scene.lane_graph import Lane, LaneGraph, wrap_to_pi
from scenerep.scene.world import Mission, VehicleStates

FLIP = np.array([1.0, -1.0])
VEHICLE_ID_ATTR = "scenerep_id"  # attribute holding a vehicle's stable id (ego 0, traffic from 1)


def lane_key(index: tuple[str, str, int]) -> str:
    """Lane-graph id of a highway-env lane index."""
    return f"{index[0]}>{index[1]}:{index[2]}"


def build_lane_graph(network, spacing: float = 1.0) -> LaneGraph:
    """Right-handed lane graph of a highway-env road network.

    Successors are found geometrically (a lane's end meets the other's start), left and
    right neighbours are the lanes of the same road on either side, judged in the flipped
    frame, so the graph means the same thing as any other backend's.
    """
    indices = [(a, b, i) for a, tos in network.graph.items() for b, ls in tos.items() for i in range(len(ls))]
    geo = {}
    for idx in indices:
        lane = network.get_lane(idx)
        pts = roads.lane_polyline(lane, spacing) * FLIP
        d = np.diff(pts, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        geo[idx] = (pts, wrap_to_pi(np.concatenate([h, h[-1:]])))
    lanes = {}
    for idx in indices:
        pts, h = geo[idx]
        end = pts[-1]
        succ = tuple(
            lane_key(o) for o in indices
            if o[0] == idx[1] and np.linalg.norm(geo[o][0][0] - end) < 1.0
        )
        left = right = None
        for j in range(len(network.graph[idx[0]][idx[1]])):
            if j == idx[2]:
                continue
            other = (idx[0], idx[1], j)
            mid = len(pts) // 2
            rel = geo[other][0][min(mid, len(geo[other][0]) - 1)] - pts[mid]
            lat = -np.sin(h[mid]) * rel[0] + np.cos(h[mid]) * rel[1]
            if abs(abs(lat) - roads.W) < 0.5:
                if lat > 0:
                    left = lane_key(other)
                else:
                    right = lane_key(other)
        lanes[lane_key(idx)] = Lane(lane_key(idx), pts, h, succ, left, right, width=roads.W)
    return LaneGraph(lanes, spacing=spacing)


class EgoVehicle(ControlledVehicle):
    """The ego: a lane-following controller with target speed and a held lane change.

    While +1 (left) or -1 (right) is held, the target is the lane beside the one the ego is
    in now; once it is in that lane, that lane is its lane. With 0 it steers back to the
    lane it is in. A change towards a lane that does not exist is ignored.
    """

    MAX_SPEED = 15.0
    ACC_RANGE = (-6.0, 3.0)

    def __init__(self, road, position, heading=0.0, speed=0.0, **kwargs):
        super().__init__(road, position, heading, speed, **kwargs)
        self.lane_change = 0
        self.side_lanes: dict[tuple, tuple[tuple | None, tuple | None]] = {}
        self.successors: dict[tuple, list[tuple]] = {}
        self.destination_node = ""

    def on_state_update(self) -> None:
        if self.road:
            _update_lane(self)

    def follow_road(self) -> None:
        """At the end of its lane, drive on into a lane that really continues it: the one on
        the route if there is one, else the first successor (a wrong exit, which the outcome
        module then judges), re-planning the route from there."""
        net = self.road.network
        lane = net.get_lane(self.target_lane_index)
        if not lane.after_end(self.position):
            return
        succ = self.successors.get(self.target_lane_index, [])
        if not succ:
            return
        on_route = [s for s in succ if self.route and len(self.route) > 1 and s[:2] == self.route[1][:2]]
        nxt = on_route[0] if on_route else succ[0]
        self.target_lane_index = nxt
        if on_route:
            self.route.pop(0)
        else:
            self.lane_index = nxt
            self.plan_route_to(self.destination_node)

    def act(self, action=None) -> None:
        self.follow_road()
        base = self.target_lane_index
        if self.lane_index[:2] == base[:2]:
            base = self.lane_index  # the lane it is in now, on the road it follows
        target = base
        if self.lane_change != 0:
            left, right = self.side_lanes.get(base, (None, None))
            side = left if self.lane_change > 0 else right
            if side is not None:
                target = side
        self.target_lane_index = target
        acc = float(np.clip(self.speed_control(self.target_speed), *self.ACC_RANGE))
        steer = float(np.clip(self.steering_control(self.target_lane_index),
                              -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))
        super(ControlledVehicle, self).act({"steering": steer, "acceleration": acc})


class HighwayBackend:
    """`SimBackend` over highway-env for one scenario and split."""

    name = "highway"
    dt = SIM_DT

    def __init__(self, scenario: ScenarioSpec, split: str, flow_scale: float = 1.0, junctions: str = "route",
                 arrivals: str | None = None):
        self.junctions = junction_model(junctions)  # checked here, before the first reset
        self.arrivals = scenario.arrivals if arrivals is None else arrivals  # None: the scenario's own
        model, signal = arrival_model(self.arrivals)
        if model == "platoons":
            self.signal: tuple[float, float] | None = signal or (scenario.platoons.cycle_s,
                                                                 scenario.platoons.green_fraction)
        else:
            self.signal = None
        self._green_share = self.signal[1] if self.signal else 1.0  # arrival rates scale by 1 / this
        self.scenario = scenario
        self.split = split
        self.drivers = scenario.splits[split].drivers
        self.flow_scale = flow_scale
        self.layout = roads.build(scenario.name, scenario.flow_rate * flow_scale)
        self.lane_graph = build_lane_graph(self.layout.network)
        self.mission = Mission(
            start_lanes=(lane_key(self.layout.ego_start),),
            target_lanes=tuple(lane_key(t) for t in self.layout.target),
            target_s=self.layout.target_s,
        )
        self._side, self._succ = self._lane_links()
        self.road: JunctionRoad | None = None
        self.ego: EgoVehicle | None = None
        self._surface = None
        self._next_id = 0

    # ----------------------------------------------------------------- set-up
    def _lane_links(self) -> tuple[dict, dict]:
        """highway-env lane index -> (left, right) lane indices, and -> successor lane
        indices, read from the lane graph."""
        side, succ = {}, {}
        net = self.layout.network
        back = {lane_key((a, b, j)): (a, b, j) for a, t in net.graph.items() for b, ls in t.items() for j in range(len(ls))}
        for key, lane in self.lane_graph.lanes.items():
            side[back[key]] = (back.get(lane.left), back.get(lane.right))
            succ[back[key]] = [back[k] for k in lane.successors]
        return side, succ

    def reset(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.rng = rng
        self.road = JunctionRoad(self.layout.network, np.random.RandomState(seed % (2**32)), rng,
                                 self.layout.junction_roads, self.junctions)
        self.driver_types = DriverParams.sample_types(self.drivers, rng)
        # Arrivals are drawn on a clock that runs only while the upstream signal is green
        # (always, for Poisson arrivals), at the flow's rate scaled up to its green share.
        self._arrival = [rng.exponential(3600.0 * self._green_share / f.rate) if f.rate > 0 else np.inf
                         for f in self.layout.flows]
        self._green_time = 0.0
        self._phase = rng.uniform(0.0, self.signal[0]) if self.signal else 0.0
        self._next_id = 1
        self.time = 0.0
        # Traffic builds up before the ego enters.
        warmup_steps = int(round(self.scenario.warmup_s / self.dt))
        for _ in range(warmup_steps):
            self._spawn_and_step()
        for lane, s, speed in self.layout.static_vehicles:
            self._add_slow_vehicle(lane, s + rng.uniform(-5, 5), speed * rng.uniform(0.8, 1.2))
        self._place_ego(rng)

    def _place_ego(self, rng) -> None:
        lane_idx = self.layout.ego_start
        lane = self.layout.network.get_lane(lane_idx)
        lo, hi = self.layout.ego_start_s
        # A random position along the start route, clear of the traffic already there.
        for _ in range(20):
            s = rng.uniform(lo, hi)
            pos = lane.position(s, 0.0)
            if all(np.linalg.norm(v.position - pos) > 8.0 for v in self.road.vehicles):
                break
        else:
            pos = lane.position(s, 0.0)
            self.road.vehicles = [v for v in self.road.vehicles if np.linalg.norm(v.position - pos) > 8.0]
        speed = rng.uniform(3.0, 6.0)
        # Traffic close behind on the start lane that could not stop for a slower ego
        # (closing speed, 3 m/s^2, 8 m margin) is taken out: a crash at the first step is no test.
        s_ego = lane.local_coordinates(pos)[0]
        keep = []
        for v in self.road.vehicles:
            s_v, lat_v = lane.local_coordinates(v.position)
            behind = abs(lat_v) < roads.W and -40.0 < s_v - s_ego < 0.0
            if behind and s_ego - s_v < 8.0 + max(v.speed - speed, 0.0) ** 2 / 6.0 + v.speed:
                continue
            keep.append(v)
        self.road.vehicles = keep
        ego = EgoVehicle(self.road, pos, lane.heading_at(s), speed, target_lane_index=lane_idx, target_speed=speed)
        ego.side_lanes, ego.successors = self._side, self._succ
        ego.lane_index, ego.lane = lane_idx, lane
        ego.destination_node = self.layout.ego_destination
        ego.plan_route_to(self.layout.ego_destination)
        self.road.vehicles.insert(0, ego)
        self.road.ego = ego
        setattr(ego, VEHICLE_ID_ATTR, 0)
        self.ego = ego

    def _add_slow_vehicle(self, lane_idx, s, speed) -> None:
        lane = self.layout.network.get_lane(lane_idx)
        v = TrafficVehicle(self.road, lane.position(s, 0.0), lane.heading_at(s), speed,
                           target_lane_index=lane_idx, target_speed=speed, enable_lane_change=False)
        v.lane_index, v.lane = lane_idx, lane
        v.cruise_speed = speed
        self.road.vehicles.append(v)

    def signal_green(self) -> bool:
        """Whether the upstream signals release traffic now (always, for Poisson arrivals)."""
        if self.signal is None:
            return True
        cycle, green = self.signal
        return (self.time + self._phase) % cycle < green * cycle

    def _spawn(self) -> None:
        if not self.signal_green():
            return
        for k, flow in enumerate(self.layout.flows):
            if self._green_time < self._arrival[k]:
                continue
            lane = self.layout.network.get_lane(flow.lane)
            pos = lane.position(0.0, 0.0)
            if any(np.linalg.norm(v.position - pos) < 10.0 for v in self.road.vehicles):
                continue  # entrance blocked: try again next step (the flow backs up)
            # Nearest vehicle ahead on the entrance lane: enter no faster than allows stopping
            # behind it at 4 m/s^2 (SUMO's departSpeed="max").
            gap = np.inf
            for v in self.road.vehicles:
                s_v, lat_v = lane.local_coordinates(v.position)
                if abs(lat_v) < roads.W / 2 and 0.0 <= s_v < gap:
                    gap = s_v
            v_safe = float(np.sqrt(2.0 * 4.0 * max(gap - 8.0, 0.0)))
            self._arrival[k] = self._green_time + self.rng.exponential(3600.0 * self._green_share / flow.rate)
            t = self.driver_types[int(self.rng.integers(len(self.driver_types)))]
            params = DriverParams.sample(t, self.drivers, self.rng)
            speed = min(params.speed_factor * lane.speed_limit, v_safe)
            v = TrafficVehicle(self.road, pos, lane.heading_at(0.0), speed, target_lane_index=flow.lane)
            v.lane_index, v.lane = flow.lane, lane
            v.route = [flow.lane] + [(flow.route[i], flow.route[i + 1], None) for i in range(1, len(flow.route) - 1)]
            v.configure(params, np.random.default_rng(self.rng.integers(2**63)))
            self.road.vehicles.append(v)
        self._green_time += self.dt  # after the arrivals: with Poisson arrivals it equals self.time

    def _despawn(self) -> None:
        keep = []
        net = self.layout.network
        for v in self.road.vehicles:
            if v is self.ego:
                keep.append(v)
                continue
            lane_idx = v.lane_index
            at_end = not net.graph.get(lane_idx[1]) and v.lane.local_coordinates(v.position)[0] > v.lane.length - 1.0
            if not at_end:
                keep.append(v)
        self.road.vehicles = self._clear_gridlock(keep)

    GRIDLOCK_S = 5.0  # s stopped while overlapping another traffic car
    OVERLAP_M = 3.0  # m between centres: the two cars overlap

    def _clear_gridlock(self, vehicles: list) -> list:
        """Traffic cars do not crash into each other here (see `traffic`), so two can end up
        overlapping and blocking each other for good; a car stopped for `GRIDLOCK_S` while
        overlapping another traffic car is taken out, as SUMO removes (teleports) colliding
        vehicles. The ego is never removed."""
        stuck = [v for v in vehicles if v is not self.ego and getattr(v, "wait_time", 0.0) >= self.GRIDLOCK_S]
        if not stuck:
            return vehicles
        others = [v for v in vehicles if v is not self.ego]
        pos_N2 = np.array([v.position for v in others])
        gone = set()
        for v in stuck:
            d_N = np.hypot(*(pos_N2 - v.position).T)
            if any(d < self.OVERLAP_M and o is not v and o not in gone for d, o in zip(d_N.tolist(), others)):
                gone.add(v)
        return [v for v in vehicles if v not in gone]

    def _spawn_and_step(self) -> None:
        self._spawn()
        self.road.act()
        self.road.step(self.dt)
        self._despawn()
        self.time += self.dt

    # ------------------------------------------------------------- interface
    def act(self, target_speed: float, lane_change: int) -> None:
        self.ego.target_speed = float(target_speed)
        self.ego.lane_change = int(lane_change)

    def step(self) -> None:
        try:
            self._spawn_and_step()
        except (ValueError, FloatingPointError, KeyError, IndexError) as exc:  # pragma: no cover
            raise SimError(f"highway-env failed: {exc!r}") from exc

    def vehicles(self) -> VehicleStates:
        vs = self.road.vehicles
        ids = []
        for v in vs:
            # The id lives on the vehicle object: a Python id() of a car that left may be
            # reused by a car spawned in the same step, which would inherit its history.
            vid = getattr(v, VEHICLE_ID_ATTR, None)
            if vid is None:
                vid = self._next_id
                self._next_id += 1
                setattr(v, VEHICLE_ID_ATTR, vid)
            ids.append(vid)
        # One pass over the vehicles, then whole-array maths: highway-env's per-vehicle
        # `velocity` property (speed * (cos, sin) of the heading) costs more than the rest.
        rows_N6 = np.array([(*v.position.tolist(), v.speed, v.heading, v.LENGTH, v.WIDTH) for v in vs],
                           dtype=np.float64).reshape(-1, 6)
        speed_N, heading_N = rows_N6[:, 2], rows_N6[:, 3]
        pos = rows_N6[:, :2] * FLIP
        vel = np.stack([speed_N * np.cos(heading_N), speed_N * np.sin(heading_N)], axis=1) * FLIP
        heading = wrap_to_pi(-heading_N)
        return VehicleStates(
            ids=np.array(ids, dtype=np.int64),
            position_N2=pos,
            velocity_N2=vel,
            heading_N=heading,
            length_N=rows_N6[:, 4].copy(),
            width_N=rows_N6[:, 5].copy(),
        )

    def ego_lane(self) -> tuple[str, float] | None:
        """The lane the ego's controller follows if the ego is within it, else the closest
        lane highway-env matched it to (so a fork is resolved by where the ego drives)."""
        net = self.layout.network
        for idx in (self.ego.target_lane_index, self.ego.lane_index):
            lane = net.get_lane(idx)
            s, lat = lane.local_coordinates(self.ego.position)
            if abs(lat) <= lane.width_at(s) / 2 and -1.0 <= s <= lane.length + 1.0:
                return lane_key(idx), float(s)
        return None

    def ego_collided(self) -> bool:
        return bool(self.ego.crashed)

    def ego_off_road(self) -> bool:
        lane = self.layout.network.get_lane(self.ego.lane_index)
        return not lane.on_lane(self.ego.position, margin=0.5)

    def render(self) -> np.ndarray:
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        import pygame
        from highway_env.road.graphics import RoadGraphics, WorldSurface

        size = (600, 600)
        if self._surface is None:
            pygame.display.init()
            pygame.font.init()
            self._surface = WorldSurface(size, 0, pygame.Surface(size))
            self._surface.scaling = 5.0
            self._surface.centering_position = [0.5, 0.5]
        surf = self._surface
        surf.move_display_window_to(self.ego.position)
        RoadGraphics.display(self.road, surf)
        RoadGraphics.display_traffic(self.road, surf, offscreen=True)
        return np.moveaxis(pygame.surfarray.array3d(surf), 0, 1).copy()

    def close(self) -> None:
        self.road = None
        self.ego = None
        self._surface = None
