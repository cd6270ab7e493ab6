"""Sequential Latent Transformer (SLT), Section III-D, Eq. 12-14: the auxiliary task.

Given the latents of an augmented window h_t..h_{t+T_f-1} = Phi(upsilon(s)) and the
actions a_t..a_{t+T_f-1}, a causal Transformer decoder (the transition model T) predicts
h'_{t+1}..h'_{t+T_f}. Both the prediction and the target latents of a second augmented
view are projected by the MLP Theta; the prediction also by the linear predictor P:

    z_hat = P(Theta(h'_hat)),   z = sg(Theta(Phi(upsilon'(s_{t+1..t+T_f})))),
    L_glb = mean over valid (sample, step) of  -cos(z_hat, z)         (Eq. 14)

Teacher forcing: token i of the decoder is [h_{t+i}, embed(a_{t+i})] built from the
*encoded* latent of the real state s_{t+i}, not from the model's own previous prediction.
Why: Eq. 13 conditions h'_{t+k} on h_{<t+k}, the encoder's latents, and Algorithm 1 computes
h_hat' = T(h, a) with h = Phi(s); it is one parallel causal pass (not T_f sequential
ones), it sends the similarity gradient into the encoder at every window state, and no
prediction error compounds early in training. The SLT is auxiliary only (never rolled out
open-loop), so training for open-loop rollouts would buy nothing.

Other choices where the paper is silent: one pre-LayerNorm decoder block (causal
self-attention + feed-forward, residuals) like the authors' single causal layer, with a
learned step embedding (order inside the horizon; the MST itself has none); Theta is
Linear-ReLU-Linear with hidden `projector_hidden` (authors: 2 x width); P is one Linear.

Optional (`projector_batchnorm`, off by default as in the paper and the authors' code):
SimSiam's BatchNorm after both projector layers. Without it the targets z share one
dominant direction (the latents of different states are alike early on), so -cos is
near -1 from the first updates whatever the encoder carries about the future; batch
normalisation takes that common part out, leaving the per-state variation to be predicted.
`target_spread` (logged as `slt_z_std`) measures which regime a run is in. The agent's
other option against it (`slt_target="momentum"`, SPR / BYOL) takes the targets from the
Polyak-averaged target encoder and a momentum copy of Theta, passed to `loss`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from scenerep.envs.action import ACTION_DIM


class TransitionModel(nn.Module):
    """Causal Transformer decoder over tokens [h_{t+i}, embed(a_{t+i})] -> h'_{t+i+1}."""

    def __init__(self, latent_dim: int, action_dim: int, horizon: int, heads: int = 2) -> None:
        super().__init__()
        self.horizon = horizon
        self.action_embedding = nn.Sequential(nn.Linear(action_dim, latent_dim), nn.ReLU())
        self.token = nn.Linear(2 * latent_dim, latent_dim)
        self.step_embedding = nn.Parameter(torch.zeros(max(horizon, 1), latent_dim))
        self.norm_attn = nn.LayerNorm(latent_dim)
        self.attention = nn.MultiheadAttention(latent_dim, heads, batch_first=True)
        self.norm_ff = nn.LayerNorm(latent_dim)
        self.feed_forward = nn.Sequential(
            nn.Linear(latent_dim, 2 * latent_dim), nn.ReLU(), nn.Linear(2 * latent_dim, latent_dim)
        )
        self.norm_out = nn.LayerNorm(latent_dim)
        self.head = nn.Linear(latent_dim, latent_dim)
        nn.init.normal_(self.step_embedding, std=0.02)

    def forward(self, latents_BTD: Tensor, actions_BTA: Tensor) -> Tensor:
        """Teacher-forced: out[:, i] = h'_{t+i+1} from tokens 0..i (causal mask)."""
        T = latents_BTD.shape[1]
        x_BTD = self.token(torch.cat((latents_BTD, self.action_embedding(actions_BTA)), -1))
        x_BTD = x_BTD + self.step_embedding[:T]
        causal_TT = torch.ones(T, T, dtype=torch.bool, device=x_BTD.device).triu(1)  # True = blocked
        y = self.norm_attn(x_BTD)
        x_BTD = x_BTD + self.attention(y, y, y, attn_mask=causal_TT, need_weights=False)[0]
        x_BTD = x_BTD + self.feed_forward(self.norm_ff(x_BTD))
        return self.head(self.norm_out(x_BTD))


