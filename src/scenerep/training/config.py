"""A training run's own settings (`TrainConfig`; the learner's are the agent's config:
`SACConfig`, `PPOConfig`, `DTConfig`) and the device they name."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import ClassVar

import torch

from scenerep.backends import BACKENDS
from scenerep.config import ONE_OR_MORE, ZERO_OR_MORE, DictConfig, Range
from scenerep.scenarios.catalog import SCENARIOS
from scenerep.scene.raster import RasterConfig
from scenerep.scene.spaces import StateConfig

DEVICES = ("auto", "cpu", "cuda")
"""Valid `TrainConfig.device` (and `--device`) values."""
TIMEOUTS = ("truncate", "terminal")
"""Valid `TrainConfig.timeout` (and `--timeout`) values."""
SB3_AGENT = "sb3-sac-mst"
"""`TrainConfig.agent` of a run of Stable-Baselines3's SAC with the MST (`scenerep.sb3.train_sb3`,
optional). `agent` has no CHOICES (the registry checks names), so it passes here; it is no agent
of `scenerep.registry` (which never imports SB3): `scenerep.runs` hands such runs to `scenerep.sb3`."""


@dataclass
class TrainConfig(DictConfig):
    """One training run (the learner's own settings: `SACConfig`, `PPOConfig`, `DTConfig`).
    Its agent name is checked by `scenerep.registry`, which knows the agents."""

    agent: str = "scenerep"
    """Preset: scenerep, mst, mst-no-ego-routes, mst-no-routes, slt-no-routes (or `SB3_AGENT`)."""
    scenario: str = "left_turn"
    """Scenario name (train split)."""
    backend: str = "highway"
    """Simulator backend."""
    steps: int = 100_000
    """Agent steps to train for (N_train, Table II)."""
    seed: int = 0
    """Run seed: network initialisation, exploration, replay sampling and the episodes."""
    frame_skip: int = 1
    """Simulation steps (0.1 s) per agent decision."""
    device: str = "auto"
    """auto, cpu or cuda."""
    threads: int = 1
    """torch CPU threads (0: torch's default). 1 leaves the other core to the simulator
    thread, is fastest for these small kernels on two cores, and is bit-reproducible."""
    overlap: bool = True
    """Step the simulator in a worker process while the learner updates."""
    compile: bool = False
    """`torch.compile` the encoders of a SAC-family learner for this run (static shapes;
    a few minutes of compilation at the start, cached on disk for the next run; the
    numbers are the same to float rounding). Evaluation and policy files stay eager."""
    timeout: str = "truncate"
    """How training stores an episode that reaches its time limit: `truncate` (a time limit
    outside the MDP: the learner bootstraps from the last state) or `terminal` (an end with
    value 0, as the authors' training did: SMARTS sets `done` at `max_episode_steps`, and
    tf2rl's time-limit check never applies to HiWayEnv). With `terminal`, waiting to the limit
    is worth 0 and no entropy bonus beyond it (docs/experiments/double-merge.md). A simulator
    error stays a truncation either way; evaluation is unchanged."""
    log_every: int = 200
    """Agent steps between progress.csv rows."""
    checkpoint_every: int = 10
    """Episodes between checkpoints of `last` (a checkpoint also closes every run)."""
    state: dict = field(default_factory=lambda: asdict(StateConfig()))
    """Scene-state sizes (StateConfig fields)."""
    backend_kwargs: dict = field(default_factory=dict)
    """Extra backend settings (e.g. flow_scale)."""
    raster: dict = field(default_factory=dict)
    """Raster frames for image agents (RasterConfig fields); they get the defaults if empty."""

    LIMITS: ClassVar[dict[str, Range]] = {
        **dict.fromkeys(("steps", "frame_skip", "log_every", "checkpoint_every"), ONE_OR_MORE),
        **dict.fromkeys(("seed", "threads"), ZERO_OR_MORE),
    }
    """Valid range of each number field (checked on construction, and by the CLI's options)."""
    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {"scenario": tuple(SCENARIOS), "backend": BACKENDS,
                                                      "device": DEVICES, "timeout": TIMEOUTS}

    def __post_init__(self) -> None:
        self.check_fields()
        for name, cls in (("state", StateConfig), ("raster", RasterConfig)):
            known = {f.name for f in fields(cls)}
            unknown = sorted(set(getattr(self, name)) - known)
            if unknown:
                raise ValueError(f"{name} has unknown {cls.__name__} key(s) {', '.join(unknown)}; "
                                 f"valid: {', '.join(sorted(known))}")


def resolve_device(name: str) -> torch.device:
    """`auto` picks CUDA when available; asking for CUDA without one is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available here; use cpu or auto")
    if name not in DEVICES:
        raise ValueError(f"unknown device {name!r}; valid: {', '.join(DEVICES)}")
    return torch.device(name)
