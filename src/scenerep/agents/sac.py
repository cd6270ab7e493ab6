"""SAC with the Scene-Rep Transformer (Algorithm 1): MST encoder, double Q, actor, SLT.

One `update(batch)` does Algorithm 1's learning block. All losses are evaluated at the
same parameters from ONE encoding of the augmented window, then every optimiser steps
with the gradient of its own loss only (the paper: "updated simultaneously", "Update
L_c, L_a, L_glb with separate optimizer"):

    upsilon    view 1 of s_t..s_{t+T_f} (critic + SLT inputs), view 2 of s_{t+1..t+T_f} (SLT targets)
    h_t        = Phi(view1 s_t)                      with gradient (critic, SLT)
    h_{t+i}    = Phi(view1 s_{t+i}), 1 <= i < T_f    with gradient (SLT inputs; detached for Eq. 10)
    h_bar_t+1  = Phi_bar(view1 s_{t+1})              target encoder, no gradient
    L_c   (Eq. 9, 10)  -> critic optimiser  [Phi, Q_theta1, Q_theta2]
    L_a   (Eq. 11)     -> actor optimiser   [pi_phi]       on sg(h_t): never moves Phi
    L_alpha            -> alpha optimiser   [log alpha]
    L_glb (Eq. 14)     -> SLT optimiser     [Phi, T, Theta, P]   never Q heads or actor
    Polyak (lambda)    -> Phi_bar, theta_bar after the critic step

Gradients are taken with `torch.autograd.grad` with respect to each optimiser's own
parameter list, so no loss can leak into another optimiser's parameters by construction.
The actor and SLT gradients are evaluated before the critic step (simultaneous update);
with lr 1e-4 this differs from a strictly sequential order by one tiny step. The actor
uses the current (pre-step) Q heads.
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from scenerep.agents.augment import random_rotation
from scenerep.agents.common import NonFiniteLossError
from scenerep.config import FRACTION, ONE_OR_MORE, POSITIVE, ZERO_OR_MORE, DictConfig, Range
from scenerep.data.replay import ReplayBatch
from scenerep.envs.action import ACTION_DIM
from scenerep.models.heads import DoubleQHead, GaussianActor
from scenerep.models.slt import SequentialLatentTransformer
from scenerep.scene.spaces import OBS_KEYS

SLT_TARGETS = ("online", "momentum")
"""Sources of the SLT's targets (`SACConfig.slt_target`)."""
N_STEP_BOOTSTRAPS = ("gamma_n", "gamma")
"""Discounts of an N-step target's bootstrap (`SACConfig.n_step_bootstrap`)."""
UPDATE_EVERY_MODES = ("batch", "gradient_steps")
"""What `SACConfig.update_every` K > 1 does every K-th step (`SACConfig.update_every_mode`)."""
WARMUP_POLICIES = ("uniform", "rdm", "mixed")
"""Who drives the warm-up episodes (`SACConfig.warmup_policy`)."""


