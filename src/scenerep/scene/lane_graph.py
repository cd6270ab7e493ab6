"""Backend-neutral lane graph: the HD map that Algorithm 2 and the outcome module search.

Every backend turns its road network into this structure once per scenario. All
coordinates are in a right-handed world frame (x east, y north, headings counter-clockwise
from +x, radians), whatever convention the simulator itself uses.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def wrap_to_pi(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class Lane:
    """One lane: a centre line sampled densely, and its neighbours in the graph.

    `centerline_P2` is sampled at roughly `LaneGraph.spacing` metres; `heading_P` is the
    wrapped heading of the centre line at each sample.
    """

    id: str
    centerline_P2: np.ndarray
    heading_P: np.ndarray
    successors: tuple[str, ...] = ()
    left: str | None = None
    right: str | None = None
    width: float = 3.2
    arclength_P: np.ndarray = field(init=False, repr=False, compare=False)
    """Arclength of each centre-line sample from the lane's start (computed once)."""
    length: float = field(init=False, repr=False, compare=False)
    """Length of the centre line (computed once)."""

    def __post_init__(self) -> None:
        d = np.diff(np.asarray(self.centerline_P2, dtype=np.float64), axis=0)
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(d[:, 0], d[:, 1]))])
        object.__setattr__(self, "arclength_P", arc)
        object.__setattr__(self, "length", float(arc[-1]))


@dataclass(eq=False)
class LaneGraph:
    """Lanes by id, with successor (driving on) and left/right (changing lane) links.

    Compared and hashed by identity (`eq=False`), so caches may key on a graph.
    """

    lanes: dict[str, Lane]
    spacing: float = 1.0
    _points_Q2: np.ndarray = field(init=False, repr=False)
    _point_lane_Q: np.ndarray = field(init=False, repr=False)
    _point_index_Q: np.ndarray = field(init=False, repr=False)
    _lane_ids: list[str] = field(init=False, repr=False)
    _heading_Q: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for lane in self.lanes.values():
            for other in (*lane.successors, lane.left, lane.right):
                if other is not None and other not in self.lanes:
                    raise ValueError(f"lane {lane.id!r} links to unknown lane {other!r}")
        self._lane_ids = list(self.lanes)
        pts, owner, idx = [], [], []
        for k, lane_id in enumerate(self._lane_ids):
            lane = self.lanes[lane_id]
            pts.append(lane.centerline_P2)
            owner.append(np.full(len(lane.centerline_P2), k))
            idx.append(np.arange(len(lane.centerline_P2)))
        self._points_Q2 = np.concatenate(pts).astype(np.float64)
        self._point_lane_Q = np.concatenate(owner)
        self._point_index_Q = np.concatenate(idx)
        self._heading_Q = np.concatenate([self.lanes[i].heading_P for i in self._lane_ids]).astype(np.float64)

    # ------------------------------------------------------------------ queries
    def locate(
        self, xy: np.ndarray, heading: float | None = None, max_heading_error: float = np.pi / 2
    ) -> tuple[str, float, float] | None:
        """Closest lane to a pose: (lane id, arclength s, distance to centre line).

        With a heading, lanes whose direction differs by more than `max_heading_error` are
        skipped, so a car in a junction is matched to the movement it is making.
        """
        d_Q = np.hypot(*(self._points_Q2 - np.asarray(xy)[None]).T)
        if heading is not None:
            bad = np.abs(wrap_to_pi(self._heading_Q - heading)) > max_heading_error
            d_Q = np.where(bad, np.inf, d_Q)
        q = int(np.argmin(d_Q))
        if not np.isfinite(d_Q[q]):
            return None
        lane = self.lanes[self._lane_ids[self._point_lane_Q[q]]]
        i = int(self._point_index_Q[q])
        return lane.id, float(lane.arclength_P[i]), float(d_Q[q])

    def can_reach(self, targets: set[str], with_lane_changes: bool = True) -> set[str]:
        """Every lane from which one of `targets` can be reached by driving on (and
        changing lane, if allowed): the viable lanes of a mission."""
        reverse: dict[str, set[str]] = {i: set() for i in self.lanes}
        for lane in self.lanes.values():
            links = list(lane.successors)
            if with_lane_changes:
                links += [x for x in (lane.left, lane.right) if x is not None]
            for nxt in links:
                reverse[nxt].add(lane.id)
        seen = set(targets)
        frontier = list(targets)
        while frontier:
            cur = frontier.pop()
            for prev in reverse[cur]:
                if prev not in seen:
                    seen.add(prev)
                    frontier.append(prev)
        return seen


def polyline(points_P2: np.ndarray, spacing: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Resample a polyline at `spacing` metres; return points and wrapped headings."""
    points_P2 = np.asarray(points_P2, dtype=np.float64)
    d = np.hypot(*np.diff(points_P2, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(d)])
    n = max(int(np.ceil(s[-1] / spacing)), 1) + 1
    s_new = np.linspace(0.0, s[-1], n)
    out = np.stack([np.interp(s_new, s, points_P2[:, 0]), np.interp(s_new, s, points_P2[:, 1])], 1)
    diff = np.diff(out, axis=0)
    heading = np.arctan2(diff[:, 1], diff[:, 0])
    heading = np.concatenate([heading, heading[-1:]])
    return out, wrap_to_pi(heading)
