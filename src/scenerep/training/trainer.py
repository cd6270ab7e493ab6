"""The training loop of Algorithm 1, shared by every learned agent: act, store, update, log,
checkpoint, resume.

Episode i of a run uses the train-split episode `seed * EPISODES_PER_SEED + i`, so a run is
reproducible from its seed and episode counter alone and no simulator state is saved.
Checkpoints are written at episode boundaries; `resume=True` continues from the last one
(models, optimisers, alpha, replay buffer, RNG states and counters), and with one torch
thread on CPU ends with exactly the parameters of an uninterrupted run.

SIGINT or SIGTERM stops a run cleanly: the agent step under way is finished, `last` is
written and `train` raises `TrainingInterrupted`. Mid-episode, the checkpoint holds the
episode's actions so far (`PartialEpisode`); resuming resets the env to that episode and
replays them without the learner (the simulator is deterministic given the episode seed
and the actions), so the run continues at the same observation, exactly as if never
stopped. A run folder is locked (`run_folder.RunLock`) while a trainer works in it.

With `overlap` (default) the simulator runs in a worker process and steps while the
learner updates, so the two cores work at once (`env_process.py`). The update at step t
then samples the buffer as it was before transition t is added; the order of every
operation is fixed, so runs stay deterministic.

The trainer is given a built learner and env (`scenerep.registry.make_trainer` builds
them from names); the run folder is written by `training.run_folder`.
"""

from __future__ import annotations

import hashlib
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

import scenerep
from scenerep.agents.common import NonFiniteLossError
from scenerep.agents.rule_based import RuleBasedDriver, map_driver
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.files import git_commit
from scenerep.scene.outcome import Outcome, outcome_rates
from scenerep.training.checkpoint import load_checkpoint
from scenerep.training.config import TrainConfig
from scenerep.training.env_process import EnvProcess
from scenerep.training.learners import Learner
from scenerep.training.run_folder import (
    ProgressLog,
    RunLock,
    check_run_folder,
    last_checkpoint_dir,
    resumed_config,
    write_checkpoint_dir,
    write_config,
    write_policy_file,
)

EPISODES_PER_SEED = 1_000_000
WINDOW = 20  # episodes over which training success rates are measured (the paper's)
RATE_FIELDS = ("step", "episodes", "success_rate", "collision_rate", "stagnation_rate", "off_route_rate")


@dataclass
class PartialEpisode:
    """The episode under way when a run was interrupted, to be replayed on resume."""

    seed: int
    """Its `env.reset` seed (episode index `episodes` of the run)."""
    start_step: int
    """The agent step it began at."""
    ep_return: float
    """Its return so far."""
    actions: list[list[float]]
    """The actions taken in it so far (float32 values, exact in JSON)."""
    obs_digest: str
    """SHA-256 of the observation after the last of them: the replay must reach it."""


def obs_digest(obs: dict[str, np.ndarray]) -> str:
    """A fingerprint of an observation (keys, dtypes, shapes and bytes)."""
    h = hashlib.sha256()
    for k in sorted(obs):
        v = np.ascontiguousarray(obs[k])
        h.update(f"{k}:{v.dtype.str}:{v.shape};".encode())
        h.update(v.tobytes())
    return h.hexdigest()


class TrainingInterrupted(Exception):
    """SIGINT or SIGTERM stopped `Trainer.train`; the `last` checkpoint holds the run up
    to `step`. `exit_code` is the shell's for that signal (130, 143)."""

    def __init__(self, step: int, signum: int, out: Path) -> None:
        self.step, self.signum, self.out = step, signum, out
        super().__init__(f"interrupted at step {step} ({signal.Signals(signum).name}); checkpoint written: "
                         f"resume with scenerep train --out {out} --resume")

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


@dataclass
class Counters:
    """Everything besides networks and buffer that a resumed run must continue from."""

    step: int = 0
    episodes: int = 0
    best_success: float = -1.0
    best_step: int = -1
    wall_s: float = 0.0
    outcomes: list[str] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)
    policy_episodes: int = 0
    """Finished episodes begun at or after the learner's `policy_start_step` (a run saved
    before this field existed resumes at 0: its `best` then waits for 20 more episodes)."""
    partial_episode: PartialEpisode | None = None
    """Set in a checkpoint written mid-episode (an interrupted run), else None."""
    losses: dict[str, float] = field(default_factory=dict)
    """The latest update's losses: logged until the next update (PPO's come once per
    rollout), so a resumed run logs the same rows (older checkpoints: empty)."""