@dataclass
class SACConfig(DictConfig):
    """The SAC family's settings (scenerep, its ablations, sac-lstm, drq): encoder, heads,
    SLT and optimisation, with Table II's values as defaults. Field names match the CLI
    flags (`--lr` -> `lr`); where the paper is silent the field says where its default
    comes from (authors' code or ours)."""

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
    backup_entropy: bool = True
    """Eq. 10: the TD target's next-state value includes the entropy bonus -alpha log pi.
    False: Q counts rewards only and the bonus stays in the actor's loss (DrQ-v2's and
    jaxrl's `backup_entropy` option). With terminal-only rewards and a safe time-out, the
    bonus makes surviving worth alpha H / (1 - gamma) per state, above the goal's +1 while
    alpha > 0.01: a reason to stop and wait (docs/experiments/double-merge.md)."""
    grad_clip: float = 5.0
    """Gradient-norm clip applied per optimiser (authors' value)."""
    # --- SLT (Section III-D) ---
    slt_horizon: int = 3
    """T_G = T_f: future steps predicted by the sequential latent transformer (Table II:
    3; the SLT presets default to the authors' trained 10)."""
    slt_projector_hidden: int = 128
    """Hidden width of the projector MLP Theta (authors: 2 x width)."""
    slt_projector_batchnorm: bool = False
    """BatchNorm after both layers of Theta (SimSiam's projector; not in the paper): removes
    the direction all targets share, so the cosine loss is not near -1 by default."""
    slt_target: str = "online"
    """Where the SLT targets z come from: `online` (as the paper describes it: the online
    encoder and projector on view 2, gradient stopped) or `momentum` (what the authors'
    vector-state script trained, and SPR / BYOL's guard against targets that collapse onto
    one direction: the Polyak-averaged target encoder and an averaged copy of the
    projector). The presets `scenerep` and `scenerep-authors` default to their whole
    trained setting (`registry.AUTHORS_SLT`), the best measured."""
    slt_lr_scale: float = 1.0
    """The SLT optimiser's learning rate as a multiple of `lr` (1: the paper's one rate for
    all). Its Adam steps move the shared encoder as far as the critic's do, whatever the
    loss's size; a smaller scale weakens the auxiliary task's pull on the encoder."""
    augment: bool = True
    """Apply upsilon to the critic's states too (Algorithm 1 augments s_t..s_{t+T_f} first)."""
    slt_target_augment: bool = True
    """Rotate the SLT's target view 2 (ours and the paper's Algorithm 1). The authors'
    trained vector-state script has no rotation at all (`random_aug` False): with
    `--no-augment --no-slt-target-augment` neither view is rotated."""
    augment_max_angle: float = math.pi / 2
    """Random rotation upsilon about the ego is uniform in [-this, +this] radians."""
    # --- replay and schedule (Table II) ---
    n_step: int = 1
    """N-step returns: the TD target sums N rewards within the episode and bootstraps from
    s_{t+N} (1: Algorithm 1's one-step target; the authors' vector-state script used 4)."""
    n_step_bootstrap: str = "gamma_n"
    """How an N-step target discounts its bootstrap: `gamma_n` (gamma^m after m rewards,
    the standard) or `gamma` (gamma whatever m: what the authors' tf2rl SAC does with
    cpprb's N-step buffer)."""
    batch_size: int = 32
    """Minibatch size N_B of every update."""
    buffer_size: int = 20_000
    """Replay capacity N_buffer, in stored observations."""
    warmup_steps: int = 5_000
    """N_init: agent steps before learning starts, driven as `warmup_policy` says."""
    warmup_policy: str = "uniform"
    """Who drives the warm-up: `uniform` (Algorithm 1: uniformly random actions), `rdm` (the
    rule-based RDM driver drives every warm-up episode) or `mixed` (RDM the even-numbered
    ones, uniform actions the odd). Not the paper's: for a scenario whose goal uniform actions
    never reach, so the buffer holds no success to learn from (docs/experiments/double-merge.md)."""
    update_every: int = 1
    """Agent steps per round of updates: 1 is Algorithm 1's one update per step. K > 1 is a
    speed option, never a default (Stable-Baselines3's `train_freq`): every K-th step,
    what `update_every_mode` says."""
    update_every_mode: str = "batch"
    """With `update_every` K > 1: `batch` (one update on a K-times batch: fewer, larger
    updates, cheaper per sample) or `gradient_steps` (K updates of `batch_size`, SB3's
    `gradient_steps=K`: the same work, in bursts)."""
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

    LIMITS: ClassVar[dict[str, Range]] = {
        **dict.fromkeys(("width", "heads", "type_embedding_dim", "critic_hidden", "actor_hidden",
                         "slt_projector_hidden", "batch_size", "buffer_size", "lstm_hidden", "drq_views",
                         "cnn_channels", "n_step", "update_every"), ONE_OR_MORE),
        **dict.fromkeys(("pos_scale", "speed_scale", "lr", "init_alpha", "grad_clip", "slt_lr_scale"), POSITIVE),
        **dict.fromkeys(("slt_horizon", "warmup_steps", "image_pad"), ZERO_OR_MORE),
        "gamma": FRACTION,
        "tau": Range(0, 1, low_open=True),
        "augment_max_angle": Range(0, math.pi),
        "log_std_min": Range(), "log_std_max": Range(), "target_entropy": Range(),
    }
    """Valid range of each number field (checked on construction, and by the CLI's options)."""
    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {"slt_target": SLT_TARGETS, "n_step_bootstrap": N_STEP_BOOTSTRAPS,
                                                     "update_every_mode": UPDATE_EVERY_MODES,
                                                     "warmup_policy": WARMUP_POLICIES}

    def __post_init__(self) -> None:
        self.critic_hidden = tuple(self.critic_hidden)
        self.actor_hidden = tuple(self.actor_hidden)
        self.cnn_channels = tuple(self.cnn_channels)
        self.check_fields()
        if self.width % self.heads != 0:
            raise ValueError(f"width {self.width} must be divisible by heads {self.heads}")
        if self.slt_projector_batchnorm and self.batch_size * max(self.slt_horizon, 1) < 2:
            raise ValueError("slt_projector_batchnorm needs batch_size x slt_horizon >= 2 rows for batch statistics")
        if not self.log_std_min < self.log_std_max:
            raise ValueError(f"log_std_min ({self.log_std_min}) must be < log_std_max ({self.log_std_max})")
        if len(self.cnn_channels) != 4:
            raise ValueError(f"cnn_channels must be 4 positive channel counts, got {self.cnn_channels}")


