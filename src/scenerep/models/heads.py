"""SAC heads on the MST latent (Section III-C, Fig. 4): double Q critic and Gaussian actor.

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

    def __init__(self, latent_dim: int, action_dim: int = 2, hidden: tuple[int, ...] = (128, 32)) -> None:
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
        action_dim: int = 2,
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
        """Reparameterised a = tanh(u), u ~ N(mean, std); returns (a_BA, log_prob_B1).

        log pi(a|h) = log N(u; mean, std) - sum_j log(1 - tanh(u_j)^2), with the
        correction written stably as 2 (log 2 - u - softplus(-2u)).
        """
        mean_BA, log_std_BA = self(latent_BD)
        std_BA = log_std_BA.exp()
        eps_BA = torch.randn(mean_BA.shape, generator=generator, device=mean_BA.device, dtype=mean_BA.dtype)
        u_BA = mean_BA + std_BA * eps_BA
        log_normal_BA = -0.5 * eps_BA.pow(2) - log_std_BA - 0.5 * math.log(2 * math.pi)
        log_tanh_jac_BA = 2.0 * (math.log(2.0) - u_BA - F.softplus(-2.0 * u_BA))
        log_prob_B1 = (log_normal_BA - log_tanh_jac_BA).sum(-1, keepdim=True)
        return torch.tanh(u_BA), log_prob_B1

    def deterministic(self, latent_BD: Tensor) -> Tensor:
        """Test-time action tanh(mean)."""
        return torch.tanh(self(latent_BD)[0])
