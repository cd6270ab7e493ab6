"""CNN encoder of the image baselines (DrQ, PPO) on stacked bird's-eye frames.

Channels 16 / 64 / 128 / 256 with global average pooling, as the authors' baselines
(`original-code.md`); strides 2, 2, 2, 1 take an 80x80 input to 10x10 before pooling.
Then Linear -> LayerNorm -> tanh to the latent (DrQ's encoder head: a bounded latent
keeps the critic's input scale fixed while the CNN trains). Input: uint8 [..., C, H, W]
with values 0/255, scaled to [0, 1] inside.
"""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor, nn

from scenerep.scene.spaces import BEV


class ConvEncoder(nn.Module):
    """obs[BEV] uint8 [..., C, H, W] -> latent [..., width]."""

    def __init__(self, in_channels: int, *, width: int = 64, channels: tuple[int, ...] = (16, 64, 128, 256),
                 strides: tuple[int, ...] = (2, 2, 2, 1)) -> None:
        super().__init__()
        if len(channels) != len(strides):
            raise ValueError(f"channels {channels} and strides {strides} must have the same length")
        layers: list[nn.Module] = []
        c_in = in_channels
        for c, s in zip(channels, strides):
            layers += [nn.Conv2d(c_in, c, 3, stride=s, padding=1), nn.ReLU()]
            c_in = c
        self.convs = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Linear(c_in, width), nn.LayerNorm(width), nn.Tanh())
        self.width = width

    def forward(self, obs: Mapping[str, Tensor] | Tensor) -> Tensor:
        img = obs[BEV] if isinstance(obs, Mapping) else obs
        lead = img.shape[:-3]
        x = img.reshape(-1, *img.shape[-3:]).float() / 255.0
        feat = self.convs(x).mean(dim=(-2, -1))  # global average pool
        return self.head(feat).view(*lead, self.width)
