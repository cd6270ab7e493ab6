"""How an agent learns from the interaction the `Trainer` drives: one small interface,
two implementations, so every agent shares one loop, logging and checkpointing. A learner
wraps a built agent (`scenerep.registry.build_learner` picks which by name).

- `OffPolicyLearner` (SAC family: scenerep, mst*, slt-no-routes, sac-lstm, drq): random
  warm-up actions (or the RDM driver's, `SACConfig.warmup_policy`), a replay buffer, one
  update per agent step after warm-up (Algorithm 1).
  The update may run while the simulator steps (`update_due` before the step).
- `OnPolicyLearner` (ppo): stochastic actions from the start, a rollout of
  `rollout_steps` transitions, then `epochs` of PPO updates on it; the rollout is saved
  with the checkpoint so a resumed run continues it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch

from scenerep.data.replay import ReplayBuffer
from scenerep.envs.action import ACTION_DIM


class Learner(Protocol):
    """What the `Trainer` needs from an agent's learning procedure."""

    agent: Any
    loss_keys: tuple[str, ...]
    """Columns of progress.csv after the outcome rates, in this order."""
    policy_start_step: int
    """First agent step whose action comes from the learned policy (before it: random
    warm-up actions). Only episodes begun from here on can select the `best` checkpoint."""

    def act(self, obs: dict[str, np.ndarray], step: int) -> np.ndarray:
        """The training action at agent step `step`."""

    def warmup_driver(self, episode: int) -> str | None:
        """The rule-based driver (a `scenerep.registry.RULE_BASED` name) that drives
        episode `episode`'s steps before `policy_start_step` in place of `act`, or None."""

    def update_due(self, step: int) -> bool:
        """Whether `update` runs at this step (before the transition is stored)."""

    def update(self, step: int) -> dict[str, float]:
        """One learning step; returns named losses and statistics."""

    def store(self, obs, action, reward: float, next_obs, terminated: bool, truncated: bool) -> dict[str, float] | None:
        """Record the transition; returns losses if storing triggered an update."""

    def state_dict(self) -> dict[str, Any]:
        """Agent and learner state (weights_only-loadable)."""

    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    def save_data(self, directory: Path) -> None:
        """Write the collected data (replay buffer or rollout) next to a checkpoint."""

    def load_data(self, directory: Path) -> None: ...


SAC_LOSS_KEYS = ("loss_critic", "loss_actor", "loss_alpha", "loss_slt", "alpha", "entropy", "q_mean", "latent_std", "slt_z_std")


