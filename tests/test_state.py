"""The ego-centric scene state: shapes, padding, invariances, frames and history."""

from __future__ import annotations

import numpy as np
import pytest

from scenerep.scene.lane_graph import Lane, LaneGraph, polyline
from scenerep.scene.spaces import (
    CANDIDATE_ROUTES,
    MOTION_HISTORY,
    MOTION_MASK,
    OBS_KEYS,
    ROUTE_MASK,
    StateConfig,
    observation_space,
)
from scenerep.scene.state import SceneStateBuilder, from_ego_frame, to_ego_frame
from scenerep.scene.world import VehicleStates

CFG = StateConfig()


def road(theta: float = 0.0, lanes: int = 2, length: float = 200.0) -> LaneGraph:
    """Parallel straight lanes heading `theta`, 3.2 m apart, starting at the origin."""
    u = np.array([np.cos(theta), np.sin(theta)])
    n = np.array([-u[1], u[0]])
    out = {}
    for j in range(lanes):
        pts_P2, heading_P = polyline(np.stack([3.2 * j * n, length * u + 3.2 * j * n]), 1.0)
        out[f"l{j}"] = Lane(f"l{j}", pts_P2, heading_P)
    return LaneGraph(out)


def states(ids, xy_N2, heading_N, speed_N=None) -> VehicleStates:
    xy_N2 = np.asarray(xy_N2, dtype=float).reshape(-1, 2)
    heading_N = np.broadcast_to(np.asarray(heading_N, dtype=float), (len(xy_N2),)).copy()
    speed_N = np.full(len(xy_N2), 5.0) if speed_N is None else np.asarray(speed_N, dtype=float)
    vel_N2 = speed_N[:, None] * np.stack([np.cos(heading_N), np.sin(heading_N)], 1)
    n = len(xy_N2)
    ids_N = np.asarray(ids, dtype=np.int64)
    return VehicleStates(ids_N, xy_N2, vel_N2, heading_N, np.full(n, 4.5), np.full(n, 1.8))


def drive(builder: SceneStateBuilder, graph: LaneGraph, frames: list[VehicleStates], allowed=None):
    builder.reset()
    obs = None
    for frame in frames:
        builder.record(frame)
        obs = builder.observation(graph, allowed)
    return obs


def traffic(steps: int = 12, extra: list[tuple[int, float, float]] = ()) -> list[VehicleStates]:
    """Ego (id 0) and traffic on `road()`, moving east at 1 m per step."""
    cars = [(0, 20.0, 0.0), (7, 35.0, 0.0), (3, 15.0, 3.2), (9, 28.0, 3.2), (4, 60.0, 0.0), *extra]
    return [
        states([c[0] for c in cars], [[c[1] + t, c[2]] for c in cars], 0.0, np.full(len(cars), 10.0))
        for t in range(steps)
    ]


def assert_obs_equal(a, b):
    for key in OBS_KEYS:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


# --------------------------------------------------------------------------- space
def test_shapes_dtypes_match_observation_space():
    obs = drive(SceneStateBuilder(CFG), road(), traffic())
    space = observation_space(CFG)
    assert set(obs) == set(OBS_KEYS)
    for key in OBS_KEYS:
        assert obs[key].shape == space[key].shape, key
        assert obs[key].dtype == space[key].dtype, key
    assert space.contains(obs)


def test_padding_never_leaks():
    """Two vehicles, three steps: everything beyond them is zero and masked."""
    frames = [states([0, 5], [[20.0 + t, 0.0], [30.0 + t, 3.2]], 0.0) for t in range(3)]
    obs = drive(SceneStateBuilder(CFG), road(), frames)
    hist, hmask = obs[MOTION_HISTORY], obs[MOTION_MASK]
    routes, rmask = obs[CANDIDATE_ROUTES], obs[ROUTE_MASK]
    assert hmask[:2].tolist() == [[0] * 7 + [1] * 3] * 2 and not hmask[2:].any()
    assert np.all(hist[hmask == 0] == 0.0)
    assert np.all(routes[rmask == 0] == 0.0)
    assert not rmask[2:].any() and rmask[:2, 0].all()
    assert observation_space(CFG).contains(obs)


