"""Reading a run folder: a run's trained agent (best or last checkpoint), its settings and
the env settings it was trained with, so it is evaluated on the traffic it learned on.

Writing one is `scenerep.training.run_folder`.
"""

from __future__ import annotations

import dataclasses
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
from scenerep.training.config import SB3_AGENT, TrainConfig, resolve_device
from scenerep.training.run_folder import (
    POLICY_FILE,
    checkpoint_record,
    last_checkpoint_dir,
    preference,
    read_policy_file,
)


def read_json(path: Path) -> Any:
    """A JSON file's content; broken JSON is a ValueError naming the file and the line."""
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON: {exc.msg} at line {exc.lineno}, column {exc.colno}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a JSON text file (not UTF-8)") from None


#: The `env` keys of a run's config.json that evaluation reads, with their JSON types.
_ENV_KEYS: dict[str, type | tuple[type, ...]] = {"scenario": str, "backend": str, "frame_skip": int, "state": dict}


def _check_env(env: Any, path: Path) -> None:
    """The `env` section a run is evaluated on: present, with its keys of the right types."""
    if not isinstance(env, dict):
        raise ValueError(f"{path}: env must be a JSON object (the env the run trained on)")
    for key, kind in _ENV_KEYS.items():
        value = env.get(key)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise ValueError(f"{path}: env.{key} must be {'an integer' if kind is int else kind.__name__}, "
                             f"got {json.dumps(value)}")
    unknown = sorted(set(env["state"]) - {f.name for f in dataclasses.fields(StateConfig)})
    if unknown:
        raise ValueError(f"{path}: env.state has unknown StateConfig key(s) {', '.join(unknown)}")
    for key in ("raster", "backend_kwargs"):
        if env.get(key) is not None and not isinstance(env[key], dict):
            raise ValueError(f"{path}: env.{key} must be a JSON object or null, got {json.dumps(env[key])}")


def read_run_config(run: Path, missing: str) -> tuple[dict[str, Any], TrainConfig, Any]:
    """A run folder's config.json, checked like every settings file: (the JSON, its
    `TrainConfig`, its agent's config). `missing` is the error when there is none."""
    path = Path(run) / "config.json"
    if not path.is_file():
        raise ValueError(missing)
    config = read_json(path)
    if not isinstance(config, dict) or not isinstance(config.get("train"), dict):
        raise ValueError(f"{path}: not a run config (no \"train\" section)")
    train = TrainConfig.from_dict(config["train"], str(path), "train")
    if train.agent == SB3_AGENT:  # Stable-Baselines3's SAC (`scenerep.sb3`, optional): it checks its own
        return config, train, config.get("agent")  # `agent` section (`SB3Config`) when it loads the run
    try:
        cls = config_class(train.agent)
    except ValueError as exc:
        raise ValueError(f"{path}: train.agent: {exc}") from None
    agent_cfg = cls.from_dict(config.get("agent"), str(path), "agent")
    return config, train, agent_cfg


def checkpoint_counters(run: Path) -> dict[str, Any]:
    """The counters (`step`, `episodes`, ...) of a run folder's last checkpoint."""
    ck = load_checkpoint(last_checkpoint_dir(Path(run) / "checkpoints") / "agent.pt")
    return dict(ck.meta.get("counters") or {})


def run_env_kwargs(config: dict) -> dict[str, Any]:
    """The env settings a run was trained with (frame skip, state sizes, raster frames and
    backend settings such as `flow_scale`), so it is evaluated on the traffic it learned on."""
    env = config["env"]
    return {"frame_skip": env["frame_skip"], "state": env["state"], "raster": env.get("raster"),
            "backend_kwargs": dict(env.get("backend_kwargs") or {})}