def new_best_success(outcomes: Sequence[str], policy_episodes: int, best_success: float) -> float | None:
    """The success rate over the last 20 training episodes if it makes a new `best` (the
    paper selects its test policy so), else None. Ties go to the later policy, which
    trained longer. Only windows of episodes that the policy drove count: warm-up episodes
    act at random, and a random driver's luck (80% over a window on SMARTS' left turn)
    would otherwise crown an untrained network. (policy_episodes <= len(outcomes), so this
    also waits for the first full window.) Shared by every trainer (`scenerep.sb3` too)."""
    if policy_episodes < WINDOW:
        return None
    rate = outcome_rates(outcomes[-WINDOW:])["success_rate"]
    return rate if rate >= best_success and rate > 0 else None


class Trainer:
    """Runs one `TrainConfig` with the agent's config (Algorithm 1 for the SAC family,
    rollouts and PPO epochs for `ppo`) into a run folder."""

    def __init__(self, cfg: TrainConfig, learner: Learner, env: ScenarioEnv | EnvProcess, out: Path,
                 device: torch.device, resume: bool = False, progress: bool = True, *,
                 lock: RunLock | None = None, label: str | None = None) -> None:
        """`learner` and `env` are built for `cfg` (`scenerep.registry.make_trainer` builds
        them by name, after taking the folder's `lock`); the trainer closes the env and
        unlocks the run folder when training ends. Raises ValueError if another process
        trains in `out`. `label` starts each plain progress line (a sweep's trial id)."""
        self.cfg, self.out = cfg, Path(out)
        self.progress = progress
        self.label = label
        self.device = device
        self.env = env
        self.learner = learner
        self.agent = self.learner.agent
        self.agent_cfg = self.agent.config
        self.progress_fields = (*RATE_FIELDS, *self.learner.loss_keys, "steps_per_s", "wall_s")
        self.counters = Counters()
        self.ckpt_dir = self.out / "checkpoints"
        self._signal: int | None = None
        self._scene_map: tuple | None = None  # the env's lane graph and mission, once a warm-up driver needs them
        if lock is None and not self.out.exists():
            check_run_folder(self.out, resume)  # --resume of no folder: fail before creating it
        self._lock = lock if lock is not None else RunLock(self.out)
        try:
            check_run_folder(self.out, resume)
            config = self.full_config()
            if resume:
                self._load_last()
                config = resumed_config(self.out, config, self.counters.step)
            write_config(self.out, config)
        except BaseException:
            self._lock.release()
            raise

    # ----------------------------------------------------------------- set-up
    def full_config(self) -> dict[str, Any]:
        return {
            "train": asdict(self.cfg),
            "agent": self.agent_cfg.to_dict(),
            "env": self.env.config(),
            "device": str(self.device),
            "scenerep_version": scenerep.__version__,
            "git_commit": git_commit(),
            "torch_version": torch.__version__,
        }

    # ---------------------------------------------------------------- running
    def train(self, stop_after_episodes: int | None = None, stop_at_step: int | None = None) -> Counters:
        """Train until `cfg.steps` agent steps; on SIGINT or SIGTERM, write `last` after the
        step under way and raise `TrainingInterrupted`. For tests: return after the
        checkpoint after `stop_after_episodes` episodes (as if the run were killed right
        after it), or after one written at step `stop_at_step` as on a signal."""
        cfg, c = self.cfg, self.counters
        if c.partial_episode is not None and c.step >= cfg.steps:
            c.partial_episode = None  # resumed with fewer steps: abandoned, as an uninterrupted run would
            c.episodes += 1
        log = ProgressLog(self.out, self.progress_fields, resume_step=c.step)
        bar = None
        if self.progress and sys.stderr.isatty():
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, initial=c.step, unit="step", dynamic_ncols=True,
                       mininterval=1.0, desc=f"{cfg.agent} {cfg.scenario}")
        losses: dict[str, float] = dict(c.losses)
        t_last, step_last = time.perf_counter(), c.step
        t_start = time.perf_counter() - c.wall_s
        self._signal = None
        previous_handlers = self._catch_signals()
        try:
            while c.step < cfg.steps:
                seed = cfg.seed * EPISODES_PER_SEED + c.episodes
                obs, info = self.env.reset(seed=seed)
                ep_return, outcome, ep_start, actions = 0.0, None, c.step, []
                partial, c.partial_episode = c.partial_episode, None
                driver = self._warmup_driver(c.episodes, partial.start_step if partial is not None else c.step)
                if partial is not None:  # resumed mid-episode
                    obs, info, ep_return, ep_start, actions = self._replay(partial, seed, obs, info, driver)
                while c.step < cfg.steps:
                    if driver is not None and c.step < self.learner.policy_start_step:
                        action = driver.act(obs, info)
                    else:
                        action = self.learner.act(obs, c.step)
                    update_now = self.learner.update_due(c.step)
                    if isinstance(self.env, EnvProcess) and update_now:
                        self.env.step_async(action)  # the simulator steps while the learner updates
                        losses = self._update(c.step)
                        next_obs, r, term, trunc, info = self.env.step_wait()
                    else:
                        next_obs, r, term, trunc, info = self.env.step(action)
                        if update_now:
                            losses = self._update(c.step)
                    if cfg.timeout == "terminal" and info.get("outcome") == Outcome.TIMEOUT.value:
                        term, trunc = True, False  # the authors' time limit: an end worth 0
                    stored = self._guard(c.step, self.learner.store, obs, action, r, next_obs, term, trunc)
                    if stored:
                        losses = stored
                    actions.append(action)
                    obs = next_obs
                    ep_return += r
                    c.step += 1
                    if bar is not None:
                        bar.update(1)
                    if c.step % cfg.log_every == 0:
                        now = time.perf_counter()
                        sps = (c.step - step_last) / max(now - t_last, 1e-9)
                        t_last, step_last = now, c.step
                        c.wall_s = now - t_start
                        self._log(log, losses, sps)
                        status = dict(sps=f"{sps:.1f}", succ=f"{self._rates()['success_rate']:.2f}")
                        if "alpha" in self.learner.loss_keys:
                            status["alpha"] = f"{losses.get('alpha', self.agent.alpha):.3f}"
                        if bar is not None:
                            bar.set_postfix(status)
                        elif self.progress:  # not a terminal: one plain line per log row
                            print(f"{f'[{self.label}] ' if self.label else ''}step {c.step}/{cfg.steps} "
                                  f"episodes {c.episodes} "
                                  + " ".join(f"{k} {v}" for k, v in status.items()), flush=True)
                    if term or trunc:
                        outcome = info["outcome"]
                        break
                    if self._stop_requested(stop_at_step) and c.step < cfg.steps:
                        c.partial_episode = PartialEpisode(seed, ep_start, ep_return, [a.tolist() for a in actions],
                                                           obs_digest(obs))
                        self._save_last(losses, t_start)
                        return self._stopped()
                if outcome is None:  # step budget reached mid-episode: abandon it
                    c.episodes += 1  # (its index is used up, so a longer resumed run starts afresh)
                    break
                c.outcomes.append(outcome)
                c.returns.append(ep_return)
                c.episodes += 1
                if ep_start >= self.learner.policy_start_step:
                    c.policy_episodes += 1
                log.scalar("episode/return", ep_return, c.step)
                self._maybe_save_best()
                saved = c.episodes % cfg.checkpoint_every == 0 or c.episodes == stop_after_episodes
                if saved:
                    self._save_last(losses, t_start)
                    if c.episodes == stop_after_episodes:
                        return c
                if self._stop_requested(stop_at_step) and c.step < cfg.steps:  # stopped at an episode end
                    if not saved:
                        self._save_last(losses, t_start)
                    return self._stopped()
            self._save_last(losses, t_start)
        finally:
            try:
                self.close()
                if bar is not None:
                    bar.close()
                log.close()
            finally:
                self._restore_signals(previous_handlers)
        return c

    def close(self) -> None:
        """Stop the simulator (its worker process, with `overlap`) and unlock the run folder."""
        try:
            self.env.close()
        finally:
            self._lock.release()

    # ------------------------------------------------------------ interrupts
    def _catch_signals(self) -> dict[int, Any]:
        """While `train` runs, SIGINT and SIGTERM only ask it to stop (`_stop_requested`);
        returns the handlers they had. (Only the main thread may set handlers.)"""
        if threading.current_thread() is not threading.main_thread():
            return {}
        return {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}

    def _on_signal(self, signum: int, frame: Any) -> None:
        if self._signal is None:
            self._signal = signum

    @staticmethod
    def _restore_signals(previous: dict[int, Any]) -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)

    def _stop_requested(self, stop_at_step: int | None) -> bool:
        return self._signal is not None or self.counters.step == stop_at_step

    def _stopped(self) -> Counters:
        """After the checkpoint of a stop: raise for a signal, return for `stop_at_step`."""
        if self._signal is not None:
            raise TrainingInterrupted(self.counters.step, self._signal, self.out)
        return self.counters

    def _warmup_driver(self, episode: int, start_step: int) -> RuleBasedDriver | None:
        """The rule-based driver of episode `episode`'s warm-up steps (`Learner.warmup_driver`),
        if it begins (at agent step `start_step`) before the learned policy takes over."""
        name = self.learner.warmup_driver(episode) if start_step < self.learner.policy_start_step else None
        if name is None:
            return None
        if self._scene_map is None:
            self._scene_map = self.env.scene_map()
        return map_driver(name, *self._scene_map)

    def _replay(self, partial: PartialEpisode, seed: int, obs: dict[str, np.ndarray], info: dict,
                driver: RuleBasedDriver | None) -> tuple[dict[str, np.ndarray], dict, float, int, list[np.ndarray]]:
        """Step the freshly reset env through an interrupted episode's actions, without the
        learner (a warm-up `driver` sees each state again, so it resumes in the state it was
        in); returns the observation and info reached, the return, the start step and the actions."""
        where = f"the unfinished episode of the checkpoint in {self.ckpt_dir}"
        if partial.seed != seed:
            raise ValueError(f"{where} has seed {partial.seed}, but episode {self.counters.episodes} "
                             f"of this run has seed {seed}: the checkpoint's counters are inconsistent")
        actions = [np.asarray(a, dtype=np.float32) for a in partial.actions]
        for i, action in enumerate(actions):
            if driver is not None and partial.start_step + i < self.learner.policy_start_step:
                driver.act(obs, info)
            obs, _, term, trunc, info = self.env.step(action)
            if term or trunc:  # it was under way after all of them
                raise ValueError(f"replaying {where} ended it after {i + 1} of {len(actions)} steps: the "
                                 f"simulator is not the one that wrote the checkpoint (another version or setting)")
        if obs_digest(obs) != partial.obs_digest:
            raise ValueError(f"replaying {where} reached another observation than the interrupted run: the "
                             f"simulator is not the one that wrote the checkpoint (another version or setting)")
        return obs, info, partial.ep_return, partial.start_step, actions

    def _update(self, step: int) -> dict[str, float]:
        return self._guard(step, self.learner.update, step)

    def _guard(self, step: int, fn, *args):
        try:
            return fn(*args)
        except NonFiniteLossError as exc:
            raise RuntimeError(
                f"training diverged at agent step {step}: {exc} (run: {self.out}); "
                f"resume from the last checkpoint with a lower --lr"
            ) from exc

    # ---------------------------------------------------------------- logging
    def _rates(self) -> dict[str, float]:
        return outcome_rates(self.counters.outcomes[-WINDOW:])

    def _log(self, log: ProgressLog, losses: dict[str, float], sps: float) -> None:
        c = self.counters
        row = {"step": c.step, "episodes": c.episodes, **self._rates(),
               **{k: losses.get(k, math.nan) for k in self.learner.loss_keys}, "steps_per_s": sps, "wall_s": c.wall_s}
        if "alpha" in row and math.isnan(row["alpha"]):
            row["alpha"] = self.agent.alpha
        log.log(c.step, row)

    # ------------------------------------------------------------ checkpoints
    def _maybe_save_best(self) -> None:
        c = self.counters
        rate = new_best_success(c.outcomes, c.policy_episodes, c.best_success)
        if rate is not None:
            c.best_success, c.best_step = rate, c.step
            self._write_dir("best", with_replay=False)

    def _save_last(self, losses: dict[str, float], t_start: float) -> None:
        """`last`, with the latest losses and the wall time so far in the counters."""
        self.counters.losses = {k: float(v) for k, v in losses.items()}
        self.counters.wall_s = time.perf_counter() - t_start
        self._write_dir("last", with_replay=True)

    def _write_dir(self, name: str, with_replay: bool) -> None:
        meta = {"counters": asdict(self.counters), "kind": name}
        config = self.full_config()
        write_checkpoint_dir(self.ckpt_dir, name, self.learner.state_dict(), config, meta,
                             self.learner.save_data if with_replay else None)
        write_policy_file(self.out, name, self.agent.policy_state_dict(), config, meta["counters"])

    def _load_last(self) -> None:
        d = last_checkpoint_dir(self.ckpt_dir)
        ck = load_checkpoint(d / "agent.pt", map_location=self.device, restore_rng=True)
        self.learner.load_state_dict(ck.state)
        self.learner.load_data(d)
        fields = dict(ck.meta["counters"])
        partial = fields.pop("partial_episode", None)  # absent in checkpoints of older code
        self.counters = Counters(**fields, partial_episode=PartialEpisode(**partial) if partial else None)
