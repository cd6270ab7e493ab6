"""highway-env backend. This module stays light (no simulator import): the CLI reads it."""

from __future__ import annotations

JUNCTION_MODELS = ("route", "straight")
"""How the traffic's junction rule predicts each car's future: along its route (the
default), or as a straight line with no fork rule (the traffic before commit c49fb41, kept
to reproduce the runs made on it)."""


def junction_model(name: str) -> str:
    """`name` if it is a junction model, else an error naming the valid ones."""
    if name not in JUNCTION_MODELS:
        raise ValueError(f"unknown junction model {name!r}; valid: {', '.join(JUNCTION_MODELS)}")
    return name


ARRIVALS = ("poisson", "platoons")
"""How traffic enters: Poisson arrivals on every flow (the traffic before platoons were
added, kept to reproduce the runs made on it), or platoons released by coordinated upstream
signals (`scenerep.scenarios.catalog.Platoons`). `platoons:CYCLE:GREEN` sets the signal
cycle (s) and green fraction instead of the scenario's own, for calibration sweeps."""


def arrival_model(value: str) -> tuple[str, tuple[float, float] | None]:
    """(`poisson` | `platoons`, (cycle_s, green_fraction) or None for the scenario's own),
    or an error naming the valid forms."""
    name, _, rest = value.partition(":")
    if name not in ARRIVALS or (rest and name != "platoons"):
        raise ValueError(f"unknown arrivals {value!r}; valid: poisson, platoons, platoons:CYCLE_S:GREEN_FRACTION")
    if not rest:
        return name, None
    try:
        cycle, green = (float(x) for x in rest.split(":"))
    except ValueError:
        raise ValueError(f"arrivals {value!r}: write platoons:CYCLE_S:GREEN_FRACTION, e.g. platoons:30:0.6") from None
    if cycle <= 0.0 or not 0.0 < green <= 1.0:
        raise ValueError(f"arrivals {value!r}: the cycle must be > 0 s and the green fraction in (0, 1]")
    return name, (cycle, green)
