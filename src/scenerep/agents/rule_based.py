"""Rule-based drivers that output the hybrid action from the scene state.

`random` draws uniform actions: the floor a scenario's difficulty is read against (a
scenario that random driving often solves cannot separate methods). `rdm` is the paper's
baseline 4: the traffic's own behaviour model (IDM car following, MOBIL-style lane choice
along the route, yielding to predicted conflicts over the traffic's 3 s look-ahead) with
deterministic settings and no imperfection. `careful` is our
scripted gap-acceptance driver, used to show the scenarios are solvable: it waits at the
stop line before each conflict zone of its map path, predicts the observed vehicles along
their lane-graph branches, goes only if its whole path through the zone stays clear (with
more clearance for fast cars and for waiting cars that may pull away), and does not stop
inside a crossing once committed.

`rdm` and `careful` read only the observation (ego-centric, so they run unchanged on every
backend) plus the lane graph and mission, which any driver with a map has.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenerep.envs.action import ACTION_DIM, LANE_KEEP, LANE_LEFT, LANE_RIGHT, V_MAX, encode_action
from scenerep.scene.lane_graph import LaneGraph
from scenerep.scene.spaces import CANDIDATE_ROUTES, MOTION_HISTORY, MOTION_MASK, ROUTE_MASK
from scenerep.scene.world import Mission


@dataclass(frozen=True)
class DriverSettings:
    """Behaviour parameters of a rule-based driver."""

    desired_speed: float = V_MAX
    time_headway: float = 1.5  # IDM T (s)
    jam_gap: float = 2.0  # IDM s0 (m), bumper to bumper
    max_acc: float = 3.0  # IDM a
    comfort_dec: float = 5.0  # IDM b
    conflict_horizon: float = 3.0  # s: look-ahead for junction conflicts
    conflict_radius: float = 3.0  # m: two predicted positions closer than this conflict
    # (the traffic's own radius: below a lane width, so oncoming cars on the next lane never
    # "conflict")
    predict_along_routes: bool = False  # False: constant velocity (traffic's model)
    commit: bool = False  # once moving through a conflict, keep going
    lane_gap_front: float = 8.0  # m: gap needed ahead in the target lane
    lane_gap_rear: float = 8.0  # m: gap needed behind in the target lane


RDM = DriverSettings()
CAREFUL = DriverSettings(
    desired_speed=V_MAX,
    time_headway=1.5,
    jam_gap=3.0,
    conflict_horizon=6.0,
    conflict_radius=5.5,
    predict_along_routes=True,
    commit=True,
    lane_gap_front=10.0,
    lane_gap_rear=15.0,
)
VEHICLE_LENGTH = 5.0
DT_PRED = 0.25


class RandomDriver:
    """Uniform actions in [-1, 1]^2 every decision (target speed and lane change alike).

    Each episode draws from its own generator, seeded by `seed` and the episode's seed
    (`info["episode_seed"]`), so an episode's actions do not depend on which episodes ran
    before it, and two backends see the same draws on the same episode."""

    def __init__(self, seed: int = 0):
        self.seed = int(seed)
        self._rng: np.random.Generator | None = None

    def reset(self) -> None:
        self._rng = None

    def act(self, obs: dict[str, np.ndarray], info: dict) -> np.ndarray:
        if self._rng is None:
            self._rng = np.random.default_rng([self.seed, int(info["episode_seed"])])
        return self._rng.uniform(-1.0, 1.0, ACTION_DIM).astype(np.float32)


def _ego_and_others(obs: dict[str, np.ndarray]) -> tuple[np.ndarray, float, list[int]]:
    """Motion history, the ego's speed now, and the rows of the neighbours present now."""
    hist = obs[MOTION_HISTORY]
    valid = obs[MOTION_MASK][:, -1].astype(bool)
    return hist, float(np.hypot(*hist[0, -1, 2:4])), [i for i in range(1, len(valid)) if valid[i]]


