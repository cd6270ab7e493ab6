"""PPO's on-policy rollout storage, with GAE advantages and returns.

`RolloutBuffer` holds T steps of one environment (numpy, preallocated) and is saved next
to a checkpoint (`save`/`load`), so a resumed run continues an unfinished rollout.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from scenerep.envs.action import ACTION_DIM
from scenerep.files import atomic_write


def compute_gae(
    rewards_T: np.ndarray,
    values_T: np.ndarray,
    terminated_T: np.ndarray,
    truncated_T: np.ndarray,
    last_value: float,
    gamma: float,
    lam: float,
    next_values_T: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over one rollout; returns (advantages_T, returns_T).

    With V'_t the value of the observation that followed step t,

        V'_t    = 0                     if terminated_t      (true end: no bootstrap)
                = next_values_T[t]      elif truncated_t     (time limit: value of the
                                                              truncated step's final obs)
                = values_T[t + 1]       elif t < T - 1
                = last_value            (t = T - 1: value of the obs after the rollout)
        delta_t = r_t + gamma V'_t - V(s_t)
        A_t     = delta_t + gamma lam (1 - done_t) A_{t+1},  done_t = terminated_t or truncated_t
        R_t     = A_t + V(s_t)

    so the recursion never crosses an episode boundary. `next_values_T` is only read at
    truncated (and not terminated) steps and is required when there is one.
    """
    r = np.asarray(rewards_T, dtype=np.float64)
    v = np.asarray(values_T, dtype=np.float64)
    term = np.asarray(terminated_T, dtype=bool)
    trunc = np.asarray(truncated_T, dtype=bool) & ~term
    T = r.shape[0]
    if not (r.shape == v.shape == term.shape == trunc.shape == (T,)):
        raise ValueError(f"shapes differ: {r.shape}, {v.shape}, {term.shape}, {trunc.shape}")
    v_next = np.empty(T, dtype=np.float64)
    v_next[:-1] = v[1:]
    v_next[-1] = float(last_value)
    if trunc.any():
        if next_values_T is None:
            raise ValueError("a truncated step needs next_values_T (value of its final observation)")
        nv = np.asarray(next_values_T, dtype=np.float64)
        if nv.shape != (T,):
            raise ValueError(f"next_values_T has shape {nv.shape}, expected {(T,)}")
        v_next[trunc] = nv[trunc]
    v_next[term] = 0.0
    delta = r + gamma * v_next - v
    carry = gamma * lam * ~(term | trunc)
    adv = np.empty(T, dtype=np.float64)
    running = 0.0
    for t in range(T - 1, -1, -1):
        running = delta[t] + carry[t] * running
        adv[t] = running
    return adv, adv + v


class RolloutBatch(NamedTuple):
    """One minibatch of a finished rollout, as torch tensors on the requested device."""

    obs: dict[str, Tensor]  # key -> [B, ...]
    u: Tensor  # [B, A] pre-tanh actions
    action: Tensor  # [B, A] squashed actions
    logp: Tensor  # [B] log-prob at collection
    value: Tensor  # [B] V(s) at collection
    advantage: Tensor  # [B] raw GAE advantages (normalised in the update)
    ret: Tensor  # [B] GAE returns A + V


