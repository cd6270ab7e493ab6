"""One scene renderer for every video and figure: the road from the backend-neutral lane
graph, the vehicles from `VehicleStates`, so both backends look the same (no simulator
viewer is involved).

A frame is the map above a panel (legend, caption). The map is north-up at a fixed scale
(`RenderConfig.px_per_m`) and shows the whole lane graph. Its static layer is drawn once,
in `SceneRenderer.__init__`:

- the background, and every lane's drivable area (its centre line widened by +-width/2);
- junction areas: the lanes whose area overlaps a lane they are not linked to (not a
  successor, predecessor or left/right neighbour), i.e. crossing, merging and diverging
  movements (`junction_lanes`), drawn in a lighter asphalt and without markings;
- the mission's target lanes from `target_s` on, tinted, with a finish line at `target_s`;
- lane markings: a dashed line between lanes one may change between (a `left`/`right`
  link), a solid one at every other lane edge;
- the legend in the panel.

Every frame starts from a copy of that layer (`SceneRenderer.static`, read-only), so the
whole road is in every frame, pixel for pixel the same; only the dynamic layer differs: the
ego's trail, its candidate routes (the route waypoints of the observation), every vehicle
to scale with its heading (the front quarter lighter), the ego highlighted, and the
caption. Drawing is OpenCV on uint8 RGB images (anti-aliased vehicles, routes and text).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from scenerep.scene.lane_graph import LaneGraph, polyline
from scenerep.scene.spaces import CANDIDATE_ROUTES, ROUTE_MASK
from scenerep.scene.state import Pose, from_ego_frame
from scenerep.scene.world import Mission, VehicleStates

Colour = tuple[int, int, int]

BACKGROUND: Colour = (226, 230, 220)
ASPHALT: Colour = (88, 90, 96)
JUNCTION: Colour = (120, 116, 108)
MARKING: Colour = (240, 240, 240)
TARGET: Colour = (60, 200, 90)
TARGET_ALPHA = 0.45
FINISH: Colour = (255, 255, 255)
VEHICLE: Colour = (60, 110, 210)
EGO: Colour = (230, 40, 40)
EGO_OUTLINE: Colour = (255, 230, 60)
TRAIL: Colour = (255, 140, 140)
ROUTE_COLOURS: tuple[Colour, ...] = ((255, 150, 0), (200, 70, 255), (0, 210, 230), (255, 90, 160))
"""Colour of the ego's candidate route k (cycled)."""
PANEL: Colour = (36, 38, 44)
TEXT: Colour = (235, 235, 235)
OUTCOME_COLOURS: dict[str, Colour] = {"success": (90, 220, 110), "collision": (255, 80, 80)}
"""Caption colour of an outcome (others: amber)."""

_SHIFT = 4
"""Fractional bits of the fixed-point pixel coordinates handed to OpenCV (1/16 px)."""
_ONE = float(1 << _SHIFT)
_CHUNK = 16
"""Centre-line samples per lane polygon (short enough not to fold over on a curve)."""
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_LINE_H = 20
"""Pixel height of one text row of the panel."""


@dataclass(frozen=True)
class RenderConfig:
    """Scale and layout of the rendered scene."""

    px_per_m: float | None = None
    """Pixels per metre; None: the largest scale (at most `max_px_per_m`) at which the
    map's longer side fits in `max_size` pixels."""
    max_size: int = 960
    """Longest side of the map in pixels when `px_per_m` is None."""
    max_px_per_m: float = 6.0
    """Upper bound of the automatic scale."""
    margin_m: float = 6.0
    """Empty border around the lane graph, in metres."""
    caption_lines: int = 2
    """Text rows of caption under the legend."""
    dash_m: tuple[float, float] = (3.0, 5.0)
    """(dash, gap) lengths of a dashed lane marking, in metres."""

    def __post_init__(self) -> None:
        if self.px_per_m is not None and not (math.isfinite(self.px_per_m) and self.px_per_m > 0):
            raise ValueError(f"RenderConfig.px_per_m must be a finite number > 0 or None, got {self.px_per_m!r}")
        if self.max_size < 64:
            raise ValueError(f"RenderConfig.max_size must be >= 64 pixels, got {self.max_size!r}")
        if self.caption_lines < 1:
            raise ValueError(f"RenderConfig.caption_lines must be >= 1, got {self.caption_lines!r}")