class UpdateLosses(NamedTuple):
    """The losses of one update (tensors with graphs) and detached statistics."""

    critic: Tensor
    actor: Tensor
    alpha: Tensor
    slt: Tensor | None
    stats: dict[str, Tensor]


def latent_spread(h_BD: Tensor) -> Tensor:
    """Mean over latent dimensions of each dimension's standard deviation across the batch.

    A collapse diagnostic, logged as `latent_std`: a representation that maps different
    states to the same latent (what a similarity loss alone would reach) drives it to 0.
    """
    h = h_BD.detach().float()
    return h.std(dim=0, correction=0).mean()


def _polyak_(target: nn.Module, online: nn.Module, tau: float) -> None:
    """theta_bar <- (1 - tau) theta_bar + tau theta, in place."""
    t_params = list(target.parameters())
    o_params = list(online.parameters())
    torch._foreach_mul_(t_params, 1.0 - tau)
    torch._foreach_add_(t_params, o_params, alpha=tau)


class SACAgent:
    """SAC on a given scene encoder Phi: target encoder, double Q (+ targets), actor, log
    alpha and, with `use_slt`, the sequential latent transformer on the same encoder.

    The encoder is any module mapping an observation dict of tensors to a [B, width]
    latent (the MST, the LSTM baseline's encoder, a CNN; like SB3's features extractor).
    The heads draw their initial weights from torch's global generator: build the encoder
    and the agent inside one `agents.common.seeded_init(seed)`, as `scenerep.registry`
    does, for weights that depend on the seed alone. `preset` is the agent's name, saved
    in its state and checked on load.
    """

    #: The observation keys the encoder reads (the vector scene state).
    obs_keys: tuple[str, ...] = OBS_KEYS

    def __init__(
        self,
        encoder: nn.Module,
        config: SACConfig | None = None,
        *,
        use_slt: bool = False,
        preset: str = "sac",
        device: str | torch.device = "cpu",
        seed: int = 0,
    ) -> None:
        self.preset = preset
        self.config = cfg = config or SACConfig()
        self.device = torch.device(device)
        self.use_slt = use_slt and cfg.slt_horizon >= 1
        self.num_updates = 0
        self.encoder = encoder.to(self.device)
        self.critic = DoubleQHead(cfg.width, ACTION_DIM, cfg.critic_hidden).to(self.device)
        self.actor = GaussianActor(
            cfg.width, ACTION_DIM, cfg.actor_hidden, cfg.log_std_min, cfg.log_std_max
        ).to(self.device)
        self.slt = (
            SequentialLatentTransformer(
                cfg.width, ACTION_DIM, cfg.slt_horizon, cfg.heads, cfg.slt_projector_hidden,
                cfg.slt_projector_batchnorm,
            ).to(self.device)
            if self.use_slt
            else None
        )
        self.target_encoder = copy.deepcopy(self.encoder).requires_grad_(False)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        # SLT targets from the target encoder and a momentum projector (SPR), if chosen.
        self.target_projector = (copy.deepcopy(self.slt.projector).requires_grad_(False)
                                 if self.slt is not None and cfg.slt_target == "momentum" else None)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), device=self.device, requires_grad=True)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed + 1)

        def adam(params: list[Tensor], lr: float = cfg.lr) -> torch.optim.Adam:
            return torch.optim.Adam(params, lr=lr, fused=self.device.type in ("cpu", "cuda"))

        self.critic_params = [*self.encoder.parameters(), *self.critic.parameters()]
        self.actor_params = list(self.actor.parameters())
        self.slt_params = [*self.encoder.parameters(), *self.slt.parameters()] if self.slt else []
        self.critic_optimizer = adam(self.critic_params)
        self.actor_optimizer = adam(self.actor_params)
        self.alpha_optimizer = adam([self.log_alpha])
        self.slt_optimizer = adam(self.slt_params, cfg.lr * cfg.slt_lr_scale) if self.slt else None

    # ------------------------------------------------------------------ helpers
    def compile_encoders(self) -> None:
        """`torch.compile` the online and target encoders' forward, with static shapes: one
        graph per batch shape (acting, and each encoding of the update). Measured 1.42x on
        the scenerep update, where dynamic shapes gained nothing. Parameters and state
        dicts are unchanged, so checkpoints and policy files are those of the eager agent."""
        # The critic's and the SLT's gradients both run backward through one encoder
        # forward (retain_graph): compiled graphs must then keep their saved buffers.
        torch._functorch.config.donated_buffer = False
        for module in (self.encoder, self.target_encoder):
            module.forward = torch.compile(module.forward, dynamic=False)

    def modules(self) -> dict[str, nn.Module]:
        """Named networks (the SLT only when present)."""
        mods = {
            "encoder": self.encoder,
            "target_encoder": self.target_encoder,
            "critic": self.critic,
            "target_critic": self.target_critic,
            "actor": self.actor,
        }
        if self.slt is not None:
            mods["slt"] = self.slt
        if self.target_projector is not None:
            mods["target_projector"] = self.target_projector
        return mods

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        opts = {"critic": self.critic_optimizer, "actor": self.actor_optimizer, "alpha": self.alpha_optimizer}
        if self.slt_optimizer is not None:
            opts["slt"] = self.slt_optimizer
        return opts

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.config.bf16_autocast:
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def act(self, obs: Mapping[str, np.ndarray], deterministic: bool = False) -> np.ndarray:
        """Action for one observation (or a batch): tanh-squashed, in [-1, 1]^2."""
        key = self.obs_keys[0]
        batched = np.ndim(obs[key]) == 4  # one observation is 3-D ([N, T, F] or [C, H, W])
        obs_t = {k: torch.as_tensor(np.asarray(obs[k]), device=self.device) for k in self.obs_keys}
        if not batched:
            obs_t = {k: v.unsqueeze(0) for k, v in obs_t.items()}
        with self._autocast():
            h_BD = self.encoder(obs_t)
            if deterministic:
                a_BA = self.actor.deterministic(h_BD)
            else:
                a_BA = self.actor.sample(h_BD, self.generator)[0]
        a = a_BA.float().cpu().numpy().astype(np.float32)
        return a if batched else a[0]

    # ------------------------------------------------------------------ learning
    def _views(self, batch: ReplayBatch) -> tuple[dict[str, Tensor], dict[str, Tensor] | None,
                                                 dict[str, Tensor] | None]:
        """Augmented view 1 of s_t..s_{t+max(T_f,1)}, view 2 of s_{t+1..t+T_f} and, for
        n-step targets, s_{t+m} rotated as view 1 (the same angle per sample as s_t)."""
        cfg = self.config
        if self.slt is not None:
            have = batch.future_mask.shape[1] - 1
            if have < cfg.slt_horizon:
                raise ValueError(f"batch has future horizon {have}, the SLT needs {cfg.slt_horizon}")
            window = {k: v[:, : cfg.slt_horizon + 1] for k, v in batch.future_obs.items()}
        else:
            window = {k: torch.stack((batch.obs[k], batch.next_obs[k]), 1) for k in OBS_KEYS}
        view1, s_nstep = window, None
        if batch.nstep_next_obs is not None:  # one more slot, split off after the rotation
            view1 = {k: torch.cat((v, batch.nstep_next_obs[k][:, None]), 1) for k, v in window.items()}
        if cfg.augment:
            view1, _ = random_rotation(view1, cfg.augment_max_angle, generator=self.generator)
        if batch.nstep_next_obs is not None:
            s_nstep = {k: v[:, -1] for k, v in view1.items()}
            view1 = {k: v[:, :-1] for k, v in view1.items()}
        view2 = None
        if self.slt is not None:
            future = {k: v[:, 1:] for k, v in window.items()}
            view2 = future
            if cfg.slt_target_augment:
                view2, _ = random_rotation(future, cfg.augment_max_angle, generator=self.generator)
        return view1, view2, s_nstep

    # ---- the named losses (also DrQ's: `agents.drq`) ---------------------------------
    def soft_target_value(self, h_next: Tensor, h_bar_next: Tensor, alpha: Tensor) -> Tensor:
        """Eq. 10's soft value of s_{t+1}: min_i Q_bar_i(h_bar_{t+1}, a') - alpha log pi(a'|h_{t+1}),
        a' ~ pi(.|h_{t+1}) (without the alpha term if not `backup_entropy`): [B, 1]. Call
        without gradient."""
        a_next, logp_next = self.actor.sample(h_next, self.generator)
        q_bar_next = self.target_critic(h_bar_next, a_next).min(0).values
        return q_bar_next - alpha * logp_next if self.config.backup_entropy else q_bar_next

    def td_target(self, batch: ReplayBatch, soft_value_B1: Tensor) -> Tensor:
        """y = r + gamma (1 - done) V_soft(s_{t+1}): [B, 1]; with n-step fields,
        y = sum_{k<m} gamma^k r_{t+k} + discount (1 - done_{t+m}) V_soft(s_{t+m})."""
        if batch.nstep_reward is not None:
            return (batch.nstep_reward[:, None]
                    + batch.nstep_discount[:, None] * (1.0 - batch.nstep_done[:, None]) * soft_value_B1)
        return batch.reward[:, None] + self.config.gamma * (1.0 - batch.done[:, None]) * soft_value_B1

    @staticmethod
    def critic_loss(q_2B1: Tensor, td_target_B1: Tensor) -> Tensor:
        """Eq. 9: L_c(theta_1) + L_c(theta_2), each the mean squared TD error."""
        return ((q_2B1 - td_target_B1) ** 2).mean(dim=(1, 2)).sum()

    def actor_and_temperature_losses(self, h_BD: Tensor, alpha: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(L_a, J(alpha), log pi): Eq. 11 on sg(h), so the actor never moves the encoder,
        with a ~ pi(.|h) and the current Q heads; and J(alpha) = E[-alpha (log pi + H_target)]."""
        h_sg = h_BD.detach()
        a_pi, logp_pi = self.actor.sample(h_sg, self.generator)
        q_pi = self.critic(h_sg, a_pi).min(0).values
        loss_actor = (alpha * logp_pi - q_pi).mean()
        loss_alpha = -(self.log_alpha.exp() * (logp_pi.detach() + self.config.target_entropy)).mean()
        return loss_actor, loss_alpha, logp_pi

    @staticmethod
    def statistics(alpha: Tensor, logp_pi: Tensor, q: Tensor, h_BD: Tensor) -> dict[str, Tensor]:
        """Logged beside the losses: alpha, the policy's entropy, mean Q and `latent_spread`."""
        return {"alpha": alpha, "entropy": -logp_pi.detach().mean(), "q_mean": q.detach().mean(),
                "latent_std": latent_spread(h_BD)}

    def compute_losses(self, batch: ReplayBatch) -> UpdateLosses:
        """All losses of one update at the current parameters, from one encoding."""
        cfg = self.config
        Tf = cfg.slt_horizon if self.slt is not None else 0
        alpha = self.log_alpha.exp().detach()
        view1, view2, s_nstep = self._views(batch)
        s_t = {k: v[:, 0] for k, v in view1.items()}
        s_next = {k: v[:, 1] for k, v in view1.items()} if s_nstep is None else s_nstep  # the bootstrap state

        with self._autocast():
            # ---- encode each state once ------------------------------------------------
            h_t = self.encoder(s_t)  # [B, D], gradient -> Phi (critic, SLT)
            h_mid = None  # h_{t+1}..h_{t+T_f-1}: SLT inputs, gradient -> Phi (SLT only)
            if Tf >= 2:
                h_mid = self.encoder({k: v[:, 1:Tf] for k, v in view1.items()})  # [B, Tf-1, D]
            with torch.no_grad():
                h_next = h_mid[:, 0].detach() if h_mid is not None and s_nstep is None else self.encoder(s_next)
                h_bar_next = self.target_encoder(s_next)
                target_encoder = self.target_encoder if self.target_projector is not None else self.encoder
                h_prime = target_encoder(view2) if view2 is not None else None  # SLT targets [B, Tf, D]

            # ---- critic (Eq. 9-10), actor on sg(h_t) (Eq. 11), temperature --------------
            with torch.no_grad():
                td_target = self.td_target(batch, self.soft_target_value(h_next, h_bar_next, alpha))
            q_2B1 = self.critic(h_t, batch.action)
            loss_critic = self.critic_loss(q_2B1, td_target)
            loss_actor, loss_alpha, logp_pi = self.actor_and_temperature_losses(h_t, alpha)

            # ---- SLT, Eq. 12-14 ------------------------------------------------------------
            loss_slt = None
            if self.slt is not None:
                latents = h_t[:, None] if h_mid is None else torch.cat((h_t[:, None], h_mid), 1)
                loss_slt, z_spread = self.slt.loss(
                    latents.float(),  # h_t..h_{t+Tf-1}
                    batch.future_action[:, :Tf],  # a_t..a_{t+Tf-1}
                    h_prime.float(),  # h_{t+1}..h_{t+Tf}, view 2
                    batch.future_mask[:, 1 : Tf + 1],
                    return_spread=True,
                    target_projector=self.target_projector,
                )
        stats = self.statistics(alpha, logp_pi, q_2B1, h_t)
        if self.slt is not None:
            stats["slt_z_std"] = z_spread
        return UpdateLosses(loss_critic, loss_actor, loss_alpha, loss_slt, stats)

    def update(self, batch: ReplayBatch) -> dict[str, float]:
        """One gradient step of every optimiser; returns named losses and statistics.

        Keys: loss_critic, loss_actor, loss_alpha, loss_slt (only with an SLT), alpha,
        entropy, q_mean, latent_std (see `latent_spread`), slt_z_std (only with an SLT, see
        `SequentialLatentTransformer.target_spread`), grad_norm_{critic,actor[,slt]} (pre-clip norms).
        """
        cfg = self.config
        losses = self.compute_losses(batch)
        named = {"loss_critic": losses.critic, "loss_actor": losses.actor, "loss_alpha": losses.alpha}
        if losses.slt is not None:
            named["loss_slt"] = losses.slt
        values = dict(zip(named, torch.stack([v.detach().float() for v in named.values()]).tolist()))
        for name, value in values.items():
            if not math.isfinite(value):
                raise NonFiniteLossError(name, value)

        # ---- gradient of each loss w.r.t. its own parameters only, then the steps ---------
        steps = [
            ("critic", self.critic_optimizer, self.critic_params, losses.critic),
            ("actor", self.actor_optimizer, self.actor_params, losses.actor),
            ("alpha", self.alpha_optimizer, [self.log_alpha], losses.alpha),
        ]
        if losses.slt is not None:
            steps.append(("slt", self.slt_optimizer, self.slt_params, losses.slt))
        grads = [
            torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True, materialize_grads=True)
            for _, _, params, loss in steps
        ]
        grad_norms: dict[str, Tensor] = {}
        for (name, opt, params, _), grad in zip(steps, grads):
            for p, g in zip(params, grad):
                p.grad = g
            if name != "alpha":
                grad_norms[f"grad_norm_{name}"] = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip, foreach=True)
            opt.step()
            for p in params:
                p.grad = None
            if name == "critic":  # Algorithm 1: Polyak averaging right after the critic step
                with torch.no_grad():
                    _polyak_(self.target_encoder, self.encoder, cfg.tau)
                    _polyak_(self.target_critic, self.critic, cfg.tau)
            if name == "slt" and self.target_projector is not None:  # the projector moves in this step only
                with torch.no_grad():
                    _polyak_(self.target_projector, self.slt.projector, cfg.tau)
        self.num_updates += 1

        extra = {**losses.stats, **grad_norms}
        out = dict(values)  # no loss_slt without an SLT: the log shows it absent, not zero
        out.update(zip(extra, torch.stack([v.detach().float() for v in extra.values()]).tolist()))
        return out

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        """Models, optimisers, log alpha and the agent's RNG (weights_only-loadable)."""
        return {
            "preset": self.preset,
            "num_updates": self.num_updates,
            "models": {name: m.state_dict() for name, m in self.modules().items()},
            "optimizers": {name: o.state_dict() for name, o in self.optimizers().items()},
            "log_alpha": self.log_alpha.detach().clone(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state["preset"] != self.preset:
            raise ValueError(f"state is for preset {state['preset']!r}, agent is {self.preset!r}")
        mods = self.modules()
        if set(state["models"]) != set(mods):
            raise ValueError(f"state has models {sorted(state['models'])}, agent has {sorted(mods)}")
        for name, m in mods.items():
            m.load_state_dict(state["models"][name])
        for name, o in self.optimizers().items():
            o.load_state_dict(state["optimizers"][name])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])

    #: The networks a compact policy file keeps: acting needs the encoder and the actor;
    #: the critics are kept for analyses of the learned values (Q maps, PCA by Q).
    POLICY_MODULES = ("encoder", "critic", "actor")

    def policy_state_dict(self) -> dict[str, Any]:
        """Encoder, critics and actor (no targets, SLT, optimisers or RNG): a run's compact
        policy file, loadable with `weights_only`."""
        mods = self.modules()
        return {"preset": self.preset, "models": {name: mods[name].state_dict() for name in self.POLICY_MODULES}}

    def load_policy_state_dict(self, state: Mapping[str, Any]) -> None:
        """Load `policy_state_dict()`; the target networks are set to the online ones."""
        if state["preset"] != self.preset:
            raise ValueError(f"policy is for preset {state['preset']!r}, agent is {self.preset!r}")
        mods = self.modules()
        for name in self.POLICY_MODULES:
            mods[name].load_state_dict(state["models"][name])
        self.target_encoder.load_state_dict(self.encoder.state_dict())
        self.target_critic.load_state_dict(self.critic.state_dict())

    def parameters(self) -> Iterator[nn.Parameter]:
        """Every trainable tensor (online networks and log alpha)."""
        seen: set[int] = set()
        for m in (self.encoder, self.critic, self.actor, *([self.slt] if self.slt else [])):
            for p in m.parameters():
                if id(p) not in seen:
                    seen.add(id(p))
                    yield p
        yield self.log_alpha
