"""Replay buffer D with future windows D^f (Algorithm 1), storing each observation once.

Layout: one ring of preallocated numpy rows. Each row holds one observation and, when it
is a transition row, the action taken there, its reward and end flags. `add(obs, a, r,
next_obs, terminated, truncated)` writes obs_t in row p and next_obs in row p+1:

- episode goes on: row p+1 is "pending"; the next `add` (whose obs is that same next_obs)
  turns it into a transition row in place -- nothing is stored twice;
- episode ends (terminated or truncated): row p+1 stays as the episode's final
  observation row (no action) and the next episode starts at p+2.

Every row carries its episode id (unique over the buffer's life) and step in episode,
so a window s_t..s_{t+T_f} is gathered by index at sampling time and slot k is valid
only if its row holds the same episode at step t+k: windows never cross into another
episode, neither at an episode end nor across the ring wrap nor into overwritten rows.
Invalid slots come back zeroed (all masks 0) with `future_mask` False. Memory per row
does not depend on T_f.

`capacity` counts stored observations (rows): about one per transition plus one per
episode for its final observation.
"""

from __future__ import annotations

import json
import os
import secrets
import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from scenerep.envs.action import ACTION_DIM
from scenerep.files import atomic_write as _atomic_write
from scenerep.scene.spaces import StateConfig, observation_space

FORMAT = "scenerep-replay"
FORMAT_VERSION = 1


class ReplayBatch(NamedTuple):
    """A sampled minibatch; every field a torch tensor on the buffer's device."""

    obs: dict[str, Tensor]
    """s_t, each key [B, ...]."""
    action: Tensor
    """a_t [B, A]."""
    reward: Tensor
    """r_t [B]."""
    next_obs: dict[str, Tensor]
    """s_{t+1} [B, ...] (the final observation at an episode end)."""
    done: Tensor
    """[B] 1.0 where s_{t+1} is terminal (terminated only: truncation bootstraps)."""
    future_obs: dict[str, Tensor]
    """s_t..s_{t+T_f}, each key [B, T_f+1, ...]; zeros where not `future_mask`."""
    future_action: Tensor
    """a_t..a_{t+T_f} [B, T_f+1, A]; zeros where no action was taken in the episode."""
    future_mask: Tensor
    """[B, T_f+1] bool: s_{t+k} belongs to the same episode (slots 0 and 1 always True)."""
    nstep_reward: Tensor | None = None
    """N-step targets only (`sample(n_step=N)`, N > 1): sum_{k<m} gamma^k r_{t+k} [B] over the
    m <= N transitions of the same episode from t (m stops at the episode's end) ..."""
    nstep_next_obs: dict[str, Tensor] | None = None
    """... s_{t+m} [B, ...] ..."""
    nstep_done: Tensor | None = None
    """... [B] 1.0 where s_{t+m} is terminal (a truncation bootstraps) ..."""
    nstep_discount: Tensor | None = None
    """... and the bootstrap's discount [B]: gamma^m, or gamma (`bootstrap="gamma"`)."""


def _unbounded_box(shape: tuple[int, ...], dtype: np.dtype) -> gym.spaces.Box:
    """A Box of `shape` and `dtype` with the widest bounds the dtype has (the buffer only
    needs shapes and dtypes; integer Boxes, e.g. uint8 raster frames, cannot take inf)."""
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return gym.spaces.Box(info.min, info.max, shape, dtype)
    return gym.spaces.Box(-np.inf, np.inf, shape, dtype)


def _space_of(obs_space: gym.spaces.Dict | StateConfig) -> gym.spaces.Dict:
    return observation_space(obs_space) if isinstance(obs_space, StateConfig) else obs_space


