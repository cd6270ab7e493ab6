"""The bird's-eye rasteriser: pixel convention (ego up, left is left), rotation with the ego,
lane areas and markings where the map puts them, vehicles/route/ego channels, config errors."""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import pytest

from scenerep.scene.lane_graph import Lane, LaneGraph, polyline
from scenerep.scene.raster import CHANNELS, COLOURS_C3, BevRasterizer, RasterConfig, colourise, write_png
from scenerep.scene.state import from_ego_frame
from scenerep.scene.world import VehicleStates

DRIVABLE, MARKINGS, VEHICLES, EGO, ROUTE = (CHANNELS.index(c) for c in
                                            ("drivable", "lane_markings", "vehicles", "ego", "route"))
WIDTH = 3.2
RES = 0.4
SIZE = 80


def two_lane_graph(offset=(0.0, 0.0), angle: float = 0.0) -> LaneGraph:
    """Two parallel straight lanes along world x (centres y = 0 and y = 3.2), optionally
    rotated by `angle` about the origin and then shifted by `offset`."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    lanes = {}
    for lane_id, y, left, right in (("a", 0.0, "b", None), ("b", WIDTH, None, "a")):
        ends = np.array([[-100.0, y], [100.0, y]]) @ rot.T + np.asarray(offset)
        pts, heading = polyline(ends)
        lanes[lane_id] = Lane(lane_id, pts, heading, left=left, right=right, width=WIDTH)
    return LaneGraph(lanes)


def vehicles_at(ego_pose, others_ego_frame=()) -> VehicleStates:
    """The ego at `ego_pose` plus vehicles given as ego-frame (x, y, relative heading)."""
    rows = [(ego_pose[0], ego_pose[1], ego_pose[2])]
    for x, y, h in others_ego_frame:
        (w,), (wh,) = from_ego_frame(np.array([[x, y]]), np.array([h]), ego_pose)
        rows.append((w[0], w[1], wh))
    arr = np.array(rows, dtype=np.float64)
    n = len(arr)
    return VehicleStates(ids=np.arange(n), position_N2=arr[:, :2], velocity_N2=np.zeros((n, 2)),
                         heading_N=arr[:, 2], length_N=np.full(n, 4.8), width_N=np.full(n, 2.0))


def centroid(mask_HW: np.ndarray) -> tuple[float, float]:
    """Continuous (row, column) centroid of the lit pixels (pixel (r, c) centred at r+.5, c+.5)."""
    r, c = np.nonzero(mask_HW)
    assert len(r), "nothing drawn"
    return float(r.mean() + 0.5), float(c.mean() + 0.5)


@pytest.fixture(scope="module")
def rast() -> BevRasterizer:
    return BevRasterizer(two_lane_graph(), RasterConfig(size=SIZE, resolution=RES))


def test_shape_dtype_and_binary_values(rast):
    pose = (0.0, 0.0, 0.0)
    frame = rast.render(pose, vehicles_at(pose, [(8.0, 4.0, 0.0)]), [np.array([[0.0, 0.0], [10.0, 0.0]])])
    assert frame.shape == (len(CHANNELS), SIZE, SIZE) and frame.dtype == np.uint8
    assert set(np.unique(frame)) <= {0, 255}
    assert all(frame[k].any() for k in range(len(CHANNELS)))
    small = BevRasterizer(two_lane_graph(), RasterConfig(size=33, resolution=1.0))
    assert small.render(pose, vehicles_at(pose)).shape == (len(CHANNELS), 33, 33)


def test_vehicle_lands_where_the_convention_says_not_mirrored(rast):
    pose = (5.0, -2.0, 0.7)
    frame = rast.render(pose, vehicles_at(pose, [(8.0, 4.0, 0.0)]))
    r, c = centroid(frame[VEHICLES])
    # 8 m ahead -> 20 px above the centre, 4 m left -> 10 px left of it.
    assert abs(r - (SIZE / 2 - 20)) <= 1.0 and abs(c - (SIZE / 2 - 10)) <= 1.0
    # The mirror images (behind, or to the right) are dark.
    assert not frame[VEHICLES, SIZE // 2 + 15:, :].any()
    assert not frame[VEHICLES, :, SIZE // 2 + 5:].any()
    # Length along the heading (rows, 4.8 m = 12 px), width across it (columns, 2 m = 5 px).
    rows, cols = np.nonzero(frame[VEHICLES])
    assert abs((rows.max() - rows.min() + 1) - 12) <= 1 and abs((cols.max() - cols.min() + 1) - 5) <= 1
    # Turned by 90 deg relative to the ego, it lies across the image instead.
    frame = rast.render(pose, vehicles_at(pose, [(8.0, 4.0, np.pi / 2)]))
    rows, cols = np.nonzero(frame[VEHICLES])
    assert abs((rows.max() - rows.min() + 1) - 5) <= 1 and abs((cols.max() - cols.min() + 1) - 12) <= 1


def test_ego_is_centred(rast):
    pose = (3.0, 1.0, -0.4)
    frame = rast.render(pose, vehicles_at(pose))
    r, c = centroid(frame[EGO])
    assert abs(r - SIZE / 2) <= 0.5 and abs(c - SIZE / 2) <= 0.5
    # 4.8 m long = 12 rows, centred: exactly rows 34..45; 2 m wide = 5 columns.
    rows, cols = np.nonzero(frame[EGO])
    assert (np.unique(rows) == np.arange(SIZE // 2 - 6, SIZE // 2 + 6)).all()
    assert len(np.unique(cols)) == 5
    assert not frame[VEHICLES].any()  # the ego is not among the other vehicles


def test_image_rotates_with_the_ego():
    """The same relative scene, with the world (map, ego, traffic, route) rotated by theta
    and shifted, gives the same image."""
    others = [(8.0, 4.0, 0.3), (-6.0, -3.2, -0.2), (12.0, 0.0, 0.0)]
    route_local = np.array([[0.0, 0.0], [6.0, 1.0], [12.0, 3.2]])
    cfg = RasterConfig(size=SIZE, resolution=RES)
    base_pose = (10.0, 0.5, 0.0)
    base = BevRasterizer(two_lane_graph(), cfg).render(
        base_pose, vehicles_at(base_pose, others), [from_ego_frame(route_local, None, base_pose)[0]])
    for theta in (0.9, np.pi / 2, -2.4):
        shift = np.array([37.0, -12.0])
        c, s = np.cos(theta), np.sin(theta)
        ego_xy = np.array([[c, -s], [s, c]]) @ np.array(base_pose[:2]) + shift
        pose = (float(ego_xy[0]), float(ego_xy[1]), theta)
        frame = BevRasterizer(two_lane_graph(shift, theta), cfg).render(
            pose, vehicles_at(pose, others), [from_ego_frame(route_local, None, pose)[0]])
        for k, name in enumerate(CHANNELS):
            # Only rounding at polygon edges may differ: a handful of pixels at most.
            diff = int((frame[k] != base[k]).sum())
            assert diff <= 6, (theta, name, diff)
        assert frame[DRIVABLE].sum() > 0 and frame[VEHICLES].sum() > 0


def test_lane_along_x_is_vertical_facing_x_and_horizontal_facing_north(rast):
    facing_x = rast.render((0.0, 0.0, 0.0), vehicles_at((0.0, 0.0, 0.0)))[DRIVABLE] > 0
    facing_north = rast.render((0.0, 0.0, np.pi / 2), vehicles_at((0.0, 0.0, np.pi / 2)))[DRIVABLE] > 0
    # Facing along the lanes: every row is lit, only the 16 columns of the two lanes are.
    assert facing_x.all(axis=1).sum() == 0 and facing_x.any(axis=1).all()
    assert 16 <= facing_x.any(axis=0).sum() <= 17  # 6.4 m = 16 px, drawn up to 1 px wider
    # Facing north (lanes run east-west = left-right): every column lit, 16 rows.
    assert facing_north.any(axis=0).all() and 16 <= facing_north.any(axis=1).sum() <= 17
    # ... and the lanes, to the ego's left (north) at y 0..3.2, sit on and above the centre.
    rows = np.flatnonzero(facing_north.any(axis=1))
    assert abs(rows.min() - (SIZE / 2 - 4.8 / RES)) <= 1 and abs(rows.max() + 1 - (SIZE / 2 + 1.6 / RES)) <= 1


def test_drivable_covers_the_road_and_not_off_road():
    cfg = RasterConfig(size=128, resolution=RES)
    frame = BevRasterizer(two_lane_graph(), cfg).render((0.0, 0.0, 0.0), vehicles_at((0.0, 0.0, 0.0)))
    drivable = frame[DRIVABLE] > 0
    mid = cfg.size // 2
    assert drivable[mid - 2:mid + 2, mid - 2:mid + 2].all()  # under the ego
    off_right = mid + int(20 / RES)  # 20 m to the right of the ego (y = -20): off the road
    off_left = mid - int(20 / RES)  # 20 m to the left (y = +20), beyond lane b
    assert not drivable[:, off_right - 2:off_right + 3].any()
    assert not drivable[:, off_left - 2:off_left + 3].any()
    # Across a row, exactly the span y in [-1.6, 4.8] is lit: columns mid - 12 .. mid + 4.
    lit = np.flatnonzero(drivable[mid])
    assert abs(lit.min() - (mid - 4.8 / RES)) <= 1 and abs(lit.max() + 1 - (mid + 1.6 / RES)) <= 1
    assert len(lit) == lit.max() - lit.min() + 1  # no gap between the adjacent lanes


@pytest.mark.parametrize("res", [RES, 0.1])
def test_markings_lie_at_half_width_from_the_centre_lines(res):
    size = 128
    rast = BevRasterizer(two_lane_graph(), RasterConfig(size=size, resolution=res))
    frame = rast.render((0.0, 0.0, 0.0), vehicles_at((0.0, 0.0, 0.0)))
    mid = size // 2
    # Lane boundaries at y = -1.6, 1.6 (shared), 4.8 -> at 0.4 m/px continuous columns 68, 60, 52.
    expected = [mid - y / res for y in (-WIDTH / 2, WIDTH / 2, WIDTH * 1.5)]
    for row in (5, mid, size - 5):
        lit = np.flatnonzero(frame[MARKINGS, row]) + 0.5
        assert 3 <= len(lit) <= 6  # 1 px lines
        assert all(min(abs(c - e) for e in expected) <= 1.0 for c in lit)  # nothing else lit
        assert all(min(abs(c - e) for c in lit) <= 1.0 for e in expected)  # every boundary lit
    assert not frame[MARKINGS, :, mid - 2:mid + 2].any()  # not on lane a's centre line (y = 0)


def test_vehicle_outside_image_draws_nothing(rast):
    pose = (0.0, 0.0, 0.0)
    for far in [(100.0, 0.0, 0.0), (0.0, -40.0, 1.0), (1e6, 1e6, 0.0)]:
        frame = rast.render(pose, vehicles_at(pose, [far]))
        assert not frame[VEHICLES].any()
    # Half outside: clipped, not wrapped around to the other side.
    frame = rast.render(pose, vehicles_at(pose, [(16.0, 0.0, 0.0)]))
    rows, _ = np.nonzero(frame[VEHICLES])
    assert len(rows) and rows.max() <= 7


def test_route_drawn_where_expected(rast):
    pose = (2.0, 1.0, 0.5)
    # A route 6 m to the ego's right, from 0 to 10 m ahead: column 55, rows 15..40.
    route_world = from_ego_frame(np.array([[0.0, -6.0], [5.0, -6.0], [10.0, -6.0]]), None, pose)[0]
    frame = rast.render(pose, vehicles_at(pose), [route_world])
    rows, cols = np.nonzero(frame[ROUTE])
    assert abs(cols.mean() + 0.5 - (SIZE / 2 + 6 / RES)) <= 1.0
    assert rows.min() >= SIZE / 2 - 10 / RES - 2 and rows.max() <= SIZE / 2 + 1
    per_row = np.bincount(rows)[rows.min() + 2:rows.max() - 1]
    assert (per_row >= 2).all() and (per_row <= 3).all()  # 2 px thick
    # No route, or only non-finite points: empty channel.
    assert not rast.render(pose, vehicles_at(pose))[ROUTE].any()
    assert not rast.render(pose, vehicles_at(pose), [np.full((3, 2), np.nan)])[ROUTE].any()


def test_far_lanes_are_culled_but_visible_ones_kept():
    lanes = dict(two_lane_graph().lanes)
    far_pts, far_h = polyline(np.array([[-100.0, 500.0], [100.0, 500.0]]))
    lanes["far"] = Lane("far", far_pts, far_h)
    # A lane crossing the image just inside its corner must survive the cull.
    cross_pts, cross_h = polyline(np.array([[14.0, -40.0], [14.0, 40.0]]))
    lanes["cross"] = Lane("cross", cross_pts, cross_h)
    rast = BevRasterizer(LaneGraph(lanes), RasterConfig(size=SIZE, resolution=RES))
    near = rast._visible_chunks((0.0, 0.0))
    assert 0 < len(near) < len(rast._box_K4)
    frame = rast.render((0.0, 0.0, 0.0), vehicles_at((0.0, 0.0, 0.0)))
    assert frame[DRIVABLE, 2, :].any()  # the crossing lane at 14 m ahead: row 5
    # Seen from next to the far lane, it is drawn.
    frame = rast.render((0.0, 500.0, 0.0), vehicles_at((0.0, 500.0, 0.0)))
    assert frame[DRIVABLE, :, SIZE // 2].all()


def test_overlapping_lanes_are_a_union_not_a_difference():
    """Lanes overlapping in a junction: the overlap is drivable (no even-odd holes)."""
    lanes = dict(two_lane_graph().lanes)
    pts, heading = polyline(np.array([[0.0, -40.0], [0.0, 40.0]]))  # across both, through the ego
    lanes["cross"] = Lane("cross", pts, heading, width=WIDTH)
    pts, heading = polyline(np.array([[-40.0, 0.8], [40.0, 0.8]]))  # half over lanes a and b
    lanes["over"] = Lane("over", pts, heading, width=WIDTH)
    frame = BevRasterizer(LaneGraph(lanes), RasterConfig(size=SIZE, resolution=RES)).render(
        (0.0, 0.0, 0.0), vehicles_at((0.0, 0.0, 0.0)))
    mid = SIZE // 2
    assert frame[DRIVABLE, mid - 3:mid + 3, 29:43].all()  # the three-way overlap under the ego
    assert frame[DRIVABLE, 2:6, 29:43].all() and frame[DRIVABLE, mid - 3:mid + 3, 0:SIZE].all()


def test_cull_radius_is_three_quarters_of_the_image_side():
    """A lane whose every point is beyond 0.75 * size * res (24 m here) is skipped; one that
    comes closer is kept, even off the image."""
    cfg = RasterConfig(size=SIZE, resolution=RES)
    for y, kept in ((27.0, False), (23.0, True), (-27.0, False), (-23.0, True)):
        pts, heading = polyline(np.array([[-100.0, y], [100.0, y]]))
        # Boundary at |y| - 1.6 m: 25.4 m (culled) or 21.4 m (kept).
        rast = BevRasterizer(LaneGraph({"l": Lane("l", pts, heading, width=WIDTH)}), cfg)
        assert (len(rast._visible_chunks((0.0, 0.0))) > 0) is kept, y
        assert (len(rast._visible_chunks((300.0, 0.0))) > 0) is False


@pytest.mark.parametrize(
    "kwargs, match",
    [({"size": 7}, "size"), ({"size": 40.5}, "size"), ({"resolution": 0.0}, "resolution"),
     ({"resolution": -0.4}, "resolution"), ({"resolution": float("nan")}, "resolution"),
     ({"frames": 0}, "frames")],
)
def test_bad_config_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RasterConfig(**kwargs)


def test_colourise_and_write_png(rast, tmp_path):
    pose = (0.0, 0.0, 0.0)
    frames = [rast.render(pose, vehicles_at(pose, [(8.0, 4.0, 0.0)]))]
    frames.append(rast.render((1.0, 0.0, 0.0), vehicles_at((1.0, 0.0, 0.0))))
    rgb = colourise(frames[0])
    assert rgb.shape == (SIZE, SIZE, 3) and rgb.dtype == np.uint8
    assert (rgb[SIZE // 2, SIZE // 2] == COLOURS_C3[EGO]).all()  # ego over drivable
    assert (rgb[20, 30] == COLOURS_C3[VEHICLES]).all()
    assert (rgb[SIZE // 2, 70] == 0).all()  # off road: black
    path = tmp_path / "stack.png"
    write_png(np.concatenate(frames), path)
    img = iio.imread(path)
    assert img.shape == (SIZE, 2 * SIZE, 3)
    assert (img[:, :SIZE] == rgb).all() and (img[:, SIZE:] == colourise(frames[1])).all()  # oldest left
    with pytest.raises(ValueError, match="frame stack"):
        write_png(np.zeros((7, SIZE, SIZE), np.uint8), path)
