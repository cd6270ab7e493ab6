"""SAC heads on the MST latent (Section III-C, Fig. 4): double Q critic and Gaussian actor,
and the tanh-Gaussian policy math that SAC and PPO share (one log-probability).

Sizes follow the authors' code: each Q head embeds the action (-> width), concatenates
it with the latent and runs an MLP (128 -> 32 -> 1); the actor runs 128 -> 32 -> mean
and log-std. The two Q heads are evaluated together as a two-member ensemble (batched
matmuls), which is mathematically two independent networks but half the kernel launches.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from scenerep.envs.action import ACTION_DIM

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class EnsembleLinear(nn.Module):
    """E independent linear layers applied as one batched matmul: [E, B, in] -> [E, B, out]."""

    def __init__(self, members: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)  # nn.Linear's default init, per member
        self.weight = nn.Parameter(torch.empty(members, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x_EBI: Tensor) -> Tensor:
        return torch.baddbmm(self.bias.to(x_EBI.dtype), x_EBI, self.weight.to(x_EBI.dtype))


class DoubleQHead(nn.Module):
    """Q_theta1, Q_theta2 (h, a): returns q_2B1 (member i is Q_theta_{i+1})."""

    def __init__(self, latent_dim: int, action_dim: int = ACTION_DIM, hidden: tuple[int, ...] = (128, 32)) -> None:
        super().__init__()
        self.action_embedding = EnsembleLinear(2, action_dim, latent_dim)
        dims = (2 * latent_dim, *hidden)
        self.hidden = nn.ModuleList(EnsembleLinear(2, i, o) for i, o in zip(dims[:-1], dims[1:]))
        self.out = EnsembleLinear(2, dims[-1], 1)

    def forward(self, latent_BD: Tensor, action_BA: Tensor) -> Tensor:
        a_2BD = F.relu(self.action_embedding(action_BA.to(latent_BD.dtype).expand(2, *action_BA.shape)))
        x = torch.cat((latent_BD.expand(2, *latent_BD.shape), a_2BD), -1)
        for layer in self.hidden:
            x = F.relu(layer(x))
        return self.out(x).float()


class GaussianActor(nn.Module):
    """pi_phi(a | h): diagonal Gaussian, tanh-squashed to [-1, 1]."""

    def __init__(
        self,
        latent_dim: int,
        action_dim: int = ACTION_DIM,
        hidden: tuple[int, ...] = (128, 32),
        log_std_min: float = -20.0,
        log_std_max: float = 2.0,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        d = latent_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        self.trunk = nn.Sequential(*layers)
        self.mean = nn.Linear(d, action_dim)
        self.log_std = nn.Linear(d, action_dim)
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max

    def forward(self, latent_BD: Tensor) -> tuple[Tensor, Tensor]:
        """(mean, log_std) of the pre-squash Gaussian; log_std clipped to [min, max]."""
        x = self.trunk(latent_BD)
        mean_BA = self.mean(x).float()
        log_std_BA = self.log_std(x).float().clamp(self.log_std_min, self.log_std_max)
        return mean_BA, log_std_BA

    def sample(
        self, latent_BD: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """Reparameterised a = tanh(u), u ~ N(mean, std); returns (a_BA, log_prob_B1) (SAC).

        log pi(a|h) = log N(u; mean, std) - sum_j log(1 - tanh(u_j)^2), the Gaussian term
        written with the noise eps = (u - mean) / std that drew u.
        """
        mean_BA, log_std_BA = self(latent_BD)
        std_BA = log_std_BA.exp()
        eps_BA = torch.randn(mean_BA.shape, generator=generator, device=mean_BA.device, dtype=mean_BA.dtype)
        u_BA = mean_BA + std_BA * eps_BA
        log_normal_BA = -0.5 * eps_BA.pow(2) - log_std_BA - _HALF_LOG_2PI
        log_prob_B1 = squashed_log_prob(log_normal_BA, u_BA)  # before tanh(u): the graph's order
        return torch.tanh(u_BA), log_prob_B1  # sets how backward sums u's gradients (bit-exact runs)

    def sample_pre_tanh(
        self, latent_BD: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """(a_BA, u_BA, logp_B1) (PPO): the same draw as `sample` for the same generator
        state, plus the pre-tanh u, with logp computed from u exactly as `log_prob`
        recomputes it in the update, so PPO's first-epoch ratio is 1 even where std is tiny
        next to |mean| (there the eps form of `sample` and the u form differ by float32
        cancellation in u - mean)."""
        mean_BA, log_std_BA = self(latent_BD)
        eps_BA = torch.randn(mean_BA.shape, generator=generator, device=mean_BA.device, dtype=mean_BA.dtype)
        u_BA = mean_BA + log_std_BA.exp() * eps_BA
        return torch.tanh(u_BA), u_BA, tanh_gaussian_log_prob(mean_BA, log_std_BA, u_BA)

    def log_prob(self, latent_BD: Tensor, u_BA: Tensor) -> Tensor:
        """log pi(a | h) of a = tanh(u) from a stored PRE-tanh sample u: [B, 1] (never
        through atanh of a saturated +-1)."""
        mean_BA, log_std_BA = self(latent_BD)
        return tanh_gaussian_log_prob(mean_BA, log_std_BA, u_BA.to(mean_BA.dtype))

    def deterministic(self, latent_BD: Tensor) -> Tensor:
        """Test-time action tanh(mean)."""
        return torch.tanh(self(latent_BD)[0])


def squashed_log_prob(log_normal_BA: Tensor, u_BA: Tensor) -> Tensor:
    """log pi(tanh(u)) from the Gaussian's per-dimension log density at u: subtracts
    sum_j log(1 - tanh(u_j)^2), written stably as 2 (log 2 - u - softplus(-2u)); [B, 1]."""
    log_tanh_jac_BA = 2.0 * (math.log(2.0) - u_BA - F.softplus(-2.0 * u_BA))
    return (log_normal_BA - log_tanh_jac_BA).sum(-1, keepdim=True)


def tanh_gaussian_log_prob(mean_BA: Tensor, log_std_BA: Tensor, u_BA: Tensor) -> Tensor:
    """log pi(tanh(u)) of the tanh-squashed N(mean, exp(log_std)) at pre-tanh u: [B, 1]."""
    z_BA = (u_BA - mean_BA) * torch.exp(-log_std_BA)
    log_normal_BA = -0.5 * z_BA.pow(2) - log_std_BA - _HALF_LOG_2PI
    return squashed_log_prob(log_normal_BA, u_BA)


def squashed_entropy(mean_BA: Tensor, log_std_BA: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """One-sample reparameterised estimate of the entropy of the SQUASHED policy,
    -log pi(tanh(u)), u ~ N(mean, std): [B, 1]. Unlike the pre-tanh Gaussian's entropy it
    falls when actions saturate at +-1, so an entropy bonus cannot buy entropy by inflating
    std (measured on `overtake` with PPO: with the Gaussian's entropy the std grew every
    update and the policy ended in bang-bang actions that never passed the slow car)."""
    eps_BA = torch.randn(mean_BA.shape, generator=generator, device=mean_BA.device, dtype=mean_BA.dtype)
    u_BA = mean_BA + log_std_BA.exp() * eps_BA
    return -tanh_gaussian_log_prob(mean_BA, log_std_BA, u_BA)
