"""PPO baseline (Schulman et al. 2017, clipped surrogate) with the SAC agent's hybrid action.

The action is the same 2-D tanh-squashed Gaussian as `SACAgent` (a = tanh(u),
u ~ N(mean, std), in [-1, 1]^2: dim 0 target speed, dim 1 lane-change bins; the env
maps it). The policy head is `GaussianActor`; the rollout (`scenerep.data.rollout`) stores
the PRE-tanh sample u so the log-prob of a stored action is recomputed exactly from u
(`GaussianActor.log_prob`), never through atanh of a saturated +-1.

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
  fresh reparameterised u' ~ N(mean, std) of the CURRENT policy (`heads.squashed_entropy`).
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
from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor, nn

from scenerep.agents.common import NonFiniteLossError
from scenerep.config import FRACTION, ONE_OR_MORE, POSITIVE, ZERO_OR_MORE, DictConfig, Range
from scenerep.data.rollout import RolloutBatch, RolloutBuffer
from scenerep.envs.action import ACTION_DIM
from scenerep.models.heads import GaussianActor, squashed_entropy, tanh_gaussian_log_prob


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

    LIMITS: ClassVar[dict[str, Range]] = {
        **dict.fromkeys(("rollout_steps", "epochs", "minibatch_size", "latent_dim", "encoder_width", "cnn_channels"),
                        ONE_OR_MORE),
        **dict.fromkeys(("lr", "grad_clip"), POSITIVE),
        **dict.fromkeys(("entropy_coef", "value_coef"), ZERO_OR_MORE),
        **dict.fromkeys(("gamma", "gae_lambda"), FRACTION),
        "clip": Range(0, 1, low_open=True, high_open=True),
        "log_std_min": Range(), "log_std_max": Range(),
    }
    """Valid range of each number field (checked on construction, and by the CLI's options)."""

    def __post_init__(self) -> None:
        self.cnn_channels = tuple(self.cnn_channels)
        self.check_fields()
        if len(self.cnn_channels) != 4:
            raise ValueError(f"cnn_channels must be 4 positive channel counts, got {self.cnn_channels}")
        if not self.log_std_min < self.log_std_max:
            raise ValueError(f"log_std_min ({self.log_std_min}) must be < log_std_max ({self.log_std_max})")


# ---------------------------------------------------------------------- policy loss
def clipped_surrogate(
    logp_new_B: Tensor, logp_old_B: Tensor, adv_B: Tensor, clip: float
) -> tuple[Tensor, Tensor]:
    """PPO-clip policy loss -mean(min(r A, clip(r, 1-clip, 1+clip) A)) and the ratio r."""
    ratio_B = torch.exp(logp_new_B - logp_old_B)
    surrogate_B = torch.minimum(ratio_B * adv_B, ratio_B.clamp(1.0 - clip, 1.0 + clip) * adv_B)
    return -surrogate_B.mean(), ratio_B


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
            a_BA = self.actor.sample_pre_tanh(h_BD, self.generator)[0]
        a = a_BA.float().cpu().numpy().astype(np.float32)
        return a if batched else a[0]

    @torch.no_grad()
    def act_with_info(self, obs: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, Any, Any]:
        """(action, u, logp, value) of a stochastic action, for the rollout buffer.

        Single obs: action/u of shape [2], logp/value floats; batched: [B, 2], [B], [B].
        """
        obs_t, batched = self._obs_tensors(obs)
        h_BD = self.encoder(obs_t)
        a_BA, u_BA, logp_B1 = self.actor.sample_pre_tanh(h_BD, self.generator)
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
        logp_B = tanh_gaussian_log_prob(mean_BA, log_std_BA, batch.u.to(mean_BA.dtype))[:, 0]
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
        self.load_policy_state_dict(state)
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])

    def policy_state_dict(self) -> dict[str, Any]:
        """What acting needs (encoder, policy and value heads, config): a run's compact
        policy file, without optimiser or RNG."""
        return {"config": self.config.to_dict(), "models": {name: m.state_dict() for name, m in self.modules().items()}}

    def load_policy_state_dict(self, state: Mapping[str, Any]) -> None:
        """Load `policy_state_dict()` (the optimiser keeps its fresh state)."""
        mods = self.modules()
        if set(state["models"]) != set(mods):
            raise ValueError(f"state has models {sorted(state['models'])}, agent has {sorted(mods)}")
        for name, m in mods.items():
            m.load_state_dict(state["models"][name])


def explained_variance(values_T: np.ndarray, returns_T: np.ndarray) -> float:
    """1 - Var(R - V) / Var(R); NaN when the returns have zero variance."""
    r = np.asarray(returns_T, dtype=np.float64)
    var_r = r.var()
    if var_r == 0.0:
        return float("nan")
    return float(1.0 - (r - np.asarray(values_T, dtype=np.float64)).var() / var_r)


__all__ = ["PPOAgent", "PPOConfig", "PPOLosses", "clipped_surrogate", "explained_variance"]
