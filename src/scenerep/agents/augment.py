"""State augmentation upsilon (Section III-D): a random rotation of the scene about the ego.

The scene state is already ego-centric (step 1 of the paper's upsilon), so the
augmentation is step 2 only: every point, velocity and heading of one sample is rotated
by the same angle theta ~ U[-max_angle, max_angle] (paper: pi/2). Headings are wrapped to
[-pi, pi). Masked (padded) entries stay exactly zero. For a window of future states
[B, T_f+1, ...] one angle is drawn per window and shared by all its time slices, so a
window is one consistent "view" of the same scene sequence.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import Tensor

from scenerep.scene.spaces import CANDIDATE_ROUTES, MOTION_HISTORY, MOTION_MASK, ROUTE_MASK


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap angles to [-pi, pi) (same convention as `scene.lane_graph.wrap_to_pi`)."""
    return torch.remainder(angle + math.pi, 2.0 * math.pi) - math.pi


def rotate_scene(obs: Mapping[str, Tensor], angle: Tensor) -> dict[str, Tensor]:
    """Rotate a (batched) scene state counter-clockwise by `angle` about the ego origin.

    `angle` has the leading batch shape of the observation (e.g. [B] or [B, T]); each
    sample's points, velocities and headings all turn by its angle. Masks pass through.
    """
    motion_LNTF = obs[MOTION_HISTORY]
    routes_LNKPF = obs[CANDIDATE_ROUTES]
    lead = motion_LNTF.shape[:-3]
    if tuple(angle.shape) != tuple(lead):
        raise ValueError(f"angle shape {tuple(angle.shape)} != observation batch shape {tuple(lead)}")
    angle = angle.to(motion_LNTF.dtype)
    motion_valid = obs[MOTION_MASK].to(motion_LNTF.dtype)  # [*L, N, T]
    route_valid = obs[ROUTE_MASK].to(routes_LNKPF.dtype)  # [*L, N, K, P]

    # Motion: (x, y, vx, vy, heading); angle broadcast over [N, T].
    cos_m = torch.cos(angle).view(*lead, 1, 1)
    sin_m = torch.sin(angle).view(*lead, 1, 1)
    x, y, vx, vy, psi = motion_LNTF.unbind(-1)
    motion_rot = torch.stack(
        (
            cos_m * x - sin_m * y,
            sin_m * x + cos_m * y,
            cos_m * vx - sin_m * vy,
            sin_m * vx + cos_m * vy,
            wrap_angle(psi + angle.view(*lead, 1, 1)),
        ),
        dim=-1,
    ) * motion_valid.unsqueeze(-1)

    # Routes: (x, y, heading); angle broadcast over [N, K, P].
    cos_r = cos_m.unsqueeze(-1)
    sin_r = sin_m.unsqueeze(-1)
    wx, wy, wpsi = routes_LNKPF.unbind(-1)
    routes_rot = torch.stack(
        (
            cos_r * wx - sin_r * wy,
            sin_r * wx + cos_r * wy,
            wrap_angle(wpsi + angle.view(*lead, 1, 1, 1)),
        ),
        dim=-1,
    ) * route_valid.unsqueeze(-1)

    out = dict(obs)
    out[MOTION_HISTORY] = motion_rot
    out[CANDIDATE_ROUTES] = routes_rot
    return out


def random_rotation(
    obs: Mapping[str, Tensor],
    max_angle: float = math.pi / 2,
    *,
    sample_dims: int = 1,
    generator: torch.Generator | None = None,
) -> tuple[dict[str, Tensor], Tensor]:
    """Apply upsilon with one uniform angle per sample; returns (rotated obs, angle).

    The first `sample_dims` leading dims index samples (one angle each); any further
    leading dims (e.g. the time axis of a future window) share their sample's angle.
    """
    lead = obs[MOTION_HISTORY].shape[:-3]
    if not 0 <= sample_dims <= len(lead):
        raise ValueError(f"sample_dims {sample_dims} not in [0, {len(lead)}]")
    device = obs[MOTION_HISTORY].device
    u = torch.rand(lead[:sample_dims], generator=generator, device=device)
    angle_S = (2.0 * u - 1.0) * max_angle
    angle_L = angle_S.view(*lead[:sample_dims], *(1,) * (len(lead) - sample_dims)).expand(lead)
    return rotate_scene(obs, angle_L), angle_L


def random_shift(img_BCHW: Tensor, pad: int = 4, *, generator: torch.Generator | None = None) -> Tensor:
    """DrQ's image augmentation: pad by `pad` pixels (edge replicate), crop back at a
    random integer offset in [0, 2 pad] per sample. Every pixel moves by at most `pad`,
    and all channels (stacked frames) of a sample move together."""
    if pad < 0:
        raise ValueError(f"pad must be >= 0, got {pad}")
    if pad == 0:
        return img_BCHW
    B, C, H, W = img_BCHW.shape
    x = img_BCHW.float() if not img_BCHW.is_floating_point() else img_BCHW
    padded = torch.nn.functional.pad(x, (pad, pad, pad, pad), mode="replicate").to(img_BCHW.dtype)
    off_B2 = torch.randint(0, 2 * pad + 1, (B, 2), generator=generator, device=img_BCHW.device)
    rows_BH = off_B2[:, :1] + torch.arange(H, device=img_BCHW.device)
    cols_BW = off_B2[:, 1:] + torch.arange(W, device=img_BCHW.device)
    b = torch.arange(B, device=img_BCHW.device)[:, None, None]
    out_BHWC = padded.permute(0, 2, 3, 1)[b, rows_BH[:, :, None], cols_BW[:, None, :]]
    return out_BHWC.permute(0, 3, 1, 2).contiguous()
