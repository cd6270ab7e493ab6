"""The one place where names become things: agent names to their settings classes, agents,
learners and trainers, and the rule-based drivers.

Everything below this module takes built objects (an encoder, an agent, a learner, an
env); everything above it (run folders, evaluation, the CLI) asks here by name.
"""

from __future__ import annotations

from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch

from scenerep.agents.common import seeded_init
from scenerep.agents.drq import DrQAgent
from scenerep.agents.dt import DTAgent, DTConfig
from scenerep.agents.ppo import PPOAgent, PPOConfig
from scenerep.agents.rule_based import MAP_DRIVERS, DriverSettings, RandomDriver, RuleBasedDriver, map_driver
from scenerep.agents.sac import SACAgent, SACConfig
from scenerep.models.cnn import ConvEncoder
from scenerep.models.mst import MultiStageTransformer
from scenerep.models.recurrent import RecurrentSceneEncoder
from scenerep.scene.raster import RasterConfig
from scenerep.scene.spaces import BEV, state_config_from_space
from scenerep.training.config import TrainConfig, resolve_device
from scenerep.training.env_process import make_train_env
from scenerep.training.learners import Learner, OffPolicyLearner, OnPolicyLearner
from scenerep.training.run_folder import RunLock, check_run_folder
from scenerep.training.trainer import Trainer

#: Paper variants (Table V ablations), the authors' trained SLT setting and the SAC
#: baselines: which parts an agent has.
#: `encoder`: "mst" (Section III-B), "lstm" (baseline 2, `models.recurrent`) or "cnn"
#: (DrQ, baseline 1, on raster frames; `models.cnn`, random-shift augmentation).
PRESETS: dict[str, dict[str, Any]] = {
    "scenerep": dict(encoder="mst", use_slt=True, use_routes=True, use_ego_routes=True),
    "scenerep-authors": dict(encoder="mst", use_slt=True, use_routes=True, use_ego_routes=True),
    "mst": dict(encoder="mst", use_slt=False, use_routes=True, use_ego_routes=True),
    "mst-no-ego-routes": dict(encoder="mst", use_slt=False, use_routes=True, use_ego_routes=False),
    "mst-no-routes": dict(encoder="mst", use_slt=False, use_routes=False, use_ego_routes=False),
    "slt-no-routes": dict(encoder="mst", use_slt=True, use_routes=False, use_ego_routes=False),
    "sac-lstm": dict(encoder="lstm", use_slt=False),
    "drq": dict(encoder="cnn", use_slt=False),
}


def has_slt(agent: str) -> bool:
    """Whether a preset trains the SLT (the sequential latent Transformer's predictive loss)."""
    return bool(PRESETS.get(agent, {}).get("use_slt"))


def without_slt(agent: str) -> str | None:
    """The preset with `agent`'s parts but no SLT (`scenerep` -> `mst`, `slt-no-routes` ->
    `mst-no-routes`), or None for a preset without one. An SLT preset at `slt_horizon` 0 trains
    exactly what this preset trains on the same settings (`tests/test_training.py`)."""
    flags = PRESETS.get(agent)
    if not flags or not flags.get("use_slt"):
        return None
    plain = {**flags, "use_slt": False}
    return next((name for name, f in PRESETS.items() if f == plain), None)


#: The SLT settings of the authors' trained vector-state script (`original-code.md`).
AUTHORS_SLT: dict[str, Any] = dict(slt_target="momentum", slt_horizon=10, augment=False, slt_target_augment=False)
#: Settings where an agent's defaults differ from Table II: a baseline's own paper, the
#: authors' code (`original-code.md`) or, for `scenerep`, a measurement; applied as the
#: defaults of that agent, still overridable on the CLI. A report labels a
#: run by each of these it is off (`analysis.seeds.variant_labels`).
PRESET_DEFAULTS: dict[str, dict[str, Any]] = {
    "sac-lstm": dict(augment=False),  # plain SAC: upsilon is part of the Scene-Rep method
    # cnn_channels: SACConfig's own default, named here so a smaller CNN's runs say so
    "drq": dict(augment=False, batch_size=128, tau=0.01, init_alpha=0.1, lr=1e-4, cnn_channels=(16, 64, 128, 256)),
    # The SLT as the authors' vector-state script trained it (smarts/train_sac_map.py at
    # dba3714: random_aug False, future_steps 10): targets from the critic's Polyak target
    # encoder and a momentum projector, T_G = 10, no rotation of any view.
    "scenerep-authors": AUTHORS_SLT,
    # `scenerep` (and its no-routes ablation) default to the best SLT setting measured over
    # two seeds on the left turn (the SLT issue; docs/experiments/slt.md): today the authors'
    # (65 +- 24% at the best checkpoint, against 61 +- 7 with momentum targets and rotation
    # and 56 +- 0 with online targets, T_G 3 and rotation, Table II's and Algorithm 1's
    # reading of the paper, which `--slt-target online --slt-horizon 3 --augment
    # --slt-target-augment` still trains).
    "scenerep": AUTHORS_SLT,
    "slt-no-routes": AUTHORS_SLT,
}

