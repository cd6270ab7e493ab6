"""How reachable is a scenario's goal for simple policies? A small, reusable probe.

Runs fixed and scripted policies (and the rule-based drivers) on episodes 0..N-1 of a
split, through the same `ScenarioEnv` a training run uses, and reports per policy the
outcome rates, mean decision steps / sim steps, the return, the distance still to go at the
end, and, for collisions, where the other car was (behind, ahead or beside the ego).

Policies (repeat --policy):
  const:A0:A1          the same action every step (A0 -> speed (A0+1)/2*10 m/s; A1 lane bin)
  random[:SEED]        uniform in [-1, 1]^2 each decision, a fresh generator per episode
  warmup[:RUNSEED]     the SAC warm-up of a training run with that seed exactly: one
                       generator default_rng(RUNSEED + 3) across episodes (as
                       OffPolicyLearner); with --first RUNSEED*1e6 it replays the run's
                       first episodes (valid within its warmup_steps)
  box:L0:H0:L1:H1:K    uniform in [L0,H0] x [L1,H1], each draw held for K decisions (a
                       biased or temporally correlated warm-up; box:-1:1:-1:1:1 = random)
  target:A0[:S]        speed A0, lane change toward the lanes that lead straight to the
                       target (no gap check) once the ego is S m into its lane (default 0)
  rdm | careful        the rule-based drivers, as `scenerep evaluate --agent` builds them

Example (double merge, as the mst run trained: frame skip 3, default backend settings):
  nice -n 19 .venv/bin/python scripts/probe_reachability.py --scenario double_merge \
      --split train --episodes 20 --frame-skip 3 --policy random --policy const:1:0 \
      --policy target:1 --policy rdm --out /tmp/dm_train.json
"""

from __future__ import annotations

import argparse
import heapq
import json
import sys
import time
from collections import Counter

import numpy as np

from scenerep.envs.action import LANE_KEEP, LANE_LEFT, LANE_RIGHT
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.registry import RULE_BASED_NEIGHBOURS, make_rule_based
from scenerep.scene.outcome import outcome_rates

FLIP = np.array([1.0, -1.0])  # highway-env y points south; the lane graph's north


def distance_to_go(graph, mission) -> dict[str, float]:
    """Distance from the start of each lane to the target point, driving on (lane length)
    or changing lane (free: side lanes run parallel); inf where the target is unreachable."""
    D = {i: np.inf for i in graph.lanes}
    heap = []
    for t in mission.target_lanes:
        D[t] = mission.target_s
        heapq.heappush(heap, (D[t], t))
    back: dict[str, list[tuple[str, bool]]] = {i: [] for i in graph.lanes}
    for lane in graph.lanes.values():
        for s in lane.successors:
            back[s].append((lane.id, True))
        for side in (lane.left, lane.right):
            if side is not None:
                back[side].append((lane.id, False))
    while heap:
        d, cur = heapq.heappop(heap)
        if d > D[cur]:
            continue
        for prev, drive in back[cur]:
            nd = d + (graph.lanes[prev].length if drive else 0.0)
            if nd < D[prev]:
                D[prev] = nd
                heapq.heappush(heap, (nd, prev))
    return D


class Const:
    def __init__(self, a0: float, a1: float):
        self.a = np.array([a0, a1], np.float32)

    def reset(self):
        pass

    def act(self, obs, info):
        return self.a


class Random:
    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def reset(self):
        pass

    def act(self, obs, info):
        return self.rng.uniform(-1.0, 1.0, 2).astype(np.float32)


class Box:
    def __init__(self, seed: int, lo, hi, hold: int):
        self.rng = np.random.default_rng(seed)
        self.lo, self.hi, self.hold = np.array(lo), np.array(hi), max(int(hold), 1)
        self.t, self.a = 0, None

    def reset(self):
        self.t = 0

    def act(self, obs, info):
        if self.t % self.hold == 0:
            self.a = self.rng.uniform(self.lo, self.hi).astype(np.float32)
        self.t += 1
        return self.a


