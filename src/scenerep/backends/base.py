"""The one small interface every simulator backend implements.

Nothing above `scenerep.backends` imports a simulator: environments, agents and
evaluation talk to a `SimBackend` only. Poses cross this interface in the right-handed
world frame of `scenerep.scene.lane_graph` (x east, y north, counter-clockwise headings).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from scenerep.scene.lane_graph import LaneGraph
from scenerep.scene.world import Mission, VehicleStates


class SimError(RuntimeError):
    """The simulator failed mid-episode; the episode ends with outcome `sim_error`."""


class SimBackend(Protocol):
    """A simulator behind the scene state: one ego with the hybrid action, traffic around it."""

    name: str
    dt: float
    lane_graph: LaneGraph
    mission: Mission

    def reset(self, seed: int) -> None:
        """Start an episode: build traffic (pre-simulated), place the ego on its start route."""

    def act(self, target_speed: float, lane_change: int) -> None:
        """Set the ego's target speed (m/s) and held lane-change command (-1 right, 0 keep, +1 left)."""

    def step(self) -> None:
        """Advance one simulation step of `dt` seconds. May raise `SimError`."""

    def vehicles(self) -> VehicleStates:
        """Current states of the ego (index 0) and all traffic."""

    def ego_lane(self) -> tuple[str, float] | None:
        """The lane the ego is on now and its arclength along it, or None if on no lane."""

    def ego_collided(self) -> bool:
        """Whether the ego has collided with anything."""

    def ego_off_road(self) -> bool:
        """Whether the ego has left the drivable area."""

    def render(self) -> np.ndarray:
        """An RGB frame [H, W, 3] uint8 of the scene around the ego."""

    def close(self) -> None:
        """Release simulator resources (processes, windows)."""