def test_ego_row_is_valid_now_even_alone():
    obs = drive(SceneStateBuilder(CFG), road(), [states([0], [[20.0, 0.0]], 0.0)])
    assert obs[MOTION_MASK][0, -1] == 1 and obs[MOTION_MASK].sum() == 1
    np.testing.assert_allclose(obs[MOTION_HISTORY][0, -1], [0, 0, 5, 0, 0], atol=1e-6)


# --------------------------------------------------------------------------- invariances
def test_vehicle_beyond_neighbour_radius_changes_nothing():
    base = drive(SceneStateBuilder(CFG), road(), traffic())
    far = drive(SceneStateBuilder(CFG), road(), traffic(extra=[(11, 20.0 + CFG.neighbour_radius + 5, 3.2)]))
    assert_obs_equal(base, far)


def test_traffic_order_does_not_matter():
    frames = traffic()
    perm = np.array([0, 3, 1, 4, 2])  # ego stays first
    fields = ("ids", "position_N2", "velocity_N2", "heading_N", "length_N", "width_N")
    shuffled = [VehicleStates(*(getattr(f, name)[perm] for name in fields)) for f in frames]
    ordered = drive(SceneStateBuilder(CFG), road(), frames)
    assert_obs_equal(ordered, drive(SceneStateBuilder(CFG), road(), shuffled))


def test_neighbours_are_nearest_first_and_at_most_n():
    cfg = StateConfig(n_neighbours=2)
    obs = drive(SceneStateBuilder(cfg), road(), traffic())
    x_now = obs[MOTION_HISTORY][:, -1, 0]
    y_now = obs[MOTION_HISTORY][:, -1, 1]
    dist = np.hypot(x_now, y_now)
    assert obs[MOTION_MASK][:, -1].tolist() == [1, 1, 1]
    np.testing.assert_allclose(dist, [0.0, np.hypot(5, 3.2), np.hypot(8, 3.2)], atol=1e-4)


# --------------------------------------------------------------------------- frames
@pytest.mark.parametrize("theta", [0.0, 1.2, np.pi, -np.pi / 2, -2.8])
def test_left_is_positive_y_and_ahead_positive_x_at_any_heading(theta):
    u = np.array([np.cos(theta), np.sin(theta)])
    n = np.array([-u[1], u[0]])
    ego = 30 * u
    frame = states([0, 1, 2], [ego, ego + 3.2 * n, ego + 12 * u], theta)
    obs = drive(SceneStateBuilder(CFG), road(theta), [frame])
    now = obs[MOTION_HISTORY][:, -1]
    np.testing.assert_allclose(now[0], [0, 0, 5, 0, 0], atol=1e-4)  # ego at origin, vx forward
    np.testing.assert_allclose(now[1, :2], [0.0, 3.2], atol=1e-4)  # left car: +y
    np.testing.assert_allclose(now[2, :2], [12.0, 0.0], atol=1e-4)  # car ahead: +x
    np.testing.assert_allclose(now[:3, 4], 0.0, atol=1e-5)  # same heading: relative 0
    ego_routes = obs[CANDIDATE_ROUTES][0]
    assert obs[ROUTE_MASK][0].all()
    np.testing.assert_allclose(ego_routes[0, :, 0], 2 * np.arange(10), atol=1e-4)  # own lane ahead
    np.testing.assert_allclose(ego_routes[0, :, 1], 0.0, atol=1e-4)
    np.testing.assert_allclose(ego_routes[1, :, 1], 3.2, atol=1e-4)  # left lane: +y


