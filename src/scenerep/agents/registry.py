"""Agents by name: rule-based drivers and the learned presets, behind one `Policy` API."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from scenerep.agents.rule_based import CAREFUL, RDM, GapAcceptanceDriver, RuleBasedDriver
from scenerep.agents.sac import PRESET_DEFAULTS, PRESETS

RULE_BASED = {"rdm": RDM, "careful": CAREFUL}
#: Neighbours each rule-based driver observes when evaluated (None: the state's default, 5,
#: Table II). The careful driver sees 12: with the 5 nearest it misses cars approaching
#: behind the ones queued beside it, and collides with them (README, calibration).
RULE_BASED_NEIGHBOURS: dict[str, int | None] = {"rdm": None, "careful": 12}
#: Learned agents (trained with `scenerep train`, evaluated from a run folder): the SAC
#: family (Scene-Rep, its ablations, SAC-LSTM, DrQ), PPO and the Decision Transformer.
LEARNED = (*PRESETS, "ppo", "dt")
AGENTS = (*RULE_BASED, *LEARNED)
#: Agents that observe bird's-eye raster frames: their env renders them (`raster`).
IMAGE_AGENTS = ("drq", "ppo")


def config_class(name: str) -> type:
    """The settings dataclass of a learned agent."""
    from scenerep.agents.dt import DTConfig
    from scenerep.agents.ppo import PPOConfig
    from scenerep.training.config import AgentConfig

    if name == "ppo":
        return PPOConfig
    if name == "dt":
        return DTConfig
    if name in PRESETS:
        return AgentConfig
    raise ValueError(f"unknown learned agent {name!r}; valid: {', '.join(LEARNED)}")


def default_config(name: str, **overrides: Any):
    """The agent's config: its class defaults, the baseline's own settings
    (`PRESET_DEFAULTS`), then `overrides`."""
    return config_class(name)(**{**PRESET_DEFAULTS.get(name, {}), **overrides})


def build_agent(name: str, obs_space: gym.spaces.Dict, config, device, seed: int):
    """A fresh learned agent for an environment's observation space."""
    from scenerep.agents.sac import make_agent
    from scenerep.scene.spaces import BEV

    if name in PRESETS:
        return make_agent(name, obs_space, config, device, seed=seed)
    if name == "ppo":
        from scenerep.agents.ppo import PPOAgent
        from scenerep.models.cnn import ConvEncoder

        if BEV not in obs_space.spaces:
            raise ValueError("agent 'ppo' sees raster frames: build its env with `raster` set")
        image_space = gym.spaces.Dict({BEV: obs_space[BEV]})
        import torch

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            encoder = ConvEncoder(obs_space[BEV].shape[0], width=config.encoder_width, channels=config.cnn_channels)
        return PPOAgent(encoder, config.encoder_width, config, device, seed, obs_space=image_space)
    if name == "dt":
        from scenerep.agents.dt import DTAgent
        from scenerep.agents.sac import state_config_from_space

        return DTAgent(state_config_from_space(obs_space), config, device, seed)
    raise ValueError(f"unknown learned agent {name!r}; valid: {', '.join(LEARNED)}")


def check_agent(name: str) -> str:
    """Return `name` if it is a known agent, else raise an error listing the valid ones."""
    if name not in AGENTS:
        raise ValueError(f"unknown agent {name!r}; valid agents: {', '.join(AGENTS)}")
    return name


def make_rule_based(name: str, env) -> RuleBasedDriver:
    """A rule-based driver for `env` (it reads the env's lane graph and mission: its map)."""
    if name not in RULE_BASED:
        raise ValueError(
            f"agent {name!r} is not rule-based; rule-based agents: {', '.join(RULE_BASED)} "
            f"(learned agents are evaluated with `--run RUN`)"
        )
    inner = env.unwrapped
    cls = GapAcceptanceDriver if name == "careful" else RuleBasedDriver
    return cls(inner.backend.lane_graph, inner.backend.mission, RULE_BASED[name])
