"""Rule-based drivers that output the hybrid action from the scene state.

`rdm` is the paper's baseline 4: the traffic's own behaviour model (IDM car following,
MOBIL-style lane choice along the route, yielding to predicted conflicts over the traffic's
3 s look-ahead) with deterministic settings and no imperfection. `careful` is our
scripted gap-acceptance driver, used to show the scenarios are solvable: it predicts
other vehicles along their candidate routes, accepts a gap only if its whole path through
the conflict stays clear for longer, and does not stop inside a crossing once committed.

Both read only the observation (ego-centric, so they run unchanged on every backend) plus
the lane graph and mission, which any driver with a map has.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenerep.backends.base import Mission
from scenerep.envs.action import LANE_KEEP, LANE_LEFT, LANE_RIGHT, V_MAX, encode_action
from scenerep.scene.lane_graph import LaneGraph
from scenerep.scene.spaces import CANDIDATE_ROUTES, MOTION_HISTORY, MOTION_MASK, ROUTE_MASK


@dataclass(frozen=True)
class DriverSettings:
    """Behaviour parameters of a rule-based driver."""

    desired_speed: float = V_MAX
    time_headway: float = 1.5  # IDM T (s)
    jam_gap: float = 2.0  # IDM s0 (m), bumper to bumper
    max_acc: float = 3.0  # IDM a
    comfort_dec: float = 5.0  # IDM b
    conflict_horizon: float = 3.0  # s: look-ahead for junction conflicts
    conflict_radius: float = 4.0  # m: two predicted positions closer than this conflict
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
        hist = obs[MOTION_HISTORY]
        valid = obs[MOTION_MASK][:, -1].astype(bool)
        speed = float(np.hypot(*hist[0, -1, 2:4]))
        path_P2 = self._own_path(obs, speed)
        others = [i for i in range(1, len(valid)) if valid[i]]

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


class GapAcceptanceDriver(RuleBasedDriver):
    """The `careful` driver: plans "go now" against every other vehicle's predicted path.

    Its path is read from the map (lanes leading to the target, 60 m ahead). It goes if
    accelerating along that path keeps clear of every predicted vehicle over the
    look-ahead; else it stops short of the first place the plan would meet one. Once it
    is inside a crossing it goes on (stopping there is what gets cars hit).
    """

    PATH_LENGTH = 60.0
    MARGIN = 4.0  # m: stop this far before a predicted conflict

    def act(self, obs: dict[str, np.ndarray], info: dict) -> np.ndarray:
        cfg = self.settings
        hist = obs[MOTION_HISTORY]
        valid = obs[MOTION_MASK][:, -1].astype(bool)
        speed = float(np.hypot(*hist[0, -1, 2:4]))
        others = [i for i in range(1, len(valid)) if valid[i]]
        path_P2 = self._map_path(info)
        if path_P2 is None:
            path_P2 = self._own_path(obs, speed)
        acc = self._idm(speed, cfg.desired_speed, *self._leader(obs, others, path_P2))
        s_conflict = self._first_conflict(obs, others, path_P2, speed)
        if s_conflict is not None and not self._inside_crossing(obs, others, path_P2, s_conflict):
            room = s_conflict - self.MARGIN
            v_stop = float(np.sqrt(2.0 * cfg.comfort_dec * 0.5 * max(room, 0.0)))
            acc = min(acc, (v_stop - speed) / 0.6)
        target = float(np.clip(speed + 0.6 * acc, 0.0, cfg.desired_speed))
        return encode_action(target, self._lane_choice(obs, others, info))

    def _map_path(self, info) -> np.ndarray | None:
        """The ego's path along the map's lanes towards the target, in the ego frame."""
        from scenerep.scene.state import to_ego_frame

        lane_id, s0 = info.get("ego_lane"), info.get("ego_lane_s")
        if lane_id is None or s0 is None:
            return None
        pts, length = [], 0.0
        cur, s_start = lane_id, s0
        while cur is not None and length < self.PATH_LENGTH:
            lane = self.lane_graph.lanes[cur]
            arc = lane.arclength_P
            keep = arc >= s_start
            seg = lane.centerline_P2[keep]
            pts.append(seg)
            length += arc[-1] - s_start
            nxt = [k for k in lane.successors if k in self.direct_lanes] or [
                k for k in lane.successors if k in self.viable_lanes]
            cur, s_start = (nxt[0], 0.0) if nxt else (None, 0.0)
        world = np.concatenate(pts) if pts else None
        if world is None or len(world) < 2:
            return None
        local, _ = to_ego_frame(world, None, tuple(info["ego_pose"]))
        return np.vstack([[0.0, 0.0], local])

    def _go_plan(self, path_P2, speed, times_T) -> tuple[np.ndarray, np.ndarray]:
        """Ego positions and arclengths if it accelerates along its path from now."""
        cfg = self.settings
        v = np.minimum(speed + cfg.max_acc * times_T, cfg.desired_speed)
        d = np.cumsum(v * DT_PRED)
        seg = np.hypot(*np.diff(path_P2, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        out = np.stack([np.interp(d, s, path_P2[:, 0]), np.interp(d, s, path_P2[:, 1])], 1)
        beyond = d > s[-1]
        if beyond.any():
            u = (path_P2[-1] - path_P2[-2]) / max(seg[-1], 1e-6)
            out[beyond] = path_P2[-1] + u * (d[beyond] - s[-1])[:, None]
        return out, d

    def _first_conflict(self, obs, others, path_P2, speed) -> float | None:
        """Arclength along the path where going now would first meet another vehicle."""
        cfg = self.settings
        if not others:
            return None
        times = np.arange(DT_PRED, cfg.conflict_horizon + 1e-9, DT_PRED)
        ego_T2, d_T = self._go_plan(path_P2, speed, times)
        hist = obs[MOTION_HISTORY]
        first = None
        for i in others:
            p = hist[i, -1, :2].astype(np.float64)
            rel_heading = abs((hist[i, -1, 4] + np.pi) % (2 * np.pi) - np.pi)
            _, lat = self._project(path_P2, p[None])
            if rel_heading < np.pi / 6 and lat[0] < 5.0:
                continue  # same or next lane, same direction: car following and lane-change gaps
            fut_T2 = self._predict(obs, i, times)
            radius = cfg.conflict_radius + 0.25 * times  # uncertainty grows with time
            hit = np.nonzero(np.linalg.norm(fut_T2 - ego_T2, axis=1) < radius)[0]
            if len(hit):
                # where on our path it would be: the path point nearest its predicted spot
                s_hit, _ = self._project(path_P2, fut_T2[hit[:1]])
                s_c = float(min(s_hit[0], d_T[hit[0]]))
                first = s_c if first is None else min(first, s_c)
        return first

    def _inside_crossing(self, obs, others, path_P2, s_conflict) -> bool:
        """Committed: moving, and already so close to the conflict that stopping would
        leave us in it."""
        speed = float(np.hypot(*obs[MOTION_HISTORY][0, -1, 2:4]))
        stopping = speed * speed / (2.0 * self.settings.comfort_dec)
        return speed > 3.0 and s_conflict - self.MARGIN < stopping * 0.5
