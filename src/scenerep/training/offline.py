"""Offline training of the Decision Transformer on a `scenerep collect` dataset.

Same run folder as every agent: `config.json` (the run, the agent's `DTConfig`, the env
the data came from, the dataset's path and meta), `progress.csv` (every `log_every`
updates: step, loss_action, lr, steps_per_s, wall_s), TensorBoard events and
`checkpoints/last` (atomic, with the window sampler's RNG), so `--resume` continues
exactly; written by `training.run_folder` as for online runs. There are no training episodes to rank checkpoints by, so there is no `best`:
evaluation uses `last`. `steps` counts gradient updates.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

import scenerep
from scenerep.agents.common import NonFiniteLossError
from scenerep.agents.dt import DTAgent, DTConfig
from scenerep.data.episodes import EpisodeDataset
from scenerep.files import git_commit, recorded_path
from scenerep.scene.spaces import StateConfig
from scenerep.training.checkpoint import load_checkpoint
from scenerep.training.config import TrainConfig, resolve_device
from scenerep.training.run_folder import (
    ProgressLog,
    check_run_folder,
    last_checkpoint_dir,
    write_checkpoint_dir,
    write_config,
    write_policy_file,
)

FIELDS = ("step", "loss_action", "lr", "steps_per_s", "wall_s")


@dataclass
class OfflineCounters:
    """What a resumed offline run continues from (names shared with online runs)."""

    step: int = 0
    episodes: int = 0
    best_success: float = -1.0
    wall_s: float = 0.0


def train_offline(train: TrainConfig, cfg: DTConfig, out: Path, dataset: str | Path | None = None,
                  resume: bool = False, progress: bool = True) -> int:
    """Train `dt` for `train.steps` updates on `dataset` into run folder `out`."""
    out = Path(out)
    ckpt_dir = out / "checkpoints"
    check_run_folder(out, resume)
    if resume:
        saved = json.loads((out / "config.json").read_text())
        if dataset is None:
            dataset = saved["dataset"]["path"]
            if not Path(dataset).exists():
                raise ValueError(f"{out}/config.json names dataset {dataset}, not found from {Path.cwd()} "
                                 f"(a relative path is read from where training started): give --dataset FILE")
    if dataset is None:
        raise ValueError("agent 'dt' trains offline: give --dataset FILE (made by `scenerep collect --run RUN`)")
    if train.threads > 0:
        torch.set_num_threads(train.threads)
    device = resolve_device(train.device)
    data = EpisodeDataset.load(dataset)
    if len(data) == 0:
        raise ValueError(f"dataset {dataset} holds no episodes")
    meta = data.meta
    state = StateConfig(**meta["state"])
    agent = DTAgent(state, cfg, device, seed=train.seed)
    rng = np.random.default_rng(train.seed + 2)
    c = OfflineCounters()
    if resume:
        ck = load_checkpoint(last_checkpoint_dir(ckpt_dir) / "agent.pt", map_location=device, restore_rng=True)
        agent.load_state_dict(ck.state["agent"])
        rng.bit_generator.state = json.loads(ck.state["rng"]["bit_generator"])
        c = OfflineCounters(**{k: v for k, v in ck.meta["counters"].items() if k in OfflineCounters.__dataclass_fields__})
    train.scenario = meta["scenario"]
    # The traffic the data came from (the collector records it), unless given on the CLI:
    # `evaluate --run` then tests the DT on the traffic its source agent drove in.
    train.backend_kwargs = dict(train.backend_kwargs or meta.get("backend_kwargs") or {})
    config: dict[str, Any] = {
        "train": asdict(train),
        "agent": cfg.to_dict(),
        "env": {"scenario": meta["scenario"], "split": meta["split"], "backend": train.backend,
                "frame_skip": meta["frame_skip"], "state": meta["state"], "backend_kwargs": train.backend_kwargs, "raster": None},
        "dataset": {"path": recorded_path(dataset), "episodes": len(data), "steps": data.num_steps,
                    "meta": meta},
        "device": str(device),
        "scenerep_version": scenerep.__version__,
        "git_commit": git_commit(),
        "torch_version": torch.__version__,
    }
    write_config(out, config)
    log = ProgressLog(out, FIELDS, resume_step=c.step)

    def save() -> None:
        state_ = {"agent": agent.state_dict(), "rng": {"bit_generator": json.dumps(rng.bit_generator.state)}}
        write_checkpoint_dir(ckpt_dir, "last", state_, config, {"counters": asdict(c), "kind": "last"})
        write_policy_file(out, "last", agent.policy_state_dict(), config, asdict(c))

    t_start = time.perf_counter() - c.wall_s
    t_last, step_last = time.perf_counter(), c.step
    checkpoint_every = max(train.log_every * 10, 1)
    loss = math.nan
    try:
        while c.step < train.steps:
            batch = data.sample_windows(cfg.batch_size, cfg.context, rng).to(device)
            try:
                loss = agent.update(batch)["loss_action"]
            except NonFiniteLossError as exc:
                raise RuntimeError(f"training diverged at update {c.step}: {exc} (run: {out}); "
                                   f"resume from the last checkpoint with a lower --lr") from exc
            c.step += 1
            if c.step % train.log_every == 0:
                now = time.perf_counter()
                sps = (c.step - step_last) / max(now - t_last, 1e-9)
                t_last, step_last = now, c.step
                c.wall_s = now - t_start
                lr = agent.optimizer.param_groups[0]["lr"]
                log.log(c.step, {"step": c.step, "loss_action": loss, "lr": lr, "steps_per_s": sps, "wall_s": c.wall_s})
                if progress:
                    print(f"update {c.step}/{train.steps} loss {loss:.4f} lr {lr:.2e} sps {sps:.1f}",
                          file=sys.stderr if sys.stderr.isatty() else sys.stdout, flush=True)
            if c.step % checkpoint_every == 0:
                c.wall_s = time.perf_counter() - t_start
                save()
        c.wall_s = time.perf_counter() - t_start
        save()
    finally:
        log.close()
    print(f"trained dt for {c.step} updates on {len(data)} episodes in {c.wall_s / 60:.1f} min; run in {out}")
    return 0
