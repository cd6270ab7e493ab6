"""Evaluation of any policy on a scenario split: eval.json, episodes.csv, trajectories, videos.

Every agent meets the same episodes: episode i of a split always has the same seed.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np

import scenerep
from scenerep.envs.scenario_env import ScenarioEnv


class Policy(Protocol):
    """What evaluation needs from an agent."""

    def reset(self) -> None: ...

    def act(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> np.ndarray: ...


@dataclass
class EpisodeResult:
    index: int
    seed: int
    outcome: str
    steps: int
    completion_time_s: float | None
    episode_return: float
    trajectory: str
    wall_s: float


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def git_commit() -> str | None:
    """The commit of the scenerep source tree, if it is a git checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def run_episode(env: ScenarioEnv, policy: Policy, index: int, traj_path: Path | None,
                frames: list | None = None) -> EpisodeResult:
    """One episode of `policy`; writes its per-step trajectory log to `traj_path`."""
    t0 = time.perf_counter()
    obs, info = env.reset(seed=index)
    policy.reset()
    rows = []
    total = 0.0
    if frames is not None:
        frames.append(env.render())
    while True:
        action = np.asarray(policy.act(obs, info), dtype=np.float32)
        x, y, h = info["ego_pose"]
        rows.append((info["sim_steps"], x, y, h, info["ego_speed"], float(action[0]), float(action[1])))
        obs, r, terminated, truncated, info = env.step(action)
        total += r
        if frames is not None:
            frames.append(env.render())
        if terminated or truncated:
            break
    if traj_path is not None:
        traj_path.parent.mkdir(parents=True, exist_ok=True)
        with open(traj_path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["sim_step", "x", "y", "heading", "speed", "action_speed", "action_lane"])
            w.writerows(rows)
    return EpisodeResult(
        index=index,
        seed=info["episode_seed"],
        outcome=info["outcome"],
        steps=info["sim_steps"],
        completion_time_s=info.get("completion_time_s"),
        episode_return=total,
        trajectory=str(traj_path.name) if traj_path is not None else "",
        wall_s=time.perf_counter() - t0,
    )


def summarise(results: list[EpisodeResult], meta: dict[str, Any]) -> dict[str, Any]:
    """Rates over the episodes without a simulator error, with a Wilson interval."""
    ok = [r for r in results if r.outcome != "sim_error"]
    n = len(ok)

    def rate(name: str) -> float:
        return sum(r.outcome == name for r in ok) / n if n else 0.0

    succ = [r for r in ok if r.outcome == "success"]
    times = [r.completion_time_s for r in succ if r.completion_time_s is not None]
    return {
        **meta,
        "episodes": len(results),
        "success_rate": rate("success"),
        "collision_rate": rate("collision"),
        "stagnation_rate": rate("timeout"),
        "off_route_rate": rate("off_route"),
        "sim_errors": len(results) - n,
        "success_ci95": list(wilson_interval(len(succ), n)),
        "completion_time_s": {"mean": float(np.mean(times)), "std": float(np.std(times))} if times else None,
        "mean_return": float(np.mean([r.episode_return for r in ok])) if ok else 0.0,
        "mean_steps": float(np.mean([r.steps for r in ok])) if ok else 0.0,
        "wall_s": float(sum(r.wall_s for r in results)),
        "scenerep_version": scenerep.__version__,
        "git_commit": git_commit(),
    }


