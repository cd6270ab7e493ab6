"""Decision Transformer baseline (paper baseline 5): config, learner, evaluation policy and
the collector of its offline dataset.

The dataset is made as the authors made it, minus their defect: a trained agent's
STOCHASTIC policy drives episodes and only successful ones are kept (500 by default).
Their collector stored the initial state at every step; `collect_dataset` stores the
state really observed at each step (a copy of each observation, so no array is shared).

Episode seeds of the collector are `COLLECT_EPISODE_OFFSET + i` of the split: training
run seed s uses episodes s * EPISODES_PER_SEED + i (< 1e9 for every run seed below 1000),
so the collected episodes are never those a run trained on.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from scenerep.agents.sac import ACTION_DIM, NonFiniteLossError
from scenerep.models.decision_transformer import STATE_ENCODERS, DecisionTransformer
from scenerep.scene.spaces import OBS_KEYS, StateConfig, observation_space
from scenerep.training.config import DictConfig
from scenerep.training.dataset import DTBatch, Episode, EpisodeDataset

#: Episode index offset of the collector (disjoint from training's s * 1_000_000 + i).
COLLECT_EPISODE_OFFSET = 1_000_000_000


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

    def __post_init__(self) -> None:
        if self.state_encoder not in STATE_ENCODERS:
            raise ValueError(f"unknown state_encoder {self.state_encoder!r}; choose from {STATE_ENCODERS}")
        for name in ("context", "embed_dim", "layers", "heads", "batch_size", "max_timestep", "mst_heads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.embed_dim % self.heads:
            raise ValueError(f"embed_dim {self.embed_dim} must be divisible by heads {self.heads}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")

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


# ---------------------------------------------------------------------- the dataset
def record_episode(env, policy_fn: Callable[[dict[str, np.ndarray]], np.ndarray],
                   index: int) -> tuple[Episode, str]:
    """Run one episode (`env.reset(seed=index)`) and record, at every step, the observation
    really observed there (a copy), the action taken and the reward that followed."""
    obs, info = env.reset(seed=index)
    states: dict[str, list[np.ndarray]] = {k: [] for k in OBS_KEYS}
    actions, rewards = [], []
    while True:
        action = np.asarray(policy_fn(obs), dtype=np.float32).reshape(ACTION_DIM)
        for k in OBS_KEYS:
            states[k].append(np.array(obs[k], copy=True))
        next_obs, r, terminated, truncated, info = env.step(action)
        actions.append(action)
        rewards.append(float(r))
        obs = next_obs
        if terminated or truncated:
            break
    episode = Episode({k: np.stack(v) for k, v in states.items()}, np.stack(actions),
                      np.asarray(rewards, np.float32))
    return episode, info["outcome"]


def collect_dataset(
    run: Path,
    episodes_wanted: int = 500,
    *,
    out: Path | None,
    max_attempts: int | None = None,
    scenario: str | None = None,
    split: str = "train",
    device: str = "auto",
    progress: bool = True,
    policy_fn: Callable[[dict[str, np.ndarray]], np.ndarray] | None = None,
    resume: bool = False,
    save_every: int = 20,
) -> EpisodeDataset:
    """Successful episodes of a trained run's stochastic policy, saved to `out` (unless None).

    Loads `load_agent(run, 'best', device)` (its `last` checkpoint if it has no best yet)
    and drives `agent.act(obs, deterministic=False)` (or `policy_fn(obs)`, for tests) on
    the run's scenario (or `scenario`) and `split`, with the run's frame_skip, state sizes
    and backend settings, over episodes COLLECT_EPISODE_OFFSET + i, i = 0, 1, .... Stops
    when `episodes_wanted` successes are kept or after `max_attempts` episodes (None:
    20 x episodes_wanted). The meta records the source run and the success ratio.

    Long collections are resumable: every `save_every` episodes the episodes so far go to
    `<out>.partial.npz` (atomically); `resume=True` continues from there. The policy's
    random actions are seeded by the episode index, so a resumed collection keeps exactly
    the episodes an uninterrupted one would.
    """
    import torch

    from scenerep.envs.scenario_env import ScenarioEnv
    from scenerep.evaluation import git_commit
    from scenerep.training.trainer import load_agent, run_env_kwargs

    run = Path(run)
    agent, config = load_agent(run, "best", device)
    env_cfg = config["env"]
    scenario = scenario or env_cfg["scenario"]
    max_attempts = 20 * episodes_wanted if max_attempts is None else max_attempts
    fn = policy_fn if policy_fn is not None else (lambda obs: agent.act(obs, deterministic=False))
    # The run's frame skip, state sizes and raster frames (an image agent as the source
    # sees its frames), and its backend settings.
    env_kwargs = run_env_kwargs(config)
    env = ScenarioEnv(scenario=scenario, split=split, backend=env_cfg.get("backend", "highway"), **env_kwargs)
    kept: list[Episode] = []
    outcomes: dict[str, int] = {}
    attempts = 0
    wall_before = 0.0
    partial = Path(str(out) + ".partial.npz") if out is not None else None
    if partial is not None and partial.exists():
        if not resume:
            env.close()
            raise ValueError(f"{partial} holds an unfinished collection: pass --resume to continue it, "
                             f"or delete it to start again")
        done = EpisodeDataset.load(partial)
        if done.meta.get("source_run") != str(run.resolve()) or done.meta.get("scenario") != scenario:
            env.close()
            raise ValueError(f"{partial} was collected from {done.meta.get('source_run')} on "
                             f"{done.meta.get('scenario')}, not {run.resolve()} on {scenario}")
        kept = list(done.episodes())
        outcomes = dict(done.meta["outcomes"])
        attempts = int(done.meta["episodes_attempted"])
        wall_before = float(done.meta.get("wall_s", 0.0))

    def meta() -> dict:
        """The dataset's record of where its episodes came from (so far)."""
        return {
            "source_run": str(run.resolve()),
            "source_git_commit": config.get("git_commit"),
            "source_checkpoint": config.get("checkpoint"),
            "collector_git_commit": git_commit(),
            "agent": config["train"]["agent"],
            "policy": "stochastic" if policy_fn is None else "custom policy_fn",
            "stochastic": policy_fn is None,
            "scenario": scenario,
            "split": split,
            "frame_skip": env_cfg["frame_skip"],
            "state": env_cfg["state"],
            "backend_kwargs": env_kwargs["backend_kwargs"],
            "episode_index_offset": COLLECT_EPISODE_OFFSET,
            "episodes_wanted": episodes_wanted,
            "episodes_attempted": attempts,
            "episodes_kept": len(kept),
            "success_ratio": len(kept) / attempts if attempts else 0.0,
            "outcomes": outcomes,
            "wall_s": wall_before + time.perf_counter() - t0,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }

    obs_space = observation_space(env.state_cfg)  # the DT sees the vector state only
    t0 = time.perf_counter()
    bar = None
    if progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=episodes_wanted, unit="episode", desc=f"collect {scenario}", dynamic_ncols=True)
    try:
        while len(kept) < episodes_wanted and attempts < max_attempts:
            # This episode's action noise depends on its index only (exact resume).
            torch.manual_seed(COLLECT_EPISODE_OFFSET + attempts)
            if isinstance(getattr(agent, "generator", None), torch.Generator):
                agent.generator.manual_seed(COLLECT_EPISODE_OFFSET + attempts)
            episode, outcome = record_episode(env, fn, COLLECT_EPISODE_OFFSET + attempts)
            attempts += 1
            outcomes[outcome] = outcomes.get(outcome, 0) + 1
            if outcome == "success":
                kept.append(episode)
                if bar is not None:
                    bar.update(1)
            if bar is not None:
                bar.set_postfix(attempts=attempts, success=f"{len(kept) / attempts:.2f}")
            elif progress and attempts % 10 == 0:
                print(f"collect: {attempts} episodes, {len(kept)}/{episodes_wanted} kept", flush=True)
            if partial is not None and attempts % save_every == 0:
                EpisodeDataset.from_episodes(kept, meta(), obs_space).save(partial)
    finally:
        env.close()
        if bar is not None:
            bar.close()
    dataset = EpisodeDataset.from_episodes(kept, meta(), obs_space=obs_space)
    if out is not None:
        dataset.save(out)
        if partial is not None and partial.exists():
            partial.unlink()
    return dataset


__all__ = ["COLLECT_EPISODE_OFFSET", "DTAgent", "DTConfig", "DTPolicy", "collect_dataset", "record_episode"]
