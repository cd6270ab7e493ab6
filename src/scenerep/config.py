"""The JSON round trip shared by every settings dataclass (`SACConfig`, `PPOConfig`,
`DTConfig`, `TrainConfig`): saved in config.json and checkpoints, read back on resume
and evaluation; and the valid values of their fields (`LIMITS`, `CHOICES`), checked when
one is built and by the CLI when it parses an option. Lowest layer: it imports nothing
of scenerep."""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

C = TypeVar("C", bound="DictConfig")


def _num(x: float) -> str:
    return f"{x:g}"


@dataclass(frozen=True)
class Range:
    """The valid values of a number (of every element, for a tuple field): `low` and
    `high` bounds (None: unbounded), each included unless `low_open` / `high_open`.
    NaN and infinities are never valid."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def __str__(self) -> str:
        """`>= 1`, `> 0`, `in [0, 1]`, `in (0, 1]`: the words every error message uses."""
        if self.high is None:
            return f"{'>' if self.low_open else '>='} {_num(self.low)}" if self.low is not None else "finite"
        if self.low is None:
            return f"{'<' if self.high_open else '<='} {_num(self.high)}"
        return (f"in {'(' if self.low_open else '['}{_num(self.low)}, "
                f"{_num(self.high)}{')' if self.high_open else ']'}")

    def contains(self, x: Any) -> bool:
        """Whether `x` is a finite number within the bounds (bools are not numbers here)."""
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            return False
        if self.low is not None and (x <= self.low if self.low_open else x < self.low):
            return False
        if self.high is not None and (x >= self.high if self.high_open else x > self.high):
            return False
        return True


ONE_OR_MORE = Range(1)
"""Counts and sizes: batch sizes, widths, steps."""
ZERO_OR_MORE = Range(0)
"""Counts that may be zero: warm-up steps, padding, seeds."""
POSITIVE = Range(0, low_open=True)
"""Rates and scales: learning rates, clip norms."""
FRACTION = Range(0, 1)
"""Discounts, probabilities: [0, 1]."""


def check_value(name: str, value: Any, limit: Range) -> None:
    """Raise ValueError `"NAME must be RANGE, got VALUE"` unless `value` (each element
    of a tuple or list) lies in `limit`."""
    for x in value if isinstance(value, (tuple, list)) else (value,):
        if not limit.contains(x):
            raise ValueError(f"{name} must be {limit}, got {value!r}")


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    """Raise ValueError naming the valid choices unless `value` is one of them."""
    if value not in choices:
        raise ValueError(f"unknown {name} {value!r}; valid: {', '.join(choices)}")


# ---------------------------------------------------------------------- JSON types
def _json_value(value: Any) -> str:
    """`string "32"`, `number 2.0`, `list [1, 2]`: a value as the JSON file shows it."""
    kind = ("null" if value is None else "boolean" if isinstance(value, bool) else
            "integer" if isinstance(value, int) else "number" if isinstance(value, float) else
            "string" if isinstance(value, str) else "list" if isinstance(value, (list, tuple)) else
            "object" if isinstance(value, Mapping) else type(value).__name__)
    try:
        shown = json.dumps(value)
    except (TypeError, ValueError):
        shown = repr(value)
    return f"{kind} {shown if len(shown) <= 40 else shown[:37] + '...'}"


def _is_union(hint: Any) -> bool:
    return typing.get_origin(hint) in (typing.Union, types.UnionType)


def describe_type(hint: Any) -> str:
    """What a field of type `hint` takes in JSON: `an integer`, `a list of integers`, ..."""
    if _is_union(hint):
        return " or ".join(describe_type(h) for h in typing.get_args(hint))
    if typing.get_origin(hint) is tuple:
        element = typing.get_args(hint)[0]
        return "a list of " + {int: "integers", float: "numbers", str: "strings"}.get(element, "values")
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string", dict: "a JSON object",
            type(None): "null"}.get(typing.get_origin(hint) or hint, str(hint))


def coerce(value: Any, hint: Any) -> tuple[bool, Any]:
    """(whether `value` read from JSON fits a field of type `hint`, the value to store).
    Ints are taken where a float is expected (as floats) and lists where a tuple is; a
    bool is never an int, and a float never an int, even 2.0."""
    if _is_union(hint):
        for h in typing.get_args(hint):
            ok, v = coerce(value, h)
            if ok:
                return True, v
        return False, value
    origin = typing.get_origin(hint) or hint
    if origin is type(None):
        return value is None, value
    if origin is bool:
        return isinstance(value, bool), value
    if origin is int:
        return isinstance(value, int) and not isinstance(value, bool), value
    if origin is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        return ok, float(value) if ok else value
    if origin is str:
        return isinstance(value, str), value
    if origin is dict:
        return isinstance(value, Mapping), dict(value) if isinstance(value, Mapping) else value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            return False, value
        element = typing.get_args(hint)[0]
        items = [coerce(v, element) for v in value]
        return all(ok for ok, _ in items), tuple(v for _, v in items)
    return True, value  # a type this round trip does not check


class DictConfig:
    """Settings dataclass base: a checked JSON round trip (tuples are saved as lists) and
    the valid values of its fields, checked by `__post_init__` so a settings object built
    from Python, the CLI or a config file never holds an out-of-range value."""

    LIMITS: ClassVar[dict[str, Range]] = {}
    """Valid range of each number field (for a tuple field, of each element)."""
    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {}
    """Valid values of each string field with a fixed set of them."""

    def __post_init__(self) -> None:
        self.check_fields()

    def check_fields(self) -> None:
        """Raise ValueError naming the field and its valid range or choices, for the first
        field outside them."""
        for name, limit in self.LIMITS.items():
            check_value(name, getattr(self, name), limit)
        for name, choices in self.CHOICES.items():
            check_choice(name, getattr(self, name), choices)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls: type[C], data: Mapping[str, Any], source: str = "", section: str = "") -> C:
        """Inverse of `to_dict`, checked: an unknown key (a stale or mistyped config), a
        value of the wrong JSON type or out of range raises ValueError naming `source`
        (the file), the key (under `section`, e.g. `agent.batch_size`) and what it takes.
        Missing keys take the defaults (a config saved before a field existed)."""
        where = f"{source}: " if source else ""
        prefix = f"{section}." if section else ""
        if not isinstance(data, Mapping):
            raise ValueError(f"{where}{section or cls.__name__} must be a JSON object of {cls.__name__} fields, "
                             f"got {_json_value(data)}")
        names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
        for key in data:
            if key not in names:
                close = difflib.get_close_matches(str(key), names, n=1)
                hint = f" (did you mean {prefix}{close[0]}?)" if close else ""
                raise ValueError(f"{where}unknown {cls.__name__} key {prefix}{key}{hint}")
        hints = typing.get_type_hints(cls)
        values = {}
        for key, value in data.items():
            ok, values[key] = coerce(value, hints[key])
            if not ok:
                raise ValueError(f"{where}{prefix}{key} must be {describe_type(hints[key])}, "
                                 f"got {_json_value(value)}")
        try:
            return cls(**values)
        except ValueError as exc:
            raise ValueError(f"{where}{section + ': ' if section else ''}{exc}") from None
