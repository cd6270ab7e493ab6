"""Road networks of the scenarios, built from highway-env lanes.

Geometry follows the authors' SUMO networks (`paper-scenarios.md`): lanes 3.2 m wide,
right-hand traffic. Coordinates here are highway-env's own (x east, y SOUTH: its screen
convention); the backend flips y when it builds the right-handed lane graph.
Lane index 0 is the rightmost lane of a road, as in SUMO.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.road import RoadNetwork

W = 3.2  # lane width (m)
C, S, N = LineType.CONTINUOUS, LineType.STRIPED, LineType.NONE
LaneIndex = tuple[str, str, int]


@dataclass
class Flow:
    """Traffic entering at `lane` and following the nodes of `route`; `rate` in veh/h."""

    lane: LaneIndex
    route: tuple[str, ...]
    rate: float


@dataclass
class Layout:
    """A scenario's road network, traffic flows and ego mission (highway-env terms)."""

    network: RoadNetwork
    flows: list[Flow]
    ego_start: LaneIndex
    ego_start_s: tuple[float, float]
    ego_destination: str
    target: list[LaneIndex]
    target_s: float
    speed_limit: float
    static_vehicles: list[tuple[LaneIndex, float, float]] = field(default_factory=list)
    """(lane, s, speed) of scripted slow vehicles (the overtake task)."""
    junction_roads: frozenset[tuple[str, str]] = frozenset()
    """Connector roads through junctions: a minor-road vehicle moving on one is committed."""


def _straight(net, a, b, start, end, lines, priority=0, speed=13.9):
    net.add_lane(a, b, StraightLane(start, end, width=W, line_types=lines, priority=priority, speed_limit=speed))


def _arc(net, a, b, center, radius, phase0, phase1, clockwise, lines=(N, N), priority=0, speed=13.9):
    net.add_lane(
        a,
        b,
        CircularLane(center, radius, phase0, phase1, clockwise=clockwise, width=W,
                     line_types=lines, priority=priority, speed_limit=speed),
    )


def left_turn(rate: float) -> Layout:
    """Unsignalised T-junction. Major road east-west (2 lanes each way), minor road from the
    south (2 lanes one-way towards the junction). Junction box x in [-15.2, 8.8]."""
    net = RoadNetwork()
    wx, ex = -65.0, 50.0  # arm ends
    cy = 2 * W + 5.6  # where the minor road ends
    jw_x = 0.5 * W - (cy + 1.5 * W)  # west edge of the junction box (left-turn arcs end here)
    je_x = 0.5 * W + (cy - 1.5 * W)  # east edge (the right turn ends here)
    # Eastbound (south half, y > 0): lane 0 outer at y = 4.8, lane 1 inner at y = 1.6.
    for i, y in enumerate((1.5 * W, 0.5 * W)):
        lines = (S, C) if i == 0 else (N, S)
        _straight(net, "w_in", "jw", [wx, y], [jw_x, y], lines, priority=1)
        _straight(net, "jw", "je", [jw_x, y], [je_x, y], (N, N), priority=1)
        _straight(net, "je", "e_out", [je_x, y], [ex, y], lines, priority=1)
    # Westbound (north half, y < 0): lane 0 outer at y = -4.8, lane 1 inner at y = -1.6.
    for i, y in enumerate((-1.5 * W, -0.5 * W)):
        lines = (S, C) if i == 0 else (C, S)
        _straight(net, "e_in", "jx", [ex, y], [je_x, y], lines, priority=1)
        _straight(net, "jx", "jw2", [je_x, y], [jw_x, y], (N, N), priority=1)
        _straight(net, "jw2", "w_out", [jw_x, y], [wx, y], lines, priority=1)
    # Minor road: one-way northbound (towards -y), lane 0 at x = 1.6, lane 1 at x = -1.6,
    # ending 5.6 m short of the major road's near edge (as the authors' network).
    for i, x in enumerate((0.5 * W, -0.5 * W)):
        _straight(net, "s_in", "js", [x, cy + 54.0], [x, cy], (S, C) if i == 0 else (C, S))
    # Left turn: quarter circles centred at (jw_x, cy), from each minor lane to the westbound
    # lane of the same index (lane 0 -> outer, lane 1 -> inner).
    for x in (0.5 * W, -0.5 * W):
        _arc(net, "js", "jw2", [jw_x, cy], x - jw_x, 0.0, -np.pi / 2, clockwise=False)
    # Right turn from lane 0 onto the eastbound outer lane.
    r_right = cy - 1.5 * W
    _arc(net, "js", "je", [0.5 * W + r_right, cy], r_right, np.pi, 3 * np.pi / 2, clockwise=True)
    flows = [
        *(Flow(("w_in", "jw", i), ("w_in", "jw", "je", "e_out"), rate) for i in (0, 1)),
        *(Flow(("e_in", "jx", i), ("e_in", "jx", "jw2", "w_out"), rate) for i in (0, 1)),
        Flow(("s_in", "js", 0), ("s_in", "js", "je", "e_out"), rate),
    ]
    return Layout(net, flows, ("s_in", "js", 1), (10.0, 30.0), "w_out",
                  [("jw2", "w_out", 0)], target_s=20.0, speed_limit=13.9,
                  junction_roads=frozenset({("js", "jw2"), ("js", "je")}))


