"""DrQ (Kostrikov et al. 2021; paper baseline 1): SAC on raster frames with random-shift
augmentation, on the same SAC losses as the Scene-Rep agent (`SACAgent`'s named losses).

The critic loss is averaged over M random-shift views of s_t and the TD target over K
views of s_{t+1} (K = M = `drq_views`); the actor and temperature see the first view's
latent with gradient stopped. The encoder is a CNN (`models.cnn.ConvEncoder`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from scenerep.agents.augment import random_shift
from scenerep.agents.sac import SACAgent, UpdateLosses
from scenerep.data.replay import ReplayBatch
from scenerep.scene.spaces import BEV


class DrQAgent(SACAgent):
    """`SACAgent` whose encoder sees the stacked raster frames (key `bev`), with DrQ's
    augmented critic and target."""

    obs_keys = (BEV,)

    def compute_losses(self, batch: ReplayBatch) -> UpdateLosses:
        """All losses of one update at the current parameters (no SLT)."""
        cfg = self.config
        if batch.nstep_reward is not None:
            raise ValueError("drq has no n-step targets (n_step 1); they are for the vector-state SAC agents")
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
                soft_value = self.soft_target_value(h_next, h_bar_next, alpha)  # [K B, 1]
                td_target = self.td_target(batch, soft_value.view(K, B, 1).mean(0))  # mean over K views
            q_2X1 = self.critic(h_t, batch.action.repeat(K, 1))
            loss_critic = self.critic_loss(q_2X1, td_target.repeat(K, 1))
            loss_actor, loss_alpha, logp_pi = self.actor_and_temperature_losses(h_t[:B], alpha)
        return UpdateLosses(loss_critic, loss_actor, loss_alpha, None, self.statistics(alpha, logp_pi, q_2X1, h_t[:B]))
