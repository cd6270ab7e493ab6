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
from dataclasses import replace
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor, nn

from scenerep.models.cnn import ConvEncoder
from scenerep.models.heads import DoubleQHead, GaussianActor
from scenerep.models.mst import MultiStageTransformer
from scenerep.models.recurrent import RecurrentSceneEncoder
from scenerep.models.slt import SequentialLatentTransformer
from scenerep.scene.spaces import BEV, CANDIDATE_ROUTES, MOTION_HISTORY, OBS_KEYS, StateConfig
from scenerep.training.augment import random_rotation, random_shift
from scenerep.training.config import AgentConfig
from scenerep.training.replay import ReplayBatch

ACTION_DIM = 2

#: Paper variants (Table V ablations) and the SAC baselines: which parts an agent has.
#: `encoder`: "mst" (Section III-B), "lstm" (baseline 2, `models.recurrent`) or "cnn"
#: (DrQ, baseline 1, on raster frames; `models.cnn`, random-shift augmentation).
PRESETS: dict[str, dict[str, Any]] = {
    "scenerep": dict(encoder="mst", use_slt=True, use_routes=True, use_ego_routes=True),
    "mst": dict(encoder="mst", use_slt=False, use_routes=True, use_ego_routes=True),
    "mst-no-ego-routes": dict(encoder="mst", use_slt=False, use_routes=True, use_ego_routes=False),
    "mst-no-routes": dict(encoder="mst", use_slt=False, use_routes=False, use_ego_routes=False),
    "slt-no-routes": dict(encoder="mst", use_slt=True, use_routes=False, use_ego_routes=False),
    "sac-lstm": dict(encoder="lstm", use_slt=False),
    "drq": dict(encoder="cnn", use_slt=False),
}

#: Settings where a baseline's own paper differs from Table II (`original-code.md`);
#: applied as the defaults of that agent, still overridable on the CLI.
PRESET_DEFAULTS: dict[str, dict[str, Any]] = {
    "sac-lstm": dict(augment=False),  # plain SAC: upsilon is part of the Scene-Rep method
    "drq": dict(augment=False, batch_size=128, tau=0.01, init_alpha=0.1, lr=1e-4),
}


class UpdateLosses(NamedTuple):
    """The losses of one update (tensors with graphs) and detached statistics."""

    critic: Tensor
    actor: Tensor
    alpha: Tensor
    slt: Tensor | None
    stats: dict[str, Tensor]


class NonFiniteLossError(FloatingPointError):
    """A loss came out NaN or infinite; `loss_name` says which."""

    def __init__(self, loss_name: str, value: float) -> None:
        super().__init__(f"non-finite {loss_name}: {value}")
        self.loss_name = loss_name
        self.value = value


def state_config_from_space(obs_space: gym.spaces.Dict) -> StateConfig:
    """Recover the sizes of a `StateConfig` from an observation space's shapes."""
    n1, t_h, _ = obs_space[MOTION_HISTORY].shape
    _, n_k, t_k, _ = obs_space[CANDIDATE_ROUTES].shape
    return StateConfig(n_neighbours=n1 - 1, history_steps=t_h, num_routes=n_k, route_points=t_k)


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


