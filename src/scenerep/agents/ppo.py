"""PPO baseline (Schulman et al. 2017, clipped surrogate) with the SAC agent's hybrid action.

The action is the same 2-D tanh-squashed Gaussian as `SceneRepAgent` (a = tanh(u),
u ~ N(mean, std), in [-1, 1]^2: dim 0 target speed, dim 1 lane-change bins; the env
maps it). The policy head is `GaussianActor`; the rollout stores the PRE-tanh sample u
so the log-prob of a stored action is recomputed exactly from u (`log_prob`), never
through atanh of a saturated +-1.

Architecture: ONE encoder `encoder(obs_dict_of_tensors) -> [B, D]` shared by the policy
head (GaussianActor) and the value head (MLP), trained by the single combined loss

    L = L_clip + value_coef * L_value - entropy_coef * H

with one Adam optimiser over every trainable parameter (the standard choice for image
PPO: one CNN, both heads on its features). Choices, stated:

* L_clip  = -mean(min(r A, clip(r, 1 - eps, 1 + eps) A)),  r = exp(logp_new - logp_old),
  A the GAE advantages, normalised over the whole rollout (not per minibatch) when
  `normalize_advantages`.
* L_value = mean((V(s) - R)^2), UNCLIPPED MSE against the GAE returns R = A + V_old.
* H = entropy of the SQUASHED policy, estimated per sample as -log pi(tanh(u')) with a
  fresh reparameterised u' ~ N(mean, std) of the CURRENT policy (`squashed_entropy`).
  The tanh-Gaussian's entropy has no closed form (H(u) + E[log(1 - tanh(u)^2)]). The
  pre-tanh Gaussian's entropy, sum_j (log std_j + 0.5 log(2 pi e)), was tried first: it
  rewards a larger std without bound, and on `overtake` the std grew every update into
  saturated bang-bang actions (deterministic success 0%).
* The global gradient norm of all parameters is clipped to `grad_clip` before each step.

The agent does not change the encoder's train/eval mode: use an encoder without dropout
or batch statistics (or manage its mode yourself), otherwise the first-epoch ratio is not 1.
The encoder is used as given; seed its initialisation yourself (the heads are seeded here).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from scenerep.agents.sac import NonFiniteLossError
from scenerep.models.heads import GaussianActor
from scenerep.training.config import DictConfig

ACTION_DIM = 2
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass
class PPOConfig(DictConfig):
    """PPO (clipped surrogate, GAE) settings; defaults are the authors' baseline setup."""

    lr: float = 5e-4
    """Adam learning rate of the single optimiser (encoder, policy and value heads)."""
    gamma: float = 0.99
    """Discount rate gamma."""
    gae_lambda: float = 0.95
    """GAE lambda (bias/variance trade-off of the advantage estimate)."""
    clip: float = 0.2
    """Clip range epsilon of the probability ratio in the surrogate objective."""
    entropy_coef: float = 0.05
    """Weight of the entropy bonus (entropy of the squashed policy, estimated by one sample)."""
    value_coef: float = 0.5
    """Weight of the (unclipped MSE) value loss in the combined loss."""
    rollout_steps: int = 512
    """Environment steps T collected per update (on-policy rollout length)."""
    epochs: int = 10
    """Passes over the rollout per update."""
    minibatch_size: int = 64
    """Transitions per gradient step (the rollout is shuffled each epoch)."""
    grad_clip: float = 0.5
    """Global gradient-norm clip over all parameters before each Adam step."""
    latent_dim: int = 256
    """Hidden width of the policy and value heads (one hidden layer each) on the encoder latent."""
    encoder_width: int = 256
    """Width of the CNN encoder's latent."""
    cnn_channels: tuple[int, ...] = (16, 64, 128, 256)
    """Channels of the CNN's 4 conv layers (strides 2, 2, 2, 1; the same CNN as drq)."""
    log_std_min: float = -20.0
    """Lower clip of the policy's log standard deviation."""
    log_std_max: float = 2.0
    """Upper clip of the policy's log standard deviation."""
    normalize_advantages: bool = True
    """Normalise advantages to zero mean, unit std over the rollout before the epochs."""

    def __post_init__(self) -> None:
        self.cnn_channels = tuple(self.cnn_channels)
        if len(self.cnn_channels) != 4 or min(self.cnn_channels) < 1:
            raise ValueError(f"cnn_channels must be 4 positive channel counts, got {self.cnn_channels}")
        for name in ("rollout_steps", "epochs", "minibatch_size", "latent_dim", "encoder_width"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.clip < 1.0:
            raise ValueError(f"clip must be in (0, 1), got {self.clip}")


# ---------------------------------------------------------------------- advantages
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


# ---------------------------------------------------------------------- policy math
def log_prob(actor: GaussianActor, latent_BD: Tensor, u_BA: Tensor) -> Tensor:
    """log pi(a | h) of a = tanh(u) from the stored PRE-tanh sample u: [B, 1].

    log N(u; mean, std) - sum_j log(1 - tanh(u_j)^2), the correction written stably as
    2 (log 2 - u - softplus(-2u)) (the same formula as `GaussianActor.sample`).
    """
    mean_BA, log_std_BA = actor(latent_BD)
    return _log_prob(mean_BA, log_std_BA, u_BA.to(mean_BA.dtype))


def _log_prob(mean_BA: Tensor, log_std_BA: Tensor, u_BA: Tensor) -> Tensor:
    z_BA = (u_BA - mean_BA) * torch.exp(-log_std_BA)
    log_normal_BA = -0.5 * z_BA.pow(2) - log_std_BA - _HALF_LOG_2PI
    log_tanh_jac_BA = 2.0 * (math.log(2.0) - u_BA - F.softplus(-2.0 * u_BA))
    return (log_normal_BA - log_tanh_jac_BA).sum(-1, keepdim=True)


def squashed_entropy(mean_BA: Tensor, log_std_BA: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """One-sample reparameterised estimate of the entropy of the SQUASHED policy,
    -log pi(tanh(u)), u ~ N(mean, std): [B, 1]. Unlike the pre-tanh Gaussian's entropy it
    falls when actions saturate at +-1, so the bonus cannot buy entropy by inflating std
    (measured on `overtake`: with the Gaussian's entropy the std grew every update and the
    policy ended in bang-bang actions that never passed the slow car)."""
    eps_BA = torch.randn(mean_BA.shape, generator=generator, device=mean_BA.device, dtype=mean_BA.dtype)
    u_BA = mean_BA + log_std_BA.exp() * eps_BA
    return -_log_prob(mean_BA, log_std_BA, u_BA)


def sample_action(
    actor: GaussianActor, latent_BD: Tensor, generator: torch.Generator | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """(a_BA, u_BA, logp_B1): u ~ N(mean, std), a = tanh(u), the same draw as
    `GaussianActor.sample` for the same generator state, plus the pre-tanh u.

    logp is computed from u exactly as `log_prob` recomputes it in the update, so the
    first-epoch ratio is 1 even where std is tiny next to |mean| (there the eps form of
    `GaussianActor.sample` and the u form differ by float32 cancellation in u - mean).
    """
    mean_BA, log_std_BA = actor(latent_BD)
    eps_BA = torch.randn(mean_BA.shape, generator=generator, device=mean_BA.device, dtype=mean_BA.dtype)
    u_BA = mean_BA + log_std_BA.exp() * eps_BA
    return torch.tanh(u_BA), u_BA, _log_prob(mean_BA, log_std_BA, u_BA)


def clipped_surrogate(
    logp_new_B: Tensor, logp_old_B: Tensor, adv_B: Tensor, clip: float
) -> tuple[Tensor, Tensor]:
    """PPO-clip policy loss -mean(min(r A, clip(r, 1-clip, 1+clip) A)) and the ratio r."""
    ratio_B = torch.exp(logp_new_B - logp_old_B)
    surrogate_B = torch.minimum(ratio_B * adv_B, ratio_B.clamp(1.0 - clip, 1.0 + clip) * adv_B)
    return -surrogate_B.mean(), ratio_B


# ---------------------------------------------------------------------- rollout storage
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


# ---------------------------------------------------------------------- agent
class PPOLosses(NamedTuple):
    """Separate loss terms of one minibatch (tensors with graphs) and detached statistics."""

    policy: Tensor  # clipped surrogate loss
    value: Tensor  # unweighted MSE (V - R)^2
    entropy: Tensor  # mean one-sample entropy estimate of the squashed policy (a bonus: subtracted)
    total: Tensor  # policy + value_coef * value - entropy_coef * entropy
    stats: dict[str, Tensor]  # approx_kl, clip_fraction


class PPOAgent:
    """PPO actor-critic: shared encoder -> GaussianActor (policy) and MLP (value)."""

    def __init__(
        self,
        encoder: nn.Module,
        latent_dim_in: int,
        config: PPOConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int = 0,
        *,
        obs_space: gym.spaces.Dict | None = None,
    ) -> None:
        """`encoder(obs_dict_of_tensors) -> [B, latent_dim_in]`. With `obs_space`, `act` and
        friends tell single from batched observations by rank (without it: single)."""
        self.config = cfg = config or PPOConfig()
        self.device = torch.device(device)
        self.obs_space = obs_space
        self.num_updates = 0
        self.encoder = encoder.to(self.device)
        with torch.random.fork_rng(devices=[]):  # seeded head init without touching global RNG
            torch.manual_seed(seed)
            self.actor = GaussianActor(
                latent_dim_in, ACTION_DIM, (cfg.latent_dim,), cfg.log_std_min, cfg.log_std_max
            ).to(self.device)
            self.value_head = nn.Sequential(
                nn.Linear(latent_dim_in, cfg.latent_dim), nn.ReLU(), nn.Linear(cfg.latent_dim, 1)
            ).to(self.device)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed + 1)
        self.train_params = [p for p in self.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.train_params, lr=cfg.lr)

    def new_rollout(self, obs_space: gym.spaces.Dict | None = None) -> RolloutBuffer:
        """An empty `RolloutBuffer` of `rollout_steps` with this config's gamma and lambda."""
        cfg = self.config
        space = obs_space if obs_space is not None else self.obs_space
        if space is None:
            raise ValueError("new_rollout needs an observation space")
        return RolloutBuffer(space, cfg.rollout_steps, cfg.gamma, cfg.gae_lambda)

    # ------------------------------------------------------------------ helpers
    def modules(self) -> dict[str, nn.Module]:
        """Named networks: the shared encoder, the policy head and the value head."""
        return {"encoder": self.encoder, "actor": self.actor, "value": self.value_head}

    def parameters(self) -> Iterator[nn.Parameter]:
        """Every parameter of encoder, actor and value head once (frozen ones included;
        the optimiser holds only those with requires_grad)."""
        seen: set[int] = set()
        for m in self.modules().values():
            for p in m.parameters():
                if id(p) not in seen:
                    seen.add(id(p))
                    yield p

    def _obs_tensors(self, obs: Mapping[str, Any]) -> tuple[dict[str, Tensor], bool]:
        keys = list(self.obs_space.spaces) if self.obs_space is not None else list(obs)
        batched = False
        if self.obs_space is not None:
            k = keys[0]
            batched = np.ndim(obs[k]) == len(self.obs_space[k].shape) + 1
        out = {}
        for k in keys:
            a = np.asarray(obs[k])
            if a.dtype == np.float64:
                a = a.astype(np.float32)
            t = torch.as_tensor(a, device=self.device)
            out[k] = t if batched else t.unsqueeze(0)
        return out, batched

    def _value(self, latent_BD: Tensor) -> Tensor:
        return self.value_head(latent_BD).float().squeeze(-1)

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def act(self, obs: Mapping[str, np.ndarray], deterministic: bool = False) -> np.ndarray:
        """Action for one observation (or a batch): tanh-squashed, in [-1, 1]^2."""
        obs_t, batched = self._obs_tensors(obs)
        h_BD = self.encoder(obs_t)
        if deterministic:
            a_BA = self.actor.deterministic(h_BD)
        else:
            a_BA = sample_action(self.actor, h_BD, self.generator)[0]
        a = a_BA.float().cpu().numpy().astype(np.float32)
        return a if batched else a[0]

    @torch.no_grad()
    def act_with_info(self, obs: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, Any, Any]:
        """(action, u, logp, value) of a stochastic action, for the rollout buffer.

        Single obs: action/u of shape [2], logp/value floats; batched: [B, 2], [B], [B].
        """
        obs_t, batched = self._obs_tensors(obs)
        h_BD = self.encoder(obs_t)
        a_BA, u_BA, logp_B1 = sample_action(self.actor, h_BD, self.generator)
        v_B = self._value(h_BD)
        a, u = (x.float().cpu().numpy().astype(np.float32) for x in (a_BA, u_BA))
        logp, v = logp_B1[:, 0].float().cpu().numpy(), v_B.cpu().numpy()
        if batched:
            return a, u, logp, v
        return a[0], u[0], float(logp[0]), float(v[0])

    @torch.no_grad()
    def value(self, obs: Mapping[str, np.ndarray]) -> Any:
        """V(s): a float for one observation, a [B] array for a batch."""
        obs_t, batched = self._obs_tensors(obs)
        v = self._value(self.encoder(obs_t)).cpu().numpy()
        return v if batched else float(v[0])

    # ------------------------------------------------------------------ learning
    def compute_losses(self, batch: RolloutBatch, adv_mean: float = 0.0, adv_std: float = 1.0) -> PPOLosses:
        """Separate loss terms at the current parameters, from one encoding of the batch.

        Advantages are (A - adv_mean) / adv_std (the update passes rollout statistics).
        """
        cfg = self.config
        h_BD = self.encoder(batch.obs)
        mean_BA, log_std_BA = self.actor(h_BD)
        logp_B = _log_prob(mean_BA, log_std_BA, batch.u.to(mean_BA.dtype))[:, 0]
        adv_B = (batch.advantage - adv_mean) / adv_std
        loss_policy, ratio_B = clipped_surrogate(logp_B, batch.logp, adv_B, cfg.clip)
        loss_value = (self._value(h_BD) - batch.ret).pow(2).mean()
        entropy = squashed_entropy(mean_BA, log_std_BA, self.generator).mean()
        total = loss_policy + cfg.value_coef * loss_value - cfg.entropy_coef * entropy
        with torch.no_grad():
            log_ratio = logp_B - batch.logp
            stats = {
                "approx_kl": ((log_ratio.exp() - 1.0) - log_ratio).mean(),  # k3 estimator of KL(old||new)
                "clip_fraction": ((ratio_B - 1.0).abs() > cfg.clip).float().mean(),
            }
        return PPOLosses(loss_policy, loss_value, entropy, total, stats)

    def update(self, rollout: RolloutBuffer) -> dict[str, float]:
        """`epochs` shuffled passes of minibatch Adam steps on a finished rollout.

        Returns means over all minibatches of loss_policy, loss_value, entropy, loss_total,
        approx_kl, clip_fraction, grad_norm (pre-clip), plus explained_variance of the
        collection-time values w.r.t. the returns. Raises `NonFiniteLossError` on a NaN loss
        (before stepping, so the parameters stay finite).
        """
        cfg = self.config
        if not rollout.finished:
            raise RuntimeError("rollout is not finished: call rollout.finish(last_value)")
        adv = rollout.advantages.astype(np.float64)
        adv_mean, adv_std = 0.0, 1.0
        if cfg.normalize_advantages:  # once over the whole rollout, not per minibatch
            adv_mean, adv_std = float(adv.mean()), float(adv.std()) + 1e-8
        names = ("loss_policy", "loss_value", "entropy", "loss_total")
        history: list[Tensor] = []
        for _ in range(cfg.epochs):
            for batch in rollout.minibatches(cfg.minibatch_size, self.generator, self.device):
                losses = self.compute_losses(batch, adv_mean, adv_std)
                parts = (losses.policy, losses.value, losses.entropy, losses.total)
                terms = torch.stack([t.detach().float() for t in parts])
                if not bool(torch.isfinite(terms).all()):
                    for name, value in zip(names, terms.tolist()):
                        if not math.isfinite(value):
                            raise NonFiniteLossError(name, value)
                self.optimizer.zero_grad(set_to_none=True)
                losses.total.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(self.train_params, cfg.grad_clip)
                self.optimizer.step()
                extra = (losses.stats["approx_kl"], losses.stats["clip_fraction"], grad_norm.detach().float())
                history.append(torch.cat((terms, torch.stack(extra))))
        self.optimizer.zero_grad(set_to_none=True)
        self.num_updates += 1
        means = torch.stack(history).mean(0).tolist()
        out = dict(zip((*names, "approx_kl", "clip_fraction", "grad_norm"), means))
        out["explained_variance"] = explained_variance(rollout.values, rollout.returns)
        return out

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        """Config, models, optimiser and the agent's RNG (weights_only-loadable)."""
        return {
            "config": self.config.to_dict(),
            "num_updates": self.num_updates,
            "models": {name: m.state_dict() for name, m in self.modules().items()},
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        mods = self.modules()
        if set(state["models"]) != set(mods):
            raise ValueError(f"state has models {sorted(state['models'])}, agent has {sorted(mods)}")
        for name, m in mods.items():
            m.load_state_dict(state["models"][name])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])


def explained_variance(values_T: np.ndarray, returns_T: np.ndarray) -> float:
    """1 - Var(R - V) / Var(R); NaN when the returns have zero variance."""
    r = np.asarray(returns_T, dtype=np.float64)
    var_r = r.var()
    if var_r == 0.0:
        return float("nan")
    return float(1.0 - (r - np.asarray(values_T, dtype=np.float64)).var() / var_r)


__all__ = [
    "PPOAgent",
    "PPOConfig",
    "PPOLosses",
    "RolloutBatch",
    "RolloutBuffer",
    "clipped_surrogate",
    "compute_gae",
    "explained_variance",
    "squashed_entropy",
    "log_prob",
    "sample_action",
]
