"""Stochastic traffic for the highway-env backend: paper Table I mapped onto IDM/MOBIL.

SUMO's driver parameters (what the authors' scenarios randomise) and what each becomes
here (`DriverParams.sample`):

| SUMO / paper Table I                       | here                                                  |
|--------------------------------------------|-------------------------------------------------------|
| speedFactor ~ N(U(0.6, 1.0), 0.1)          | IDM desired speed = factor * lane speed limit          |
| minGap ~ N(U(2, 4), 0.1) m                 | IDM jam distance s0                                   |
| sigma (imperfection) ~ N(U[0.3,0.7], 0.1)  | dawdling: each step, acceleration -= sigma * a_max * U(0,1); |
|                                            | and a perception lag: time headway T = 1 + sigma s     |
| lcImpatience ~ U[0, 1]                     | MOBIL threshold and accepted braking: a vehicle that   |
|                                            | waits grows impatient and accepts tighter gaps         |
| lcCooperative ~ U[0, 1]                    | MOBIL politeness p; and making room: with probability  |
|                                            | 1 - cooperativeness (drawn once per driver) a driver   |
|                                            | does not brake for the ego cutting into its lane until |
|                                            | the ego is (nearly) centred in it                      |
| lcImpatience and lcCooperative together    | cut-ins: with probability (1 - cooperativeness) *      |
|                                            | lcImpatience (once per driver) a route-needed lane     |
|                                            | change ahead of the ego ignores the braking it imposes |
|                                            | on the ego (never into a car alongside it)             |
| jmIgnoreFoeProb ~ U[0, 1]                  | at a junction conflict, the vehicle that should yield  |
|                                            | (the minor-road one; the priority-road one if the other |
|                                            | is already moving through the junction) ignores that   |
|                                            | foe with this probability (drawn once per pair), the   |
|                                            | ego included: traffic that does not yield              |
| jmImpatience (impatience) ~ U[0, 1]        | shorter conflict look-ahead: 3 s * (1 - 0.6 impatience) |

Four driver types per episode, a quarter of the traffic each, each type's means drawn
afresh, then each vehicle's values drawn around its type's (the authors' SUMO set-up).
As in SUMO's default (no junction collision checks between traffic), traffic vehicles do
not crash into each other: only collisions that involve the ego are detected. Two
safeguards keep highway-env artefacts from hitting the ego: no traffic car steers into a
lane where the ego is alongside it, and a car part-way across into the next lane also
follows the ego ahead in that lane. Two roads that join side by side (the double merge's
entrances, each feeding its own lane) are no conflict between traffic cars.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import CircularLane, StraightLane
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.objects import Landmark

from scenerep.backends.highway import junction_model
from scenerep.scenarios.catalog import DriverDistribution


@dataclass
class DriverParams:
    """One traffic driver's behaviour parameters (see the module table)."""

    speed_factor: float
    min_gap: float
    imperfection: float
    lc_impatience: float
    cooperativeness: float
    ignore_foe_prob: float
    junction_impatience: float

    @staticmethod
    def sample_types(dist: DriverDistribution, rng: np.random.Generator, n_types: int = 4):
        """Draw the means of `n_types` driver types (one traffic variant)."""
        return [
            dict(
                speed_factor=rng.uniform(*dist.speed_factor),
                min_gap=rng.uniform(*dist.min_gap),
                imperfection=rng.uniform(*dist.imperfection),
                lc_impatience=rng.uniform(*dist.lc_impatience),
                cooperativeness=rng.uniform(*dist.cooperativeness),
                ignore_foe_prob=rng.uniform(*dist.ignore_foe_prob),
                junction_impatience=rng.uniform(*dist.junction_impatience),
            )
            for _ in range(n_types)
        ]

    @staticmethod
    def sample(type_means: dict, dist: DriverDistribution, rng: np.random.Generator) -> "DriverParams":
        """Draw one vehicle's parameters around its type's means (sigma 0.1, as in SUMO)."""
        s = dist.sigma
        return DriverParams(
            speed_factor=float(np.clip(rng.normal(type_means["speed_factor"], s), 0.3, 1.3)),
            min_gap=float(np.clip(rng.normal(type_means["min_gap"], s), 0.5, 6.0)),
            imperfection=float(np.clip(rng.normal(type_means["imperfection"], s), 0.0, 1.0)),
            lc_impatience=type_means["lc_impatience"],
            cooperativeness=type_means["cooperativeness"],
            ignore_foe_prob=type_means["ignore_foe_prob"],
            junction_impatience=type_means["junction_impatience"],
        )


