"""Training curves from run folders' `progress.csv` (the paper's Fig. 8 style)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

RATES = ("success_rate", "collision_rate", "stagnation_rate")


def read_progress(run: Path) -> dict[str, list[float]]:
    """Columns of `run/progress.csv` as float lists (empty cells -> nan)."""
    path = Path(run) / "progress.csv"
    if not path.exists():
        raise ValueError(f"{run} has no progress.csv (not a training run?)")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path} has no rows yet")
    return {k: [float(r[k]) if r[k] not in ("", None) else float("nan") for r in rows] for k in rows[0]}


def plot_progress(runs: list[Path], out: Path, metrics: tuple[str, ...] = RATES, smooth: int = 5) -> Path:
    """One panel per metric, one line per run (labelled agent/scenario/seed), moving
    average over `smooth` log rows; writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.2), squeeze=False)
    for run in runs:
        data = read_progress(run)
        cfg_path = Path(run) / "config.json"
        label = Path(run).name
        if cfg_path.exists():
            t = json.loads(cfg_path.read_text())["train"]
            label = f"{t['agent']} {t['scenario']} s{t['seed']}"
        steps = np.asarray(data["step"])
        for ax, metric in zip(axes[0], metrics):
            if metric not in data:
                raise ValueError(f"{run}: progress.csv has no column {metric!r}; columns: {', '.join(data)}")
            y = np.asarray(data[metric])
            k = max(1, min(smooth, len(y)))
            y_s = np.convolve(y, np.ones(k) / k, mode="valid")
            ax.plot(steps[k - 1:], y_s, label=label)
            ax.set_title(metric.replace("_", " ") + " (last 20 episodes)")
            ax.set_xlabel("agent steps")
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
