"""PPO baseline: GAE, clipped surrogate, log-prob from u, gradient routing, persistence, learning."""

from __future__ import annotations

import io

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

from scenerep.agents.common import NonFiniteLossError
from scenerep.agents.ppo import PPOAgent, PPOConfig, clipped_surrogate
from scenerep.data.rollout import RolloutBuffer, compute_gae

SPACE = gym.spaces.Dict({"x": gym.spaces.Box(-1.0, 1.0, (2,), np.float32)})
SMALL = PPOConfig(rollout_steps=64, epochs=2, minibatch_size=16, latent_dim=32)


class MLPEncoder(nn.Module):
    """obs {'x': [B, 2]} -> [B, 32] (two layers)."""

    def __init__(self, width: int = 32) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(2, width), nn.Tanh(), nn.Linear(width, width), nn.Tanh())

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.net(obs["x"])


def make_agent(config: PPOConfig = SMALL, seed: int = 0, encoder: nn.Module | None = None) -> PPOAgent:
    if encoder is None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            encoder = MLPEncoder()
    return PPOAgent(encoder, 32, config, seed=seed, obs_space=SPACE)


def target(x: np.ndarray) -> float:
    return float(0.5 * x[0] - 0.3 * x[1])


def bandit_rollout(agent: PPOAgent, rng: np.random.Generator) -> tuple[RolloutBuffer, float]:
    """One-step contextual bandit: every step terminates; reward -(a0 - target(x))^2."""
    buf = agent.new_rollout()
    rewards = []
    while not buf.full:
        obs = {"x": rng.uniform(-1, 1, 2).astype(np.float32)}
        a, u, logp, v = agent.act_with_info(obs)
        r = -((a[0] - target(obs["x"])) ** 2)
        rewards.append(r)
        buf.add(obs, u, a, logp, v, r, terminated=True, truncated=False)
    buf.finish(last_value=0.0)
    return buf, float(np.mean(rewards))


def snapshot(module: nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in module.named_parameters()}


# ---------------------------------------------------------------------- GAE
def test_gae_hand_computed_with_termination():
    # gamma 0.9, lambda 0.8 (gamma*lambda = 0.72), terminated at t=1, last_value 3.
    # t=3: delta = 4 + 0.9*3 - 2 = 4.7                A3 = 4.7
    # t=2: delta = 3 + 0.9*2 - 1.5 = 3.3              A2 = 3.3 + 0.72*4.7 = 6.684
    # t=1: terminated, delta = 2 + 0 - 1 = 1.0        A1 = 1.0 (no carry)
    # t=0: delta = 1 + 0.9*1 - 0.5 = 1.4              A0 = 1.4 + 0.72*1.0 = 2.12
    adv, ret = compute_gae(
        [1.0, 2.0, 3.0, 4.0], [0.5, 1.0, 1.5, 2.0], [0, 1, 0, 0], [0, 0, 0, 0], 3.0, 0.9, 0.8
    )
    np.testing.assert_allclose(adv, [2.12, 1.0, 6.684, 4.7], rtol=1e-12)
    np.testing.assert_allclose(ret, [2.62, 2.0, 8.184, 6.7], rtol=1e-12)


def test_gae_truncation_bootstraps_from_next_value():
    rewards, values = [1.0, 2.0, 3.0, 4.0], [0.5, 1.0, 1.5, 2.0]
    # Truncated at t=1 with V(final obs) = 10: delta1 = 2 + 0.9*10 - 1 = 10, no carry into t=1;
    # A0 = 1.4 + 0.72*10 = 8.6. Truncated at t=3 with V = 5 (not last_value 3): delta3 = 6.5.
    nv = [0.0, 10.0, 0.0, 5.0]
    adv, _ = compute_gae(rewards, values, [0, 0, 0, 0], [0, 1, 0, 1], 3.0, 0.9, 0.8, next_values_T=nv)
    np.testing.assert_allclose(adv, [8.6, 10.0, 3.3 + 0.72 * 6.5, 6.5], rtol=1e-12)
    # terminated wins over truncated: no bootstrap at all
    adv2, _ = compute_gae(rewards, values, [0, 1, 0, 0], [0, 1, 0, 0], 3.0, 0.9, 0.8, next_values_T=nv)
    np.testing.assert_allclose(adv2[:2], [2.12, 1.0], rtol=1e-12)
    with pytest.raises(ValueError, match="next_values_T"):
        compute_gae(rewards, values, [0, 0, 0, 0], [0, 1, 0, 0], 3.0, 0.9, 0.8)

    # the buffer carries next_value into the same computation
    buf = RolloutBuffer(SPACE, 4, gamma=0.9, gae_lambda=0.8)
    for t in range(4):
        trunc = t in (1, 3)
        buf.add({"x": np.zeros(2)}, np.zeros(2), np.zeros(2), 0.0, values[t], rewards[t], False, trunc,
                next_value=nv[t] if trunc else None)
    adv_buf, _ = buf.finish(last_value=3.0)
    np.testing.assert_allclose(adv_buf, adv, rtol=1e-6)
    with pytest.raises(ValueError, match="next_value"):
        RolloutBuffer(SPACE, 2).add({"x": np.zeros(2)}, np.zeros(2), np.zeros(2), 0.0, 0.0, 0.0, False, True)


