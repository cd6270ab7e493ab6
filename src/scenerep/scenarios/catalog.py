"""The paper's five urban scenarios (Section IV-A, Table I), backend-neutral.

A scenario here is what every backend must agree on: episode limits, traffic volume, the
driver-parameter distributions of each split, and the episode seeds. Road geometry lives
with each backend (it is built from the simulator's own primitives), described in the
backend's module and in the README.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace

SPLITS = ("train", "test")
SIM_DT = 0.1  # s: the paper's simulation interval


@dataclass(frozen=True)
class DriverDistribution:
    """Ranges the driver-type means are drawn from (uniform), per paper Table I and the
    authors' SUMO set-up; `sigma` is the per-vehicle spread around a type's mean."""

    speed_factor: tuple[float, float] = (0.6, 1.0)
    min_gap: tuple[float, float] = (2.0, 4.0)
    imperfection: tuple[float, float] = (0.3, 0.7)
    lc_impatience: tuple[float, float] = (0.0, 1.0)
    cooperativeness: tuple[float, float] = (0.0, 1.0)
    ignore_foe_prob: tuple[float, float] = (0.0, 1.0)
    junction_impatience: tuple[float, float] = (0.0, 1.0)
    sigma: float = 0.1


@dataclass(frozen=True)
class SplitSpec:
    """One split: its driver distribution and the offset of its episode seeds."""

    drivers: DriverDistribution
    seed_offset: int


#: Train uses the paper's Table I ranges. Test uses "different settings for parameters in
#: Table I in terms of randomness": imperfection shifted up, a narrower band of speed
#: factors around a higher mean, more impatient junction behaviour.
TRAIN = SplitSpec(DriverDistribution(), seed_offset=0)
TEST = SplitSpec(
    DriverDistribution(
        speed_factor=(0.7, 1.0),
        imperfection=(0.35, 0.75),
        junction_impatience=(0.2, 1.0),
    ),
    seed_offset=1,
)


@dataclass(frozen=True)
class Platoons:
    """Traffic released in platoons by upstream signals (urban arrivals are not Poisson).

    Every flow of the scenario enters during the green part of one shared cycle (the
    upstream signals are coordinated, so the platoons of all approaches arrive together)
    at `1 / green_fraction` times its mean rate, and not at all during red; the mean flow
    stays `flow_rate`. Each episode draws the phase at random. What it changes: gaps come
    grouped, long ones between platoons and few inside them, as behind real signals. Used
    when the backend's arrivals are `platoons`.
    """

    cycle_s: float = 30.0
    green_fraction: float = 0.6


@dataclass(frozen=True)
class ScenarioSpec:
    """One urban scenario."""

    name: str
    gym_id: str
    description: str
    max_steps: int
    """Episode limit in simulation steps (0.1 s)."""
    warmup_s: float
    """Traffic is simulated this long before the ego enters."""
    flow_rate: float
    """Vehicles per hour on each traffic flow (see the backend for the flows).

    Scaled (`flow_scale` 1.0) towards the paper's pattern, where the rule-based RDM fails
    while a careful scripted driver still succeeds: the paper's per-lane rates (100 veh/h; 80
    on the roundabout) leave our junctions nearly empty (its SUMO traffic also blocks and
    queues in ways IDM traffic does not), so every rate here is 5x the paper's; the double
    merge, which has no rate in the paper, gets the heaviest (1000 veh/h per route, 4 routes).
    Not yet calibrated: the RDM still succeeds more often than the paper's (README,
    "Rule-based drivers (calibration)").
    """
    splits: dict[str, SplitSpec] = field(default_factory=lambda: {"train": TRAIN, "test": TEST})
    arrivals: str = "poisson"
    """How this scenario's traffic enters by default (a backend setting; see
    `scenerep.backends.highway.ARRIVALS`): `poisson` or `platoons`."""
    platoons: Platoons = Platoons()
    """The signal cycle of `platoons` arrivals."""

    def episode_seed(self, split: str, index: int) -> int:
        """Seed of episode `index` of `split`: train seeds are even, test seeds odd, so
        the two splits never share one, and every agent meets the same episodes."""
        if split not in self.splits:
            raise ValueError(f"unknown split {split!r}; valid splits: {', '.join(self.splits)}")
        if index < 0:
            raise ValueError(f"episode index must be >= 0, got {index}")
        return 2 * index + self.splits[split].seed_offset


SCENARIOS: dict[str, ScenarioSpec] = {
    s.name: s
    for s in (
        ScenarioSpec(
            "left_turn",
            "scenerep/LeftTurn-v0",
            "Unprotected left turn from a 2-lane minor road across a 4-lane two-way major road "
            "onto its westbound rightmost lane, unsignalised T-junction, heavy traffic.",
            max_steps=400,
            warmup_s=15.0,
            flow_rate=500.0,
        ),
        ScenarioSpec(
            "double_merge",
            "scenerep/DoubleMerge-v0",
            "2-lane segment with two entrances and two exits whose flows weave; the ego "
            "enters at A (left) and must leave at exit B (straight on, right lane).",
            max_steps=400,
            warmup_s=15.0,
            flow_rate=1000.0,
        ),
        ScenarioSpec(
            "roundabout_a",
            "scenerep/RoundaboutA-v0",
            "4-arm 2-lane roundabout, dense traffic; enter from the east, take the 1st exit (north).",
            max_steps=400,
            warmup_s=30.0,
            flow_rate=400.0,
        ),
        ScenarioSpec(
            "roundabout_b",
            "scenerep/RoundaboutB-v0",
            "4-arm 2-lane roundabout, dense traffic; enter from the east, take the 2nd exit (west).",
            max_steps=600,
            warmup_s=30.0,
            flow_rate=400.0,
        ),
        ScenarioSpec(
            "roundabout_c",
            "scenerep/RoundaboutC-v0",
            "4-arm 2-lane roundabout, dense traffic; enter from the east, take the 3rd exit (south).",
            max_steps=800,
            warmup_s=30.0,
            flow_rate=400.0,
        ),
        ScenarioSpec(
            "overtake",
            "scenerep/Overtake-v0",
            "Small learning task (not from the paper): a straight 2-lane road where a slow car "
            "ahead must be passed without collision before the time limit.",
            max_steps=150,
            warmup_s=0.0,
            flow_rate=0.0,
        ),
    )
}

PAPER_SCENARIOS = ("left_turn", "double_merge", "roundabout_a", "roundabout_b", "roundabout_c")


def get_scenario(name: str) -> ScenarioSpec:
    """Look a scenario up by name, with an error listing the valid ones."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(
            f"unknown scenario {name!r}; valid scenarios: {', '.join(SCENARIOS)}"
        ) from None


