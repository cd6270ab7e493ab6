"""The five scenarios' road networks as SUMO plain XML, and their traffic routes.

Each network is written as node / edge / connection files (SUMO's "plain XML") from the
definitions below and turned into a `.net.xml` by `netconvert` from the eclipse-sumo
wheel. Geometry follows the highway backend (`scenerep.backends.highway.roads`) and the
authors' networks (`paper-scenarios.md`): lanes 3.2 m wide, right-hand traffic, lane
index 0 the rightmost lane of an edge. SUMO's frame is already right-handed (x east,
y north); normalisation is switched off, so the coordinates below are the world frame
of the lane graph, the same as the highway backend's (its y flipped).

Nothing here imports SMARTS: this module only writes XML and runs netconvert.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
from dataclasses import asdict, dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

W = 3.2  # lane width (m)


@dataclass(frozen=True)
class Node:
    id: str
    x: float
    y: float
    type: str = "priority"


@dataclass(frozen=True)
class Edge:
    id: str
    src: str
    dst: str
    lanes: int
    speed: float
    priority: int = 1
    shape: tuple[tuple[float, float], ...] = ()
    spread: str = "right"  # "right": lanes to the right of the line (two-way roads); "center"


@dataclass(frozen=True)
class Conn:
    src: str
    dst: str
    src_lane: int
    dst_lane: int


@dataclass(frozen=True)
class FlowDef:
    """A SUMO flow: it departs on `begin` = (edge, lane, offset) and follows `edges`."""

    edges: tuple[str, ...]
    lane: int
    rate_scale: float = 1.0
    """Multiplies the scenario's per-flow rate (the roundabout's inner-ring flow: 50/80)."""
    end_lane: int | str = "random"


@dataclass(frozen=True)
class NetworkDef:
    """A scenario's network, its traffic routes and the ego's mission (SUMO terms)."""

    name: str
    nodes: tuple[Node, ...]
    edges: tuple[Edge, ...]
    connections: tuple[Conn, ...]
    flows: tuple[FlowDef, ...]
    ego_start_lane: str
    """SUMO lane id of the lane the ego starts on."""
    ego_start_s: tuple[float, float]
    """Range of the ego's start offset along that lane (m)."""
    ego_route: tuple[str, ...]
    """Edges of the ego's mission route (start edge to target edge)."""
    target_lanes: tuple[str, ...]
    target_s: float
    roundabout: tuple[tuple[str, ...], tuple[str, ...]] | None = None
    """(nodes, edges) of a roundabout, for netconvert's right-of-way rules."""
    netconvert_args: tuple[str, ...] = field(default=())

    def digest(self) -> str:
        """A hash of everything that defines this network (the build cache's key)."""
        blob = json.dumps(asdict(self), sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _arc(cx: float, cy: float, r: float, a0: float, a1: float, n: int = 16) -> tuple[tuple[float, float], ...]:
    """Points on a circle from angle a0 to a1 (radians, counter-clockwise if a1 > a0)."""
    return tuple(
        (round(cx + r * math.cos(a0 + (a1 - a0) * k / n), 3), round(cy + r * math.sin(a0 + (a1 - a0) * k / n), 3))
        for k in range(n + 1)
    )


def left_turn() -> NetworkDef:
    """Unsignalised T-junction at (0, 0): major road east-west, 2 lanes each way (eastbound
    south of y = 0, westbound north of it, no median), arms 65 m (west) and 50 m (east);
    minor road from the south, 2 lanes one-way towards the junction, ending where the
    junction box starts. The ego turns left from the minor road's lane 1 and must end on
    the westbound rightmost lane (w_out lane 0)."""
    sp = 13.9
    nodes = (
        Node("J", 0.0, 0.0),
        Node("W", -65.0, 0.0, "dead_end"),
        Node("E", 50.0, 0.0, "dead_end"),
        Node("S", 0.0, -66.0, "dead_end"),
    )
    edges = (
        Edge("w_in", "W", "J", 2, sp, priority=2),  # eastbound, west arm
        Edge("e_out", "J", "E", 2, sp, priority=2),  # eastbound, east arm
        Edge("e_in", "E", "J", 2, sp, priority=2),  # westbound, east arm
        Edge("w_out", "J", "W", 2, sp, priority=2),  # westbound, west arm: the target
        Edge("s_in", "S", "J", 2, sp, priority=1, spread="center"),  # minor road, northbound
    )
    conns = (
        *(Conn("w_in", "e_out", i, i) for i in (0, 1)),
        *(Conn("e_in", "w_out", i, i) for i in (0, 1)),
        Conn("s_in", "e_out", 0, 0),  # right turn from lane 0
        Conn("s_in", "w_out", 0, 0),  # left turns, lane to lane of the same index
        Conn("s_in", "w_out", 1, 1),
    )
    flows = (
        *(FlowDef(("w_in", "e_out"), i, end_lane=i) for i in (0, 1)),
        *(FlowDef(("e_in", "w_out"), i, end_lane=i) for i in (0, 1)),
        FlowDef(("s_in", "e_out"), 0, end_lane=0),
    )
    return NetworkDef("left_turn", nodes, edges, conns, flows, "s_in_1", (10.0, 30.0),
                      ("s_in", "w_out"), ("w_out_0",), target_s=20.0,
                      netconvert_args=("--junctions.corner-detail", "8"))


def _bend(p0: tuple[float, float], h0: float, turn: float, r: float, straight: float,
          straight_first: bool) -> tuple[tuple[float, float], ...]:
    """A polyline from `p0` at heading `h0` (radians): a straight of `straight` m and an arc
    of radius `r` turning by `turn` (positive: left), in that order or arc first."""
    pts = [p0]
    x, y, h = p0[0], p0[1], h0

    def go_straight(x, y, h):
        x, y = x + straight * math.cos(h), y + straight * math.sin(h)
        pts.append((x, y))
        return x, y

    def go_arc(x, y, h):
        n = 12
        side = 1.0 if turn > 0 else -1.0
        cx, cy = x - side * r * math.sin(h), y + side * r * math.cos(h)
        a0 = math.atan2(y - cy, x - cx)
        for k in range(1, n + 1):
            a = a0 + turn * k / n
            pts.append((cx + r * math.cos(a), cy + r * math.sin(a)))
        return pts[-1][0], pts[-1][1], h + turn

    if straight_first:
        x, y = go_straight(x, y, h)
        go_arc(x, y, h)
    else:
        x, y, h = go_arc(x, y, h)
        go_straight(x, y, h)
    return tuple((round(px, 3), round(py, 3)) for px, py in pts)


def double_merge() -> NetworkDef:
    """Two 1-lane entrances at 30 degrees (a from the left/north feeding lane 1, c from the
    right/south feeding lane 0) join a 2-lane segment of 197 m, which splits into a 1-lane
    straight-on exit b (from lane 0) and a 1-lane exit d bearing left at 40 degrees (from
    lane 1). Speed limit 30 m/s as in the authors' network. The entrances end, and exit d
    starts, in an arc of 30 m radius tangent to the segment (the authors' ramps meet it at
    an angle; SMARTS' lane-following controller overshoots into the next lane on a kink)."""
    sp = 30.0
    L = 197.0
    a30, a40 = math.radians(30.0), math.radians(40.0)
    r = 30.0
    yl, yr = 0.5 * W, -0.5 * W  # segment lane 1 (left) and lane 0 (right) centre lines
    arc30 = r * a30
    # Entrances: built backwards from the segment start (heading pi: reversed travel).
    a_rev = _bend((0.0, yl), math.pi, -a30, r, 37.0 - arc30, straight_first=False)  # reversed a
    c_rev = _bend((0.0, yr), math.pi, a30, r, 36.0 - arc30, straight_first=False)
    a_shape, c_shape = tuple(reversed(a_rev)), tuple(reversed(c_rev))
    d_shape = _bend((L, yl), 0.0, a40, r, max(28.0 - r * a40, 1.0), straight_first=False)
    b_shape = ((L, yr), (L + 35.0, yr))
    nodes = (
        Node("A", *a_shape[0], "dead_end"),
        Node("C", *c_shape[0], "dead_end"),
        Node("M0", 0.0, 0.0),
        Node("M1", L, 0.0),
        Node("B", *b_shape[-1], "dead_end"),
        Node("D", *d_shape[-1], "dead_end"),
    )
    edges = (
        Edge("a", "A", "M0", 1, sp, shape=a_shape, spread="center"),
        Edge("c", "C", "M0", 1, sp, shape=c_shape, spread="center"),
        Edge("m", "M0", "M1", 2, sp, priority=2, spread="center"),
        Edge("b", "M1", "B", 1, sp, shape=b_shape, spread="center"),
        Edge("d", "M1", "D", 1, sp, shape=d_shape, spread="center"),
    )
    conns = (Conn("a", "m", 0, 1), Conn("c", "m", 0, 0), Conn("m", "b", 0, 0), Conn("m", "d", 1, 0))
    flows = tuple(FlowDef((src, "m", dst), 0, end_lane=0) for src in ("a", "c") for dst in ("b", "d"))
    return NetworkDef("double_merge", nodes, edges, conns, flows, "a_0", (5.0, 25.0),
                      ("a", "m", "b"), ("b_0",), target_s=5.0)


ARMS = {"east": 0.0, "north": 90.0, "west": 180.0, "south": 270.0}  # arm directions (degrees)
ORDER = ("east", "north", "west", "south")  # anticlockwise, as traffic circulates


def roundabout(exit_arm: str) -> NetworkDef:
    """4-arm roundabout centred at (0, 0): a 2-lane ring (edge line radius 40 m, so the outer
    lane 0 runs at 41.6 m and the inner lane 1 at 38.4 m, four quarter edges of ~63 m),
    anticlockwise; each arm a 1-lane road in and a 1-lane road out, side by side, 25 m.
    The ego enters from the east; exits north, west, south are roundabout A, B, C."""
    R, arm = 40.0, 25.0
    sp = 13.9
    nodes = [Node(f"R_{a}", round(R * math.cos(math.radians(d)), 3), round(R * math.sin(math.radians(d)), 3))
             for a, d in ARMS.items()]
    nodes += [Node(f"A_{a}", round((R + arm) * math.cos(math.radians(d)), 3),
                   round((R + arm) * math.sin(math.radians(d)), 3), "dead_end") for a, d in ARMS.items()]
    edges, conns = [], []
    for k, a in enumerate(ORDER):
        nxt, prv = ORDER[(k + 1) % 4], ORDER[(k - 1) % 4]
        a0, a1 = math.radians(ARMS[a]), math.radians(ARMS[a] + 90.0)
        edges.append(Edge(f"ring_{a}", f"R_{a}", f"R_{nxt}", 2, sp, priority=3, shape=_arc(0, 0, R, a0, a1),
                          spread="center"))
        edges.append(Edge(f"i_{a}", f"A_{a}", f"R_{a}", 1, sp, priority=1))
        edges.append(Edge(f"o_{a}", f"R_{a}", f"A_{a}", 1, sp, priority=1))
        # At R_a: the ring from the previous arm goes on (both lanes), exits from lane 0;
        # the entrance joins the outer lane.
        conns += [Conn(f"ring_{prv}", f"ring_{a}", 0, 0), Conn(f"ring_{prv}", f"ring_{a}", 1, 1),
                  Conn(f"ring_{prv}", f"o_{a}", 0, 0), Conn(f"i_{a}", f"ring_{a}", 0, 0)]

    def ring_route(src: str, dst: str) -> tuple[str, ...]:
        k = ORDER.index(src)
        out = [f"i_{src}"]
        while True:
            out.append(f"ring_{ORDER[k]}")
            k = (k + 1) % 4
            if ORDER[k] == dst:
                break
        return (*out, f"o_{dst}")

    flows = [FlowDef(ring_route(s, d), 0, end_lane=0) for s in ("south", "west", "north") for d in ORDER if d != s]
    # Traffic already circulating on the inner lane, heading south (50 veh/h vs 80).
    flows.append(FlowDef(("ring_north", "ring_west", "o_south"), 1, rate_scale=50.0 / 80.0, end_lane=0))
    ring_nodes = tuple(f"R_{a}" for a in ORDER)
    ring_edges = tuple(f"ring_{a}" for a in ORDER)
    return NetworkDef(f"roundabout_{exit_arm}", tuple(nodes), tuple(edges), tuple(conns), tuple(flows),
                      "i_east_0", (2.0, 12.0), ring_route("east", exit_arm)[:-1] + (f"o_{exit_arm}",),
                      (f"o_{exit_arm}_0",), target_s=5.0, roundabout=(ring_nodes, ring_edges))


SCENARIO_NETWORKS = {
    "left_turn": left_turn,
    "double_merge": double_merge,
    "roundabout_a": lambda: roundabout("north"),
    "roundabout_b": lambda: roundabout("west"),
    "roundabout_c": lambda: roundabout("south"),
}


def network(name: str) -> NetworkDef:
    """The network definition of scenario `name`."""
    if name not in SCENARIO_NETWORKS:
        raise ValueError(f"smarts backend has no scenario {name!r}; valid: {', '.join(SCENARIO_NETWORKS)}")
    return SCENARIO_NETWORKS[name]()


# ------------------------------------------------------------------------ writing
def _attrs(**kw) -> str:
    return " ".join(f"{k}={quoteattr(str(v))}" for k, v in kw.items() if v is not None)


def plain_xml(net: NetworkDef) -> dict[str, str]:
    """The node, edge and connection files of a network (file suffix -> text)."""
    nod = ["<nodes>"] + [f"    <node {_attrs(id=n.id, x=n.x, y=n.y, type=n.type)}/>" for n in net.nodes] + ["</nodes>"]
    edg = ["<edges>"]
    for e in net.edges:
        shape = " ".join(f"{x},{y}" for x, y in e.shape) if e.shape else None
        edg.append(f"    <edge {_attrs(id=e.id, **{'from': e.src, 'to': e.dst}, numLanes=e.lanes, speed=e.speed, priority=e.priority, width=W, spreadType=e.spread, shape=shape)}/>")
    if net.roundabout is not None:
        edg.append(f"    <roundabout {_attrs(nodes=' '.join(net.roundabout[0]), edges=' '.join(net.roundabout[1]))}/>")
    edg.append("</edges>")
    con = ["<connections>"] + [
        f"    <connection {_attrs(**{'from': c.src, 'to': c.dst}, fromLane=c.src_lane, toLane=c.dst_lane)}/>"
        for c in net.connections
    ] + ["</connections>"]
    return {"nod.xml": "\n".join(nod) + "\n", "edg.xml": "\n".join(edg) + "\n", "con.xml": "\n".join(con) + "\n"}


def netconvert_binary() -> str:
    """The netconvert of the eclipse-sumo wheel."""
    import sumo  # the eclipse-sumo wheel's package: only its path is used

    path = Path(sumo.SUMO_HOME) / "bin" / "netconvert"
    if not path.exists():
        raise RuntimeError(f"netconvert not found at {path}: is the eclipse-sumo wheel installed?")
    return str(path)


def write_network(net: NetworkDef, out_dir: str | os.PathLike) -> Path:
    """Write the plain files into `out_dir` and run netconvert; return the `map.net.xml` path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for suffix, text in plain_xml(net).items():
        p = out / f"plain.{suffix}"
        p.write_text(text)
        paths[suffix] = p
    net_file = out / "map.net.xml"
    cmd = [
        netconvert_binary(),
        "--node-files", str(paths["nod.xml"]),
        "--edge-files", str(paths["edg.xml"]),
        "--connection-files", str(paths["con.xml"]),
        "--output-file", str(net_file),
        "--offset.disable-normalization", "true",  # keep our world frame (junction at the origin)
        "--no-turnarounds", "true",
        "--default.lanewidth", str(W),
        "--no-warnings", "true",
        *net.netconvert_args,
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    if res.returncode != 0 or not net_file.exists():
        raise RuntimeError(f"netconvert failed for {net.name} ({res.returncode}):\n{res.stderr[-2000:]}")
    return net_file
