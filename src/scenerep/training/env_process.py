"""The simulator in its own process, so that it steps while the learner updates.

A thread is not enough: both the simulator and the learner's many small torch calls hold
Python's GIL most of the time (measured: one core busy, 13-15 steps/s on left_turn). A
worker process runs `ScenarioEnv` and answers `reset`/`step` over a pipe; the trainer sends
an action, updates, then collects the step: the same order of operations every time, so
runs stay reproducible.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from typing import Any

from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.training.config import TrainConfig


def _worker(conn, env_kwargs: dict[str, Any]) -> None:
    env = ScenarioEnv(**env_kwargs)
    try:
        while True:
            cmd, args = conn.recv()
            try:
                if cmd == "reset":
                    result: Any = env.reset(seed=args[0])
                elif cmd == "step":
                    result = env.step(args[0])
                elif cmd == "describe":
                    result = (env.observation_space, env.action_space, env.config())
                elif cmd == "close":
                    env.close()
                    conn.send((True, None))
                    return
                else:
                    raise ValueError(f"unknown command {cmd!r}")
            except Exception as exc:  # report it to the trainer, which raises it there
                conn.send((False, f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
            else:
                conn.send((True, result))
    except (EOFError, ConnectionError):  # the trainer is gone (killed) mid-receive or -send: end quietly
        env.close()


class EnvProcess:
    """`ScenarioEnv(**env_kwargs)` in a worker process, with `step_async`/`step_wait`."""

    def __init__(self, **env_kwargs: Any) -> None:
        ctx = mp.get_context("forkserver")  # a clean child: no inherited torch threads or locks
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_worker, args=(child, env_kwargs), daemon=True)
        self._proc.start()
        child.close()
        self.observation_space, self.action_space, self._config = self._call("describe")

    def _recv(self) -> Any:
        ok, result = self._conn.recv()
        if not ok:
            raise RuntimeError(f"simulator process failed: {result}")
        return result

    def _call(self, cmd: str, *args: Any) -> Any:
        self._conn.send((cmd, args))
        return self._recv()

    def config(self) -> dict:
        return self._config

    def reset(self, *, seed: int):
        return self._call("reset", seed)

    def step_async(self, action) -> None:
        self._conn.send(("step", (action,)))

    def step_wait(self):
        return self._recv()

    def step(self, action):
        self.step_async(action)
        return self.step_wait()

    def close(self) -> None:
        if self._proc.is_alive():
            try:
                self._call("close")
            except (EOFError, OSError, RuntimeError):
                pass
            self._proc.join(timeout=10)
            if self._proc.is_alive():
                self._proc.kill()
        self._conn.close()


def make_train_env(cfg: TrainConfig) -> ScenarioEnv | EnvProcess:
    """The train-split env of a run: in a worker process with `cfg.overlap`, else in this one."""
    env_kwargs = dict(scenario=cfg.scenario, split="train", backend=cfg.backend, frame_skip=cfg.frame_skip,
                      state=cfg.state, backend_kwargs=cfg.backend_kwargs, raster=cfg.raster or None)
    return EnvProcess(**env_kwargs) if cfg.overlap else ScenarioEnv(**env_kwargs)
