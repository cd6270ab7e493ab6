"""Writing a run folder, the same for online and offline training:

    config.json         the run's full settings (written at every start and resume)
    train.lock          held (flock) by the process training in the folder; holds its pid
    progress.csv        one row every `log_every` steps (trimmed to the checkpoint on resume)
    tensorboard/        the same scalars as TensorBoard events
    checkpoints/last/   agent.pt (+ the replay buffer or rollout), swapped in atomically
    checkpoints/best/   agent.pt of the best training window (online runs)
    policy.pt           the compact policy file: the best and the last policies (networks
                        needed to act and the critics, no optimiser or replay) with the
                        config; what a finished run keeps and commits

Reading one back (a run's agent and env settings) is `scenerep.runs`.
"""

from __future__ import annotations

import csv
import fcntl
import json
import math
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Self

from scenerep.files import atomic_write, git_commit
from scenerep.training.checkpoint import load_checkpoint, save_checkpoint


def check_run_folder(out: Path, resume: bool) -> None:
    """A fresh run needs a folder without a run in it; `--resume` needs one with a checkpoint."""
    ckpt_dir = Path(out) / "checkpoints"
    has_last = has_last_checkpoint(ckpt_dir)
    if resume and not has_last:
        raise ValueError(f"--resume: no checkpoint in {ckpt_dir}; start without --resume")
    if not resume and has_last:
        raise ValueError(f"{out} already holds a run; pass --resume to continue it, or choose another --out")


LOCK_NAME = "train.lock"


class RunLock:
    """An exclusive `flock` on `out/train.lock` while a process trains in `out`, so that a
    second `train` or `--resume` on the same folder fails at once instead of two writers
    interleaving checkpoints and progress rows. The OS drops the lock when its holder
    dies, so a lock left by a killed run is simply taken over. The file is never removed
    (removing it would let two processes lock two different files of the same name)."""

    def __init__(self, out: Path) -> None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        self.path = out / LOCK_NAME
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise ValueError(f"{out} is in use by another training process (pid {holder}); "
                             f"wait for it to finish or stop it") from None
        except BaseException:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd: int | None = fd

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Unlock (closing the file drops the flock); safe to call more than once."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:
        if hasattr(self, "_fd"):  # not when __init__ failed
            self.release()


def write_config(out: Path, config: Mapping[str, Any]) -> None:
    """config.json of the run folder (created if needed), written atomically."""
    out.mkdir(parents=True, exist_ok=True)
    text = (json.dumps(config, indent=2) + "\n").encode()
    atomic_write(out / "config.json", lambda f: f.write(text))


def resumed_config(out: Path, config: dict[str, Any], step: int) -> dict[str, Any]:
    """`config` for a run resumed at agent step `step`: the commit that started it stays
    `git_commit`, and `resumes` lists each resume's step and commit, so the code that trained
    every stretch of the run is on record."""
    try:
        old = json.loads((out / "config.json").read_text())
    except (OSError, ValueError):
        old = {}
    old = old if isinstance(old, dict) else {}
    resumes = old.get("resumes") if isinstance(old.get("resumes"), list) else []
    if "git_commit" in old:
        config = {**config, "git_commit": old["git_commit"]}
    return {**config, "resumes": [*resumes, {"step": step, "git_commit": git_commit()}]}


def has_last_checkpoint(ckpt_dir: Path) -> bool:
    """Whether a run's checkpoints folder holds a last checkpoint to resume from (`last`, or
    `last.old` left by a kill between the two renames)."""
    return (ckpt_dir / "last").exists() or (ckpt_dir / "last.old").exists()


def last_checkpoint_dir(ckpt_dir: Path) -> Path:
    """`last`, or `last.old` if a run was killed between the two renames."""
    d = ckpt_dir / "last"
    return d if d.exists() else ckpt_dir / "last.old"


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


POLICY_FILE = "policy.pt"


def write_policy_file(out: Path, which: str, policy_state: dict, config: dict, counters: Mapping[str, Any]) -> None:
    """Put the `which` (best / last) policy into `out/policy.pt`, keeping the other one it
    holds; written atomically (weights_only-loadable, no RNG, no optimiser)."""
    path = Path(out) / POLICY_FILE
    policies: dict[str, Any] = {}
    trained: dict[str, Any] = {}
    if path.exists():
        old = load_checkpoint(path)
        policies, trained = dict(old.state["policies"]), dict(old.meta.get("checkpoints", {}))
    policies[which] = policy_state
    trained[which] = {k: counters[k] for k in ("step", "episodes", "best_success") if k in counters}
    save_checkpoint(path, {"policies": policies}, config=config, meta={"kind": "policy", "checkpoints": trained},
                    include_rng=False)