class OffPolicyLearner:
    """Warm-up, replay buffer D with future windows, one update per step (Algorithm 1)."""

    loss_keys = SAC_LOSS_KEYS

    def __init__(self, agent, obs_space: gym.spaces.Dict, device: torch.device, seed: int) -> None:
        cfg = agent.config
        self.agent = agent
        self.cfg = cfg
        self.buffer = ReplayBuffer(obs_space, cfg.buffer_size, future_horizon=cfg.slt_horizon if agent.use_slt else 0,
                                   device=device, seed=seed + 2)
        self.rng = np.random.default_rng(seed + 3)  # warm-up actions

    @property
    def policy_start_step(self) -> int:
        return self.cfg.warmup_steps

    def act(self, obs, step: int) -> np.ndarray:
        if step < self.policy_start_step:
            return self.rng.uniform(-1.0, 1.0, ACTION_DIM).astype(np.float32)
        return self.agent.act(obs, deterministic=False)

    def warmup_driver(self, episode: int) -> str | None:
        policy = self.cfg.warmup_policy
        if policy == "rdm" or (policy == "mixed" and episode % 2 == 0):
            return "rdm"
        return None

    def update_due(self, step: int) -> bool:
        """Algorithm 1: from the end of the warm-up, every step (with `update_every` K,
        every K-th step counted from the warm-up's end)."""
        cfg = self.cfg
        return (step >= cfg.warmup_steps and len(self.buffer) >= cfg.batch_size
                and (step - cfg.warmup_steps) % cfg.update_every == 0)

    def update(self, step: int) -> dict[str, float]:
        """One round of updates: one on `batch_size` samples, or with `update_every` K > 1
        one on K x `batch_size` (mode `batch`) or K in a row (mode `gradient_steps`; the
        last one's losses are returned)."""
        cfg = self.cfg
        K = cfg.update_every
        batch_size, rounds = cfg.batch_size, 1
        if K > 1:
            batch_size, rounds = (K * cfg.batch_size, 1) if cfg.update_every_mode == "batch" else (cfg.batch_size, K)
        for _ in range(rounds):
            if cfg.n_step > 1:
                losses = self.agent.update(self.buffer.sample(batch_size, n_step=cfg.n_step, gamma=cfg.gamma,
                                                              bootstrap=cfg.n_step_bootstrap))
            else:
                losses = self.agent.update(self.buffer.sample(batch_size))
        return losses

    def store(self, obs, action, reward, next_obs, terminated, truncated) -> None:
        self.buffer.add(obs, action, reward, next_obs, terminated, truncated)
        return None

    def state_dict(self) -> dict[str, Any]:
        return {"agent": self.agent.state_dict(), "rng": {"bit_generator": json.dumps(self.rng.bit_generator.state)}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.agent.load_state_dict(state["agent"])
        self.rng.bit_generator.state = json.loads(state["rng"]["bit_generator"])

    def save_data(self, directory: Path) -> None:
        self.buffer.save(directory / "replay")

    def load_data(self, directory: Path) -> None:
        self.buffer = ReplayBuffer.load(directory / "replay", device=self.buffer.device)


PPO_LOSS_KEYS = ("loss_policy", "loss_value", "entropy", "approx_kl", "clip_fraction", "explained_variance")


class OnPolicyLearner:
    """PPO: stochastic actions from step 0; every `rollout_steps` transitions, GAE and
    `epochs` of clipped-surrogate updates, then the rollout starts afresh. A rollout runs
    across episode ends (GAE never bootstraps across them)."""

    loss_keys = PPO_LOSS_KEYS
    policy_start_step = 0

    def __init__(self, agent, obs_space: gym.spaces.Dict) -> None:
        self.agent = agent
        self.rollout = agent.new_rollout(obs_space)
        self._pending: tuple[np.ndarray, float, float] | None = None

    def act(self, obs, step: int) -> np.ndarray:
        action, u, logp, value = self.agent.act_with_info(obs)
        self._pending = (u, logp, value)
        return action

    def warmup_driver(self, episode: int) -> str | None:
        return None  # no warm-up: PPO's actions are its policy's from step 0

    def update_due(self, step: int) -> bool:
        return False  # PPO updates once per rollout, from `store`

    def update(self, step: int) -> dict[str, float]:
        raise RuntimeError("PPO updates only when its rollout is full")

    def store(self, obs, action, reward, next_obs, terminated, truncated) -> dict[str, float] | None:
        if self._pending is None:
            raise RuntimeError("store() without a preceding act()")
        u, logp, value = self._pending
        self._pending = None
        next_value = self.agent.value(next_obs) if truncated and not terminated else None
        self.rollout.add(obs, u, action, logp, value, reward, terminated, truncated, next_value)
        if not self.rollout.full:
            return None
        last_value = 0.0 if (terminated or truncated) else self.agent.value(next_obs)
        self.rollout.finish(last_value)
        losses = self.agent.update(self.rollout)
        self.rollout.reset()
        return losses

    def state_dict(self) -> dict[str, Any]:
        return {"agent": self.agent.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.agent.load_state_dict(state["agent"])

    def save_data(self, directory: Path) -> None:
        """The unfinished rollout, so a resumed run continues it (also mid-episode: the
        trainer saves only between a step's `store` and the next `act`)."""
        if self._pending is not None:
            raise RuntimeError("checkpoint between act() and store(): the pending step would be lost")
        self.rollout.save(directory)

    def load_data(self, directory: Path) -> None:
        self.rollout.load(directory)
