"""Decision Transformer (Chen et al. 2021), the paper's baseline 5: a GPT-style causal
transformer over interleaved (return-to-go, state, action) tokens.

For a window of K steps the sequence is R_0, s_0, a_0, R_1, s_1, a_1, ..., 3K tokens. Each
token is a linear (R, a) or state embedding plus a learned embedding of the step's
timestep (shared by the three tokens of a step), then LayerNorm. A pre-norm (norm_first)
GELU `TransformerEncoder` with a causal mask runs over it, and a_t is predicted (tanh)
from the hidden at the token of s_t, which has seen R_0..R_t, s_0..s_t, a_0..a_{t-1}.

Left padding (mask False) is excluded from every attention: a real token attends only to
real tokens at or before it; a padded token attends only to itself, so every output stays
finite, and real outputs are exactly those of the unpadded window.

State embedding (`state_encoder`):
- "flat" (default; the baseline as the paper ran it saw the vector state without our
  encoder): features normalised as in the MST (positions / 20 m, velocities / 10 m/s,
  heading as sin, cos), multiplied by their masks, flattened with the masks, then
  Linear-ReLU-Linear.
- "mst": our `MultiStageTransformer` at width `embed_dim`, trained end to end.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from scenerep.envs.action import ACTION_DIM
from scenerep.models.mst import MultiStageTransformer, motion_features, motion_scale, route_features
from scenerep.scene.spaces import CANDIDATE_ROUTES, MOTION_HISTORY, MOTION_MASK, ROUTE_MASK, StateConfig

STATE_ENCODERS = ("flat", "mst")


class FlatStateEncoder(nn.Module):
    """Masked, normalised, flattened scene state -> [..., width] by a 2-layer MLP."""

    def __init__(self, state_cfg: StateConfig, width: int, hidden: int = 256,
                 pos_scale: float = 20.0, speed_scale: float = 10.0) -> None:
        super().__init__()
        n1 = state_cfg.n_neighbours + 1
        motion = n1 * state_cfg.history_steps
        routes = n1 * state_cfg.num_routes * state_cfg.route_points
        self.in_dim = motion * 7 + routes * 5  # 6 features + mask / 4 features + mask
        self.register_buffer("motion_scale", motion_scale(pos_scale, speed_scale), persistent=False)
        self.pos_scale = pos_scale
        self.mlp = nn.Sequential(nn.Linear(self.in_dim, hidden), nn.ReLU(), nn.Linear(hidden, width))

    def forward(self, obs: Mapping[str, Tensor]) -> Tensor:
        m = obs[MOTION_HISTORY]
        lead = m.shape[:-3]
        mm = obs[MOTION_MASK].to(m.dtype)[..., None]
        motion = motion_features(m, self.motion_scale) * mm
        r = obs[CANDIDATE_ROUTES]
        rm = obs[ROUTE_MASK].to(r.dtype)[..., None]
        routes = route_features(r, self.pos_scale) * rm
        x = torch.cat((motion.reshape(*lead, -1), mm.reshape(*lead, -1),
                       routes.reshape(*lead, -1), rm.reshape(*lead, -1)), -1)
        return self.mlp(x)


class DecisionTransformer(nn.Module):
    """(states, actions, rtg, timesteps, mask) windows [B, K, ...] -> predicted a_t [B, K, 2]."""

    def __init__(
        self,
        state_cfg: StateConfig,
        *,
        action_dim: int = ACTION_DIM,
        embed_dim: int = 128,
        layers: int = 3,
        heads: int = 1,
        dropout: float = 0.1,
        max_timestep: int = 1024,
        state_encoder: str = "flat",
        flat_hidden: int = 256,
        mst_heads: int = 2,
    ) -> None:
        super().__init__()
        if state_encoder not in STATE_ENCODERS:
            raise ValueError(f"unknown state_encoder {state_encoder!r}; choose from {STATE_ENCODERS}")
        if embed_dim % heads:
            raise ValueError(f"embed_dim {embed_dim} must be divisible by heads {heads}")
        self.embed_dim, self.heads, self.max_timestep = embed_dim, heads, max_timestep
        if state_encoder == "mst":
            self.embed_state: nn.Module = MultiStageTransformer(state_cfg, width=embed_dim, heads=mst_heads)
        else:
            self.embed_state = FlatStateEncoder(state_cfg, embed_dim, flat_hidden)
        self.embed_return = nn.Linear(1, embed_dim)
        self.embed_action = nn.Linear(action_dim, embed_dim)
        self.embed_timestep = nn.Embedding(max_timestep, embed_dim)
        self.embed_ln = nn.LayerNorm(embed_dim)
        self.drop = nn.Dropout(dropout)
        layer = nn.TransformerEncoderLayer(embed_dim, heads, 4 * embed_dim, dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, layers, norm=nn.LayerNorm(embed_dim),
                                                 enable_nested_tensor=False)
        self.predict_action = nn.Sequential(nn.Linear(embed_dim, action_dim), nn.Tanh())

    def attention_mask(self, mask_BK: Tensor) -> Tensor:
        """Bool [B*heads, 3K, 3K], True where attention is NOT allowed: causal, padding
        never attended, a padded token attends to itself only."""
        B, K = mask_BK.shape
        L = 3 * K
        valid_BL = mask_BK.repeat_interleave(3, dim=1)
        causal_LL = torch.ones(L, L, dtype=torch.bool, device=mask_BK.device).tril()
        eye_LL = torch.eye(L, dtype=torch.bool, device=mask_BK.device)
        allowed_BLL = (causal_LL & valid_BL[:, None, :]) | eye_LL
        return (~allowed_BLL).repeat_interleave(self.heads, dim=0)

    def forward(self, states: Mapping[str, Tensor], actions: Tensor, rtg: Tensor, timesteps: Tensor,
                mask: Tensor | None = None) -> Tensor:
        B, K = actions.shape[:2]
        if mask is None:
            mask = torch.ones(B, K, dtype=torch.bool, device=actions.device)
        time_BKD = self.embed_timestep(timesteps.clamp(0, self.max_timestep - 1))
        s_BKD = self.embed_state(states).to(time_BKD.dtype) + time_BKD
        r_BKD = self.embed_return(rtg) + time_BKD
        a_BKD = self.embed_action(actions) + time_BKD
        tokens_BLD = torch.stack((r_BKD, s_BKD, a_BKD), dim=2).reshape(B, 3 * K, self.embed_dim)
        x = self.drop(self.embed_ln(tokens_BLD))
        h_BLD = self.transformer(x, mask=self.attention_mask(mask.bool()))
        h_state_BKD = h_BLD.view(B, K, 3, self.embed_dim)[:, :, 1]
        return self.predict_action(h_state_BKD)


__all__ = ["DecisionTransformer", "FlatStateEncoder", "STATE_ENCODERS"]
