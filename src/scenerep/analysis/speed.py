"""`scenerep analyze speed` (the paper's Fig. 10): the ego's speed profiles in successful
test episodes, over time and over distance travelled; per method the median and the
25-75 % band over episodes, and every episode's own curve faintly.

At a grid point (time t or distance d) the statistics are over the episodes that reached
it: an episode's speed is interpolated linearly between its rows (one per decision) and
it stops counting after its last row, so the band's tail rests on fewer episodes (the
`episodes` column of the CSV says how many)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from scenerep.analysis.evals import Trajectory, load_evaluations, methods, write_csv, write_markdown

TIME_STEP_S = 0.1
"""Grid of the time profiles (the simulation step)."""
DISTANCE_STEP_M = 0.5
"""Grid of the distance profiles."""


def profile(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray], step: float) -> dict[str, np.ndarray]:
    """Median, 25th and 75th percentile over curves (x_i, y_i) on a grid from 0 by `step`:
    each curve interpolated over its own x range, absent beyond it; grid points no curve
    reaches are left out. Returns x, episodes, median, q25, q75."""
    if not xs:
        empty = np.zeros(0)
        return {"x": empty, "episodes": empty.astype(int), "median": empty, "q25": empty, "q75": empty}
    end = max(float(x[-1]) for x in xs)
    grid = np.arange(0.0, end + 0.5 * step, step)
    values = np.full((len(xs), len(grid)), np.nan)
    for i, (x, y) in enumerate(zip(xs, ys)):
        inside = (grid >= x[0] - 1e-9) & (grid <= x[-1] + 1e-9)
        values[i, inside] = np.interp(grid[inside], x, y)
    count = np.isfinite(values).sum(0)
    keep = count > 0
    values, grid, count = values[:, keep], grid[keep], count[keep]
    q25, median, q75 = np.nanpercentile(values, [25, 50, 75], axis=0)
    return {"x": grid, "episodes": count, "median": median, "q25": q25, "q75": q75}


def _axes(trajs: Sequence[Trajectory]) -> dict[str, tuple[list[np.ndarray], float]]:
    """The two x axes of the profiles: time from the episode's start, distance travelled."""
    return {"time_s": ([t.t_s - t.t_s[0] for t in trajs], TIME_STEP_S),
            "distance_m": ([t.distance_m for t in trajs], DISTANCE_STEP_M)}


def plot_speed(paths: Sequence[Path], scenario: str, out: Path, split: str = "test",
               labels: Sequence[str] | None = None, outcome: str | None = "success") -> list[Path]:
    """Write speed.png, speed_profiles.csv (the bands), speed.csv and speed.md (per method) into `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grouped = methods(load_evaluations(paths, scenario, split, labels))
    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, 1, figsize=(8.0, 7.0))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    profile_rows: list[dict[str, object]] = []
    summary_rows: list[dict[str, object]] = []
    for m, (label, evals) in enumerate(grouped.items()):
        trajs = [t for e in evals for t in e.trajectories(outcome)]
        colour = colours[m % len(colours)]
        for ax, (axis, (xs, step)) in zip(axes, _axes(trajs).items()):
            ys = [t.speed for t in trajs]
            for x, y in zip(xs, ys):
                ax.plot(x, y, color=colour, alpha=0.15, linewidth=0.7)
            prof = profile(xs, ys, step)
            if len(prof["x"]):
                ax.fill_between(prof["x"], prof["q25"], prof["q75"], color=colour, alpha=0.25, linewidth=0)
                ax.plot(prof["x"], prof["median"], color=colour, linewidth=2.0,
                        label=f"{label} (median, 25-75 %; {len(trajs)} episodes)")
            for i in range(len(prof["x"])):
                profile_rows.append({"method": label, "axis": axis, "x": round(float(prof["x"][i]), 3),
                                     "episodes": int(prof["episodes"][i]), "median": float(prof["median"][i]),
                                     "q25": float(prof["q25"][i]), "q75": float(prof["q75"][i])})
        speeds = np.concatenate([t.speed for t in trajs]) if trajs else np.zeros(0)
        summary_rows.append({
            "method": label,
            "episodes": sum(len(e.episodes()) for e in evals),
            "profiles": len(trajs),
            "median_time_s": float(np.median([t.t_s[-1] - t.t_s[0] for t in trajs])) if trajs else math.nan,
            "median_distance_m": float(np.median([t.distance_m[-1] for t in trajs])) if trajs else math.nan,
            "mean_speed_mps": float(speeds.mean()) if len(speeds) else math.nan,
            "median_speed_mps": float(np.median(speeds)) if len(speeds) else math.nan,
            "max_speed_mps": float(speeds.max()) if len(speeds) else math.nan,
        })
    what = "successful" if outcome == "success" else (outcome or "all")
    axes[0].set_xlabel("time since the start (s)")
    axes[1].set_xlabel("distance travelled (m)")
    for ax in axes:
        ax.set_ylabel("ego speed (m/s)")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="lower right")
    axes[0].set_title(f"Speed profiles of the {what} {split} episodes, {scenario}", fontsize=10)
    fig.tight_layout()
    png = out / "speed.png"
    fig.savefig(png, dpi=130)
    plt.close(fig)
    write_csv(profile_rows, out / "speed_profiles.csv", ("method", "axis", "x", "episodes", "median", "q25", "q75"))
    write_csv(summary_rows, out / "speed.csv")
    write_markdown(summary_rows, out / "speed.md", f"Speed of the {what} episodes ({scenario}, {split} split)")
    return [png, out / "speed_profiles.csv", out / "speed.csv", out / "speed.md"]
