"""Decision Transformer baseline (paper baseline 5): config, learner and evaluation policy.

It learns offline (`scenerep.training.offline`) from successful episodes of a trained
agent, collected by `scenerep.collect`.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from scenerep.agents.common import NonFiniteLossError
from scenerep.config import ONE_OR_MORE, POSITIVE, ZERO_OR_MORE, DictConfig, Range
from scenerep.data.episodes import DTBatch
from scenerep.envs.action import ACTION_DIM
from scenerep.models.decision_transformer import STATE_ENCODERS, DecisionTransformer
from scenerep.scene.spaces import OBS_KEYS, StateConfig


@dataclass
class DTConfig(DictConfig):
    """Decision Transformer settings (the authors' baseline values as defaults)."""

    context: int = 20
    """K: steps per window (3K tokens)."""
    embed_dim: int = 128
    """Token embedding width."""
    layers: int = 3
    """Transformer layers."""
    heads: int = 1
    """Attention heads of the transformer."""
    dropout: float = 0.1
    """Dropout in the embeddings and transformer layers."""
    lr: float = 1e-4
    """AdamW learning rate after warm-up."""
    weight_decay: float = 1e-4
    """AdamW weight decay (on every parameter)."""
    warmup_steps: int = 10_000
    """Updates of linear learning-rate warm-up from lr / warmup_steps to lr."""
    batch_size: int = 64
    """Windows per update."""
    target_return: float = 1.0
    """Return-to-go the policy is conditioned on at the first step (1 = success)."""
    state_encoder: str = "flat"
    """State embedding: flat (masked flattened features, 2-layer MLP; as the paper ran
    the baseline) or mst (our MultiStageTransformer, trained end to end)."""
    max_timestep: int = 1024
    """Size of the learned timestep embedding; larger timesteps are clamped."""
    grad_clip: float = 0.25
    """Gradient-norm clip."""
    flat_hidden: int = 256
    """Hidden width of the flat state encoder's MLP."""
    mst_heads: int = 2
    """Attention heads of the MST state encoder."""

    LIMITS: ClassVar[dict[str, Range]] = {
        **dict.fromkeys(("context", "embed_dim", "layers", "heads", "batch_size", "max_timestep", "flat_hidden",
                         "mst_heads"), ONE_OR_MORE),
        **dict.fromkeys(("lr", "grad_clip"), POSITIVE),
        **dict.fromkeys(("weight_decay", "warmup_steps"), ZERO_OR_MORE),
        "dropout": Range(0, 1, high_open=True),
        "target_return": Range(),
    }
    """Valid range of each number field (checked on construction, and by the CLI's options)."""
    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {"state_encoder": STATE_ENCODERS}

    def __post_init__(self) -> None:
        self.check_fields()
        if self.embed_dim % self.heads:
            raise ValueError(f"embed_dim {self.embed_dim} must be divisible by heads {self.heads}")


class DTAgent:
    """The Decision Transformer with its AdamW optimiser and warm-up schedule."""

    def __init__(self, state_cfg: StateConfig, config: DTConfig | None = None,
                 device: str | torch.device = "cpu", seed: int = 0) -> None:
        self.state_cfg = state_cfg
        self.config = cfg = config or DTConfig()
        self.device = torch.device(device)
        self.num_updates = 0
        with torch.random.fork_rng(devices=[]):  # seeded init without touching global RNG
            torch.manual_seed(seed)
            self.model = DecisionTransformer(
                state_cfg, action_dim=ACTION_DIM, embed_dim=cfg.embed_dim, layers=cfg.layers, heads=cfg.heads,
                dropout=cfg.dropout, max_timestep=cfg.max_timestep, state_encoder=cfg.state_encoder,
                flat_hidden=cfg.flat_hidden, mst_heads=cfg.mst_heads,
            ).to(self.device)
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        warmup = cfg.warmup_steps
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda step: min(1.0, (step + 1) / warmup) if warmup > 0 else 1.0
        )

    # ------------------------------------------------------------------ learning
    def loss(self, batch: DTBatch) -> Tensor:
        """Mean squared error of the predicted a_t over the real (unpadded) steps."""
        pred_BKA = self.model(batch.states, batch.actions, batch.rtg, batch.timesteps, batch.mask)
        mask_BK1 = batch.mask[..., None].to(pred_BKA.dtype)
        sq_err = ((pred_BKA - batch.actions) ** 2) * mask_BK1
        return sq_err.sum() / (mask_BK1.sum() * ACTION_DIM).clamp(min=1)

    def update(self, batch: DTBatch) -> dict[str, float]:
        """One AdamW step; returns loss_action, grad_norm (pre-clip) and lr."""
        self.model.train()
        batch = batch.to(self.device)
        loss = self.loss(batch)
        value = float(loss.detach())
        if not math.isfinite(value):
            raise NonFiniteLossError("loss_action", value)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
        lr = self.optimizer.param_groups[0]["lr"]
        self.optimizer.step()
        self.scheduler.step()
        self.num_updates += 1
        return {"loss_action": value, "grad_norm": float(grad_norm), "lr": lr}

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def act(self, states_window: Mapping[str, np.ndarray], actions_window: np.ndarray,
            rtg_window: np.ndarray, timesteps_window: np.ndarray) -> np.ndarray:
        """a_t for the last step of a window of T steps (the last `context` are used):
        states [T, ...], actions [T, 2] (the last, not yet taken, is ignored by causality),
        rtg [T] or [T, 1], timesteps [T]. Returns float32 [2] in [-1, 1]."""
        K = self.config.context
        T = min(len(timesteps_window), K)
        if T < 1:
            raise ValueError("act needs a window of at least one step")

        def pad(x: np.ndarray, dtype: torch.dtype) -> Tensor:
            x = torch.as_tensor(np.asarray(x)[-T:], device=self.device).to(dtype)
            out = torch.zeros((K, *x.shape[1:]), dtype=dtype, device=self.device)
            out[K - T:] = x
            return out[None]

        states = {k: pad(states_window[k], torch.float32 if k in ("motion_history", "candidate_routes")
                         else torch.int8) for k in OBS_KEYS}
        rtg = np.asarray(rtg_window, dtype=np.float32).reshape(-1, 1)
        mask = torch.zeros(1, K, dtype=torch.bool, device=self.device)
        mask[0, K - T:] = True
        was_training = self.model.training
        self.model.eval()
        try:
            pred = self.model(states, pad(actions_window, torch.float32), pad(rtg, torch.float32),
                              pad(timesteps_window, torch.int64), mask)
        finally:
            self.model.train(was_training)
        return pred[0, -1].float().cpu().numpy().astype(np.float32)

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        """Model, optimiser, schedule, config and state sizes (weights_only-loadable)."""
        return {
            "kind": "decision-transformer",
            "config": self.config.to_dict(),
            "state_cfg": dataclasses.asdict(self.state_cfg),
            "num_updates": self.num_updates,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("kind") != "decision-transformer":
            raise ValueError(f"state is not a Decision Transformer's (kind {state.get('kind')!r})")
        if DTConfig.from_dict(state["config"]) != self.config:
            raise ValueError("state was saved with another DTConfig; build the agent with `from_state`")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.num_updates = int(state["num_updates"])

    def policy_state_dict(self) -> dict[str, Any]:
        """What acting needs (the model, its config and state sizes): a run's compact
        policy file, without optimiser or schedule."""
        return {"kind": "decision-transformer", "config": self.config.to_dict(),
                "state_cfg": dataclasses.asdict(self.state_cfg), "model": self.model.state_dict()}

    def load_policy_state_dict(self, state: Mapping[str, Any]) -> None:
        """Load `policy_state_dict()` (the optimiser keeps its fresh state)."""
        if state.get("kind") != "decision-transformer":
            raise ValueError(f"policy is not a Decision Transformer's (kind {state.get('kind')!r})")
        self.model.load_state_dict(state["model"])

    @classmethod
    def from_state(cls, state: Mapping[str, Any], device: str | torch.device = "cpu") -> DTAgent:
        """An agent rebuilt from `state_dict()` alone (its config and state sizes)."""
        agent = cls(StateConfig(**state["state_cfg"]), DTConfig.from_dict(state["config"]), device)
        agent.load_state_dict(state)
        return agent


class DTPolicy:
    """A `DTAgent` as an evaluation policy (`reset()`, `act(obs, info)`).

    Keeps the last `context` states, actions, returns-to-go and timesteps (counted from 0
    at `reset`). The return-to-go starts at `target_return` and drops by each reward
    received: the reward of the previous step is read from `info.get('reward', 0.0)`;
    `ScenarioEnv` puts none there, which is exact for these tasks because their rewards
    are sparse and terminal (Eq. 15: +1 / -1 only at the episode's end, after which no
    action is asked for), so the return-to-go stays `target_return` for the whole episode.
    """

    def __init__(self, agent: DTAgent, target_return: float | None = None) -> None:
        self.agent = agent
        self.target_return = agent.config.target_return if target_return is None else float(target_return)
        self.reset()

    def reset(self) -> None:
        K = self.agent.config.context
        self.states: deque[dict[str, np.ndarray]] = deque(maxlen=K)
        self.actions: deque[np.ndarray] = deque(maxlen=K)
        self.rtgs: deque[float] = deque(maxlen=K)
        self.timesteps: deque[int] = deque(maxlen=K)
        self.t = 0
        self.rtg = self.target_return

    def act(self, obs: Mapping[str, np.ndarray], info: Mapping[str, Any] | None = None) -> np.ndarray:
        if self.t > 0:
            self.rtg -= float((info or {}).get("reward", 0.0))
        self.states.append({k: np.array(obs[k]) for k in OBS_KEYS})
        self.actions.append(np.zeros(ACTION_DIM, np.float32))  # placeholder: a_t is not known yet
        self.rtgs.append(self.rtg)
        self.timesteps.append(self.t)
        states = {k: np.stack([s[k] for s in self.states]) for k in OBS_KEYS}
        action = self.agent.act(states, np.stack(self.actions), np.array(self.rtgs, np.float32),
                                np.array(self.timesteps, np.int64))
        self.actions[-1] = action
        self.t += 1
        return action


__all__ = ["DTAgent", "DTConfig", "DTPolicy"]
