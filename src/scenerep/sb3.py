"""Stable-Baselines3 with the scene encoders: `SceneEncoderExtractor` (the MST, or the LSTM
baseline's encoder, as an SB3 features extractor) and `train_sb3`, SB3's SAC trained into
a run folder of this project, so `scenerep evaluate --run` and `scenerep report` read it
like any other run. Optional: importing this module needs `stable-baselines3` (the
`[bench]` extra). Usage: docs/guide/sb3.md.

A run of `train_sb3` (`train.agent` = `SB3_AGENT`, "sb3-sac-mst"; `scenerep.runs.load_agent`
hands such runs to `load_sb3_agent`) holds config.json, progress.csv and
tensorboard/ as `scenerep train` writes them, and policy.pt with the best and last SB3
policies' `state_dict()` (weights-only, never SB3's pickled zip). It has no checkpoints/
and cannot be resumed: SB3's replay buffer and optimisers are not saved.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.sac.policies import MultiInputPolicy as SACMultiInputPolicy
from torch import Tensor

import scenerep
from scenerep.config import FRACTION, ONE_OR_MORE, POSITIVE, ZERO_OR_MORE, DictConfig, Range
from scenerep.envs.action import action_space
from scenerep.envs.scenario_env import ScenarioEnv, env_observation_space
from scenerep.files import git_commit
from scenerep.models.mst import MultiStageTransformer
from scenerep.models.recurrent import RecurrentSceneEncoder
from scenerep.scene.outcome import outcome_rates
from scenerep.scene.raster import RasterConfig
from scenerep.scene.spaces import (
    CANDIDATE_ROUTES,
    MOTION_HISTORY,
    MOTION_MASK,
    ROUTE_MASK,
    StateConfig,
    state_config_from_space,
)
from scenerep.training.config import SB3_AGENT, TrainConfig, resolve_device
from scenerep.training.run_folder import (
    POLICY_FILE,
    ProgressLog,
    RunLock,
    checkpoint_record,
    read_policy_file,
    write_config,
    write_policy_file,
)
from scenerep.training.trainer import EPISODES_PER_SEED, RATE_FIELDS, WINDOW, new_best_success

#: Scene encoders the extractor wraps: the MST (Section III-B) or the SAC baseline's LSTM.
ENCODERS = ("mst", "lstm")
#: SB3's logger keys of SAC's losses -> the progress.csv columns our SAC writes them under.
SB3_LOSS_KEYS = {"loss_critic": "train/critic_loss", "loss_actor": "train/actor_loss",
                 "loss_alpha": "train/ent_coef_loss", "alpha": "train/ent_coef"}
PROGRESS_FIELDS = (*RATE_FIELDS, *SB3_LOSS_KEYS, "steps_per_s", "wall_s")


class SceneEncoderExtractor(BaseFeaturesExtractor):
    """The scene state (the scenario envs' observation Dict) -> latent [B, width], for any
    SB3 algorithm with `MultiInputPolicy` (SAC, TD3, PPO, ...):

        policy_kwargs=dict(features_extractor_class=SceneEncoderExtractor,
                           features_extractor_kwargs=dict(width=64, heads=2))

    SB3 hands over its preprocessed observations, where the MultiBinary masks have become
    floats; they are turned back into bool masks here (the encoders mask padding in every
    attention and pooling, so a mask must be exact). Other keys (`bev`) are ignored.
    `encoder="lstm"` uses the SAC baseline's `RecurrentSceneEncoder` (its `lstm_hidden`)."""

    def __init__(self, observation_space: gym.spaces.Dict, encoder: str = "mst", width: int = 64, heads: int = 2,
                 use_routes: bool = True, use_ego_routes: bool = True, type_embedding_dim: int = 16,
                 pos_scale: float = 20.0, speed_scale: float = 10.0, lstm_hidden: int = 256) -> None:
        super().__init__(observation_space, features_dim=width)
        state_cfg = state_config_from_space(observation_space)
        self.encoder: torch.nn.Module
        if encoder == "mst":
            self.encoder = MultiStageTransformer(
                state_cfg, width=width, heads=heads, use_routes=use_routes, use_ego_routes=use_ego_routes,
                type_embedding_dim=type_embedding_dim, pos_scale=pos_scale, speed_scale=speed_scale)
        elif encoder == "lstm":
            self.encoder = RecurrentSceneEncoder(state_cfg, width=width, hidden=lstm_hidden, pos_scale=pos_scale,
                                                 speed_scale=speed_scale)
        else:
            raise ValueError(f"unknown encoder {encoder!r}; valid: {', '.join(ENCODERS)}")

    def forward(self, observations: Mapping[str, Tensor]) -> Tensor:
        # Contiguous: the encoders reshape with `view`, and a batch SB3 gathers by fancy
        # indexing (or an observation the caller permuted) may come with other strides.
        return self.encoder({
            MOTION_HISTORY: observations[MOTION_HISTORY].float().contiguous(),
            MOTION_MASK: (observations[MOTION_MASK] > 0.5).contiguous(),
            CANDIDATE_ROUTES: observations[CANDIDATE_ROUTES].float().contiguous(),
            ROUTE_MASK: (observations[ROUTE_MASK] > 0.5).contiguous(),
        })


@dataclass
class SB3Config(DictConfig):
    """The settings of SB3's SAC with the MST (`agent` section of a `train_sb3` run).
    Defaults are our SAC's (`SACConfig`, Table II), so the two compare on equal terms.
    SB3's SAC differs by design: actor and critics have their own MST each (SB3's
    default, `share_features_extractor=False`), and it clips no gradient."""

    width: int = 64
    """MST token / latent width."""
    heads: int = 2
    """Attention heads in every MST level."""
    use_routes: bool = True
    """Candidate routes enter the MST (False: the paper's "N" ablation)."""
    use_ego_routes: bool = True
    """The MST's output level over the ego's routes (False: the paper's "Ego" ablation)."""
    type_embedding_dim: int = 16
    """Width of the MST's ego/neighbour type embedding."""
    pos_scale: float = 20.0
    """Positions (m) are divided by this inside the MST."""
    speed_scale: float = 10.0
    """Velocities (m/s) are divided by this inside the MST."""
    net_arch: tuple[int, ...] = (128, 32)
    """Hidden sizes of the actor and of each Q head on the latent (ours: 128, 32)."""
    lr: float = 1e-4
    """Adam learning rate of actor, critics and entropy coefficient."""
    gamma: float = 0.99
    """Discount rate."""
    tau: float = 0.005
    """Polyak averaging weight of the target critics."""
    init_alpha: float = 1.0
    """Initial entropy coefficient (auto-tuned towards entropy -|A|)."""
    batch_size: int = 32
    """Minibatch size of every update."""
    buffer_size: int = 20_000
    """Replay capacity, in transitions."""
    warmup_steps: int = 5_000
    """Uniformly random actions before learning starts (SB3's `learning_starts`)."""

    LIMITS: ClassVar[dict[str, Range]] = {
        **dict.fromkeys(("width", "heads", "type_embedding_dim", "net_arch", "batch_size", "buffer_size"),
                        ONE_OR_MORE),
        **dict.fromkeys(("pos_scale", "speed_scale", "lr", "init_alpha"), POSITIVE),
        "warmup_steps": ZERO_OR_MORE, "gamma": FRACTION, "tau": Range(0, 1, low_open=True),
    }

    def __post_init__(self) -> None:
        self.net_arch = tuple(self.net_arch)
        self.check_fields()
        if self.width % self.heads != 0:
            raise ValueError(f"width {self.width} must be divisible by heads {self.heads}")

    def policy_kwargs(self) -> dict[str, Any]:
        """SB3's `policy_kwargs`: the MST extractor and the heads' sizes (training and
        loading build the policy from this one place, so the state dicts match)."""
        return dict(features_extractor_class=SceneEncoderExtractor,
                    features_extractor_kwargs=dict(width=self.width, heads=self.heads, use_routes=self.use_routes,
                                                   use_ego_routes=self.use_ego_routes,
                                                   type_embedding_dim=self.type_embedding_dim,
                                                   pos_scale=self.pos_scale, speed_scale=self.speed_scale),
                    net_arch=list(self.net_arch))


class TrainEpisodes(gym.Wrapper):
    """Episode i of a run starts train-split episode `seed * EPISODES_PER_SEED + i`, as in
    `scenerep train`, so SB3 drives the same traffic as our agents (SB3 resets without a
    seed after the first episode; the seed it passes is ignored)."""

    def __init__(self, env: gym.Env, seed: int) -> None:
        super().__init__(env)
        self.first = seed * EPISODES_PER_SEED
        self.episodes = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        self.episodes += 1
        return self.env.reset(seed=self.first + self.episodes - 1, options=options)


class RunFolderCallback(BaseCallback):
    """Writes a run folder while SB3 learns: a progress.csv row (and TensorBoard scalars)
    every `log_every` steps with the outcome rates over the last 20 episodes and SB3's
    latest losses, each episode's return, the best policy (as `Trainer._maybe_save_best`:
    highest training success over 20 episodes the policy drove, ties to the later one)
    and the last one every `checkpoint_every` episodes and at the end."""

    def __init__(self, out: Path, cfg: TrainConfig, settings: SB3Config, config: dict[str, Any],
                 progress: bool = False) -> None:
        super().__init__()
        self.out, self.cfg, self.settings, self.config, self.progress = out, cfg, settings, config, progress
        self.outcomes: list[str] = []
        self.episodes = 0
        self.policy_episodes = 0
        self.best_success = -1.0
        self.episode_start = 0
        self.losses: dict[str, float] = {}
        self.log: ProgressLog | None = None

    def _on_training_start(self) -> None:
        self.log = ProgressLog(self.out, PROGRESS_FIELDS)
        self.t_start = self.t_last = time.perf_counter()
        self.step_last = 0

    def counters(self) -> dict[str, Any]:
        return {"step": self.num_timesteps, "episodes": self.episodes, "best_success": self.best_success}

    def write_policy(self, which: str) -> None:
        """Put the current SB3 policy into policy.pt as `which` (best, last)."""
        write_policy_file(self.out, which, self.model.policy.state_dict(), self.config, self.counters())

    def _on_step(self) -> bool:
        assert self.log is not None
        values = self.model.logger.name_to_value  # cleared by SB3's dumps: keep the latest
        self.losses.update({k: float(values[key]) for k, key in SB3_LOSS_KEYS.items() if key in values})
        step = self.num_timesteps
        if step % self.cfg.log_every == 0:
            now = time.perf_counter()
            sps = (step - self.step_last) / max(now - self.t_last, 1e-9)
            self.t_last, self.step_last = now, step
            rates = outcome_rates(self.outcomes[-WINDOW:])
            alpha = self.losses.get("alpha", float(torch.exp(self.model.log_ent_coef.detach()).item()))
            self.log.log(step, {"step": step, "episodes": self.episodes, **rates,
                                **{k: self.losses.get(k, math.nan) for k in SB3_LOSS_KEYS}, "alpha": alpha,
                                "steps_per_s": sps, "wall_s": now - self.t_start})
            if self.progress:
                print(f"step {step}/{self.cfg.steps} episodes {self.episodes} sps {sps:.1f} "
                      f"succ {rates['success_rate']:.2f} alpha {alpha:.3f}", flush=True)
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if done:
                self._episode_end(info, step)
        return True

    def _episode_end(self, info: Mapping[str, Any], step: int) -> None:
        assert self.log is not None
        self.outcomes.append(str(info["outcome"]))
        self.episodes += 1
        if self.episode_start >= self.settings.warmup_steps:  # the policy drove it (not warm-up)
            self.policy_episodes += 1
        self.episode_start = step
        if "episode" in info:  # SB3's Monitor
            self.log.scalar("episode/return", float(info["episode"]["r"]), step)
        rate = new_best_success(self.outcomes, self.policy_episodes, self.best_success)
        if rate is not None:
            self.best_success = rate
            self.write_policy("best")
        if self.episodes % self.cfg.checkpoint_every == 0:
            self.write_policy("last")

    def _on_training_end(self) -> None:
        self.write_policy("last")


def build_sac(env: gym.Env, settings: SB3Config, seed: int, device: str | torch.device = "cpu") -> SAC:
    """SB3's SAC with the MST extractor, one update per step after the warm-up."""
    return SAC("MultiInputPolicy", env, learning_rate=settings.lr, buffer_size=settings.buffer_size,
               learning_starts=settings.warmup_steps, batch_size=settings.batch_size, tau=settings.tau,
               gamma=settings.gamma, train_freq=1, gradient_steps=1, ent_coef=f"auto_{settings.init_alpha}",
               policy_kwargs=settings.policy_kwargs(), seed=seed, device=device, verbose=0)


def train_sb3(out: Path, *, scenario: str = "left_turn", steps: int = 100_000, seed: int = 0, frame_skip: int = 1,
              settings: SB3Config | None = None, backend: str = "highway", device: str = "auto", threads: int = 1,
              log_every: int = 200, checkpoint_every: int = 10, state: dict | None = None,
              backend_kwargs: dict | None = None, progress: bool = False) -> SAC:
    """Train SB3's SAC with the MST on `scenario` into run folder `out` (a fresh folder:
    an SB3 run is not resumable) and return the trained model. The folder is locked
    while it trains; its policy.pt is what `scenerep evaluate --run out` loads."""
    out = Path(out)
    settings = settings or SB3Config()
    cfg = TrainConfig(agent=SB3_AGENT, scenario=scenario, backend=backend, steps=steps, seed=seed,
                      frame_skip=frame_skip, device=device, threads=threads, overlap=False, log_every=log_every,
                      checkpoint_every=checkpoint_every, state=dict(state or asdict(StateConfig())),
                      backend_kwargs=dict(backend_kwargs or {}))
    dev = resolve_device(cfg.device)
    with RunLock(out):  # a second process training in `out` fails here
        if any((out / name).exists() for name in (POLICY_FILE, "progress.csv", "checkpoints")):
            raise ValueError(f"{out} already holds a run; choose another --out (SB3 runs cannot be resumed)")
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        inner = ScenarioEnv(scenario=cfg.scenario, split="train", backend=cfg.backend, frame_skip=cfg.frame_skip,
                            state=cfg.state, backend_kwargs=cfg.backend_kwargs)
        config = {"train": asdict(cfg), "agent": settings.to_dict(), "env": inner.config(), "device": str(dev),
                  "scenerep_version": scenerep.__version__, "git_commit": git_commit(),
                  "torch_version": torch.__version__, "sb3_version": stable_baselines3.__version__}
        write_config(out, config)
        env = TrainEpisodes(inner, cfg.seed)
        callback = RunFolderCallback(out, cfg, settings, config, progress)
        try:
            model = build_sac(env, settings, cfg.seed, dev)
            model.set_logger(Logger(folder=None, output_formats=[]))  # losses read by the callback; no files
            model.learn(total_timesteps=cfg.steps, callback=callback)
        except KeyboardInterrupt:
            if callback.log is not None:  # keep the policy trained so far, as `scenerep train` does
                callback.write_policy("last")
            raise
        finally:
            if callback.log is not None:
                callback.log.close()
            env.close()
    return model


# ---------------------------------------------------------------------- reading a run
class SB3RunAgent:
    """The SB3 SAC policy of a `train_sb3` run, with the run's `config`: `act(obs)` gives
    its action for one observation (the mean action when deterministic)."""

    def __init__(self, policy: SACMultiInputPolicy, config: dict[str, Any]) -> None:
        self.policy = policy
        self.config = config

    def act(self, obs: Mapping[str, np.ndarray], deterministic: bool = True) -> np.ndarray:
        action, _ = self.policy.predict(dict(obs), deterministic=deterministic)
        return np.asarray(action, dtype=np.float32)


def build_sac_policy(obs_space: gym.spaces.Dict, settings: SB3Config) -> SACMultiInputPolicy:
    """The policy `build_sac` trains (actor, critics, target critics), built without an
    env or replay buffer, to load a saved `state_dict()` into."""
    return SACMultiInputPolicy(obs_space, action_space(), lambda _: settings.lr, **settings.policy_kwargs())


def load_sb3_agent(run: Path, config: dict[str, Any], which: str = "best", device: str = "auto") -> SB3RunAgent:
    """The `which` (best, else last) policy of a `train_sb3` run from its policy.pt, for
    `scenerep.runs.load_agent`; `config` is the run's checked config.json, to which the
    checkpoint used is added (`config["checkpoint"]`, as for every run)."""
    run = Path(run)
    settings = SB3Config.from_dict(config.get("agent") or {}, str(run / "config.json"), "agent")
    env = config["env"]
    raster = env.get("raster")
    obs_space = env_observation_space(StateConfig(**env["state"]), RasterConfig(**raster) if raster else None)
    if not (run / POLICY_FILE).exists():
        raise ValueError(f"{run}: no {POLICY_FILE} (an SB3 run keeps its policies there)")
    dev = resolve_device(device)
    used, state, counters = read_policy_file(run, which, dev)
    policy = build_sac_policy(obs_space, settings).to(dev)
    policy.load_state_dict(state)
    policy.set_training_mode(False)
    config["checkpoint"] = checkpoint_record(used, counters)
    return SB3RunAgent(policy, config)