class ReplayBuffer:
    """Ring buffer of scene observations with episode-aware future windows."""

    def __init__(
        self,
        obs_space: gym.spaces.Dict | StateConfig,
        capacity: int = 20_000,
        future_horizon: int = 3,
        action_dim: int = ACTION_DIM,
        device: str | torch.device = "cpu",
        seed: int | None = None,
    ) -> None:
        if capacity < 4:
            raise ValueError(f"capacity must be >= 4, got {capacity}")
        if future_horizon < 0:
            raise ValueError(f"future_horizon must be >= 0, got {future_horizon}")
        space = _space_of(obs_space)
        self.capacity = capacity
        self.future_horizon = future_horizon
        self.action_dim = action_dim
        self.device = torch.device(device)
        self.rng = np.random.default_rng(seed)
        self.keys: tuple[str, ...] = tuple(space.spaces)
        """Observation keys stored (the scene state's, plus e.g. raster frames)."""
        self.obs_shapes = {k: tuple(space[k].shape) for k in self.keys}
        self.obs_dtypes = {k: np.dtype(space[k].dtype) for k in self.keys}
        self._warn_if_too_big()
        self.obs = {k: np.zeros((capacity, *self.obs_shapes[k]), self.obs_dtypes[k]) for k in self.keys}
        self.action = np.zeros((capacity, action_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.bool_)
        self.truncated = np.zeros(capacity, np.bool_)
        self.is_transition = np.zeros(capacity, np.bool_)
        self.episode = np.full(capacity, -1, np.int64)
        self.step = np.zeros(capacity, np.int32)
        # Write state.
        self._ptr = 0  # next row to write
        self._pending = False  # row _ptr holds the current episode's latest next_obs
        self._episode_count = 0  # id of the next episode to start
        self._current_episode = -1
        self._current_step = 0
        self._rows_written = 0

    # ------------------------------------------------------------------ sizes
    def _row_arrays(self) -> dict[str, np.ndarray]:
        arrays = {f"obs/{k}": v for k, v in self.obs.items()}
        arrays.update(
            action=self.action,
            reward=self.reward,
            terminated=self.terminated,
            truncated=self.truncated,
            is_transition=self.is_transition,
            episode=self.episode,
            step=self.step,
        )
        return arrays

    @property
    def bytes_per_transition(self) -> int:
        """Bytes of storage per row (one observation + its transition fields)."""
        per_row = sum(int(np.prod(s)) * self.obs_dtypes[k].itemsize for k, s in self.obs_shapes.items())
        return per_row + self.action_dim * 4 + 4 + 1 + 1 + 1 + 8 + 4

    @property
    def nbytes(self) -> int:
        """Total preallocated bytes."""
        return sum(a.nbytes for a in self._row_arrays().values())

    def _warn_if_too_big(self) -> None:
        try:
            available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            return
        need = self.capacity * self.bytes_per_transition
        if need > available:
            warnings.warn(
                f"replay buffer needs {need / 1e9:.2f} GB but only {available / 1e9:.2f} GB is free",
                ResourceWarning,
                stacklevel=3,
            )

    def __len__(self) -> int:
        """Number of stored transitions (rows with an action)."""
        return int(self.is_transition.sum())

    # ------------------------------------------------------------------ writing
    def _write_obs(self, row: int, obs: Mapping[str, np.ndarray]) -> None:
        for k in self.keys:
            self.obs[k][row] = obs[k]

    def _obs_equal(self, row: int, obs: Mapping[str, np.ndarray]) -> bool:
        return all(np.array_equal(self.obs[k][row], obs[k]) for k in self.keys)

    def _clear_row(self, row: int) -> None:
        self.action[row] = 0.0
        self.reward[row] = 0.0
        self.terminated[row] = False
        self.truncated[row] = False
        self.is_transition[row] = False

    def add(
        self,
        obs: Mapping[str, np.ndarray],
        action: np.ndarray,
        reward: float,
        next_obs: Mapping[str, np.ndarray],
        terminated: bool,
        truncated: bool,
    ) -> None:
        """Store one transition (s_t, a_t, r_t, s_{t+1}); each observation is kept once.

        A new episode starts whenever the previous one ended, or when `obs` differs from
        the stored pending `next_obs` (then the previous episode is closed as truncated).
        """
        C = self.capacity
        row = self._ptr
        if self._pending and self._obs_equal(row, obs):
            episode, step = self._current_episode, self._current_step  # continuing episode
        else:
            if self._pending:  # previous episode stopped without an end flag: close it
                prev = (row - 1) % C
                if self.is_transition[prev] and self.episode[prev] == self._current_episode:
                    self.truncated[prev] = True
                row = (row + 1) % C  # keep its final observation row
            episode, step = self._episode_count, 0
            self._episode_count += 1
            self._write_obs(row, obs)
        self.action[row] = action
        self.reward[row] = reward
        self.terminated[row] = terminated
        self.truncated[row] = truncated
        self.is_transition[row] = True
        self.episode[row] = episode
        self.step[row] = step

        nxt = (row + 1) % C
        self._write_obs(nxt, next_obs)
        self._clear_row(nxt)
        self.episode[nxt] = episode
        self.step[nxt] = step + 1
        self._rows_written += 1
        if terminated or truncated:
            self._ptr = (nxt + 1) % C
            self._pending = False
        else:
            self._ptr = nxt
            self._pending = True
        self._current_episode = episode
        self._current_step = step + 1

    # ------------------------------------------------------------------ sampling
    def sampleable(self) -> np.ndarray:
        """Rows whose transition is complete: an action and s_{t+1} in the next row."""
        nxt = np.roll(np.arange(self.capacity), -1)
        return (
            self.is_transition
            & (self.episode[nxt] == self.episode)
            & (self.step[nxt] == self.step + 1)
        )

    def window_indices(self, idx_B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows of s_t..s_{t+W-1} (W = max(T_f, 1) + 1) and their validity [B, W]."""
        W = max(self.future_horizon, 1) + 1
        offset_W = np.arange(W)
        rows_BW = (idx_B[:, None] + offset_W) % self.capacity
        valid_BW = (self.episode[rows_BW] == self.episode[idx_B][:, None]) & (
            self.step[rows_BW] == self.step[idx_B][:, None] + offset_W
        )
        return rows_BW, valid_BW

    def nstep_rows(self, idx_B: np.ndarray, n: int, sampleable: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Rows of the transitions t..t+n-1 that an n-step target uses [B, n] and which of
        them it uses: consecutive transitions of t's episode, complete, up to and including
        the first that ends the episode (a target never crosses into another episode)."""
        offset_N = np.arange(n)
        rows_BN = (idx_B[:, None] + offset_N) % self.capacity
        ok = self.sampleable() if sampleable is None else sampleable
        same_BN = (ok[rows_BN] & (self.episode[rows_BN] == self.episode[idx_B][:, None])
                   & (self.step[rows_BN] == self.step[idx_B][:, None] + offset_N))
        ended_BN = self.terminated[rows_BN] | self.truncated[rows_BN]
        ended_before_BN = np.cumsum(ended_BN, axis=1) - ended_BN
        used_BN = np.cumprod(same_BN & (ended_before_BN == 0), axis=1).astype(bool)
        return rows_BN, used_BN

    def sample(self, batch_size: int, idx: np.ndarray | None = None, *, n_step: int = 1, gamma: float = 0.99,
               bootstrap: str = "gamma_n") -> ReplayBatch:
        """Uniform minibatch of complete transitions with their future windows; with
        `n_step` > 1 also the n-step return fields (`nstep_*`, see `ReplayBatch`)."""
        ok = self.sampleable() if idx is None or n_step > 1 else None  # computed once per batch
        if idx is None:
            candidates = np.flatnonzero(ok)
            if len(candidates) == 0:
                raise ValueError("replay buffer holds no complete transition yet")
            idx = candidates[self.rng.integers(0, len(candidates), batch_size)]
        idx = np.asarray(idx, dtype=np.int64)
        rows_BW, valid_BW = self.window_indices(idx)
        Tf1 = self.future_horizon + 1

        def to_torch(a: np.ndarray) -> Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(self.device)

        window: dict[str, np.ndarray] = {}
        for k in self.keys:
            w = self.obs[k][rows_BW]  # [B, W, ...]
            extra = (1,) * (w.ndim - 2)
            window[k] = w * valid_BW.reshape(*valid_BW.shape, *extra).astype(w.dtype)
        act_valid_BW = valid_BW & self.is_transition[rows_BW]
        future_action = self.action[rows_BW] * act_valid_BW[..., None]
        nstep: dict[str, Any] = {}
        if n_step > 1:
            if bootstrap not in ("gamma_n", "gamma"):
                raise ValueError(f"unknown n-step bootstrap {bootstrap!r}; valid: gamma_n, gamma")
            rows_BN, used_BN = self.nstep_rows(idx, n_step, ok)
            m_B = used_BN.sum(1)  # >= 1: transition t itself is always used
            ret_B = (self.reward[rows_BN].astype(np.float64) * used_BN * gamma ** np.arange(n_step)).sum(1)
            last_B = rows_BN[np.arange(len(idx)), m_B - 1]
            next_B = (last_B + 1) % self.capacity
            discount_B = gamma ** m_B.astype(np.float64) if bootstrap == "gamma_n" else np.full(len(idx), gamma)
            nstep = dict(nstep_reward=to_torch(ret_B.astype(np.float32)),
                         nstep_next_obs={k: to_torch(self.obs[k][next_B]) for k in self.keys},
                         nstep_done=to_torch(self.terminated[last_B].astype(np.float32)),
                         nstep_discount=to_torch(discount_B.astype(np.float32)))
        return ReplayBatch(
            obs={k: to_torch(v[:, 0]) for k, v in window.items()},
            action=to_torch(self.action[idx]),
            reward=to_torch(self.reward[idx]),
            next_obs={k: to_torch(v[:, 1]) for k, v in window.items()},
            done=to_torch(self.terminated[idx].astype(np.float32)),
            future_obs={k: to_torch(v[:, :Tf1]) for k, v in window.items()},
            future_action=to_torch(future_action[:, :Tf1].astype(np.float32)),
            future_mask=to_torch(valid_BW[:, :Tf1]),
            **nstep,
        )

    # ------------------------------------------------------------------ save / load
    def _meta(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "capacity": self.capacity,
            "future_horizon": self.future_horizon,
            "action_dim": self.action_dim,
            "obs_shapes": {k: list(v) for k, v in self.obs_shapes.items()},
            "obs_dtypes": {k: v.str for k, v in self.obs_dtypes.items()},
            "ptr": self._ptr,
            "pending": self._pending,
            "episode_count": self._episode_count,
            "current_episode": self._current_episode,
            "current_step": self._current_step,
            "rows_written": self._rows_written,
            "rng_state": self.rng.bit_generator.state,
        }

    def save(self, directory: str | os.PathLike) -> None:
        """Write `replay.npz` (arrays) and `replay.json` (meta), each atomically."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        save_id = secrets.token_hex(8)
        meta = self._meta() | {"save_id": save_id}
        arrays = self._row_arrays() | {"save_id": np.frombuffer(save_id.encode(), np.uint8)}
        _atomic_write(directory / "replay.npz", lambda f: np.savez(f, **arrays))
        _atomic_write(directory / "replay.json", lambda f: f.write(json.dumps(meta, indent=1).encode()))

    @classmethod
    def load(cls, directory: str | os.PathLike, device: str | torch.device = "cpu") -> ReplayBuffer:
        """Inverse of `save`; raises ValueError on a foreign, mismatched or damaged pair."""
        directory = Path(directory)
        try:
            meta = json.loads((directory / "replay.json").read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"cannot read replay meta in {directory}: {e}") from e
        if meta.get("format") != FORMAT or meta.get("version") != FORMAT_VERSION:
            raise ValueError(f"{directory}/replay.json is not a {FORMAT} v{FORMAT_VERSION} file")
        space = gym.spaces.Dict({k: _unbounded_box(tuple(meta["obs_shapes"][k]), np.dtype(meta["obs_dtypes"][k]))
                                 for k in meta["obs_shapes"]})
        buf = cls(space, meta["capacity"], meta["future_horizon"], meta["action_dim"], device)
        try:
            with np.load(directory / "replay.npz", allow_pickle=False) as data:
                if bytes(data["save_id"]).decode() != meta["save_id"]:
                    raise ValueError("replay.npz and replay.json come from different saves")
                for name, arr in buf._row_arrays().items():
                    src = data[name]
                    if src.shape != arr.shape or src.dtype != arr.dtype:
                        raise ValueError(f"array {name}: {src.shape}/{src.dtype} != {arr.shape}/{arr.dtype}")
                    arr[...] = src
        except (OSError, KeyError, EOFError, zipfile.BadZipFile) as e:
            raise ValueError(f"damaged replay file {directory}/replay.npz: {e}") from e
        buf._ptr = meta["ptr"]
        buf._pending = meta["pending"]
        buf._episode_count = meta["episode_count"]
        buf._current_episode = meta["current_episode"]
        buf._current_step = meta["current_step"]
        buf._rows_written = meta["rows_written"]
        buf.rng.bit_generator.state = meta["rng_state"]
        return buf
