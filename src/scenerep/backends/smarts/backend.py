"""SMARTS backend: the paper's own simulator (SMARTS 2.0 + SUMO traffic) behind `SimBackend`.

- Scenarios: `scenarios.ensure_built` (networks from `networks.py`, traffic variants per
  split), built on first use into a cache.
- Simulator: `HiWayEnvV1(headless=True)` with unformatted observations and actions, one ego
  ("ego") with `LaneWithContinuousSpeed`; SMARTS' own done criteria are all off (the shared
  outcome module decides), SMARTS events supply collisions and off-road only.
- Lane graph: built once per scenario from SMARTS' `SumoRoadNetwork` (every lane, junction
  internal lanes included; successors = `outgoing_lanes`, left/right = `lane_to_left` /
  `lane_to_right`), in SUMO's frame, which is already right-handed (x east, y north).
  SMARTS headings (0 = north, counter-clockwise) are turned by +pi/2.
- Action: `LaneWithContinuousSpeed` follows, every step, the waypoint path `current +
  lane_change` (clipped to the paths that exist), so a lane change is held, not latched,
  exactly as in the highway backend: while +1 is held the ego steers to the lane left of
  the one it is in now; with 0 it follows the lane it is in; towards a missing lane it is
  ignored.
- Processes: SUMO is started by SMARTS as a child that dies with this process (see
  `runtime.py`); `close()` (also from `__del__` and at interpreter exit) tears SMARTS down
  and kills any sumo child left. SMARTS' HOME (logs) is `log_dir` (default: a temporary
  folder owned and removed by the backend).
- Faults: any exception out of SMARTS' step (e.g. `AssertionError: no waypoints found`, a
  TraCI error) is raised as `SimError`; the env then ends the episode with `sim_error`
  and rebuilds the backend.
"""

from __future__ import annotations

import atexit
import logging
import math
import shutil
import tempfile
import weakref
from pathlib import Path

import numpy as np

from scenerep.backends.base import SimError
from scenerep.backends.smarts import EGO, networks, scenarios
from scenerep.backends.smarts.runtime import kill_procs, make_process_factory, smarts_home
from scenerep.scenarios.catalog import SIM_DT, ScenarioSpec
from scenerep.scene.lane_graph import Lane, LaneGraph, polyline, wrap_to_pi
from scenerep.scene.world import Mission, VehicleStates

EGO_ENTRY_SPEED = (3.0, 6.0)  # m/s, as the highway backend
CLEAR_RADIUS = 8.0  # m: traffic this close to the ego at entry is removed
_LIVE: "weakref.WeakSet[SmartsBackend]" = weakref.WeakSet()


def _close_all() -> None:  # pragma: no cover - interpreter exit
    for b in list(_LIVE):
        b.close()


atexit.register(_close_all)


def _quiet_smarts_logs() -> None:
    for name in ("smarts", "SMARTS", "SumoTrafficSimulation", "smarts.sstudio.genscenario", "TrapManager",
                 "AgentManager", "LocalTrafficProvider", "SumoRoadNetwork", "Scenario", "root"):
        logging.getLogger(name).setLevel(logging.ERROR)


def build_lane_graph(road_map, spacing: float = 1.0) -> LaneGraph:
    """Our lane graph from a SMARTS `SumoRoadNetwork`: every lane, junction lanes included."""
    sumo_net = road_map._graph  # sumolib network of the map (withInternal=True)
    ids = [lane.getID() for edge in sumo_net.getEdges(withInternal=True) for lane in edge.getLanes()]
    lanes = {}
    for lane_id in ids:
        lane = road_map.lane_by_id(lane_id)
        shape = np.array(lane._sumo_lane.getShape(), dtype=np.float64)[:, :2]
        if len(shape) < 2 or np.hypot(*(shape[-1] - shape[0])) < 1e-6 and len(shape) == 2:
            shape = np.array([shape[0], shape[0] + 0.01])
        pts, heading = polyline(shape, spacing)
        succ = tuple(dict.fromkeys(o.lane_id for o in lane.outgoing_lanes))
        left, _ = lane.lane_to_left
        right, _ = lane.lane_to_right
        lanes[lane_id] = Lane(
            lane_id, pts, heading, succ,
            left.lane_id if left is not None else None,
            right.lane_id if right is not None else None,
            width=float(lane._width),
        )
    return LaneGraph(lanes, spacing=spacing)


