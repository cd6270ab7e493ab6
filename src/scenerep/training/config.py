"""A training run's own settings (`TrainConfig`; the learner's are the agent's config:
`SACConfig`, `PPOConfig`, `DTConfig`) and the device they name."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch

from scenerep.scene.spaces import StateConfig


@dataclass
class TrainConfig:
    """One training run (the learner's own settings: `SACConfig`, `PPOConfig`, `DTConfig`)."""

    agent: str = "scenerep"
    """Preset: scenerep, mst, mst-no-ego-routes, mst-no-routes, slt-no-routes."""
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


def resolve_device(name: str) -> torch.device:
    """`auto` picks CUDA when available; asking for CUDA without one is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available here; use cpu or auto")
    if name not in ("cpu", "cuda"):
        raise ValueError(f"unknown device {name!r}; valid: auto, cpu, cuda")
    return torch.device(name)
