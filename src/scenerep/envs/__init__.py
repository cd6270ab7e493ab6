"""Gymnasium environments of the scenarios (ids `scenerep/<Name>-v0`)."""

from __future__ import annotations

import gymnasium as gym

from scenerep.scenarios.catalog import SCENARIOS


def register_envs() -> None:
    """Register every scenario's gymnasium id once."""
    for spec in SCENARIOS.values():
        if spec.gym_id not in gym.registry:
            gym.register(
                id=spec.gym_id,
                entry_point="scenerep.envs.scenario_env:ScenarioEnv",
                kwargs={"scenario": spec.name},
                disable_env_checker=True,
            )
