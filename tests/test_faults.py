"""Faults around a training run: SIGINT / SIGTERM mid-run (a checkpoint, one line, and a
resume that ends exactly as an uninterrupted run), the run-folder lock, and errors raised
in the simulator worker process."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from scenerep.agents.ppo import PPOConfig
from scenerep.agents.sac import SACConfig
from scenerep.cli import main
from scenerep.registry import make_trainer
from scenerep.training.checkpoint import load_checkpoint, save_checkpoint
from scenerep.training.config import TrainConfig
from scenerep.training.env_process import EnvProcess
from scenerep.training.run_folder import LOCK_NAME, RunLock

CLI = [sys.executable, "-c", "import sys; from scenerep.cli import main; sys.exit(main(sys.argv[1:]))"]
STEPS, WARMUP = 160, 40
TRAIN = ["train", "--agent", "mst", "--scenario", "overtake", "--steps", str(STEPS), "--warmup-steps", str(WARMUP),
         "--batch-size", "8", "--buffer-size", "600", "--width", "16", "--heads", "2", "--critic-hidden", "16",
         "--actor-hidden", "16", "--frame-skip", "3", "--log-every", "10", "--checkpoint-every", "1000", "--seed", "0"]
TIMING = {"steps_per_s", "wall_s"}


def _flat(state: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in state.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}/"))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _assert_same_run(a: Path, b: Path) -> None:
    """The two runs' final `last` states (networks, optimisers, generators) and progress.csv
    (all but the timing columns) are identical."""
    sa, sb = (_flat(load_checkpoint(r / "checkpoints" / "last" / "agent.pt").state) for r in (a, b))
    assert sa.keys() == sb.keys()
    for k in sa:
        if isinstance(sa[k], torch.Tensor):
            assert torch.equal(sa[k], sb[k]), k
        else:
            assert sa[k] == sb[k], k
    ra, rb = ((r / "progress.csv").read_text().splitlines() for r in (a, b))
    assert ra[0] == rb[0] and len(ra) == len(rb)
    keep = [i for i, name in enumerate(ra[0].split(",")) if name not in TIMING]
    for n, (x, y) in enumerate(zip(ra[1:], rb[1:])):
        x, y = x.split(","), y.split(",")
        assert [x[i] for i in keep] == [y[i] for i in keep], f"progress row {n + 1}"


def _wait_for_step(proc: subprocess.Popen, progress: Path, step: int, timeout: float = 120) -> None:
    """Until progress.csv has a row at or after `step` (the run is past its warm-up)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"the run ended before it was interrupted: {proc.communicate()[1]}"
        try:
            if int(progress.read_text().splitlines()[-1].split(",")[0]) >= step:
                return
        except (OSError, IndexError, ValueError):  # not there yet, or a row half written
            pass
        time.sleep(0.05)
    raise AssertionError(f"no progress row at step {step} after {timeout} s")


