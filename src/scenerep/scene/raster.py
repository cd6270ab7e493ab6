"""Bird's-eye-view raster of the scene around the ego: what the image baselines (DrQ, PPO) see.

`BevRasterizer.render` draws one frame, uint8 [C, H, W] with values 0 or 255, one binary
channel per entry of `CHANNELS`:

- drivable: union of the lane areas (each lane's centre line widened by +-width/2);
- lane_markings: both boundary lines of every lane, 1 px;
- vehicles: every vehicle but the ego (index 0), as its oriented rectangle;
- ego: the ego's rectangle;
- route: the given route polylines (the ego's candidate-route waypoints), 2 px thick.

Geometry. The image is ego-centric and rotates with the ego: the ego sits at the image
centre, facing up (image row 0 is the top). A point at ego-frame (x forward, y left; see
`scenerep.scene.state.to_ego_frame`) maps to the continuous pixel coordinates

    column c = W/2 - y / resolution,     row r = H/2 - x / resolution,

where pixel (r, c) covers [r, r+1) x [c, c+1). So at 0.4 m/px a vehicle 8 m ahead lands
20 px above the centre and one 4 m to the left 10 px left of it; the image is not
mirrored (left in the world is left in the image).

Lanes are precomputed in the world frame once, cut into short chunks, each with a
bounding box; a frame only transforms the chunks whose box comes within
0.75 * size * resolution of the ego (more than the half diagonal of the image), so the
cost of a frame depends on the scene near the ego, not on the size of the map.
Drawing uses OpenCV's fixed-point polygon and line rasterisers (no anti-aliasing, so the
channels stay binary). Vehicle rectangles light about the pixels whose centres they cover;
lane areas are drawn conservatively (a pixel within about half a pixel of a lane is lit),
so the road may come out up to one pixel wider but adjacent lanes never leave a gap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from os import PathLike

import cv2
import imageio.v3 as iio
import numpy as np

from scenerep.scene.lane_graph import LaneGraph
from scenerep.scene.world import VehicleStates

CHANNELS = ("drivable", "lane_markings", "vehicles", "ego", "route")
"""Channel order of a rendered frame."""

COLOURS_C3 = np.array(
    [[110, 110, 110], [255, 255, 255], [60, 110, 255], [40, 200, 60], [255, 150, 0]], dtype=np.uint8
)
"""RGB of each channel in `colourise`: grey drivable, white markings, blue vehicles, green ego,
orange route."""

_SHIFT = 4
"""Fractional bits of the fixed-point pixel coordinates handed to OpenCV (1/16 px)."""
_CHUNK = 16
"""Centre-line samples per lane chunk (consecutive chunks share one sample): short enough
for a tight cull and for a chunk's polygon not to fold over itself on any real curve."""
_CLIP = 2.0**26
"""Fixed-point coordinates are clipped to +-this (keeps int32 safe for absurdly far points)."""


@dataclass(frozen=True)
class RasterConfig:
    """Raster geometry: a square image of `size` px at `resolution` m/px, `frames` stacked."""

    size: int = 80
    """Pixels per side (the image is square)."""
    resolution: float = 0.4
    """Metres per pixel."""
    frames: int = 3
    """Frames stacked by the environment (the rasteriser draws one at a time)."""

    def __post_init__(self) -> None:
        if not _is_int(self.size) or self.size < 8:
            raise ValueError(f"RasterConfig.size must be an integer >= 8 (pixels per side), "
                             f"got {self.size!r}")
        res = self.resolution
        if not (isinstance(res, (int, float, np.floating)) and math.isfinite(res) and res > 0):
            raise ValueError(f"RasterConfig.resolution must be a finite number > 0 (metres per pixel), "
                             f"got {res!r}")
        if not _is_int(self.frames) or self.frames < 1:
            raise ValueError(f"RasterConfig.frames must be an integer >= 1 (stacked frames), "
                             f"got {self.frames!r}")


