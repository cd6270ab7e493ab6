"""How much traffic crosses the ego's way into the junction, on either backend, with the ego
standing still (docs/experiments/smarts-traffic.md):

    .venv/bin/python scripts/probe_conflict_flow.py highway roundabout_a 20
    .venv/bin/python scripts/probe_conflict_flow.py smarts roundabout_a 20 --at 38 6 --radius 6

On test episodes 0..N-1 the ego holds target speed 0 at its start for `--seconds` of
simulated time, so traffic is not reacting to it at the conflict. The probe watches a disc of
`--radius` metres around the end of the ego's start lanes (the stop line: the minor road's
mouth at the left turn, the entry's merge onto the ring at the roundabouts) and reports:
traffic cars entering the disc per minute, the share of time it holds at least one car, and
the gaps in which it is empty: their median and how many last 4 s or more (about what a
car needs to pull out and clear it). Also the traffic cars that appear anywhere per minute
(the realised inflow, against the flows' nominal rates).

Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from scenerep.envs.scenario_env import ScenarioEnv


def stop_line(env: ScenarioEnv) -> np.ndarray:
    """The mean end point of the start lanes that lead out of the start route."""
    graph, start = env.backend.lane_graph, set(env.backend.mission.start_lanes)
    ends = [graph.lanes[i].centerline_P2[-1] for i in start if not set(graph.lanes[i].successors) <= start]
    return np.mean(ends, axis=0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("backend", choices=("highway", "smarts"))
    p.add_argument("scenario")
    p.add_argument("episodes", type=int)
    p.add_argument("--radius", type=float, default=10.0)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--at", type=float, nargs=2, metavar=("X", "Y"),
                   help="the disc's centre in the world frame instead of the stop line (the two backends' "
                        "stop lines lie up to 3.4 m apart; the same point compares them)")
    args = p.parse_args()
    env = ScenarioEnv(scenario=args.scenario, split="test", backend=args.backend, frame_skip=1)
    entries, occupied, steps, gaps, arrivals = 0, 0, 0, [], 0
    dt = None
    for i in range(args.episodes):
        env.reset(seed=i)
        backend = env.backend
        dt = backend.dt
        centre = np.array(args.at) if args.at is not None else stop_line(env)
        inside: set[int] = set()
        seen = {int(x) for x in backend.vehicles().ids[1:]}
        empty_run = 0
        for _ in range(int(args.seconds / dt)):
            backend.act(0.0, 0)
            backend.step()
            v = backend.vehicles()
            d = np.hypot(*(v.position_N2[1:] - centre).T)
            now = {int(x) for x in v.ids[1:][d < args.radius]}
            traffic = set(v.ids[1:].tolist())
            arrivals += len(traffic - seen)
            seen |= traffic
            entries += len(now - inside)
            inside = now
            steps += 1
            if now:
                occupied += 1
                if empty_run:
                    gaps.append(empty_run * dt)
                empty_run = 0
            else:
                empty_run += 1
        if empty_run:
            gaps.append(empty_run * dt)  # the gap still open at the end counts as one
    env.close()
    minutes = steps * dt / 60.0
    print(json.dumps({
        "backend": args.backend, "scenario": args.scenario, "episodes": args.episodes,
        "at": [round(float(x), 1) for x in centre], "radius_m": args.radius, "seconds": args.seconds,
        "entries_per_min": round(entries / minutes, 1),
        "new_cars_per_min": round(arrivals / minutes, 1),
        "occupied_pct": round(100.0 * occupied / steps, 1),
        "empty_gaps": len(gaps),
        "empty_gap_s_median": round(float(np.median(gaps)), 2) if gaps else None,
        "empty_gaps_4s_or_more_per_min": round(sum(g >= 4.0 for g in gaps) / minutes, 2),
    }))


if __name__ == "__main__":
    main()
