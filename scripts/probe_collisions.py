"""Where and how a driver's episodes end, on either backend: the anatomy of its collisions
(docs/experiments/smarts-traffic.md):

    .venv/bin/python scripts/probe_collisions.py highway left_turn 50
    .venv/bin/python scripts/probe_collisions.py smarts left_turn 50 --agent random

Runs a rule-based driver (default `random`) on test episodes at frame skip 1, as the
rule-based tables do, and for every collision takes the traffic vehicle nearest the ego
in the last state as its partner. Each collision is classed by the partner's place in the
ego's frame: `rear` (behind the ego, heading within 30 degrees: the ego was run into),
`front` (ahead, same heading: the ego ran into it), `crossing` (heading more than 30
degrees apart: a junction or merge conflict). Its place is the ego's lane then: on a start
lane of the mission, a target lane, or another lane (the junction or the ring).
Also reports the ego's mean speed per outcome, since a faster ego spends less time exposed.

Prints one JSON line.
"""

from __future__ import annotations

import argparse
import itertools
import json
from collections import Counter, defaultdict

import numpy as np

from scenerep.envs.episode import StepRecord, run_episode
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.registry import RULE_BASED_NEIGHBOURS, make_rule_based
from scenerep.scene.lane_graph import wrap_to_pi

SAME_HEADING = np.deg2rad(30.0)


def collision_class(vehicles, ego_lane: str | None, start: set[str], target: set[str], graph) -> dict:
    """The collision's partner (nearest traffic vehicle), its class, the ego's place, and
    whether the two were on one lane (or the ego off its lane's centre: changing lane)."""
    p, h, v = vehicles.position_N2, vehicles.heading_N, vehicles.velocity_N2
    if len(p) < 2:
        return {"kind": "no_traffic", "place": "-", "gap_m": float("nan"), "same_lane": False,
                "ego_off_centre_m": float("nan"), "ego_speed": float(np.hypot(*v[0])), "partner_speed": float("nan")}
    d = np.hypot(*(p[1:] - p[0]).T)
    j = 1 + int(np.argmin(d))
    rel = p[j] - p[0]
    c, s = np.cos(h[0]), np.sin(h[0])
    ahead = c * rel[0] + s * rel[1]
    dh = abs(float(wrap_to_pi(h[j] - h[0])))
    kind = "crossing" if dh > SAME_HEADING else ("front" if ahead > 0 else "rear")
    place = "start" if ego_lane in start else "target" if ego_lane in target else "junction"
    ego_at = graph.locate(p[0], h[0], max_heading_error=np.pi / 4)
    partner_at = graph.locate(p[j], h[j], max_heading_error=np.pi / 4)
    same_lane = ego_at is not None and partner_at is not None and ego_at[0] == partner_at[0]
    return {"kind": kind, "place": place, "gap_m": float(d[j - 1]), "same_lane": bool(same_lane),
            "ego_off_centre_m": float(ego_at[2]) if ego_at is not None else float("nan"),
            "ego_speed": float(np.hypot(*v[0])), "partner_speed": float(np.hypot(*v[j]))}


def set_car_size(backend: str, length: float, width: float) -> None:
    """Every traffic car's size (and on highway the ego's), in this process only."""
    if backend == "highway":
        from highway_env.vehicle.kinematics import Vehicle

        Vehicle.LENGTH, Vehicle.WIDTH = length, width
        return
    import dataclasses

    from smarts.core import vehicle_state

    cfg = vehicle_state.VEHICLE_CONFIGS["passenger"]
    dims = cfg.dimensions._replace(length=length, width=width)
    vehicle_state.VEHICLE_CONFIGS["passenger"] = dataclasses.replace(cfg, dimensions=dims)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("backend", choices=("highway", "smarts"))
    p.add_argument("scenario")
    p.add_argument("episodes", type=int)
    p.add_argument("--agent", default="random")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--car-size", type=float, nargs=2, metavar=("LENGTH", "WIDTH"),
                   help="every car's length and width (m), for this process: highway-env's default is "
                        "5 x 2; SMARTS draws SUMO's passenger cars (5 x 1.8 in SUMO) as 3.68 x 1.47 boxes. "
                        "On SMARTS this sets the traffic's boxes only: the ego's body is SMARTS' own model")
    args = p.parse_args()
    if args.car_size is not None:
        set_car_size(args.backend, *args.car_size)
    n_obs = RULE_BASED_NEIGHBOURS.get(args.agent)
    env = ScenarioEnv(scenario=args.scenario, split="test", backend=args.backend, frame_skip=1,
                      **({"state": {"n_neighbours": n_obs}} if n_obs is not None else {}))
    policy = make_rule_based(args.agent, env, args.seed)
    outcomes: Counter = Counter()
    kinds: Counter = Counter()
    speeds: dict[str, list[float]] = defaultdict(list)
    collisions: list[dict] = []
    switches: list[int] = []
    rec: dict = {}  # this episode's record, filled by on_step

    def on_step(step: StepRecord) -> None:
        rec["speed"].append(float(step.next_info["ego_speed"]))
        lane = env.backend.ego_lane()
        rec["lanes"].append(lane[0] if lane is not None else None)
        if step.terminated or step.truncated:
            rec["vehicles"], rec["lane"] = env.builder.current_vehicles(), rec["lanes"][-1]

    for i in range(args.episodes):
        rec.clear()
        rec.update(speed=[], lanes=[])
        res = run_episode(env, policy, i, on_step=on_step)
        graph = env.backend.lane_graph
        switches.append(sum(1 for a, b in itertools.pairwise(rec["lanes"])
                            if a is not None and b is not None and b in (graph.lanes[a].left, graph.lanes[a].right)))
        outcomes[res.outcome] += 1
        speeds[res.outcome].append(float(np.mean(rec["speed"])) if rec["speed"] else 0.0)
        if res.outcome == "collision" and "vehicles" in rec:
            m = env.backend.mission
            c = collision_class(rec["vehicles"], rec["lane"], set(m.start_lanes), set(m.target_lanes), graph)
            c.update(episode=i, time_s=res.steps * env.backend.dt)
            collisions.append(c)
            kinds[(c["kind"], c["place"])] += 1
    env.close()
    n = args.episodes
    print(json.dumps({
        "backend": args.backend, "scenario": args.scenario, "agent": args.agent, "episodes": n,
        "car_size": args.car_size,
        "outcomes_pct": {k: round(100 * v / n, 1) for k, v in sorted(outcomes.items())},
        "collisions_by_kind_place": {f"{k}@{pl}": v for (k, pl), v in sorted(kinds.items())},
        "collision_time_s_median": float(np.median([c["time_s"] for c in collisions])) if collisions else None,
        "lane_changes_per_episode": round(float(np.mean(switches)), 2),
        "same_direction_collisions_on_one_lane": sum(c["same_lane"] for c in collisions if c["kind"] != "crossing"),
        "mean_ego_speed_by_outcome": {k: round(float(np.mean(v)), 2) for k, v in sorted(speeds.items())},
        "collisions": collisions,
    }))


if __name__ == "__main__":
    main()