class SceneRepAgent:
    """Encoder, target encoder, double Q (+ targets), actor, log alpha and optional SLT."""

    def __init__(
        self,
        state_cfg: StateConfig,
        config: AgentConfig | None = None,
        *,
        preset: str = "scenerep",
        device: str | torch.device = "cpu",
        seed: int = 0,
        image_channels: int | None = None,
    ) -> None:
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
        if PRESETS[preset]["encoder"] == "cnn" and not image_channels:
            raise ValueError(f"agent {preset!r} sees raster frames: the env needs `raster` set "
                             f"(observation key {BEV!r}), and image_channels its channel count")
        self.preset = preset
        self.config = cfg = config or AgentConfig()
        self.state_cfg = state_cfg
        self.device = torch.device(device)
        flags = PRESETS[preset]
        self.use_slt = flags["use_slt"] and cfg.slt_horizon >= 1
        self.num_updates = 0

        self.image = flags["encoder"] == "cnn"
        self.obs_keys: tuple[str, ...] = (BEV,) if self.image else OBS_KEYS
        with torch.random.fork_rng(devices=[]):  # seeded init without touching global RNG
            torch.manual_seed(seed)
            self.encoder: nn.Module
            if flags["encoder"] == "mst":
                self.encoder = MultiStageTransformer(
                    state_cfg,
                    width=cfg.width,
                    heads=cfg.heads,
                    use_routes=flags["use_routes"],
                    use_ego_routes=flags["use_ego_routes"],
                    type_embedding_dim=cfg.type_embedding_dim,
                    pos_scale=cfg.pos_scale,
                    speed_scale=cfg.speed_scale,
                )
            elif flags["encoder"] == "lstm":
                self.encoder = RecurrentSceneEncoder(state_cfg, width=cfg.width, hidden=cfg.lstm_hidden,
                                                     pos_scale=cfg.pos_scale, speed_scale=cfg.speed_scale)
            else:
                self.encoder = ConvEncoder(int(image_channels), width=cfg.width, channels=cfg.cnn_channels)
            self.encoder.to(self.device)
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
    def _views(self, batch: ReplayBatch) -> tuple[dict[str, Tensor], dict[str, Tensor] | None]:
        """Augmented view 1 of s_t..s_{t+max(T_f,1)} and view 2 of s_{t+1..t+T_f}."""
        cfg = self.config
        if self.slt is not None:
            have = batch.future_mask.shape[1] - 1
            if have < cfg.slt_horizon:
                raise ValueError(f"batch has future horizon {have}, the SLT needs {cfg.slt_horizon}")
            window = {k: v[:, : cfg.slt_horizon + 1] for k, v in batch.future_obs.items()}
        else:
            window = {k: torch.stack((batch.obs[k], batch.next_obs[k]), 1) for k in OBS_KEYS}
        view1 = window
        if cfg.augment:
            view1, _ = random_rotation(window, cfg.augment_max_angle, generator=self.generator)
        view2 = None
        if self.slt is not None:
            future = {k: v[:, 1:] for k, v in window.items()}
            view2, _ = random_rotation(future, cfg.augment_max_angle, generator=self.generator)
        return view1, view2

    def compute_losses(self, batch: ReplayBatch) -> UpdateLosses:
        """All losses of one update at the current parameters, from one encoding."""
        if self.image:
            return self._drq_losses(batch)
        cfg = self.config
        Tf = cfg.slt_horizon if self.slt is not None else 0
        alpha = self.log_alpha.exp().detach()
        view1, view2 = self._views(batch)
        s_t = {k: v[:, 0] for k, v in view1.items()}
        s_next = {k: v[:, 1] for k, v in view1.items()}

        with self._autocast():
            # ---- encode each state once ------------------------------------------------
            h_t = self.encoder(s_t)  # [B, D], gradient -> Phi (critic, SLT)
            h_mid = None  # h_{t+1}..h_{t+T_f-1}: SLT inputs, gradient -> Phi (SLT only)
            if Tf >= 2:
                h_mid = self.encoder({k: v[:, 1:Tf] for k, v in view1.items()})  # [B, Tf-1, D]
            with torch.no_grad():
                h_next = h_mid[:, 0].detach() if h_mid is not None else self.encoder(s_next)
                h_bar_next = self.target_encoder(s_next)
                target_encoder = self.target_encoder if self.target_projector is not None else self.encoder
                h_prime = target_encoder(view2) if view2 is not None else None  # SLT targets [B, Tf, D]

            # ---- critic, Eq. 9-10 --------------------------------------------------------
            with torch.no_grad():
                a_next, logp_next = self.actor.sample(h_next, self.generator)  # a' ~ pi(.|h_{t+1})
                q_bar_next = self.target_critic(h_bar_next, a_next).min(0).values  # min_i Q_bar_i
                y_q = q_bar_next - alpha * logp_next  # Eq. 10
                td_target = batch.reward[:, None] + cfg.gamma * (1.0 - batch.done[:, None]) * y_q
            q_2B1 = self.critic(h_t, batch.action)
            loss_critic = ((q_2B1 - td_target) ** 2).mean(dim=(1, 2)).sum()  # L_c(th1) + L_c(th2)

            # ---- actor, Eq. 11, on sg(h_t) -------------------------------------------------
            h_sg = h_t.detach()
            a_pi, logp_pi = self.actor.sample(h_sg, self.generator)
            q_pi = self.critic(h_sg, a_pi).min(0).values
            loss_actor = (alpha * logp_pi - q_pi).mean()

            # ---- temperature: J(alpha) = E[-alpha (log pi + H_target)] --------------------
            loss_alpha = -(self.log_alpha.exp() * (logp_pi.detach() + cfg.target_entropy)).mean()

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
        stats = {"alpha": alpha, "entropy": -logp_pi.detach().mean(), "q_mean": q_2B1.detach().mean(),
                 "latent_std": latent_spread(h_t)}
        if self.slt is not None:
            stats["slt_z_std"] = z_spread
        return UpdateLosses(loss_critic, loss_actor, loss_alpha, loss_slt, stats)

    def _drq_losses(self, batch: ReplayBatch) -> UpdateLosses:
        """DrQ (Kostrikov et al. 2021): critic loss averaged over M random-shift views of
        s_t, TD target averaged over K views of s_{t+1} (K = M = `drq_views`); the actor
        and temperature see the first view's latent with gradient stopped."""
        cfg = self.config
        K = cfg.drq_views
        alpha = self.log_alpha.exp().detach()
        B = batch.action.shape[0]

        def views(img: Tensor) -> Tensor:
            return torch.cat([random_shift(img, cfg.image_pad, generator=self.generator) for _ in range(K)])

        with self._autocast():
            h_t = self.encoder({BEV: views(batch.obs[BEV])})  # [K B, D]
            with torch.no_grad():
                img_next = views(batch.next_obs[BEV])
                h_next = self.encoder({BEV: img_next})
                h_bar_next = self.target_encoder({BEV: img_next})
                a_next, logp_next = self.actor.sample(h_next, self.generator)
                y_q = self.target_critic(h_bar_next, a_next).min(0).values - alpha * logp_next  # [K B, 1]
                y_q = y_q.view(K, B, 1).mean(0)  # average over the K target views
                td_target = batch.reward[:, None] + cfg.gamma * (1.0 - batch.done[:, None]) * y_q
            q_2X1 = self.critic(h_t, batch.action.repeat(K, 1))
            loss_critic = ((q_2X1 - td_target.repeat(K, 1)) ** 2).mean(dim=(1, 2)).sum()
            h_sg = h_t[:B].detach()
            a_pi, logp_pi = self.actor.sample(h_sg, self.generator)
            q_pi = self.critic(h_sg, a_pi).min(0).values
            loss_actor = (alpha * logp_pi - q_pi).mean()
            loss_alpha = -(self.log_alpha.exp() * (logp_pi.detach() + cfg.target_entropy)).mean()
        stats = {"alpha": alpha, "entropy": -logp_pi.detach().mean(), "q_mean": q_2X1.detach().mean(),
                 "latent_std": latent_spread(h_t[:B])}
        return UpdateLosses(loss_critic, loss_actor, loss_alpha, None, stats)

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

    def parameters(self) -> Iterator[nn.Parameter]:
        """Every trainable tensor (online networks and log alpha)."""
        seen: set[int] = set()
        for m in (self.encoder, self.critic, self.actor, *([self.slt] if self.slt else [])):
            for p in m.parameters():
                if id(p) not in seen:
                    seen.add(id(p))
                    yield p
        yield self.log_alpha


def make_agent(
    preset: str,
    obs_space: gym.spaces.Dict | StateConfig,
    config: AgentConfig | None = None,
    device: str | torch.device = "cpu",
    seed: int = 0,
    image_channels: int | None = None,
) -> SceneRepAgent:
    """Build one of `PRESETS` for an observation space (or its `StateConfig`; image
    agents then need `image_channels`)."""
    if isinstance(obs_space, StateConfig):
        state_cfg, channels = obs_space, image_channels
    else:
        state_cfg = state_config_from_space(obs_space)
        channels = obs_space[BEV].shape[0] if BEV in obs_space.spaces else image_channels
    config = replace(config) if config is not None else AgentConfig()
    return SceneRepAgent(state_cfg, config, preset=preset, device=device, seed=seed, image_channels=channels)
