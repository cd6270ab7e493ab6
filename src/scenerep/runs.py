"""Reading a run folder: a run's trained agent (best or last checkpoint), its settings and
the env settings it was trained with, so it is evaluated on the traffic it learned on.

Writing one is `scenerep.training.run_folder`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import numpy as np

from scenerep.agents.dt import DTPolicy
from scenerep.envs.episode import Policy
from scenerep.envs.scenario_env import env_observation_space
from scenerep.registry import build_agent, config_class
from scenerep.scene.raster import RasterConfig
from scenerep.scene.spaces import StateConfig
from scenerep.training.checkpoint import load_checkpoint
from scenerep.training.config import TrainConfig, resolve_device


def run_env_kwargs(config: dict) -> dict[str, Any]:
    """The env settings a run was trained with (frame skip, state sizes, raster frames and
    backend settings such as `flow_scale`), so it is evaluated on the traffic it learned on."""
    env = config["env"]
    return {"frame_skip": env["frame_skip"], "state": env["state"], "raster": env.get("raster"),
            "backend_kwargs": dict(env.get("backend_kwargs") or {})}


def load_agent(run: Path, which: str = "best", device: str = "auto") -> tuple[Any, dict]:
    """The agent of a run folder's `best` (or `last`) checkpoint, and the run's config."""
    run = Path(run)
    cfg_path = run / "config.json"
    if not cfg_path.exists():
        raise ValueError(f"{run} is not a training run (no config.json)")
    config = json.loads(cfg_path.read_text())
    d = run / "checkpoints" / which
    if not (d / "agent.pt").exists():
        if which == "best" and (run / "checkpoints" / "last" / "agent.pt").exists():
            d = run / "checkpoints" / "last"  # no 20-episode window with a success yet
        else:
            raise ValueError(f"{run}: no '{which}' checkpoint (expected {d / 'agent.pt'})")
    dev = resolve_device(device)
    ck = load_checkpoint(d / "agent.pt", map_location=dev)
    name = config["train"]["agent"]
    agent_cfg = config_class(name).from_dict(config["agent"])
    env = config["env"]
    raster = env.get("raster")
    obs_space = env_observation_space(StateConfig(**env["state"]), RasterConfig(**raster) if raster else None)
    agent = build_agent(name, obs_space, agent_cfg, dev, seed=config["train"]["seed"])
    agent.load_state_dict(ck.state["agent"])
    config["checkpoint"] = {"which": d.name, **{k: ck.meta["counters"][k] for k in ("step", "episodes", "best_success")
                                                if k in ck.meta["counters"]}}
    return agent, config


_LABEL_SECTIONS = ("train", "agent")
_LABEL_SKIP = {"out", "device", "threads", "resume", "log_every", "checkpoint_every"}


def flat_settings(config: dict) -> dict[str, object]:
    """A run config's scalar train and agent settings, flattened (not where it ran or wrote)."""
    flat: dict[str, object] = {}
    for section in _LABEL_SECTIONS:
        for key, value in (config.get(section) or {}).items():
            if key not in _LABEL_SKIP and isinstance(value, (int, float, str, bool)):
                flat[key] = value
    return flat


def run_settings(run: Path) -> dict[str, object]:
    """The run's scalar train and agent settings (flattened), from its config.json."""
    cfg_path = Path(run) / "config.json"
    if not cfg_path.exists():
        return {}
    return flat_settings(json.loads(cfg_path.read_text()))


class RunPolicy:
    """A trained agent as an evaluation policy: the mean action (deterministic)."""

    def __init__(self, agent) -> None:
        self.agent = agent

    def reset(self) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray], info: dict) -> np.ndarray:
        return self.agent.act(obs, deterministic=True)


def load_run_policy(run: Path, which: str, device: str) -> tuple[Callable[[Any], Policy], str, dict]:
    """(make_policy(env), agent name, run config) for evaluating a run's checkpoint."""
    agent, config = load_agent(run, which, device)
    name = config["train"]["agent"]
    if name == "dt":
        return (lambda env: DTPolicy(agent)), name, config
    return (lambda env: RunPolicy(agent)), name, config


def saved_configs(run: Path) -> tuple[TrainConfig, Any]:
    """The `TrainConfig` and agent settings a run folder was started with (to resume it)."""
    cfg_path = Path(run) / "config.json"
    if not cfg_path.exists():
        raise ValueError(f"--resume: {run} holds no run (no config.json)")
    saved = json.loads(cfg_path.read_text())
    train = TrainConfig(**saved["train"])
    return train, config_class(train.agent).from_dict(saved["agent"])
