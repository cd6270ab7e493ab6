"""Learner cost: ms per full Scene-Rep update vs. a plain 256x256 MLP SAC update.

Run: `PYTHONPATH=src python -m scenerep.bench.learner [--json out.json] [--iters N]`.
Also provides `random_scene`, a mask-respecting random scene-state generator used by the
tests and by this benchmark (no simulator needed).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from scenerep.agents.sac import SACConfig
from scenerep.data.replay import ReplayBuffer
from scenerep.envs.action import ACTION_DIM
from scenerep.registry import build_agent
from scenerep.scene.spaces import (
    CANDIDATE_ROUTES,
    MOTION_HISTORY,
    MOTION_MASK,
    OBS_KEYS,
    ROUTE_MASK,
    StateConfig,
    observation_space,
)


def random_scene(
    rng: np.random.Generator,
    state_cfg: StateConfig | None = None,
    batch_shape: tuple[int, ...] = (),
    p_missing_neighbour: float = 0.3,
    p_missing_route: float = 0.2,
) -> dict[str, np.ndarray]:
    """A plausible ego-frame scene state: front-padded histories, prefix-valid routes.

    Padded entries are exactly zero and masked; some neighbour rows are entirely masked,
    some vehicles have no valid route; the ego always has its current step.
    """
    cfg = state_cfg or StateConfig()
    N1, T, K, P = cfg.n_neighbours + 1, cfg.history_steps, cfg.num_routes, cfg.route_points
    shp = tuple(batch_shape)
    # Motion history: the last `length` steps are real (zero-padded at the front).
    length = rng.integers(1, T + 1, size=(*shp, N1))
    length[..., 1:] *= rng.random((*shp, N1 - 1)) > p_missing_neighbour
    motion_mask = (np.arange(T) >= T - length[..., None]).astype(np.int8)
    pos = rng.uniform(-40, 40, (*shp, N1, 1, 2))
    pos[..., 0, :, :] = 0.0
    heading = rng.uniform(-math.pi, math.pi, (*shp, N1, 1))
    speed = rng.uniform(0, 10, (*shp, N1, 1))
    t = (np.arange(T) - (T - 1)) * 0.1  # seconds relative to now
    vel = np.stack((np.cos(heading), np.sin(heading)), -1) * speed[..., None]
    xy = pos + vel * t[:, None]
    motion = np.concatenate(
        (xy, np.broadcast_to(vel, xy.shape), np.broadcast_to(heading[..., None], (*xy.shape[:-1], 1))), -1
    )
    motion = (motion * motion_mask[..., None]).astype(np.float32)
    # Routes: a valid prefix of waypoints ahead of each real vehicle.
    n_pts = rng.integers(2, P + 1, size=(*shp, N1, K))
    n_pts *= rng.random((*shp, N1, K)) > p_missing_route
    n_pts *= (length > 0)[..., None]
    route_mask = (np.arange(P) < n_pts[..., None]).astype(np.int8)
    bend = rng.uniform(-0.1, 0.1, (*shp, N1, K, 1))
    psi = heading[..., None] + bend * np.arange(P)
    step = np.stack((np.cos(psi), np.sin(psi)), -1) * 2.0
    wp = pos[..., None, :, :] + np.cumsum(step, -2)
    routes = np.concatenate((wp, (np.remainder(psi + math.pi, 2 * math.pi) - math.pi)[..., None]), -1)
    routes = (routes * route_mask[..., None]).astype(np.float32)
    return {
        MOTION_HISTORY: motion,
        MOTION_MASK: motion_mask,
        CANDIDATE_ROUTES: routes,
        ROUTE_MASK: route_mask,
    }


def fill_replay(
    buffer: ReplayBuffer,
    rng: np.random.Generator,
    transitions: int,
    mean_episode_length: int = 60,
    state_cfg: StateConfig | None = None,
) -> None:
    """Add synthetic episodes of random scenes (ends: terminated or truncated)."""
    obs = random_scene(rng, state_cfg)
    t = 0
    for _ in range(transitions):
        next_obs = random_scene(rng, state_cfg)
        t += 1
        end = rng.random() < 1.0 / mean_episode_length
        terminated = bool(end and rng.random() < 0.7)
        truncated = bool(end and not terminated)
        action = rng.uniform(-1, 1, 2).astype(np.float32)
        reward = float(terminated) * (1.0 if rng.random() < 0.5 else -1.0)
        buffer.add(obs, action, reward, next_obs, terminated, truncated)
        obs = random_scene(rng, state_cfg) if end else next_obs


def check_device(device: str) -> torch.device:
    """The torch device a bench runs on; a clear error where CUDA is asked for and absent."""
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r}: CUDA is not available on this machine (valid here: cpu)")
    return dev


def synchronize(device: torch.device) -> None:
    """Wait for the device's queued work, so wall time measures it (a no-op on CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class MLPSAC:
    """Plain SAC (CleanRL-style) with 256x256 MLPs on the flattened state: the baseline."""

    def __init__(self, obs_dim: int, action_dim: int = ACTION_DIM, hidden: int = 256, lr: float = 1e-4,
                 device: torch.device | str = "cpu") -> None:
        def mlp(i: int, o: int) -> nn.Sequential:
            return nn.Sequential(nn.Linear(i, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, o)).to(device)

        self.qf1, self.qf2 = mlp(obs_dim + action_dim, 1), mlp(obs_dim + action_dim, 1)
        self.qf1_target, self.qf2_target = copy.deepcopy(self.qf1), copy.deepcopy(self.qf2)
        self.actor = mlp(obs_dim, 2 * action_dim)
        self.log_alpha = torch.zeros((), requires_grad=True, device=device)
        self.q_optimizer = torch.optim.Adam([*self.qf1.parameters(), *self.qf2.parameters()], lr=lr, fused=True)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=lr, fused=True)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=lr, fused=True)
        self.target_entropy = -float(action_dim)

    def sample(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        mean, log_std = self.actor(obs).chunk(2, -1)
        log_std = log_std.clamp(-20, 2)
        u = mean + log_std.exp() * torch.randn_like(mean)
        logp = (-0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        logp = logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1, keepdim=True)
        return torch.tanh(u), logp

    def update(self, obs: Tensor, action: Tensor, reward: Tensor, next_obs: Tensor, done: Tensor) -> None:
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            a_next, logp_next = self.sample(next_obs)
            x_next = torch.cat((next_obs, a_next), -1)
            q_next = torch.min(self.qf1_target(x_next), self.qf2_target(x_next)) - alpha * logp_next
            y = reward[:, None] + 0.99 * (1 - done[:, None]) * q_next
        x = torch.cat((obs, action), -1)
        q_loss = F.mse_loss(self.qf1(x), y) + F.mse_loss(self.qf2(x), y)
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()
        a_pi, logp = self.sample(obs)
        x_pi = torch.cat((obs, a_pi), -1)
        actor_loss = (alpha * logp - torch.min(self.qf1(x_pi), self.qf2(x_pi))).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()
        alpha_loss = (-self.log_alpha.exp() * (logp.detach() + self.target_entropy)).mean()
        self.alpha_optimizer.zero_grad()
        alpha_loss.backward()
        self.alpha_optimizer.step()
        with torch.no_grad():
            for net, tgt in ((self.qf1, self.qf1_target), (self.qf2, self.qf2_target)):
                for p, tp in zip(net.parameters(), tgt.parameters()):
                    tp.mul_(0.995).add_(p, alpha=0.005)


def _flat(obs: dict[str, Tensor]) -> Tensor:
    B = obs[MOTION_HISTORY].shape[0]
    return torch.cat([obs[k].reshape(B, -1).float() for k in OBS_KEYS], -1)


def bench_learner(
    json_path: str | Path | None = None,
    iters: int = 30,
    warmup: int = 5,
    config: SACConfig | None = None,
    preset: str = "scenerep",
    fill: int = 2_000,
    seed: int = 0,
    threads: int | None = None,
    device: str = "cpu",
    compile: bool = False,
) -> dict[str, Any]:
    """Time one full update (SAC + SLT) and one plain MLP-SAC update at the same batch size.

    Returns (and optionally writes as JSON) `full_update_ms`, `mlp_sac_update_ms`, `ratio`,
    `replay_bytes_per_transition`, plus `sample_ms` (replay sampling, not in the update
    time), `threads`, `batch_size`, `device`, `minutes_per_100k` (the updates of 100k
    agent steps at one update per step, or per `update_every` steps) and the config used.
    Times are medians of wall time, the two updates interleaved so both see the same load
    on a shared machine; on CUDA each is synchronised. `threads` sets torch's intra-op
    threads for this call only (restored after); `compile` times the agent with
    `train --compile`'s compiled encoders (compiled during the warm-up updates).
    """
    if threads is not None:
        previous = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            return bench_learner(json_path, iters, warmup, config, preset, fill, seed, device=device, compile=compile)
        finally:
            torch.set_num_threads(previous)
    dev = check_device(device)
    cfg = config or SACConfig()
    state_cfg = StateConfig()
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(state_cfg, capacity=cfg.buffer_size, future_horizon=cfg.slt_horizon, seed=seed,
                          device=dev)
    fill_replay(buffer, rng, min(fill, cfg.buffer_size - 2), state_cfg=state_cfg)
    agent = build_agent(preset, observation_space(state_cfg), cfg, str(dev), seed=seed)
    if compile:
        agent.compile_encoders()
    batch_rows = cfg.batch_size * (cfg.update_every if cfg.update_every_mode == "batch" else 1)

    n = iters + warmup
    t0 = time.perf_counter()
    batches = [buffer.sample(batch_rows) for _ in range(n)]
    sample_ms = (time.perf_counter() - t0) * 1e3 / n
    obs_dim = _flat(batches[0].obs).shape[1]
    baseline = MLPSAC(obs_dim, lr=cfg.lr, device=dev)
    flat = [(_flat(b.obs)[: cfg.batch_size], b.action[: cfg.batch_size], b.reward[: cfg.batch_size],
             _flat(b.next_obs)[: cfg.batch_size], b.done[: cfg.batch_size]) for b in batches]

    # Interleave the two so both see the same machine load (this CPU is shared).
    full_times, mlp_times = [], []
    for i in range(n):
        t0 = time.perf_counter()
        agent.update(batches[i])
        synchronize(dev)
        t1 = time.perf_counter()
        baseline.update(*flat[i])
        synchronize(dev)
        t2 = time.perf_counter()
        if i >= warmup:
            full_times.append((t1 - t0) * 1e3)
            mlp_times.append((t2 - t1) * 1e3)
    full_ms = statistics.median(full_times)
    mlp_ms = statistics.median(mlp_times)
    # Agent steps per update: 1, or `update_every` K (one K-times batch, or K updates of
    # which this times one).
    per_step_ms = full_ms / cfg.update_every if cfg.update_every_mode == "batch" else full_ms

    result = {
        "full_update_ms": round(full_ms, 3),
        "mlp_sac_update_ms": round(mlp_ms, 3),
        "ratio": round(per_step_ms / mlp_ms, 3),
        "agent_step_ms": round(per_step_ms, 3),
        "minutes_per_100k": round(per_step_ms * 100_000 / 60_000, 1),
        "device": str(dev),
        "update_every": cfg.update_every,
        "update_every_mode": cfg.update_every_mode,
        "compiled": compile,
        "replay_bytes_per_transition": buffer.bytes_per_transition,
        "sample_ms": round(sample_ms, 3),
        "threads": torch.get_num_threads(),
        "batch_size": cfg.batch_size,
        "preset": preset,
        "flat_obs_dim": obs_dim,
        "config": cfg.to_dict(),
    }
    every = (f", every {cfg.update_every} steps ({cfg.update_every_mode}): {per_step_ms:.1f} ms per agent step"
             if cfg.update_every > 1 else "")
    print(
        f"full update ({preset}, batch {batch_rows}, T_f {cfg.slt_horizon}, width {cfg.width}, "
        f"bf16 {cfg.bf16_autocast}, {dev}{', compiled' if compile else ''}): {full_ms:.1f} ms{every} | MLP SAC 256x256: {mlp_ms:.2f} ms | "
        f"ratio {per_step_ms / mlp_ms:.2f} | {per_step_ms * 100_000 / 60_000:.0f} min of updates per 100k steps | "
        f"replay {buffer.bytes_per_transition} B/transition | sample {sample_ms:.2f} ms | "
        f"threads {torch.get_num_threads()}"
    )
    if json_path is not None:
        Path(json_path).write_text(json.dumps(result, indent=1))
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default=None, help="write the result dict here")
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--preset", default="scenerep")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads for this run")
    parser.add_argument("--bf16", action="store_true", help="bfloat16 autocast")
    parser.add_argument("--width", type=int, default=SACConfig.width)
    args = parser.parse_args(argv)
    cfg = SACConfig(bf16_autocast=args.bf16, width=args.width)
    bench_learner(args.json, args.iters, args.warmup, cfg, args.preset, threads=args.threads)


if __name__ == "__main__":
    main()
