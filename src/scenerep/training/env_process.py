"""The simulator in its own process, so that it steps while the learner updates.

A thread is not enough: both the simulator and the learner's many small torch calls hold
Python's GIL most of the time (measured: one core busy, 13-15 steps/s on left_turn). A
worker process runs `ScenarioEnv` and answers `reset`/`step` over a pipe; the trainer sends
an action, updates, then collects the step: the same order of operations every time, so
runs stay reproducible.

Errors reach the trainer as they would without the worker: a `ValueError` in the worker
(a bad setting, also while building the env) is raised again as a `ValueError` with its
message, anything else as a `RuntimeError` carrying the worker's traceback, and a worker
that dies without answering as a `RuntimeError` naming its exit code (and, for one that
exits while starting, the `__main__` guard a training script needs). The worker ignores
SIGINT: a Ctrl-C in a terminal reaches the whole process group, and the trainer, not the
worker, decides when to stop (it finishes the step in flight and closes the worker).
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import traceback
from typing import TYPE_CHECKING, Any

from scenerep.envs.scenario_env import ScenarioEnv

if TYPE_CHECKING:  # not imported at run time: the worker then starts without torch (2 s less)
    from scenerep.training.config import TrainConfig


def _error(exc: BaseException) -> dict[str, Any]:
    """What the trainer needs to raise `exc` again: its type, message and traceback."""
    return {"type": type(exc).__name__, "message": str(exc), "value_error": isinstance(exc, ValueError),
            "traceback": traceback.format_exc()}


def _worker(conn, env_kwargs: dict[str, Any]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    env: ScenarioEnv | None = None
    try:
        try:
            env = ScenarioEnv(**env_kwargs)
        except Exception as exc:  # a bad setting: answer the first command with it, then end
            conn.recv()
            conn.send((False, _error(exc)))
            return
        while True:
            cmd, args = conn.recv()
            try:
                if cmd == "reset":
                    result: Any = env.reset(seed=args[0])
                elif cmd == "step":
                    result = env.step(args[0])
                elif cmd == "scene_map":
                    result = env.scene_map()
                elif cmd == "describe":
                    result = (env.observation_space, env.action_space, env.config())
                elif cmd == "close":
                    env.close()
                    conn.send((True, None))
                    return
                else:
                    raise ValueError(f"unknown command {cmd!r}")
            except Exception as exc:  # report it to the trainer, which raises it there
                conn.send((False, _error(exc)))
            else:
                conn.send((True, result))
    except (EOFError, ConnectionError):  # the trainer is gone (killed) mid-receive or -send: end quietly
        if env is not None:
            env.close()


class EnvProcess:
    """`ScenarioEnv(**env_kwargs)` in a worker process, with `step_async`/`step_wait`."""

    def __init__(self, **env_kwargs: Any) -> None:
        ctx = mp.get_context("forkserver")  # a clean child: no inherited torch threads or locks
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_worker, args=(child, env_kwargs), daemon=True)
        self._proc.start()
        child.close()
        self._starting = True
        try:
            self.observation_space, self.action_space, self._config = self._call("describe")
        except BaseException:
            self.close()
            raise
        self._starting = False

    def _gone(self) -> RuntimeError:
        """The error for a worker that stopped answering (it crashed or was killed)."""
        self._proc.join(timeout=5)
        code = self._proc.exitcode
        if code is None:
            how = "closed its pipe"
        elif code < 0:
            how = f"was killed by signal {signal.Signals(-code).name}"
        else:
            how = f"exited with code {code}"
        hint = ""
        if self._starting and code == 1:  # the usual cause: the child imported a script without the guard
            hint = ("; if a Python script started it, start training under `if __name__ == \"__main__\":` "
                    "(the simulator process imports the script and, without the guard, starts training again)")
        return RuntimeError(f"the simulator process {how} without answering; train with --no-overlap "
                            f"to run the simulator in the training process and see the error there{hint}")

    def _send(self, msg: tuple) -> None:
        try:
            self._conn.send(msg)
        except (EOFError, OSError):
            raise self._gone() from None

    def _recv(self) -> Any:
        try:
            ok, result = self._conn.recv()
        except (EOFError, OSError):
            raise self._gone() from None
        if not ok:
            if result["value_error"]:  # a bad setting: the same one-line error as without the worker
                raise ValueError(result["message"])
            raise RuntimeError(f"simulator process failed: {result['type']}: {result['message']}\n"
                               f"simulator process traceback:\n{result['traceback']}")
        return result

    def _call(self, cmd: str, *args: Any) -> Any:
        self._send((cmd, args))
        return self._recv()

    def config(self) -> dict:
        return self._config

    def scene_map(self):
        """`ScenarioEnv.scene_map` of the worker's env: its lane graph and mission."""
        return self._call("scene_map")

    def reset(self, *, seed: int):
        return self._call("reset", seed)

    def step_async(self, action) -> None:
        self._send(("step", (action,)))

    def step_wait(self):
        return self._recv()

    def step(self, action):
        self.step_async(action)
        return self.step_wait()

    def close(self) -> None:
        if self._proc.is_alive():
            try:
                self._call("close")
            except (EOFError, OSError, RuntimeError, ValueError):
                pass
            self._proc.join(timeout=10)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(timeout=10)
        self._conn.close()


def make_train_env(cfg: TrainConfig) -> ScenarioEnv | EnvProcess:
    """The train-split env of a run: in a worker process with `cfg.overlap`, else in this one."""
    env_kwargs = dict(scenario=cfg.scenario, split="train", backend=cfg.backend, frame_skip=cfg.frame_skip,
                      state=cfg.state, backend_kwargs=cfg.backend_kwargs, raster=cfg.raster or None)
    return EnvProcess(**env_kwargs) if cfg.overlap else ScenarioEnv(**env_kwargs)