class TowardTarget:
    """Speed a0; lane change toward a lane that leads straight to the target, no gap check."""

    def __init__(self, env: ScenarioEnv, a0: float, after_s: float):
        g = env.backend.lane_graph
        self.graph = g
        self.direct = g.can_reach(set(env.backend.mission.target_lanes), with_lane_changes=False)
        self.a0, self.after_s = a0, after_s

    def reset(self):
        pass

    def act(self, obs, info):
        lane_id, s = info.get("ego_lane"), info.get("ego_lane_s")
        lc = LANE_KEEP
        if lane_id is not None and lane_id not in self.direct and s is not None and s >= self.after_s:
            lane = self.graph.lanes[lane_id]
            if lane.left in self.direct:
                lc = LANE_LEFT
            elif lane.right in self.direct:
                lc = LANE_RIGHT
        return np.array([self.a0, 2.0 / 3.0 * lc], np.float32)


_SHARED: dict[str, Random] = {}


def make_policy(spec: str, env: ScenarioEnv, index: int):
    name, *args = spec.split(":")
    if name == "warmup":
        if spec not in _SHARED:
            _SHARED[spec] = Random(0)
            _SHARED[spec].rng = np.random.default_rng((int(args[0]) if args else 0) + 3)
        return _SHARED[spec]
    if name == "const":
        return Const(float(args[0]), float(args[1]))
    if name == "random":
        return Random((int(args[0]) if args else 0) * 100_003 + index)
    if name == "box":
        v = [float(x) for x in args]
        return Box(index, v[0:4:2], v[1:4:2], int(v[4]) if len(v) > 4 else 1)
    if name == "target":
        return TowardTarget(env, float(args[0]), float(args[1]) if len(args) > 1 else 0.0)
    if name in ("rdm", "careful"):
        return make_rule_based(name, env)
    raise ValueError(f"unknown policy {spec!r}")


def collision_partner(env: ScenarioEnv) -> dict | None:
    """The traffic car the ego crashed into, in the ego's frame (traffic never crashes
    into traffic here, so the crashed traffic car is the partner)."""
    ego = env.backend.ego
    others = [v for v in env.backend.road.vehicles if v is not ego and v.crashed]
    if not others:
        return None
    v = min(others, key=lambda o: np.linalg.norm(o.position - ego.position))
    rel = (v.position - ego.position) * FLIP
    h = -ego.heading
    dx = float(np.cos(h) * rel[0] + np.sin(h) * rel[1])
    dy = float(-np.sin(h) * rel[0] + np.cos(h) * rel[1])
    where = "beside" if abs(dx) < 2.5 else ("ahead" if dx > 0 else "behind")
    return {"where": where, "dx": dx, "dy": dy, "ego_speed": float(ego.speed), "other_speed": float(v.speed)}