def double_merge(rate: float) -> Layout:
    """Two 1-lane entrances (30 degrees, left and right) join a 2-lane segment of 197 m that
    splits into a straight-on exit (from the right lane) and a left-bearing exit (40 degrees,
    from the left lane). Flows from each entrance to each exit weave across the segment."""
    net = RoadNetwork()
    # 80 km/h: faster than the ego can drive (10 m/s), so weaving traffic closes on it fast;
    # the authors' network says 30 m/s, which our IDM traffic cannot weave at on 197 m.
    sp = 22.2
    L = 197.0
    a30 = np.deg2rad(30.0)
    y_left, y_right = -0.5 * W, 0.5 * W  # segment: lane 1 (left) at y=-1.6, lane 0 at +1.6
    _straight(net, "a", "m0", [-37 * np.cos(a30), y_left - 37 * np.sin(a30)], [0.0, y_left], (C, C), speed=sp)
    _straight(net, "c", "m0", [-36 * np.cos(a30), y_right + 36 * np.sin(a30)], [0.0, y_right], (C, C), speed=sp)
    _straight(net, "m0", "m1", [0.0, y_right], [L, y_right], (S, C), speed=sp)
    _straight(net, "m0", "m1", [0.0, y_left], [L, y_left], (C, N), speed=sp)
    a40 = np.deg2rad(40.0)
    _straight(net, "m1", "b", [L, y_right], [L + 35.0, y_right], (C, C), speed=sp)
    _straight(net, "m1", "d", [L, y_left], [L + 28 * np.cos(a40), y_left - 28 * np.sin(a40)], (C, C), speed=sp)
    flows = [
        Flow(("a", "m0", 0), ("a", "m0", "m1", "b"), rate),
        Flow(("a", "m0", 0), ("a", "m0", "m1", "d"), rate),
        Flow(("c", "m0", 0), ("c", "m0", "m1", "b"), rate),
        Flow(("c", "m0", 0), ("c", "m0", "m1", "d"), rate),
    ]
    return Layout(net, flows, ("a", "m0", 0), (5.0, 25.0), "b", [("m1", "b", 0)],
                  target_s=5.0, speed_limit=sp)


#: Roundabout arms by direction: angle of the arm axis in highway-env coordinates.
ARMS = {"east": 0.0, "north": -np.pi / 2, "west": np.pi, "south": np.pi / 2}
ORDER = ("east", "north", "west", "south")  # anticlockwise, as traffic circulates


