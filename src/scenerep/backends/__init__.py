"""Simulator backends behind the `SimBackend` interface; `make_backend` picks one by name."""

from __future__ import annotations

from scenerep.backends.base import SimBackend
from scenerep.scenarios.catalog import ScenarioSpec, with_drivers

BACKENDS = ("highway", "smarts")


def make_backend(name: str, scenario: ScenarioSpec, split: str, drivers: dict | None = None, **kwargs) -> SimBackend:
    """Build backend `name` for a scenario and split (simulators are imported lazily).

    `drivers` overrides parts of the split's driver distribution (see `with_drivers`); it
    is a setting of every backend, applied to the scenario before the backend sees it.
    """
    if drivers:
        scenario = with_drivers(scenario, split, drivers)
    if name == "highway":
        from scenerep.backends.highway.backend import HighwayBackend

        _check_options(HighwayBackend, name, kwargs)
        return HighwayBackend(scenario, split, **kwargs)
    if name == "smarts":
        try:
            import smarts  # noqa: F401  (the optional extra)

            from scenerep.backends.smarts.backend import SmartsBackend
        except ImportError as exc:
            raise ValueError(
                "backend 'smarts' is not available here: install the extra with "
                "`pip install -e .[smarts]` (see docs/guide/smarts.md)"
            ) from exc
        _check_options(SmartsBackend, name, kwargs)
        return SmartsBackend(scenario, split, **kwargs)
    raise ValueError(f"unknown backend {name!r}; valid backends: {', '.join(BACKENDS)}")


def _check_options(cls: type, name: str, kwargs: dict) -> None:
    """A backend setting the backend does not have is an error naming the ones it has
    (e.g. `junctions` is the highway traffic's)."""
    import inspect

    valid = [p for p in inspect.signature(cls.__init__).parameters if p not in ("self", "scenario", "split")]
    valid.append("drivers")
    unknown = sorted(set(kwargs) - set(valid))
    if unknown:
        raise ValueError(f"backend {name!r} has no setting {', '.join(map(repr, unknown))}; "
                         f"its settings: {', '.join(valid)}")
