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
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch

import scenerep
from scenerep.agents.registry import IMAGE_AGENTS, build_agent, config_class
from scenerep.agents.sac import NonFiniteLossError
from scenerep.envs.scenario_env import ScenarioEnv, env_observation_space
from scenerep.evaluation import git_commit
from scenerep.scene.spaces import StateConfig
from scenerep.training.checkpoint import load_checkpoint, save_checkpoint
from scenerep.scene.raster import RasterConfig
from scenerep.training.env_process import EnvProcess
from scenerep.training.learners import make_learner

EPISODES_PER_SEED = 1_000_000
WINDOW = 20  # episodes over which training success rates are measured (the paper's)
RATE_FIELDS = ("step", "episodes", "success_rate", "collision_rate", "stagnation_rate", "off_route_rate")


@dataclass
class TrainConfig:
    """One training run (the learner's own settings: `AgentConfig`, `PPOConfig`, `DTConfig`)."""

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

    def __init__(self, cfg: TrainConfig, agent_cfg: Any, out: Path,
                 resume: bool = False, progress: bool = True) -> None:
        self.cfg, self.agent_cfg, self.out = cfg, agent_cfg, Path(out)
        self.progress = progress
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        self.device = resolve_device(cfg.device)
        if cfg.agent in IMAGE_AGENTS and not cfg.raster:
            cfg.raster = asdict(RasterConfig())
        env_kwargs = dict(scenario=cfg.scenario, split="train", backend=cfg.backend, frame_skip=cfg.frame_skip,
                          state=cfg.state, backend_kwargs=cfg.backend_kwargs, raster=cfg.raster or None)
        self.env: ScenarioEnv | EnvProcess = EnvProcess(**env_kwargs) if cfg.overlap else ScenarioEnv(**env_kwargs)
        self.learner = make_learner(cfg.agent, self.env.observation_space, agent_cfg, self.device, cfg.seed)
        self.agent = self.learner.agent
        self.progress_fields = (*RATE_FIELDS, *self.learner.loss_keys, "steps_per_s", "wall_s")
        self.counters = Counters()
        self.ckpt_dir = self.out / "checkpoints"
        check_run_folder(self.out, resume)
        if resume:
            self._load_last()
        self.out.mkdir(parents=True, exist_ok=True)
        self._write_config()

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

    def _write_config(self) -> None:
        (self.out / "config.json").write_text(json.dumps(self.full_config(), indent=2) + "\n")

    # ---------------------------------------------------------------- running
    def train(self, stop_after_episodes: int | None = None) -> Counters:
        """Train until `cfg.steps` agent steps (or, for tests, until a checkpoint after
        `stop_after_episodes` episodes, as if the run were killed right after it)."""
        from torch.utils.tensorboard import SummaryWriter

        cfg, c = self.cfg, self.counters
        writer = SummaryWriter(str(self.out / "tensorboard"), purge_step=c.step or None)
        progress_path = self.out / "progress.csv"
        new_file = not progress_path.exists() or c.step == 0
        if new_file:
            with open(progress_path, "w", newline="") as f:
                csv.writer(f).writerow(self.progress_fields)
        else:
            self._trim_progress(progress_path)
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
                        self._log(progress_path, writer, losses, sps)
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
                writer.add_scalar("episode/return", ep_return, c.step)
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
            writer.close()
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
        recent = self.counters.outcomes[-WINDOW:]
        n = max(len(recent), 1)
        return {
            "success_rate": sum(o == "success" for o in recent) / n,
            "collision_rate": sum(o == "collision" for o in recent) / n,
            "stagnation_rate": sum(o == "timeout" for o in recent) / n,
            "off_route_rate": sum(o == "off_route" for o in recent) / n,
        }

    def _log(self, path: Path, writer, losses: dict[str, float], sps: float) -> None:
        c = self.counters
        rates = self._rates()
        row = {"step": c.step, "episodes": c.episodes, **rates,
               **{k: losses.get(k, math.nan) for k in self.learner.loss_keys}, "steps_per_s": sps, "wall_s": c.wall_s}
        if "alpha" in row and math.isnan(row["alpha"]):
            row["alpha"] = self.agent.alpha
        with open(path, "a", newline="") as f:
            csv.writer(f).writerow([row.get(k, math.nan) for k in self.progress_fields])
        for k, v in row.items():
            if k not in ("step",) and not (isinstance(v, float) and math.isnan(v)):
                writer.add_scalar(f"train/{k}", v, c.step)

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

    def _trim_progress(self, path: Path) -> None:
        """On resume: drop the rows logged after the checkpoint (the resumed run logs those
        steps again), and keep the file's columns (a run begun by older code may lack new
        ones). Rewritten atomically."""
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
        if not rows:
            return
        self.progress_fields = tuple(rows[0])
        step_col = rows[0].index("step")
        kept = [r for r in rows[1:] if r and int(r[step_col]) <= self.counters.step]
        if len(kept) == len(rows) - 1:
            return
        tmp = path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            csv.writer(f).writerows([rows[0], *kept])
        os.replace(tmp, path)

    def _load_last(self) -> None:
        d = last_checkpoint_dir(self.ckpt_dir)
        ck = load_checkpoint(d / "agent.pt", map_location=self.device, restore_rng=True)
        self.learner.load_state_dict(ck.state)
        self.learner.load_data(d)
        self.counters = Counters(**ck.meta["counters"])