def roundabout(rate: float, exit_arm: str) -> Layout:
    """4-arm roundabout: 2-lane ring (outer lane centre radius 41.6 m, quarter segments
    ~65 m) and 1-lane arms in and out joined to the ring by tangent arcs (radius 10 m).
    Anticlockwise circulation; from the east, exits come north, west, south."""
    net = RoadNetwork()
    R = 41.6  # outer ring lane (index 0) centre radius; inner lane (1) at R - W
    rf = 10.0  # radius of the entry/exit arcs
    off = 0.5 * W  # arm lanes sit this far either side of the arm axis
    arm_len = 25.0
    sp_ring, sp_arm = 13.9, 13.9
    cx = np.sqrt((R + rf) ** 2 - (off + rf) ** 2)  # where the arcs leave the arm lines
    beta = np.arctan2(off + rf, cx)  # ring phase of the tangent points, either side of the arm

    def rot(p, th):
        c, s = np.cos(th), np.sin(th)
        return np.array([c * p[0] - s * p[1], s * p[0] + c * p[1]])

    for k, arm in enumerate(ORDER):
        th = ARMS[arm]
        nxt = ORDER[(k + 1) % 4]
        th_next = ARMS[nxt]
        # Ring: exit point x_arm at phase th+beta, entry point e_arm at th-beta (anticlockwise
        # = decreasing phase in these coordinates), then on to the next arm's exit point.
        for lane_id, r in enumerate((R, R - W)):
            lines = (N, C) if lane_id == 0 else (S, N)
            _arc(net, f"x_{arm}", f"e_{arm}", [0, 0], r, th + beta, th - beta, False, lines, priority=1, speed=sp_ring)
            end = th_next + beta
            while end > th - beta:
                end -= 2 * np.pi
            _arc(net, f"e_{arm}", f"x_{nxt}", [0, 0], r, th - beta, end, False, lines, priority=1, speed=sp_ring)
        # Entry: straight in on the arm's "north" side (relative y = -off), then an arc
        # turning right onto the outer ring lane.
        p_far, p_arc = rot([cx + arm_len, -off], th), rot([cx, -off], th)
        _straight(net, f"i_{arm}", f"f_{arm}", p_far, p_arc, (C, C), speed=sp_arm)
        c_in = rot([cx, -off - rf], th)
        _arc(net, f"f_{arm}", f"e_{arm}", c_in, rf, th + np.pi / 2, th + np.pi - beta, True, (N, N), speed=sp_arm)
        # Exit: an arc from the outer ring lane onto the arm's other side, then straight out.
        c_out = rot([cx, off + rf], th)
        _arc(net, f"x_{arm}", f"g_{arm}", c_out, rf, th - np.pi + beta, th - np.pi / 2, True, (N, N), speed=sp_arm)
        _straight(net, f"g_{arm}", f"o_{arm}", rot([cx, off], th), rot([cx + arm_len, off], th), (C, C), speed=sp_arm)

    def ring_route(src: str, dst: str) -> tuple[str, ...]:
        k0, k1 = ORDER.index(src), ORDER.index(dst)
        nodes = [f"i_{src}", f"f_{src}", f"e_{src}"]
        k = k0
        while True:
            k = (k + 1) % 4
            nodes.append(f"x_{ORDER[k]}")
            if k == k1:
                break
            nodes.append(f"e_{ORDER[k]}")
        return (*nodes, f"g_{dst}", f"o_{dst}")

    flows = [
        Flow((f"i_{src}", f"f_{src}", 0), ring_route(src, dst), rate)
        for src in ("south", "west", "north")
        for dst in ORDER
        if dst != src
    ]
    # Traffic already circulating on the inner lane, heading south (50 veh/h in the paper).
    flows.append(Flow(("e_north", "x_west", 1), ("e_north", "x_west", "e_west", "x_south", "g_south", "o_south"),
                      rate * 50.0 / 80.0))
    return Layout(net, flows, ("i_east", "f_east", 0), (2.0, 18.0), f"o_{exit_arm}",
                  [(f"g_{exit_arm}", f"o_{exit_arm}", 0)], target_s=5.0, speed_limit=sp_ring,
                  junction_roads=frozenset((f"f_{arm}", f"e_{arm}") for arm in ORDER))


def overtake(rate: float) -> Layout:
    """Small learning task: a straight 2-lane one-way road; a slow car (2.5 m/s) starts about
    22 m ahead in the ego's lane. Success at 50 m within 15 s: pass it on the left, or keep
    a speed that reaches the line before catching it up. A uniformly random policy succeeds
    in about a third of the episodes and collides in the rest."""
    net = RoadNetwork()
    for i, y in enumerate((0.5 * W, -0.5 * W)):
        lines = (S, C) if i == 0 else (C, S)
        _straight(net, "s", "m", [0.0, y], [50.0, y], lines, speed=13.9)
        _straight(net, "m", "t", [50.0, y], [90.0, y], lines, speed=13.9)
    return Layout(net, [], ("s", "m", 0), (0.0, 5.0), "t", [("m", "t", 0), ("m", "t", 1)],
                  target_s=0.0, speed_limit=13.9, static_vehicles=[(("s", "m", 0), 22.0, 2.5)])


def build(name: str, rate: float) -> Layout:
    """The layout of scenario `name` at flow `rate` (veh/h per flow)."""
    builders = {
        "left_turn": lambda: left_turn(rate),
        "double_merge": lambda: double_merge(rate),
        "roundabout_a": lambda: roundabout(rate, "north"),
        "roundabout_b": lambda: roundabout(rate, "west"),
        "roundabout_c": lambda: roundabout(rate, "south"),
        "overtake": lambda: overtake(rate),
    }
    if name not in builders:
        raise ValueError(f"highway backend has no scenario {name!r}; valid: {', '.join(builders)}")
    return builders[name]()


def lane_polyline(lane: AbstractLane, spacing: float = 1.0) -> np.ndarray:
    """Centre-line points of a highway-env lane every `spacing` metres (highway-env coords)."""
    n = max(int(np.ceil(lane.length / spacing)), 1) + 1
    s = np.linspace(0.0, lane.length, n)
    return np.array([lane.position(si, 0.0) for si in s])
