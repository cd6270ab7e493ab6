"""File-system helpers every layer shares: atomic writes and the source commit.

Lowest layer of the package (it imports nothing of scenerep), so the data stores, the
checkpoints and the run folders all write files the same crash-safe way.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from pathlib import Path
from typing import IO, Callable


def atomic_write(path: Path, write: Callable[[IO[bytes]], None]) -> None:
    """Write via a temp file in the same directory, fsync, then os.replace: a crash never
    leaves a half-written file under the real name."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def recorded_path(path: str | Path) -> str:
    """How a run or dataset records a path it names: relative to the working directory when
    the path lies under it (a repository's `results/...`, readable on another machine from
    the same place), absolute otherwise. Reading it back with `Path(...)` resolves against
    the working directory, as the CLI's own arguments do."""
    full = Path(path).resolve()
    try:
        return str(full.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(full)


def git_commit() -> str | None:
    """The commit of the scenerep source tree, if it is a git checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None