def driver_range_fields() -> tuple[str, ...]:
    """The `DriverDistribution` fields that are (low, high) ranges."""
    return tuple(f.name for f in fields(DriverDistribution) if f.name != "sigma")


#: Bounds (low, high; None: unbounded) of the values of each driver setting: the
#: probabilities and 0..1 parameters, speed factors and gaps that cannot be negative.
DRIVER_BOUNDS: dict[str, tuple[float, float | None]] = {
    "speed_factor": (0.0, None), "min_gap": (0.0, None), "sigma": (0.0, None),
    **dict.fromkeys(("imperfection", "lc_impatience", "cooperativeness", "ignore_foe_prob", "junction_impatience"),
                    (0.0, 1.0)),
}


def _check_bounds(name: str, values: Sequence[float], given: object) -> None:
    low, high = DRIVER_BOUNDS[name]
    if not all(math.isfinite(v) and v >= low and (high is None or v <= high) for v in values):
        bounds = f"in [{low:g}, {high:g}]" if high is not None else f">= {low:g}"
        raise ValueError(f"driver setting {name!r} takes values {bounds}, got {given!r}")


def with_drivers(spec: ScenarioSpec, split: str, drivers: Mapping[str, Sequence[float] | float]) -> ScenarioSpec:
    """`spec` with some of `split`'s driver distribution replaced, for calibration sweeps.

    `drivers` maps a range field (e.g. `ignore_foe_prob`) to (low, high), or `sigma` to a
    number. The split's episode seeds stay the same, so a sweep compares like with like.
    """
    if split not in spec.splits:
        raise ValueError(f"unknown split {split!r}; valid splits: {', '.join(spec.splits)}")
    ranges = driver_range_fields()
    changes: dict[str, tuple[float, float] | float] = {}
    for name, value in drivers.items():
        if name == "sigma":
            if isinstance(value, Sequence) or float(value) < 0.0:
                raise ValueError(f"driver setting 'sigma' takes one number >= 0, got {value!r}")
            _check_bounds(name, [float(value)], value)
            changes[name] = float(value)
        elif name in ranges:
            if not isinstance(value, Sequence) or len(value) != 2 or float(value[0]) > float(value[1]):
                raise ValueError(f"driver setting {name!r} takes a range (low, high) with low <= high, got {value!r}")
            _check_bounds(name, [float(v) for v in value], value)
            changes[name] = (float(value[0]), float(value[1]))
        else:
            raise ValueError(f"unknown driver setting {name!r}; valid: {', '.join((*ranges, 'sigma'))}")
    old = spec.splits[split]
    splits = {**spec.splits, split: replace(old, drivers=replace(old.drivers, **changes))}
    return replace(spec, splits=splits)


def parse_drivers(items: list[str]) -> dict[str, list[float] | float]:
    """`["ignore_foe_prob=0.8,1.0", "sigma=0.2"]` -> {"ignore_foe_prob": [0.8, 1.0], "sigma": 0.2}."""
    out: dict[str, list[float] | float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            numbers = [float(v) for v in value.split(",")] if sep else []
        except ValueError:
            numbers = []
        if not numbers or len(numbers) > 2:
            raise ValueError(f"--drivers takes FIELD=LOW,HIGH (or sigma=VALUE), got {item!r}")
        out[name.strip()] = numbers[0] if len(numbers) == 1 else numbers
    return out