def _candidate_lanes(vehicle: ControlledVehicle) -> list:
    """Lanes a vehicle can be on after one step: its lanes now, their side lanes and
    successors. Looking only at these (instead of the whole network) keeps
    `on_state_update` cheap, and it cannot snap onto a crossing lane in a junction."""
    net = vehicle.road.network
    out = []
    for idx in {vehicle.lane_index, vehicle.target_lane_index}:
        if idx is None:
            continue
        out.append(idx)
        _from, _to, _ = idx
        out.extend((_from, _to, i) for i in range(len(net.graph[_from][_to])))
        for nxt, lanes in net.graph.get(_to, {}).items():
            out.extend((_to, nxt, i) for i in range(len(lanes)))
    return list(dict.fromkeys(out))


def _update_lane(vehicle: ControlledVehicle) -> None:
    """Closest lane among the candidate lanes, weighting heading as highway-env does."""
    net = vehicle.road.network
    best, best_d = None, np.inf
    for idx in _candidate_lanes(vehicle):
        d = net.get_lane(idx).distance_with_heading(vehicle.position, vehicle.heading, 0.2)
        if d < best_d:
            best, best_d = idx, d
    vehicle.lane_index = best
    vehicle.lane = net.get_lane(best)


class TrafficVehicle(IDMVehicle):
    """IDM/MOBIL driver with the stochastic parameters of `DriverParams`.

    Adds two things to highway-env's IDMVehicle: imperfection (random dawdling), and a
    strategic lane change: a vehicle whose route needs another lane of this road to reach
    its next road changes towards it, accepting tighter gaps the closer it gets to the end
    of the road (weaving in the double merge, lining up for a roundabout exit).
    """

    def __init__(self, road: Road, position, heading=0.0, speed=0.0, **kwargs):
        self.params: DriverParams | None = None
        super().__init__(road, position, heading, speed, **kwargs)
        self.rng: np.random.Generator = np.random.default_rng(0)
        self.is_yielding = False
        self.wait_time = 0.0

    def configure(self, params: DriverParams, rng: np.random.Generator) -> "TrafficVehicle":
        """Apply one driver's parameters to the IDM/MOBIL constants of this vehicle."""
        self.params = params
        self.rng = rng
        self.DISTANCE_WANTED = params.min_gap + self.LENGTH
        self.TIME_WANTED = 1.0 + params.imperfection
        self.POLITENESS = params.cooperativeness
        self.LANE_CHANGE_MIN_ACC_GAIN = 0.2 * (1.0 - params.lc_impatience)
        self.LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0 + 2.0 * params.lc_impatience
        self.cruise_speed = params.speed_factor * self.lane.speed_limit
        self.target_speed = self.cruise_speed
        return self

    def on_state_update(self) -> None:
        if self.road:
            _update_lane(self)

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        # An uncooperative driver does not make room for the ego cutting into its lane: it
        # ignores it as a leader until the ego is (nearly) centred in the lane.
        if ego_vehicle is self and front_vehicle is not None and front_vehicle is getattr(self.road, "ego", None):
            if self._ignores_cut_in() and not self._ego_centred_ahead(front_vehicle):
                front_vehicle = None
        return super().acceleration(ego_vehicle, front_vehicle, rear_vehicle)

    def _ego_centred_ahead(self, ego) -> bool:
        """Whether the ego is (nearly) centred in this car's lane or in the lane it is
        changing into: a car moving over behind the ego follows it, cooperative or not."""
        lanes = {self.lane_index, self.target_lane_index} - {None}
        net = self.road.network
        return any(abs(net.get_lane(idx).local_coordinates(ego.position)[1]) <= 0.8 for idx in lanes)

    def _ignores_cut_in(self) -> bool:
        """Drawn once per driver, with probability 1 - cooperativeness."""
        if self.params is None:
            return False
        if not hasattr(self, "_cut_in_draw"):
            self._cut_in_draw = bool(self.rng.random() < 1.0 - self.params.cooperativeness)
        return self._cut_in_draw

    def act(self, action=None) -> None:
        if not self.is_yielding:
            self.target_speed = self.cruise_speed
        super().act()
        self._watch_ego_while_changing()
        if self.params is not None and self.action:
            dawdle = self.params.imperfection * self.COMFORT_ACC_MAX * self.rng.random()
            self.action["acceleration"] = float(
                np.clip(self.action["acceleration"] - dawdle, -self.ACC_MAX, self.ACC_MAX)
            )
        if self.is_yielding:
            self.action["acceleration"] = min(self.action["acceleration"], -self.ACC_MAX * 0.5)
        # Brake to a stop, never into reverse (dawdling and yielding only slow a car down).
        self.action["acceleration"] = max(self.action["acceleration"], -max(self.speed, 0.0) / 0.1)

    def _watch_ego_while_changing(self) -> None:
        """A car part-way across into the next lane also follows the ego ahead in that lane
        (highway-env's lane change can hover between lanes and would drive into it)."""
        ego = getattr(self.road, "ego", None)
        if ego is None or ego is self or not self.action:
            return
        lat_self = self.lane.local_coordinates(self.position)[1]
        if abs(lat_self) < 0.5:
            return
        d = self.lane_distance_to(ego)
        lat_ego = self.lane.local_coordinates(ego.position)[1]
        if 0.0 < d < 60.0 and abs(lat_ego - lat_self) < self.WIDTH + 0.6:
            acc = IDMVehicle.acceleration(self, self, ego)
            self.action["acceleration"] = min(self.action["acceleration"], acc)

    def step(self, dt: float) -> None:
        self.wait_time = self.wait_time + dt if self.speed < 0.5 else 0.0
        super().step(dt)

    def change_lane_policy(self) -> None:
        before = self.target_lane_index
        if not (self.lane_index == self.target_lane_index and self._strategic_change()):
            super().change_lane_policy()
        if self.target_lane_index != before and self._ego_alongside(self.target_lane_index):
            self.target_lane_index = before  # nobody steers into a car beside it

    def _ego_alongside(self, lane_index) -> bool:
        ego = getattr(self.road, "ego", None)
        if ego is None or ego is self or lane_index is None:
            return False
        lane = self.road.network.get_lane(lane_index)
        s_e, lat_e = lane.local_coordinates(ego.position)
        s_s, _ = lane.local_coordinates(self.position)
        return abs(lat_e) < lane.width_at(s_e) and abs(s_e - s_s) < self.LENGTH + 1.5

    def _strategic_change(self) -> bool:
        """Change towards the lane this road's end connects to the route's next road."""
        if not self.route or len(self.route) < 2 or self.lane_index is None:
            return False
        _from, _to, _id = self.lane_index
        nxt = next((r for r in self.route if r[0] == _to), None)
        if nxt is None:
            return False
        net = self.road.network
        lanes_here = net.graph[_from][_to]
        good = [i for i in range(len(lanes_here)) if _connects(net, (_from, _to, i), nxt[:2])]
        if not good or _id in good:
            return False
        want = min(good, key=lambda i: abs(i - _id))
        step_id = _id + int(np.sign(want - _id))
        lane = net.get_lane(self.lane_index)
        remaining = lane.length - lane.local_coordinates(self.position)[0]
        urgency = float(np.clip(1.0 - remaining / 60.0, 0.0, 1.0))
        target = (_from, _to, step_id)
        new_pre, new_fol = self.road.neighbour_vehicles(self, target)
        braking_ok = self.LANE_CHANGE_MAX_BRAKING_IMPOSED * (1.0 + 2.0 * urgency)
        ego = getattr(self.road, "ego", None)
        if new_fol is not None and new_fol is ego and self._forces_in(ego):
            if self.lane_distance_to(ego) < -(self.LENGTH + 2.0):
                new_fol = None  # an uncooperative, impatient driver cuts in ahead of the ego
        if new_fol is not None:
            a_fol = self.acceleration(ego_vehicle=new_fol, front_vehicle=self)
            if a_fol < -braking_ok:
                return True  # wait for a gap, keep the lane
        if new_pre is not None and (self.lane_distance_to(new_pre) < self.LENGTH
                                    or IDMVehicle.acceleration(self, self, new_pre) < -braking_ok):
            return True  # no room behind the new leader
        self.target_lane_index = target
        return True


    def _forces_in(self, ego) -> bool:
        """Whether this driver's route-needed lane change ignores the ego's gap: drawn once
        per (driver, ego) with probability (1 - cooperativeness) * lc_impatience."""
        if self.params is None or ego is None:
            return False
        if not hasattr(self, "_force_draw"):
            self._force_draw = bool(self.rng.random() < (1.0 - self.params.cooperativeness) * self.params.lc_impatience)
        return self._force_draw