class Projector(nn.Sequential):
    """Theta: Linear-ReLU-Linear over the last dimension, with optional BatchNorm after each
    Linear (SimSiam); any leading dimensions are flattened for the batch statistics.
    Without BatchNorm its parameter names are those of the plain Sequential earlier
    checkpoints hold."""

    def __init__(self, latent_dim: int, hidden: int, batchnorm: bool = False) -> None:
        if batchnorm:
            super().__init__(nn.Linear(latent_dim, hidden), nn.BatchNorm1d(hidden), nn.ReLU(),
                             nn.Linear(hidden, latent_dim), nn.BatchNorm1d(latent_dim))
        else:
            super().__init__(nn.Linear(latent_dim, hidden), nn.ReLU(), nn.Linear(hidden, latent_dim))

    def forward(self, h_XD: Tensor) -> Tensor:
        return super().forward(h_XD.reshape(-1, h_XD.shape[-1])).reshape(*h_XD.shape[:-1], -1)


class SequentialLatentTransformer(nn.Module):
    """Transition model T, projector Theta and predictor P, with the similarity loss."""

    def __init__(
        self,
        latent_dim: int,
        action_dim: int = ACTION_DIM,
        horizon: int = 3,
        heads: int = 2,
        projector_hidden: int = 128,
        projector_batchnorm: bool = False,
    ) -> None:
        super().__init__()
        if horizon < 1:
            raise ValueError(f"SLT horizon must be >= 1, got {horizon}")
        self.horizon = horizon
        self.transition_model = TransitionModel(latent_dim, action_dim, horizon, heads)
        self.projector = Projector(latent_dim, projector_hidden, projector_batchnorm)
        self.predictor = nn.Linear(latent_dim, latent_dim)

    def loss(
        self,
        latents_BTD: Tensor,
        actions_BTA: Tensor,
        target_latents_BTD: Tensor,
        valid_BT: Tensor,
        return_spread: bool = False,
        target_projector: nn.Module | None = None,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """L_glb (Eq. 14) averaged over valid horizon steps (and, with `return_spread`,
        the `target_spread` of this batch's targets, from the same projection).

        latents_BTD: h_t..h_{t+T_f-1} of view 1 (with gradient, into the encoder);
        actions_BTA: a_t..a_{t+T_f-1}; target_latents_BTD: h_{t+1}..h_{t+T_f} of view 2
        (gradient stopped here); valid_BT: whether s_{t+1+i} is inside the episode.
        Steps past the episode end are masked out; an all-masked batch gives 0.
        `target_projector` projects the targets instead of Theta (a momentum copy of it).
        """
        predicted_BTD = self.transition_model(latents_BTD, actions_BTA)  # h_hat'_{t+1..t+T_f}
        z_hat_BTD = self.predictor(self.projector(predicted_BTD))  # z_hat = P(Theta(h_hat'))
        with torch.no_grad():
            z_BTD = (target_projector or self.projector)(target_latents_BTD.detach())  # z = sg(Theta(h'))
        neg_cos_BT = -F.cosine_similarity(z_hat_BTD, z_BTD, dim=-1)
        valid = valid_BT.to(neg_cos_BT.dtype)
        loss = (neg_cos_BT * valid).sum() / valid.sum().clamp_min(1.0)
        return (loss, _unit_spread(z_BTD)) if return_spread else loss

    @torch.no_grad()
    def target_spread(self, target_latents_BTD: Tensor) -> Tensor:
        """Spread of the unit-normalised targets z / |z| across the batch: the mean over
        dimensions of each dimension's standard deviation (SimSiam's collapse measure).

        About 1/sqrt(D) when the targets point in varied directions, 0 when Theta maps
        every state to one direction: a collapsed target makes -cos reach -1 without the
        encoder having to carry any information about the future, so logging it tells a
        solved prediction task from a trivial one.
        """
        return _unit_spread(self.projector(target_latents_BTD.detach()))


def _unit_spread(z_XD: Tensor) -> Tensor:
    z_ND = F.normalize(z_XD.detach().reshape(-1, z_XD.shape[-1]).float(), dim=-1)
    return z_ND.std(dim=0, correction=0).mean()
