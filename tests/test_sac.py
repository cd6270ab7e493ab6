"""SceneRepAgent: gradient routing per loss, Polyak, determinism, save/load, NaN guard."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from scenerep.agents.common import NonFiniteLossError
from scenerep.agents.sac import SACConfig
from scenerep.bench.learner import bench_learner, fill_replay, random_scene
from scenerep.data.replay import ReplayBatch, ReplayBuffer
from scenerep.registry import PRESETS, build_agent
from scenerep.scene.spaces import StateConfig, observation_space

CFG = StateConfig(n_neighbours=2, history_steps=4, num_routes=2, route_points=4)
AGENT_CFG = SACConfig(
    width=16,
    heads=2,
    type_embedding_dim=4,
    critic_hidden=(32, 16),
    actor_hidden=(32, 16),
    slt_projector_hidden=32,
    batch_size=8,
)


@pytest.fixture(scope="module")
def batches() -> list[ReplayBatch]:
    buf = ReplayBuffer(CFG, capacity=300, future_horizon=AGENT_CFG.slt_horizon, seed=0)
    fill_replay(buf, np.random.default_rng(0), 200, mean_episode_length=15, state_cfg=CFG)
    return [buf.sample(8) for _ in range(4)]


def agent(preset: str = "scenerep", seed: int = 0, **cfg):
    config = SACConfig(**{**AGENT_CFG.to_dict(), **cfg})
    return build_agent(preset, observation_space(CFG), config, seed=seed)


def snapshot(module: torch.nn.Module | None) -> dict[str, torch.Tensor]:
    return {} if module is None else {n: p.detach().clone() for n, p in module.named_parameters()}


def moved(before: dict[str, torch.Tensor], module: torch.nn.Module | None) -> bool:
    after = snapshot(module)
    return any(not torch.equal(before[n], after[n]) for n in before)


def grads_reach(loss: torch.Tensor, module: torch.nn.Module) -> bool:
    params = [p for p in module.parameters() if p.requires_grad]
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return any(g is not None and torch.count_nonzero(g) > 0 for g in grads)


def test_gradient_flow_of_each_loss(batches):
    ag = agent()
    losses = ag.compute_losses(batches[0])
    # Critic loss: encoder and Q heads, never the actor (a' is sampled under no_grad).
    assert grads_reach(losses.critic, ag.encoder) and grads_reach(losses.critic, ag.critic)
    assert not grads_reach(losses.critic, ag.actor) and not grads_reach(losses.critic, ag.slt)
    # Actor loss: actor only -- the latent is detached, so never the encoder.
    assert grads_reach(losses.actor, ag.actor)
    assert not grads_reach(losses.actor, ag.encoder) and not grads_reach(losses.actor, ag.slt)
    # SLT loss: encoder, transition model, projector, predictor; never Q heads or actor.
    assert grads_reach(losses.slt, ag.encoder)
    for part in (ag.slt.transition_model, ag.slt.projector, ag.slt.predictor):
        assert grads_reach(losses.slt, part)
    assert not grads_reach(losses.slt, ag.critic) and not grads_reach(losses.slt, ag.actor)
    # Alpha loss: log alpha only.
    g = torch.autograd.grad(losses.alpha, [ag.log_alpha], retain_graph=True)[0]
    assert g != 0
    assert not grads_reach(losses.alpha, ag.actor)


@pytest.mark.parametrize(
    "only, expect_moved, expect_still",
    [
        ("actor", {"actor"}, {"encoder", "critic", "slt"}),
        ("slt", {"encoder", "slt"}, {"critic", "actor"}),
        ("critic", {"encoder", "critic"}, {"actor", "slt"}),
    ],
)
def test_each_optimiser_moves_only_its_parameters(batches, only, expect_moved, expect_still):
    ag = agent()
    for name, opt in ag.optimizers().items():
        if name != only:
            for group in opt.param_groups:
                group["lr"] = 0.0
    mods = {"encoder": ag.encoder, "critic": ag.critic, "actor": ag.actor, "slt": ag.slt}
    before = {n: snapshot(m) for n, m in mods.items()}
    ag.update(batches[0])
    for n in expect_moved:
        assert moved(before[n], mods[n]), n
    for n in expect_still:
        assert not moved(before[n], mods[n]), n


@pytest.mark.parametrize("preset", ["mst", "scenerep"])
def test_targets_follow_polyak_exactly(batches, preset):
    ag = agent(preset)
    if ag.slt_optimizer is not None:  # the SLT step moves the encoder after the Polyak update
        for group in ag.slt_optimizer.param_groups:
            group["lr"] = 0.0
    tau = ag.config.tau
    t_enc, t_q = snapshot(ag.target_encoder), snapshot(ag.target_critic)
    # Targets start as copies of the online networks.
    assert all(torch.equal(t_enc[n], p) for n, p in ag.encoder.named_parameters())
    ag.update(batches[0])
    ag.update(batches[1])  # second step: online and target differ now
    t_enc, t_q = snapshot(ag.target_encoder), snapshot(ag.target_critic)
    ag.update(batches[2])
    for before, online, target in ((t_enc, ag.encoder, ag.target_encoder), (t_q, ag.critic, ag.target_critic)):
        for n, p in online.named_parameters():
            expected = torch.add(before[n] * (1.0 - tau), p.detach(), alpha=tau)
            assert torch.equal(dict(target.named_parameters())[n], expected), n
    assert not any(p.requires_grad for p in ag.target_encoder.parameters())


def test_seeded_determinism(batches):
    a, b = agent(seed=3), agent(seed=3)
    for batch in batches[:2]:
        assert a.update(batch) == b.update(batch)
    for (n, p), (_, q) in zip(a.encoder.named_parameters(), b.encoder.named_parameters()):
        assert torch.equal(p, q), n
    obs = random_scene(np.random.default_rng(1), CFG)
    assert np.array_equal(a.act(obs), b.act(obs))
    c = agent(seed=4)
    assert not np.array_equal(a.act(obs, deterministic=True), c.act(obs, deterministic=True))


def test_state_dict_roundtrip_gives_identical_actions(batches):
    a = agent(seed=0)
    for batch in batches[:2]:
        a.update(batch)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = agent(seed=99)
    b.load_state_dict(torch.load(buf, weights_only=True))
    obs = random_scene(np.random.default_rng(2), CFG, (3,))
    assert np.array_equal(a.act(obs, deterministic=True), b.act(obs, deterministic=True))
    assert np.array_equal(a.act(obs), b.act(obs))  # generator restored too
    assert a.update(batches[2]) == b.update(batches[2])  # optimiser states restored
    assert b.num_updates == 3 and b.alpha == a.alpha
    with pytest.raises(ValueError, match="preset"):
        agent("mst").load_state_dict(a.state_dict())


@pytest.mark.parametrize("preset", sorted(p for p, f in PRESETS.items() if f["encoder"] != "cnn"))
def test_presets_update_and_act(batches, preset):
    """Every vector-state preset (DrQ's image agent: tests/test_baselines.py)."""
    ag = build_agent(preset, observation_space(CFG), AGENT_CFG, seed=0)
    out = ag.update(batches[0])
    for key in ("loss_critic", "loss_actor", "loss_alpha", "alpha", "entropy", "q_mean"):
        assert key in out and np.isfinite(out[key])
    assert ("loss_slt" in out) == PRESETS[preset]["use_slt"]  # absent, not zero, without an SLT
    assert np.isfinite(out.get("loss_slt", 0.0))
    a = ag.act(random_scene(np.random.default_rng(0), CFG))
    assert a.shape == (2,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)


def test_alpha_starts_at_one_and_moves(batches):
    ag = agent()
    assert ag.alpha == 1.0
    out = ag.update(batches[0])
    assert out["alpha"] == 1.0 and ag.alpha != 1.0


def test_non_finite_loss_is_named(batches):
    ag = agent()
    bad = batches[0]._replace(reward=torch.full_like(batches[0].reward, float("nan")))
    before = snapshot(ag.encoder)
    with pytest.raises(NonFiniteLossError, match="loss_critic") as err:
        ag.update(bad)
    assert err.value.loss_name == "loss_critic"
    assert not moved(before, ag.encoder)  # nothing was stepped


def test_slt_lr_scale_scales_only_the_slt_step(batches):
    """Adam's first step moves each parameter by about its learning rate: with the SLT's
    rate scaled by 0.1, the SLT-only parameters move a tenth as far, the critic's the same."""
    def first_step(scale):
        ag = agent(slt_lr_scale=scale)
        slt0, critic0 = snapshot(ag.slt.transition_model), snapshot(ag.critic)
        ag.update(batches[0])
        slt_move = max((p.detach() - slt0[n]).abs().max().item() for n, p in ag.slt.transition_model.named_parameters())
        critic_move = [p.detach() - critic0[n] for n, p in ag.critic.named_parameters()]
        return slt_move, critic_move

    slt_full, critic_full = first_step(1.0)
    slt_tenth, critic_tenth = first_step(0.1)
    assert slt_tenth == pytest.approx(0.1 * slt_full, rel=0.05)
    assert all(torch.equal(a, b) for a, b in zip(critic_full, critic_tenth))
    with pytest.raises(ValueError, match="slt_lr_scale"):
        SACConfig(slt_lr_scale=0.0)


def test_bf16_autocast_update(batches):
    ag = agent(bf16_autocast=True)
    out = ag.update(batches[0])
    assert all(np.isfinite(v) for v in out.values())


def test_bench_learner_smoke(tmp_path):
    cfg = SACConfig(**{**AGENT_CFG.to_dict(), "buffer_size": 200})
    res = bench_learner(tmp_path / "bench.json", iters=1, warmup=1, config=cfg, fill=100)
    for key in ("full_update_ms", "mlp_sac_update_ms", "ratio", "replay_bytes_per_transition"):
        assert res[key] > 0
    assert (tmp_path / "bench.json").exists()
    every = bench_learner(None, iters=1, warmup=1, config=SACConfig(**{**cfg.to_dict(), "update_every": 4}), fill=100)
    assert every["agent_step_ms"] == pytest.approx(every["full_update_ms"] / 4, rel=1e-2)
    assert every["minutes_per_100k"] == pytest.approx(every["agent_step_ms"] * 100_000 / 60_000, rel=1e-2)


def test_slt_target_spread_tells_varied_targets_from_collapsed_ones():
    """`slt_z_std` is about 1/sqrt(D) for varied unit targets and 0 when the projector maps
    every latent to one direction (the collapse a stop-gradient cosine loss can fall into)."""
    from scenerep.models.slt import SequentialLatentTransformer

    torch.manual_seed(0)
    slt = SequentialLatentTransformer(latent_dim=64, projector_hidden=128)
    h_BTD = torch.randn(256, 3, 64)
    varied = float(slt.target_spread(h_BTD))
    assert 0.5 / 64**0.5 < varied < 1.5 / 64**0.5
    with torch.no_grad():  # collapse: zero weights in the last layer, the bias alone remains
        slt.projector[-1].weight.zero_()
    assert float(slt.target_spread(h_BTD)) < 1e-6
    # the default projector keeps the parameter names of earlier checkpoints
    assert sorted(slt.projector.state_dict()) == ["0.bias", "0.weight", "2.bias", "2.weight"]


def test_projector_batchnorm_removes_the_direction_all_targets_share():
    """Latents that are alike up to small per-state differences (as at initialisation) give
    near-collapsed targets through the plain projector, and spread ones through SimSiam's
    batch-normalised projector, which a state-blind prediction can no longer match."""
    from scenerep.models.slt import SequentialLatentTransformer

    torch.manual_seed(0)
    h_BTD = torch.randn(64) + 0.05 * torch.randn(128, 3, 64)
    plain = SequentialLatentTransformer(latent_dim=64, projector_hidden=128)
    bn = SequentialLatentTransformer(latent_dim=64, projector_hidden=128, projector_batchnorm=True)
    assert float(plain.target_spread(h_BTD)) < 0.3 / 64**0.5
    assert float(bn.target_spread(h_BTD)) > 0.7 / 64**0.5

    def blind_cos(slt) -> float:  # cosine a state-blind prediction (the mean target) reaches
        with torch.no_grad():
            z = slt.projector(h_BTD).flatten(0, 1)
        return float(torch.nn.functional.cosine_similarity(z, z.mean(0, keepdim=True)).mean())

    assert blind_cos(plain) > 0.9 and blind_cos(bn) < 0.5
    actions, valid = torch.zeros(128, 3, 2), torch.ones(128, 3, dtype=torch.bool)
    loss, spread = bn.loss(h_BTD, actions, h_BTD, valid, return_spread=True)
    assert torch.isfinite(loss) and abs(float(spread) - float(bn.target_spread(h_BTD))) < 0.05 / 64**0.5


def test_projector_batchnorm_agent_trains_saves_and_loads(batches, tmp_path):
    """With the BatchNorm projector the SLT loss still moves only encoder and SLT, and the
    agent (BatchNorm buffers included) saves and loads to identical further updates."""
    ag = agent(slt_projector_batchnorm=True)
    losses = ag.compute_losses(batches[0])
    assert grads_reach(losses.slt, ag.encoder) and grads_reach(losses.slt, ag.slt.projector)
    assert not grads_reach(losses.slt, ag.critic) and not grads_reach(losses.slt, ag.actor)
    out = ag.update(batches[0])
    assert np.isfinite(out["loss_slt"]) and out["slt_z_std"] > 0
    torch.save(ag.state_dict(), tmp_path / "a.pt")
    other = agent(seed=1, slt_projector_batchnorm=True)
    other.load_state_dict(torch.load(tmp_path / "a.pt", weights_only=True))
    for (name, a), b in zip(ag.slt.state_dict().items(), other.slt.state_dict().values()):
        assert torch.equal(a, b), name
    assert ag.update(batches[1]) == other.update(batches[1])


def test_projector_batchnorm_needs_two_rows():
    with pytest.raises(ValueError, match="slt_projector_batchnorm"):
        SACConfig(slt_projector_batchnorm=True, batch_size=1, slt_horizon=1)


def _slt_loss_at(ag, batch, state):
    ag.generator.set_state(state)  # the same augmentation draws each time
    return float(ag.compute_losses(batch).slt.detach())


def test_momentum_slt_targets_come_from_the_target_networks(batches):
    """`slt_target="momentum"`: the targets come from the target encoder and the momentum
    projector (perturbing either changes the loss); `online` ignores the target encoder."""
    for target in ("online", "momentum"):
        ag = agent(slt_target=target)
        state = ag.generator.get_state()
        base = _slt_loss_at(ag, batches[0], state)
        with torch.no_grad():
            for p in ag.target_encoder.parameters():
                p.add_(0.5 * torch.randn_like(p))
        assert (_slt_loss_at(ag, batches[0], state) != base) == (target == "momentum"), target
    ag = agent(slt_target="momentum")
    state = ag.generator.get_state()
    base = _slt_loss_at(ag, batches[0], state)
    with torch.no_grad():
        for p in ag.target_projector.parameters():
            p.add_(0.5 * torch.randn_like(p))
    assert _slt_loss_at(ag, batches[0], state) != base
    # The loss still moves only encoder and SLT; the momentum copies take no gradient.
    losses = ag.compute_losses(batches[0])
    assert grads_reach(losses.slt, ag.encoder) and grads_reach(losses.slt, ag.slt.projector)
    assert not grads_reach(losses.slt, ag.critic) and not grads_reach(losses.slt, ag.actor)
    assert not any(p.requires_grad for p in ag.target_projector.parameters())
    assert agent("mst", slt_target="momentum").target_projector is None  # no SLT, no copy


def test_momentum_projector_follows_polyak_and_saves(batches, tmp_path):
    ag = agent(slt_target="momentum")
    assert all(torch.equal(a, b) for a, b in zip(ag.target_projector.parameters(), ag.slt.projector.parameters()))
    ag.update(batches[0])
    before = snapshot(ag.target_projector)
    ag.update(batches[1])
    tau = ag.config.tau
    for n, p in ag.slt.projector.named_parameters():
        expected = torch.add(before[n] * (1.0 - tau), p.detach(), alpha=tau)
        assert torch.equal(dict(ag.target_projector.named_parameters())[n], expected), n
    torch.save(ag.state_dict(), tmp_path / "a.pt")
    other = agent(seed=1, slt_target="momentum")
    other.load_state_dict(torch.load(tmp_path / "a.pt", weights_only=True))
    assert ag.update(batches[2]) == other.update(batches[2])
    with pytest.raises(ValueError, match="state has models"):  # an online-target agent cannot take it
        agent(seed=1).load_state_dict(torch.load(tmp_path / "a.pt", weights_only=True))


def test_unknown_slt_target_names_the_valid_ones():
    with pytest.raises(ValueError, match="unknown slt_target 'ema'; valid: online, momentum"):
        SACConfig(slt_target="ema")


def test_the_authors_slt_setting_rotates_nothing_and_targets_move_only_by_polyak():
    """`scenerep-authors`: momentum targets (target encoder, momentum projector), T_G = 10,
    neither view rotated; the target networks never take a gradient."""
    from scenerep.registry import default_config

    small = ("width", "heads", "type_embedding_dim", "critic_hidden", "actor_hidden", "slt_projector_hidden",
             "batch_size")
    cfg = default_config("scenerep-authors", **{k: getattr(AGENT_CFG, k) for k in small})
    assert (cfg.slt_target, cfg.slt_horizon, cfg.augment, cfg.slt_target_augment) == ("momentum", 10, False, False)
    buf = ReplayBuffer(CFG, capacity=400, future_horizon=10, seed=0)
    fill_replay(buf, np.random.default_rng(1), 300, mean_episode_length=20, state_cfg=CFG)
    batch = buf.sample(8)
    ag = build_agent("scenerep-authors", observation_space(CFG), cfg, seed=0)
    view1, view2, s_nstep = ag._views(batch)
    for k, v in batch.future_obs.items():
        assert torch.equal(view1[k], v[:, :11]) and torch.equal(view2[k], v[:, 1:11])
    assert s_nstep is None
    losses = ag.compute_losses(batch)
    for module in (ag.target_encoder, ag.target_projector, ag.target_critic):
        assert all(not p.requires_grad for p in module.parameters())
        assert not any(p.grad is not None for p in module.parameters())
    before = snapshot(ag.target_projector), snapshot(ag.target_encoder)
    projector = {n: p.detach().clone() for n, p in ag.target_projector.named_parameters()}
    ag.update(batch)
    # the momentum copies moved by Polyak only: (1 - tau) old + tau online, exactly
    for n, p in ag.target_projector.named_parameters():
        online = dict(ag.slt.projector.named_parameters())[n]
        assert not torch.equal(p, projector[n])
        torch.testing.assert_close(p, (1 - cfg.tau) * projector[n] + cfg.tau * online.detach(), rtol=0, atol=1e-6)
    assert moved(before[1], ag.target_encoder) and losses.slt is not None


def test_nstep_targets_reach_the_critic_and_one_step_is_unchanged(batches):
    """`n_step` 3: the TD target uses the batch's n-step fields (a different loss from the
    one-step target on the same transitions); without them the update is Algorithm 1's."""
    buf = ReplayBuffer(CFG, capacity=300, future_horizon=AGENT_CFG.slt_horizon, seed=0)
    fill_replay(buf, np.random.default_rng(0), 200, mean_episode_length=15, state_cfg=CFG)
    idx = np.flatnonzero(buf.sampleable())[:8]
    one, three = buf.sample(8, idx), buf.sample(8, idx, n_step=3, gamma=AGENT_CFG.gamma)
    a1, a3 = agent(n_step=3), agent(n_step=3)
    l1, l3 = a1.compute_losses(one).critic, a3.compute_losses(three).critic
    assert torch.isfinite(l3) and not torch.equal(l1, l3)
    ref = agent()  # n_step 1 (default) on the one-step batch: the same loss as the n_step-3 agent gets there
    torch.testing.assert_close(ref.compute_losses(one).critic, l1, rtol=0, atol=0)
    assert agent("mst", n_step=3).update(three)["loss_critic"] > 0
    from scenerep.envs.scenario_env import env_observation_space
    from scenerep.registry import default_config
    from scenerep.scene.raster import RasterConfig

    with pytest.raises(ValueError, match="n-step"):
        build_agent("drq", env_observation_space(CFG, RasterConfig()), default_config("drq", n_step=3))


@pytest.mark.slow
def test_compiled_encoders_give_the_eager_losses(batches):
    """`train --compile`: the compiled scenerep agent's updates match the eager agent's
    (same seed, same batches) to float rounding, and its state dict is the eager one's."""
    eager, compiled = agent(), agent()
    compiled.compile_encoders()
    assert compiled.state_dict()["models"].keys() == eager.state_dict()["models"].keys()
    for b in batches[:2]:
        le, lc = eager.update(b), compiled.update(b)
        for key in ("loss_critic", "loss_actor", "loss_slt"):
            assert lc[key] == pytest.approx(le[key], rel=1e-4, abs=1e-5), key
    obs = {k: torch.as_tensor(v) for k, v in random_scene(np.random.default_rng(1), CFG).items()}
    assert np.allclose(compiled.act(obs, deterministic=True), eager.act(obs, deterministic=True), atol=1e-5)


@pytest.mark.parametrize("backup", [True, False])
def test_backup_entropy_decides_whether_alpha_enters_the_td_target(batches, backup):
    """With `backup_entropy` the next state's value is min Q_bar - alpha log pi (Eq. 10), so
    it moves with alpha; without, it is min Q_bar of the same sampled action, whatever alpha."""
    a = agent("mst", backup_entropy=backup)
    obs = {k: v for k, v in batches[0].obs.items()}
    with torch.no_grad():
        h = a.encoder(obs)
        h_bar = a.target_encoder(obs)
        values = []
        for alpha in (0.0, 0.5):
            a.generator.manual_seed(7)
            values.append(a.soft_target_value(h, h_bar, torch.tensor(alpha)))
        a.generator.manual_seed(7)
        a_next, logp = a.actor.sample(h, a.generator)
        q_bar = a.target_critic(h_bar, a_next).min(0).values
    assert torch.allclose(values[0], q_bar)
    if backup:
        assert torch.allclose(values[1], q_bar - 0.5 * logp)
    else:
        assert torch.equal(values[1], values[0])
