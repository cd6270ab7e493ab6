"""Offline episode dataset for the Decision Transformer baseline (paper baseline 5).

An `EpisodeDataset` holds whole episodes back to back: per-step arrays (one row per agent
decision, the state s_t that was really observed at that step, the action a_t taken in it
and the reward r_t that followed) and `episode_starts`, the row where each episode begins.

On disk it is ONE `.npz` (written atomically, read with `allow_pickle=False`):

    format        ["scenerep-episode-dataset"]     version  [1]
    obs/<key>     [N, ...] for every key of `OBS_KEYS` (float32 features, int8 masks)
    actions       [N, 2] float32                   rewards  [N] float32
    episode_starts [E] int64 (0, then strictly increasing, < N)
    meta          [<JSON string>]  (source run, commit, agent, scenario, split, counts, ...)
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from scenerep.envs.action import ACTION_DIM
from scenerep.files import atomic_write
from scenerep.scene.spaces import (
    CANDIDATE_ROUTES,
    MOTION_HISTORY,
    MOTION_MASK,
    OBS_KEYS,
    ROUTE_MASK,
)

FORMAT = "scenerep-episode-dataset"
FORMAT_VERSION = 1
_DTYPES = {MOTION_HISTORY: np.float32, MOTION_MASK: np.int8,
           CANDIDATE_ROUTES: np.float32, ROUTE_MASK: np.int8}
#: Trailing rank of each observation array (without the step axis).
_RANKS = {MOTION_HISTORY: 3, MOTION_MASK: 2, CANDIDATE_ROUTES: 4, ROUTE_MASK: 3}


class Episode(NamedTuple):
    """One episode: obs[k] [T, ...], actions [T, 2], rewards [T]."""

    obs: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray


class DTBatch(NamedTuple):
    """Windows of K consecutive steps of one episode each, left-padded at the episode start."""

    states: dict[str, Tensor]
    """obs[k] [B, K, ...] (zeros, masks included, at padded positions)."""
    actions: Tensor
    """[B, K, 2] float32."""
    rtg: Tensor
    """[B, K, 1] float32 return-to-go at each step."""
    timesteps: Tensor
    """[B, K] int64 step index within the episode."""
    mask: Tensor
    """[B, K] bool, False at left padding."""

    def to(self, device: str | torch.device) -> DTBatch:
        return DTBatch({k: v.to(device) for k, v in self.states.items()}, self.actions.to(device),
                       self.rtg.to(device), self.timesteps.to(device), self.mask.to(device))


def _check_obs_shapes(obs: Mapping[str, np.ndarray], n: int) -> None:
    missing = [k for k in OBS_KEYS if k not in obs]
    if missing:
        raise ValueError(f"observation arrays missing: {missing}")
    for k in OBS_KEYS:
        a = obs[k]
        if a.ndim != 1 + _RANKS[k] or a.shape[0] != n:
            raise ValueError(f"obs[{k!r}] has shape {a.shape}, expected [{n}, ...] of rank {1 + _RANKS[k]}")
    n1, t_h = obs[MOTION_HISTORY].shape[1:3]
    n_k, t_k = obs[CANDIDATE_ROUTES].shape[2:4]
    expected = {
        MOTION_HISTORY: (n1, t_h, 5),
        MOTION_MASK: (n1, t_h),
        CANDIDATE_ROUTES: (n1, n_k, t_k, 3),
        ROUTE_MASK: (n1, n_k, t_k),
    }
    for k, shape in expected.items():
        if obs[k].shape[1:] != shape:
            raise ValueError(f"obs[{k!r}] has per-step shape {obs[k].shape[1:]}, expected {shape}")


class EpisodeDataset:
    """Episodes stored as concatenated per-step arrays plus `episode_starts`."""

    def __init__(
        self,
        obs: Mapping[str, np.ndarray],
        actions: np.ndarray,
        rewards: np.ndarray,
        episode_starts: np.ndarray,
        meta: Mapping[str, Any] | None = None,
    ) -> None:
        actions = np.asarray(actions, dtype=np.float32)
        rewards = np.asarray(rewards, dtype=np.float32)
        starts = np.asarray(episode_starts, dtype=np.int64)
        n = rewards.shape[0] if rewards.ndim == 1 else -1
        if rewards.ndim != 1:
            raise ValueError(f"rewards must be [N], got shape {rewards.shape}")
        if actions.shape != (n, ACTION_DIM):
            raise ValueError(f"actions must be [{n}, {ACTION_DIM}], got shape {actions.shape}")
        obs = {k: np.asarray(obs[k]) for k in OBS_KEYS if k in obs}
        _check_obs_shapes(obs, n)
        if starts.ndim != 1:
            raise ValueError(f"episode_starts must be 1-D, got shape {starts.shape}")
        if n > 0 and (starts.size == 0 or starts[0] != 0):
            raise ValueError("episode_starts must begin with 0")
        if n == 0 and starts.size:
            raise ValueError("episode_starts must be empty for a dataset without steps")
        if starts.size and (np.any(np.diff(starts) <= 0) or starts[-1] >= n):
            raise ValueError(f"episode_starts must be strictly increasing and < {n} (no empty episode)")
        for name, a in (("actions", actions), ("rewards", rewards)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} contain non-finite values")
        self.obs = {k: obs[k].astype(_DTYPES[k], copy=False) for k in OBS_KEYS}
        self.actions = actions
        self.rewards = rewards
        self.episode_starts = starts
        self.meta: dict[str, Any] = json.loads(json.dumps(dict(meta or {})))  # JSON-safe copy
        self._rtg: np.ndarray | None = None

    # ------------------------------------------------------------------ building
    @classmethod
    def from_episodes(
        cls,
        episodes: Iterable[Episode],
        meta: Mapping[str, Any] | None = None,
        obs_space: gym.spaces.Dict | None = None,
    ) -> EpisodeDataset:
        """Concatenate episodes; `obs_space` gives the shapes when there is none."""
        eps = list(episodes)
        if not eps:
            if obs_space is None:
                raise ValueError("an empty dataset needs obs_space for its array shapes")
            obs = {k: np.zeros((0, *obs_space[k].shape), _DTYPES[k]) for k in OBS_KEYS}
            return cls(obs, np.zeros((0, ACTION_DIM), np.float32), np.zeros(0, np.float32),
                       np.zeros(0, np.int64), meta)
        lengths = np.array([len(e.rewards) for e in eps], dtype=np.int64)
        starts = np.concatenate(([0], np.cumsum(lengths)[:-1])).astype(np.int64)
        obs = {k: np.concatenate([e.obs[k] for e in eps]) for k in OBS_KEYS}
        return cls(obs, np.concatenate([e.actions for e in eps]), np.concatenate([e.rewards for e in eps]),
                   starts, meta)

    # ------------------------------------------------------------------ queries
    def __len__(self) -> int:
        """Number of episodes."""
        return int(self.episode_starts.size)

    @property
    def num_steps(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def episode_lengths(self) -> np.ndarray:
        return np.diff(np.append(self.episode_starts, self.num_steps))

    def episodes(self) -> Iterator[Episode]:
        ends = np.append(self.episode_starts[1:], self.num_steps)
        for s, e in zip(self.episode_starts, ends):
            yield Episode({k: v[s:e] for k, v in self.obs.items()}, self.actions[s:e], self.rewards[s:e])

    def returns_to_go(self, gamma: float = 1.0) -> np.ndarray:
        """[N] float32: R_t = sum_{t' >= t} gamma^(t'-t) r_t' within each episode."""
        out = np.zeros(self.num_steps, dtype=np.float64)
        ends = np.append(self.episode_starts[1:], self.num_steps)
        for s, e in zip(self.episode_starts, ends):
            acc = 0.0
            for t in range(e - 1, s - 1, -1):
                acc = float(self.rewards[t]) + gamma * acc
                out[t] = acc
        return out.astype(np.float32)

    def sample_windows(self, batch_size: int, context: int, rng: np.random.Generator) -> DTBatch:
        """`batch_size` windows of `context` steps, each ending at a step drawn uniformly
        over all steps (so episodes are drawn in proportion to their length). A window
        never crosses an episode boundary; one that would start before its episode is
        left-padded (mask False, all else zero there)."""
        if self.num_steps == 0:
            raise ValueError("cannot sample windows from an empty dataset")
        if self._rtg is None:
            self._rtg = self.returns_to_go(1.0)
        K = context
        episode_of = np.repeat(np.arange(len(self)), self.episode_lengths)
        end_B = rng.integers(0, self.num_steps, size=batch_size)
        ep_start_B = self.episode_starts[episode_of[end_B]]
        idx_BK = end_B[:, None] - (K - 1) + np.arange(K)[None, :]
        mask_BK = idx_BK >= ep_start_B[:, None]
        idx_BK = np.where(mask_BK, idx_BK, end_B[:, None])  # any in-range row; zeroed below

        def take(a: np.ndarray) -> Tensor:
            x = a[idx_BK]
            x[~mask_BK] = 0
            return torch.from_numpy(np.ascontiguousarray(x))

        timesteps = np.where(mask_BK, idx_BK - ep_start_B[:, None], 0).astype(np.int64)
        return DTBatch(
            states={k: take(v) for k, v in self.obs.items()},
            actions=take(self.actions),
            rtg=take(self._rtg)[..., None],
            timesteps=torch.from_numpy(timesteps),
            mask=torch.from_numpy(mask_BK),
        )

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike) -> Path:
        """Write one `.npz` atomically (a crash never leaves a half-written file)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {
            "format": np.array([FORMAT]),
            "version": np.array([FORMAT_VERSION], dtype=np.int64),
            **{f"obs/{k}": v for k, v in self.obs.items()},
            "actions": self.actions,
            "rewards": self.rewards,
            "episode_starts": self.episode_starts,
            "meta": np.array([json.dumps(self.meta, sort_keys=True)]),
        }
        atomic_write(path, lambda f: np.savez_compressed(f, **arrays))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> EpisodeDataset:
        """Read a file written by `save`; ValueError if it is missing, damaged or foreign."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"episode dataset {path} does not exist")
        with open(path, "rb") as f:  # our own handle: np.load leaks its own on a damaged zip
            try:
                loaded = np.load(f, allow_pickle=False)
            except Exception as e:  # pickled data, not a numpy file at all, unreadable
                raise ValueError(f"{path} is not a scenerep episode dataset: {e}") from e
            if not isinstance(loaded, np.lib.npyio.NpzFile):
                raise ValueError(f"{path} is not a scenerep episode dataset: a plain array, not .npz")
            try:
                with loaded as npz:
                    names = set(npz.files)
                    need = {"format", "version", "actions", "rewards", "episode_starts", "meta",
                            *(f"obs/{k}" for k in OBS_KEYS)}
                    if "format" not in names or str(npz["format"][0]) != FORMAT:
                        raise ValueError(f"missing the '{FORMAT}' header")
                    if int(npz["version"][0]) != FORMAT_VERSION:
                        version = int(npz["version"][0])
                        raise ValueError(f"format version {version}, this code reads {FORMAT_VERSION}")
                    if need - names:
                        raise ValueError(f"missing arrays {sorted(need - names)}")
                    data = {n: npz[n] for n in need}
            except Exception as e:  # BadZipFile, zlib.error, EOFError, our checks
                raise ValueError(f"{path} is not a usable scenerep episode dataset: {e}") from e
        try:
            meta = json.loads(str(data["meta"][0]))
            if not isinstance(meta, dict):
                raise ValueError("meta is not a JSON object")
            obs = {k: data[f"obs/{k}"] for k in OBS_KEYS}
            for k in OBS_KEYS:
                if obs[k].dtype != _DTYPES[k]:
                    raise ValueError(f"obs[{k!r}] has dtype {obs[k].dtype}, expected {np.dtype(_DTYPES[k])}")
            return cls(obs, data["actions"], data["rewards"], data["episode_starts"], meta)
        except (ValueError, json.JSONDecodeError, IndexError) as e:
            raise ValueError(f"{path} is a damaged scenerep episode dataset: {e}") from e


__all__ = ["DTBatch", "Episode", "EpisodeDataset"]
