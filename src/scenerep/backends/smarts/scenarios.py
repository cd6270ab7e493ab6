"""Building the five scenarios for SMARTS: network, traffic variants, on first use, cached.

A scenario is built once into `<cache>/<name>-<hash>/` (`map.net.xml` from
`networks.py`, then `build/` by sstudio's `gen_scenario`: the road map's mesh and one SUMO
route file per traffic variant, routed by duarouter). The hash covers the network
definition, the traffic definition (rates, driver distributions of both splits, variant
seeds) and the SMARTS / SUMO versions, so a change to any of them builds anew; nothing
built is committed. A build goes to a temporary folder that is renamed into place, so two
processes building at once do not see half a scenario.

Traffic (paper Table I as the authors' code realises it, `paper-scenarios.md`):
- one flow per route of `networks.py` at the catalog's per-flow rate `ScenarioSpec.flow_rate`
  x `flow_scale` (veh/h; the roundabout's inner-ring flow at 50/80 of it), the same volume
  as the highway backend: the paper's per-lane rates (100, 80 + 50) x 5, the double merge
  1000 per route (the catalog explains why; `flow_scale=0.2` gives the paper's own rates,
  which leave the junctions nearly empty here too), randomly spaced (SUMO `probability`:
  Bernoulli arrivals each second), departing at full speed (`departSpeed="max"`);
- each split has its own traffic variants (`VARIANTS`: 20 left turn, 40 double merge, 20
  roundabout) with their own seeds: train variant k and test variant k never share one;
- each variant has `TYPES` driver types (4, 6 for the double merge), equal shares, whose
  means are drawn from the split's `DriverDistribution` (catalog): SUMO speedFactor
  N(U(lo, hi), 0.1), minGap and sigma (imperfection) N(U(lo, hi), 0.1) drawn once per type
  (sstudio samples them when it writes the vType), lcSpeedGain U(1, 2), lcImpatience and
  lcCooperative U(0, 1), jmIgnoreFoeProb U(0, 1) with jmIgnoreFoeSpeed 50 m/s (SUMO only
  ignores foes slower than this: without it the probability would act on standing foes
  only), junction impatience U(0, 1); and jmIgnoreJunctionFoeProb equal to the type's
  jmIgnoreFoeProb (since build version 2).

Why jmIgnoreJunctionFoeProb: SUMO's jmIgnoreFoeProb acts only on the vehicle that must
yield. A vehicle with right of way still brakes for any foe already inside the junction,
and the ego, once it has driven in, always is such a foe. So SUMO traffic let almost any
ego through: random actions succeeded on 80% of the left turn's test episodes (20
episodes). The highway backend's traffic ignores a foe with the same probability in both
cases (`backends.highway.traffic`). With the junction-foe probability set to match, random
actions succeed on 50% (`docs/experiments/smarts-traffic.md`).

Ignoring the ego (`ego_ignoring`): SUMO draws jmIgnoreFoeProb anew at every simulation step,
so a driver with probability 0.5 who overlooks the ego on one step notices it a few steps
later; over a conflict hardly any driver ignores it throughout. The highway backend draws
once per pair of vehicles, so a driver who ignores the ego keeps ignoring it. `pair` builds
that draw into the route files: each traffic car, with its type's jmIgnoreFoeProb (a draw
seeded by the variant and the car's id), carries the SUMO parameter
`junctionModel.ignoreIDs` = the ego's id, and ignores the ego at junctions for its whole
trip; foes other than the ego keep SUMO's per-step draw. (Not `ignoreTypes`: SUMO gives the
ego's twin a type of its own, `DEFAULT_VEHTYPE@ego`, once SMARTS sets its size.) `step`, the
default, leaves SUMO's own draw. `docs/experiments/smarts-traffic.md` measures both.

Episode seed e of a split plays variant (e // 2) mod n of that split, with SUMO seeded from e.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import zlib
from dataclasses import asdict
from pathlib import Path

import numpy as np

from scenerep.backends.smarts import EGO, EGO_IGNORING, networks
from scenerep.scenarios.catalog import DriverDistribution, ScenarioSpec

BUILD_VERSION = 2  # bump when the way a scenario is built changes (2: jmIgnoreJunctionFoeProb)

VARIANTS = {"left_turn": 20, "double_merge": 40, "roundabout": 20}
TYPES = {"left_turn": 4, "double_merge": 6, "roundabout": 4}
SPEED_GAIN = (1.0, 2.0)
IGNORE_FOE_SPEED = 50.0  # m/s: foes at any speed may be ignored
SPLIT_SEED_BASE = {"train": 10_000, "test": 20_000}


def family(name: str) -> str:
    return "roundabout" if name.startswith("roundabout") else name


def variant_of_seed(spec: ScenarioSpec, episode_seed: int) -> int:
    """Index of the traffic variant episode `episode_seed` plays."""
    return (int(episode_seed) // 2) % VARIANTS[family(spec.name)]


def variant_name(split: str, k: int) -> str:
    return f"{split}_{k:02d}"


def driver_types(dist: DriverDistribution, n: int, rng: np.random.Generator) -> list[dict]:
    """Means of the driver types of one variant (the authors' scheme, see module doc)."""
    return [
        dict(
            speed_factor=float(rng.uniform(*dist.speed_factor)),
            min_gap=float(rng.uniform(*dist.min_gap)),
            imperfection=float(rng.uniform(*dist.imperfection)),
            speed_gain=float(rng.uniform(*SPEED_GAIN)),
            lc_impatience=float(rng.uniform(*dist.lc_impatience)),
            cooperative=float(rng.uniform(*dist.cooperativeness)),
            ignore_foe_prob=float(rng.uniform(*dist.ignore_foe_prob)),
            junction_impatience=float(rng.uniform(*dist.junction_impatience)),
        )
        for _ in range(n)
    ]


def traffic_definition(spec: ScenarioSpec, flow_scale: float = 1.0) -> dict:
    """Everything that defines a scenario's traffic, as plain data (also the cache key)."""
    fam = family(spec.name)
    variants = {}
    for split, split_spec in spec.splits.items():
        for k in range(VARIANTS[fam]):
            seed = SPLIT_SEED_BASE[split] + 100 * k
            rng = np.random.default_rng([seed, sum(map(ord, fam))])
            variants[variant_name(split, k)] = dict(
                seed=seed, types=driver_types(split_spec.drivers, TYPES[fam], rng), sigma=split_spec.drivers.sigma
            )
    return dict(rate=spec.flow_rate * flow_scale, variants=variants)


def _versions() -> dict:
    from importlib.metadata import version

    return {p: version(p) for p in ("smarts", "eclipse-sumo")}


def check_ego_ignoring(ego_ignoring: str) -> str:
    if ego_ignoring not in EGO_IGNORING:
        raise ValueError(f"unknown ego_ignoring {ego_ignoring!r}; valid: {', '.join(EGO_IGNORING)}")
    return ego_ignoring


def build_key(spec: ScenarioSpec, flow_scale: float, ego_ignoring: str = "step") -> str:
    net = networks.network(spec.name)
    traffic = traffic_definition(spec, flow_scale)
    if check_ego_ignoring(ego_ignoring) != "step":  # the default's builds keep their key
        traffic["ego_ignoring"] = ego_ignoring
    blob = json.dumps(
        dict(v=BUILD_VERSION, net=asdict(net), traffic=traffic, pkg=_versions()),
        sort_keys=True, default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def default_cache_dir() -> Path:
    root = os.environ.get("SCENEREP_SMARTS_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "scenerep", "smarts"
    )
    return Path(root)


def _sstudio_traffic(net: networks.NetworkDef, definition: dict, variant: dict):
    from smarts.sstudio import sstypes as t

    actors = {}
    s = variant["sigma"]
    for i, m in enumerate(variant["types"]):
        actor = t.TrafficActor(
            name=f"car{i}",
            speed=t.Distribution(mean=m["speed_factor"], sigma=s),
            min_gap=t.Distribution(mean=m["min_gap"], sigma=s),
            imperfection=t.Distribution(mean=m["imperfection"], sigma=s),
            lane_changing_model=t.LaneChangingModel(
                speed_gain=round(m["speed_gain"], 4),
                impatience=round(m["lc_impatience"], 4),
                cooperative=round(m["cooperative"], 4),
            ),
            junction_model=t.JunctionModel(
                ignore_foe_prob=round(m["ignore_foe_prob"], 4),
                ignore_foe_speed=IGNORE_FOE_SPEED,
                impatience=round(m["junction_impatience"], 4),
                # also foes already inside the junction, with the same probability (module doc)
                ignore_junction_foe_prob=round(m["ignore_foe_prob"], 4),
            ),
        )
        actors[actor] = 1.0
    flows = []
    for f in net.flows:
        route = t.Route(begin=(f.edges[0], f.lane, 0), end=(f.edges[-1], f.end_lane, "max"), via=tuple(f.edges[1:-1]))
        flows.append(t.Flow(route=route, rate=definition["rate"] * f.rate_scale, actors=actors, randomly_spaced=True))
    return t.Traffic(flows=flows)


def mark_ego_ignoring(route_file: Path, seed: int) -> tuple[int, int]:
    """`ego_ignoring="pair"`: in a built route file, each car ignores the ego for its whole
    trip with its type's jmIgnoreFoeProb (module doc). Returns (cars, cars ignoring the ego)."""
    import xml.etree.ElementTree as ET

    tree = ET.parse(route_file)
    root = tree.getroot()
    prob = {v.get("id"): float(v.get("jmIgnoreFoeProb", 0.0)) for v in root.iter("vType")}
    cars = ignoring = 0
    for vehicle in root.iter("vehicle"):
        vid = vehicle.get("id", "")
        cars += 1
        u = np.random.default_rng([seed, zlib.crc32(vid.encode())]).random()
        if u < prob.get(vehicle.get("type"), 0.0):
            param = ET.Element("param", key="junctionModel.ignoreIDs", value=EGO)
            vehicle.append(param)
            ignoring += 1
    tree.write(route_file, encoding="UTF-8", xml_declaration=True)
    return cars, ignoring


def ensure_built(spec: ScenarioSpec, flow_scale: float = 1.0, cache_dir: str | os.PathLike | None = None,
                 home: str | None = None, ego_ignoring: str = "step") -> Path:
    """The built scenario folder of `spec` (building it if absent)."""
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = build_key(spec, flow_scale, ego_ignoring)
    final = cache / f"{spec.name}-{key}"
    if (final / "build" / "done").exists():
        return final
    cache.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{spec.name}-", dir=cache))
    try:
        from scenerep.backends.smarts.runtime import smarts_home

        net = networks.network(spec.name)
        networks.write_network(net, tmp)
        definition = traffic_definition(spec, flow_scale)
        with smarts_home(home or str(tmp / "home")):
            import logging

            from smarts.sstudio import genscenario
            from smarts.sstudio import sstypes as t
            from smarts.sstudio.genscenario import gen_traffic

            # gen_traffic (used here to give each variant its own seed) logs a deprecation per call
            logging.getLogger(genscenario.__file__).setLevel(logging.ERROR)
            from smarts.sstudio.sstypes import MapSpec

            map_spec = MapSpec(source=str(tmp / "map.net.xml"), lanepoint_spacing=1.0)
            for name, variant in definition["variants"].items():
                gen_traffic(scenario=str(tmp), traffic=_sstudio_traffic(net, definition, variant), name=name,
                            seed=variant["seed"], map_spec=map_spec)
                if ego_ignoring == "pair":
                    mark_ego_ignoring(tmp / "build" / "traffic" / f"{name}.rou.xml", variant["seed"])
            del t
        (tmp / "build" / "done").write_text(key + "\n")
        shutil.rmtree(tmp / "home", ignore_errors=True)
        try:
            os.rename(tmp, final)
        except OSError:  # another process finished first
            if not (final / "build" / "done").exists():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final
