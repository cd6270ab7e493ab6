"""Algorithm 2 (candidate route waypoints) on small hand-built lane graphs."""

from __future__ import annotations

import numpy as np
import pytest

from scenerep.scene.lane_graph import Lane, LaneGraph, polyline, wrap_to_pi
from scenerep.scene.routes import candidate_routes, candidate_routes_batch
from scenerep.scene.spaces import StateConfig

CFG = StateConfig()  # d = 5 m, T_K = 10, spacing 2 m, N_k = 2


def make_lane(lane_id: str, points, successors=(), **kw) -> Lane:
    pts_P2, heading_P = polyline(np.asarray(points, dtype=float), 1.0)
    return Lane(lane_id, pts_P2, heading_P, tuple(successors), **kw)


def arc(cx: float, cy: float, r: float, a0: float, a1: float, n: int = 60) -> np.ndarray:
    """Points on a circle, counter-clockwise from angle a0 to a1."""
    a = np.linspace(a0, a1, n)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], 1)


def forward_offsets(routes_KT3, mask_KT, xy, heading):
    """Longitudinal offsets of the valid waypoints in the vehicle frame."""
    f = np.array([np.cos(heading), np.sin(heading)])
    return ((routes_KT3[..., :2] - xy) @ f)[mask_KT]


# --------------------------------------------------------------------------- straight road
@pytest.mark.parametrize("theta", [0.0, 0.7, np.pi - 0.01, -2.5])
def test_straight_road_one_route_evenly_spaced(theta):
    """One lane, any world heading: one route from the vehicle's foot point, 2 m apart."""
    u = np.array([np.cos(theta), np.sin(theta)])
    n = np.array([-u[1], u[0]])
    graph = LaneGraph({"a": make_lane("a", [0 * u, 100 * u])})
    xy = 10 * u + 0.4 * n  # 0.4 m left of the centre line
    routes, mask = candidate_routes(graph, xy, theta, CFG)
    assert routes.shape == (2, 10, 3) and routes.dtype == np.float64 and mask.dtype == bool
    assert mask[0].all() and not mask[1].any() and np.all(routes[1] == 0.0)
    expected = (10 + 2 * np.arange(10))[:, None] * u
    np.testing.assert_allclose(routes[0, :, :2], expected, atol=1e-9)
    np.testing.assert_allclose(routes[0, :, 2], wrap_to_pi(theta), atol=1e-9)


def test_map_end_keeps_real_points_and_masks_rest():
    graph = LaneGraph({"a": make_lane("a", [[0, 0], [100, 0]])})
    routes, mask = candidate_routes(graph, np.array([91.0, 0.0]), 0.0, CFG)
    assert mask[0].tolist() == [True] * 5 + [False] * 5  # 91, 93, ..., 99
    np.testing.assert_allclose(routes[0, :5, 0], [91, 93, 95, 97, 99])
    assert np.all(routes[0, 5:] == 0.0)


def test_lane_against_vehicle_heading_gives_no_route():
    graph = LaneGraph({"a": make_lane("a", [[0, 0], [100, 0]])})
    routes, mask = candidate_routes(graph, np.array([50.0, 0.0]), np.pi, CFG)
    assert not mask.any() and np.all(routes == 0.0)


def test_nothing_within_search_radius_gives_no_route():
    graph = LaneGraph({"a": make_lane("a", [[0, 0], [100, 0]])})
    _, mask = candidate_routes(graph, np.array([50.0, 6.0]), 0.0, CFG)
    assert not mask.any()


@pytest.mark.parametrize("x", [28.5, 29.5, 30.5, 31.5])
def test_lane_boundary_gives_one_continuous_route(x):
    """Nodes of both lanes of a -> b lie within d: still one route, evenly spaced."""
    graph = LaneGraph(
        {"a": make_lane("a", [[0, 0], [30, 0]], ["b"]), "b": make_lane("b", [[30, 0], [100, 0]])}
    )
    routes, mask = candidate_routes(graph, np.array([x, 0.0]), 0.0, CFG)
    assert mask[0].all() and not mask[1].any()
    np.testing.assert_allclose(routes[0, :, 0], x + 2 * np.arange(10), atol=1e-9)


