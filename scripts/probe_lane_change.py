"""How fast the ego changes lane on a backend (docs/experiments/smarts-traffic.md):

    .venv/bin/python scripts/probe_lane_change.py highway left_turn 10
    .venv/bin/python scripts/probe_lane_change.py smarts left_turn 10

On test episodes 0..N-1 the ego holds a target speed (`--speed`, m/s) in its lane for
`--settle` seconds, then holds the lane-change command towards a neighbouring lane of its
start lane (left if there is one) until it is on that lane. Reports the seconds from the
command to the lane switch (the backend's `ego_lane`), and to within 0.3 m of the new lane's
centre. Also the same for a command held for one step only (0.1 s) and then released, as the
`random` driver's flickering commands do: whether the ego ends up in the next lane within
4 s at all.

Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from scenerep.envs.scenario_env import ScenarioEnv


def trial(env: ScenarioEnv, episode: int, speed: float, settle_s: float, hold_steps: int | None,
          limit_s: float = 4.0) -> dict | None:
    """One lane change; None if the start lane has no neighbour or the episode ended first."""
    env.reset(seed=episode)
    backend, graph, dt = env.backend, env.backend.lane_graph, env.backend.dt
    for _ in range(int(settle_s / dt)):
        backend.act(speed, 0)
        backend.step()
    at = backend.ego_lane()
    if at is None:
        return None
    lane = graph.lanes[at[0]]
    side, command = (lane.left, 1) if lane.left is not None else (lane.right, -1)
    if side is None:
        return None
    switched = centred = None
    for k in range(int(limit_s / dt)):
        held = hold_steps is None or k < hold_steps
        backend.act(speed, command if held else 0)
        backend.step()
        if backend.ego_collided():
            return None
        now = backend.ego_lane()
        if now is None:
            continue
        if switched is None and now[0] in (side, *graph.lanes[side].successors):
            switched = (k + 1) * dt
        if switched is not None and centred is None:
            v = backend.vehicles()
            where = graph.locate(v.position_N2[0], v.heading_N[0], max_heading_error=np.pi / 4)
            if where is not None and where[2] < 0.3:
                centred = (k + 1) * dt
                break
    return {"episode": episode, "switch_s": switched, "centred_s": centred}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("backend", choices=("highway", "smarts"))
    p.add_argument("scenario")
    p.add_argument("episodes", type=int)
    p.add_argument("--speed", type=float, default=6.0)
    p.add_argument("--settle", type=float, default=2.0)
    args = p.parse_args()
    env = ScenarioEnv(scenario=args.scenario, split="test", backend=args.backend, frame_skip=1)
    out: dict = {"backend": args.backend, "scenario": args.scenario, "speed": args.speed}
    for name, hold in (("held", None), ("one_step", 1)):
        rows = [r for r in (trial(env, i, args.speed, args.settle, hold) for i in range(args.episodes)) if r]
        sw = [r["switch_s"] for r in rows if r["switch_s"] is not None]
        ce = [r["centred_s"] for r in rows if r["centred_s"] is not None]
        out[name] = {"trials": len(rows), "switched": len(sw), "switch_s_median": float(np.median(sw)) if sw else None,
                     "centred_s_median": float(np.median(ce)) if ce else None}
    env.close()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
