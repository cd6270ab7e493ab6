"""How SUMO's traffic treats the SMARTS ego: the `random` driver (or `--agent`) on test episodes with one
thing about the ego's twin in SUMO changed (docs/experiments/smarts-traffic.md):

    .venv/bin/python scripts/probe_smarts_ego.py hidden left_turn 50
    .venv/bin/python scripts/probe_smarts_ego.py route roundabout_a 20
    .venv/bin/python scripts/probe_smarts_ego.py tau left_turn 20 --tau 1 --decel 4.5
    .venv/bin/python scripts/probe_smarts_ego.py persistent roundabout_a 20
    .venv/bin/python scripts/probe_smarts_ego.py ignore-ego roundabout_a 20 [--share 1]

SMARTS adds the ego to SUMO as an external vehicle (tau 4 s, decel 6 m/s^2) and places it
every step with TraCI `moveToXY(keepRoute=2)`: at its exact position, on whichever lane is
nearest. The modes change, for this process only:

- `smarts`: nothing (the backend as it is);
- `tau`: the twin's tau and decel (`--tau`, `--decel`);
- `route`: placed as SMARTS does until it is on a lane, then on its SUMO route's lanes only
  (keepRoute 3; SMARTS sets that route to the ego's mission route as it drives), so it is
  not mapped onto a lane it cuts across;
- `emergency`: every traffic vType's emergencyDecel set to `--emergency-decel` (the built
  vTypes carry decel 4.5 and no emergencyDecel, so SUMO's passenger default of 9 m/s^2
  applies; the highway backend's cars brake at up to 6): how hard traffic can brake for an
  ego that pulls out in front of it;
- `hidden`: keepRoute 3 from the first placement on (before the twin is on any lane or
  has a route), which leaves it on no lane at all (SUMO reports lane ""):
  traffic never sees the ego, as a leader or as a junction foe. (keepRoute 1, lane centres
  on the route, is no such thing: the twin stayed parked on another road's lane.)
  The probe counts the steps on which the twin was on a lane; in this mode they must be 0.
- `persistent`: each driver type split into two, one that always ignores foes
  (jmIgnoreFoeProb = jmIgnoreJunctionFoeProb = 1) with a share p of the type's flow and
  one that never does (0) with 1 - p, p the type's own probability. SUMO draws those
  probabilities anew every simulation step, so a driver with p = 0.5 notices a foe within a
  few steps; the highway backend draws once per pair of vehicles. The scenarios are built
  into a cache of this mode's own (`--cache`, default scenerep-smarts-persistent in the temporary folder).
- `ignore-ego`: the traffic as built, plus a persistent draw per pair of (traffic car, ego),
  as the highway backend draws per pair: when a car first appears in a SUMO run, with its type's
  jmIgnoreFoeProb p (or `--share` for every car) it ignores the ego at junctions for the
  rest of its trip (TraCI parameter `junctionModel.ignoreIDs` = the ego's id). Foes other
  than the ego keep SUMO's per-step draw, as built.

Prints one JSON line: the mode, the rates, and the steps with the twin on a SUMO lane.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import tempfile

from smarts.core import sumo_traffic_simulation as sts

from scenerep.evaluation import evaluate_rule_based

MODES = ("smarts", "tau", "route", "hidden", "emergency", "persistent", "ignore-ego")


def patch_persistent_ignoring(cache: str) -> None:
    """Build the scenarios with per-vehicle, persistent foe-ignoring (the `persistent` mode)."""
    import dataclasses

    from smarts.sstudio.sstypes import JunctionModel

    from scenerep.backends.smarts import scenarios

    os.environ["SCENEREP_SMARTS_CACHE"] = cache  # another build than the backend's own cache
    build = scenarios._sstudio_traffic

    def split_types(net, definition, variant):
        traffic = build(net, definition, variant)
        flows = []
        for flow in traffic.flows:
            actors = {}
            for actor, weight in flow.actors.items():
                p = actor.junction_model["jmIgnoreFoeProb"]
                for tag, prob, share in (("i", 1.0, p), ("a", 0.0, 1.0 - p)):
                    if share > 0:
                        jm = JunctionModel()  # a Mapping of SUMO's jm* attributes, not a dataclass
                        jm._params = {**actor.junction_model, "jmIgnoreFoeProb": prob, "jmIgnoreJunctionFoeProb": prob}
                        actors[dataclasses.replace(actor, name=f"{actor.name}{tag}", junction_model=jm)] = weight * share
            flows.append(dataclasses.replace(flow, actors=actors))
        return dataclasses.replace(traffic, flows=flows)

    scenarios._sstudio_traffic = split_types


def mark_ignoring(conn, ego_id: str, rng: random.Random, share: float | None, seen: dict[str, int]) -> None:
    """`ignore-ego`: every car not yet drawn in this SUMO run ignores the ego for good with its
    type's jmIgnoreFoeProb (or `share`). A run is told apart by SUMO's clock going back (a
    new episode reuses car ids where it reuses a route file)."""
    now = conn.simulation.getTime()
    if now < drawn.get("clock", -1.0):
        drawn["cars"] = set()
    drawn["clock"] = now
    cars = drawn.setdefault("cars", set())
    for vid in conn.vehicle.getIDList():
        if vid == ego_id or vid in cars:
            continue
        cars.add(vid)
        if share is None:
            p = float(conn.vehicletype.getParameter(conn.vehicle.getTypeID(vid), "junctionModel.jmIgnoreFoeProb")
                      or 0.0)
        else:
            p = share
        seen["cars_drawn"] = seen.get("cars_drawn", 0) + 1
        if rng.random() < p:
            conn.vehicle.setParameter(vid, "junctionModel.ignoreIDs", ego_id)
            seen["cars_ignoring"] = seen.get("cars_ignoring", 0) + 1


#: `ignore-ego`'s state: the cars drawn in the current SUMO run, and its clock
drawn: dict = {}


def patch(mode: str, tau: float, decel: float, seen: dict[str, int], emergency_decel: float = 4.5,
          share: float | None = None, seed: int = 0) -> None:
    """Change SMARTS' SUMO provider's handling of external vehicles (the ego) for `mode`."""
    create, move = sts.SumoTrafficSimulation._create_vehicle, sts.SumoTrafficSimulation._move_vehicle
    rng = random.Random(seed)

    def create_patched(self, vehicle_id, dimensions, role):
        create(self, vehicle_id, dimensions, role)
        if mode == "tau":
            self._traci_conn.vehicle.setTau(vehicle_id, tau)
            self._traci_conn.vehicle.setDecel(vehicle_id, decel)
        if mode == "emergency":
            types = self._traci_conn.vehicletype
            for type_id in types.getIDList():
                if type_id.startswith("car"):  # the scenario's driver types (sstudio names them carK-...)
                    types.setEmergencyDecel(type_id, emergency_decel)
                    seen["types_set"] = seen.get("types_set", 0) + 1

    def move_patched(self, vehicle_id, position, heading, speed):
        conn = self._traci_conn
        on_lane = bool(conn.vehicle.getLaneID(vehicle_id))
        seen["steps"] += 1
        seen["on_lane"] += on_lane
        if mode == "ignore-ego":
            mark_ignoring(conn, vehicle_id, rng, share, seen)
        if mode in ("smarts", "tau", "emergency", "ignore-ego"):
            return move(self, vehicle_id, position, heading, speed)
        # route: SMARTS' placement until the twin is on a lane, then onto its route's lanes only
        # hidden: restricted to its route from the first placement on, SUMO never puts it on a lane
        keep = 0b011 if mode == "hidden" or on_lane else 0b010
        x, y, _ = position
        conn.vehicle.moveToXY(vehID=vehicle_id, edgeID="", laneIndex=-1, x=x, y=y, angle=heading,
                              keepRoute=keep)
        conn.vehicle.setSpeed(vehicle_id, speed)

    sts.SumoTrafficSimulation._create_vehicle = create_patched
    sts.SumoTrafficSimulation._move_vehicle = move_patched


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("mode", choices=MODES)
    p.add_argument("scenario")
    p.add_argument("episodes", type=int)
    p.add_argument("--tau", type=float, default=1.0)
    p.add_argument("--decel", type=float, default=4.5)
    p.add_argument("--emergency-decel", type=float, default=4.5)
    p.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "scenerep-smarts-persistent"))
    p.add_argument("--share", type=float, default=None,
                   help="ignore-ego: every car's chance to ignore the ego (default: its type's jmIgnoreFoeProb)")
    p.add_argument("--agent", default="random", help="the rule-based driver (random, rdm, careful)")
    args = p.parse_args()
    if args.mode == "persistent":
        patch_persistent_ignoring(args.cache)
    seen = {"steps": 0, "on_lane": 0}
    patch(args.mode, args.tau, args.decel, seen, args.emergency_decel, args.share)
    r = evaluate_rule_based(args.agent, args.scenario, backend="smarts", split="test", episodes=args.episodes,
                            progress=False)
    if args.mode == "hidden" and seen["on_lane"]:
        raise SystemExit(f"hidden: the ego's SUMO twin was on a lane on {seen['on_lane']} steps")
    print(json.dumps(dict(mode=args.mode, agent=args.agent, scenario=args.scenario, episodes=args.episodes,
                          **{k: r[k] for k in ("success_rate", "collision_rate", "stagnation_rate",
                                               "off_route_rate", "sim_errors")},
                          twin_steps=seen["steps"], twin_on_lane=seen["on_lane"],
                          traffic_types_set=seen.get("types_set", 0),
                          cars_drawn=seen.get("cars_drawn", 0), cars_ignoring=seen.get("cars_ignoring", 0))))


if __name__ == "__main__":
    main()