#: Rule-based agents -> their driver settings (`random` has none: it ignores the scene).
RULE_BASED: dict[str, DriverSettings | None] = {"random": None, **{k: s for k, (_, s) in MAP_DRIVERS.items()}}
#: Neighbours each rule-based driver observes when evaluated (None: the state's default, 5,
#: Table II). The careful driver sees 12: with the 5 nearest it misses cars approaching
#: behind the ones queued beside it, and collides with them (README, calibration).
RULE_BASED_NEIGHBOURS: dict[str, int | None] = {"random": None, "rdm": None, "careful": 12}
#: Learned agents (trained with `scenerep train`, evaluated from a run folder): the SAC
#: family (Scene-Rep, its ablations, SAC-LSTM, DrQ), PPO and the Decision Transformer.
LEARNED = (*PRESETS, "ppo", "dt")
AGENTS = (*RULE_BASED, *LEARNED)
#: Agents that observe bird's-eye raster frames: their env renders them (`raster`).
IMAGE_AGENTS = ("drq", "ppo")
#: Settings dataclass -> the agents it configures (for option help).
CONFIG_CLASSES: dict[type, str] = {SACConfig: "SAC family: scenerep*, mst*, slt-no-routes, sac-lstm, drq",
                                   PPOConfig: "ppo", DTConfig: "dt"}


def config_class(name: str) -> type:
    """The settings dataclass of a learned agent."""
    if name == "ppo":
        return PPOConfig
    if name == "dt":
        return DTConfig
    if name in PRESETS:
        return SACConfig
    raise ValueError(f"unknown learned agent {name!r}; valid: {', '.join(LEARNED)}")


def default_config(name: str, **overrides: Any):
    """The agent's config: its class defaults, the baseline's own settings
    (`PRESET_DEFAULTS`), then `overrides`."""
    return config_class(name)(**{**PRESET_DEFAULTS.get(name, {}), **overrides})


def check_agent(name: str) -> str:
    """Return `name` if it is a known agent, else raise an error listing the valid ones."""
    if name not in AGENTS:
        raise ValueError(f"unknown agent {name!r}; valid agents: {', '.join(AGENTS)}")
    return name


# ---------------------------------------------------------------------- learned agents
def build_encoder(name: str, obs_space: gym.spaces.Dict, config: SACConfig) -> torch.nn.Module:
    """The scene encoder Phi of SAC-family preset `name` for an observation space (built
    from torch's current generator: call inside `seeded_init`)."""
    flags = PRESETS[name]
    if flags["encoder"] == "cnn":
        if BEV not in obs_space.spaces:
            raise ValueError(f"agent {name!r} sees raster frames: the env needs `raster` set "
                             f"(observation key {BEV!r})")
        return ConvEncoder(int(obs_space[BEV].shape[0]), width=config.width, channels=config.cnn_channels)
    state_cfg = state_config_from_space(obs_space)
    if flags["encoder"] == "lstm":
        return RecurrentSceneEncoder(state_cfg, width=config.width, hidden=config.lstm_hidden,
                                     pos_scale=config.pos_scale, speed_scale=config.speed_scale)
    return MultiStageTransformer(
        state_cfg,
        width=config.width,
        heads=config.heads,
        use_routes=flags["use_routes"],
        use_ego_routes=flags["use_ego_routes"],
        type_embedding_dim=config.type_embedding_dim,
        pos_scale=config.pos_scale,
        speed_scale=config.speed_scale,
    )