@dataclass(frozen=True)
class LegendItem:
    """One legend entry: a `kind` of swatch ("box", "line", "tint") in `colour`, and its label."""

    label: str
    colour: Colour
    kind: str = "box"


def routes_world(obs: Mapping[str, np.ndarray], pose: Pose | Sequence[float], row: int = 0) -> list[np.ndarray]:
    """The candidate routes of observation row `row` (0: the ego) as world-frame polylines
    [P, 2] of their real waypoints (`pose`: the ego's world pose of that observation);
    a route with no real waypoint is an empty [0, 2] array, so entry k is route k."""
    pose = (float(pose[0]), float(pose[1]), float(pose[2]))
    out = []
    for route_P3, mask_P in zip(np.asarray(obs[CANDIDATE_ROUTES])[row], np.asarray(obs[ROUTE_MASK])[row]):
        pts = route_P3[mask_P.astype(bool), :2]
        out.append(from_ego_frame(pts, None, pose)[0] if len(pts) else np.zeros((0, 2)))
    return out


def junction_lanes(graph: LaneGraph, resolution: float = 0.5, core: float = 0.6) -> frozenset[str]:
    """Lanes in a junction: those whose area overlaps the area of a lane they are not
    linked to (not itself, a successor, a predecessor, or a left/right neighbour).

    Lane areas are taken `core` times as wide as the lane, so lanes side by side (one lane
    width apart) and lanes meeting end to end never count; rasterised at `resolution`
    m/px. Crossing, merging into and diverging from a lane all overlap, so a T-junction's
    box and a roundabout's entry and exit zones are junction areas; a lane change section
    is not."""
    lanes = list(graph.lanes.values())
    if not lanes:
        return frozenset()
    inv = 1.0 / resolution
    masks: list[tuple[int, int, np.ndarray]] = []  # (col0, row0, mask) on a grid aligned to (0, 0)
    for lane in lanes:
        pts = np.asarray(lane.centerline_P2, dtype=np.float64)
        if len(pts) < 2:
            masks.append((0, 0, np.zeros((0, 0), bool)))
            continue
        normal = np.stack([-np.sin(lane.heading_P), np.cos(lane.heading_P)], 1)
        half = 0.5 * core * lane.width
        left, right = pts + half * normal, pts - half * normal
        both = np.concatenate([left, right])
        lo = np.floor(both.min(0) * inv).astype(int) - 1
        hi = np.ceil(both.max(0) * inv).astype(int) + 1
        mask = np.zeros((hi[1] - lo[1] + 1, hi[0] - lo[0] + 1), np.uint8)
        for i0 in range(0, len(pts) - 1, _CHUNK - 1):
            i1 = min(i0 + _CHUNK, len(pts))
            poly = np.concatenate([left[i0:i1], right[i0:i1][::-1]]) * inv - lo
            cv2.fillPoly(mask, [np.rint(poly * _ONE).astype(np.int32)], 1, cv2.LINE_8, _SHIFT)
        masks.append((int(lo[0]), int(lo[1]), mask.astype(bool)))
    predecessors: dict[str, set[str]] = {lane.id: set() for lane in lanes}
    for lane in lanes:
        for nxt in lane.successors:
            predecessors[nxt].add(lane.id)
    found: set[str] = set()
    for a in range(len(lanes)):
        la, (ca, ra, ma) = lanes[a], masks[a]
        linked = {la.id, la.left, la.right, *la.successors, *predecessors[la.id]}
        for b in range(a + 1, len(lanes)):
            lb, (cb, rb, mb) = lanes[b], masks[b]
            if lb.id in linked or la.id in (lb.left, lb.right) or ma.size == 0 or mb.size == 0:
                continue
            c0, c1 = max(ca, cb), min(ca + ma.shape[1], cb + mb.shape[1])
            r0, r1 = max(ra, rb), min(ra + ma.shape[0], rb + mb.shape[0])
            if c0 >= c1 or r0 >= r1:
                continue
            if np.any(ma[r0 - ra:r1 - ra, c0 - ca:c1 - ca] & mb[r0 - rb:r1 - rb, c0 - cb:c1 - cb]):
                found.update((la.id, lb.id))
    return frozenset(found)