def test_minibatches_cover_the_rollout_once_per_pass():
    buf = RolloutBuffer(SPACE, 10)
    for t in range(10):
        buf.add({"x": np.full(2, t)}, np.zeros(2), np.zeros(2), 0.0, 0.0, float(t), True, False)
    buf.finish(0.0)
    batches = list(buf.minibatches(4, torch.Generator().manual_seed(0)))
    assert [len(b.ret) for b in batches] == [4, 4, 2]
    seen = torch.cat([b.obs["x"][:, 0] for b in batches])
    assert sorted(seen.tolist()) == list(range(10))
    assert all(torch.equal(b.ret, b.obs["x"][:, 0]) for b in batches)  # rows stay aligned


# ---------------------------------------------------------------------- policy math
def test_clipped_objective_has_zero_gradient_outside_the_trust_region():
    clip = 0.2
    logp_old = torch.zeros(2)
    adv = torch.tensor([1.0, -1.0])
    # ratio 1.5 with A > 0 and ratio 0.5 with A < 0: both clipped in the advantage's favour
    logp_new = torch.log(torch.tensor([1.5, 0.5])).requires_grad_(True)
    loss, ratio = clipped_surrogate(logp_new, logp_old, adv, clip)
    (g,) = torch.autograd.grad(loss, logp_new)
    torch.testing.assert_close(ratio.detach(), torch.tensor([1.5, 0.5]))
    assert torch.equal(g, torch.zeros(2))
    # inside the region (and outside against the advantage) the gradient is -ratio*A/B
    logp_in = torch.log(torch.tensor([1.1, 1.5])).requires_grad_(True)
    loss, _ = clipped_surrogate(logp_in, logp_old, adv, clip)
    (g,) = torch.autograd.grad(loss, logp_in)
    torch.testing.assert_close(g, torch.tensor([-1.1 / 2, 1.5 / 2]))


def test_log_prob_from_stored_u_matches_sampling():
    agent = make_agent()
    with torch.no_grad():
        agent.actor.mean.bias[0] += 12.0  # dim 0 saturates: tanh(u) == 1 exactly in float32
    h = torch.randn(256, 32, generator=torch.Generator().manual_seed(3)) * 3
    with torch.no_grad():
        a, u, logp = agent.actor.sample_pre_tanh(h, torch.Generator().manual_seed(7))
        a_ref, logp_ref = agent.actor.sample(h, torch.Generator().manual_seed(7))
        logp_again = agent.actor.log_prob(h, u)
    assert (a[:, 0] == 1.0).sum() > 100  # atanh(a) would be infinite here
    torch.testing.assert_close(a, a_ref)
    assert torch.equal(logp_again, logp)  # the update's recomputation is the collection value
    torch.testing.assert_close(logp, logp_ref, rtol=1e-5, atol=1e-4)  # = GaussianActor.sample's
    assert torch.isfinite(logp).all()


# ---------------------------------------------------------------------- gradient routing
def test_update_moves_every_trainable_parameter_and_nothing_frozen():
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        enc = MLPEncoder()
    enc.net[0].requires_grad_(False)  # a frozen first layer
    agent = make_agent(encoder=enc)
    frozen = snapshot(enc.net[0])
    before = {name: snapshot(m) for name, m in agent.modules().items()}
    buf, _ = bandit_rollout(agent, np.random.default_rng(0))
    stats = agent.update(buf)
    for name, m in agent.modules().items():
        for pname, p in m.named_parameters():
            if p.requires_grad:
                assert not torch.equal(before[name][pname], p), f"{name}.{pname} did not move"
    assert all(torch.equal(frozen[n], p) for n, p in enc.net[0].named_parameters())
    expected = {"loss_policy", "loss_value", "entropy", "loss_total", "approx_kl", "clip_fraction",
                "grad_norm", "explained_variance"}
    assert set(stats) == expected
    assert all(isinstance(v, float) for v in stats.values())
    assert 0.0 <= stats["clip_fraction"] <= 1.0 and stats["approx_kl"] >= 0.0


