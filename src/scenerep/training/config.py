"""Typed configuration of the learner, with the paper's Table II values as defaults.

Field names match the CLI flags (`--lr` -> `lr`, `--batch-size` -> `batch_size`, ...).
Where the paper is silent the default says where it comes from (authors' code or ours).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, TypeVar

C = TypeVar("C", bound="DictConfig")

SLT_TARGETS = ("online", "momentum")
"""Sources of the SLT's targets (`AgentConfig.slt_target`)."""


class DictConfig:
    """JSON round trip shared by the agents' settings dataclasses (saved in config.json
    and checkpoints): tuples become lists, and unknown keys raise so a stale config is
    noticed."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls: type[C], data: dict[str, Any]) -> C:
        """Inverse of `to_dict`; unknown keys raise so a stale config is noticed."""
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
        return cls(**data)


@dataclass
class AgentConfig(DictConfig):
    """SAC with the Scene-Rep Transformer: encoder, heads, SLT and optimisation settings."""

    # --- MST encoder (Section III-B) ---
    width: int = 64
    """Token / latent width d of the MST (authors used 128; 64 is our speed default)."""
    heads: int = 2
    """Attention heads in every MST level and in the SLT transition model."""
    type_embedding_dim: int = 16
    """Width of the learned ego/neighbour type embedding concatenated to route tokens."""
    pos_scale: float = 20.0
    """Positions (m) are divided by this inside the MST."""
    speed_scale: float = 10.0
    """Velocities (m/s) are divided by this inside the MST (Table II V_max = 10 m/s)."""
    # --- SAC heads (Section III-C) ---
    critic_hidden: tuple[int, ...] = (128, 32)
    """Hidden sizes of each Q head after [latent, action embedding] (authors: 128, 32)."""
    actor_hidden: tuple[int, ...] = (128, 32)
    """Hidden sizes of the actor MLP on the latent (authors: 128, 32)."""
    log_std_min: float = -20.0
    """Lower clip of the actor's log standard deviation."""
    log_std_max: float = 2.0
    """Upper clip of the actor's log standard deviation."""
    # --- SAC optimisation (Algorithm 1, Table II) ---
    lr: float = 1e-4
    """Adam learning rate of every optimiser (critic, actor, alpha; the SLT's times `slt_lr_scale`)."""
    gamma: float = 0.99
    """Discount rate gamma."""
    tau: float = 0.005
    """Polyak averaging weight lambda for the target encoder and target Q heads."""
    init_alpha: float = 1.0
    """Initial entropy temperature alpha_0."""
    target_entropy: float = -2.0
    """Target policy entropy for the alpha auto-tune (-|A|)."""
    grad_clip: float = 5.0
    """Gradient-norm clip applied per optimiser (authors' value)."""
    # --- SLT (Section III-D) ---
    slt_horizon: int = 3
    """T_G = T_f: future steps predicted by the sequential latent transformer."""
    slt_projector_hidden: int = 128
    """Hidden width of the projector MLP Theta (authors: 2 x width)."""
    slt_projector_batchnorm: bool = False
    """BatchNorm after both layers of Theta (SimSiam's projector; not in the paper): removes
    the direction all targets share, so the cosine loss is not near -1 by default."""
    slt_target: str = "online"
    """Where the SLT targets z come from: `online` (the paper and the authors' code: the
    online encoder and projector on view 2, gradient stopped) or `momentum` (SPR / BYOL:
    the Polyak-averaged target encoder and an averaged copy of the projector), a standard
    guard against targets that collapse onto one direction."""
    slt_lr_scale: float = 1.0
    """The SLT optimiser's learning rate as a multiple of `lr` (1: the paper's one rate for
    all). Its Adam steps move the shared encoder as far as the critic's do, whatever the
    loss's size; a smaller scale weakens the auxiliary task's pull on the encoder."""
    augment: bool = True
    """Apply upsilon to the critic's states too (Algorithm 1 augments s_t..s_{t+T_f} first)."""
    augment_max_angle: float = math.pi / 2
    """Random rotation upsilon about the ego is uniform in [-this, +this] radians."""
    # --- replay and schedule (Table II) ---
    batch_size: int = 32
    """Minibatch size N_B of every update."""
    buffer_size: int = 20_000
    """Replay capacity N_buffer, in stored observations."""
    warmup_steps: int = 5_000
    """N_init: uniformly random actions before learning starts."""
    # --- baselines (SAC-LSTM, DrQ) ---
    lstm_hidden: int = 256
    """sac-lstm: LSTM hidden size over each vehicle's history (authors' SAC baseline: 256)."""
    image_pad: int = 4
    """drq: random-shift augmentation pad in pixels (DrQ's value)."""
    drq_views: int = 2
    """drq: augmented views K = M averaged in the TD target and the critic loss."""
    cnn_channels: tuple[int, ...] = (16, 64, 128, 256)
    """drq: channels of the 4 conv layers (strides 2, 2, 2, 1; authors' baseline 16/64/128/256)."""
    # --- speed ---
    bf16_autocast: bool = False
    """Run encoder and heads under CPU bfloat16 autocast (AMX); losses stay float32."""

    def __post_init__(self) -> None:
        if self.width % self.heads != 0:
            raise ValueError(f"width {self.width} must be divisible by heads {self.heads}")
        if self.slt_horizon < 0:
            raise ValueError(f"slt_horizon must be >= 0, got {self.slt_horizon}")
        if self.slt_projector_batchnorm and self.batch_size * max(self.slt_horizon, 1) < 2:
            raise ValueError("slt_projector_batchnorm needs batch_size x slt_horizon >= 2 rows for batch statistics")
        if self.slt_target not in SLT_TARGETS:
            raise ValueError(f"unknown slt_target {self.slt_target!r}; valid: {', '.join(SLT_TARGETS)}")
        if not self.slt_lr_scale > 0:
            raise ValueError(f"slt_lr_scale must be > 0, got {self.slt_lr_scale}")
        if self.image_pad < 0:
            raise ValueError(f"image_pad must be >= 0, got {self.image_pad}")
        for name in ("batch_size", "buffer_size", "width", "heads", "lstm_hidden", "drq_views"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        self.critic_hidden = tuple(self.critic_hidden)
        self.actor_hidden = tuple(self.actor_hidden)
        self.cnn_channels = tuple(self.cnn_channels)
        if len(self.cnn_channels) != 4 or min(self.cnn_channels) < 1:
            raise ValueError(f"cnn_channels must be 4 positive channel counts, got {self.cnn_channels}")


__all__ = ["AgentConfig", "DictConfig"]