#: Answers about a road network's fixed geometry (`_connects`, `_on_lane_box`), kept
#: while the network lives: a scenario's network serves all its episodes.
_CONNECTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_LANE_BOXES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _connects(net, lane_index, next_road: tuple[str, str]) -> bool:
    """Whether the end of `lane_index` meets the start of a lane of `next_road` (computed
    once per network: every car asks on every step)."""
    known = _CONNECTS.setdefault(net, {})
    key = (lane_index, next_road)
    if key not in known:
        end = net.get_lane(lane_index).position(net.get_lane(lane_index).length, 0)
        known[key] = any(
            np.linalg.norm(lane.position(0, 0) - end) < 1.0 for lane in net.graph[next_road[0]][next_road[1]]
        )
    return known[key]


NEIGHBOUR_MARGIN = 1  # m beyond a lane's half width: highway-env's neighbour search
_ARC_STEP = 0.05  # rad between the samples of a circular lane's box


def _on_lane_box(lane, margin: float) -> tuple[float, float, float, float] | None:
    """An axis-aligned box (x0, y0, x1, y1) holding every position `lane.on_lane(...,
    margin)` accepts (|lateral| <= width / 2 + margin, longitudinal within a vehicle length
    of the lane's ends), padded; None for a lane type it does not know (then every vehicle
    is tested)."""
    half = lane.width / 2 + margin
    ext = lane.VEHICLE_LENGTH
    if type(lane) is StraightLane:
        pts = [lane.start + s * lane.direction + lat * lane.direction_lateral
               for s in (-ext, lane.length + ext) for lat in (-half, half)]
        pts_P2 = np.array(pts)
        pad = 0.01
    elif type(lane) is CircularLane:
        # local_coordinates wraps the angle to within pi of the start phase.
        s_lo, s_hi = max(-ext, -np.pi * lane.radius), min(lane.length + ext, np.pi * lane.radius)
        samples = 2 + int(np.ceil((s_hi - s_lo) / lane.radius / _ARC_STEP))
        phi_K = lane.direction * np.linspace(s_lo, s_hi, samples) / lane.radius + lane.start_phase
        r_out, r_in = lane.radius + half, max(lane.radius - half, 0.0)
        ring_K2 = np.stack([np.cos(phi_K), np.sin(phi_K)], axis=1)
        pts_P2 = np.concatenate([lane.center + r_out * ring_K2, lane.center + r_in * ring_K2])
        pad = r_out * (1.0 - np.cos(_ARC_STEP)) + 0.01  # the arc between two samples bulges out this far at most
    else:
        return None
    (x0, y0), (x1, y1) = pts_P2.min(axis=0) - pad, pts_P2.max(axis=0) + pad
    return float(x0), float(y0), float(x1), float(y1)


