"""The paper's scene state s_t = [M_t; K_t] (Section III-A) as a gymnasium Dict space."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

#: Observation keys, in the paper's words.
MOTION_HISTORY = "motion_history"  # [n+1, T_h, 5] (x, y, vx, vy, heading), ego frame
MOTION_MASK = "motion_mask"  # [n+1, T_h] 1 where a history step is real
CANDIDATE_ROUTES = "candidate_routes"  # [n+1, N_k, T_K, 3] (x, y, heading), ego frame
ROUTE_MASK = "route_mask"  # [n+1, N_k, T_K] 1 where a waypoint is real
OBS_KEYS = (MOTION_HISTORY, MOTION_MASK, CANDIDATE_ROUTES, ROUTE_MASK)
BEV = "bev"  # [frames * channels, H, W] uint8 raster frames, only for image agents (env `raster`)

#: Bound on ego-frame coordinates and speeds in the Box spaces (metres, m/s).
COORD_BOUND = 1.0e3


@dataclass(frozen=True)
class StateConfig:
    """Sizes and search radii of the scene state (Table II defaults)."""

    n_neighbours: int = 5
    """n: the nearest neighbours kept, besides the ego."""
    history_steps: int = 10
    """T_h: motion history length, in simulation steps (0.1 s)."""
    num_routes: int = 2
    """N_k: candidate routes per vehicle."""
    route_points: int = 10
    """T_K: waypoints per candidate route."""
    neighbour_radius: float = 100.0
    """d_n: neighbours farther than this (m) are not observed."""
    route_search_radius: float = 5.0
    """d: lane-graph nodes within this distance (m) of a vehicle start a route search."""
    waypoint_spacing: float = 2.0
    """Spacing of route waypoints (m); the search length is l = spacing * T_K."""

    @property
    def route_length(self) -> float:
        """l: depth-first search length along the lane graph (m)."""
        return self.waypoint_spacing * self.route_points

    def __post_init__(self) -> None:
        for name in ("history_steps", "num_routes", "route_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_neighbours < 0:
            raise ValueError(f"n_neighbours must be >= 0, got {self.n_neighbours}")


def observation_space(cfg: StateConfig) -> gym.spaces.Dict:
    """Dict space of the scene state; masks are MultiBinary (int8)."""
    n1 = cfg.n_neighbours + 1
    return gym.spaces.Dict(
        {
            MOTION_HISTORY: gym.spaces.Box(
                -COORD_BOUND, COORD_BOUND, (n1, cfg.history_steps, 5), np.float32
            ),
            MOTION_MASK: gym.spaces.MultiBinary((n1, cfg.history_steps)),
            CANDIDATE_ROUTES: gym.spaces.Box(
                -COORD_BOUND, COORD_BOUND, (n1, cfg.num_routes, cfg.route_points, 3), np.float32
            ),
            ROUTE_MASK: gym.spaces.MultiBinary((n1, cfg.num_routes, cfg.route_points)),
        }
    )


def state_config_from_space(obs_space: gym.spaces.Dict) -> StateConfig:
    """Recover the sizes of a `StateConfig` from an observation space's shapes (the search
    radii and waypoint spacing, which no shape shows, keep their defaults)."""
    n1, t_h, _ = obs_space[MOTION_HISTORY].shape
    _, n_k, t_k, _ = obs_space[CANDIDATE_ROUTES].shape
    return StateConfig(n_neighbours=n1 - 1, history_steps=t_h, num_routes=n_k, route_points=t_k)
