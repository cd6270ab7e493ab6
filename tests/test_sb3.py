"""Stable-Baselines3 with the scene encoder (`scenerep.sb3`): the extractor's masking through
SB3's preprocessing, SAC / TD3 / PPO learning with it, SB3's save and load, and an SB3 run
folder that `scenerep evaluate --run` and `scenerep report` read like any other run."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3", reason="Stable-Baselines3 is not installed (optional extra: "
                    "pip install -e '.[bench]')")

from stable_baselines3 import PPO, SAC, TD3  # noqa: E402
from stable_baselines3.common.base_class import BaseAlgorithm  # noqa: E402
from stable_baselines3.common.logger import Logger  # noqa: E402
from stable_baselines3.common.preprocessing import preprocess_obs  # noqa: E402

import scenerep  # noqa: E402, F401  (registers the gym ids)
from scenerep.analysis.report import discover  # noqa: E402
from scenerep.bench.learner import random_scene  # noqa: E402
from scenerep.cli import main  # noqa: E402
from scenerep.runs import load_policy  # noqa: E402
from scenerep.sb3 import PROGRESS_FIELDS, SB3_AGENT, SB3Config, SceneEncoderExtractor, train_sb3  # noqa: E402
from scenerep.scene.spaces import (  # noqa: E402
    CANDIDATE_ROUTES,
    MOTION_HISTORY,
    MOTION_MASK,
    ROUTE_MASK,
    StateConfig,
    observation_space,
)
from scenerep.training.checkpoint import load_checkpoint  # noqa: E402

CFG = StateConfig(n_neighbours=3, history_steps=6, num_routes=2, route_points=5)
TINY = dict(width=16, heads=2)


def extractor(cfg: StateConfig = CFG, **kw) -> SceneEncoderExtractor:
    torch.manual_seed(0)
    return SceneEncoderExtractor(observation_space(cfg), **{**TINY, **kw}).eval()


def through_sb3(ext: SceneEncoderExtractor, obs: dict[str, np.ndarray]) -> torch.Tensor:
    """Features as an SB3 policy computes them: tensors of the env's dtypes (int8 masks),
    `preprocess_obs` (masks become floats), then the extractor."""
    tensors = {k: torch.as_tensor(v) for k, v in obs.items()}
    pre = preprocess_obs(tensors, ext._observation_space)
    assert pre[MOTION_MASK].dtype == torch.float32 and pre[ROUTE_MASK].dtype == torch.float32
    with torch.no_grad():
        return ext(pre)


def padded(obs: dict[str, np.ndarray], nb: int, t: int, k: int, p: int) -> dict[str, np.ndarray]:
    """More neighbours / front history steps / routes / waypoints, all masked, filled with
    garbage (masked entries must be ignored, not merely zero)."""
    mh, cr = obs[MOTION_HISTORY], obs[CANDIDATE_ROUTES]
    B, N1, T, _ = mh.shape
    K, P = cr.shape[2:4]
    out = {MOTION_HISTORY: np.full((B, N1 + nb, T + t, 5), 37.0, np.float32),
           MOTION_MASK: np.zeros((B, N1 + nb, T + t), np.int8),
           CANDIDATE_ROUTES: np.full((B, N1 + nb, K + k, P + p, 3), -23.0, np.float32),
           ROUTE_MASK: np.zeros((B, N1 + nb, K + k, P + p), np.int8)}
    out[MOTION_HISTORY][:, :N1, t:] = mh  # history is padded at the front
    out[MOTION_MASK][:, :N1, t:] = obs[MOTION_MASK]
    out[CANDIDATE_ROUTES][:, :N1, :K, :P] = cr
    out[ROUTE_MASK][:, :N1, :K, :P] = obs[ROUTE_MASK]
    return out


def test_extractor_gives_the_encoders_latent_through_sb3_preprocessing():
    obs = random_scene(np.random.default_rng(0), CFG, (5,))
    for kw in ({}, {"encoder": "lstm", "lstm_hidden": 32}):
        ext = extractor(**kw)
        h = through_sb3(ext, obs)
        assert ext.features_dim == 16 and h.shape == (5, 16) and torch.isfinite(h).all()
        exact = {k: torch.as_tensor(v).bool() if "mask" in k else torch.as_tensor(v) for k, v in obs.items()}
        with torch.no_grad():
            torch.testing.assert_close(h, ext.encoder(exact))
    with pytest.raises(ValueError, match="unknown encoder 'cnn'"):
        extractor(encoder="cnn")


@pytest.mark.parametrize("kw, routes_pad", [({}, True), ({"use_ego_routes": False}, True),
                                            ({"use_routes": False}, True),
                                            ({"encoder": "lstm", "lstm_hidden": 32}, False)])
def test_extractor_is_invariant_to_padding_and_masked_values(kw, routes_pad):
    """The same weights on a larger state (more neighbours, history, routes and waypoints,
    all masked garbage) give the same features: SB3's float masks still mask exactly.
    (The LSTM's route layer has a fixed input size: only neighbours and history grow.)"""
    small = extractor(**kw)
    k, p = (1, 2) if routes_pad else (0, 0)
    big_cfg = StateConfig(n_neighbours=5, history_steps=9, num_routes=CFG.num_routes + k,
                          route_points=CFG.route_points + p)
    big = extractor(big_cfg, **kw)
    big.load_state_dict(small.state_dict())
    obs = random_scene(np.random.default_rng(1), CFG, (5,))
    torch.testing.assert_close(through_sb3(big, padded(obs, 2, 3, k, p)), through_sb3(small, obs),
                               rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kw", [{}, {"encoder": "lstm", "lstm_hidden": 32}])
def test_extractor_is_invariant_to_neighbour_order_and_sees_neighbours(kw):
    ext = extractor(**kw)
    obs = random_scene(np.random.default_rng(3), CFG, (5,))
    obs[MOTION_MASK][:, 1] = 1  # neighbour 1 fully observed
    perm = [0, 3, 1, 2]  # ego stays first
    h = through_sb3(ext, obs)
    torch.testing.assert_close(through_sb3(ext, {k: v[:, perm] for k, v in obs.items()}), h, rtol=1e-5, atol=1e-5)
    moved = {k: v.copy() for k, v in obs.items()}
    moved[MOTION_HISTORY][:, 1, :, :2] += 3.0
    assert not torch.allclose(through_sb3(ext, moved), h)


def overtake() -> gym.Env:
    return gym.make("scenerep/Overtake-v0", frame_skip=3)


def policy_kwargs(**kw) -> dict:
    return dict(features_extractor_class=SceneEncoderExtractor, features_extractor_kwargs=dict(TINY), **kw)


def quiet(model: BaseAlgorithm) -> BaseAlgorithm:
    """A logger without outputs (SB3's default one makes a folder under /tmp per `learn`)."""
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def encoder_params(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in module.named_parameters() if "features_extractor" in n}


def changed(before: dict[str, torch.Tensor], module: torch.nn.Module) -> bool:
    now = dict(module.named_parameters())
    return any(not torch.equal(v, now[n]) for n, v in before.items())


@pytest.fixture(scope="module")
def sac_run() -> tuple[SAC, dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """300 steps of SB3's SAC with the MST on overtake (150 random, then one update per
    step), with the actor's and the critics' encoder weights before learning."""
    model = quiet(SAC("MultiInputPolicy", overtake(), batch_size=8, learning_starts=150, buffer_size=1000,
                      policy_kwargs=policy_kwargs(net_arch=[32]), seed=0, device="cpu"))
    actor, critic = encoder_params(model.actor), encoder_params(model.critic)
    model.learn(total_timesteps=300)
    return model, actor, critic


@pytest.fixture(scope="module")
def sac_model(sac_run) -> SAC:
    return sac_run[0]


def test_sac_learns_through_the_extractor(sac_run):
    sac_model, actor, critic = sac_run
    assert sac_model.num_timesteps == 300 and actor and critic
    assert isinstance(sac_model.actor.features_extractor, SceneEncoderExtractor)
    # The actor's and the critics' MSTs both moved: their losses' gradients reach the encoder.
    assert changed(actor, sac_model.actor) and changed(critic, sac_model.critic)
    assert math.isfinite(sac_model.logger.name_to_value["train/critic_loss"])


def test_ppo_and_td3_learn_through_the_extractor():
    ppo = quiet(PPO("MultiInputPolicy", overtake(), n_steps=100, batch_size=20, n_epochs=2,
                    policy_kwargs=policy_kwargs(), seed=0, device="cpu"))
    before = encoder_params(ppo.policy)
    ppo.learn(total_timesteps=300)
    assert ppo.num_timesteps == 300 and before and changed(before, ppo.policy)
    td3 = quiet(TD3("MultiInputPolicy", overtake(), batch_size=8, learning_starts=80, buffer_size=200,
                    policy_kwargs=policy_kwargs(net_arch=[32]), seed=0, device="cpu"))
    before = encoder_params(td3.critic)
    td3.learn(total_timesteps=100)
    assert changed(before, td3.critic)


def test_sb3_save_and_load_give_the_same_actions(sac_model, tmp_path):
    sac_model.save(tmp_path / "model.zip")
    loaded = SAC.load(tmp_path / "model.zip", device="cpu")
    env = overtake()
    for i in range(3):
        obs, _ = env.reset(seed=i)
        a, _ = sac_model.predict(obs, deterministic=True)
        b, _ = loaded.predict(obs, deterministic=True)
        np.testing.assert_array_equal(a, b)
    env.close()


def test_train_sb3_writes_a_run_that_evaluate_and_report_read(tmp_path, capsys):
    run = tmp_path / "runs" / "sb3"
    settings = SB3Config(width=16, batch_size=8, warmup_steps=150, buffer_size=1000, net_arch=(32,))
    model = train_sb3(run, scenario="overtake", steps=300, seed=1, frame_skip=3, log_every=100, settings=settings)

    config = json.loads((run / "config.json").read_text())
    assert config["train"]["agent"] == SB3_AGENT == "sb3-sac-mst"
    assert config["train"]["steps"] == 300 and config["env"]["frame_skip"] == 3
    assert config["agent"] == settings.to_dict()
    with open(run / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == PROGRESS_FIELDS
    assert [int(r["step"]) for r in rows] == [100, 200, 300]
    assert math.isnan(float(rows[0]["loss_critic"])) and float(rows[0]["alpha"]) == 1.0  # warm-up: no update
    assert all(math.isfinite(float(rows[-1][k])) for k in ("loss_critic", "loss_actor", "loss_alpha", "alpha"))
    assert int(rows[-1]["episodes"]) >= 1 and 0 <= float(rows[-1]["success_rate"]) <= 1
    assert any((run / "tensorboard").iterdir())
    ck = load_checkpoint(run / "policy.pt")  # weights_only
    assert "last" in ck.state["policies"] and ck.meta["checkpoints"]["last"]["step"] == 300
    assert not (run / "checkpoints").exists()

    # The run's policy, as evaluation loads it, is the trained SB3 policy.
    policy = load_policy(run, "best", "cpu")
    assert policy.config["checkpoint"]["which"] == "last"  # no 20-episode window of the policy yet
    env = overtake()
    for i in range(2):
        obs, _ = env.reset(seed=i)
        np.testing.assert_array_equal(policy.act(obs), model.predict(obs, deterministic=True)[0])
    env.close()

    with pytest.raises(ValueError, match="already holds a run"):
        train_sb3(run, scenario="overtake", steps=10, settings=settings)

    assert main(["evaluate", "--run", str(run), "--episodes", "2", "--out", str(run / "eval_test_last")]) == 0
    summary = json.loads((run / "eval_test_last" / "eval.json").read_text())
    assert summary["agent"] == SB3_AGENT and summary["episodes"] == 2
    assert summary["run"]["seed"] == 1 and summary["run"]["checkpoint"]["which"] == "last"

    found = discover([tmp_path / "runs"])
    assert [r.agent for r in found.runs] == [SB3_AGENT] and len(found.evaluations) == 1
    assert not found.problems, found.problems


def test_registry_and_runs_do_not_import_sb3():
    code = ("import sys, scenerep.registry, scenerep.runs, scenerep.evaluation, scenerep.cli; "
            "sys.exit('stable_baselines3' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
