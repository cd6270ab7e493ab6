"""Process hygiene for SMARTS: its HOME (logs, engine.ini) and its SUMO child processes.

- SMARTS writes under `~/.smarts` (duarouter and SUMO logs, an `engine.ini` lookup).
  `smarts_home(folder)` points HOME at a folder the backend owns while SMARTS runs, so the
  user's home is never touched.
- SMARTS starts `sumo --remote-port=...` as a child process at every reset. `DeathPactSumoProcess`
  starts it the same way but with the kernel told to kill it when this Python process
  dies (Linux `PR_SET_PDEATHSIG`), so even a SIGKILL of the trainer leaves no sumo behind;
  and its `terminate` waits for the process, so no zombie is left either.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import threading

_HOME_LOCK = threading.RLock()


@contextlib.contextmanager
def smarts_home(folder: str):
    """Run the block with HOME set to `folder` (SMARTS resolves `~/.smarts` from HOME)."""
    with _HOME_LOCK:
        old = os.environ.get("HOME")
        os.makedirs(folder, exist_ok=True)
        os.environ["HOME"] = folder
        try:
            yield folder
        finally:
            if old is None:
                os.environ.pop("HOME", None)
            else:
                os.environ["HOME"] = old


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1


def make_process_factory(started: list):
    """A SMARTS `LocalSumoProcess` subclass whose sumo dies with this process; every
    `Popen` it starts is appended to `started` (so its owner can kill exactly its own)."""
    from smarts.core.utils import networking
    from smarts.core.utils.sumo_utils import SUMO_PATH, LocalSumoProcess

    class DeathPactSumoProcess(LocalSumoProcess):
        def generate(self, base_params, sumo_binary="sumo"):
            if self._sumo_port is None:
                self._sumo_port = networking.find_free_port()
            cmd = [os.path.join(SUMO_PATH, "bin", sumo_binary), f"--remote-port={self._sumo_port}", *base_params]
            self._sumo_proc = subprocess.Popen(
                cmd,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                close_fds=True,
                preexec_fn=_die_with_parent,
            )
            started.append(self._sumo_proc)

        def terminate(self, kill):
            proc = self._sumo_proc
            super().terminate(kill)
            if kill and proc is not None:
                try:
                    proc.wait(timeout=5)
                except subprocess.TimeoutExpired:  # pragma: no cover
                    pass

    return DeathPactSumoProcess


def process_stat(pid: int) -> tuple[str, str, int] | None:
    """(command name, state letter, parent pid) of a process from /proc, None if gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()
    return stat[stat.index("(") + 1: stat.rindex(")")], fields[0], int(fields[1])


def live_sumos() -> dict[int, int]:
    """Live (not zombie) sumo processes: pid -> parent pid, read from /proc (no psutil)."""
    out = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            st = process_stat(int(entry))
            if st is not None and st[0].startswith("sumo") and st[1] != "Z":
                out[int(entry)] = st[2]
    return out


def sumo_children(pid: int | None = None) -> list[int]:
    """Pids of live (not zombie) sumo processes that are children of `pid` (default: this
    process)."""
    pid = os.getpid() if pid is None else pid
    return [child for child, parent in live_sumos().items() if parent == pid]


def kill_procs(procs: list) -> None:
    """SIGKILL and reap the `Popen` objects in `procs` that are still running; empty the list."""
    for proc in procs:
        if proc.poll() is None:
            with contextlib.suppress(OSError):
                proc.kill()
            with contextlib.suppress(Exception):
                proc.wait(timeout=5)
    procs.clear()


def kill_pids(pids: list[int]) -> None:
    """SIGKILL the given pids (our own sumo children) and reap them."""
    for p in pids:
        with contextlib.suppress(OSError):
            os.kill(p, signal.SIGKILL)
    for p in pids:
        with contextlib.suppress(OSError, ChildProcessError):
            os.waitpid(p, 0)


#: Debian/Ubuntu packages that provide the shared libraries the headless sumo binary links.
SYSTEM_PACKAGES = "libgl1 libglx0 libx11-6 libxext6 libxrender1 libxcb1 libexpat1"


def missing_system_libraries() -> list[str]:
    """Shared libraries the wheel's sumo binary needs but cannot find (`ldd`), [] if none.

    Raises ImportError when the eclipse-sumo wheel itself is not installed."""
    import shutil
    import subprocess

    import sumo  # the eclipse-sumo wheel

    binary = os.path.join(sumo.SUMO_HOME, "bin", "sumo")
    if shutil.which("ldd") is None:
        return []
    out = subprocess.run(["ldd", binary], capture_output=True, text=True, check=False).stdout
    return [line.split()[0] for line in out.splitlines() if "not found" in line]


def main() -> int:
    """`python -m scenerep.backends.smarts.runtime`: print what sumo lacks (used by `make install`)."""
    try:
        missing = missing_system_libraries()
    except ImportError:
        print("SMARTS extra not installed: pip install -c constraints-smarts.txt -e '.[smarts]'")
        return 1
    if missing:
        print(f"warning: the SMARTS backend's sumo binary lacks {', '.join(missing)}; "
              f"install them with: sudo apt-get install -y {SYSTEM_PACKAGES}")
        return 1
    print("SMARTS backend: sumo and its system libraries are present")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