class RolloutBuffer:
    """Fixed-length on-policy storage (numpy, preallocated) for T steps of one environment.

    Per step: dict observation (keys, shapes and dtypes of a gymnasium Dict space), the
    pre-tanh u, the squashed action, log-prob, value, reward, terminated, truncated and,
    at truncated steps, next_value = V(final observation of the truncated episode).
    """

    _TENSOR_FIELDS = ("u", "actions", "logp", "values", "advantages", "returns")

    def __init__(
        self,
        obs_space: gym.spaces.Dict,
        size: int,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        action_dim: int = ACTION_DIM,
    ) -> None:
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size}")
        self.obs_space = obs_space
        self.size = size
        self.gamma = gamma
        self.gae_lambda = gae_lambda
        self.obs = {k: np.zeros((size, *sp.shape), dtype=sp.dtype) for k, sp in obs_space.spaces.items()}
        self.u = np.zeros((size, action_dim), dtype=np.float32)
        self.actions = np.zeros((size, action_dim), dtype=np.float32)
        self.logp = np.zeros(size, dtype=np.float32)
        self.values = np.zeros(size, dtype=np.float32)
        self.rewards = np.zeros(size, dtype=np.float32)
        self.terminated = np.zeros(size, dtype=bool)
        self.truncated = np.zeros(size, dtype=bool)
        self.next_values = np.zeros(size, dtype=np.float32)
        self.advantages = np.zeros(size, dtype=np.float32)
        self.returns = np.zeros(size, dtype=np.float32)
        self.reset()

    def reset(self) -> None:
        """Empty the buffer (arrays are reused)."""
        self.pos = 0
        self.finished = False
        self._cache: tuple[torch.device, dict[str, Any]] | None = None

    @property
    def full(self) -> bool:
        return self.pos == self.size

    def __len__(self) -> int:
        return self.pos

    def add(
        self,
        obs: Mapping[str, np.ndarray],
        u: np.ndarray,
        action: np.ndarray,
        logp: float,
        value: float,
        reward: float,
        terminated: bool,
        truncated: bool,
        next_value: float | None = None,
    ) -> None:
        """Store one step; `next_value` is required when truncated and not terminated."""
        if self.full:
            raise RuntimeError("rollout buffer is full; call finish/update then reset")
        if truncated and not terminated and next_value is None:
            raise ValueError("a truncated step needs next_value = V(final observation)")
        i = self.pos
        for k in self.obs:
            self.obs[k][i] = obs[k]
        self.u[i] = u
        self.actions[i] = action
        self.logp[i] = logp
        self.values[i] = value
        self.rewards[i] = reward
        self.terminated[i] = terminated
        self.truncated[i] = truncated
        self.next_values[i] = 0.0 if next_value is None else next_value
        self.pos += 1
        self.finished = False
        self._cache = None

    def finish(self, last_value: float) -> tuple[np.ndarray, np.ndarray]:
        """Compute GAE advantages and returns of the full rollout (see `compute_gae`).

        `last_value` is V of the observation after the last step (ignored if it ended an episode).
        """
        if not self.full:
            raise RuntimeError(f"rollout has {self.pos} of {self.size} steps")
        adv, ret = compute_gae(
            self.rewards,
            self.values,
            self.terminated,
            self.truncated,
            last_value,
            self.gamma,
            self.gae_lambda,
            self.next_values,
        )
        self.advantages[:] = adv
        self.returns[:] = ret
        self.finished = True
        self._cache = None
        return self.advantages, self.returns

    def _tensors(self, device: torch.device) -> dict[str, Any]:
        if self._cache is None or self._cache[0] != device:
            data: dict[str, Any] = {
                f: torch.as_tensor(getattr(self, f), device=device) for f in self._TENSOR_FIELDS
            }
            data["obs"] = {k: torch.as_tensor(v, device=device) for k, v in self.obs.items()}
            self._cache = (device, data)
        return self._cache[1]

    def minibatches(
        self,
        batch_size: int,
        generator: torch.Generator | np.random.Generator | None = None,
        device: str | torch.device = "cpu",
    ) -> Iterator[RolloutBatch]:
        """One shuffled pass over the finished rollout; the last batch may be smaller."""
        if not self.finished:
            raise RuntimeError("call finish(last_value) before iterating minibatches")
        device = torch.device(device)
        if isinstance(generator, np.random.Generator):
            perm = torch.as_tensor(generator.permutation(self.size), device=device)
        else:
            gen_device = generator.device if generator is not None else torch.device("cpu")
            perm = torch.randperm(self.size, generator=generator, device=gen_device).to(device)
        data = self._tensors(device)
        for start in range(0, self.size, batch_size):
            idx = perm[start : start + batch_size]
            yield RolloutBatch(
                obs={k: v[idx] for k, v in data["obs"].items()},
                u=data["u"][idx],
                action=data["actions"][idx],
                logp=data["logp"][idx],
                value=data["values"][idx],
                advantage=data["advantages"][idx],
                ret=data["returns"][idx],
            )


    # ------------------------------------------------------------------ persistence
    _SAVED = ("u", "actions", "logp", "values", "rewards", "terminated", "truncated", "next_values")

    def save(self, directory: Path) -> None:
        """The unfinished rollout (arrays and fill level) as `directory/rollout.npz`, atomically."""
        arrays = {f"obs/{k}": v for k, v in self.obs.items()}
        arrays.update({name: getattr(self, name) for name in self._SAVED})
        arrays["pos"] = np.array(self.pos)
        directory.mkdir(parents=True, exist_ok=True)
        atomic_write(directory / "rollout.npz", lambda f: np.savez(f, **arrays))

    def load(self, directory: Path) -> None:
        """Refill this buffer from `save`'s file (read without unpickling)."""
        with np.load(directory / "rollout.npz", allow_pickle=False) as data:
            for k, v in self.obs.items():
                v[...] = data[f"obs/{k}"]
            for name in self._SAVED:
                getattr(self, name)[...] = data[name]
            self.reset()
            self.pos = int(data["pos"])