def _boundaries(lane) -> tuple[np.ndarray, np.ndarray]:
    """World-frame left and right boundary polylines of a lane."""
    pts = np.asarray(lane.centerline_P2, dtype=np.float64)
    normal = np.stack([-np.sin(lane.heading_P), np.cos(lane.heading_P)], 1)
    return pts + 0.5 * lane.width * normal, pts - 0.5 * lane.width * normal


def _dashes(line_P2: np.ndarray, dash: float, gap: float) -> list[np.ndarray]:
    """The dashes of a dashed line along a polyline: pieces `dash` long every `dash + gap`."""
    if len(line_P2) < 2:
        return []
    fine, _ = polyline(line_P2, spacing=0.25)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(fine, axis=0).T))])
    on = (s % (dash + gap)) < dash
    pieces, start = [], None
    for i, flag in enumerate(on):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            if i - start >= 2:
                pieces.append(fine[start:i])
            start = None
    if start is not None and len(fine) - start >= 2:
        pieces.append(fine[start:])
    return pieces


def _colour(c: Sequence[int]) -> tuple[int, int, int]:
    return int(c[0]), int(c[1]), int(c[2])


class SceneRenderer:
    """Frames of one lane graph (and mission): the static road layer is drawn once here,
    every frame is a copy of it with the dynamic layer on top (see the module docstring)."""

    def __init__(self, graph: LaneGraph, mission: Mission | None = None, config: RenderConfig = RenderConfig(),
                 legend: Sequence[LegendItem] = ()) -> None:
        self.graph = graph
        self.mission = mission
        self.config = cfg = config
        pts = np.concatenate([lane.centerline_P2 for lane in graph.lanes.values()]) if graph.lanes \
            else np.zeros((1, 2))
        reach = max((lane.width for lane in graph.lanes.values()), default=0.0)
        lo = pts.min(0) - cfg.margin_m - reach
        hi = pts.max(0) + cfg.margin_m + reach
        span = hi - lo
        scale = cfg.px_per_m if cfg.px_per_m is not None else min(cfg.max_px_per_m, cfg.max_size / float(span.max()))
        self.px_per_m = float(scale)
        map_w, map_h = (math.ceil(v * scale) for v in span)
        self.legend = (LegendItem("ego", EGO), LegendItem("vehicle", VEHICLE),
                       LegendItem("candidate route", ROUTE_COLOURS[0], "line"),
                       LegendItem("target lane", TARGET, "tint"), LegendItem("junction", JUNCTION, "tint"),
                       *legend)
        width = max(map_w, self._legend_width() + 16)
        width += -width % 16  # video codecs want sizes in 16-px blocks
        map_h += -map_h % 16
        self.panel_height = _LINE_H * (1 + cfg.caption_lines) + 8
        self.panel_height += -self.panel_height % 16
        self.map_height, self.width = map_h, width
        # World (x, y) -> pixel (col, row): north up, the graph centred in the map.
        self._x0 = float(lo[0]) - 0.5 * (width / scale - span[0])
        self._y1 = float(hi[1]) + 0.5 * (map_h / scale - span[1])
        self.junctions = junction_lanes(graph)
        self._panels: dict[int, np.ndarray] = {}
        static = np.empty((map_h + self.panel_height, width, 3), np.uint8)
        static[:map_h] = BACKGROUND
        self._draw_road(static[:map_h])
        static[map_h:] = self.panel(width)
        static.flags.writeable = False
        self._static = static

    # ------------------------------------------------------------------ geometry
    @property
    def static(self) -> np.ndarray:
        """The static layer [H, W, 3] (read-only): the road and the panel with its legend."""
        return self._static

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of a full frame."""
        return self._static.shape[0], self._static.shape[1]

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        """World points [..., 2] -> continuous pixel (column, row) [..., 2] of the map
        (pixel i's centre at i)."""
        xy = np.asarray(xy, dtype=np.float64)
        out = np.empty(xy.shape, np.float64)
        out[..., 0] = (xy[..., 0] - self._x0) * self.px_per_m - 0.5
        out[..., 1] = (self._y1 - xy[..., 1]) * self.px_per_m - 0.5
        return out

    def _fixed(self, xy: np.ndarray) -> np.ndarray:
        """World points -> OpenCV fixed-point pixel coordinates (int32)."""
        return np.rint(np.clip(self.to_px(xy), -1e6, 1e6) * _ONE).astype(np.int32)

    def extent(self) -> tuple[float, float, float, float]:
        """World (left, right, bottom, top) of the map's pixel edges, for matplotlib `imshow`."""
        return (self._x0, self._x0 + self.width / self.px_per_m,
                self._y1 - self.map_height / self.px_per_m, self._y1)

    # ------------------------------------------------------------------ static layer
    def _draw_road(self, img: np.ndarray) -> None:
        lanes = list(self.graph.lanes.values())
        for junction in (False, True):  # junction areas over the plain lanes
            for lane in lanes:
                if (lane.id in self.junctions) == junction:
                    self._fill_lane(img, lane, JUNCTION if junction else ASPHALT)
        if self.mission is not None:
            tint = img.copy()
            for lane_id in self.mission.target_lanes:
                lane = self.graph.lanes.get(lane_id)
                if lane is not None:
                    self._fill_lane(tint, lane, TARGET, s_from=self.mission.target_s)
            cv2.addWeighted(tint, TARGET_ALPHA, img, 1.0 - TARGET_ALPHA, 0.0, dst=img)
        thick = max(1, round(0.15 * self.px_per_m))
        dash, gap = self.config.dash_m
        for lane in lanes:
            if lane.id in self.junctions:
                continue
            left, right = _boundaries(lane)
            for line, neighbour, draw_dashed in ((left, lane.left, True), (right, lane.right, False)):
                if neighbour is None:
                    self.polyline(img, line, MARKING, thick, aa=True)
                elif draw_dashed:  # a shared, dashed edge is drawn once, by the lane on its right
                    for piece in _dashes(line, dash, gap):
                        self.polyline(img, piece, MARKING, thick, aa=True)
        if self.mission is not None:
            for lane_id in self.mission.target_lanes:
                lane = self.graph.lanes.get(lane_id)
                if lane is None or len(lane.centerline_P2) < 2:
                    continue
                i = int(np.clip(np.searchsorted(lane.arclength_P, self.mission.target_s), 0,
                                len(lane.centerline_P2) - 1))
                h, c = lane.heading_P[i], lane.centerline_P2[i]
                n = 0.5 * lane.width * np.array([-np.sin(h), np.cos(h)])
                self.polyline(img, np.stack([c + n, c - n]), FINISH, max(2, round(0.4 * self.px_per_m)))

    def _fill_lane(self, img: np.ndarray, lane, colour: Colour, s_from: float = 0.0) -> None:
        """Fill a lane's area (from arclength `s_from` on), one polygon per chunk (one fill
        of several overlapping polygons would be even-odd)."""
        left, right = _boundaries(lane)
        first = int(np.searchsorted(lane.arclength_P, s_from)) if s_from > 0 else 0
        n = len(left)
        for i0 in range(first, n - 1, _CHUNK - 1):
            i1 = min(i0 + _CHUNK, n)
            poly = np.concatenate([left[i0:i1], right[i0:i1][::-1]])
            cv2.fillPoly(img, [self._fixed(poly)], colour, cv2.LINE_8, _SHIFT)

    def _legend_width(self) -> int:
        return sum(30 + cv2.getTextSize(item.label, _FONT, 0.45, 1)[0][0] + 16 for item in self.legend)

    def panel(self, width: int) -> np.ndarray:
        """A blank panel [panel_height, width, 3] with the legend (read-only, cached per width)."""
        if width not in self._panels:
            p = np.empty((self.panel_height, width, 3), np.uint8)
            p[:] = PANEL
            x, y = 8, 4 + _LINE_H // 2
            for item in self.legend:
                sw = (x, y - 6, x + 22, y + 6)
                if item.kind == "line":
                    cv2.line(p, (sw[0], y), (sw[2], y), item.colour, 3, cv2.LINE_AA)
                    for cx in (sw[0] + 3, sw[2] - 3):
                        cv2.circle(p, (cx, y), 3, item.colour, -1, cv2.LINE_AA)
                elif item.kind == "tint":
                    cv2.rectangle(p, sw[:2], sw[2:], ASPHALT, -1)
                    blend = np.array(item.colour) * (TARGET_ALPHA if item.colour == TARGET else 1.0) \
                        + np.array(ASPHALT) * ((1 - TARGET_ALPHA) if item.colour == TARGET else 0.0)
                    cv2.rectangle(p, (sw[0] + 2, sw[1] + 2), (sw[2] - 2, sw[3] - 2), _colour(blend), -1)
                else:
                    cv2.rectangle(p, sw[:2], sw[2:], item.colour, -1)
                x += 30
                cv2.putText(p, item.label, (x, y + 5), _FONT, 0.45, TEXT, 1, cv2.LINE_AA)
                x += cv2.getTextSize(item.label, _FONT, 0.45, 1)[0][0] + 16
            p.flags.writeable = False
            self._panels[width] = p
        return self._panels[width]

    # ------------------------------------------------------------------ dynamic layer
    def polyline(self, img: np.ndarray, pts_P2: np.ndarray, colour: Sequence[int], thickness: int = 2,
                 aa: bool = True) -> None:
        """Draw a world-frame polyline (non-finite rows dropped) onto a map image."""
        pts = np.asarray(pts_P2, dtype=np.float64).reshape(-1, 2)
        pts = pts[np.isfinite(pts).all(1)]
        if len(pts) >= 2:
            cv2.polylines(img, [self._fixed(pts)], False, _colour(colour), int(thickness),
                          cv2.LINE_AA if aa else cv2.LINE_8, _SHIFT)

    def dot(self, img: np.ndarray, xy: Sequence[float], radius_px: float, colour: Sequence[int],
            thickness: int = -1) -> None:
        """A filled (or, with thickness > 0, outlined) circle at a world point."""
        c = self._fixed(np.asarray(xy, dtype=np.float64))
        cv2.circle(img, (int(c[0]), int(c[1])), round(radius_px * _ONE), _colour(colour), thickness,
                   cv2.LINE_AA, _SHIFT)

    def text(self, img: np.ndarray, xy: Sequence[float], label: str, colour: Sequence[int] = (255, 255, 255),
             scale: float = 0.45, offset_px: tuple[int, int] = (4, -4)) -> None:
        """A label at a world point (shifted by `offset_px`), with a dark outline to read on any ground."""
        c = self.to_px(np.asarray(xy, dtype=np.float64))
        text_at(img, (c[0] + offset_px[0], c[1] + offset_px[1]), label, colour, scale)

    def vehicles(self, img: np.ndarray, vehicles: VehicleStates, ego: bool = True) -> None:
        """Every vehicle as its oriented rectangle to scale, the front quarter lighter (the
        heading); the ego (index 0) red with a yellow outline when `ego`."""
        pos = np.asarray(vehicles.position_N2, dtype=np.float64).reshape(-1, 2)
        if not len(pos):
            return
        h = np.asarray(vehicles.heading_N, dtype=np.float64)
        half_l = 0.5 * np.asarray(vehicles.length_N, dtype=np.float64)
        half_w = 0.5 * np.asarray(vehicles.width_N, dtype=np.float64)
        fwd = np.stack([np.cos(h), np.sin(h)], 1)
        side = np.stack([-fwd[:, 1], fwd[:, 0]], 1)
        sign = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)
        body = (pos[:, None] + sign[None, :, :1] * (half_l[:, None, None] * fwd[:, None])
                + sign[None, :, 1:] * (half_w[:, None, None] * side[:, None]))
        front_sign = np.array([[1, 1], [1, -1], [0.5, -1], [0.5, 1]], dtype=np.float64)
        front = (pos[:, None] + front_sign[None, :, :1] * (half_l[:, None, None] * fwd[:, None])
                 + front_sign[None, :, 1:] * (half_w[:, None, None] * side[:, None]))
        body_px, front_px = self._fixed(body), self._fixed(front)
        order = list(range(1, len(pos))) + [0]  # the ego last, on top
        for i in order:
            is_ego = ego and i == 0
            fill = EGO if is_ego else VEHICLE
            light = tuple(int(c + 0.55 * (255 - c)) for c in fill)
            cv2.fillConvexPoly(img, body_px[i], fill, cv2.LINE_AA, _SHIFT)
            cv2.fillConvexPoly(img, front_px[i], light, cv2.LINE_AA, _SHIFT)
            cv2.polylines(img, [body_px[i]], True, EGO_OUTLINE if is_ego else (25, 40, 80),
                          2 if is_ego else 1, cv2.LINE_AA, _SHIFT)

    def routes(self, img: np.ndarray, routes: Sequence[np.ndarray], colours: Sequence[Sequence[int]] | None = None,
               thickness: int | None = None) -> None:
        """Candidate routes (world polylines [P, 2]) with a dot on every waypoint; route k
        in `colours[k]` (default `ROUTE_COLOURS`)."""
        colours = colours or ROUTE_COLOURS
        thick = thickness or max(2, round(0.35 * self.px_per_m))
        for k, pts in enumerate(routes):
            pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
            if not len(pts):
                continue
            c = colours[k % len(colours)]
            self.polyline(img, pts, c, thick)
            for p in pts:
                self.dot(img, p, max(1.5, 0.3 * self.px_per_m), c)

    def draw(self, img: np.ndarray, vehicles: VehicleStates, routes: Sequence[np.ndarray] = (),
             trail: np.ndarray | None = None) -> None:
        """The dynamic layer of a map image: trail, routes, then vehicles."""
        if trail is not None and len(trail) >= 2:
            self.polyline(img, trail, TRAIL, max(1, round(0.25 * self.px_per_m)))
        self.routes(img, routes)
        self.vehicles(img, vehicles)

    def caption(self, panel: np.ndarray, lines: Sequence[str], outcome: str | None = None) -> None:
        """Write caption lines into a panel (under the legend); the outcome, if any, at the
        end of the last line in its colour."""
        lines = list(lines)[: self.config.caption_lines]
        y = 4 + _LINE_H + _LINE_H // 2 + 5
        for line in lines:
            cv2.putText(panel, line, (8, y), _FONT, 0.5, TEXT, 1, cv2.LINE_AA)
            y += _LINE_H
        if outcome is not None:
            label = f"outcome: {outcome}"
            size = cv2.getTextSize(label, _FONT, 0.6, 2)[0]
            org = (panel.shape[1] - size[0] - 10, 4 + _LINE_H * len(lines) + _LINE_H // 2 + 5)
            cv2.putText(panel, label, org, _FONT, 0.6, OUTCOME_COLOURS.get(outcome, (255, 190, 60)), 2, cv2.LINE_AA)

    def frame(self, vehicles: VehicleStates, routes: Sequence[np.ndarray] = (), caption: Sequence[str] = (),
              outcome: str | None = None, trail: np.ndarray | None = None) -> np.ndarray:
        """A full frame [H, W, 3]: the static layer, the vehicles (ego at index 0), the
        ego's candidate routes (world polylines) and trail, the caption and outcome."""
        img = self._static.copy()
        self.draw(img[: self.map_height], vehicles, routes, trail)
        self.caption(img[self.map_height:], caption, outcome)
        return img

    def window_box(self, centre_xy: Sequence[float], width_m: float, height_m: float) -> tuple[int, int, int, int]:
        """(first column, first row, width, height) in map pixels of the window `width_m` x
        `height_m` around a world point, its sizes rounded up to 16 px."""
        w = round(width_m * self.px_per_m)
        h = round(height_m * self.px_per_m)
        w, h = w + (-w % 16), h + (-h % 16)
        c = self.to_px(np.asarray(centre_xy, dtype=np.float64))
        return round(c[0]) - w // 2, round(c[1]) - h // 2, w, h

    def window(self, map_img: np.ndarray, centre_xy: Sequence[float], width_m: float, height_m: float) -> np.ndarray:
        """The part of a map image [map_height, width, 3] around a world point, `width_m` x
        `height_m` (a copy; background colour beyond the map), sizes rounded to 16 px."""
        c0, r0, w, h = self.window_box(centre_xy, width_m, height_m)
        out = np.empty((h, w, 3), np.uint8)
        out[:] = BACKGROUND
        rows = slice(max(r0, 0), max(min(r0 + h, map_img.shape[0]), 0))
        cols = slice(max(c0, 0), max(min(c0 + w, map_img.shape[1]), 0))
        src = map_img[rows, cols]
        out[max(-r0, 0):max(-r0, 0) + src.shape[0], max(-c0, 0):max(-c0, 0) + src.shape[1]] = src
        return out


def text_at(img: np.ndarray, px: Sequence[float], label: str, colour: Sequence[int] = (255, 255, 255),
            scale: float = 0.45) -> None:
    """A label with its baseline's start at pixel (column, row), outlined dark to read on any ground."""
    org = (round(px[0]), round(px[1]))
    cv2.putText(img, label, org, _FONT, scale, (20, 20, 20), 3, cv2.LINE_AA)
    cv2.putText(img, label, org, _FONT, scale, _colour(colour), 1, cv2.LINE_AA)