# --------------------------------------------------------------------------- parallel lanes
def two_lane_road() -> LaneGraph:
    return LaneGraph(
        {
            "r": make_lane("r", [[0, 0], [100, 0]], left="l"),
            "l": make_lane("l", [[0, 3.2], [100, 3.2]], right="r"),
            "far": make_lane("far", [[0, 6.4], [100, 6.4]]),  # 2 lanes over: beyond d
        }
    )


def test_own_lane_first_then_adjacent():
    graph = two_lane_road()
    routes, mask = candidate_routes(graph, np.array([10.0, 0.3]), 0.05, CFG)
    assert mask.all()
    np.testing.assert_allclose(routes[0, :, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(routes[1, :, 1], 3.2, atol=1e-9)
    routes, _ = candidate_routes(graph, np.array([10.0, 2.9]), 0.05, CFG)
    np.testing.assert_allclose(routes[0, :, 1], 3.2, atol=1e-9)  # now on the left lane


def test_missing_routes_are_masked_not_duplicated():
    cfg = StateConfig(num_routes=4)
    routes, mask = candidate_routes(two_lane_road(), np.array([10.0, 0.3]), 0.0, cfg)
    assert mask[:2].all() and not mask[2:].any() and np.all(routes[2:] == 0.0)
    assert not np.allclose(routes[0], routes[1])


def test_origin_is_the_nearest_point_ahead():
    """Heading towards the left lane: every route starts on the line x' = 0, then ahead."""
    graph = two_lane_road()
    xy, heading = np.array([10.0, 0.5]), 0.3
    routes, mask = candidate_routes(graph, xy, heading, CFG)
    off = (routes[..., :2] - xy) @ np.array([np.cos(heading), np.sin(heading)])
    np.testing.assert_allclose(off[:, 0], 0.0, atol=1e-9)
    assert np.all(off[:, 1:][mask[:, 1:]] > 0)


# --------------------------------------------------------------------------- fork
def fork_graph() -> LaneGraph:
    """Trunk a (east) forks at x = 30 into b (straight on) and c (bending left)."""
    return LaneGraph(
        {
            "a": make_lane("a", [[0, 0], [30, 0]], ["b", "c"]),
            "b": make_lane("b", [[30, 0], [80, 0]]),
            "c": make_lane("c", arc(30, 20, 20, -np.pi / 2, 0.0)),
        }
    )


def test_fork_gives_one_route_per_branch():
    graph = fork_graph()
    routes, mask = candidate_routes(graph, np.array([22.0, 0.0]), 0.0, CFG)
    assert mask.all()
    np.testing.assert_allclose(routes[0, :, 1], 0.0, atol=1e-9)  # b first: `successors` order
    assert routes[1, -1, 1] > 1.0 and routes[1, -1, 2] > 0.3  # c bends left
    np.testing.assert_allclose(routes[0, :4], routes[1, :4], atol=1e-9)  # shared trunk


def test_allowed_lanes_keep_only_branch_towards_target():
    graph = fork_graph()
    xy = np.array([22.0, 0.0])
    for target, bends in (("c", True), ("b", False)):
        allowed = graph.can_reach({target})
        routes, mask = candidate_routes(graph, xy, 0.0, CFG, allowed_lanes=allowed)
        assert mask[0].all() and not mask[1].any()
        assert (routes[0, -1, 1] > 1.0) == bends


def test_start_lane_outside_allowed_gives_no_route():
    graph = fork_graph()
    _, mask = candidate_routes(graph, np.array([50.0, 0.0]), 0.0, CFG, allowed_lanes={"a", "c"})
    assert not mask.any()


def test_route_ends_where_allowed_lanes_end():
    """On its target lane the ego still sees it, though the lanes past it are not viable."""
    graph = LaneGraph(
        {"t": make_lane("t", [[0, 0], [20, 0]], ["x"]), "x": make_lane("x", [[20, 0], [80, 0]])}
    )
    routes, mask = candidate_routes(graph, np.array([5.0, 0.0]), 0.0, CFG, allowed_lanes={"t"})
    assert mask[0].tolist() == [True] * 8 + [False] * 2  # 5 .. 19
    assert routes[0, 7, 0] == pytest.approx(19.0)


def test_branches_parting_beyond_horizon_are_one_route():
    """b and c coincide for 30 m past the fork: within the 20 m horizon they are one path."""
    graph = LaneGraph(
        {
            "a": make_lane("a", [[0, 0], [10, 0]], ["b", "c"]),
            "b": make_lane("b", [[10, 0], [80, 0]]),
            "c": make_lane("c", [[10, 0], [40, 0], [60, 20]]),
        }
    )
    routes, mask = candidate_routes(graph, np.array([5.0, 0.0]), 0.0, CFG)
    assert mask[0].all() and not mask[1].any()


# --------------------------------------------------------------------------- roundabout
def roundabout(radius: float) -> LaneGraph:
    """A counter-clockwise ring of four quarters q0..q3 with an exit after each quarter."""
    lanes = {}
    for k in range(4):
        a0, a1 = k * np.pi / 2, (k + 1) * np.pi / 2
        lanes[f"q{k}"] = make_lane(f"q{k}", arc(0, 0, radius, a0, a1), [f"q{(k + 1) % 4}", f"x{k}"])
        p = radius * np.array([np.cos(a1), np.sin(a1)])
        tangent = np.array([-np.sin(a1), np.cos(a1)])
        outward = p / radius
        exit_P2 = [p, p + 3 * tangent + 4 * outward, p + 6 * tangent + 30 * outward]
        lanes[f"x{k}"] = make_lane(f"x{k}", exit_P2)
    return LaneGraph(lanes)


def ring_pose(radius: float, angle: float) -> tuple[np.ndarray, float]:
    return radius * np.array([np.cos(angle), np.sin(angle)]), float(wrap_to_pi(angle + np.pi / 2))


def test_ring_headings_wrapped_and_follow_tangent():
    radius = 20.0
    graph = roundabout(radius)
    xy, heading = ring_pose(radius, np.pi / 2 - 0.5)  # before exit x0, heading about 2.6 rad
    routes, mask = candidate_routes(graph, xy, heading, CFG)
    assert mask.all()
    assert np.all(np.abs(routes[..., 2]) <= np.pi)
    ring = routes[0]  # the ring: more valid points, first at equal distance
    angle = np.arctan2(ring[:, 1], ring[:, 0])
    np.testing.assert_allclose(np.hypot(ring[:, 0], ring[:, 1]), radius, atol=0.05)
    np.testing.assert_allclose(wrap_to_pi(ring[:, 2] - (angle + np.pi / 2)), 0.0, atol=0.03)
    assert np.any(ring[:, 2] > 3.0) and np.any(ring[:, 2] < -3.0)  # crossed +-pi, wrapped
    assert np.all(forward_offsets(routes, mask, xy, heading) > -1e-9)


def test_forward_filter_drops_points_behind_on_tight_ring():
    """On a 5 m ring the 18 m horizon bends back past half a turn: those points are cut."""
    radius = 5.0
    graph = roundabout(radius)
    xy, heading = ring_pose(radius, 0.1)
    ring_only = {"q0", "q1", "q2", "q3"}
    routes, mask = candidate_routes(graph, xy, heading, StateConfig(num_routes=1), ring_only)
    valid = int(mask[0].sum())
    assert 0 < valid < 10 and mask[0, :valid].all()  # a prefix: 2 m * 7 < pi * 5 < 2 m * 8
    assert valid == 8
    assert np.all(forward_offsets(routes, mask, xy, heading)[1:] > 0)
    assert np.all(routes[0, valid:] == 0.0)


def test_roundabout_targets_change_ego_routes():
    """The ego's allowed lanes (target reachability) decide whether the exit shows."""
    radius = 20.0
    graph = roundabout(radius)
    xy, heading = ring_pose(radius, np.pi / 2 - 0.4)  # 8 m before exit x0

    def leaves_ring(route_T3, mask_T) -> bool:
        return bool(np.hypot(*route_T3[mask_T][-1, :2]) > radius + 1.0)

    free, free_mask = candidate_routes(graph, xy, heading, CFG)
    assert free_mask.all() and sorted(leaves_ring(r, m) for r, m in zip(free, free_mask)) == [False, True]
    # Roundabout A (first exit): ring and exit are both viable (the ring leads round again).
    routes, mask = candidate_routes(graph, xy, heading, CFG, allowed_lanes=graph.can_reach({"x0"}))
    assert mask.any(axis=1).all() and any(leaves_ring(r, m) for r, m in zip(routes, mask))
    # Roundabouts B and C: only the ring.
    for target in ("x1", "x2"):
        routes, mask = candidate_routes(graph, xy, heading, CFG, allowed_lanes=graph.can_reach({target}))
        assert mask[0].all() and not mask[1].any() and not leaves_ring(routes[0], mask[0])


# --------------------------------------------------------------------------- batch
def test_batch_equals_one_by_one():
    graph = roundabout(20.0)
    poses = [ring_pose(20.0, a) for a in (0.2, 1.4, 2.9, -1.0)]
    xy_V2 = np.stack([p for p, _ in poses])
    h_V = np.array([h for _, h in poses])
    allowed = [graph.can_reach({"x2"}), None, None, None]
    routes_V, mask_V = candidate_routes_batch(graph, xy_V2, h_V, CFG, allowed)
    for v in range(4):
        routes, mask = candidate_routes(graph, xy_V2[v], h_V[v], CFG, allowed[v])
        np.testing.assert_array_equal(mask_V[v], mask)
        np.testing.assert_allclose(routes_V[v], routes, atol=1e-12)


def test_random_poses_keep_invariants():
    """Noisy poses around a ring with exits: prefix masks, zero padding, origin never behind,
    waypoints strictly ahead, wrapped headings, ~2 m steps, routes nearest first."""
    rng = np.random.default_rng(0)
    cfg = StateConfig(num_routes=4)
    graph = roundabout(8.0)
    pts = np.concatenate([lane.centerline_P2 for lane in graph.lanes.values()])
    hdg = np.concatenate([lane.heading_P for lane in graph.lanes.values()])
    for _ in range(100):
        i = rng.integers(len(pts))
        xy, heading = pts[i] + rng.normal(0, 1.5, 2), float(hdg[i] + rng.normal(0, 0.6))
        routes, mask = candidate_routes(graph, xy, heading, cfg)
        n_valid = mask.sum(axis=1)
        assert all(mask[k, : n_valid[k]].all() for k in range(4))
        assert np.all(routes[~mask] == 0.0) and np.all(np.abs(routes[..., 2]) <= np.pi)
        assert np.all(np.diff((n_valid > 0).astype(int)) <= 0)  # present routes first
        off = (routes[..., :2] - xy) @ np.array([np.cos(heading), np.sin(heading)])
        assert np.all(off[:, 0][mask[:, 0]] > -1e-9) and np.all(off[:, 1:][mask[:, 1:]] > 0)
        present = n_valid > 0
        dist = np.hypot(*(routes[present, 0, :2] - xy).T)
        assert np.all(np.diff(dist) > -0.011)
        for k in np.flatnonzero(present):
            step = np.hypot(*np.diff(routes[k, : n_valid[k], :2], axis=0).T)
            assert np.all((step > 1.8) & (step < 2.0 + 1e-9))  # 2 m of arclength; chords a bit less
