"""Learning actually happens: on the `overtake` task (a straight 2-lane road with a slow car
ahead, the paper's observation, action and sparse reward), every preset's deterministic
policy beats a uniformly random policy by a set margin after a short training; with
learning disabled (lr = 0) the same procedure must not. Slow: run with `make test-slow`."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scenerep.agents.registry import LEARNED
from scenerep.evaluation import evaluate
from scenerep.training.config import AgentConfig
from scenerep.training.runs import RunPolicy
from scenerep.training.trainer import TrainConfig, Trainer

pytestmark = pytest.mark.slow

EPISODES = 30  # test-split episodes for every policy
MARGIN = 0.3  # success-rate margin over the random policy
STEPS = 2500  # agent steps of training (warm-up included)
FRAME_SKIP = 3  # decisions every 0.3 s, as the authors' code
LEARNER = dict(warmup_steps=300, lr=3e-4, init_alpha=0.1, buffer_size=STEPS)


class RandomPolicy:
    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def act(self, obs, info) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, 2).astype(np.float32)


@pytest.fixture(scope="module")
def random_success() -> float:
    return evaluate(lambda env: RandomPolicy(), "overtake", "test", EPISODES, progress=False,
                    env_kwargs={"frame_skip": FRAME_SKIP})["success_rate"]


def _trained_success(tmp_path, preset: str, lr: float) -> float:
    torch.manual_seed(0)
    cfg = TrainConfig(agent=preset, scenario="overtake", steps=STEPS, seed=0, log_every=500, checkpoint_every=100,
                      frame_skip=FRAME_SKIP)
    trainer = Trainer(cfg, AgentConfig(**{**LEARNER, "lr": lr}), tmp_path / preset, progress=False)
    trainer.train()
    agent = trainer.agent
    return evaluate(lambda env: RunPolicy(agent), "overtake", "test", EPISODES, progress=False,
                    env_kwargs={"frame_skip": FRAME_SKIP})["success_rate"]


@pytest.mark.parametrize("preset", LEARNED)
def test_preset_beats_random_by_margin(tmp_path, preset, random_success):
    success = _trained_success(tmp_path, preset, LEARNER["lr"])
    assert success >= random_success + MARGIN, (preset, success, random_success)


def test_negative_control_without_learning_fails_the_margin(tmp_path, random_success):
    success = _trained_success(tmp_path, "scenerep", lr=0.0)
    assert success < random_success + MARGIN, (success, random_success)
