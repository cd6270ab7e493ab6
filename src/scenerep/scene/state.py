"""The scene state s_t = [M_t; K_t] of Section III-A, built from backend vehicle states.

`SceneStateBuilder` keeps the kinematic history of every vehicle itself (simulators
rarely keep one usable) and, on request, assembles the four arrays of
`scenerep.scene.spaces`:

- motion_history [n+1, T_h, 5]: (x, y, vx, vy, heading) of the ego (row 0) and its n
  nearest neighbours within d_n (Euclidean, now; nearest first, ties by vehicle id),
  oldest step first and now last; vehicles seen for fewer than T_h steps are zero-padded
  at the front.
- candidate_routes [n+1, N_k, T_K, 3]: Algorithm 2 waypoints of each of those vehicles
  (`scenerep.scene.routes`); the ego's restricted to lanes leading to its target.
- the two int8 masks: 1 where an entry is real. Every padded entry is exactly zero.

All of it is in the ego-centric frame of the current step: ego at the origin, x forward
along the ego heading, y to its left, headings relative to the ego's (wrapped), velocities
rotated the same way. Past steps use the current ego frame too, so the history shows the
ego's own motion.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Set as AbstractSet

import numpy as np

from scenerep.scene.lane_graph import LaneGraph, wrap_to_pi
from scenerep.scene.routes import candidate_routes_batch
from scenerep.scene.spaces import (
    CANDIDATE_ROUTES,
    COORD_BOUND,
    MOTION_HISTORY,
    MOTION_MASK,
    ROUTE_MASK,
    StateConfig,
)
from scenerep.scene.world import VehicleStates

Pose = tuple[float, float, float]


def _rotation(heading: float) -> tuple[float, float]:
    return float(np.cos(heading)), float(np.sin(heading))


def to_ego_frame(
    points_N2: np.ndarray, headings_N: np.ndarray | None, ego_pose: Pose
) -> tuple[np.ndarray, np.ndarray | None]:
    """World points [..., 2] and headings [...] into the frame of `ego_pose` = (x, y, heading).

    x points along the ego heading, y to its left; headings become relative and wrapped.
    """
    x0, y0, h0 = ego_pose
    c, s = _rotation(h0)
    points = np.asarray(points_N2, dtype=np.float64)
    dx, dy = points[..., 0] - x0, points[..., 1] - y0
    local_N2 = np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)
    local_h = None if headings_N is None else wrap_to_pi(np.asarray(headings_N, dtype=np.float64) - h0)
    return local_N2, local_h


def from_ego_frame(
    points_N2: np.ndarray, headings_N: np.ndarray | None, ego_pose: Pose
) -> tuple[np.ndarray, np.ndarray | None]:
    """Inverse of `to_ego_frame`: ego-frame points and headings back to the world frame."""
    x0, y0, h0 = ego_pose
    c, s = _rotation(h0)
    points = np.asarray(points_N2, dtype=np.float64)
    u, v = points[..., 0], points[..., 1]
    world_N2 = np.stack([x0 + c * u - s * v, y0 + s * u + c * v], axis=-1)
    world_h = None if headings_N is None else wrap_to_pi(np.asarray(headings_N, dtype=np.float64) + h0)
    return world_N2, world_h


class SceneStateBuilder:
    """Per-vehicle history ring plus the ego-centric scene state of the current step."""

    def __init__(self, cfg: StateConfig) -> None:
        self.cfg = cfg
        self._history: dict[int, deque[list[float]]] = {}
        self._current: VehicleStates | None = None

    def reset(self) -> None:
        """Forget every vehicle (start of an episode)."""
        self._history = {}
        self._current = None

    def record(self, vehicles: VehicleStates) -> None:
        """Append this step's states; vehicles absent from `vehicles` are dropped."""
        ids = np.asarray(vehicles.ids).tolist()
        if len(set(ids)) != len(ids):
            raise ValueError("duplicate vehicle ids in one step")
        if not ids:
            raise ValueError("no vehicles: the ego (index 0) must always be present")
        rows = np.column_stack(
            [vehicles.position_N2, vehicles.velocity_N2, vehicles.heading_N]
        ).astype(np.float64).tolist()
        old, new = self._history, {}
        for vid, row in zip(ids, rows):
            ring = old.get(vid)
            if ring is None:
                ring = deque(maxlen=self.cfg.history_steps)
            ring.append(row)
            new[vid] = ring
        self._history = new
        self._current = VehicleStates(
            ids=np.asarray(ids, dtype=np.int64),
            position_N2=np.array(vehicles.position_N2, dtype=np.float64).reshape(-1, 2),
            velocity_N2=np.array(vehicles.velocity_N2, dtype=np.float64).reshape(-1, 2),
            heading_N=np.array(vehicles.heading_N, dtype=np.float64).reshape(-1),
            length_N=np.array(vehicles.length_N, dtype=np.float64).reshape(-1),
            width_N=np.array(vehicles.width_N, dtype=np.float64).reshape(-1),
        )

    def ego_world_pose(self) -> Pose:
        """(x, y, heading) of the ego now, world frame."""
        cur = self._require_current()
        return float(cur.position_N2[0, 0]), float(cur.position_N2[0, 1]), float(cur.heading_N[0])

    def current_vehicles(self) -> VehicleStates:
        """The vehicles of the last recorded step (ego at index 0), world frame."""
        return self._require_current()

    def observed_indices(self) -> np.ndarray:
        """Indices into the last `VehicleStates` of the observed rows: ego, then neighbours."""
        cur = self._require_current()
        offset_N2 = cur.position_N2[1:] - cur.position_N2[0]
        dist_N = np.hypot(offset_N2[:, 0], offset_N2[:, 1])
        near = np.flatnonzero(dist_N < self.cfg.neighbour_radius)
        near = near[np.lexsort((cur.ids[1:][near], dist_N[near]))][: self.cfg.n_neighbours]
        return np.concatenate([[0], near + 1]).astype(np.int64)

    def observation(
        self, graph: LaneGraph, ego_allowed_lanes: AbstractSet[str] | None
    ) -> dict[str, np.ndarray]:
        """The four arrays of `observation_space(cfg)` for the current step."""
        cfg = self.cfg
        cur = self._require_current()
        pose = self.ego_world_pose()
        rows = self.observed_indices()
        n1, t_h = cfg.n_neighbours + 1, cfg.history_steps

        # History: one array from the rings (zero rows pad the front and absent neighbours).
        ids = cur.ids.tolist()
        pad = [0.0] * 5
        flat: list[list[float]] = []
        len_V = np.zeros(n1, dtype=np.int64)
        for r, i in enumerate(rows.tolist()):
            ring = self._history[ids[i]]
            len_V[r] = len(ring)
            flat.extend([pad] * (t_h - len(ring)))
            flat.extend(ring)
        flat.extend([pad] * (t_h * (n1 - len(rows))))
        hist_VT5 = np.array(flat, dtype=np.float64).reshape(n1, t_h, 5)
        hmask_VT = np.arange(t_h)[None, :] >= (t_h - len_V)[:, None]
        # Ego frame: positions and headings by `to_ego_frame`, velocities rotated the same way.
        hist_VT5[..., :2], hist_VT5[..., 4] = to_ego_frame(hist_VT5[..., :2], hist_VT5[..., 4], pose)
        c, s = _rotation(pose[2])
        vx, vy = hist_VT5[..., 2].copy(), hist_VT5[..., 3].copy()
        hist_VT5[..., 2], hist_VT5[..., 3] = c * vx + s * vy, -s * vx + c * vy
        hist_VT5[~hmask_VT] = 0.0

        allowed = [ego_allowed_lanes] + [None] * (len(rows) - 1)
        world_VKT3, wmask_VKT = candidate_routes_batch(
            graph, cur.position_N2[rows], cur.heading_N[rows], cfg, allowed
        )
        routes_VKT3 = np.zeros((n1, cfg.num_routes, cfg.route_points, 3))
        rmask_VKT = np.zeros((n1, cfg.num_routes, cfg.route_points), dtype=bool)
        routes_VKT3[: len(rows), ..., :2], routes_VKT3[: len(rows), ..., 2] = to_ego_frame(
            world_VKT3[..., :2], world_VKT3[..., 2], pose
        )
        rmask_VKT[: len(rows)] = wmask_VKT
        routes_VKT3[~rmask_VKT] = 0.0

        return {
            MOTION_HISTORY: np.clip(hist_VT5, -COORD_BOUND, COORD_BOUND).astype(np.float32),
            MOTION_MASK: hmask_VT.astype(np.int8),
            CANDIDATE_ROUTES: np.clip(routes_VKT3, -COORD_BOUND, COORD_BOUND).astype(np.float32),
            ROUTE_MASK: rmask_VKT.astype(np.int8),
        }

    def _require_current(self) -> VehicleStates:
        if self._current is None:
            raise RuntimeError("record() must be called before observation()")
        return self._current