def _live_in_group(pgid: int) -> list[int]:
    """Processes of group `pgid` that still run (zombies left to a non-reaping init excluded)."""
    live = []
    for d in Path("/proc").iterdir():
        try:
            state, _, pgrp = (d / "stat").read_text().rsplit(")", 1)[1].split()[:3]
        except (OSError, ValueError, IndexError):
            continue
        if int(pgrp) == pgid and state != "Z":
            live.append(int(d.name))
    return live


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("faults") / "full"
    assert main([*TRAIN, "--out", str(run)]) == 0
    return run


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_run_writes_a_checkpoint_and_resumes_exactly(tmp_path, uninterrupted, sig):
    """`scenerep train` stopped by SIGINT (as Ctrl-C sends it: to the whole process group,
    simulator worker included) or SIGTERM (to the trainer) past its warm-up: exit 130 /
    143 with one line saying how to resume, a checkpoint at that step, no process left;
    resumed, it ends with the parameters and progress rows of an uninterrupted run."""
    run = tmp_path / "cut"
    proc = subprocess.Popen([*CLI, *TRAIN, "--out", str(run)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        _wait_for_step(proc, run / "progress.csv", WARMUP + 10)
        with pytest.raises(ValueError, match=rf"in use by another training process \(pid {proc.pid}\)"):
            RunLock(run)  # a second trainer on the folder is refused at once
        if sig == signal.SIGINT:
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 128 + sig, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    m = re.fullmatch(rf"interrupted at step (\d+) \({sig.name}\); checkpoint written: resume with scenerep train "
                     rf"--out {re.escape(str(run))} --resume", lines[0])
    assert m, lines[0]
    counters = load_checkpoint(run / "checkpoints" / "last" / "agent.pt").meta["counters"]
    assert counters["step"] == int(m[1]) and WARMUP < counters["step"] < STEPS
    if counters["partial_episode"] is not None:  # mid-episode (nearly always): the buffer holds its pending row
        replay = json.loads((run / "checkpoints" / "last" / "replay" / "replay.json").read_text())
        assert replay["pending"] and len(counters["partial_episode"]["actions"]) == replay["current_step"]
    deadline = time.monotonic() + 10
    while _live_in_group(proc.pid) and time.monotonic() < deadline:  # the worker and the forkserver end too
        time.sleep(0.1)
    assert not _live_in_group(proc.pid)
    assert main(["train", "--out", str(run), "--resume"]) == 0
    _assert_same_run(uninterrupted, run)


def test_ppo_stopped_mid_episode_and_mid_rollout_resumes_exactly(tmp_path):
    """A checkpoint in the middle of an episode and of a PPO rollout: the resumed run
    replays the episode's actions, continues the saved rollout and ends as an uninterrupted
    one; a replay that does not reach the saved observation is refused, unlocking the run."""
    torch.set_num_threads(1)

    def configs() -> tuple[TrainConfig, PPOConfig]:
        return (TrainConfig(agent="ppo", scenario="overtake", steps=100, seed=0, frame_skip=3, log_every=10,
                            checkpoint_every=1000, threads=1),
                PPOConfig(rollout_steps=32, epochs=2, cnn_channels=(4, 4, 4, 4), encoder_width=16, latent_dim=16))

    make_trainer(*configs(), tmp_path / "full", progress=False).train()
    first = make_trainer(*configs(), tmp_path / "cut", progress=False)
    c = first.train(stop_at_step=70)
    assert c.step == 70 and c.partial_episode is not None and c.partial_episode.actions  # mid-episode
    assert len(first.learner.rollout) == 70 - 64 and first.learner._pending is None  # mid-rollout
    with np.load(tmp_path / "cut" / "checkpoints" / "last" / "rollout.npz") as saved:
        assert int(saved["pos"]) == 70 - 64

    bad = tmp_path / "bad"  # the same checkpoint, but its episode ends elsewhere
    shutil.copytree(tmp_path / "cut", bad)
    path = bad / "checkpoints" / "last" / "agent.pt"
    ck = load_checkpoint(path)
    ck.meta["counters"]["partial_episode"]["obs_digest"] = "0" * 64
    save_checkpoint(path, ck.state, config=ck.config, meta=ck.meta)
    with pytest.raises(ValueError, match="reached another observation"):
        make_trainer(*configs(), bad, resume=True, progress=False).train()
    RunLock(bad).release()  # the failed run left the folder unlocked

    resumed = make_trainer(*configs(), tmp_path / "cut", resume=True, progress=False)
    assert resumed.counters.partial_episode == c.partial_episode
    assert resumed.train().step == 100
    _assert_same_run(tmp_path / "full", tmp_path / "cut")


def test_checkpoint_of_older_code_resumes(tmp_path):
    """A checkpoint without the partial-episode and loss fields (older code) still resumes;
    a refused start leaves the folder unlocked."""
    def config() -> TrainConfig:
        return TrainConfig(agent="mst", scenario="overtake", steps=60, seed=0, frame_skip=3, log_every=20,
                           checkpoint_every=1, threads=1, overlap=False)

    agent_cfg = {"warmup_steps": 20, "batch_size": 8, "buffer_size": 300, "width": 16, "critic_hidden": (16,),
                 "actor_hidden": (16,)}
    run = tmp_path / "run"
    make_trainer(config(), SACConfig(**agent_cfg), run, progress=False).train(stop_after_episodes=1)
    path = run / "checkpoints" / "last" / "agent.pt"
    ck = load_checkpoint(path)
    old = {k: v for k, v in ck.meta["counters"].items() if k not in ("partial_episode", "losses")}
    save_checkpoint(path, ck.state, config=ck.config, meta={**ck.meta, "counters": old})
    with pytest.raises(ValueError, match="already holds a run"):
        make_trainer(config(), SACConfig(**agent_cfg), run, progress=False)
    trainer = make_trainer(config(), SACConfig(**agent_cfg), run, resume=True, progress=False)
    assert trainer.counters.step == old["step"] and trainer.counters.partial_episode is None
    assert trainer.train().step == 60


def test_run_folder_lock_refuses_a_second_trainer_and_is_taken_over_from_a_killed_one(tmp_path):
    run = tmp_path / "run"
    hold = ("import sys, time; from scenerep.training.run_folder import RunLock; "
            "lock = RunLock(sys.argv[1]); print('locked', flush=True); time.sleep(120)")
    holder = subprocess.Popen([sys.executable, "-c", hold, str(run)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        message = rf"{re.escape(str(run))} is in use by another training process \(pid {holder.pid}\); wait for it"
        with pytest.raises(ValueError, match=message):
            RunLock(run)
        cfg = TrainConfig(agent="mst", scenario="overtake", steps=10, threads=1, overlap=False)
        with pytest.raises(ValueError, match=message):
            make_trainer(cfg, SACConfig(width=16), run, progress=False)
    finally:
        holder.kill()  # SIGKILL: it never unlocks; the OS drops its lock
        holder.wait()
        holder.stdout.close()
    with RunLock(run) as lock:
        assert lock.held and (run / LOCK_NAME).read_text() == f"{os.getpid()}\n"
    assert not lock.held
    RunLock(run).release()


def test_simulator_worker_errors_are_the_envs_errors():
    """A bad setting fails in the worker as it would in this process (ValueError, its
    message); a bug comes back with the worker's traceback; a dead worker is named."""
    with pytest.raises(ValueError, match=r"^unknown backend 'nope'; valid backends: highway, smarts$"):
        EnvProcess(scenario="overtake", backend="nope")
    with pytest.raises(ValueError, match=r"^frame_skip must be >= 1, got 0$"):
        EnvProcess(scenario="overtake", frame_skip=0)
    env = EnvProcess(scenario="overtake")
    try:
        with pytest.raises(RuntimeError, match=r"(?s)^simulator process failed: RuntimeError: step\(\) called after "
                                               r"the episode ended.*simulator process traceback:\nTraceback.*"
                                               r"scenario_env\.py"):
            env.step(np.zeros(2, np.float32))  # before reset: a bug, with where it happened
        os.kill(env._proc.pid, signal.SIGINT)  # Ctrl-C reaches the worker too: it leaves stopping to the trainer
        env.reset(seed=0)
        with pytest.raises(ValueError, match="could not convert string to float"):
            env.step(np.array(["not an action", "x"]))
        env._proc.kill()  # a crash: the worker dies without answering
        with pytest.raises(RuntimeError, match="simulator process was killed by signal SIGKILL without answering"):
            env.step(np.zeros(2, np.float32))
    finally:
        env.close()


def test_a_training_script_without_the_main_guard_is_told_about_it(tmp_path):
    """The simulator process imports the script that trains; without `if __name__ ==
    "__main__":` it starts training again and fails: the error says what to add."""
    script = tmp_path / "train_me.py"
    script.write_text("from scenerep.training.env_process import EnvProcess\n"
                      "EnvProcess(scenario='overtake').close()\n")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1
    assert "simulator process exited with code 1 without answering" in proc.stderr
    assert 'under `if __name__ == "__main__":`' in proc.stderr
    script.write_text("from scenerep.training.env_process import EnvProcess\n"
                      "if __name__ == '__main__':\n    EnvProcess(scenario='overtake').close()\n")
    ok = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr


def test_cli_reports_a_bad_simulator_setting_in_one_line(tmp_path):
    """`train --backend nope` / `--frame-skip 0` (the env is built in the worker) exit 2
    with an error naming the setting, and no traceback from either process."""
    cases = {"backend": ("--backend", "nope", r"nope"), "frame": ("--frame-skip", "0", r"frame.skip")}
    procs = {name: subprocess.Popen([*CLI, "train", "--agent", "mst", "--scenario", "overtake", "--steps", "10",
                                     opt, value, "--out", str(tmp_path / name)],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for name, (opt, value, _) in cases.items()}
    for name, proc in procs.items():
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, err
        assert "Traceback" not in err
        assert re.search(cases[name][2], err.strip().splitlines()[-1]), err