def test_value_loss_never_reaches_the_actor_and_policy_loss_never_the_value_head():
    agent = make_agent()
    buf, _ = bandit_rollout(agent, np.random.default_rng(1))
    batch = next(buf.minibatches(32, torch.Generator().manual_seed(0)))
    losses = agent.compute_losses(batch)
    actor_params = list(agent.actor.parameters())
    value_params = list(agent.value_head.parameters())
    g_actor = torch.autograd.grad(losses.value, actor_params, retain_graph=True, allow_unused=True)
    assert all(g is None or torch.count_nonzero(g) == 0 for g in g_actor)
    g_enc = torch.autograd.grad(losses.value, list(agent.encoder.parameters()), retain_graph=True)
    assert any(torch.count_nonzero(g) > 0 for g in g_enc)  # shared encoder learns from the value
    for term in (losses.policy, losses.entropy):
        g_val = torch.autograd.grad(term, value_params, retain_graph=True, allow_unused=True)
        assert all(g is None or torch.count_nonzero(g) == 0 for g in g_val)
    g_pol = torch.autograd.grad(losses.policy, actor_params, retain_graph=True)
    assert any(torch.count_nonzero(g) > 0 for g in g_pol)
    cfg = agent.config
    total = losses.policy + cfg.value_coef * losses.value - cfg.entropy_coef * losses.entropy
    torch.testing.assert_close(losses.total, total)

    # a value-only step leaves the actor head where it was
    actor_before = snapshot(agent.actor)
    agent.optimizer.zero_grad()
    (agent.config.value_coef * losses.value).backward()
    agent.optimizer.step()
    assert all(torch.equal(actor_before[n], p) for n, p in agent.actor.named_parameters())


def test_nan_loss_raises():
    agent = make_agent()
    buf, _ = bandit_rollout(agent, np.random.default_rng(2))
    buf.rewards[3] = np.nan
    buf.finish(0.0)
    before = snapshot(agent.encoder)
    with pytest.raises(NonFiniteLossError):
        agent.update(buf)
    assert all(torch.equal(before[n], p) for n, p in agent.encoder.named_parameters())


# ---------------------------------------------------------------------- persistence, determinism
def test_state_dict_round_trip_gives_identical_actions():
    a = make_agent(seed=0)
    a.update(bandit_rollout(a, np.random.default_rng(0))[0])
    f = io.BytesIO()
    torch.save(a.state_dict(), f)
    f.seek(0)
    b = make_agent(seed=5)
    b.load_state_dict(torch.load(f, weights_only=True))
    obs = {"x": np.random.default_rng(9).uniform(-1, 1, (16, 2)).astype(np.float32)}
    np.testing.assert_array_equal(a.act(obs, deterministic=True), b.act(obs, deterministic=True))
    np.testing.assert_array_equal(a.act(obs), b.act(obs))  # generator state restored too
    assert a.act({"x": obs["x"][0]}).shape == (2,)  # single obs -> [2]
    assert isinstance(a.value({"x": obs["x"][0]}), float)
    np.testing.assert_allclose(a.value(obs), b.value(obs))
    assert b.num_updates == 1


def test_seeded_determinism():
    def run(seed: int):
        agent = make_agent(seed=seed)
        obs = {"x": np.linspace(-1, 1, 8, dtype=np.float32).reshape(4, 2)}
        acts = agent.act(obs)
        stats = agent.update(bandit_rollout(agent, np.random.default_rng(0))[0])
        return acts, stats, snapshot(agent.actor)

    a1, s1, p1 = run(0)
    a2, s2, p2 = run(0)
    a3, _, _ = run(1)
    np.testing.assert_array_equal(a1, a2)
    assert s1 == s2
    assert all(torch.equal(p1[n], p2[n]) for n in p1)
    assert not np.array_equal(a1, a3)


def test_config_dict_round_trip():
    cfg = PPOConfig(lr=1e-3, epochs=3)
    assert PPOConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        PPOConfig.from_dict({**cfg.to_dict(), "bogus": 1})


# ---------------------------------------------------------------------- learning
def test_learns_a_contextual_bandit():
    cfg = PPOConfig(rollout_steps=128, epochs=10, minibatch_size=32, latent_dim=32)
    agent = make_agent(cfg, seed=0)
    rng = np.random.default_rng(0)
    eval_x = np.random.default_rng(123).uniform(-1, 1, (512, 2)).astype(np.float32)
    eval_t = 0.5 * eval_x[:, 0] - 0.3 * eval_x[:, 1]

    def mean_reward() -> float:
        a = agent.act({"x": eval_x})
        return float(np.mean(-((a[:, 0] - eval_t) ** 2)))

    before = mean_reward()
    for _ in range(30):
        buf, _ = bandit_rollout(agent, rng)
        agent.update(buf)
    after = mean_reward()
    print(f"bandit mean reward {before:.3f} -> {after:.3f}")
    assert after > before + 0.2 and after > -0.1