def write_checkpoint_dir(ckpt_dir: Path, name: str, state: dict, config: dict, meta: dict,
                         save_data: Callable[[Path], None] | None = None) -> None:
    """Write checkpoint folder `ckpt_dir/name` completely (agent.pt, then `save_data`'s
    files), then swap it in: a reader never sees a half-written one, and a kill between
    the two renames leaves `name.old`, which loading falls back to."""
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    final, new, old = ckpt_dir / name, ckpt_dir / f"{name}.new", ckpt_dir / f"{name}.old"
    shutil.rmtree(new, ignore_errors=True)
    new.mkdir()
    save_checkpoint(new / "agent.pt", state, config=config, meta=meta)
    if save_data is not None:
        save_data(new)
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
    os.replace(new, final)
    shutil.rmtree(old, ignore_errors=True)


def check_run_folder(out: Path, resume: bool) -> None:
    """A fresh run needs a folder without a run in it; `--resume` needs one with a checkpoint."""
    ckpt_dir = Path(out) / "checkpoints"
    has_last = (ckpt_dir / "last").exists() or (ckpt_dir / "last.old").exists()
    if resume and not has_last:
        raise ValueError(f"--resume: no checkpoint in {ckpt_dir}; start without --resume")
    if not resume and has_last:
        raise ValueError(f"{out} already holds a run; pass --resume to continue it, or choose another --out")


def last_checkpoint_dir(ckpt_dir: Path) -> Path:
    """`last`, or `last.old` if a run was killed between the two renames."""
    d = ckpt_dir / "last"
    return d if d.exists() else ckpt_dir / "last.old"


def run_env_kwargs(config: dict) -> dict[str, Any]:
    """The env settings a run was trained with (frame skip, state sizes, raster frames and
    backend settings such as `flow_scale`), so it is evaluated on the traffic it learned on."""
    env = config["env"]
    return {"frame_skip": env["frame_skip"], "state": env["state"], "raster": env.get("raster"),
            "backend_kwargs": dict(env.get("backend_kwargs") or {})}


def load_agent(run: Path, which: str = "best", device: str = "auto") -> tuple[Any, dict]:
    """The agent of a run folder's `best` (or `last`) checkpoint, and the run's config."""
    run = Path(run)
    cfg_path = run / "config.json"
    if not cfg_path.exists():
        raise ValueError(f"{run} is not a training run (no config.json)")
    config = json.loads(cfg_path.read_text())
    d = run / "checkpoints" / which
    if not (d / "agent.pt").exists():
        if which == "best" and (run / "checkpoints" / "last" / "agent.pt").exists():
            d = run / "checkpoints" / "last"  # no 20-episode window with a success yet
        else:
            raise ValueError(f"{run}: no '{which}' checkpoint (expected {d / 'agent.pt'})")
    dev = resolve_device(device)
    ck = load_checkpoint(d / "agent.pt", map_location=dev)
    name = config["train"]["agent"]
    agent_cfg = config_class(name).from_dict(config["agent"])
    env = config["env"]
    raster = env.get("raster")
    obs_space = env_observation_space(StateConfig(**env["state"]), RasterConfig(**raster) if raster else None)
    agent = build_agent(name, obs_space, agent_cfg, dev, seed=config["train"]["seed"])
    agent.load_state_dict(ck.state["agent"])
    config["checkpoint"] = {"which": d.name, **{k: ck.meta["counters"][k] for k in ("step", "episodes", "best_success")
                                                if k in ck.meta["counters"]}}
    return agent, config