def load_agent(run: Path, which: str = "best", device: str = "auto") -> tuple[Any, dict]:
    """The agent of a run folder's `best` (or `last`) checkpoint, and the run's config.

    Reads `checkpoints/<which>/agent.pt` (the full state) when the run still has it, else
    the run's compact `policy.pt` (the networks that act, as committed under results/).
    A run without a best window yet gives its last policy."""
    run = Path(run)
    config, train, agent_cfg = read_run_config(run, f"{run} is not a training run (no config.json)")
    _check_env(config.get("env"), run / "config.json")
    if train.agent == SB3_AGENT:  # an SB3 run (`scenerep.sb3.train_sb3`): SB3 rebuilds its policy
        try:
            from scenerep.sb3 import load_sb3_agent
        except ImportError as exc:  # the optional extra is missing: bad input, not a bug
            raise ValueError(f"{run} is a Stable-Baselines3 run: pip install -e '.[bench]' ({exc})") from None
        sb3_agent = load_sb3_agent(run, config, which, device)
        return sb3_agent, sb3_agent.config
    dev = resolve_device(device)
    env = config["env"]
    raster = env.get("raster")
    obs_space = env_observation_space(StateConfig(**env["state"]), RasterConfig(**raster) if raster else None)
    agent = build_agent(train.agent, obs_space, agent_cfg, dev, seed=train.seed)
    found = [w for w in preference(which) if (run / "checkpoints" / w / "agent.pt").exists()]
    if found:
        ck = load_checkpoint(run / "checkpoints" / found[0] / "agent.pt", map_location=dev)
        agent.load_state_dict(ck.state["agent"])
        used, counters = found[0], ck.meta["counters"]
    elif (run / POLICY_FILE).exists():
        used, policy, counters = read_policy_file(run, which, dev)
        agent.load_policy_state_dict(policy)
    else:
        raise ValueError(f"{run}: no '{which}' checkpoint (expected {run / 'checkpoints' / which / 'agent.pt'}) "
                         f"and no {POLICY_FILE}")
    config["checkpoint"] = checkpoint_record(used, counters)
    return agent, config


def load_policy(run: str | Path, which: str = "best", device: str = "auto") -> Policy:
    """A trained run as a policy: `act(obs)` gives its deterministic action for one
    observation of an env built with the run's settings (`run_env_kwargs(policy.config)`);
    `reset()` before each episode. Read from `checkpoints/` or the compact `policy.pt`."""
    agent, config = load_agent(Path(run), which, device)
    policy = DTPolicy(agent) if config["train"]["agent"] == "dt" else RunPolicy(agent)
    policy.config = config  # type: ignore[attr-defined]
    return policy


_LABEL_SECTIONS = ("train", "agent")
#: Not settings of the method: where a run ran and wrote, and `compile` (the same losses,
#: compiled; tested equal to the eager ones), so compiled and eager seeds pool in one cell.
_LABEL_SKIP = {"out", "device", "threads", "resume", "log_every", "checkpoint_every", "compile"}


def flat_settings(config: dict) -> dict[str, object]:
    """A run config's scalar train and agent settings, flattened (not where it ran or wrote);
    a list of numbers (layer widths, CNN channels) as one text, `16/32/32/64`, the same
    whether the config came from JSON (a list) or a dataclass (a tuple)."""
    flat: dict[str, object] = {}
    for section in _LABEL_SECTIONS:
        for key, value in (config.get(section) or {}).items():
            if key in _LABEL_SKIP:
                continue
            if isinstance(value, (int, float, str, bool)):
                flat[key] = value
            elif isinstance(value, (list, tuple)) and value and all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
                flat[key] = "/".join(str(v) for v in value)
    return flat


def run_settings(run: Path) -> dict[str, object]:
    """The run's scalar train and agent settings (flattened), from its config.json."""
    cfg_path = Path(run) / "config.json"
    if not cfg_path.exists():
        return {}
    config = read_json(cfg_path)
    return flat_settings(config) if isinstance(config, dict) else {}


class RunPolicy:
    """A trained agent as an evaluation policy: the mean action (deterministic)."""

    def __init__(self, agent) -> None:
        self.agent = agent

    def reset(self) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray], info: dict | None = None) -> np.ndarray:
        return self.agent.act(obs, deterministic=True)


def load_run_policy(run: Path, which: str, device: str) -> tuple[Callable[[Any], Policy], str, dict]:
    """(make_policy(env), agent name, run config) for evaluating a run's checkpoint."""
    agent, config = load_agent(run, which, device)
    name = config["train"]["agent"]
    if name == "dt":
        return (lambda env: DTPolicy(agent)), name, config
    return (lambda env: RunPolicy(agent)), name, config


def saved_configs(run: Path) -> tuple[TrainConfig, Any]:
    """The `TrainConfig` and agent settings a run folder was started with (to resume it),
    checked as `read_run_config` does."""
    _, train, agent_cfg = read_run_config(run, f"--resume: {run} holds no run (no config.json)")
    if train.agent == SB3_AGENT:  # SB3 saves no replay buffer or optimisers to resume from
        raise ValueError(f"--resume: {run} is a Stable-Baselines3 run ({SB3_AGENT}), which cannot be resumed")
    return train, agent_cfg
