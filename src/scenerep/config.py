"""The JSON round trip shared by every settings dataclass (`SACConfig`, `PPOConfig`,
`DTConfig`, `TrainConfig`): saved in config.json and checkpoints, read back on resume
and evaluation. Lowest layer: it imports nothing of scenerep."""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

C = TypeVar("C", bound="DictConfig")


class DictConfig:
    """JSON round trip: tuples become lists, and unknown keys raise so a stale config is
    noticed."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls: type[C], data: dict[str, Any]) -> C:
        """Inverse of `to_dict`; unknown keys raise so a stale config is noticed."""
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
        return cls(**data)
