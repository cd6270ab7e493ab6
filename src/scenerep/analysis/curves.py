"""Training curves from run folders' `progress.csv` (the paper's Fig. 8 style)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import TYPE_CHECKING

from scenerep.runs import run_settings

if TYPE_CHECKING:
    import numpy as np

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


def differing_settings(settings: list[dict[str, object]]) -> list[str]:
    """Settings (sorted) whose value differs between runs, agent, scenario and seed aside;
    empty dicts (no config) are skipped, and a setting an older config lacks is not counted."""
    with_config = [s for s in settings if s]
    keys = sorted({k for s in with_config for k in s})
    return [k for k in keys if k not in ("agent", "scenario", "seed")
            and all(k in s for s in with_config)
            and len({repr(s[k]) for s in with_config}) > 1]


def run_labels(runs: list[Path]) -> list[str]:
    """One legend label per run: agent, scenario and seed, plus every setting whose value
    differs between the plotted runs (so two mst runs differing in `init_alpha` are told
    apart; a setting missing from an older run's config is not counted). A run without
    config.json is labelled by its folder name. The SLT's settings (`slt_*`) are not shown
    for an agent without an SLT: its config carries them, but they do nothing there."""
    from scenerep.registry import has_slt  # lazy: the registry imports the whole stack

    settings = [run_settings(r) for r in runs]
    differing = differing_settings(settings)
    labels = []
    for run, s in zip(runs, settings):
        if not s:
            labels.append(Path(run).name)
            continue
        slt = has_slt(str(s["agent"]))
        extra = " ".join(f"{k}={s[k]}" for k in differing if k in s and (slt or not k.startswith("slt_")))
        labels.append(" ".join(x for x in (f"{s['agent']} {s['scenario']} s{s['seed']}", extra) if x))
    return labels


def _labels_for(runs: list[Path], labels: list[str] | None) -> list[str]:
    """`labels` checked against `runs` (one each), or the automatic `run_labels`."""
    if labels is None:
        return run_labels(runs)
    if len(labels) != len(runs):
        raise ValueError(f"{len(labels)} labels for {len(runs)} runs: give one --label per run")
    return labels


def plot_progress(runs: list[Path], out: Path, metrics: tuple[str, ...] = RATES, smooth: int = 5,
                  labels: list[str] | None = None) -> Path:
    """One panel per metric, one line per run, moving average over `smooth` log rows;
    writes a PNG. Rates share a [0, 1] axis, alpha gets a log axis; a run without a
    metric's column is left out of that panel. `labels` (one per run) replaces the
    automatic labels of `run_labels`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels = _labels_for(runs, labels)
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.2), squeeze=False)
    data_by_run = [read_progress(run) for run in runs]
    for metric in metrics:  # a panel needs one run with the column (PPO has no alpha)
        if not any(metric in data for data in data_by_run):
            raise ValueError(f"{runs[0]}: progress.csv has no column {metric!r}; "
                             f"columns: {', '.join(data_by_run[0])}")
    for data, label in zip(data_by_run, labels):
        steps = np.asarray(data["step"])
        for ax, metric in zip(axes[0], metrics):
            if metric not in data:
                continue
            y = np.asarray(data[metric])
            k = max(1, min(smooth, len(y)))
            y_s = np.convolve(y, np.ones(k) / k, mode="valid")
            ax.plot(steps[k - 1:], y_s, label=label)
            ax.set_xlabel("agent steps")
            ax.grid(alpha=0.3)
            if metric.endswith("_rate"):
                ax.set_title(metric.replace("_", " ") + " (last 20 episodes)")
                ax.set_ylim(-0.02, 1.02)
            else:
                ax.set_title(metric.replace("_", " "))
                if metric == "alpha":
                    ax.set_yscale("log")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def window_table(runs: list[Path], window: int = 10_000, labels: list[str] | None = None) -> str:
    """A markdown table of training progress per window of `window` agent steps: for each
    run, mean success / collision / stagnation rate (%, over the window's log rows) and the
    temperature alpha and policy entropy at the window's last row. This is how runs that
    differ in one setting are compared at equal steps."""
    import math

    if window <= 0:
        raise ValueError(f"window must be a positive number of steps, got {window}")
    labels = _labels_for(runs, labels)
    data = [read_progress(r) for r in runs]
    last_step = max(d["step"][-1] for d in data)
    lines = ["| steps | " + " | ".join(labels) + " |", "|---" * (len(runs) + 1) + "|"]
    lo = 0
    while lo < last_step:
        cells = []
        for d in data:
            rows = [i for i, s in enumerate(d["step"]) if lo < s <= lo + window]
            if not rows:
                cells.append("-")
                continue
            rates = [100 * sum(d[k][i] for i in rows) / len(rows) for k in RATES]
            alpha, entropy = (d[k][rows[-1]] if k in d else math.nan for k in ("alpha", "entropy"))
            cells.append("{:.0f} / {:.0f} / {:.0f}, alpha {:.2g}, H {:.2f}".format(*rates, alpha, entropy))
        lines.append(f"| {lo // 1000}-{(lo + window) // 1000}k | " + " | ".join(cells) + " |")
        lo += window
    return "\n".join(lines)


def curve_on_grid(data: dict[str, list[float]], metric: str, grid) -> np.ndarray:
    """`metric` of one run's progress columns, linearly interpolated at the `grid` steps;
    nan outside the steps the run logged (no extrapolation) and where it logged no value."""
    import numpy as np

    steps, y = np.asarray(data["step"], float), np.asarray(data[metric], float)
    ok = ~np.isnan(y)
    grid = np.asarray(grid, float)
    if not ok.any():
        return np.full(grid.shape, np.nan)
    steps, y = steps[ok], y[ok]
    out = np.interp(grid, steps, y)
    out[(grid < steps[0]) | (grid > steps[-1])] = np.nan
    return out


def mean_curve(curves: list, min_runs: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, standard error (sample std / sqrt n; nan for one run) and run count at each
    grid point of same-grid curves. A point counts only where all runs (or `min_runs` of
    them) have a value, so the mean is not over fewer seeds at a stopped run's tail."""
    import numpy as np

    stack = np.vstack(curves)
    valid = ~np.isnan(stack)
    n = valid.sum(axis=0)
    enough = n >= (len(curves) if min_runs is None else min_runs)
    mean = np.where(enough, np.where(valid, stack, 0.0).sum(axis=0) / np.maximum(n, 1), np.nan)
    var = (np.where(valid, stack - mean, 0.0) ** 2).sum(axis=0) / np.maximum(n - 1, 1)
    se = np.where(enough & (n > 1), np.sqrt(var / np.maximum(n, 1)), np.nan)
    return mean, se, n


def plot_mean_curves(grid, curves: dict[str, tuple], out: Path, title: str,
                     ylabel: str = "training success rate (last 20 episodes)") -> Path:
    """One line per method (label -> (mean, se, n) on `grid`, from `mean_curve`), with a
    ±1 standard-error band where there are two runs or more; writes a PNG (Fig. 8 style)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(7.5, 4.2 + 0.22 * len(curves)))
    for label, (mean, se, _) in curves.items():
        (line,) = ax.plot(grid, mean, label=label, lw=1.4)
        band = ~np.isnan(se)
        if band.any():
            ax.fill_between(grid, np.where(band, mean - se, np.nan), np.where(band, mean + se, np.nan),
                            color=line.get_color(), alpha=0.2, lw=0)
    ax.set_xlabel("agent steps")
    ax.set_ylabel(ylabel)
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=1, frameon=False)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out
