"""The training loop of Algorithm 1, shared by every learned agent: act, store, update, log,
checkpoint, resume.

Episode i of a run uses the train-split episode `seed * EPISODES_PER_SEED + i`, so a run is
reproducible from its seed and episode counter alone and no simulator state is saved.
Checkpoints are written at episode boundaries; `resume=True` continues from the last one
(models, optimisers, alpha, replay buffer, RNG states and counters), and with one torch
thread on CPU ends with exactly the parameters of an uninterrupted run.

With `overlap` (default) the simulator runs in a worker process and steps while the
learner updates, so the two cores work at once (`env_process.py`). The update at step t
then samples the buffer as it was before transition t is added; the order of every
operation is fixed, so runs stay deterministic.

The trainer is given a built learner and env (`scenerep.registry.make_trainer` builds
them from names); the run folder is written by `training.run_folder`.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

import scenerep
from scenerep.agents.common import NonFiniteLossError
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.files import git_commit
from scenerep.scene.outcome import outcome_rates
from scenerep.training.checkpoint import load_checkpoint
from scenerep.training.config import TrainConfig
from scenerep.training.env_process import EnvProcess
from scenerep.training.learners import Learner
from scenerep.training.run_folder import (
    ProgressLog,
    check_run_folder,
    last_checkpoint_dir,
    write_checkpoint_dir,
    write_config,
)

EPISODES_PER_SEED = 1_000_000
WINDOW = 20  # episodes over which training success rates are measured (the paper's)
RATE_FIELDS = ("step", "episodes", "success_rate", "collision_rate", "stagnation_rate", "off_route_rate")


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


class Trainer:
    """Runs one `TrainConfig` with the agent's config (Algorithm 1 for the SAC family,
    rollouts and PPO epochs for `ppo`) into a run folder."""

    def __init__(self, cfg: TrainConfig, learner: Learner, env: ScenarioEnv | EnvProcess, out: Path,
                 device: torch.device, resume: bool = False, progress: bool = True) -> None:
        """`learner` and `env` are built for `cfg` (`scenerep.registry.make_trainer` builds
        them by name); the trainer closes the env when training ends."""
        self.cfg, self.out = cfg, Path(out)
        self.progress = progress
        self.device = device
        self.env = env
        self.learner = learner
        self.agent = self.learner.agent
        self.agent_cfg = self.agent.config
        self.progress_fields = (*RATE_FIELDS, *self.learner.loss_keys, "steps_per_s", "wall_s")
        self.counters = Counters()
        self.ckpt_dir = self.out / "checkpoints"
        check_run_folder(self.out, resume)
        if resume:
            self._load_last()
        write_config(self.out, self.full_config())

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
    def train(self, stop_after_episodes: int | None = None) -> Counters:
        """Train until `cfg.steps` agent steps (or, for tests, until a checkpoint after
        `stop_after_episodes` episodes, as if the run were killed right after it)."""
        cfg, c = self.cfg, self.counters
        log = ProgressLog(self.out, self.progress_fields, resume_step=c.step)
        bar = None
        if self.progress and sys.stderr.isatty():
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, initial=c.step, unit="step", dynamic_ncols=True,
                       mininterval=1.0, desc=f"{cfg.agent} {cfg.scenario}")
        losses: dict[str, float] = {}
        t_last, step_last = time.perf_counter(), c.step
        t_start = time.perf_counter() - c.wall_s
        try:
            while c.step < cfg.steps:
                obs, info = self.env.reset(seed=cfg.seed * EPISODES_PER_SEED + c.episodes)
                ep_return, outcome, ep_start = 0.0, None, c.step
                while c.step < cfg.steps:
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
                    stored = self._guard(c.step, self.learner.store, obs, action, r, next_obs, term, trunc)
                    if stored:
                        losses = stored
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
                            print(f"step {c.step}/{cfg.steps} episodes {c.episodes} "
                                  + " ".join(f"{k} {v}" for k, v in status.items()), flush=True)
                    if term or trunc:
                        outcome = info["outcome"]
                        break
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
                if c.episodes % cfg.checkpoint_every == 0 or c.episodes == stop_after_episodes:
                    c.wall_s = time.perf_counter() - t_start
                    self._save_last()
                    if c.episodes == stop_after_episodes:
                        return c
            c.wall_s = time.perf_counter() - t_start
            self._save_last()
        finally:
            self.close()
            if bar is not None:
                bar.close()
            log.close()
        return c

    def close(self) -> None:
        """Stop the simulator (its worker process, with `overlap`)."""
        self.env.close()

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
        """`best` = highest success rate over the last 20 training episodes (the paper
        selects its test policy so); ties go to the later policy, which trained longer.
        Only windows of episodes that the policy drove count: warm-up episodes act at
        random, and a random driver's luck (80% over a window on SMARTS' left turn) would
        otherwise crown an untrained network. (policy_episodes <= len(outcomes), so this
        also waits for the first full window.)"""
        c = self.counters
        if c.policy_episodes < WINDOW:
            return
        rate = self._rates()["success_rate"]
        if rate >= c.best_success and rate > 0:
            c.best_success, c.best_step = rate, c.step
            self._write_dir("best", with_replay=False)

    def _save_last(self) -> None:
        self._write_dir("last", with_replay=True)

    def _write_dir(self, name: str, with_replay: bool) -> None:
        meta = {"counters": asdict(self.counters), "kind": name}
        write_checkpoint_dir(self.ckpt_dir, name, self.learner.state_dict(), self.full_config(), meta,
                             self.learner.save_data if with_replay else None)

    def _load_last(self) -> None:
        d = last_checkpoint_dir(self.ckpt_dir)
        ck = load_checkpoint(d / "agent.pt", map_location=self.device, restore_rng=True)
        self.learner.load_state_dict(ck.state)
        self.learner.load_data(d)
        self.counters = Counters(**ck.meta["counters"])
