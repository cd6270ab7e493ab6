"""Augmentation upsilon: a rigid rotation about the ego; masked entries stay zero."""

from __future__ import annotations

import math

import numpy as np
import torch

from scenerep.agents.augment import random_rotation, rotate_scene, wrap_angle
from scenerep.bench.learner import random_scene
from scenerep.scene.spaces import CANDIDATE_ROUTES, MOTION_HISTORY, MOTION_MASK, ROUTE_MASK, StateConfig

CFG = StateConfig(n_neighbours=3, history_steps=5, num_routes=2, route_points=4)


def scene(batch_shape=(6,), seed=0) -> dict[str, torch.Tensor]:
    obs = random_scene(np.random.default_rng(seed), CFG, batch_shape)
    return {k: torch.from_numpy(v).double() if v.dtype == np.float32 else torch.from_numpy(v) for k, v in obs.items()}


def points(obs: dict[str, torch.Tensor], b: int) -> tuple[torch.Tensor, torch.Tensor]:
    """All valid (x, y) and headings of sample b: motion states and route waypoints."""
    mm, rm = obs[MOTION_MASK][b].bool(), obs[ROUTE_MASK][b].bool()
    mh, cr = obs[MOTION_HISTORY][b], obs[CANDIDATE_ROUTES][b]
    xy = torch.cat((mh[mm][:, :2], cr[rm][:, :2]))
    psi = torch.cat((mh[mm][:, 4], cr[rm][:, 2]))
    return xy, psi


def pairwise(xy: torch.Tensor) -> torch.Tensor:
    return (xy[:, None] - xy[None]).norm(dim=-1)


def test_rotation_preserves_relative_geometry():
    obs = scene()
    rot, angle = random_rotation(obs, generator=torch.Generator().manual_seed(0))
    assert torch.all(angle.abs() <= math.pi / 2)
    for b in range(6):
        xy0, psi0 = points(obs, b)
        xy1, psi1 = points(rot, b)
        torch.testing.assert_close(pairwise(xy1), pairwise(xy0), rtol=1e-9, atol=1e-9)
        rel0 = wrap_angle(psi0[:, None] - psi0[None])
        rel1 = wrap_angle(psi1[:, None] - psi1[None])
        d = wrap_angle(rel1 - rel0)
        assert d.abs().max() < 1e-9
        # Every heading turned by the sample's angle; distances to the ego origin kept.
        assert wrap_angle(psi1 - psi0 - angle[b]).abs().max() < 1e-9
        torch.testing.assert_close(xy1.norm(dim=-1), xy0.norm(dim=-1))
    # Speeds are preserved, headings wrapped.
    v0 = obs[MOTION_HISTORY][..., 2:4].norm(dim=-1)
    v1 = rot[MOTION_HISTORY][..., 2:4].norm(dim=-1)
    torch.testing.assert_close(v1, v0)
    assert rot[MOTION_HISTORY][..., 4].abs().max() <= math.pi
    assert rot[CANDIDATE_ROUTES][..., 2].abs().max() <= math.pi


def test_known_quarter_turn():
    obs = scene((1,))
    obs[MOTION_HISTORY][0, 0, -1] = torch.tensor([1.0, 0.0, 2.0, 0.0, 0.0], dtype=torch.float64)
    obs[MOTION_MASK][0, 0, -1] = 1
    rot = rotate_scene(obs, torch.tensor([math.pi / 2], dtype=torch.float64))
    torch.testing.assert_close(
        rot[MOTION_HISTORY][0, 0, -1], torch.tensor([0.0, 1.0, 0.0, 2.0, math.pi / 2], dtype=torch.float64)
    )


def test_masked_entries_stay_zero():
    obs = scene(seed=1)
    rot, _ = random_rotation(obs, generator=torch.Generator().manual_seed(1))
    mm, rm = obs[MOTION_MASK].bool(), obs[ROUTE_MASK].bool()
    assert (~mm).any() and (~rm).any()
    assert torch.count_nonzero(rot[MOTION_HISTORY][~mm]) == 0
    assert torch.count_nonzero(rot[CANDIDATE_ROUTES][~rm]) == 0
    assert torch.equal(rot[MOTION_MASK], obs[MOTION_MASK])
    assert torch.equal(rot[ROUTE_MASK], obs[ROUTE_MASK])


def test_one_angle_per_window():
    obs = scene((3, 4), seed=2)  # [B, T_f+1, ...]
    rot, angle = random_rotation(obs, sample_dims=1, generator=torch.Generator().manual_seed(2))
    assert angle.shape == (3, 4)
    assert torch.all(angle == angle[:, :1])
    assert len(set(angle[:, 0].tolist())) == 3
    # Same as rotating each slice separately by its window's angle.
    for t in range(4):
        sl = {k: v[:, t] for k, v in obs.items()}
        exp = rotate_scene(sl, angle[:, t])
        torch.testing.assert_close(rot[MOTION_HISTORY][:, t], exp[MOTION_HISTORY])
        torch.testing.assert_close(rot[CANDIDATE_ROUTES][:, t], exp[CANDIDATE_ROUTES])


def test_float32_and_seeded():
    obs = {k: torch.from_numpy(v) for k, v in random_scene(np.random.default_rng(3), CFG, (5,)).items()}
    a, _ = random_rotation(obs, generator=torch.Generator().manual_seed(7))
    b, _ = random_rotation(obs, generator=torch.Generator().manual_seed(7))
    assert a[MOTION_HISTORY].dtype == torch.float32
    assert torch.equal(a[MOTION_HISTORY], b[MOTION_HISTORY])
