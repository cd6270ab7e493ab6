"""Multi-stage Transformer: shapes, masking invariances, no NaN, attention, ablations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scenerep.bench.learner import random_scene
from scenerep.models.mst import MultiStageTransformer
from scenerep.scene.spaces import CANDIDATE_ROUTES, MOTION_HISTORY, MOTION_MASK, ROUTE_MASK, StateConfig

CFG = StateConfig(n_neighbours=3, history_steps=6, num_routes=2, route_points=5)


def scene(batch: int = 4, seed: int = 0, cfg: StateConfig = CFG) -> dict[str, torch.Tensor]:
    obs = random_scene(np.random.default_rng(seed), cfg, (batch,))
    return {k: torch.from_numpy(v) for k, v in obs.items()}


def model(**kw) -> MultiStageTransformer:
    torch.manual_seed(0)
    return MultiStageTransformer(CFG, width=16, heads=2, **kw).eval()


def pad(obs: dict[str, torch.Tensor], extra_nb: int, extra_t: int, extra_k: int, extra_p: int) -> dict:
    """More neighbours / front history steps / routes / waypoints, all zero and masked."""
    mh, mm = obs[MOTION_HISTORY], obs[MOTION_MASK]
    cr, rm = obs[CANDIDATE_ROUTES], obs[ROUTE_MASK]
    B, N1, T, _ = mh.shape
    K, P = cr.shape[2], cr.shape[3]
    mh2 = torch.zeros(B, N1 + extra_nb, T + extra_t, 5)
    mm2 = torch.zeros(B, N1 + extra_nb, T + extra_t, dtype=mm.dtype)
    mh2[:, :N1, extra_t:] = mh  # history is padded at the front
    mm2[:, :N1, extra_t:] = mm
    cr2 = torch.zeros(B, N1 + extra_nb, K + extra_k, P + extra_p, 3)
    rm2 = torch.zeros(B, N1 + extra_nb, K + extra_k, P + extra_p, dtype=rm.dtype)
    cr2[:, :N1, :K, :P] = cr
    rm2[:, :N1, :K, :P] = rm
    return {MOTION_HISTORY: mh2, MOTION_MASK: mm2, CANDIDATE_ROUTES: cr2, ROUTE_MASK: rm2}


def test_shapes_and_leading_dims():
    m = model()
    obs = scene(6)
    h = m(obs)
    assert h.shape == (6, 16) and h.dtype == torch.float32
    windows = {k: v.view(2, 3, *v.shape[1:]) for k, v in obs.items()}
    h_w = m(windows)
    assert h_w.shape == (2, 3, 16)
    torch.testing.assert_close(h_w.view(6, 16), h, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kw", [{}, {"use_ego_routes": False}, {"use_routes": False}])
def test_invariant_to_padding_size(kw):
    m = model(**kw)
    obs = scene(5, seed=1)
    torch.testing.assert_close(m(pad(obs, 2, 3, 1, 2)), m(obs), rtol=1e-5, atol=1e-6)


def test_masked_entries_are_ignored_even_if_not_zero():
    m = model()
    obs = scene(5, seed=2)
    dirty = {k: v.clone() for k, v in obs.items()}
    dirty[MOTION_HISTORY] += 50 * (1 - dirty[MOTION_MASK].float())[..., None]
    dirty[CANDIDATE_ROUTES] -= 30 * (1 - dirty[ROUTE_MASK].float())[..., None]
    torch.testing.assert_close(m(dirty), m(obs), rtol=1e-5, atol=1e-6)


def test_invariant_to_neighbour_order():
    m = model()
    obs = scene(5, seed=3)
    perm = torch.tensor([0, 3, 1, 2])  # ego stays first
    shuffled = {k: v[:, perm] for k, v in obs.items()}
    torch.testing.assert_close(m(shuffled), m(obs), rtol=1e-5, atol=1e-6)


def test_neighbours_and_routes_matter():
    m = model()
    obs = scene(5, seed=4)
    obs[MOTION_MASK][:, 1] = 1  # neighbour 1 fully observed
    moved = {k: v.clone() for k, v in obs.items()}
    moved[MOTION_HISTORY][:, 1, :, :2] += 3.0
    assert not torch.allclose(m(moved), m(obs))
    obs[ROUTE_MASK][:, 0, 0] = 1
    bent = {k: v.clone() for k, v in obs.items()}
    bent[CANDIDATE_ROUTES][:, 0, 0, :, 1] += 2.0
    assert not torch.allclose(m(bent), m(obs))


def test_fully_masked_rows_give_finite_outputs_and_gradients():
    m = model().train()
    obs = scene(4, seed=5)
    obs[MOTION_MASK][0, 1:] = 0  # sample 0: no neighbours at all
    obs[MOTION_HISTORY][0, 1:] = 0
    obs[ROUTE_MASK][1] = 0  # sample 1: no routes anywhere
    obs[CANDIDATE_ROUTES][1] = 0
    for k in obs:  # sample 2: everything masked
        obs[k][2] = 0
    h, attn = m(obs, return_attention=True)
    assert torch.isfinite(h).all()
    assert all(torch.isfinite(w).all() for w in attn.values())
    h.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)


def test_no_valid_key_gives_the_residual_only():
    """Ego without routes: output level adds nothing (h == Ag, the model without that level)."""
    full = model()
    no_out = model(use_ego_routes=False)
    no_out.load_state_dict({k: v for k, v in full.state_dict().items() if not k.startswith("output_")})
    obs = scene(4, seed=6)
    obs[ROUTE_MASK][:, 0] = 0
    obs[CANDIDATE_ROUTES][:, 0] = 0
    torch.testing.assert_close(full(obs), no_out(obs), rtol=1e-5, atol=1e-6)
    # A neighbour without routes: cross-modality weights are all zero (C^i = D_M^i).
    obs[ROUTE_MASK][:, 2] = 0
    _, attn = full(obs, return_attention=True)
    assert torch.count_nonzero(attn["cross"][:, 1]) == 0


def test_attention_weights_for_every_level():
    m = model()
    obs = scene(3, seed=7)
    h, attn = m(obs, return_attention=True)
    torch.testing.assert_close(h, m(obs))
    N1, T, K, P = 4, 6, 2, 5
    assert attn["motion"].shape == (3, N1, 2, T, T)
    assert attn["route"].shape == (3, N1, K, 2, P, P)
    assert attn["cross"].shape == (3, N1 - 1, 2, K)
    assert attn["aggregation"].shape == (3, 2, N1)
    assert attn["output"].shape == (3, 2, K)
    # Masked keys get zero weight; rows with a valid key sum to one.
    valid_nb = obs[MOTION_MASK].bool().any(-1)
    agg = attn["aggregation"]
    assert torch.all(agg[:, :, 1:][~valid_nb[:, None, 1:].expand_as(agg[:, :, 1:])] == 0)
    torch.testing.assert_close(agg.sum(-1), torch.ones(3, 2))
    mot = attn["motion"]
    key_valid = obs[MOTION_MASK].bool()[:, :, None, None, :].expand_as(mot)
    has_any = obs[MOTION_MASK].bool().any(-1)[:, :, None, None, None].expand_as(mot)
    assert torch.all(mot[~key_valid & has_any] == 0)


def test_ablation_flags_change_parameters_and_inputs_used():
    names_full = {n.split(".")[0] for n, _ in model().named_parameters()}
    names_ego = {n.split(".")[0] for n, _ in model(use_ego_routes=False).named_parameters()}
    names_n = {n.split(".")[0] for n, _ in model(use_routes=False).named_parameters()}
    assert {"route_attention", "cross_attention", "output_attention", "type_embedding"} <= names_full
    assert "output_attention" not in names_ego and "cross_attention" in names_ego
    assert not names_n & {"route_attention", "cross_attention", "output_attention", "type_embedding"}

    obs = scene(4, seed=8)
    obs[ROUTE_MASK][:, :2] = 1
    ego_moved = {k: v.clone() for k, v in obs.items()}
    ego_moved[CANDIDATE_ROUTES][:, 0, :, :, 1] += 2.0
    nb_moved = {k: v.clone() for k, v in obs.items()}
    nb_moved[CANDIDATE_ROUTES][:, 1, :, :, 1] += 2.0
    m_n = model(use_routes=False)
    torch.testing.assert_close(m_n(ego_moved), m_n(obs))
    torch.testing.assert_close(m_n(nb_moved), m_n(obs))
    m_ego = model(use_ego_routes=False)
    torch.testing.assert_close(m_ego(ego_moved), m_ego(obs))
    obs[MOTION_MASK][:, 1] = 1
    nb_moved[MOTION_MASK][:, 1] = 1
    assert not torch.allclose(m_ego(nb_moved), m_ego(obs))


def test_bf16_autocast_runs_close():
    m = model()
    obs = scene(4, seed=9)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        h16 = m(obs)
    assert h16.dtype == torch.float32 and torch.isfinite(h16).all()
    torch.testing.assert_close(h16, m(obs), rtol=0.1, atol=0.1)


def test_temporal_attention_equals_standard_mha():
    """The composed evaluation is exactly MHA(X) + masked max-pool with the same weights."""
    from scenerep.models.mst import TemporalAttention

    torch.manual_seed(1)
    S, T, F, D, H = 5, 6, 6, 16, 2
    att = TemporalAttention(F, D, H)
    with torch.no_grad():
        for p in (att.q_proj.bias, att.v_proj.bias, att.out_proj.bias):
            p.normal_()
    x = torch.randn(S, T, F)
    valid = torch.rand(S, T) > 0.4
    valid[0] = False
    valid[1] = True
    pooled, w = att(x, valid, need_weights=True)

    def heads(t):
        return t.view(S, T, H, D // H).transpose(1, 2)

    q = heads(x @ att.q_proj.weight.T + att.q_proj.bias)
    k = heads(x @ att.k_proj.weight.T)
    v = heads(x @ att.v_proj.weight.T + att.v_proj.bias)
    keep = valid | ~valid.any(-1, keepdim=True)
    scores = (q @ k.transpose(-1, -2)) / (D // H) ** 0.5
    w_ref = scores.masked_fill(~keep[:, None, None, :], float("-inf")).softmax(-1)
    out = att.out_proj((w_ref @ v).transpose(1, 2).reshape(S, T, D))
    pooled_ref = out.masked_fill(~valid[..., None], float("-inf")).amax(1)
    pooled_ref = torch.where(valid.any(-1, keepdim=True), pooled_ref, torch.zeros_like(pooled_ref))
    torch.testing.assert_close(w, w_ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(pooled, pooled_ref, rtol=1e-5, atol=1e-5)
