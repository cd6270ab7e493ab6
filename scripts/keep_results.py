"""Copy the small files of a sweep's finished trials into results/ (what gets committed):

    python scripts/keep_results.py runs/table2 results/table2

For each trial with DONE: run/config.json, run/progress.csv, run/policy.pt (the compact
policy: no optimiser, no replay), every eval_*/eval.json and eval_*/episodes.csv, and DONE.
Checkpoints, replay buffers, TensorBoard events and per-step trajectories stay behind
(re-evaluate from policy.pt to get trajectories back). Unfinished trials are listed, not copied.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

KEEP_RUN = ("config.json", "progress.csv", "policy.pt")
KEEP_EVAL = ("eval.json", "episodes.csv")


def keep(sweep: Path, dest: Path) -> tuple[list[str], list[str]]:
    """Copy the finished trials; returns (copied, unfinished) trial names."""
    copied, unfinished = [], []
    for trial in sorted((sweep / "trials").iterdir()) if (sweep / "trials").is_dir() else []:
        if not (trial / "DONE").exists():
            unfinished.append(trial.name)
            continue
        out = dest / "trials" / trial.name
        for name in KEEP_RUN:
            if (trial / "run" / name).exists():
                (out / "run").mkdir(parents=True, exist_ok=True)
                shutil.copy2(trial / "run" / name, out / "run" / name)
        for ev in sorted(trial.glob("eval_*")):
            for name in KEEP_EVAL:
                if (ev / name).exists():
                    (out / ev.name).mkdir(parents=True, exist_ok=True)
                    shutil.copy2(ev / name, out / ev.name / name)
        shutil.copy2(trial / "DONE", out / "DONE")
        copied.append(trial.name)
    return copied, unfinished


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    copied, unfinished = keep(Path(argv[0]), Path(argv[1]))
    print(f"copied {len(copied)} finished trial(s): {', '.join(copied) or '-'}")
    if unfinished:
        print(f"not finished (left out): {', '.join(unfinished)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