def evaluate(
    make_policy: Callable[[ScenarioEnv], Policy],
    scenario: str,
    split: str = "test",
    episodes: int = 50,
    seed: int = 0,
    out_dir: str | Path | None = None,
    backend: str = "highway",
    render: int = 0,
    agent_name: str = "agent",
    env_kwargs: dict | None = None,
    progress: bool = True,
    run_info: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Evaluate a policy on episodes 0..episodes-1 of a split; write the result files.

    `seed` seeds the policy's own randomness (numpy and torch); the episodes themselves
    are fixed by the split. `run_info` (a trained agent's training seed, checkpoint and
    settings) goes into eval.json as `run`, so results can be grouped over seeds.
    """
    import torch

    np.random.seed(seed)
    torch.manual_seed(seed)
    env = ScenarioEnv(scenario=scenario, split=split, backend=backend,
                      render_mode="rgb_array" if render else None, **(env_kwargs or {}))
    policy = make_policy(env)
    env_config = env.config()
    out = Path(out_dir) if out_dir is not None else None
    results: list[EpisodeResult] = []
    iterator = range(episodes)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"{agent_name} {scenario}/{split}", unit="ep")
    for i in iterator:
        frames = [] if i < render else None
        traj = out / "trajectories" / f"episode_{i:04d}.csv" if out is not None else None
        res = run_episode(env, policy, i, traj, frames)
        results.append(res)
        if frames and out is not None:
            write_video(frames, out / "videos" / f"episode_{i:04d}_{res.outcome}.gif", fps=10)
    env.close()
    meta = {"scenario": scenario, "backend": backend, "agent": agent_name, "split": split, "seed": seed}
    summary = summarise(results, meta)
    summary["env"] = env_config  # frame skip, state sizes, backend settings: what was evaluated
    if run_info is not None:
        summary["run"] = run_info
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        with open(out / "episodes.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["episode", "seed", "outcome", "steps", "completion_time_s", "return", "trajectory"])
            for r in results:
                w.writerow([r.index, r.seed, r.outcome, r.steps,
                            "" if r.completion_time_s is None else f"{r.completion_time_s:.1f}",
                            f"{r.episode_return:.3f}", f"trajectories/{r.trajectory}"])
        (out / "eval.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def write_video(frames: list[np.ndarray], path: Path, fps: int = 10) -> None:
    """Write frames as an animated GIF (every other frame, to keep it small)."""
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, [f[::2, ::2] for f in frames[::2]], duration=2.0 / fps, loop=0)


def format_table(summary: dict[str, Any]) -> str:
    """A one-row text table of an evaluation summary."""
    lo, hi = summary["success_ci95"]
    ct = summary["completion_time_s"]
    ct_s = f"{ct['mean']:.1f}±{ct['std']:.1f}" if ct else "-"
    head = f"{'agent':<14}{'scenario':<14}{'split':<6}{'eps':>4}  {'succ%':>6} {'95% CI':>12}  {'coll%':>6} {'stag%':>6} {'off%':>5}  {'time s':>9}"
    row = (
        f"{summary['agent']:<14}{summary['scenario']:<14}{summary['split']:<6}{summary['episodes']:>4}  "
        f"{100 * summary['success_rate']:6.1f} {f'[{100 * lo:.0f},{100 * hi:.0f}]':>12}  "
        f"{100 * summary['collision_rate']:6.1f} {100 * summary['stagnation_rate']:6.1f} "
        f"{100 * summary['off_route_rate']:5.1f}  {ct_s:>9}"
    )
    return head + "\n" + row


def markdown_table(summaries: list[dict[str, Any]]) -> str:
    """A Markdown table of evaluation summaries (one row each), for the README."""
    lines = [
        "| agent | scenario | split | episodes | success % [95% CI] | collision % | stagnation % "
        "| off-route % | completion s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        lo, hi = s["success_ci95"]
        ct = s["completion_time_s"]
        ct_s = f"{ct['mean']:.1f} ± {ct['std']:.1f}" if ct else "-"
        lines.append(
            f"| {s['agent']} | {s['scenario']} | {s['split']} | {s['episodes']} | "
            f"{100 * s['success_rate']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}] | {100 * s['collision_rate']:.0f} | "
            f"{100 * s['stagnation_rate']:.0f} | {100 * s['off_route_rate']:.0f} | {ct_s} |"
        )
    return "\n".join(lines)
