"""Multi-stage Transformer (MST), Section III-B, Eq. 3-8: scene state s_t -> latent h_t.

Four levels, every attention masked (padding is masked, never zero-imputed):

1. Dynamic level. `Trans^M_T` (Eq. 3): temporal self-attention over each vehicle's
   motion history, max-pool over *valid* steps only, MLP -> motion token D_M^i.
   `Trans^P_T` (Eq. 4): temporal self-attention over each candidate route's waypoints,
   max-pool over valid waypoints, concat a learned ego/neighbour type embedding, MLP ->
   one token d_k^{i,j} per route.
2. Cross-modality level (Eq. 6): each neighbour's motion token queries its own route
   tokens; C^i = MLP(MHA(D_M^i, D_K^i)) + D_M^i.
3. Aggregation level (Eq. 7): Ag = MLP(MHA(D_M^ego, [D_M^ego, C^1..C^n])) over valid
   vehicles (the ego key is always valid).
4. Output level (Eq. 8): h = MLP(MHA(Ag, D_K^ego)) + Ag.

A query whose keys are all masked (a neighbour or the ego with no valid route) gets no
attention term: its output is exactly the residual. There is no position embedding
(paper: the inputs carry dense positional relations themselves).

Choices where the paper is silent (documented here once):
- Normalisation inside the model: positions / `pos_scale` (20 m), velocities /
  `speed_scale` (10 m/s), headings as (sin, cos) so the wrap at +-pi is continuous.
- MHA projects the normalised features directly (Eq. 1: Q W^Q, K W^K, V W^V); no
  separate input embedding, which would only compose two linear maps.
- "MLP" = ReLU on the attention output (the authors' attention+ReLU blocks), then
  Linear-ReLU-Linear. Route tokens are max-pooled over valid waypoints (authors' code).
- The type embedding (ego = 0, neighbour = 1) has width `type_embedding_dim` (16).

Ablations: `use_ego_routes=False` drops the output level (paper's "Ego"), and
`use_routes=False` drops everything built from candidate routes (paper's "N"): route
encoder, cross-modality level and output level, so those parameters do not exist.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from scenerep.scene.spaces import (
    CANDIDATE_ROUTES,
    MOTION_HISTORY,
    MOTION_MASK,
    ROUTE_MASK,
    StateConfig,
)

MOTION_FEATURES = 6  # x, y, vx, vy, sin(heading), cos(heading)
ROUTE_FEATURES = 4  # x, y, sin(heading), cos(heading)


def motion_scale(pos_scale: float, speed_scale: float) -> Tensor:
    """Per-feature factors of (x, y, vx, vy): 1 / pos_scale, 1 / speed_scale."""
    return torch.tensor([1 / pos_scale, 1 / pos_scale, 1 / speed_scale, 1 / speed_scale])


def motion_features(motion_F5: Tensor, scale_4: Tensor) -> Tensor:
    """(x, y, vx, vy, heading) [..., 5] -> (x, y, vx, vy scaled, sin, cos) [..., 6]: the
    normalisation every encoder of the vector state applies inside the network."""
    heading = motion_F5[..., 4:5]
    return torch.cat((motion_F5[..., :4] * scale_4, torch.sin(heading), torch.cos(heading)), -1)


def route_features(routes_F3: Tensor, pos_scale: float) -> Tensor:
    """(x, y, heading) [..., 3] -> (x / pos_scale, y / pos_scale, sin, cos) [..., 4]."""
    heading = routes_F3[..., 2:3]
    return torch.cat((routes_F3[..., :2] * (1.0 / pos_scale), torch.sin(heading), torch.cos(heading)), -1)


def _mlp(in_dim: int, width: int, leading_relu: bool = True) -> nn.Sequential:
    """ReLU on the attention output, then Linear-ReLU-Linear (the paper's MLP)."""
    layers = [nn.ReLU()] if leading_relu else []
    return nn.Sequential(*layers, nn.Linear(in_dim, width), nn.ReLU(), nn.Linear(width, width))


class TemporalAttention(nn.Module):
    """MHA(X, X, X, M) along a short time/waypoint axis, then max-pool over valid steps.

    The parameters are those of standard multi-head attention on the normalised input
    features X (Eq. 1-2): per head h, q = X Wq_h^T + bq_h, k = X Wk_h^T, v = X Wv_h^T + bv_h,
    and the output projection Wo. Because X is low-dimensional (F = 4..6 << d), it is
    evaluated in an exactly equivalent composed form:

        q_t . k_u / sqrt(d_k) = (x_t A_h + c_h) . x_u  + (terms constant over keys u),
            A_h = Wq_h^T Wk_h / sqrt(d_k),  c_h = bq_h Wk_h / sqrt(d_k)
        (softmax over keys ignores per-query constants, so a key bias would be dead: none)
        sum_h (sum_u w_h(t,u) v_u) Wo_h^T + bo = sum_h (w_h X)_t B_h + b',
            B_h = Wv_h^T Wo_h^T,  b' = bo + sum_h bv_h Wo_h^T   (rows of w sum to 1)

    so scores contract over F instead of d_k and no [tokens, 3d] tensor is ever built
    (measured several times faster than `F.scaled_dot_product_attention` here, whose CPU
    kernel is slow for many length-10 sequences). Weights come out for free. A sequence
    with no valid step pools to zeros (and is masked out by every later level).
    """

    def __init__(self, in_dim: int, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = width // heads
        self.in_dim = in_dim
        self.q_proj = nn.Linear(in_dim, width)
        self.k_proj = nn.Linear(in_dim, width, bias=False)
        self.v_proj = nn.Linear(in_dim, width)
        self.out_proj = nn.Linear(width, width)

    def composed(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """A [F, H*F], c [H*F], B [H*F, D], b' [D] of the composed form (see class doc)."""
        H, Dh, Fi = self.heads, self.head_dim, self.in_dim
        scale = 1.0 / math.sqrt(Dh)
        wq_HDF = self.q_proj.weight.view(H, Dh, Fi)
        wk_HDF = self.k_proj.weight.view(H, Dh, Fi)
        wv_HDF = self.v_proj.weight.view(H, Dh, Fi)
        wo_HED = self.out_proj.weight.view(-1, H, Dh).transpose(0, 1)  # [H, D, Dh]
        a_HFF = torch.matmul(wq_HDF.transpose(1, 2), wk_HDF) * scale
        c_HF = torch.matmul(self.q_proj.bias.view(H, 1, Dh), wk_HDF).view(H, Fi) * scale
        b_HFD = torch.matmul(wv_HDF.transpose(1, 2), wo_HED.transpose(1, 2))
        bias_D = self.out_proj.bias + torch.matmul(wo_HED, self.v_proj.bias.view(H, Dh, 1)).sum(0).view(-1)
        a_FHF = a_HFF.permute(1, 0, 2).reshape(Fi, H * Fi)
        return a_FHF, c_HF.reshape(H * Fi), b_HFD.reshape(H * Fi, -1), bias_D

    def forward(
        self, x_STF: Tensor, valid_ST: Tensor, need_weights: bool = False
    ) -> tuple[Tensor, Tensor | None]:
        S, T, Fi = x_STF.shape
        H = self.heads
        a_FG, c_G, b_GD, bias_D = self.composed()  # G = H * F
        any_S = valid_ST.any(-1)
        # Additive mask (0 / -inf) on invalid steps, used for the keys and for the pooling.
        # A fully masked sequence keeps every (zero) step so all stays finite; its pooled
        # token is zeroed below. (Additive masks: `masked_fill` with a broadcast mask
        # measured ~10x slower on CPU here.)
        keep_ST1 = (valid_ST | ~any_S[:, None])[..., None]
        mask_ST1 = torch.zeros_like(keep_ST1, dtype=x_STF.dtype).masked_fill(~keep_ST1, float("-inf"))
        # Queries of every head in one matmul: rows (t, h) of [S, T*H, F].
        qa_SXF = torch.addmm(c_G, x_STF.reshape(S * T, Fi), a_FG).view(S, T * H, Fi)
        # scores[s, key u, (t, h)]; keys on dim 1 because softmax over a strided middle dim
        # measured ~10x faster on CPU than over a last dim of size 10.
        scores_SUX = torch.baddbmm(mask_ST1, x_STF, qa_SXF.transpose(1, 2))
        w_SUX = scores_SUX.softmax(1)
        u_SXF = torch.bmm(w_SUX.transpose(1, 2), x_STF)  # (w_h X)_t for every head: [S, T, H*F] in memory
        out_ND = torch.mm(u_SXF.view(S * T, H * Fi), b_GD)
        # MaxPool over valid steps only; the output bias is constant over steps, so it is
        # added after pooling (same result, one pass less over [S, T, D]). (`max(1).values`
        # has a cheaper backward, 1.03-1.14x on the encoder, but it moves the seeded
        # numerics enough to flip a learning test by one episode: not kept.)
        pooled_SD = (out_ND.view(S, T, -1) + mask_ST1.to(out_ND.dtype)).amax(1) + bias_D
        pooled_SD = pooled_SD * any_S[:, None].to(pooled_SD.dtype)
        weights = w_SUX.view(S, T, T, H).permute(0, 3, 2, 1) if need_weights else None  # [S, H, Tq, Tk]
        return pooled_SD, weights


class QueryAttention(nn.Module):
    """MHA with one query token per set: softmax(q k^T / sqrt(d_k), M) v, then W^O.

    Returns (output, weights [S, H, L], has_key [S]). Where no key is valid the output
    is zero and the weights are zero, so `out * has_key + residual` equals the residual.
    """

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = width // heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)

    def forward(self, query_SD: Tensor, keys_SLD: Tensor, valid_SL: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        S, L, D = keys_SLD.shape
        H, Dh = self.heads, self.head_dim
        q_S1HD = self.q(query_SD).view(S, 1, H, Dh)
        k_SLHD, v_SLHD = self.kv(keys_SLD).view(S, L, 2, H, Dh).unbind(2)
        # A handful of keys per query: elementwise products beat batched matmuls here.
        scores_SLH = (q_S1HD * k_SLHD).sum(-1) / math.sqrt(Dh)
        has_key_S = valid_SL.any(-1)
        keep_SL1 = (valid_SL | ~has_key_S[:, None])[..., None]
        mask_SL1 = torch.zeros_like(keep_SL1, dtype=scores_SLH.dtype).masked_fill(~keep_SL1, float("-inf"))
        weights_SLH = (scores_SLH + mask_SL1).softmax(1)
        weights_SLH = weights_SLH * has_key_S[:, None, None].to(weights_SLH.dtype)
        o_SD = (weights_SLH[..., None] * v_SLHD).sum(1).reshape(S, D)
        return self.out(o_SD), weights_SLH.transpose(1, 2), has_key_S


class MultiStageTransformer(nn.Module):
    """Phi_MST: scene-state dict (batched, any leading dims) -> latent h [..., width].

    `forward(obs, return_attention=True)` also returns a dict of attention weights:
    `motion` [..., n+1, H, T_h, T_h], `route` [..., R, N_k, H, T_K, T_K] (R = n+1, or n
    without the output level), `cross` [..., n, H, N_k], `aggregation` [..., H, n+1],
    `output` [..., H, N_k]; levels that are ablated are absent.
    """

    def __init__(
        self,
        state_cfg: StateConfig | None = None,
        *,
        width: int = 64,
        heads: int = 2,
        use_routes: bool = True,
        use_ego_routes: bool = True,
        type_embedding_dim: int = 16,
        pos_scale: float = 20.0,
        speed_scale: float = 10.0,
    ) -> None:
        super().__init__()
        if width % heads != 0:
            raise ValueError(f"width {width} must be divisible by heads {heads}")
        self.state_cfg = state_cfg or StateConfig()
        self.width = width
        self.heads = heads
        self.use_routes = use_routes
        self.use_ego_routes = use_ego_routes and use_routes
        self.pos_scale = pos_scale
        self.speed_scale = speed_scale
        self.register_buffer("motion_scale", motion_scale(pos_scale, speed_scale), persistent=False)

        # Level 1: dynamic level.
        self.motion_attention = TemporalAttention(MOTION_FEATURES, width, heads)
        self.motion_mlp = _mlp(width, width)
        if self.use_routes:
            self.route_attention = TemporalAttention(ROUTE_FEATURES, width, heads)
            self.type_embedding = nn.Embedding(2, type_embedding_dim)  # 0 ego, 1 neighbour
            self.route_mlp = _mlp(width + type_embedding_dim, width, leading_relu=False)
            # Level 2: cross-modality level (neighbours only).
            self.cross_attention = QueryAttention(width, heads)
            self.cross_mlp = _mlp(width, width)
        # Level 3: aggregation level.
        self.aggregation_attention = QueryAttention(width, heads)
        self.aggregation_mlp = _mlp(width, width)
        # Level 4: output level.
        if self.use_ego_routes:
            self.output_attention = QueryAttention(width, heads)
            self.output_mlp = _mlp(width, width)
        # Our addition: a LayerNorm on h_t. The SLT's cosine loss is blind to the latent's
        # scale, and without it the latent's norm grew to ~85 in a few thousand updates,
        # swamping the action input of the Q heads (Q then ignored the action).
        self.latent_norm = nn.LayerNorm(width)

    @property
    def features_dim(self) -> int:
        """Latent width (the SB3 `BaseFeaturesExtractor` attribute)."""
        return self.width

    def _motion_features(self, motion_BNTF: Tensor) -> Tensor:
        return motion_features(motion_BNTF, self.motion_scale)

    def _route_features(self, routes_BRKPF: Tensor) -> Tensor:
        return route_features(routes_BRKPF, self.pos_scale)

    def forward(
        self, obs: Mapping[str, Tensor], return_attention: bool = False
    ) -> Tensor | tuple[Tensor, dict[str, Tensor]]:
        motion = obs[MOTION_HISTORY]
        lead = motion.shape[:-3]
        N1, T = motion.shape[-3], motion.shape[-2]
        B = math.prod(lead)
        D = self.width
        attn: dict[str, Tensor] = {}

        # ---- Level 1a: motion tokens D_M^i = MLP(MaxPool(MHA(M^i, M^i_M))) -------------
        motion_BNTF = motion.reshape(B, N1, T, motion.shape[-1])
        motion_valid_BNT = obs[MOTION_MASK].reshape(B, N1, T).bool()
        pooled, w = self.motion_attention(
            self._motion_features(motion_BNTF).view(B * N1, T, MOTION_FEATURES),
            motion_valid_BNT.view(B * N1, T),
            return_attention,
        )
        motion_tok_BND = self.motion_mlp(pooled).view(B, N1, D)
        vehicle_valid_BN = motion_valid_BNT.any(-1)
        if w is not None:
            attn["motion"] = w.view(*lead, N1, self.heads, T, T)

        if self.use_routes:
            # ---- Level 1b: route tokens d_k = MLP(concat(MaxPool(MHA(k, M_k)), Emb)) ----
            routes = obs[CANDIDATE_ROUTES]
            K, P = routes.shape[-3], routes.shape[-2]
            routes_BNKPF = routes.reshape(B, N1, K, P, routes.shape[-1])
            route_valid_BNKP = obs[ROUTE_MASK].reshape(B, N1, K, P).bool()
            r0 = 0 if self.use_ego_routes else 1  # without the output level ego routes are unused
            R = N1 - r0
            if R > 0:
                pooled, w = self.route_attention(
                    self._route_features(routes_BNKPF[:, r0:]).reshape(B * R * K, P, ROUTE_FEATURES),
                    route_valid_BNKP[:, r0:].reshape(B * R * K, P),
                    return_attention,
                )
                vehicle_type_R = torch.ones(R, dtype=torch.long, device=motion.device)
                if r0 == 0:
                    vehicle_type_R[0] = 0
                emb_BRKE = self.type_embedding(vehicle_type_R)[None, :, None, :].expand(B, R, K, -1)
                route_in = torch.cat((F.relu(pooled.view(B, R, K, D)), emb_BRKE.to(pooled.dtype)), -1)
                route_tok_BRKD = self.route_mlp(route_in)
                route_valid_BRK = route_valid_BNKP[:, r0:].any(-1)
                if w is not None:
                    attn["route"] = w.view(*lead, R, K, self.heads, P, P)

            # ---- Level 2: C^i = MLP(MHA(D_M^i, D_K^i, M_k^i)) + D_M^i, neighbours i=1..n ---
            n = N1 - 1
            if n > 0:
                nb_route_tok = route_tok_BRKD[:, 1 - r0 :]  # [B, n, K, D]
                nb_route_valid = route_valid_BRK[:, 1 - r0 :]
                cross, w, has_key = self.cross_attention(
                    motion_tok_BND[:, 1:].reshape(B * n, D),
                    nb_route_tok.reshape(B * n, K, D),
                    nb_route_valid.reshape(B * n, K),
                )
                cross = self.cross_mlp(cross) * has_key[:, None].to(cross.dtype)
                neighbour_tok_BnD = cross.view(B, n, D) + motion_tok_BND[:, 1:]
                attn_cross = w.view(*lead, n, self.heads, K)
                if return_attention:
                    attn["cross"] = attn_cross
            else:
                neighbour_tok_BnD = motion_tok_BND[:, 1:]
        else:
            neighbour_tok_BnD = motion_tok_BND[:, 1:]

        # ---- Level 3: Ag = MLP(MHA(D_M^ego, [D_M^ego, C^1..C^n], M_n)) ---------------------
        ego_tok_BD = motion_tok_BND[:, 0]
        keys_BND = torch.cat((ego_tok_BD[:, None], neighbour_tok_BnD), 1)
        keys_valid_BN = torch.cat((torch.ones_like(vehicle_valid_BN[:, :1]), vehicle_valid_BN[:, 1:]), 1)
        agg, w, _ = self.aggregation_attention(ego_tok_BD, keys_BND, keys_valid_BN)
        agg_BD = self.aggregation_mlp(agg)
        if return_attention:
            attn["aggregation"] = w.view(*lead, self.heads, N1)

        # ---- Level 4: h = MLP(MHA(Ag, D_K^ego, M_k^ego)) + Ag ------------------------------
        if self.use_ego_routes:
            out, w, has_key = self.output_attention(agg_BD, route_tok_BRKD[:, 0], route_valid_BRK[:, 0])
            latent_BD = self.output_mlp(out) * has_key[:, None].to(out.dtype) + agg_BD
            if return_attention:
                attn["output"] = w.view(*lead, self.heads, K)
        else:
            latent_BD = agg_BD

        latent = self.latent_norm(latent_BD.float()).view(*lead, D)
        if return_attention:
            return latent, attn
        return latent