def test_ego_frame_round_trip():
    rng = np.random.default_rng(1)
    pts = rng.normal(0, 50, (7, 4, 2))
    hdg = rng.uniform(-np.pi, np.pi, (7, 4))
    pose = (12.0, -40.0, 2.9)
    local, local_h = to_ego_frame(pts, hdg, pose)
    back, back_h = from_ego_frame(local, local_h, pose)
    np.testing.assert_allclose(back, pts, atol=1e-9)
    np.testing.assert_allclose(np.cos(back_h - hdg), 1.0, atol=1e-12)
    assert np.all(np.abs(local_h) <= np.pi)
    origin, h = to_ego_frame(np.array([[12.0, -40.0]]), np.array([2.9]), pose)
    np.testing.assert_allclose(origin, 0.0, atol=1e-12)
    np.testing.assert_allclose(h, 0.0, atol=1e-12)


# --------------------------------------------------------------------------- history
def test_history_oldest_first_in_current_ego_frame():
    obs = drive(SceneStateBuilder(CFG), road(), traffic(steps=15))
    ego_x = obs[MOTION_HISTORY][0, :, 0]
    np.testing.assert_allclose(ego_x, np.arange(-9, 1), atol=1e-4)  # 1 m per step, now last


def test_new_vehicle_history_front_padded_and_reappearing_restarts():
    builder = SceneStateBuilder(CFG)
    graph = road()
    for t in range(12):
        ids, xy = [0], [[20.0 + t, 0.0]]
        if t >= 8 or t in (2, 3):  # seen at steps 2-3, gone, back from step 8
            ids.append(5)
            xy.append([26.0 + t, 3.2])
        builder.record(states(ids, xy, 0.0))
    obs = builder.observation(graph, None)
    assert obs[MOTION_MASK][1].tolist() == [0] * 6 + [1] * 4
    assert np.all(obs[MOTION_HISTORY][1, :6] == 0.0)
    np.testing.assert_allclose(obs[MOTION_HISTORY][1, 6:, 0], [3.0, 4.0, 5.0, 6.0], atol=1e-4)
    assert obs[MOTION_MASK][0].all()


def test_reset_forgets_history_and_duplicates_rejected():
    builder = SceneStateBuilder(CFG)
    for frame in traffic(steps=5):
        builder.record(frame)
    builder.reset()
    with pytest.raises(RuntimeError):
        builder.observation(road(), None)
    builder.record(traffic(steps=1)[0])
    assert builder.observation(road(), None)[MOTION_MASK][0].sum() == 1
    with pytest.raises(ValueError):
        builder.record(states([0, 1, 1], [[0, 0], [5, 0], [9, 0]], 0.0))
    assert builder.ego_world_pose() == (20.0, 0.0, 0.0)


def test_ego_routes_use_allowed_lanes():
    graph = road()
    frames = traffic(steps=1)
    free = drive(SceneStateBuilder(CFG), graph, frames, None)
    only_own = drive(SceneStateBuilder(CFG), graph, frames, {"l0"})
    assert free[ROUTE_MASK][0].all()
    assert only_own[ROUTE_MASK][0, 0].all() and not only_own[ROUTE_MASK][0, 1].any()
    np.testing.assert_array_equal(free[ROUTE_MASK][1:], only_own[ROUTE_MASK][1:])  # neighbours unaffected


def test_equal_distance_tie_broken_by_id_whatever_the_order():
    cfg = StateConfig(n_neighbours=1)
    a = states([0, 8, 2], [[20.0, 0.0], [20.0, 3.2], [20.0, -3.2]], 0.0)
    b = states([0, 2, 8], [[20.0, 0.0], [20.0, -3.2], [20.0, 3.2]], 0.0)
    obs_a = drive(SceneStateBuilder(cfg), road(), [a])
    obs_b = drive(SceneStateBuilder(cfg), road(), [b])
    assert_obs_equal(obs_a, obs_b)
    assert obs_a[MOTION_HISTORY][1, -1, 1] == pytest.approx(-3.2, abs=1e-4)  # id 2, on the right
