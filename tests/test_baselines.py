"""The paper's learning baselines behind the shared machinery: SAC-LSTM's encoder, DrQ's
augmentation and losses, the raster observation, PPO and the Decision Transformer
through the trainer, CLI and evaluation."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from scenerep.agents.augment import random_shift
from scenerep.agents.sac import SACConfig
from scenerep.bench.learner import random_scene
from scenerep.cli import main
from scenerep.collect import record_episode
from scenerep.data.episodes import EpisodeDataset
from scenerep.data.replay import ReplayBuffer
from scenerep.envs.scenario_env import ScenarioEnv, env_observation_space
from scenerep.models.recurrent import RecurrentSceneEncoder
from scenerep.registry import build_agent, default_config, make_trainer
from scenerep.runs import load_agent
from scenerep.scene.raster import CHANNELS, RasterConfig
from scenerep.scene.spaces import BEV, MOTION_HISTORY, MOTION_MASK, OBS_KEYS, StateConfig
from scenerep.training.config import TrainConfig

STATE = StateConfig()


def _tensors(obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(v) for k, v in obs.items()}


# ----------------------------------------------------------------- SAC-LSTM encoder
def test_lstm_encoder_ignores_padding_and_neighbour_order():
    torch.manual_seed(0)
    enc = RecurrentSceneEncoder(STATE, width=32, hidden=48)
    obs = random_scene(np.random.default_rng(0), STATE, (4,))
    h = enc(_tensors(obs))
    assert h.shape == (4, 32) and torch.isfinite(h).all()
    # Permuting neighbours (rows 1..n) changes nothing.
    perm = np.array([0, 3, 1, 5, 2, 4])
    permuted = {k: v[:, perm] for k, v in obs.items()}
    torch.testing.assert_close(enc(_tensors(permuted)), h)
    # Garbage in padded (masked) history steps and masked neighbours changes nothing.
    noisy = {k: v.copy() for k, v in obs.items()}
    pad = noisy[MOTION_MASK] == 0
    noisy[MOTION_HISTORY][pad] = 123.0
    torch.testing.assert_close(enc(_tensors(noisy)), h)
    # A real history step does matter.
    moved = {k: v.copy() for k, v in obs.items()}
    moved[MOTION_HISTORY][:, 0, -1, 0] += 5.0
    assert not torch.allclose(enc(_tensors(moved)), h)


def test_lstm_encoder_takes_leading_dims_and_empty_neighbours():
    enc = RecurrentSceneEncoder(STATE, width=16, hidden=16)
    obs = random_scene(np.random.default_rng(1), STATE, (2, 3), p_missing_neighbour=1.0)
    h = enc(_tensors(obs))
    assert h.shape == (2, 3, 16) and torch.isfinite(h).all()


def _vector_buffer(space, n=80, seed=0) -> ReplayBuffer:
    buf = ReplayBuffer(space, 200, future_horizon=0, seed=seed)
    rng = np.random.default_rng(seed)
    obs = space.sample()
    for i in range(n):
        nxt = space.sample()
        if BEV in space.spaces:
            nxt[BEV] = (rng.random(space[BEV].shape) < 0.2).astype(np.uint8) * 255
        nxt.update(random_scene(rng, STATE))
        buf.add(obs, rng.uniform(-1, 1, 2).astype(np.float32), float(rng.integers(-1, 2)), nxt, False, i % 20 == 19)
        obs = nxt
    return buf


def _moved(agent, update) -> dict[str, bool]:
    before = {name: [p.detach().clone() for p in m.parameters()] for name, m in agent.modules().items()}
    update()
    return {name: any(not torch.equal(a, b) for a, b in zip(before[name], m.parameters()))
            for name, m in agent.modules().items()}


@pytest.mark.parametrize("name", ["sac-lstm", "drq"])
def test_sac_baseline_losses_move_their_own_parameters(name):
    space = env_observation_space(STATE, RasterConfig() if name == "drq" else None)
    agent = build_agent(name, space, default_config(name, batch_size=8, drq_views=2), seed=0)
    buf = _vector_buffer(space)
    batch = buf.sample(8)
    losses = agent.compute_losses(batch)
    assert losses.slt is None and torch.isfinite(losses.critic)
    # The actor loss reaches neither the encoder nor the critic (gradient stopped).
    grads = torch.autograd.grad(losses.actor, list(agent.encoder.parameters()), allow_unused=True)
    assert all(g is None or torch.count_nonzero(g) == 0 for g in grads)
    moved = _moved(agent, lambda: agent.update(batch))
    assert moved["encoder"] and moved["critic"] and moved["actor"]
    assert moved["target_encoder"] and moved["target_critic"]  # Polyak


def test_preset_defaults_reach_the_config():
    assert default_config("drq").batch_size == 128 and default_config("drq").init_alpha == 0.1
    assert default_config("drq", batch_size=16).batch_size == 16
    assert default_config("sac-lstm").augment is False and default_config("mst").augment is True
    # scenerep: the best SLT setting measured (the authors' trained one); Table II's T_G 3 on flags
    sr = default_config("scenerep")
    assert (sr.slt_target, sr.slt_horizon, sr.augment, sr.slt_target_augment) == ("momentum", 10, False, False)
    assert default_config("scenerep", slt_horizon=3).slt_horizon == 3


# --------------------------------------------------------------------- DrQ's shift
def test_random_shift_moves_whole_images_within_the_pad():
    g = torch.Generator().manual_seed(0)
    img = torch.zeros(16, 6, 40, 40, dtype=torch.uint8)
    img[:, :, 18:22, 18:22] = 255  # a block well inside the image
    out = random_shift(img, 4, generator=g)
    assert out.shape == img.shape and out.dtype == img.dtype
    shifts = set()
    for b in range(16):
        rows, cols = torch.nonzero(out[b, 0], as_tuple=True)
        assert len(rows) == 16  # the block survives whole
        dr, dc = int(rows.min()) - 18, int(cols.min()) - 18
        assert abs(dr) <= 4 and abs(dc) <= 4
        shifts.add((dr, dc))
        for c in range(1, 6):  # all stacked frames move together
            assert torch.equal(out[b, c], out[b, 0])
    assert len(shifts) > 3  # really random per sample
    assert torch.equal(random_shift(img, 0), img)


# ------------------------------------------------------------- raster observation
def test_env_with_raster_passes_check_env_and_stacks_frames():
    raster = RasterConfig(frames=3)
    env = ScenarioEnv("overtake", "test", frame_skip=3, raster=raster)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    C = len(CHANNELS)
    assert obs[BEV].shape == (3 * C, 80, 80) and obs[BEV].dtype == np.uint8
    frames = obs[BEV].reshape(3, C, 80, 80)
    assert np.array_equal(frames[0], frames[2])  # the first frame fills the stack
    for _ in range(3):
        obs, *_ = env.step(np.array([1.0, 0.0], np.float32))
    frames = obs[BEV].reshape(3, C, 80, 80)
    ego = CHANNELS.index("ego")
    assert frames[2, ego].any() and not np.array_equal(frames[0], frames[2])
    assert env.config()["raster"] == {"size": 80, "resolution": 0.4, "frames": 3}
    env.close()


def test_render_state_writes_pngs(tmp_path):
    assert main(["render-state", "--scenario", "overtake", "--steps", "6", "--every", "3",
                 "--out", str(tmp_path)]) == 0
    pngs = sorted(tmp_path.glob("*.png"))
    assert len(pngs) == 2


# ------------------------------------------------------------------ PPO training
PPO_TINY = dict(rollout_steps=32, epochs=2, minibatch_size=16, encoder_width=32, latent_dim=32)


def _ppo_trainer(tmp_path, name, steps=100, resume=False):
    cfg = TrainConfig(agent="ppo", scenario="overtake", steps=steps, seed=0, log_every=32, checkpoint_every=1,
                      frame_skip=3, threads=1)
    return make_trainer(cfg, default_config("ppo", **PPO_TINY), tmp_path / name, resume=resume, progress=False)


def test_ppo_trains_through_the_shared_trainer(tmp_path):
    c = _ppo_trainer(tmp_path, "run").train()
    run = tmp_path / "run"
    assert c.step == 100
    rows = list(csv.DictReader(open(run / "progress.csv")))
    assert "loss_policy" in rows[0] and "loss_critic" not in rows[0]
    assert np.isfinite(float(rows[-1]["loss_value"]))  # updates happened (3 rollouts of 32)
    config = json.loads((run / "config.json").read_text())
    assert config["env"]["raster"]["size"] == 80 and config["agent"]["rollout_steps"] == 32
    agent, _ = load_agent(run, "last", "cpu")
    obs, _ = ScenarioEnv("overtake", "test", frame_skip=3, raster=RasterConfig()).reset(seed=0)
    assert agent.act(obs, deterministic=True).shape == (2,)


def test_ppo_resume_is_exact(tmp_path):
    torch.set_num_threads(1)
    _ppo_trainer(tmp_path, "full", steps=120).train()
    first = _ppo_trainer(tmp_path, "cut", steps=120)
    c = first.train(stop_after_episodes=2)
    assert 0 < c.step < 120 and c.step % 32 != 0  # killed mid-rollout
    resumed = _ppo_trainer(tmp_path, "cut", steps=120, resume=True).train()
    assert resumed.step == 120
    a, _ = load_agent(tmp_path / "full", "last", "cpu")
    b, _ = load_agent(tmp_path / "cut", "last", "cpu")
    for p, q in zip(a.parameters(), b.parameters()):
        assert torch.equal(p, q)


# ------------------------------------------------------------------- DrQ via CLI
def test_drq_trains_from_the_cli_and_evaluates(tmp_path):
    run = tmp_path / "drq"
    assert main(["train", "--agent", "drq", "--scenario", "overtake", "--steps", "60", "--frame-skip", "3",
                 "--warmup-steps", "30", "--batch-size", "8", "--buffer-size", "200", "--width", "16",
                 "--log-every", "30", "--out", str(run)]) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["agent"]["tau"] == 0.01 and config["agent"]["batch_size"] == 8  # preset default, CLI override
    assert main(["evaluate", "--run", str(run), "--episodes", "1", "--checkpoint", "last",
                 "--out", str(tmp_path / "ev")]) == 0
    assert json.loads((tmp_path / "ev" / "eval.json").read_text())["episodes"] == 1


def test_an_option_of_another_agent_is_an_error(tmp_path, capsys):
    assert main(["train", "--agent", "scenerep", "--clip", "0.1", "--out", str(tmp_path / "x")]) == 2
    assert "--clip" in capsys.readouterr().err


# ------------------------------------------------------------- Decision Transformer
def test_dt_trains_offline_from_a_dataset_and_evaluates(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # paths are given relative to it, as from a repository's root
    env = ScenarioEnv("overtake", "train", frame_skip=3)
    rng = np.random.default_rng(0)
    episodes = [record_episode(env, lambda obs: rng.uniform(-1, 1, 2), i)[0] for i in range(3)]
    env.close()
    meta = {"scenario": "overtake", "split": "train", "frame_skip": 3, "state": json.loads(json.dumps(vars(STATE))),
            "backend_kwargs": {"flow_scale": 0.5}}
    path = EpisodeDataset.from_episodes(episodes, meta).save(tmp_path / "data.npz")
    run = tmp_path / "dt"
    args = ["train", "--agent", "dt", "--dataset", "data.npz", "--steps", "20", "--log-every", "10",
            "--batch-size", "4", "--context", "5", "--warmup-steps", "5", "--out", "dt"]
    assert main(args) == 0
    rows = list(csv.DictReader(open(run / "progress.csv")))
    assert [int(r["step"]) for r in rows] == [10, 20] and np.isfinite(float(rows[-1]["loss_action"]))
    config = json.loads((run / "config.json").read_text())
    assert config["dataset"]["episodes"] == 3 and config["agent"]["context"] == 5
    assert config["dataset"]["path"] == "data.npz"  # relative: no machine path in a committed run
    assert config["env"]["backend_kwargs"] == {"flow_scale": 0.5}  # the data's traffic, for evaluate --run
    # Resume extends the run.
    assert main(["train", "--out", str(run), "--resume", "--steps", "30"]) == 0
    assert int(list(csv.DictReader(open(run / "progress.csv")))[-1]["step"]) == 30
    # From elsewhere the recorded relative path is not found: a clear error, then --dataset.
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    assert main(["train", "--out", str(run), "--resume", "--steps", "40"]) == 2
    assert main(["train", "--out", str(run), "--resume", "--steps", "40", "--dataset", str(path)]) == 0
    assert main(["evaluate", "--run", str(run), "--episodes", "1", "--out", str(tmp_path / "ev")]) == 0
    # No dataset: a clear error.
    assert main(["train", "--agent", "dt", "--out", str(tmp_path / "nodata")]) == 2


def test_ppo_and_dt_build_from_the_registry():
    space = env_observation_space(STATE, RasterConfig())
    ppo = build_agent("ppo", space, default_config("ppo", **PPO_TINY), "cpu", 0)
    obs = {k: v for k, v in space.sample().items()}
    assert ppo.act(obs).shape == (2,)
    with pytest.raises(ValueError, match="raster"):
        build_agent("ppo", env_observation_space(STATE), default_config("ppo"), "cpu", 0)
    with pytest.raises(ValueError, match="raster"):
        build_agent("drq", env_observation_space(STATE), SACConfig())
    dt = build_agent("dt", space, default_config("dt"), "cpu", 0)
    assert dt.config.context == 20
    assert set(OBS_KEYS) <= set(space.spaces)