class SmartsBackend:
    """`SimBackend` over SMARTS for one scenario and split."""

    name = "smarts"
    dt = SIM_DT

    def __init__(self, scenario: ScenarioSpec, split: str, flow_scale: float = 1.0, log_dir: str | None = None,
                 cache_dir: str | None = None, neighbourhood_radius: float | None = None,
                 ego_ignoring: str = "step"):
        if split not in scenario.splits:
            raise ValueError(f"unknown split {split!r}")
        self.ego_ignoring = scenarios.check_ego_ignoring(ego_ignoring)
        self.scenario = scenario
        self.split = split
        self.flow_scale = flow_scale
        self.net = networks.network(scenario.name)
        self._closed = False
        self._env = None
        self._procs: list = []  # the sumo processes this backend started
        self._own_dir = None
        if log_dir is None:
            self._own_dir = tempfile.mkdtemp(prefix="scenerep-smarts-")
            log_dir = self._own_dir
        self.log_dir = Path(log_dir)
        self.home = str(self.log_dir / "smarts_home")
        _quiet_smarts_logs()
        self.root = scenarios.ensure_built(scenario, flow_scale, cache_dir, home=self.home,
                                           ego_ignoring=ego_ignoring)
        with smarts_home(self.home):
            from smarts.core.agent_interface import AgentInterface, DoneCriteria, NeighborhoodVehicles
            from smarts.core.controllers import ActionSpaceType
            from smarts.core.sumo_road_network import SumoRoadNetwork
            from smarts.core.sumo_traffic_simulation import SumoTrafficSimulation
            from smarts.env.gymnasium.hiway_env_v1 import HiWayEnvV1
            from smarts.sstudio.sstypes import MapSpec

            self.map_spec = MapSpec(source=str(self.root / "map.net.xml"), lanepoint_spacing=1.0)
            self.road_map = SumoRoadNetwork.from_spec(self.map_spec)
            interface = AgentInterface(
                action=ActionSpaceType.LaneWithContinuousSpeed,
                neighborhood_vehicle_states=NeighborhoodVehicles(radius=neighbourhood_radius),
                waypoint_paths=False,
                done_criteria=DoneCriteria(collision=False, off_road=False, off_route=False, on_shoulder=False,
                                           wrong_way=False, not_moving=False),
                max_episode_steps=None,
            )
            self._env = HiWayEnvV1(
                scenarios=[str(self.root)],
                agent_interfaces={EGO: interface},
                headless=True,
                fixed_timestep_sec=self.dt,
                seed=0,
                observation_options="unformatted",
                action_options="unformatted",
            )
            factory = make_process_factory(self._procs)
            self._sumo = [p for p in self._env.smarts.providers if isinstance(p, SumoTrafficSimulation)]
            for p in self._sumo:
                p._process_factory = lambda: factory(None)
        _LIVE.add(self)
        self.lane_graph = build_lane_graph(self.road_map)
        self._speed = {i: float(self.road_map.lane_by_id(i).speed_limit) for i in self.lane_graph.lanes}
        self._route_edges = frozenset(self.net.ego_route)
        self._lane_id = self.net.ego_start_lane
        self.mission = Mission(start_lanes=(self.net.ego_start_lane,), target_lanes=self.net.target_lanes,
                               target_s=self.net.target_s)
        self._obs = None
        self._action = (0.0, 0)
        self._ids: dict[str, int] = {}
        self._rasterizer = None

    # ----------------------------------------------------------------- set-up
    def _mission(self, rng: np.random.Generator):
        from smarts.core.coordinates import Heading, Point, RefLinePoint
        from smarts.core.plan import NavigationMission, PositionalGoal, Start
        from smarts.sstudio.sstypes import TrapEntryTactic

        lane = self.road_map.lane_by_id(self.net.ego_start_lane)
        lo, hi = self.net.ego_start_s
        s = float(rng.uniform(lo, min(hi, lane.length - 1.0)))
        pos = lane.from_lane_coord(RefLinePoint(s=s))
        vec = lane.vector_at_offset(s)
        heading = math.atan2(vec[1], vec[0]) - math.pi / 2  # SMARTS: 0 = north
        target = self.road_map.lane_by_id(self.net.target_lanes[0])
        goal_pt = target.from_lane_coord(RefLinePoint(s=max(target.length - 1.0, 0.0)))
        speed = float(rng.uniform(*EGO_ENTRY_SPEED))
        return NavigationMission(
            start=Start(np.array([pos.x, pos.y]), Heading(heading), from_front_bumper=False),
            goal=PositionalGoal(Point(goal_pt.x, goal_pt.y), radius=2.0),
            route_vias=tuple(self.net.ego_route[1:-1]),
            start_time=self.scenario.warmup_s,
            entry_tactic=TrapEntryTactic(start_time=self.scenario.warmup_s, wait_to_hijack_limit_s=0,
                                         exclusion_prefixes=("car",), default_entry_speed=speed),
        )

    def reset(self, seed: int) -> None:
        if self._closed:
            raise RuntimeError("SmartsBackend is closed")
        rng = np.random.default_rng(seed)
        self._procs[:] = [p for p in self._procs if p.poll() is None]  # SMARTS restarts sumo per reset
        k = scenarios.variant_of_seed(self.scenario, seed)
        traffic = self.root / "build" / "traffic" / f"{scenarios.variant_name(self.split, k)}.rou.xml"
        try:
            with smarts_home(self.home):
                from smarts.core import seed as smarts_seed
                from smarts.core.scenario import Scenario

                mission = self._mission(rng)
                scenario = Scenario(str(self.root), traffic_specs=[str(traffic)], missions={EGO: mission},
                                    log_dir=str(self.log_dir / "sumo_logs"), map_spec=self.map_spec)
                smarts_seed(int(seed) % (2**31))
                obs, _ = self._env.reset(seed=int(seed) % (2**31), options={"scenario": scenario})
        except Exception as exc:
            raise SimError(f"SMARTS reset failed: {exc!r}") from exc
        if EGO not in obs:
            raise SimError("SMARTS reset returned no ego observation")
        self._obs = obs[EGO]
        self._ids = {self._obs.ego_vehicle_state.id: 0}
        self._next_id = 1
        self._lane_id = self.net.ego_start_lane
        self._track_lane()
        # The ego's lane-following controller asks the road map for its waypoint paths;
        # ours follow lanes as the highway backend does (see `_ego_waypoint_paths`).
        self._env.smarts.road_map.waypoint_paths = self._ego_waypoint_paths
        self._clear_around_ego()

    def _clear_around_ego(self) -> None:
        """Traffic on top of the ego, or close behind it on its lane and unable to stop for
        it, is taken out at entry (as the highway backend): a crash at the first step is no
        test. They are torn down in SMARTS itself (physics bodies and providers, so SUMO too):
        removed through TraCI alone they stayed in SMARTS' physics for the next step, whose
        collision check runs before the traffic step, and hit the ego (double merge: 8 of 50
        RDM test episodes ended in a collision at step 1)."""
        ego = self._obs.ego_vehicle_state
        p = np.asarray(ego.position[:2])
        v_e = float(ego.speed)
        h = float(ego.heading) + math.pi / 2
        fwd = np.array([math.cos(h), math.sin(h)])
        drop = []
        for nv in self._obs.neighborhood_vehicle_states or ():
            rel = np.asarray(nv.position[:2]) - p
            d = float(np.hypot(*rel))
            lon = float(rel @ fwd)
            lat = abs(float(rel[0] * -fwd[1] + rel[1] * fwd[0]))
            closing = max(float(nv.speed) - v_e, 0.0)
            behind = lat < 2.5 and -40.0 < lon < 0.0 and -lon < 8.0 + closing**2 / 6.0 + float(nv.speed)
            if d < CLEAR_RADIUS or behind:
                drop.append(nv.id)
        if not drop:
            return
        try:
            self._env.smarts._teardown_vehicles(drop)
        except Exception:  # SMARTS internals changed: fall back to SUMO alone
            pass
        for sim in self._sumo:
            conn = getattr(sim, "_traci_conn", None)
            if conn is None:
                continue
            for vid in drop:
                try:
                    conn.vehicle.remove(vid)
                except Exception:  # not a SUMO vehicle, or already gone
                    pass
        self._obs = self._obs._replace(neighborhood_vehicle_states=tuple(
            nv for nv in self._obs.neighborhood_vehicle_states if nv.id not in drop))

    # ------------------------------------------------------------- interface
    def act(self, target_speed: float, lane_change: int) -> None:
        self._action = (float(target_speed), int(lane_change))

    def step(self) -> None:
        if self._obs is None:
            raise RuntimeError("step() before reset()")
        try:
            obs, _, _, _, _ = self._env.step({EGO: self._action})
        except Exception as exc:  # AssertionError('no waypoints found...'), TraCI errors, ...
            raise SimError(f"SMARTS step failed: {exc!r}") from exc
        if EGO not in obs:
            raise SimError("SMARTS lost the ego vehicle")
        self._obs = obs[EGO]
        self._track_lane()

    def _id(self, key: str) -> int:
        if key not in self._ids:
            self._ids[key] = self._next_id
            self._next_id += 1
        return self._ids[key]

    def vehicles(self) -> VehicleStates:
        ego = self._obs.ego_vehicle_state
        states = [(ego.id, ego.position, ego.heading, ego.speed, ego.bounding_box)]
        states += [(v.id, v.position, v.heading, v.speed, v.bounding_box)
                   for v in (self._obs.neighborhood_vehicle_states or ())]
        heading = wrap_to_pi(np.array([float(s[2]) + math.pi / 2 for s in states]))
        speed = np.array([float(s[3]) for s in states])
        return VehicleStates(
            ids=np.array([self._id(s[0]) for s in states], dtype=np.int64),
            position_N2=np.array([[float(s[1][0]), float(s[1][1])] for s in states]),
            velocity_N2=np.stack([speed * np.cos(heading), speed * np.sin(heading)], axis=1),
            heading_N=heading,
            length_N=np.array([float(s[4].length) for s in states]),
            width_N=np.array([float(s[4].width) for s in states]),
        )

    # ----------------------------------------------------- lanes and paths
    @staticmethod
    def _edge(lane_id: str) -> str:
        return lane_id.rsplit("_", 1)[0]

    def _ego_pose(self) -> tuple[np.ndarray, float]:
        ego = self._obs.ego_vehicle_state
        return np.array([float(ego.position[0]), float(ego.position[1])]), float(ego.heading) + math.pi / 2

    def _track_lane(self) -> None:
        """The lane the ego is on: the nearest (heading within 60 degrees) among the lane it
        was on, its side lanes and what follows them, so in a junction it stays on the
        movement it is making instead of snapping onto a crossing lane."""
        p, h = self._ego_pose()
        g = self.lane_graph.lanes
        cur = g[self._lane_id]
        # Where the controller is taking it (no penalty), and where else it could be: a
        # fork's branches start at the same point, so the one the ego follows must win ties.
        intended = {cur.id}
        nxt = cur.id
        for _ in range(2):
            nxt = self._next_lane(nxt)
            if nxt is None:
                break
            intended.add(nxt)
        cands = set(intended)
        for lid in (cur.id, cur.left, cur.right):
            if lid is None:
                continue
            cands.add(lid)
            for s1 in g[lid].successors:
                cands.add(s1)
                cands.update(g[s1].successors)
        best, best_d = None, np.inf
        for lid in cands:
            lane = g[lid]
            d = np.hypot(*(lane.centerline_P2 - p).T)
            i = int(np.argmin(d))
            score = float(d[i]) + (0.0 if lid in intended else 0.6)
            if abs(wrap_to_pi(lane.heading_P[i] - h)) < math.radians(60) and score < best_d:
                best, best_d = lid, score
        if best is None or best_d > 3.6:
            hit = self.lane_graph.locate(p, h, max_heading_error=math.radians(60))
            if hit is not None:
                best = hit[0]
        if best is not None:
            self._lane_id = best

    def _next_lane(self, lane_id: str) -> str | None:
        """Where a lane leads: the successor that stays on the mission's route, else the
        first one (a wrong exit, which the outcome module judges), as the highway ego."""
        succ = self.lane_graph.lanes[lane_id].successors
        if not succ:
            return None
        g = self.lane_graph.lanes
        for s1 in succ:
            if self._edge(s1) in self._route_edges or any(self._edge(s2) in self._route_edges for s2 in g[s1].successors):
                return s1
        return succ[0]

    def _lane_path(self, lane_id: str, p: np.ndarray, n: int) -> list[tuple[str, np.ndarray, float]]:
        """n+1 (lane id, point, heading) samples ~1 m apart from the projection of `p`."""
        out = []
        lane = self.lane_graph.lanes[lane_id]
        i = int(np.argmin(np.hypot(*(lane.centerline_P2 - p).T)))
        seen = 0
        while len(out) < n + 1:
            for k in range(i, len(lane.centerline_P2)):
                if out and np.hypot(*(lane.centerline_P2[k] - out[-1][1])) < 0.5:
                    continue
                out.append((lane.id, lane.centerline_P2[k], float(lane.heading_P[k])))
                if len(out) >= n + 1:
                    return out
            nxt = self._next_lane(lane.id)
            seen += 1
            if nxt is None or seen > 20:
                break
            lane, i = self.lane_graph.lanes[nxt], 0
        while len(out) < n + 1:  # a dead end: carry on straight
            lid, q, hd = out[-1]
            out.append((lid, q + np.array([math.cos(hd), math.sin(hd)]), hd))
        return out

    def _ego_waypoint_paths(self, pose, lookahead: int, within_radius: float = 5, route=None):
        """Waypoint paths for SMARTS' lane-following controller (it is the only caller: the
        ego has no waypoint sensor and SUMO traffic does not use them): one per lane of the
        ego's road, right to left, each following its lane on (`_next_lane`). SMARTS' own
        paths follow the mission route and drop lanes that leave it, which would change
        lanes for the agent (the double merge) and are what runs out ("no waypoints found")."""
        from smarts.core.coordinates import Heading
        from smarts.core.road_map import Waypoint

        g = self.lane_graph.lanes
        cur = self._lane_id
        row = [cur]
        while g[row[0]].right is not None and len(row) < 8:
            row.insert(0, g[row[0]].right)
        while g[row[-1]].left is not None and len(row) < 8:
            row.append(g[row[-1]].left)
        p = np.array([float(pose.position[0]), float(pose.position[1])])
        paths = []
        for idx, lid in enumerate(row):
            pts = self._lane_path(lid, p, max(int(lookahead), 16))
            paths.append([
                Waypoint(pos=np.array(q, dtype=np.float64), heading=Heading(hd - math.pi / 2), lane_id=l2,
                         lane_width=g[l2].width, speed_limit=self._speed[l2], lane_index=idx, lane_offset=0.0)
                for l2, q, hd in pts
            ])
        return paths

    def ego_lane(self) -> tuple[str, float] | None:
        """The lane the ego is on (tracked, see `_track_lane`) and its arclength along it;
        None if the ego is not within that lane's width."""
        p, _ = self._ego_pose()
        lane = self.lane_graph.lanes[self._lane_id]
        d = np.hypot(*(lane.centerline_P2 - p).T)
        i = int(np.argmin(d))
        if d[i] > 0.5 * lane.width + 0.5:
            return None
        return lane.id, float(lane.arclength_P[i])

    def ego_collided(self) -> bool:
        return bool(self._obs.events.collisions)

    def ego_off_road(self) -> bool:
        """SMARTS' off-road event, unless the ego is within a lane of the map: SMARTS tests
        the vehicle's centre against each lane polygon, and on the line between two lanes of
        a road (mid lane change) that test fails for both."""
        if not self._obs.events.off_road:
            return False
        p, _ = self._ego_pose()
        hit = self.lane_graph.locate(p)
        return hit is None or hit[2] > 0.5 * self.lane_graph.lanes[hit[0]].width + 0.3

    def render(self) -> np.ndarray:
        """An RGB frame [H, W, 3] of the scene around the ego, drawn by our own rasteriser
        (SMARTS' renderer needs Panda3D and an OpenGL context, which headless machines lack)."""
        from scenerep.scene.raster import BevRasterizer, RasterConfig, colourise

        if self._rasterizer is None:
            self._rasterizer = BevRasterizer(self.lane_graph, RasterConfig(size=200, resolution=0.5))
        vs = self.vehicles()
        pose = (float(vs.position_N2[0, 0]), float(vs.position_N2[0, 1]), float(vs.heading_N[0]))
        return colourise(self._rasterizer.render(pose, vs, []))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        env, self._env = self._env, None
        try:
            if env is not None:
                with smarts_home(self.home):
                    env.close()
        except Exception:
            pass
        finally:
            kill_procs(self._procs)
            if self._own_dir is not None:
                shutil.rmtree(self._own_dir, ignore_errors=True)
            _LIVE.discard(self)

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