class JunctionRoad(Road):
    """A road whose junction conflicts are resolved by priority, with ignored foes.

    Twice a second, every pair of vehicles whose constant-speed predictions overlap
    within the look-ahead is a conflict: the one on the lower-priority lane (equal
    priority: the one behind) yields, unless it ignores that foe. Only the ego's
    collisions are detected (SUMO's default for traffic).
    """

    REGULATION_PERIOD = 5  # simulation steps (0.5 s at 10 Hz)
    TIMES = np.arange(0.25, 3.01, 0.25)
    CONFLICT_RADIUS = 3.0  # m: below a lane width, so cars on parallel or opposite lanes never "conflict"

    def __init__(self, network, np_random, rng: np.random.Generator,
                 junction_roads: frozenset[tuple[str, str]] = frozenset(), junctions: str = "route"):
        super().__init__(network=network, vehicles=[], np_random=np_random, record_history=False)
        self.junctions = junction_model(junctions)  # see JUNCTION_MODELS
        self.rng = rng
        self.junction_roads = junction_roads
        self.ego = None
        self.steps = 0
        self._ignores: dict[tuple, bool] = {}
        # During the act phase (else None): its vehicles and their positions; and each
        # lane's on-lane vehicles found so far in it, and each lane's box (`neighbour_vehicles`).
        self._act: tuple[list, list[tuple[float, float]]] | None = None
        self._on_lane: dict[tuple, list[tuple[float, object]]] = {}
        self._boxes = _LANE_BOXES.setdefault(network, {})

    def act(self) -> None:
        """Every vehicle decides on the same positions, so the vehicles on a lane are
        found once per lane for the whole act phase (`neighbour_vehicles`)."""
        others = [v for v in self.vehicles + self.objects if not isinstance(v, Landmark)]
        self._act = (others, [(float(v.position[0]), float(v.position[1])) for v in others])
        self._on_lane = {}
        try:
            super().act()
        finally:
            self._act = None

    def neighbour_vehicles(self, vehicle, lane_index=None):
        """highway-env's leader and follower of `vehicle` on `lane_index`, the same
        vehicles found with the same arithmetic, for less: highway-env projects every
        vehicle onto the lane on every call (about 40% of a roundabout step). During the
        act phase each lane's on-lane vehicles are found once, and only among the vehicles
        inside the lane's bounding box (which holds every point `on_lane` accepts)."""
        if self._act is None or self.neighbour_vehicles_connected_lanes:
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        on = self._on_lane.get(lane_index)
        if on is None:
            if lane_index not in self._boxes:
                self._boxes[lane_index] = _on_lane_box(lane, margin=NEIGHBOUR_MARGIN)
            others, xy = self._act
            box = self._boxes[lane_index]
            if box is not None:  # a few comparisons per car, in Python: cheaper than numpy for a dozen cars
                x0, y0, x1, y1 = box
                others = [v for v, (x, y) in zip(others, xy) if x0 <= x <= x1 and y0 <= y <= y1]
            on = []
            for v in others:
                s_v, lat_v = lane.local_coordinates(v.position)
                if lane.on_lane(v.position, s_v, lat_v, margin=NEIGHBOUR_MARGIN):
                    on.append((s_v, v))
            self._on_lane[lane_index] = on
        s = lane.local_coordinates(vehicle.position)[0]
        s_front = s_rear = None
        v_front = v_rear = None
        for s_v, v in on:
            if v is vehicle:
                continue
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front, v_front = s_v, v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear, v_rear = s_v, v
        return v_front, v_rear

    def step(self, dt: float) -> None:
        self.steps += 1
        if self.steps % self.REGULATION_PERIOD == 0:
            self.enforce_road_rules()
        for v in self.vehicles:
            v.step(dt)
        ego = self.ego
        if ego is not None:
            for other in self.vehicles:
                if other is not ego:
                    ego.handle_collisions(other, dt)

    def _ignores_foe(self, v: TrafficVehicle, foe) -> bool:
        key = (v, foe)  # the objects, not id(): a despawned car's id may be reused
        if key not in self._ignores:
            p = v.params.ignore_foe_prob if v.params else 0.0
            self._ignores[key] = bool(self.rng.random() < p)
        return self._ignores[key]

    def enforce_road_rules(self) -> None:
        vs = self.vehicles
        for v in vs:
            if isinstance(v, TrafficVehicle):
                v.is_yielding = False
        if len(vs) < 2:
            return
        pos_N2 = np.array([v.position for v in vs])
        vel_N2 = np.array([v.velocity for v in vs])
        horizon_N = np.array(
            [3.0 * (1.0 - 0.6 * v.params.junction_impatience) if getattr(v, "params", None) else 3.0 for v in vs]
        )
        t_T = self.TIMES
        # Each car's future along its own route at constant speed (SUMO resolves conflicts
        # on the lanes' real geometry; a straight-line guess off a curved lane, a ring or an
        # exit arc, would "meet" cars on the lanes beside it).
        if self.junctions == "route":
            fut_NT2 = np.stack([_route_prediction(v, t_T, p, u) for v, p, u in zip(vs, pos_N2, vel_N2)])
        else:
            fut_NT2 = pos_N2[:, None, :] + vel_N2[:, None, :] * t_T[None, :, None]
        forks = self.junctions == "route"
        near = np.hypot(*(pos_N2[:, None] - pos_N2[None]).transpose(2, 0, 1)) < 40.0
        np.fill_diagonal(near, False)
        ii, jj = np.nonzero(np.triu(near))
        if len(ii) == 0:
            return
        d_PT = np.linalg.norm(fut_NT2[ii] - fut_NT2[jj], axis=-1)
        hor_P = np.minimum(horizon_N[ii], horizon_N[jj])
        hit_P = ((d_PT < self.CONFLICT_RADIUS) & (t_T[None] <= hor_P[:, None])).any(axis=1)
        for i, j in zip(ii[hit_P], jj[hit_P]):
            a, b = vs[i], vs[j]
            if a.lane_index[:2] == b.lane_index[:2] or _same_lane_chain(a, b) or (forks and _diverge(a, b)):
                continue  # car following handles vehicles on the same road or a fork of it
            if a is not self.ego and b is not self.ego and _parallel_join(a, b):
                continue  # two roads joining side by side (the merge's entrances): no conflict
            yielder, foe = self._who_yields(a, b)
            if self._inside(yielder) and not self._inside(foe):
                # SUMO's rule: a foe already moving through the junction is yielded to, even
                # from the priority road -- unless the driver ignores that foe.
                yielder, foe = foe, yielder
            if isinstance(yielder, TrafficVehicle) and not self._ignores_foe(yielder, foe):
                yielder.is_yielding = True
                yielder.target_speed = 0.0

    def _inside(self, v) -> bool:
        """A vehicle from a minor approach, moving on a junction connector: committed."""
        return v.lane_index[:2] in self.junction_roads and v.lane.priority == 0 and v.speed > 1.0

    @staticmethod
    def _who_yields(a, b):
        pa, pb = a.lane.priority, b.lane.priority
        if pa != pb:
            return (a, b) if pa < pb else (b, a)
        return (a, b) if a.front_distance_to(b) > b.front_distance_to(a) else (b, a)


