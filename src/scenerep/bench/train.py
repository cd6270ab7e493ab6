"""`scenerep bench train`: end-to-end training speed of an agent against Stable-Baselines3's
SAC and the env alone, measured in one run on the same scenario, frame skip, batch size and
torch threads, so the ratios (not the absolute figures) compare machines and commits.

Three timings, one after the other:
- env alone: random actions, scene state built every step (the ceiling of any learner);
- ours: `scenerep train` of `agent` (simulator worker and learner overlapping, one update
  per step after warm-up), steps/s after warm-up from its own progress rows;
- SB3 SAC (`MultiInputPolicy`, MLP on the flattened scene state; `train_freq=1`,
  `gradient_steps=1`, `learning_starts` = our warm-up): steps/s after warm-up, and while
  only collecting (its warm-up).
"""

from __future__ import annotations

import csv
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from scenerep.bench.learner import check_device
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.registry import LEARNED, PRESETS, default_config, make_trainer
from scenerep.training.config import TrainConfig
from scenerep.training.run_folder import rows_rate


def _env_alone(scenario: str, frame_skip: int, steps: int, seed: int) -> float:
    env = ScenarioEnv(scenario=scenario, split="train", frame_skip=frame_skip)
    rng = np.random.default_rng(seed)
    env.reset(seed=0)
    episode, t0 = 0, time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        if term or trunc:
            episode += 1
            env.reset(seed=episode)
    sps = steps / (time.perf_counter() - t0)
    env.close()
    return sps


def _ours(agent: str, scenario: str, frame_skip: int, steps: int, warmup: int, batch_size: int, threads: int,
          seed: int, device: str, update_every: int = 1, update_every_mode: str = "batch",
          compile: bool = False) -> float:
    log_every = max(min(100, steps // 4), 1)
    settings: dict[str, Any] = {}
    if agent in PRESETS:  # the SAC family: warm-up, batch and update settings
        settings = dict(warmup_steps=warmup, batch_size=batch_size, update_every=update_every,
                        update_every_mode=update_every_mode)
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        cfg = TrainConfig(agent=agent, scenario=scenario, steps=warmup + steps, seed=seed, frame_skip=frame_skip,
                          threads=threads, log_every=log_every, checkpoint_every=10**6, device=device,
                          compile=compile and agent in PRESETS)  # only the SAC family compiles (check_compile)
        make_trainer(cfg, default_config(agent, **settings), run, progress=False).train()
        with open(run / "progress.csv", newline="") as f:
            # timed from the end of the first window after the warm-up (it holds the first update)
            rows = [r for r in csv.DictReader(f) if int(r["step"]) >= warmup + log_every]
    return rows_rate(rows) or float("nan")


def _sb3(scenario: str, frame_skip: int, steps: int, warmup: int, batch_size: int, seed: int,
         device: str) -> tuple[float, float]:
    from stable_baselines3 import SAC

    env = ScenarioEnv(scenario=scenario, split="train", frame_skip=frame_skip)
    model = SAC("MultiInputPolicy", env, batch_size=batch_size, learning_starts=warmup, train_freq=1,
                gradient_steps=1, buffer_size=max(warmup + steps, 1000), seed=seed, device=device, verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=warmup)
    t1 = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    t2 = time.perf_counter()
    env.close()
    return warmup / (t1 - t0), steps / (t2 - t1)


def bench_train(agents: list[str], scenario: str = "left_turn", steps: int = 1000, warmup: int = 500,
                frame_skip: int = 3, batch_size: int = 32, threads: int = 1, seed: int = 0,
                device: str = "cpu", sb3: bool = True, update_every: int = 1,
                update_every_mode: str = "batch", compile: bool = False) -> dict[str, Any]:
    """Steps/s of the env alone, of SB3's SAC and of each agent in `agents`, and each
    agent's ratio to SB3 SAC; printed as a table and returned. `update_every` K > 1
    times our off-policy agents with that speed option (SB3 stays at one update per step);
    `compile` trains them with `train --compile` (compilation happens at the first update,
    in the first progress row after the warm-up, which is never timed)."""
    for a in agents:
        if a not in LEARNED or a == "dt":
            raise ValueError(f"bench train: {a!r} is not an online learned agent; valid: "
                             f"{', '.join(x for x in LEARNED if x != 'dt')}")
    check_device(device)
    previous = torch.get_num_threads()
    if threads > 0:
        torch.set_num_threads(threads)
    try:
        result: dict[str, Any] = {"scenario": scenario, "frame_skip": frame_skip, "steps": steps, "warmup": warmup,
                                  "batch_size": batch_size, "threads": torch.get_num_threads(), "device": device,
                                  "update_every": update_every, "update_every_mode": update_every_mode,
                                  "compiled": compile}
        result["env_alone_steps_per_s"] = _env_alone(scenario, frame_skip, steps, seed)
        if sb3:
            collect, learn = _sb3(scenario, frame_skip, steps, warmup, batch_size, seed, device)
            result["sb3_sac_collect_steps_per_s"], result["sb3_sac_steps_per_s"] = collect, learn
        result["agents"] = {}
        for a in agents:
            sps = _ours(a, scenario, frame_skip, steps, warmup, batch_size, threads, seed, device, update_every,
                        update_every_mode, compile)
            row = {"steps_per_s": sps}
            if sb3:
                row["ratio_to_sb3_sac"] = sps / result["sb3_sac_steps_per_s"]
            result["agents"][a] = row
    finally:
        torch.set_num_threads(previous)
    print(format_table(result))
    return result


def format_table(result: dict[str, Any]) -> str:
    lines = [f"bench train: {result['scenario']}, frame skip {result['frame_skip']}, batch {result['batch_size']}, "
             f"{result['threads']} thread(s), {result['steps']} steps after {result['warmup']} warm-up steps"
             + (f", ours updating every {result['update_every']} steps ({result['update_every_mode']})"
                if result.get("update_every", 1) > 1 else "")
             + (", ours compiled" if result.get("compiled") else ""),
             f"{'what':<28}{'steps/s':>10}{'x SB3 SAC':>12}",
             f"{'env alone':<28}{result['env_alone_steps_per_s']:>10.1f}"]
    if "sb3_sac_steps_per_s" in result:
        lines.append(f"{'SB3 SAC (collecting only)':<28}{result['sb3_sac_collect_steps_per_s']:>10.1f}")
        lines.append(f"{'SB3 SAC':<28}{result['sb3_sac_steps_per_s']:>10.1f}{1.0:>12.2f}")
    for a, row in result["agents"].items():
        ratio = f"{row['ratio_to_sb3_sac']:>12.2f}" if "ratio_to_sb3_sac" in row else ""
        lines.append(f"{a:<28}{row['steps_per_s']:>10.1f}{ratio}")
    return "\n".join(lines)