def _is_int(value: object) -> bool:
    """Whether `value` is an integer (numpy integers included, bools not)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _concat_index(start_K: np.ndarray, len_K: np.ndarray) -> np.ndarray:
    """Indices of the rows [start_k, start_k + len_k) of every k, concatenated."""
    total = int(len_K.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offset_K = np.cumsum(len_K) - len_K
    return np.repeat(start_K - offset_K, len_K) + np.arange(total)


class BevRasterizer:
    """Renders ego-centric bird's-eye frames of one lane graph (see the module docstring)."""

    def __init__(self, graph: LaneGraph, cfg: RasterConfig = RasterConfig()) -> None:
        """Precompute, in the world frame, every lane chunk's drivable polygon and its two
        boundary polylines, and the chunk bounding boxes used to cull lanes far from the ego."""
        self.graph = graph
        self.cfg = cfg
        self._cull_radius = 0.75 * cfg.size * cfg.resolution
        polys, lines, boxes = [], [], []
        for lane in graph.lanes.values():
            centre_P2 = np.asarray(lane.centerline_P2, dtype=np.float64)
            heading_P = np.asarray(lane.heading_P, dtype=np.float64)
            normal_P2 = np.stack([-np.sin(heading_P), np.cos(heading_P)], axis=1)
            left_P2 = centre_P2 + 0.5 * lane.width * normal_P2
            right_P2 = centre_P2 - 0.5 * lane.width * normal_P2
            n = len(centre_P2)
            if n < 2:
                continue
            for i0 in range(0, n - 1, _CHUNK - 1):
                i1 = min(i0 + _CHUNK, n)
                left, right = left_P2[i0:i1], right_P2[i0:i1]
                poly = np.concatenate([left, right[::-1]])
                polys.append(poly)
                lines += [left, right]
                boxes.append(np.concatenate([poly.min(0), poly.max(0)]))
        self._box_K4 = np.array(boxes, dtype=np.float64).reshape(-1, 4)
        self._poly_len_K = np.array([len(p) for p in polys], dtype=np.int64)
        self._poly_start_K = np.cumsum(self._poly_len_K) - self._poly_len_K
        self._poly_Q2 = np.concatenate(polys) if polys else np.zeros((0, 2))
        # Two boundary polylines per chunk, chunk k's at 2k and 2k + 1.
        self._line_len_L = np.array([len(p) for p in lines], dtype=np.int64)
        self._line_start_L = np.cumsum(self._line_len_L) - self._line_len_L
        self._line_Q2 = np.concatenate(lines) if lines else np.zeros((0, 2))

    # ------------------------------------------------------------------ geometry
    def _to_pixels(self, world_Q2: np.ndarray, ego_pose: tuple[float, float, float]) -> np.ndarray:
        """World points -> OpenCV fixed-point (column, row) int32, per the module's convention.

        OpenCV puts pixel i's centre at integer i, so the continuous coordinate u of the
        convention is u - 0.5 there."""
        x0, y0, h0 = ego_pose
        c, s = math.cos(h0), math.sin(h0)
        dx = world_Q2[..., 0] - x0
        dy = world_Q2[..., 1] - y0
        fwd = c * dx + s * dy
        left = -s * dx + c * dy
        half = 0.5 * self.cfg.size
        inv = 1.0 / self.cfg.resolution
        out = np.empty(world_Q2.shape, dtype=np.float64)
        scale = float(1 << _SHIFT)
        out[..., 0] = (half - 0.5 - left * inv) * scale
        out[..., 1] = (half - 0.5 - fwd * inv) * scale
        np.clip(out, -_CLIP, _CLIP, out=out)
        return np.rint(out).astype(np.int32)

    def _visible_chunks(self, ego_xy: tuple[float, float]) -> np.ndarray:
        """Indices of the lane chunks whose bounding box comes within the cull radius."""
        x, y = ego_xy
        box = self._box_K4
        gx = np.maximum(np.maximum(box[:, 0] - x, x - box[:, 2]), 0.0)
        gy = np.maximum(np.maximum(box[:, 1] - y, y - box[:, 3]), 0.0)
        return np.flatnonzero(gx * gx + gy * gy <= self._cull_radius**2)

    def _vehicle_corners(self, vehicles: VehicleStates, rows: np.ndarray,
                         ego_pose: tuple[float, float, float]) -> np.ndarray:
        """Fixed-point pixel corners [len(rows), 4, 2] of the chosen vehicles' rectangles."""
        pos_N2 = np.asarray(vehicles.position_N2, dtype=np.float64)[rows]
        h_N = np.asarray(vehicles.heading_N, dtype=np.float64)[rows]
        # OpenCV fills every pixel within about half a pixel of a polygon; shrinking the
        # rectangle by half a pixel makes that close to lighting the pixels whose centres it
        # covers, and a vehicle never vanishes (at worst one pixel).
        half_px = 0.5 * self.cfg.resolution
        half_l = np.maximum(0.5 * np.asarray(vehicles.length_N, dtype=np.float64)[rows] - half_px, 0.0)
        half_w = np.maximum(0.5 * np.asarray(vehicles.width_N, dtype=np.float64)[rows] - half_px, 0.0)
        fwd_N2 = np.stack([np.cos(h_N), np.sin(h_N)], axis=1)
        side_N2 = np.stack([-fwd_N2[:, 1], fwd_N2[:, 0]], axis=1)
        sign_42 = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)
        corners_N42 = (pos_N2[:, None]
                       + sign_42[None, :, :1] * (half_l[:, None, None] * fwd_N2[:, None])
                       + sign_42[None, :, 1:] * (half_w[:, None, None] * side_N2[:, None]))
        return self._to_pixels(corners_N42, ego_pose)

    # ------------------------------------------------------------------ drawing
    def render(self, ego_pose: tuple[float, float, float], vehicles: VehicleStates,
               route_points: list[np.ndarray] | None = None) -> np.ndarray:
        """One frame around `ego_pose` = (x, y, heading) in the world frame.

        `vehicles` has the ego at index 0; `route_points` are world-frame polylines [P, 2]
        (non-finite rows are dropped). Returns uint8 [C, H, W], values 0 or 255,
        C = len(CHANNELS)."""
        size = self.cfg.size
        frame_CHW = np.zeros((len(CHANNELS), size, size), dtype=np.uint8)
        drivable, markings, others, ego, route = frame_CHW
        pose = (float(ego_pose[0]), float(ego_pose[1]), float(ego_pose[2]))

        vis_K = self._visible_chunks((pose[0], pose[1]))
        if len(vis_K):
            # Drivable: one fill per chunk, since one fillPoly call over several polygons
            # is even-odd (overlaps of adjacent lanes would come out as holes).
            plen_K = self._poly_len_K[vis_K]
            pts = self._to_pixels(self._poly_Q2[_concat_index(self._poly_start_K[vis_K], plen_K)], pose)
            for poly in np.split(pts, np.cumsum(plen_K)[:-1]):
                cv2.fillPoly(drivable, [poly], 255, cv2.LINE_8, _SHIFT)
            vis_L = np.stack([2 * vis_K, 2 * vis_K + 1], axis=1).reshape(-1)
            llen_L = self._line_len_L[vis_L]
            pts = self._to_pixels(self._line_Q2[_concat_index(self._line_start_L[vis_L], llen_L)], pose)
            cv2.polylines(markings, np.split(pts, np.cumsum(llen_L)[:-1]), False, 255, 1, cv2.LINE_8, _SHIFT)

        n = len(vehicles.position_N2)
        if n:
            pos_N2 = np.asarray(vehicles.position_N2, dtype=np.float64)
            reach_N = np.hypot(np.asarray(vehicles.length_N), np.asarray(vehicles.width_N)) * 0.5
            dist_N = np.hypot(pos_N2[:, 0] - pose[0], pos_N2[:, 1] - pose[1])
            near = np.flatnonzero(dist_N <= self._cull_radius + reach_N)
            near_others = near[near > 0]
            if len(near_others):
                for quad in self._vehicle_corners(vehicles, near_others, pose):
                    cv2.fillConvexPoly(others, quad, 255, cv2.LINE_8, _SHIFT)
            if len(near) and near[0] == 0:
                cv2.fillConvexPoly(ego, self._vehicle_corners(vehicles, near[:1], pose)[0], 255,
                                   cv2.LINE_8, _SHIFT)

        if route_points:
            lines = []
            for pts in route_points:
                pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
                pts = pts[np.isfinite(pts).all(axis=1)]
                if len(pts):
                    lines.append(self._to_pixels(pts, pose))
            if lines:
                cv2.polylines(route, lines, False, 255, 2, cv2.LINE_8, _SHIFT)
        return frame_CHW