def run(spec: str, env: ScenarioEnv, episodes: list[int], dist: dict[str, float]) -> dict:
    rows = []
    for index in episodes:
        obs, info = env.reset(seed=index)
        pol = make_policy(spec, env, index)
        pol.reset()
        start_lane, start_s = info["ego_lane"], info["ego_lane_s"]
        d0 = dist.get(start_lane, np.inf) - (start_s or 0.0)
        ret, t, lane_change_t, lanes_seen = 0.0, 0, None, [start_lane]
        while True:
            a = np.asarray(pol.act(obs, info), np.float32)
            obs, r, term, trunc, info = env.step(np.clip(a, -1, 1))
            ret += r
            t += 1
            lane = info["ego_lane"]
            if lane is not None and lane != lanes_seen[-1]:
                lanes_seen.append(lane)
                prev = env.backend.lane_graph.lanes[lanes_seen[-2]]
                if lane in (prev.left, prev.right) and lane_change_t is None:
                    lane_change_t = info["time_s"]
            if term or trunc:
                break
        lane, s = info["ego_lane"], info["ego_lane_s"]
        d_end = dist.get(lane, np.inf) - (s or 0.0) if lane is not None else np.nan
        row = {"index": index, "outcome": info["outcome"], "decisions": t, "sim_steps": info["sim_steps"],
               "time_s": info["time_s"], "return": ret, "dist_start": d0,
               "dist_end": max(d_end, 0.0) if np.isfinite(d_end) else None,
               "end_lane": lane, "first_lane_change_s": lane_change_t, "lanes": lanes_seen}
        if info["outcome"] == "collision":
            row["partner"] = collision_partner(env)
        rows.append(row)
    outs = [r["outcome"] for r in rows]
    summary = {k: round(v, 3) for k, v in outcome_rates(outs).items()}
    succ = [r["time_s"] for r in rows if r["outcome"] == "success"]
    coll = [r["partner"]["where"] for r in rows if r.get("partner")]
    ends = [r["dist_end"] for r in rows if r["dist_end"] is not None]
    lc = [r["first_lane_change_s"] for r in rows if r["first_lane_change_s"] is not None]
    summary.update(
        n=len(rows), mean_decisions=float(np.mean([r["decisions"] for r in rows])),
        mean_time_s=float(np.mean([r["time_s"] for r in rows])),
        mean_return=float(np.mean([r["return"] for r in rows])),
        success_time_s=[float(np.mean(succ)), float(np.max(succ))] if succ else None,
        mean_dist_start=float(np.mean([r["dist_start"] for r in rows])),
        mean_dist_end=float(np.mean(ends)) if ends else None,
        lane_change_share=len(lc) / len(rows), mean_first_lane_change_s=float(np.mean(lc)) if lc else None,
        collision_partner=dict(Counter(coll)),
        end_lanes=dict(Counter(str(r["end_lane"]) for r in rows)),
    )
    return {"policy": spec, "summary": summary, "episodes": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="double_merge")
    p.add_argument("--split", default="train", choices=("train", "test"))
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--first", type=int, default=0, help="first episode index (training run seed s: s*1e6)")
    p.add_argument("--frame-skip", type=int, default=3)
    p.add_argument("--junctions", default=None, help="highway backend junction model (default: the backend's)")
    p.add_argument("--policy", action="append", required=True)
    p.add_argument("--out", default=None, help="JSON with the summaries and every episode")
    a = p.parse_args(argv)
    bk = {"junctions": a.junctions} if a.junctions else {}
    episodes = list(range(a.first, a.first + a.episodes))
    results = []
    for spec in a.policy:
        n = RULE_BASED_NEIGHBOURS.get(spec) if spec in RULE_BASED_NEIGHBOURS else None
        env = ScenarioEnv(a.scenario, a.split, frame_skip=a.frame_skip, backend_kwargs=bk,
                          **({"n_neighbours": n} if n else {}))
        dist = distance_to_go(env.backend.lane_graph, env.backend.mission)
        t0 = time.perf_counter()
        res = run(spec, env, episodes, dist)
        res["wall_s"] = time.perf_counter() - t0
        env.close()
        s = res["summary"]
        print(f"{a.scenario} {a.split} fs{a.frame_skip} {spec:14s} n={s['n']} succ {s['success_rate']:.2f} "
              f"coll {s['collision_rate']:.2f} stag {s['stagnation_rate']:.2f} off {s['off_route_rate']:.2f} "
              f"dec {s['mean_decisions']:.1f} t {s['mean_time_s']:.1f}s ret {s['mean_return']:+.2f} "
              f"succ_t {s['success_time_s']} to_go {s['mean_dist_start']:.0f}->{s['mean_dist_end']} m "
              f"lc {s['lane_change_share']:.2f}@{s['mean_first_lane_change_s']} coll_with {s['collision_partner']} "
              f"({res['wall_s']:.0f}s)", flush=True)
        results.append(res)
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"args": vars(a), "results": results}, f, indent=1, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
