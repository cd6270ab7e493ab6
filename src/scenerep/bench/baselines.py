"""Learner cost of every baseline agent: ms per update and bytes per stored transition.

Each agent runs with its own default config (`default_config(name)`) on synthetic data of
the kind it learns from: replay buffers of random scenes (plus random 0/255 raster frames
for the image agents), a PPO rollout of random frames, a Decision-Transformer episode
dataset of random scenes. Updates are timed round-robin, interleaved with the plain
256x256 MLP SAC reference (`scenerep.bench.learner.MLPSAC`, batch 32, flattened state), so
all see the same load on a shared machine. Medians of wall time.

- SAC family (scenerep, mst*, slt-no-routes, sac-lstm, drq): one update per agent step,
  so ms per agent step = ms per update.
- ppo: one update = the whole rollout update (`epochs` passes of minibatches), once per
  `rollout_steps` agent steps: ms per agent step = update ms / rollout_steps. Being long,
  it is timed only `ppo_repeats` times (without warm-up).
- dt: offline, one update per gradient step; it has no agent steps, its ratio uses the
  ms per gradient update.

Run: `PYTHONPATH=src python -m scenerep.bench.baselines [--json out.json] [--iters N]`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from scenerep.agents.sac import SACConfig
from scenerep.bench.learner import MLPSAC, _flat, check_device, random_scene, synchronize
from scenerep.data.episodes import Episode, EpisodeDataset
from scenerep.data.replay import ReplayBuffer
from scenerep.envs.scenario_env import env_observation_space
from scenerep.registry import IMAGE_AGENTS, LEARNED, build_agent, default_config
from scenerep.scene.raster import RasterConfig
from scenerep.scene.spaces import BEV, StateConfig

DEFAULT_AGENTS = ("scenerep", "mst", "sac-lstm", "drq", "ppo", "dt")
MLP_BATCH = 32
LIT_FRACTION = 0.2


def random_bev(rng: np.random.Generator, shape: Sequence[int], lit: float = LIT_FRACTION) -> np.ndarray:
    """Random raster frames: uint8 0/255, about `lit` of the pixels on."""
    return ((rng.random(tuple(shape), dtype=np.float32) < lit).astype(np.uint8) * 255)


def _random_obs(rng: np.random.Generator, space: gym.spaces.Dict, state_cfg: StateConfig,
                batch_shape: tuple[int, ...] = ()) -> dict[str, np.ndarray]:
    obs = random_scene(rng, state_cfg, batch_shape) if any(k != BEV for k in space.spaces) else {}
    if BEV in space.spaces:
        obs[BEV] = random_bev(rng, (*batch_shape, *space[BEV].shape))
    return {k: obs[k] for k in space.spaces}


def _fill(buffer: ReplayBuffer, rng: np.random.Generator, n: int, make_obs: Callable[[], dict],
          mean_episode_length: int = 60) -> None:
    """Synthetic episodes (as `fill_replay`) with observations from `make_obs`."""
    obs = make_obs()
    for _ in range(n):
        next_obs = make_obs()
        end = rng.random() < 1.0 / mean_episode_length
        terminated = bool(end and rng.random() < 0.7)
        truncated = bool(end and not terminated)
        reward = float(terminated) * (1.0 if rng.random() < 0.5 else -1.0)
        buffer.add(obs, rng.uniform(-1, 1, 2).astype(np.float32), reward, next_obs, terminated, truncated)
        obs = make_obs() if end else next_obs


def _rollout_bytes_per_step(rollout) -> int:
    arrays = [*rollout.obs.values(), rollout.u, rollout.actions, rollout.logp, rollout.values, rollout.rewards,
              rollout.terminated, rollout.truncated, rollout.next_values, rollout.advantages, rollout.returns]
    return int(round(sum(a.nbytes for a in arrays) / rollout.size))


def _dataset_bytes_per_step(ds) -> int:
    arrays = [*ds.obs.values(), ds.actions, ds.rewards, ds.episode_starts]
    return int(round(sum(a.nbytes for a in arrays) / ds.num_steps))


class _Bench:
    """One agent: `step()` runs one timed update on prepared data; `prepare()` is untimed."""

    def __init__(self, name: str, row: dict[str, Any], prepare: Callable[[], Any], step: Callable[[Any], Any],
                 per_update_steps: int | None, device: torch.device = torch.device("cpu")) -> None:
        self.name, self.row, self.prepare, self.step, self.device = name, row, prepare, step, device
        self.per_update_steps = per_update_steps  # agent steps per update (None: offline)
        self.times: list[float] = []

    def run(self, record: bool) -> None:
        data = self.prepare()
        t0 = time.perf_counter()
        self.step(data)
        synchronize(self.device)
        dt = (time.perf_counter() - t0) * 1e3
        if record:
            self.times.append(dt)


def _sac_bench(name: str, cfg: SACConfig, space: gym.spaces.Dict, state_cfg: StateConfig, rows: int,
               rng: np.random.Generator, seed: int, buffers: dict, device: torch.device) -> _Bench:
    agent = build_agent(name, space, cfg, str(device), seed)
    horizon = cfg.slt_horizon if agent.use_slt else 0
    key = (tuple(space.spaces), horizon)
    if key not in buffers:
        buffer = ReplayBuffer(space, rows + rows // 10 + 10, future_horizon=horizon, seed=seed + 2, device=device)
        _fill(buffer, rng, rows, lambda: _random_obs(rng, space, state_cfg))
        buffers[key] = buffer
    buffer = buffers[key]
    batch = f"{cfg.batch_size}" + (f" x {cfg.drq_views} views" if name == "drq" else "")
    note = "SAC + SLT" if agent.use_slt else "SAC"
    if name in IMAGE_AGENTS:
        note += f", {space[BEV].shape[0]}x{space[BEV].shape[1]}x{space[BEV].shape[2]} frames + scene state stored"
    row = {"batch": batch, "bytes_per_transition": buffer.bytes_per_transition, "buffer_rows": len(buffer),
           "note": note}
    return _Bench(name, row, lambda: buffer.sample(cfg.batch_size), agent.update, 1, device)


def _ppo_bench(cfg, space: gym.spaces.Dict, rng: np.random.Generator, seed: int, device: torch.device) -> _Bench:
    agent = build_agent("ppo", space, cfg, str(device), seed)
    image_space = gym.spaces.Dict({BEV: space[BEV]})
    rollout = agent.new_rollout(image_space)
    # Real collection-time u, log-probs and values (so the PPO ratio stays near 1).
    chunk = 64
    while not rollout.full:
        n = min(chunk, rollout.size - rollout.pos)
        obs = {BEV: random_bev(rng, (n, *space[BEV].shape))}
        action, u, logp, value = agent.act_with_info(obs)
        for i in range(n):
            end = rng.random() < 1.0 / 60
            terminated = bool(end and rng.random() < 0.7)
            truncated = bool(end and not terminated)
            reward = float(terminated) * (1.0 if rng.random() < 0.5 else -1.0)
            rollout.add({BEV: obs[BEV][i]}, u[i], action[i], float(logp[i]), float(value[i]), reward,
                        terminated, truncated, float(value[i]) if truncated else None)
    last_value = float(agent.value({BEV: random_bev(rng, (1, *space[BEV].shape))})[0])

    def prepare():
        rollout.finish(last_value)  # fresh GAE and tensor cache, as for each new rollout
        return rollout

    row = {"batch": f"{cfg.rollout_steps} x {cfg.epochs} epochs, mb {cfg.minibatch_size}",
           "bytes_per_transition": _rollout_bytes_per_step(rollout), "rollout_steps": cfg.rollout_steps,
           "note": f"one update = whole rollout ({cfg.rollout_steps // cfg.minibatch_size * cfg.epochs} "
                   f"minibatch steps); per agent step = / {cfg.rollout_steps}"}
    return _Bench("ppo", row, prepare, agent.update, cfg.rollout_steps, device)


def _dt_bench(cfg, space: gym.spaces.Dict, state_cfg: StateConfig, rows: int, rng: np.random.Generator,
              seed: int, device: torch.device) -> _Bench:
    agent = build_agent("dt", space, cfg, str(device), seed)
    episodes, total = [], 0
    while total < rows:
        T = int(min(rows - total, max(2, rng.geometric(1 / 60))))
        rewards = np.zeros(T, np.float32)
        rewards[-1] = rng.choice([-1.0, 0.0, 1.0])
        episodes.append(Episode(random_scene(rng, state_cfg, (T,)),
                                rng.uniform(-1, 1, (T, 2)).astype(np.float32), rewards))
        total += T
    ds = EpisodeDataset.from_episodes(episodes)
    window_rng = np.random.default_rng(seed + 5)
    row = {"batch": f"{cfg.batch_size} x {cfg.context} ctx", "bytes_per_transition": _dataset_bytes_per_step(ds),
           "dataset_steps": ds.num_steps,
           "note": f"offline ({cfg.state_encoder} state encoder): ms per gradient update, no agent steps"}
    return _Bench("dt", row, lambda: ds.sample_windows(cfg.batch_size, cfg.context, window_rng), agent.update, None,
                  device)


def bench_baselines(
    agents: Sequence[str] = DEFAULT_AGENTS,
    iters: int = 20,
    warmup: int = 3,
    seed: int = 0,
    json_path: str | Path | None = None,
    threads: int | None = 1,
    quick: bool = False,
    ppo_repeats: int = 2,
    buffer_rows: int | None = None,
    device: str = "cpu",
) -> dict[str, Any]:
    """Median ms per update of each agent (default configs) and of the MLP SAC reference.

    Returns (and writes as JSON to `json_path`) `rows` (one per agent: `update_ms`,
    `agent_step_ms` (None for dt), `ratio_to_mlp_sac`, `bytes_per_transition`, `timed`
    (number of timed updates), `batch`, `note`), `mlp_sac` (the reference's ms), plus
    `threads`, `torch`, `load_avg` and the settings. `quick` shrinks the data (buffers of
    300 rows, a PPO rollout of 64 steps x 1 epoch) for tests; `buffer_rows` sets the replay
    and dataset size (default 2000, 300 with `quick`). PPO is timed `ppo_repeats` times
    (its update is a whole rollout). `threads` sets torch's intra-op threads for this call;
    `device` is where every learner and the reference run (synchronised on CUDA).
    """
    if threads is not None:
        previous = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            return bench_baselines(agents, iters, warmup, seed, json_path, None, quick, ppo_repeats, buffer_rows,
                                   device)
        finally:
            torch.set_num_threads(previous)
    unknown = [a for a in agents if a not in LEARNED]
    if unknown:
        raise ValueError(f"unknown learned agent(s) {unknown}; valid: {', '.join(LEARNED)}")
    if iters < 1:
        raise ValueError(f"iters must be >= 1, got {iters}")
    rows = buffer_rows if buffer_rows is not None else (300 if quick else 2_000)
    dev = check_device(device)
    state_cfg = StateConfig()
    scene_space = env_observation_space(state_cfg)
    image_space = env_observation_space(state_cfg, RasterConfig())
    rng = np.random.default_rng(seed)
    t_setup = time.perf_counter()

    buffers: dict = {}
    benches: list[_Bench] = []
    for name in agents:
        space = image_space if name in IMAGE_AGENTS else scene_space
        if name == "ppo":
            cfg = default_config("ppo", **(dict(rollout_steps=64, epochs=1) if quick else {}))
            benches.append(_ppo_bench(cfg, space, rng, seed, dev))
        elif name == "dt":
            benches.append(_dt_bench(default_config("dt"), space, state_cfg, rows, rng, seed, dev))
        else:
            benches.append(_sac_bench(name, default_config(name), space, state_cfg, rows, rng, seed, buffers, dev))

    # The reference: plain MLP SAC on the flattened scene state, batch 32.
    ref_cfg = SACConfig()
    key = (tuple(scene_space.spaces), 0)
    if key not in buffers:
        buffers[key] = ReplayBuffer(scene_space, rows + rows // 10 + 10, future_horizon=0, seed=seed + 2,
                                    device=dev)
        _fill(buffers[key], rng, rows, lambda: _random_obs(rng, scene_space, state_cfg))
    ref_buffer = buffers[key]
    sample = ref_buffer.sample(MLP_BATCH)
    mlp = MLPSAC(_flat(sample.obs).shape[1], lr=ref_cfg.lr, device=dev)

    def mlp_prepare():
        b = ref_buffer.sample(MLP_BATCH)
        return _flat(b.obs), b.action, b.reward, _flat(b.next_obs), b.done

    ref = _Bench("mlp-sac", {}, mlp_prepare, lambda args: mlp.update(*args), 1, dev)
    setup_s = time.perf_counter() - t_setup

    # PPO: only `ppo_repeats` timed updates, spread evenly over the measured rounds, no warm-up.
    n_ppo = max(1, min(ppo_repeats, iters))
    ppo_rounds = {warmup + (k * iters) // n_ppo for k in range(n_ppo)}
    everyone = [ref, *benches]
    t_run = time.perf_counter()
    for i in range(warmup + iters):
        start = i % len(everyone)  # rotate the order so no one always runs right after a given agent
        for b in everyone[start:] + everyone[:start]:
            if b.name == "ppo" and i not in ppo_rounds:
                continue
            b.run(record=i >= warmup)
    run_s = time.perf_counter() - t_run

    mlp_ms = statistics.median(ref.times)
    out_rows = []
    for b in benches:
        update_ms = statistics.median(b.times)
        step_ms = None if b.per_update_steps is None else update_ms / b.per_update_steps
        ratio = (step_ms if step_ms is not None else update_ms) / mlp_ms
        row = {"agent": b.name, "update_ms": round(update_ms, 3),
               "agent_step_ms": None if step_ms is None else round(step_ms, 4),
               "ratio_to_mlp_sac": round(ratio, 3), "timed": len(b.times), **b.row}
        if b.name == "ppo":
            row["note"] += f"; timed {len(b.times)}x (no warm-up)"
        out_rows.append(row)
    result = {
        "rows": out_rows,
        "mlp_sac": {"update_ms": round(mlp_ms, 3), "batch": MLP_BATCH, "flat_obs_dim": int(_flat(sample.obs).shape[1]),
                    "bytes_per_transition": ref_buffer.bytes_per_transition, "timed": len(ref.times)},
        "threads": torch.get_num_threads(),
        "device": str(dev),
        "torch": torch.__version__,
        "load_avg": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
        "iters": iters, "warmup": warmup, "ppo_repeats": n_ppo, "quick": quick, "buffer_rows": rows, "seed": seed,
        "setup_s": round(setup_s, 1), "run_s": round(run_s, 1),
    }
    print(format_table(result))
    if json_path is not None:
        Path(json_path).write_text(json.dumps(result, indent=1))
    return result


def format_table(result: dict[str, Any]) -> str:
    """The Markdown table of a `bench_baselines` result."""
    def fmt(x: float | None, digits: int = 2) -> str:
        return "—" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"

    m = result["mlp_sac"]
    lines = [
        "| agent | batch | ms per update | ms per agent step | ratio to MLP SAC | bytes per transition | note |",
        "|---|---|---:|---:|---:|---:|---|",
        f"| MLP SAC 256x256 (reference) | {m['batch']} | {fmt(m['update_ms'])} | {fmt(m['update_ms'])} | 1.00 | "
        f"{m['bytes_per_transition']} | flattened state ({m['flat_obs_dim']} features) |",
    ]
    for r in result["rows"]:
        lines.append(f"| {r['agent']} | {r['batch']} | {fmt(r['update_ms'])} | {fmt(r['agent_step_ms'], 3)} | "
                     f"{fmt(r['ratio_to_mlp_sac'])} | {r['bytes_per_transition']} | {r['note']} |")
    load = result.get("load_avg")
    lines.append(f"\nmedians of {result['iters']} timed updates after {result['warmup']} warm-up "
                 f"(ppo: {result['ppo_repeats']}), interleaved round-robin; threads {result['threads']}, "
                 f"torch {result['torch']}" + (f", load average {load[0]:.1f}" if load else ""))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", nargs="+", default=list(DEFAULT_AGENTS))
    parser.add_argument("--json", default=None, help="write the result dict here")
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--ppo-repeats", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="tiny data (tests)")
    args = parser.parse_args(argv)
    bench_baselines(args.agents, args.iters, args.warmup, json_path=args.json, threads=args.threads,
                    quick=args.quick, ppo_repeats=args.ppo_repeats)


if __name__ == "__main__":
    main()
