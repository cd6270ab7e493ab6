"""The paper's hybrid action (Section IV-B): a 2-D box read as target speed and lane change."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

ACTION_DIM = 2
"""(target speed, lane change): the action's size, for every network and buffer that holds one."""
V_MAX = 10.0  # m/s, Table II
LANE_RIGHT, LANE_KEEP, LANE_LEFT = -1, 0, 1


def action_space() -> gym.spaces.Box:
    """Box(-1, 1, (2,)): a[0] -> target speed, a[1] -> lane change by three equal bins."""
    return gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)


def decode_action(action: np.ndarray, v_max: float = V_MAX) -> tuple[float, int]:
    """(target speed in [0, v_max] m/s, lane change -1 right / 0 keep / +1 left).

    Bins: [-1, -1/3) -> right, [-1/3, 1/3] -> keep, (1/3, 1] -> left. Raises ValueError on
    a wrong shape, NaN, or values outside [-1, 1].
    """
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (ACTION_DIM,):
        raise ValueError(f"action must have shape ({ACTION_DIM},) = (speed, lane change), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action contains NaN or inf: {a.tolist()}")
    if np.any(np.abs(a) > 1.0 + 1e-6):
        raise ValueError(f"action out of range [-1, 1]: {a.tolist()}")
    speed = (float(np.clip(a[0], -1, 1)) + 1.0) / 2.0 * v_max
    lane = LANE_RIGHT if a[1] < -1 / 3 else (LANE_LEFT if a[1] > 1 / 3 else LANE_KEEP)
    return speed, lane


def encode_action(target_speed: float, lane_change: int, v_max: float = V_MAX) -> np.ndarray:
    """The box action that `decode_action` reads as (target_speed, lane_change)."""
    if lane_change not in (LANE_RIGHT, LANE_KEEP, LANE_LEFT):
        raise ValueError(f"lane_change must be -1, 0 or 1, got {lane_change}")
    a0 = np.clip(target_speed / v_max, 0.0, 1.0) * 2.0 - 1.0
    return np.array([a0, 2.0 / 3.0 * lane_change], dtype=np.float32)