def _route_prediction(v, times_T: np.ndarray, pos_2: np.ndarray, vel_2: np.ndarray) -> np.ndarray:
    """Positions [T, 2] of `v` driving on along its lane and then its route's next roads
    at its current speed; straight on (constant velocity) past the end of what is known."""
    net = v.road.network
    try:
        lane_index = v.lane_index
        lane = net.get_lane(lane_index)
        s0 = lane.local_coordinates(v.position)[0]
    except (KeyError, AttributeError, TypeError):
        return pos_2[None] + vel_2[None] * times_T[:, None]
    chain = [(lane_index, lane)]
    route = getattr(v, "route", None) or []
    for _from, _to, _id in route:
        last_index, last = chain[-1]
        if _from != last_index[1] or _to not in net.graph.get(_from, {}):
            continue  # a road already passed, or one not joined to the last
        lanes = net.graph[_from][_to]
        end = last.position(last.length, 0)
        ids = [i for i, nxt in enumerate(lanes) if np.linalg.norm(nxt.position(0, 0) - end) < 1.0]
        i = ids[0] if ids else (_id if _id is not None and _id < len(lanes) else min(last_index[2], len(lanes) - 1))
        chain.append(((_from, _to, i), lanes[i]))
        if len(chain) >= 4:
            break
    d_T = s0 + max(v.speed, 0.0) * times_T
    out = np.empty((len(times_T), 2))
    k, offset = 0, 0.0
    for t, d in enumerate(d_T):
        while k < len(chain) - 1 and d - offset > chain[k][1].length:
            offset += chain[k][1].length
            k += 1
        out[t] = chain[k][1].position(d - offset, 0.0)
    return out


def _same_lane_chain(a, b) -> bool:
    """Whether one vehicle's lane leads straight into the other's (a queue, not a conflict)."""
    la, lb = a.lane_index, b.lane_index
    return la[1] == lb[0] or lb[1] == la[0]


def _diverge(a, b) -> bool:
    """Whether the two vehicles' roads fork from one node (a roundabout exit and the ring
    going on, the merge's two exits): their paths separate, so neither yields to the other
    (before this, a car taking an exit stopped on it for a car going on round beside it)."""
    return a.lane_index[0] == b.lane_index[0]


def _parallel_join(a, b) -> bool:
    """Whether the two vehicles' lanes end at the same node but side by side (each feeds its
    own lane of the next road), so their paths never cross."""
    if a.lane_index[1] != b.lane_index[1]:
        return False
    ea = a.lane.position(a.lane.length, 0.0)
    eb = b.lane.position(b.lane.length, 0.0)
    return bool(np.linalg.norm(ea - eb) > 2.5)
