"""Checkpoints: round trip, atomic write, clear errors for truncated and foreign files."""

from __future__ import annotations

import pickle
import random

import numpy as np
import pytest
import torch

from scenerep.agents.sac import SACConfig
from scenerep.bench.learner import random_scene
from scenerep.registry import build_agent
from scenerep.scene.spaces import StateConfig, observation_space
from scenerep.training.checkpoint import (
    CheckpointError,
    capture_rng_state,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)

CFG = StateConfig(n_neighbours=2, history_steps=3, num_routes=2, route_points=3)
AGENT_CFG = SACConfig(width=16, critic_hidden=(16,), actor_hidden=(16,), slt_projector_hidden=16)


def small_agent(seed: int = 0):
    return build_agent("scenerep", observation_space(CFG), AGENT_CFG, seed=seed)


def test_roundtrip_agent_config_and_rng(tmp_path):
    agent = small_agent()
    path = save_checkpoint(
        tmp_path / "ckpt.pt", {"agent": agent.state_dict(), "step": 42}, AGENT_CFG, meta={"note": "x"}
    )
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]  # no temp file left behind
    expected = (random.random(), np.random.rand(), torch.rand(1))
    ck = load_checkpoint(path, restore_rng=True)
    assert (random.random(), np.random.rand(), torch.rand(1)) == expected  # RNG rewound to save time
    assert ck.state["step"] == 42 and ck.meta == {"note": "x"}
    assert SACConfig.from_dict(ck.config) == AGENT_CFG
    other = small_agent(seed=5)
    other.load_state_dict(ck.state["agent"])
    obs = random_scene(np.random.default_rng(0), CFG)
    assert np.array_equal(other.act(obs, deterministic=True), agent.act(obs, deterministic=True))


def test_rng_state_helpers():
    state = capture_rng_state()
    a = (random.random(), np.random.rand(), torch.rand(2))
    restore_rng_state(state)
    b = (random.random(), np.random.rand(), torch.rand(2))
    assert a[0] == b[0] and a[1] == b[1] and torch.equal(a[2], b[2])


def test_overwrite_is_atomic_replace(tmp_path):
    path = tmp_path / "c.pt"
    save_checkpoint(path, {"v": torch.tensor(1)})
    save_checkpoint(path, {"v": torch.tensor(2)})
    assert load_checkpoint(path).state["v"].item() == 2
    assert len(list(tmp_path.iterdir())) == 1


def test_truncated_file_gives_clear_error(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"w": torch.randn(1000)})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(path)


class Foreign:
    """An arbitrary picklable object."""

    def __init__(self) -> None:
        self.payload = [1, 2, 3]


def test_foreign_files_refused(tmp_path):
    pkl = tmp_path / "foreign.pkl"
    pkl.write_bytes(pickle.dumps(Foreign()))
    with pytest.raises(CheckpointError, match="not a scenerep checkpoint"):
        load_checkpoint(pkl)
    # A torch file, but not ours (no header).
    plain = tmp_path / "plain.pt"
    torch.save({"weights": torch.zeros(3)}, plain)
    with pytest.raises(CheckpointError, match="missing 'scenerep-checkpoint' header"):
        load_checkpoint(plain)
    # A torch file holding an arbitrary object: weights_only refuses to unpickle it.
    obj = tmp_path / "obj.pt"
    torch.save({"format": "scenerep-checkpoint", "thing": Foreign()}, obj)
    with pytest.raises(CheckpointError, match="weights_only"):
        load_checkpoint(obj)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_wrong_version_refused(tmp_path):
    path = tmp_path / "v.pt"
    torch.save({"format": "scenerep-checkpoint", "version": 999, "config": "{}", "meta": "{}", "state": {}}, path)
    with pytest.raises(CheckpointError, match="version 999"):
        load_checkpoint(path)
