"""Candidate route waypoints K^m_t: the paper's Algorithm 2 over a `LaneGraph`.

One implementation, shared by every backend. For a vehicle at `position_2` with
`heading` (world frame, radians):

1. Start nodes (Alg. 2 line 2): lane-graph nodes closer than d = `cfg.route_search_radius`
   (default 5 m: the own lane and the adjacent lanes, 3-3.5 m away, but not the lanes two
   over) whose lane heading differs from the vehicle heading by less than pi/2. Only the
   closest such node of each lane starts a search, not every node.
2. Origin: on each start lane, the point where the centre line's longitudinal offset in
   the vehicle's own frame crosses zero, i.e. the route's nearest point ahead of the
   vehicle (the foot of the perpendicular when the vehicle is aligned with the lane).
   A start lane lying wholly behind the vehicle gives no route (its successor, also within
   d, starts one), and a start lane lying wholly ahead is dropped when one of its
   predecessors is a start too (that predecessor's routes run through it): so two starts
   on one lane sequence cannot give two shifted copies of one route.
3. Depth-first search (Alg. 2 line 5) along `successors` until the lanes cover
   l = `cfg.route_length` = spacing * T_K metres past the origin (default 2 m * 10 = 20 m),
   or the map ends. With `allowed_lanes`, routes contain only those lanes: a successor
   outside it is not followed, and a route whose allowed lanes run out ends there, as at a
   map end (so the ego still sees its target lane when the lanes past it are not viable).
4. Resampling: T_K = `cfg.route_points` waypoints every `cfg.waypoint_spacing` metres of
   arclength along the route, the first at the origin. Waypoints past the end of the
   route are masked.
5. Forward filter (Alg. 2 line 7): a waypoint is kept only with positive longitudinal
   offset in the vehicle frame (the origin itself sits at offset 0); a route bending back
   behind the vehicle (a tight ring) is cut at its first backward waypoint, so masks are
   always a valid prefix. Routes with no waypoint left are dropped.
6. Intersection removal (Alg. 2 line 6): a route whose waypoints all lie within
   `DUPLICATE_TOL` of another route's, over the waypoints both have, is the same path
   (e.g. a fork whose branches part beyond the horizon); the one with more valid
   waypoints is kept. Branches that do part within the horizon are all kept: which
   branch a vehicle will take is the intention the encoder is meant to see.
7. Ordering: by the distance from the vehicle to the route origin (its lateral offset
   when aligned: own lane first, then adjacent lanes); ties within `ORDER_TIE_TOL` go to
   the route with more valid waypoints, then to search order (graph lane order, then the
   order of `successors`). The first N_k = `cfg.num_routes` are returned; missing routes
   are masked, never duplicated.

Waypoints come back in the world frame as (x, y, heading wrapped to [-pi, pi]) with every
masked entry exactly zero. Per-lane arclengths, a flat copy of all centre lines and a
grid of nodes (per search radius) are computed once per graph and cached (lane graphs are treated as
immutable); `candidate_routes_batch` serves several vehicles with one pass of numpy.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from scenerep.scene.lane_graph import LaneGraph, wrap_to_pi
from scenerep.scene.spaces import StateConfig

#: Two routes are the same path if all waypoints they share are closer than this (m).
DUPLICATE_TOL = 0.5
#: Origin distances (m) closer than this count as tied in the route ordering.
ORDER_TIE_TOL = 0.01
#: Cap on lanes per route, a guard against zero-length lanes in a cycle.
MAX_ROUTE_LANES = 64
#: Gap (m) between lanes in the flat arclength coordinate, so interpolation never blends lanes.
_LANE_GAP = 1.0


@dataclass(frozen=True)
class _RouteIndex:
    """Flat, precomputed view of a lane graph for route search; node arrays are over Q."""

    lane_ids: tuple[str, ...]
    index_of: dict[str, int]
    x_Q: np.ndarray
    y_Q: np.ndarray
    x_list: list[float]  # the same as Python floats, for the per-start walk
    y_list: list[float]
    s_list: list[float]
    cos_Q: np.ndarray  # unit direction of the lane at each node
    sin_Q: np.ndarray
    heading_unwrapped_Q: np.ndarray  # unwrapped along each lane, for interpolation
    lane_Q: np.ndarray  # lane index of each node
    s_Q: np.ndarray  # arclength of each node along its own lane
    flat_s_Q: np.ndarray  # s_Q shifted per lane into one increasing coordinate
    first_L: np.ndarray  # index in Q of each lane's first node
    count_L: np.ndarray  # nodes per lane
    first_list: list[int]  # first_L and count_L as Python ints, for the per-start walk
    count_list: list[int]
    flat_start_L: list[float]  # flat coordinate of each lane's s = 0
    length_L: list[float]
    successors_L: tuple[tuple[int, ...], ...]
    predecessors_L: tuple[frozenset[int], ...]
    grids: dict[float, dict[tuple[int, int], np.ndarray]]  # radius -> cell -> nodes near it
    allowed_cache: dict[frozenset, tuple[set[int], np.ndarray]]  # see `allowed`

    @classmethod
    def build(cls, graph: LaneGraph) -> _RouteIndex:
        """Flatten every lane of `graph` once."""
        lane_ids = tuple(graph.lanes)
        index_of = {lane_id: k for k, lane_id in enumerate(lane_ids)}
        pts, hdg, unw, owner, s_all, flat_s = [], [], [], [], [], []
        first, count, flat_start, length = [], [], [], []
        cursor, offset = 0, 0.0
        for k, lane_id in enumerate(lane_ids):
            lane = graph.lanes[lane_id]
            n = len(lane.centerline_P2)
            s_P = lane.arclength_P
            pts.append(np.asarray(lane.centerline_P2, dtype=np.float64))
            hdg.append(np.asarray(wrap_to_pi(lane.heading_P), dtype=np.float64))
            unw.append(np.unwrap(np.asarray(lane.heading_P, dtype=np.float64)))
            owner.append(np.full(n, k))
            s_all.append(s_P)
            flat_s.append(s_P + offset)
            first.append(cursor)
            count.append(n)
            flat_start.append(offset)
            length.append(float(s_P[-1]))
            cursor += n
            offset += float(s_P[-1]) + _LANE_GAP
        points_Q2 = np.concatenate(pts)
        heading_Q = np.concatenate(hdg)
        predecessors: list[set[int]] = [set() for _ in lane_ids]
        successors = []
        for k, lane_id in enumerate(lane_ids):
            succ = tuple(index_of[x] for x in graph.lanes[lane_id].successors)
            successors.append(succ)
            for j in succ:
                predecessors[j].add(k)
        return cls(
            lane_ids=lane_ids,
            index_of=index_of,
            x_Q=np.ascontiguousarray(points_Q2[:, 0]),
            y_Q=np.ascontiguousarray(points_Q2[:, 1]),
            x_list=points_Q2[:, 0].tolist(),
            y_list=points_Q2[:, 1].tolist(),
            s_list=np.concatenate(s_all).tolist(),
            cos_Q=np.cos(heading_Q),
            sin_Q=np.sin(heading_Q),
            heading_unwrapped_Q=np.concatenate(unw),
            lane_Q=np.concatenate(owner),
            s_Q=np.concatenate(s_all),
            flat_s_Q=np.concatenate(flat_s),
            first_L=np.asarray(first),
            count_L=np.asarray(count),
            first_list=[int(i) for i in first],
            count_list=[int(n) for n in count],
            flat_start_L=flat_start,
            length_L=length,
            successors_L=tuple(successors),
            predecessors_L=tuple(frozenset(p) for p in predecessors),
            grids={},
            allowed_cache={},
        )

    def allowed(self, lanes: AbstractSet[str]) -> tuple[set[int], np.ndarray]:
        """Lane indices of the lane ids `lanes`, as a set and as a [L] bool row; cached for
        frozensets (the ego's viable lanes are one frozenset for a whole episode)."""
        key = lanes if isinstance(lanes, frozenset) else None
        hit = self.allowed_cache.get(key) if key is not None else None
        if hit is None:
            ids = {self.index_of[i] for i in lanes if i in self.index_of}
            row_L = np.zeros(len(self.lane_ids), dtype=bool)
            row_L[list(ids)] = True
            hit = (ids, row_L)
            if key is not None:
                if len(self.allowed_cache) > 64:
                    self.allowed_cache.clear()
                self.allowed_cache[key] = hit
        return hit

    def grid(self, radius: float) -> dict[tuple[int, int], np.ndarray]:
        """Cells of side `radius`, each listing the nodes of its 3 x 3 neighbourhood: every
        node closer than `radius` to a point is listed under that point's cell."""
        cells = self.grids.get(radius)
        if cells is None:
            cx_Q = np.floor(self.x_Q / radius).astype(np.int64)
            cy_Q = np.floor(self.y_Q / radius).astype(np.int64)
            keys, nodes = [], []
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    keys.append(np.stack([cx_Q + dx, cy_Q + dy], 1))
                    nodes.append(np.arange(len(cx_Q)))
            keys_K2, nodes_K = np.concatenate(keys), np.concatenate(nodes)
            uniq_U2, owner_K = np.unique(keys_K2, axis=0, return_inverse=True)
            order = np.argsort(owner_K.reshape(-1), kind="stable")
            bounds = np.searchsorted(owner_K.reshape(-1)[order], np.arange(len(uniq_U2) + 1))
            cells = {
                (int(c[0]), int(c[1])): np.sort(nodes_K[order[bounds[u] : bounds[u + 1]]])
                for u, c in enumerate(uniq_U2)
            }
            self.grids[radius] = cells
        return cells


_INDEX_CACHE: dict[int, tuple[weakref.ref, _RouteIndex]] = {}
_NO_NODES = np.zeros(0, dtype=np.int64)


def route_index(graph: LaneGraph) -> _RouteIndex:
    """The precomputed index of `graph`, built on first use and cached while it lives."""
    hit = _INDEX_CACHE.get(id(graph))
    if hit is not None and hit[0]() is graph:
        return hit[1]
    for key in [k for k, (ref, _) in _INDEX_CACHE.items() if ref() is None]:
        del _INDEX_CACHE[key]
    index = _RouteIndex.build(graph)
    _INDEX_CACHE[id(graph)] = (weakref.ref(graph), index)
    return index


class _Start(NamedTuple):
    """A start lane of one vehicle with the route origin on it (Alg. 2 lines 2-3).
    (A named tuple: a dozen are made per step, and a frozen dataclass costs more.)"""

    vehicle: int
    lane: int
    s: float  # arclength of the origin along the lane
    distance: float  # from the vehicle to the origin
    at_lane_start: bool  # the whole lane lies ahead of the vehicle


def _start_nodes(
    index: _RouteIndex,
    x_V: np.ndarray,
    y_V: np.ndarray,
    cos_V: np.ndarray,
    sin_V: np.ndarray,
    radius: float,
    allowed_VL: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vehicle, lane, node) of each lane's closest heading-compatible node within `radius`."""
    cells = index.grid(radius)
    found = [
        cells.get((math.floor(x / radius), math.floor(y / radius)), _NO_NODES)
        for x, y in zip(x_V.tolist(), y_V.tolist())
    ]
    q_P = np.concatenate(found)
    v_P = np.repeat(np.arange(len(found)), [len(f) for f in found])
    dx_P, dy_P = index.x_Q[q_P] - x_V[v_P], index.y_Q[q_P] - y_V[v_P]
    d2_P = dx_P * dx_P + dy_P * dy_P
    lane_P = index.lane_Q[q_P]
    # |lane heading - vehicle heading| < pi/2  <=>  their unit vectors have a positive dot product
    keep = (d2_P < radius * radius) & (index.cos_Q[q_P] * cos_V[v_P] + index.sin_Q[q_P] * sin_V[v_P] > 0.0)
    if allowed_VL is not None:
        keep &= allowed_VL[v_P, lane_P]
    q_P, v_P, lane_P, d2_P = q_P[keep], v_P[keep], lane_P[keep], d2_P[keep]
    group_P = v_P * len(index.lane_ids) + lane_P
    order = np.argsort(group_P * (4.0 * radius * radius) + d2_P, kind="stable")  # by group, then distance
    group_P = group_P[order]
    first = np.ones(len(group_P), dtype=bool)
    first[1:] = group_P[1:] != group_P[:-1]
    pick = order[first]
    return v_P[pick], lane_P[pick], q_P[pick]


def _origin(
    index: _RouteIndex, vehicle: int, lane: int, q: int, x: float, y: float, cos_h: float, sin_h: float
) -> _Start | None:
    """Where the lane's longitudinal offset in the vehicle frame crosses zero next to node `q`.

    Walks back from `q` while nodes are ahead, or forward while they are behind (a node or
    two for a vehicle aligned with the lane). None: the lane lies wholly behind the vehicle.
    """
    xs, ys, ss = index.x_list, index.y_list, index.s_list
    lo = index.first_list[lane]
    hi = lo + index.count_list[lane] - 1
    # Offsets written out inline (no helper call): this runs for every start, every step.
    if (xs[q] - x) * cos_h + (ys[q] - y) * sin_h > 0.0:
        j = q
        while j > lo and (xs[j - 1] - x) * cos_h + (ys[j - 1] - y) * sin_h > 0.0:
            j -= 1
        if j == lo:
            return _Start(vehicle, lane, ss[lo], math.hypot(xs[lo] - x, ys[lo] - y), True)
    else:
        j = q + 1
        while j <= hi and (xs[j] - x) * cos_h + (ys[j] - y) * sin_h <= 0.0:
            j += 1
        if j > hi:
            return None
    off_a = (xs[j - 1] - x) * cos_h + (ys[j - 1] - y) * sin_h  # <= 0
    off_b = (xs[j] - x) * cos_h + (ys[j] - y) * sin_h  # > 0
    t = -off_a / (off_b - off_a)
    px, py = xs[j - 1] + t * (xs[j] - xs[j - 1]), ys[j - 1] + t * (ys[j] - ys[j - 1])
    s = ss[j - 1] + t * (ss[j] - ss[j - 1])
    return _Start(vehicle, lane, s, math.hypot(px - x, py - y), False)


def _depth_first(
    index: _RouteIndex, lane: int, s: float, length: float, allowed: set[int] | None
) -> list[tuple[int, ...]]:
    """Lane sequences from (`lane`, `s`) covering `length` metres (or up to a map end)."""
    routes: list[tuple[int, ...]] = []
    stack = [((lane,), s + length - index.length_L[lane])]
    while stack:
        lanes, remaining = stack.pop()
        if remaining <= 0.0 or len(lanes) >= MAX_ROUTE_LANES:
            routes.append(lanes)
            continue
        succ = [k for k in index.successors_L[lanes[-1]] if allowed is None or k in allowed]
        if not succ:
            routes.append(lanes)  # map end, or end of the allowed lanes
            continue
        for k in reversed(succ):  # so they pop in `successors` order
            stack.append((lanes + (k,), remaining - index.length_L[k]))
    return routes


def _sample(
    index: _RouteIndex, r0_R: list[float], routes: list[tuple[int, ...]], spacing: float, points: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """x, y, unwrapped heading [R, T] every `spacing` m from each origin, and in-route mask."""
    seg_end, seg_start, seg_flat, total_R, base_R = [], [], [], [], []
    base = 0.0
    for lanes in routes:
        cum = 0.0
        for k in lanes:
            seg_start.append(base + cum)
            seg_flat.append(index.flat_start_L[k])
            cum += index.length_L[k]
            seg_end.append(base + cum)
        total_R.append(cum)
        base_R.append(base)
        base += cum + 1.0e6  # keep routes apart in the search coordinate
    r_RT = np.asarray(r0_R)[:, None] + spacing * np.arange(points)[None, :]
    in_route_RT = r_RT <= np.asarray(total_R)[:, None] + 1e-9
    key_RT = np.asarray(base_R)[:, None] + r_RT
    seg_RT = np.minimum(np.searchsorted(np.asarray(seg_end), key_RT, side="left"), len(seg_end) - 1)
    flat_RT = np.asarray(seg_flat)[seg_RT] + (key_RT - np.asarray(seg_start)[seg_RT])
    xp = index.flat_s_Q
    x_RT = np.interp(flat_RT, xp, index.x_Q)
    y_RT = np.interp(flat_RT, xp, index.y_Q)
    h_RT = np.interp(flat_RT, xp, index.heading_unwrapped_Q)
    return x_RT, y_RT, h_RT, in_route_RT


def _order_and_dedupe(
    v_R: np.ndarray,
    distance_R: np.ndarray,
    x_RT: np.ndarray,
    y_RT: np.ndarray,
    mask_RT: np.ndarray,
    keep: int,
) -> list[tuple[int, int, int]]:
    """(vehicle, slot, route) of the routes returned: sorted, same paths removed."""
    valid_R = mask_RT.sum(axis=1)
    order = np.lexsort((np.arange(len(v_R)), -valid_R, np.round(distance_R / ORDER_TIE_TOL), v_R))
    # Compare routes of the same vehicle only, pairwise (all pairs at once: R is small).
    same_v_RR = v_R[:, None] == v_R[None, :]
    dx_RRT = x_RT[:, None] - x_RT[None]
    dy_RRT = y_RT[:, None] - y_RT[None]
    apart_RRT = (dx_RRT * dx_RRT + dy_RRT * dy_RRT >= DUPLICATE_TOL * DUPLICATE_TOL) & mask_RT[:, None] & mask_RT[None]
    same_RR = same_v_RR & ~apart_RRT.any(axis=2)
    valid, same, vehicles = valid_R.tolist(), same_RR.tolist(), v_R.tolist()
    kept: dict[int, list[int]] = {}
    for r in order.tolist():
        if valid[r] == 0:
            continue
        mine = kept.setdefault(vehicles[r], [])
        twin = next((i for i, k in enumerate(mine) if same[r][k]), None)
        if twin is None:
            mine.append(r)
        elif valid[r] > valid[mine[twin]]:
            mine[twin] = r
    return [(v, slot, r) for v, mine in kept.items() for slot, r in enumerate(mine[:keep])]


def candidate_routes_batch(
    graph: LaneGraph,
    positions_V2: np.ndarray,
    headings_V: np.ndarray,
    cfg: StateConfig,
    allowed_lanes_V: Sequence[AbstractSet[str] | None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Candidate routes of V vehicles at once (Algorithm 2), world frame.

    Returns waypoints `[V, N_k, T_K, 3]` float64 (x, y, heading in [-pi, pi]) and a mask
    `[V, N_k, T_K]` bool; masked entries are zero. `allowed_lanes_V[v]` restricts vehicle
    v's routes to those lanes (the ego: lanes from which its target is reachable); None
    (for one vehicle or for all) allows every lane.
    """
    index = route_index(graph)
    xy_V2 = np.asarray(positions_V2, dtype=np.float64).reshape(-1, 2)
    h_V = np.asarray(headings_V, dtype=np.float64).reshape(-1)
    n_v, n_k, t_k = len(h_V), cfg.num_routes, cfg.route_points
    routes_VKT3 = np.zeros((n_v, n_k, t_k, 3))
    mask_VKT = np.zeros((n_v, n_k, t_k), dtype=bool)
    if n_v == 0:
        return routes_VKT3, mask_VKT
    x_V, y_V = np.ascontiguousarray(xy_V2[:, 0]), np.ascontiguousarray(xy_V2[:, 1])
    cos_V, sin_V = np.cos(h_V), np.sin(h_V)
    allowed_V: list[set[int] | None] = [None] * n_v
    allowed_VL = None
    if allowed_lanes_V is not None and any(a is not None for a in allowed_lanes_V):
        allowed_VL = np.ones((n_v, len(index.lane_ids)), dtype=bool)
        for v, lanes in enumerate(allowed_lanes_V):
            if lanes is not None:
                allowed_V[v], allowed_VL[v] = index.allowed(lanes)

    v_S, lane_S, q_S = _start_nodes(index, x_V, y_V, cos_V, sin_V, cfg.route_search_radius, allowed_VL)
    if len(q_S) == 0:
        return routes_VKT3, mask_VKT
    xs, ys, cs, ss = x_V.tolist(), y_V.tolist(), cos_V.tolist(), sin_V.tolist()
    origins = {}
    for v, k, q in zip(v_S.tolist(), lane_S.tolist(), q_S.tolist()):
        start = _origin(index, v, k, q, xs[v], ys[v], cs[v], ss[v])
        if start is not None:  # else the lane lies wholly behind the vehicle
            origins[v, k] = start
    v_R, r0_R, dist_R, routes = [], [], [], []
    for (v, k), start in origins.items():
        if start.at_lane_start and any((v, p) in origins for p in index.predecessors_L[k]):
            continue  # a predecessor's routes already run through this lane
        for lanes in _depth_first(index, k, start.s, cfg.route_length, allowed_V[v]):
            v_R.append(v)
            r0_R.append(start.s)
            dist_R.append(start.distance)
            routes.append(lanes)
    if not routes:
        return routes_VKT3, mask_VKT

    x_RT, y_RT, h_RT, in_route_RT = _sample(index, r0_R, routes, cfg.waypoint_spacing, t_k)
    v_R = np.asarray(v_R)
    cos_R1, sin_R1 = cos_V[v_R][:, None], sin_V[v_R][:, None]
    forward_RT = (x_RT - x_V[v_R][:, None]) * cos_R1 + (y_RT - y_V[v_R][:, None]) * sin_R1 > 0.0
    forward_RT[:, 0] = True  # the origin itself, at offset 0 by construction
    mask_RT = np.logical_and.accumulate(in_route_RT & forward_RT, axis=1)

    picks = _order_and_dedupe(v_R, np.asarray(dist_R), x_RT, y_RT, mask_RT, n_k)
    if picks:
        v_K, slot_K, r_K = (np.asarray(a) for a in zip(*picks))
        routes_VKT3[v_K, slot_K] = np.stack([x_RT[r_K], y_RT[r_K], wrap_to_pi(h_RT[r_K])], axis=-1)
        mask_VKT[v_K, slot_K] = mask_RT[r_K]
        routes_VKT3[~mask_VKT] = 0.0
    return routes_VKT3, mask_VKT


def candidate_routes(
    graph: LaneGraph,
    position_2: np.ndarray,
    heading: float,
    cfg: StateConfig,
    allowed_lanes: AbstractSet[str] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Candidate routes of one vehicle (Algorithm 2), world frame.

    Returns waypoints `[N_k, T_K, 3]` float64 (x, y, heading in [-pi, pi]) and a mask
    `[N_k, T_K]` bool; masked entries are zero. `allowed_lanes` restricts the routes to
    those lanes (the ego: lanes from which its target is reachable); None allows all.
    """
    routes_VKT3, mask_VKT = candidate_routes_batch(
        graph, np.asarray(position_2, dtype=np.float64)[None, :2], np.asarray([heading]), cfg, [allowed_lanes]
    )
    return routes_VKT3[0], mask_VKT[0]