class RuleBasedDriver:
    """IDM + route-following lane choice + conflict yielding, on the scene state."""

    def __init__(self, lane_graph: LaneGraph, mission: Mission, settings: DriverSettings = RDM):
        self.settings = settings
        self.lane_graph = lane_graph
        # Lanes from which the target is reached by just driving on: where the ego should be.
        self.direct_lanes = lane_graph.can_reach(set(mission.target_lanes), with_lane_changes=False)
        self.viable_lanes = lane_graph.can_reach(set(mission.target_lanes), with_lane_changes=True)
        self._committed = False

    def reset(self) -> None:
        self._committed = False

    # ------------------------------------------------------------------ policy
    def act(self, obs: dict[str, np.ndarray], info: dict) -> np.ndarray:
        cfg = self.settings
        hist, speed, others = _ego_and_others(obs)
        path_P2 = self._own_path(obs, speed)

        acc = self._idm(speed, cfg.desired_speed, *self._leader(obs, others, path_P2))
        if self._conflict(obs, others, path_P2, speed):
            if not (cfg.commit and self._committed):
                acc = min(acc, -cfg.comfort_dec)
        else:
            self._committed = speed > 2.0 and self._in_conflict_zone(obs, others, path_P2)
        target = float(np.clip(speed + 0.6 * acc, 0.0, cfg.desired_speed))
        return encode_action(target, self._lane_choice(obs, others, info))

    # --------------------------------------------------------------- helpers
    def _own_path(self, obs, speed) -> np.ndarray:
        """The ego's first candidate route (its lane ahead), or straight ahead if none."""
        routes, mask = obs[CANDIDATE_ROUTES][0], obs[ROUTE_MASK][0].astype(bool)
        for k in range(routes.shape[0]):
            if mask[k].any():
                pts = routes[k, mask[k], :2]
                return np.vstack([[0.0, 0.0], pts]).astype(np.float64)
        return np.stack([np.linspace(0, 20, 11), np.zeros(11)], 1)

    @staticmethod
    def _project(path_P2: np.ndarray, pts_M2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arclength along the path and lateral distance of points (nearest vertex)."""
        seg = np.hypot(*np.diff(path_P2, axis=0).T)
        s_P = np.concatenate([[0.0], np.cumsum(seg)])
        d_MP = np.linalg.norm(pts_M2[:, None] - path_P2[None], axis=-1)
        k = d_MP.argmin(1)
        return s_P[k], d_MP[np.arange(len(pts_M2)), k]

    def _leader(self, obs, others, path_P2) -> tuple[float | None, float]:
        """Gap to and speed of the nearest vehicle on the ego's path ahead."""
        if not others:
            return None, 0.0
        hist = obs[MOTION_HISTORY]
        pos = hist[others, -1, :2].astype(np.float64)
        s, lat = self._project(path_P2, pos)
        on_path = (lat < 2.0) & (pos[:, 0] > 0.0) & (s > 0.0)
        if not on_path.any():
            return None, 0.0
        j = int(np.argmin(np.where(on_path, s, np.inf)))
        lead_vel = hist[others[j], -1, 2:4]
        heading = np.arctan2(*(path_P2[min(1, len(path_P2) - 1)] - path_P2[0])[::-1])
        v_along = float(lead_vel[0] * np.cos(heading) + lead_vel[1] * np.sin(heading))
        return float(s[j]) - VEHICLE_LENGTH, v_along

    def _idm(self, v: float, v0: float, gap: float | None, v_lead: float) -> float:
        cfg = self.settings
        acc = cfg.max_acc * (1.0 - (v / max(v0, 0.1)) ** 4)
        if gap is not None:
            s_star = cfg.jam_gap + v * cfg.time_headway + v * (v - v_lead) / (2 * np.sqrt(cfg.max_acc * cfg.comfort_dec))
            acc -= cfg.max_acc * (max(s_star, 0.0) / max(gap, 0.1)) ** 2
        return float(acc)

    def _predict(self, obs, i: int, times_T: np.ndarray) -> np.ndarray:
        """Future positions of vehicle i: constant velocity, or along its first route."""
        hist = obs[MOTION_HISTORY]
        p, v = hist[i, -1, :2].astype(np.float64), hist[i, -1, 2:4].astype(np.float64)
        speed = float(np.hypot(*v))
        if self.settings.predict_along_routes:
            rmask = obs[ROUTE_MASK][i, 0].astype(bool)
            if rmask.sum() >= 2:
                pts = np.vstack([p, obs[CANDIDATE_ROUTES][i, 0, rmask, :2]])
                seg = np.hypot(*np.diff(pts, axis=0).T)
                s = np.concatenate([[0.0], np.cumsum(seg)])
                d = speed * times_T
                x = np.interp(d, s, pts[:, 0])
                y = np.interp(d, s, pts[:, 1])
                beyond = d > s[-1]
                if beyond.any():  # extrapolate along the last segment
                    u = (pts[-1] - pts[-2]) / max(seg[-1], 1e-6)
                    x[beyond] = pts[-1, 0] + u[0] * (d[beyond] - s[-1])
                    y[beyond] = pts[-1, 1] + u[1] * (d[beyond] - s[-1])
                return np.stack([x, y], 1)
        return p[None] + v[None] * times_T[:, None]

    def _ego_future(self, path_P2, speed, times_T) -> np.ndarray:
        """Where the ego will be if it goes on along its path at a modest pace
        (extrapolated along the last segment past the path's end)."""
        seg = np.hypot(*np.diff(path_P2, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        d = max(speed, 0.5 * self.settings.desired_speed) * times_T
        u = (path_P2[-1] - path_P2[-2]) / max(seg[-1], 1e-6)
        out = np.stack([np.interp(d, s, path_P2[:, 0]), np.interp(d, s, path_P2[:, 1])], 1)
        beyond = d > s[-1]
        out[beyond] = path_P2[-1] + u * (d[beyond] - s[-1])[:, None]
        return out

    def _conflict(self, obs, others, path_P2, speed) -> bool:
        """Whether a crossing vehicle (not one ahead on the same path) will meet the ego."""
        cfg = self.settings
        if not others:
            return False
        times = np.arange(DT_PRED, cfg.conflict_horizon + 1e-9, DT_PRED)
        ego_T2 = self._ego_future(path_P2, speed, times)
        hist = obs[MOTION_HISTORY]
        for i in others:
            rel_heading = abs((hist[i, -1, 4] + np.pi) % (2 * np.pi) - np.pi)
            _, lat = self._project(path_P2, hist[i:i + 1, -1, :2].astype(np.float64))
            if rel_heading < np.pi / 6 and lat[0] < 2.0:
                continue  # a vehicle in our own lane: car following handles it
            fut_T2 = self._predict(obs, i, times)
            if (np.linalg.norm(fut_T2 - ego_T2, axis=1) < cfg.conflict_radius).any():
                return True
        return False

    def _in_conflict_zone(self, obs, others, path_P2) -> bool:
        """Whether a crossing vehicle's path passes within a car length of where we are."""
        hist = obs[MOTION_HISTORY]
        for i in others:
            rel_heading = abs((hist[i, -1, 4] + np.pi) % (2 * np.pi) - np.pi)
            if rel_heading < np.pi / 6:
                continue
            p = hist[i, -1, :2]
            v = hist[i, -1, 2:4]
            # closest approach of its straight line to the origin (us)
            vv = float(v @ v)
            if vv < 1e-6:
                continue
            t = float(-(p @ v) / vv)
            if t > 0 and np.linalg.norm(p + t * v) < VEHICLE_LENGTH:
                return True
        return False

    def _lane_choice(self, obs, others, info) -> int:
        """Change lane towards the lanes that lead to the target, when the gap allows."""
        lane_id = info.get("ego_lane")
        if lane_id is None or lane_id in self.direct_lanes:
            return LANE_KEEP
        lane = self.lane_graph.lanes[lane_id]
        if lane.left in self.direct_lanes:
            direction, side = LANE_LEFT, 1.0
        elif lane.right in self.direct_lanes:
            direction, side = LANE_RIGHT, -1.0
        else:
            return LANE_KEEP
        hist = obs[MOTION_HISTORY]
        cfg = self.settings
        for i in others:
            x, y = hist[i, -1, 0], hist[i, -1, 1]
            if abs(y - side * lane.width) < lane.width / 2 + 0.5 and -cfg.lane_gap_rear < x < cfg.lane_gap_front:
                return LANE_KEEP
        return direction


def s_hit_free(driver, path_P2, s_P, speed, preds) -> bool:
    """Whether "go" is clear now (entering a crossing commits only on a clear plan)."""
    return driver._first_conflict(path_P2, s_P, speed, preds) is None


class GapAcceptanceDriver(RuleBasedDriver):
    """The `careful` driver: stop-line waiting and gap acceptance along its whole path.

    It reads its map (the lane graph and mission) once: the lanes that lead to its target,
    and, on every lane, the stretches where another lane crosses or merges (conflict
    zones). Each step it locates every observed vehicle on the map and predicts it along
    all its lane-graph branches (7 s, at 0.7x / 1x / 1.3x its speed), and plans "go":
    accelerate along its own path. If that plan keeps clear of every prediction it goes;
    else it stops before the conflict zone the plan would meet the vehicle in (its stop
    line), and waits there for a gap; once it is inside a zone it goes on (stopping there
    is what gets cars hit). Only vehicles whose predicted paths come onto ours count
    (not oncoming cars on the next lane). A car part-way into our lane is a leader.
    On a roundabout (lanes on a cycle of the lane graph) it has the right of way: no stop
    lines there; it passes the arms' entries on the inner lane (cars joining from an arm
    merge into the outer one) and moves out on the segment that ends at its exit; a car on
    an entry that waits or brakes is yielding, one that keeps coming is followed where it
    will be on our lane. Lane changes need a time gap to the vehicle behind in the target
    lane (which may not brake for us until we are in its lane), shrinking near the end of
    the lane; with no gap it slows, and stops before the end of the lane, to take the next
    one. Other vehicles are only what the observation shows.
    """

    PATH_LENGTH = 90.0
    HORIZON = 7.0
    ZONE_RADIUS = 2.8  # m: lane centre lines closer than this conflict (below a lane width)
    SPEED_MULTS = (0.8, 1.0, 1.15)  # (0.7, 1.0, 1.3) left no gap in heavy traffic: 55% on left_turn train
    STOP_BACK = 3.5  # m: the ego's centre stops this far before a conflict zone
    APPROACH_SPEED = 2.0  # m/s: speed allowed at the stop line itself
    PLAN_ACC = 3.0  # m/s^2: acceleration assumed by the "go" plan (the ego's controller reaches 3)
    SPEED_CLEARANCE = 0.25  # s: extra clearance per m/s of the other car (a time gap)
    ON_PATH = 2.6  # m: a prediction this close to our path comes onto it

    def __init__(self, lane_graph: LaneGraph, mission: Mission, settings: DriverSettings = RDM):
        super().__init__(lane_graph, mission, settings)
        self.target_lanes = set(mission.target_lanes)
        self._pred = {k: set() for k in lane_graph.lanes}
        for lane in lane_graph.lanes.values():
            for nxt in lane.successors:
                self._pred[nxt].add(lane.id)
        self._zones = {k: self._zone_mask(k) for k in lane_graph.lanes}
        self._branch_cache: dict[str, list[tuple[np.ndarray, np.ndarray, set]]] = {}
        self._times = np.arange(DT_PRED, self.HORIZON + 1e-9, DT_PRED)
        self._committed = False
        self._ring = self._ring_lanes()
        self._entries = {k for k, lane in lane_graph.lanes.items()
                         if k not in self._ring and any(n in self._ring for n in lane.successors)}

    def _ring_lanes(self) -> set:
        """Lanes on a cycle of the lane graph: a roundabout's ring (map knowledge)."""
        g = self.lane_graph.lanes
        ring = set()
        for start in g:
            seen, stack = set(), list(g[start].successors)
            while stack:
                k = stack.pop()
                if k == start:
                    ring.add(start)
                    break
                if k in seen or len(seen) > 200:
                    continue
                seen.add(k)
                stack.extend(g[k].successors)
        return ring

    # ------------------------------------------------------------ map set-up
    @staticmethod
    def _road(lane_id: str) -> str:
        return lane_id.rsplit(":", 1)[0]

    def _related(self, a: str, b: str) -> bool:
        """Lanes that do not conflict: the same road, one road leading into the other, or
        two branches of one road (a fork: car following handles them)."""
        g, road = self.lane_graph.lanes, self._road
        ra, rb = road(a), road(b)
        if ra == rb:
            return True
        succ_a = {road(k) for k in g[a].successors}
        succ_b = {road(k) for k in g[b].successors}
        pred_a = {road(k) for k in self._pred[a]}
        pred_b = {road(k) for k in self._pred[b]}
        return rb in succ_a or ra in succ_b or bool(pred_a & pred_b)

    def _zone_mask(self, lane_id: str) -> np.ndarray:
        lane = self.lane_graph.lanes[lane_id]
        pts = lane.centerline_P2
        mask = np.zeros(len(pts), dtype=bool)
        for other_id, other in self.lane_graph.lanes.items():
            if self._related(lane_id, other_id):
                continue
            d = np.linalg.norm(pts[:, None] - other.centerline_P2[None], axis=-1).min(1)
            mask |= d < self.ZONE_RADIUS
        return mask

    def _branches(self, lane_id: str) -> list[tuple[np.ndarray, np.ndarray, set]]:
        """Paths along successors from the start of `lane_id` (points, arclength, lanes)."""
        if lane_id in self._branch_cache:
            return self._branch_cache[lane_id]
        limit = self.HORIZON * 1.3 * 17.0 + 120.0
        out = []

        def walk(cur, pts, lanes, length):
            lane = self.lane_graph.lanes[cur]
            pts = pts + [lane.centerline_P2]
            lanes = lanes | {cur}
            length += lane.length
            if length >= limit or not lane.successors or len(out) > 8:
                p = np.concatenate(pts)
                seg = np.hypot(*np.diff(p, axis=0).T)
                out.append((p, np.concatenate([[0.0], np.cumsum(seg)]), lanes))
                return
            for nxt in lane.successors:
                if nxt not in lanes:
                    walk(nxt, pts, lanes, length)

        walk(lane_id, [], set(), 0.0)
        self._branch_cache[lane_id] = out
        return out

    # ---------------------------------------------------------------- policy
    def act(self, obs: dict[str, np.ndarray], info: dict) -> np.ndarray:
        from scenerep.scene.state import from_ego_frame

        cfg = self.settings
        hist, speed, others = _ego_and_others(obs)
        pose = tuple(info["ego_pose"])
        path = self._world_path(info)
        if path is None:  # off the map: plain driving
            return super().act(obs, info)
        path_P2, s_P, zone_P, path_lanes = path
        # Other vehicles in the world frame.
        rel = hist[others, -1].astype(np.float64) if others else np.zeros((0, 5))
        pos_N2, head_N = from_ego_frame(rel[:, :2], rel[:, 4], pose)
        vel_N2, _ = from_ego_frame(rel[:, 2:4], None, (0.0, 0.0, pose[2]))
        v_N = np.hypot(vel_N2[:, 0], vel_N2[:, 1]) if len(rel) else np.zeros(0)

        v_past = self._past_speeds(hist, others)
        on_ring = info.get("ego_lane") in self._ring
        leader_gap, leader_v, preds, lanes_N = self._classify(pos_N2, head_N, vel_N2, v_N, path_P2, s_P, path_lanes,
                                                              v_past, on_ring)
        acc = self._idm(speed, cfg.desired_speed, leader_gap, leader_v)

        here = (s_P > -1.5) & (s_P < 0.5)
        in_zone = bool(zone_P[here].any())
        ahead_zone = np.nonzero(zone_P & (s_P >= 0.5))[0]
        s_zone = float(s_P[ahead_zone[0]]) if len(ahead_zone) else None
        s_hit = self._first_conflict(path_P2, s_P, speed, preds)
        if self._committed and not in_zone and (s_zone is None or s_zone > self.STOP_BACK + 1.0):
            self._committed = False  # through the crossing
        if not self._committed and s_hit is None:
            at_line = in_zone or (s_zone is not None and s_zone - self.STOP_BACK < 1.5)
            self._committed = at_line  # a clear plan at the stop line: go, and keep going
        if on_ring:
            self._committed = True  # right of way on the ring: no stop lines there
            if s_hit is not None:
                acc = min(acc, (float(np.sqrt(2.0 * 3.0 * max(s_hit - self.STOP_BACK - 0.6 * speed, 0.0))) - speed) / 0.6)
        elif not self._committed:
            v_limit = np.inf
            if s_zone is not None and not in_zone:
                # Approach the stop line slowly enough to stop there if the gap closes.
                v_limit = self.APPROACH_SPEED + float(np.sqrt(2.0 * 2.0 * max(s_zone - self.STOP_BACK, 0.0)))
            if s_hit is not None:
                # Stop before the conflict zone the hit lies in (its stop line), or the hit.
                z = np.nonzero(zone_P & (s_P >= 0.0) & (s_P <= s_hit + 1.0))[0]
                s_stop = (float(s_P[z[0]]) if len(z) else s_hit) - self.STOP_BACK
                if in_zone and speed > 3.0:
                    s_stop = np.inf  # caught inside at speed: clear it rather than stop in it
                room = s_stop - 0.6 * speed  # the speed controller lags ~0.6 s
                v_limit = min(v_limit, float(np.sqrt(2.0 * 3.0 * max(room, 0.0))))
            acc = min(acc, (v_limit - speed) / 0.6)

        lane_change, v_cap = self._careful_lane_choice(info, pos_N2, vel_N2, v_N, lanes_N, speed, pose)
        target = float(np.clip(speed + 0.6 * acc, 0.0, min(cfg.desired_speed, v_cap)))
        return encode_action(target, lane_change)

    # --------------------------------------------------------------- helpers
    def _world_path(self, info):
        """The ego's path towards its target along the map, with arclength (0 at the ego)
        and conflict-zone flags; points behind the ego are kept (negative arclength)."""
        lane_id, s0 = info.get("ego_lane"), info.get("ego_lane_s")
        if lane_id is None or s0 is None:
            return None
        pts, zones, lanes = [], [], []
        cur, length = lane_id, 0.0
        while cur is not None and length < self.PATH_LENGTH + s0:
            lane = self.lane_graph.lanes[cur]
            pts.append(lane.centerline_P2)
            zones.append(self._zones[cur])
            lanes.append(cur)
            length += lane.length
            nxt = [k for k in lane.successors if k in self.direct_lanes] or [
                k for k in lane.successors if k in self.viable_lanes]
            cur = nxt[0] if nxt and nxt[0] not in lanes else None
        p = np.concatenate(pts)
        seg = np.hypot(*np.diff(p, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(seg)]) - s0
        return p, s, np.concatenate(zones), set(lanes)

    def _prefer_inner(self, lane_id) -> bool:
        """An outer ring lane (one with a ring lane on its left) whose end is not our exit."""
        if lane_id is None or lane_id not in self._ring:
            return False
        lane = self.lane_graph.lanes[lane_id]
        if lane.left is None or lane.left not in self._ring:
            return False
        leads_out = any(n not in self._ring and n in self.viable_lanes for n in lane.successors)
        return not leads_out

    def _entry_depth(self, lane_id: str) -> bool:
        """Whether a lane leads onto the ring within two lanes (an arm's entry)."""
        if lane_id in self._ring:
            return False
        if lane_id in self._entries:
            return True
        return any(n in self._entries for n in self.lane_graph.lanes[lane_id].successors)

    def _merge_position(self, lane_id, s0, path_P2, s_P, path_lanes):
        """Where on our path (arclength) a car on an entry would be if it drove on into
        the ring: the merge point minus the distance it still has to go."""
        g = self.lane_graph.lanes
        remaining, cur = g[lane_id].length - s0, lane_id
        for _ in range(3):
            nxt = [n for n in g[cur].successors if n in path_lanes]
            if nxt:
                p0 = g[nxt[0]].centerline_P2[0]
                j = int(np.argmin(np.linalg.norm(path_P2 - p0, axis=1)))
                return float(s_P[j]) - remaining, remaining
            succ = [n for n in g[cur].successors if n not in self._ring]
            if not succ:
                return None
            cur = succ[0]
            remaining += g[cur].length
        return None

    @staticmethod
    def _past_speeds(hist, others) -> np.ndarray:
        """Each observed vehicle's speed about 0.5 s ago (its history), for braking."""
        mask = hist.shape[1]
        k = max(mask - 6, 0)
        return np.array([float(np.hypot(*hist[i, k, 2:4])) for i in others])

    def _classify(self, pos_N2, head_N, vel_N2, v_N, path_P2, s_P, path_lanes, v_past=None, on_ring=False):
        """Leader on the ego's path, and predictions of the others (list of [T, 2] arrays)."""
        leader_gap, leader_v = None, 0.0
        preds, lanes_N = [], []
        for k in range(len(pos_N2)):
            loc = self.lane_graph.locate(pos_N2[k], float(head_N[k]), max_heading_error=np.pi / 3)
            lane_id = loc[0] if loc is not None and loc[2] < 2.5 else None
            lanes_N.append(lane_id)
            if on_ring and lane_id is not None and v_past is not None and self._entry_depth(lane_id):
                # On the ring we have the right of way: a car on an entry that is waiting
                # or braking is yielding to us (one that ignores us does not brake).
                # One that keeps coming will merge in: follow where it will be on our path
                # (and one already at the merge, waiting or not, sticks out into the ring).
                merge = self._merge_position(lane_id, loc[1], path_P2, s_P, path_lanes)
                yielding = v_N[k] < 2.5 or v_N[k] < v_past[k] - 0.4
                if merge is None:
                    if yielding:
                        continue
                else:
                    s_virtual, remaining = merge
                    if yielding and remaining > 6.0:
                        continue
                    if s_virtual > -(VEHICLE_LENGTH + 3.0):  # not clearly behind us: let it in
                        gap = s_virtual - VEHICLE_LENGTH
                        if leader_gap is None or gap < leader_gap:
                            leader_gap, leader_v = gap, float(v_N[k])
                    continue
            dist_P = np.linalg.norm(path_P2 - pos_N2[k], axis=1)
            j = int(np.argmin(dist_P))
            if (lane_id is None or lane_id not in path_lanes) and s_P[j] > 0.0 and (
                    (dist_P[j] < 2.6 and v_N[k] < 2.0) or dist_P[j] < 2.3):
                # A (nearly) stopped car on our path, or one part-way into our lane (cutting
                # in), whatever its lane: a leader.
                gap = float(s_P[j]) - VEHICLE_LENGTH
                if leader_gap is None or gap < leader_gap:
                    leader_gap, leader_v = gap, float(v_N[k]) if v_N[k] >= 2.0 else 0.0
            if lane_id is not None and lane_id in path_lanes:
                if s_P[j] > 0.0:
                    gap = float(s_P[j]) - VEHICLE_LENGTH
                    if leader_gap is None or gap < leader_gap:
                        leader_gap, leader_v = gap, float(v_N[k])
                continue  # on our path: a leader, or a follower that follows us
            if lane_id is not None and s_P[j] <= 1.0 and any(self._related(lane_id, p) for p in path_lanes):
                continue  # beside or behind us on a lane of our road or a fork of it
            v = float(v_N[k])
            fut = [pos_N2[k][None] + vel_N2[k][None] * self._times[:, None]]
            if lane_id is not None:
                s0 = loc[1]
                for pts, arc, _ in self._branches(lane_id):
                    for m in self.SPEED_MULTS:
                        d = s0 + m * v * self._times
                        fut.append(np.stack([np.interp(d, arc, pts[:, 0]), np.interp(d, arc, pts[:, 1])], 1))
                    if v < 6.0:  # a slow or waiting car may pull away: 2.5 m/s^2 up to 14 m/s
                        vt = np.minimum(v + 2.5 * self._times, 14.0)
                        d = s0 + np.cumsum(vt * DT_PRED)
                        fut.append(np.stack([np.interp(d, arc, pts[:, 0]), np.interp(d, arc, pts[:, 1])], 1))
            preds.append((np.stack(fut), v))
        return leader_gap, leader_v, preds, lanes_N

    def _first_conflict(self, path_P2, s_P, speed, preds) -> float | None:
        """Arclength along the path where "go" (accelerate along it) first meets a prediction."""
        if not preds:
            return None
        cfg = self.settings
        t = self._times
        v = np.minimum(speed + self.PLAN_ACC * t, cfg.desired_speed)
        d_T = np.cumsum(v * DT_PRED)
        ego_T2 = np.stack([np.interp(d_T, s_P, path_P2[:, 0]), np.interp(d_T, s_P, path_P2[:, 1])], 1)
        first = None
        ahead = path_P2[s_P > -2.0]
        for fut_BT2, v_o in preds:
            # Only a vehicle whose predicted paths actually come onto ours (not one on a
            # parallel or oncoming lane beside it) can meet us.
            flat = fut_BT2.reshape(-1, 2)
            d_near = np.linalg.norm(flat[:, None] - ahead[None], axis=-1).min(1)
            if d_near.min() > self.ON_PATH:
                continue
            radius = 3.0 + self.SPEED_CLEARANCE * v_o + 0.15 * t
            hit_BT = np.linalg.norm(fut_BT2 - ego_T2[None], axis=-1) < radius[None]
            if hit_BT.any():
                ti = int(np.nonzero(hit_BT.any(0))[0][0])
                s_c = float(d_T[ti])
                first = s_c if first is None else min(first, s_c)
        return first

    def _careful_lane_choice(self, info, pos_N2, vel_N2, v_N, lanes_N, speed, pose):
        """Lane change towards the target lanes with a time gap; else slow, and stop
        before the end of the lane (returns the lane change and a speed cap)."""
        lane_id = info.get("ego_lane")
        if lane_id is None:
            return LANE_KEEP, np.inf
        lane = self.lane_graph.lanes[lane_id]
        optional = False
        if self._prefer_inner(lane_id):
            # On the ring, pass the arms' entries on the inner lane: cars joining from an
            # arm merge into the outer lane, and one that ignores us cannot hit us there.
            direction, side_id, optional = LANE_LEFT, lane.left, True
        elif lane_id in self.direct_lanes or (lane_id in self._ring and self._prefer_inner(lane.right)):
            return LANE_KEEP, np.inf
        elif lane.left in self.direct_lanes:
            direction, side_id = LANE_LEFT, lane.left
        elif lane.right in self.direct_lanes:
            direction, side_id = LANE_RIGHT, lane.right
        else:
            return LANE_KEEP, np.inf
        side_chain = {side_id} | self._pred[side_id] | set(self.lane_graph.lanes[side_id].successors)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        s_left = lane.length - float(info.get("ego_lane_s") or 0.0)
        urgency = float(np.clip(s_left / 120.0, 0.5, 1.0))  # accept tighter gaps near the end
        ok = True
        for k in range(len(pos_N2)):
            dx, dy = pos_N2[k, 0] - pose[0], pos_N2[k, 1] - pose[1]
            x = c * dx + s * dy
            lat = -s * dx + c * dy
            if lanes_N[k] is not None:  # on the map: its lane says (curved roads fool offsets)
                in_side = lanes_N[k] in side_chain
            else:
                in_side = abs(lat - (1.0 if direction == LANE_LEFT else -1.0) * lane.width) < 1.2
            if not in_side:
                continue
            v_along = float(vel_N2[k, 0] * c + vel_N2[k, 1] * s)
            if x >= 0:  # ahead in the target lane
                need = 6.0 + max(0.0, speed - v_along) * 1.5
                if x - VEHICLE_LENGTH < need:
                    ok = False
            else:  # behind
                # It may not brake for us until we are in its lane: a time gap it cannot close.
                need = (8.0 + max(0.0, v_along - speed) * 3.5 + 0.5 * v_along) * urgency
                if -x - VEHICLE_LENGTH < need:
                    ok = False
        if ok:
            return direction, np.inf
        if optional:
            return LANE_KEEP, np.inf
        v_cap = float(np.sqrt(2.0 * 2.0 * max(s_left - 4.0, 0.0)))
        return LANE_KEEP, max(v_cap, 0.0)


MAP_DRIVERS: dict[str, tuple[type[RuleBasedDriver], DriverSettings]] = {
    "rdm": (RuleBasedDriver, RDM), "careful": (GapAcceptanceDriver, CAREFUL)}
"""The drivers that read the map (lane graph and mission): their class and settings."""


def map_driver(name: str, lane_graph: LaneGraph, mission: Mission) -> RuleBasedDriver:
    """Rule-based driver `name` (a `MAP_DRIVERS` key) on this lane graph and mission."""
    if name not in MAP_DRIVERS:
        raise ValueError(f"{name!r} is not a driver that reads the map; those are: {', '.join(MAP_DRIVERS)}")
    cls, settings = MAP_DRIVERS[name]
    return cls(lane_graph, mission, settings)
