"""Recurrent scene encoder of the SAC baseline (paper baseline 2, "SAC"): an LSTM over each
vehicle's `motion_history`, aggregated across vehicles, instead of the MST.

- Every vehicle's history (the ego's too) runs through ONE shared LSTM over its valid
  steps only. Histories are zero-padded at the front; the valid steps are moved to the
  front and packed, so the padding never enters the recurrence and the token is the
  hidden state after the last real step.
- A learned ego/neighbour type embedding is added to each token.
- Aggregation across agents: masked max-pool over the neighbour tokens (permutation
  invariant, padding-invariant; no neighbour -> zeros), concatenated with the ego token.
- The ego's candidate routes, flattened with their mask, enter through one linear layer:
  the baseline sees the same state as the MST, only without attention over it.
- An MLP maps [ego, pooled neighbours, ego routes] to the latent h [..., width].

Inputs are normalised as in the MST (positions / pos_scale, speeds / speed_scale,
headings as sin/cos). Any leading batch dims are accepted.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn
from torch.nn.utils.rnn import pack_padded_sequence

from scenerep.models.mst import motion_features, motion_scale
from scenerep.scene.spaces import CANDIDATE_ROUTES, MOTION_HISTORY, MOTION_MASK, ROUTE_MASK, StateConfig


class RecurrentSceneEncoder(nn.Module):
    """Scene-state dict (any leading dims) -> latent [..., width] via a shared LSTM."""

    def __init__(self, state_cfg: StateConfig, *, width: int = 64, hidden: int = 256,
                 pos_scale: float = 20.0, speed_scale: float = 10.0) -> None:
        super().__init__()
        self.state_cfg = state_cfg
        self.width = width
        self.pos_scale = pos_scale
        self.register_buffer("motion_scale", motion_scale(pos_scale, speed_scale), persistent=False)
        self.lstm = nn.LSTM(6, hidden, batch_first=True)
        self.type_embedding = nn.Embedding(2, hidden)  # 0 ego, 1 neighbour
        route_in = state_cfg.num_routes * state_cfg.route_points * 5  # x, y, sin, cos, valid
        self.route_proj = nn.Linear(route_in, hidden)
        self.head = nn.Sequential(nn.Linear(3 * hidden, hidden), nn.ReLU(), nn.Linear(hidden, width),
                                  nn.LayerNorm(width))

    def forward(self, obs: Mapping[str, Tensor]) -> Tensor:
        motion = obs[MOTION_HISTORY]
        lead = motion.shape[:-3]
        N, T = motion.shape[-3:-1]
        m_STF = motion_features(motion.reshape(-1, T, 5).float(), self.motion_scale)
        valid_ST = obs[MOTION_MASK].reshape(-1, T).bool()
        lengths_S = valid_ST.sum(-1)
        # Move valid steps to the front (stable order), so packing skips the padding.
        order_ST = torch.argsort((~valid_ST).to(torch.int8), dim=-1, stable=True)
        m_STF = torch.take_along_dim(m_STF, order_ST[..., None], dim=1)
        packed = pack_padded_sequence(m_STF, lengths_S.clamp(min=1).cpu(), batch_first=True, enforce_sorted=False)
        _, (h_1SH, _) = self.lstm(packed)
        seen_S = lengths_S > 0
        tok_SH = h_1SH[0] * seen_S[:, None].to(h_1SH.dtype)
        tok_BNH = tok_SH.view(-1, N, tok_SH.shape[-1])
        types = torch.ones(N, dtype=torch.long, device=motion.device)
        types[0] = 0
        tok_BNH = tok_BNH + self.type_embedding(types)[None] * seen_S.view(-1, N, 1).to(tok_BNH.dtype)
        ego_BH = tok_BNH[:, 0]
        nb_valid_BN1 = seen_S.view(-1, N)[:, 1:, None]
        if N > 1:
            masked = tok_BNH[:, 1:].masked_fill(~nb_valid_BN1, float("-inf"))
            pooled_BH = masked.amax(1)
            pooled_BH = torch.where(nb_valid_BN1.any(1), pooled_BH, torch.zeros_like(pooled_BH))
        else:
            pooled_BH = torch.zeros_like(ego_BH)
        routes = obs[CANDIDATE_ROUTES].reshape(-1, *obs[CANDIDATE_ROUTES].shape[-4:])[:, 0].float()  # ego [B, K, P, 3]
        rvalid = obs[ROUTE_MASK].reshape(-1, *obs[ROUTE_MASK].shape[-3:])[:, 0].float()  # [B, K, P]
        rx, ry, rpsi = routes.unbind(-1)
        r_feat = torch.stack((rx / self.pos_scale, ry / self.pos_scale, torch.sin(rpsi) * rvalid,
                              torch.cos(rpsi) * rvalid, rvalid), -1)
        route_BH = torch.relu(self.route_proj(r_feat.flatten(1)))
        h_BD = self.head(torch.cat((ego_BH, pooled_BH, route_BH), -1))
        return h_BD.view(*lead, self.width)
