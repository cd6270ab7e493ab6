"""The Decision Transformer's offline dataset (paper baseline 5): successful episodes of a
trained run, recorded step by step (`scenerep collect`).

The dataset is made as the authors made it, minus their defect: a trained agent's
STOCHASTIC policy drives episodes and only successful ones are kept (500 by default).
Their collector stored the initial state at every step; `collect_dataset` stores the
state really observed at each step (a copy of each observation, so no array is shared).

Episode seeds of the collector are `COLLECT_EPISODE_OFFSET + i` of the split: training
run seed s uses episodes s * EPISODES_PER_SEED + i (< 1e9 for every run seed below 1000),
so the collected episodes are never those a run trained on.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

from scenerep.data.episodes import Episode, EpisodeDataset
from scenerep.envs.action import ACTION_DIM
from scenerep.envs.episode import StepRecord, run_episode
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.files import git_commit, recorded_path
from scenerep.runs import load_agent, run_env_kwargs
from scenerep.scene.spaces import OBS_KEYS, observation_space
from scenerep.training.run_folder import CHECKPOINTS

#: Episode index offset of the collector (disjoint from training's s * 1_000_000 + i).
COLLECT_EPISODE_OFFSET = 1_000_000_000


def record_episode(env: ScenarioEnv, policy_fn: Callable[[dict[str, np.ndarray]], np.ndarray],
                   index: int) -> tuple[Episode, str]:
    """Run one episode (`env.reset(seed=index)`) and record, at every step, the observation
    really observed there (a copy), the action taken and the reward that followed."""
    states: dict[str, list[np.ndarray]] = {k: [] for k in OBS_KEYS}
    actions, rewards = [], []

    def record(step: StepRecord) -> None:
        for k in OBS_KEYS:
            states[k].append(np.array(step.obs[k], copy=True))
        actions.append(step.action.reshape(ACTION_DIM))
        rewards.append(step.reward)

    result = run_episode(env, _ObsPolicy(policy_fn), index, on_step=record)
    episode = Episode({k: np.stack(v) for k, v in states.items()}, np.stack(actions),
                      np.asarray(rewards, np.float32))
    return episode, result.outcome


class _ObsPolicy:
    """A function of the observation as an episode `Policy`."""

    def __init__(self, fn: Callable[[dict[str, np.ndarray]], np.ndarray]) -> None:
        self.fn = fn

    def reset(self) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray], info: dict) -> np.ndarray:
        return self.fn(obs)


def collect_dataset(
    run: Path,
    episodes_wanted: int = 500,
    *,
    out: Path | None,
    max_attempts: int | None = None,
    give_up_after: int | None = None,
    scenario: str | None = None,
    split: str = "train",
    checkpoint: str = "best",
    device: str = "auto",
    progress: bool = True,
    policy_fn: Callable[[dict[str, np.ndarray]], np.ndarray] | None = None,
    resume: bool = False,
    save_every: int = 20,
    label: str = "collect",
) -> EpisodeDataset:
    """Successful episodes of a trained run's stochastic policy, saved to `out` (unless None).

    Loads `load_agent(run, checkpoint, device)` (`best`: its `last` checkpoint if it has
    no best yet; `last`: for a run whose best training window tested worse than its end)
    and drives `agent.act(obs, deterministic=False)` (or `policy_fn(obs)`, for tests) on
    the run's scenario (or `scenario`) and `split`, with the run's frame_skip, state sizes
    and backend settings, over episodes COLLECT_EPISODE_OFFSET + i, i = 0, 1, .... Stops
    when `episodes_wanted` successes are kept or after `max_attempts` episodes (None:
    20 x episodes_wanted), or after `give_up_after` episodes if none of them succeeded (a
    policy that never reaches the goal would otherwise drive all `max_attempts`). The meta
    records the source run and the success ratio.

    Long collections are resumable: every `save_every` episodes the episodes so far go to
    `<out>.partial.npz` (atomically); `resume=True` continues from there. The policy's
    random actions are seeded by the episode index, so a resumed collection keeps exactly
    the episodes an uninterrupted one would. `label` starts its progress lines (a sweep
    trial's id).
    """
    run = Path(run)
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint {checkpoint!r}: expected one of {', '.join(CHECKPOINTS)}")
    agent, config = load_agent(run, checkpoint, device)
    env_cfg = config["env"]
    scenario = scenario or env_cfg["scenario"]
    max_attempts = 20 * episodes_wanted if max_attempts is None else max_attempts
    fn = policy_fn if policy_fn is not None else (lambda obs: agent.act(obs, deterministic=False))
    # The run's frame skip, state sizes and raster frames (an image agent as the source
    # sees its frames), and its backend settings.
    env_kwargs = run_env_kwargs(config)
    env = ScenarioEnv(scenario=scenario, split=split, backend=env_cfg.get("backend", "highway"), **env_kwargs)
    kept: list[Episode] = []
    outcomes: dict[str, int] = {}
    attempts = 0
    wall_before = 0.0
    partial = Path(str(out) + ".partial.npz") if out is not None else None
    if partial is not None and partial.exists():
        if not resume:
            env.close()
            raise ValueError(f"{partial} holds an unfinished collection: pass --resume to continue it, "
                             f"or delete it to start again")
        done = EpisodeDataset.load(partial)
        was = done.meta.get("source_checkpoint") or {}
        now = config.get("checkpoint") or {}
        same_run = Path(done.meta.get("source_run", "")).resolve() == run.resolve()
        if (not same_run or done.meta.get("scenario") != scenario
                or was.get("which") != now.get("which")):
            env.close()
            raise ValueError(f"{partial} was collected from {done.meta.get('source_run')} "
                             f"({was.get('which')} checkpoint) on {done.meta.get('scenario')}, not "
                             f"{run.resolve()} ({now.get('which')} checkpoint) on {scenario}")
        kept = list(done.episodes())
        outcomes = dict(done.meta["outcomes"])
        attempts = int(done.meta["episodes_attempted"])
        wall_before = float(done.meta.get("wall_s", 0.0))

    def meta() -> dict:
        """The dataset's record of where its episodes came from (so far)."""
        return {
            "source_run": recorded_path(run),
            "source_git_commit": config.get("git_commit"),
            "source_checkpoint": config.get("checkpoint"),
            "collector_git_commit": git_commit(),
            "agent": config["train"]["agent"],
            "policy": "stochastic" if policy_fn is None else "custom policy_fn",
            "stochastic": policy_fn is None,
            "scenario": scenario,
            "split": split,
            "frame_skip": env_cfg["frame_skip"],
            "state": env_cfg["state"],
            "backend_kwargs": env_kwargs["backend_kwargs"],
            "episode_index_offset": COLLECT_EPISODE_OFFSET,
            "episodes_wanted": episodes_wanted,
            "episodes_attempted": attempts,
            "episodes_kept": len(kept),
            "success_ratio": len(kept) / attempts if attempts else 0.0,
            "outcomes": outcomes,
            "wall_s": wall_before + time.perf_counter() - t0,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }

    obs_space = observation_space(env.state_cfg)  # the DT sees the vector state only
    t0 = time.perf_counter()
    bar = None
    if progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=episodes_wanted, unit="episode", desc=f"collect {scenario}", dynamic_ncols=True)
    try:
        while (len(kept) < episodes_wanted and attempts < max_attempts
               and (kept or give_up_after is None or attempts < give_up_after)):
            # This episode's action noise depends on its index only (exact resume).
            torch.manual_seed(COLLECT_EPISODE_OFFSET + attempts)
            if isinstance(getattr(agent, "generator", None), torch.Generator):
                agent.generator.manual_seed(COLLECT_EPISODE_OFFSET + attempts)
            episode, outcome = record_episode(env, fn, COLLECT_EPISODE_OFFSET + attempts)
            attempts += 1
            outcomes[outcome] = outcomes.get(outcome, 0) + 1
            if outcome == "success":
                kept.append(episode)
                if bar is not None:
                    bar.update(1)
            if bar is not None:
                bar.set_postfix(attempts=attempts, success=f"{len(kept) / attempts:.2f}")
            elif progress and attempts % 10 == 0:
                print(f"{label}: {attempts} episodes, {len(kept)}/{episodes_wanted} kept", flush=True)
            if partial is not None and attempts % save_every == 0:
                EpisodeDataset.from_episodes(kept, meta(), obs_space).save(partial)
    finally:
        env.close()
        if bar is not None:
            bar.close()
    dataset = EpisodeDataset.from_episodes(kept, meta(), obs_space=obs_space)
    if out is not None:
        dataset.save(out)
        if partial is not None and partial.exists():
            partial.unlink()
    return dataset
