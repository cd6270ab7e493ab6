"""The backend-neutral world: what a simulator backend reports and what it is asked to do.

`Mission` (where the ego starts and must go) and `VehicleStates` (every vehicle now) are
the types the scene state, the raster, the outcome judge and the rule-based drivers read;
the backends (`scenerep.backends`) produce them. Poses are in the right-handed world frame
of `scenerep.scene.lane_graph` (x east, y north, counter-clockwise headings).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Mission:
    """Where the ego starts and where it must go, in lane-graph ids."""

    start_lanes: tuple[str, ...]
    """Lanes of the starting route; the ego starts at a random position along them."""
    target_lanes: tuple[str, ...]
    """Lanes of the target lane segment: success once the ego is on one ..."""
    target_s: float = 0.0
    """... at or past this arclength (m) along it."""


@dataclass
class VehicleStates:
    """Every vehicle on the road now, the ego at index 0."""

    ids: np.ndarray  # [N] int64, stable over an episode
    position_N2: np.ndarray  # [N, 2] float64, metres
    velocity_N2: np.ndarray  # [N, 2] float64, m/s
    heading_N: np.ndarray  # [N] float64, radians, wrapped
    length_N: np.ndarray  # [N] float64, metres
    width_N: np.ndarray  # [N] float64, metres
