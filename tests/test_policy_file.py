"""The compact policy file RUN/policy.pt: written with the best and last checkpoints, read
safely, and enough on its own to evaluate a run and act from Python (what results/ keeps)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

import scenerep
from scenerep.agents.sac import SACConfig
from scenerep.cli import main
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.registry import default_config, make_trainer
from scenerep.runs import load_agent, run_env_kwargs
from scenerep.training.checkpoint import load_checkpoint
from scenerep.training.config import TrainConfig

TINY = dict(warmup_steps=20, batch_size=8, buffer_size=300, width=16, heads=2, critic_hidden=(16,),
            actor_hidden=(16,))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("policy") / "run"
    cfg = TrainConfig(agent="scenerep", scenario="overtake", steps=150, frame_skip=3, overlap=False, log_every=50,
                      checkpoint_every=1)
    make_trainer(cfg, SACConfig(**TINY), out, progress=False).train()
    return out


def test_policy_file_holds_best_and_last_without_optimisers(run):
    ck = load_checkpoint(run / "policy.pt")  # weights_only: no object is unpickled
    assert set(ck.state["policies"]) <= {"best", "last"} and "last" in ck.state["policies"]
    last = ck.state["policies"]["last"]
    assert set(last["models"]) == {"encoder", "critic", "actor"} and "optimizers" not in last
    assert ck.meta["checkpoints"]["last"]["step"] == 150
    assert ck.config["train"]["agent"] == "scenerep"
    assert (run / "policy.pt").stat().st_size < (run / "checkpoints" / "last" / "agent.pt").stat().st_size / 2


def test_policy_file_alone_evaluates_as_the_checkpoint(run, tmp_path):
    with_ckpt = tmp_path / "eval_ckpt"
    assert main(["evaluate", "--run", str(run), "--checkpoint", "last", "--episodes", "2", "--out",
                 str(with_ckpt)]) == 0
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("config.json", "progress.csv", "policy.pt"):
        shutil.copy(run / name, bare / name)
    alone = tmp_path / "eval_alone"
    assert main(["evaluate", "--run", str(bare), "--checkpoint", "last", "--episodes", "2", "--out",
                 str(alone)]) == 0
    a, b = (json.loads((d / "eval.json").read_text()) for d in (with_ckpt, alone))
    for key in ("success_rate", "collision_rate", "mean_return", "mean_steps"):
        assert a[key] == b[key]
    assert b["run"]["checkpoint"]["which"] == "last" and b["run"]["checkpoint"]["step"] == 150
    full, _ = load_agent(run, "last", "cpu")
    compact, _ = load_agent(bare, "last", "cpu")
    for name in ("encoder", "critic", "actor"):
        for (k, p), (_, q) in zip(full.modules()[name].state_dict().items(), compact.modules()[name].state_dict().items()):
            assert torch.equal(p, q), f"{name}.{k}"


def test_load_policy_acts_from_python(run):
    policy = scenerep.load_policy(run, "last", device="cpu")
    env = ScenarioEnv("overtake", "test", **run_env_kwargs(policy.config))
    obs, _ = env.reset(seed=0)
    policy.reset()
    action = policy.act(obs)
    env.close()
    assert action.shape == (2,) and np.all(np.abs(action) <= 1)
    assert np.array_equal(action, policy.act(obs))  # deterministic


def test_a_missing_policy_is_named(run, tmp_path):
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(run / "config.json", bare / "config.json")
    with pytest.raises(ValueError, match="no 'best' checkpoint .* and no policy.pt"):
        load_agent(bare, "best", "cpu")


def test_ppo_and_drq_policies_round_trip(tmp_path):
    for agent, settings in (("ppo", dict(rollout_steps=32, epochs=1, minibatch_size=16, encoder_width=16,
                                         latent_dim=16, cnn_channels=(4, 4, 4, 4))),
                            ("drq", dict(TINY, cnn_channels=(4, 4, 4, 4), drq_views=1))):
        out = tmp_path / agent
        cfg = TrainConfig(agent=agent, scenario="overtake", steps=64, frame_skip=3, overlap=False, log_every=32,
                          checkpoint_every=1)
        make_trainer(cfg, default_config(agent, **settings), out, progress=False).train()
        full, _ = load_agent(out, "last", "cpu")
        shutil.rmtree(out / "checkpoints")
        compact, config = load_agent(out, "last", "cpu")
        assert config["checkpoint"]["which"] == "last"
        obs = ScenarioEnv("overtake", "test", **run_env_kwargs(config)).reset(seed=1)[0]
        assert np.array_equal(full.act(obs, deterministic=True), compact.act(obs, deterministic=True))