def colourise(frame_CHW: np.ndarray) -> np.ndarray:
    """A frame [C, H, W] as an RGB uint8 image [H, W, 3] for people: grey drivable area,
    white markings, blue vehicles, green ego, orange route, later channels over earlier."""
    frame_CHW = np.asarray(frame_CHW)
    if frame_CHW.ndim != 3 or frame_CHW.shape[0] != len(CHANNELS):
        raise ValueError(f"expected a frame [{len(CHANNELS)}, H, W] (channels {CHANNELS}), "
                         f"got {frame_CHW.shape}")
    rgb_HW3 = np.zeros((*frame_CHW.shape[1:], 3), dtype=np.uint8)
    for k in range(len(CHANNELS)):
        rgb_HW3[frame_CHW[k] > 0] = COLOURS_C3[k]
    return rgb_HW3


def write_png(frames: np.ndarray, path: str | PathLike[str]) -> None:
    """Write a frame stack [F * C, H, W] (oldest frame first) as one PNG, the frames side
    by side with the oldest on the left: for looking at what an agent observed."""
    frames = np.asarray(frames)
    c = len(CHANNELS)
    if frames.ndim != 3 or frames.shape[0] == 0 or frames.shape[0] % c:
        raise ValueError(f"expected a frame stack [F * {c}, H, W] with F >= 1, got {frames.shape}")
    f, _, h, w = (frames.shape[0] // c, c, *frames.shape[1:])
    tiles = [colourise(frame) for frame in frames.reshape(f, c, h, w)]
    iio.imwrite(path, np.concatenate(tiles, axis=1), extension=".png")