#: The checkpoints a run folder keeps: the best training window's and the end's.
CHECKPOINTS = ("best", "last")


def kept_weights(run: Path) -> list[str]:
    """The weights a run folder kept: policy.pt (the sweep engine's), its checkpoints."""
    run = Path(run)
    found = [POLICY_FILE] if (run / POLICY_FILE).is_file() else []
    ck = run / "checkpoints"
    if (ck / "best" / "agent.pt").is_file():
        found.append("best checkpoint")
    if (ck / "last" / "agent.pt").is_file() or (ck / "last.old" / "agent.pt").is_file():
        found.append("last checkpoint")
    return found


def preference(which: str) -> tuple[str, ...]:
    """The policies that answer a request for `which`, in order: a run without a best
    window yet gives its last one."""
    return (which, "last") if which == "best" else (which,)


def read_policy_file(run: Path, which: str, map_location: Any = "cpu") -> tuple[str, dict, dict[str, Any]]:
    """(the policy used, its state, its counters) from `run/policy.pt`, by `preference`."""
    path = Path(run) / POLICY_FILE
    ck = load_checkpoint(path, map_location=map_location)
    policies = ck.state["policies"]
    options = [w for w in preference(which) if w in policies]
    if not options:
        raise ValueError(f"{path} holds no '{which}' policy (it has: {', '.join(sorted(policies))})")
    return options[0], policies[options[0]], ck.meta.get("checkpoints", {}).get(options[0], {})


def checkpoint_record(which: str, counters: Mapping[str, Any]) -> dict[str, Any]:
    """What a run's config says of the checkpoint an agent was loaded from (eval.json keeps it)."""
    return {"which": which, **{k: counters[k] for k in ("step", "episodes", "best_success") if k in counters}}


def rows_rate(rows: Sequence[Mapping[str, str]]) -> float | None:
    """Steps/s from the first of these progress.csv rows to the last: their steps over their
    `wall_s` (a run's running wall, carried on over resumes). Not the mean or median of the
    rows' own `steps_per_s`: PPO's rows alternate between fast rollouts and slow updates.
    None without two rows with a wall between them."""
    if len(rows) < 2 or not rows[0].get("wall_s") or not rows[-1].get("wall_s"):
        return None
    seconds = float(rows[-1]["wall_s"]) - float(rows[0]["wall_s"])
    return (int(rows[-1]["step"]) - int(rows[0]["step"])) / seconds if seconds > 0 else None


class ProgressLog:
    """progress.csv and the TensorBoard events of a run folder, written row by row.

    A fresh run (`resume_step` 0) starts the file with `fields`; a resumed one drops the
    rows logged after its checkpoint at `resume_step` (the resumed run logs those steps
    again) and keeps the file's own columns (a run begun by older code may lack new ones).
    """

    def __init__(self, out: Path, fields: Sequence[str], resume_step: int = 0) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(out / "tensorboard"), purge_step=resume_step or None)
        self.path = out / "progress.csv"
        self.fields = tuple(fields)
        if resume_step == 0 or not self.path.exists():
            with open(self.path, "w", newline="") as f:
                csv.writer(f).writerow(self.fields)
        else:
            self._trim(resume_step)

    def log(self, step: int, row: Mapping[str, Any]) -> None:
        """Append one row (missing columns as NaN) and its finite scalars as `train/<name>`."""
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([row.get(k, math.nan) for k in self.fields])
        for k, v in row.items():
            if k != "step" and not (isinstance(v, float) and math.isnan(v)):
                self.writer.add_scalar(f"train/{k}", v, step)

    def scalar(self, tag: str, value: float, step: int) -> None:
        """A TensorBoard scalar outside progress.csv (e.g. each episode's return)."""
        self.writer.add_scalar(tag, value, step)

    def close(self) -> None:
        self.writer.close()

    def _trim(self, step: int) -> None:
        """Keep the header and the rows at or before `step`; rewritten atomically."""
        with open(self.path, newline="") as f:
            rows = list(csv.reader(f))
        if not rows:
            return
        self.fields = tuple(rows[0])
        step_col = rows[0].index("step")
        kept = [r for r in rows[1:] if r and int(r[step_col]) <= step]
        if len(kept) == len(rows) - 1:
            return
        tmp = self.path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            csv.writer(f).writerows([rows[0], *kept])
        os.replace(tmp, self.path)
