"""The one episode loop: a policy drives one episode of an env, and observers see each step.

Evaluation (trajectory logs, video frames), the Decision Transformer's data collection
and `render-state` all run episodes through `run_episode`; the trainer's loop is its own
(it overlaps simulator and learner steps).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np

from scenerep.envs.scenario_env import ScenarioEnv


class Policy(Protocol):
    """What an episode needs from an agent: `reset()` at the start, then one action per step."""

    def reset(self) -> None: ...

    def act(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> np.ndarray: ...


class StepRecord(NamedTuple):
    """One decision step, as an observer sees it after the env stepped."""

    t: int
    """Decision index in the episode (0 for the first action)."""
    obs: dict[str, np.ndarray]
    """The observation the policy acted on."""
    info: dict[str, Any]
    """The info that came with `obs` (pose, speed, simulation step)."""
    action: np.ndarray
    reward: float
    terminated: bool
    truncated: bool
    next_info: dict[str, Any]


@dataclass
class EpisodeResult:
    index: int
    seed: int
    outcome: str | None
    """None if the episode was cut at `max_steps` before it ended."""
    steps: int
    completion_time_s: float | None
    episode_return: float
    trajectory: str
    wall_s: float


def run_episode(env: ScenarioEnv, policy: Policy, index: int,
                on_step: Callable[[StepRecord], None] | None = None,
                on_reset: Callable[[dict[str, np.ndarray], dict[str, Any]], None] | None = None,
                max_steps: int | None = None) -> EpisodeResult:
    """Episode `index` of the env's split (`env.reset(seed=index)`) driven by `policy`;
    `on_reset` sees the first observation, `on_step` every step. Ends when the episode
    does, or after `max_steps` decisions."""
    t0 = time.perf_counter()
    obs, info = env.reset(seed=index)
    policy.reset()
    if on_reset is not None:
        on_reset(obs, info)
    total, t, outcome = 0.0, 0, None
    while max_steps is None or t < max_steps:
        action = np.asarray(policy.act(obs, info), dtype=np.float32)
        next_obs, r, terminated, truncated, next_info = env.step(action)
        total += r
        if on_step is not None:
            on_step(StepRecord(t, obs, info, action, float(r), terminated, truncated, next_info))
        obs, info, t = next_obs, next_info, t + 1
        if terminated or truncated:
            outcome = info["outcome"]
            break
    return EpisodeResult(
        index=index,
        seed=info["episode_seed"],
        outcome=outcome,
        steps=info["sim_steps"],
        completion_time_s=info.get("completion_time_s"),
        episode_return=total,
        trajectory="",
        wall_s=time.perf_counter() - t0,
    )