def build_agent(name: str, obs_space: gym.spaces.Dict, config=None, device: str | torch.device = "cpu",
                seed: int = 0):
    """A fresh learned agent `name` for an environment's observation space (`config`:
    the agent's settings, `default_config(name)` if None). Its initial weights depend on
    `seed` alone."""
    if config is None:
        config = default_config(name)
    if name in PRESETS:
        config = replace(config)  # the agent keeps its own copy
        if PRESETS[name]["encoder"] == "cnn" and config.n_step > 1:
            raise ValueError(f"agent {name!r} has no n-step targets: n_step must be 1, got {config.n_step}")
        with seeded_init(seed):
            encoder = build_encoder(name, obs_space, config)
            cls = DrQAgent if PRESETS[name]["encoder"] == "cnn" else SACAgent
            return cls(encoder, config, use_slt=PRESETS[name]["use_slt"], preset=name, device=device, seed=seed)
    if name == "ppo":
        if BEV not in obs_space.spaces:
            raise ValueError("agent 'ppo' sees raster frames: build its env with `raster` set")
        with seeded_init(seed):
            encoder = ConvEncoder(obs_space[BEV].shape[0], width=config.encoder_width, channels=config.cnn_channels)
        return PPOAgent(encoder, config.encoder_width, config, device, seed,
                        obs_space=gym.spaces.Dict({BEV: obs_space[BEV]}))
    if name == "dt":
        return DTAgent(state_config_from_space(obs_space), config, device, seed)
    raise ValueError(f"unknown learned agent {name!r}; valid: {', '.join(LEARNED)}")


def build_learner(name: str, obs_space: gym.spaces.Dict, config, device: torch.device, seed: int) -> Learner:
    """Agent `name` with the learning procedure it trains by, for the `Trainer`."""
    if name == "dt":
        raise ValueError("agent 'dt' learns offline from a dataset: `scenerep train --agent dt --dataset FILE`")
    agent = build_agent(name, obs_space, config, device, seed)
    if name == "ppo":
        return OnPolicyLearner(agent, gym.spaces.Dict({BEV: obs_space[BEV]}))
    return OffPolicyLearner(agent, obs_space, device, seed)


def check_compile(cfg: TrainConfig) -> None:
    """`compile` is for the SAC family's encoders (`SACAgent.compile_encoders`): an error for
    another agent, before a run folder or simulator is made."""
    if cfg.compile and cfg.agent not in PRESETS:
        raise ValueError(f"--compile: agent {cfg.agent!r} has no encoders to compile; valid: {', '.join(PRESETS)}")


def make_trainer(cfg: TrainConfig, agent_cfg, out: Path, resume: bool = False, progress: bool = True,
                 label: str | None = None) -> Trainer:
    """The `Trainer` of one run: the run folder `out` checked and locked first (resumed
    from its last checkpoint with `resume`), then its env (raster frames for the image
    agents) and the learner of agent `cfg.agent`."""
    out = Path(out)
    check_compile(cfg)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device)
    if cfg.agent in IMAGE_AGENTS and not cfg.raster:
        cfg.raster = asdict(RasterConfig())
    if not out.exists():
        check_run_folder(out, resume)  # --resume of no folder: fail before creating it
    lock = RunLock(out)  # a second process on this folder fails here, before a simulator starts
    try:
        check_run_folder(out, resume)
        env = make_train_env(cfg)
        try:
            learner = build_learner(cfg.agent, env.observation_space, agent_cfg, device, cfg.seed)
            if cfg.compile:
                learner.agent.compile_encoders()
            return Trainer(cfg, learner, env, out, device, resume=resume, progress=progress, lock=lock, label=label)
        except BaseException:
            env.close()
            raise
    except BaseException:
        lock.release()
        raise


# ---------------------------------------------------------------------- rule-based drivers
def make_rule_based(name: str, env, seed: int = 0) -> RuleBasedDriver | RandomDriver:
    """A rule-based driver for `env` (rdm and careful read the env's lane graph and mission:
    its map; `random` draws from generators seeded by `seed` and each episode's seed)."""
    if name not in RULE_BASED:
        raise ValueError(
            f"agent {name!r} is not rule-based; rule-based agents: {', '.join(RULE_BASED)} "
            f"(learned agents are evaluated with `--run RUN`)"
        )
    if name == "random":
        return RandomDriver(seed)
    inner = env.unwrapped
    return map_driver(name, inner.backend.lane_graph, inner.backend.mission)
