"""`scenerep analyze trajectories` (the paper's Fig. 9): the successful test trajectories of
each method over the road map, one panel per method, coloured by speed.

Read from the per-step CSVs `evaluate` writes (RUN/eval_*/trajectories/), so nothing is
re-simulated; the map is the scene renderer's static road layer of the evaluation's backend."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from scenerep.analysis.evals import Evaluation, load_evaluations, methods, road_of, write_csv, write_markdown
from scenerep.scene.lane_graph import LaneGraph
from scenerep.scene.render import RenderConfig, SceneRenderer


def map_bounds(graph: LaneGraph, margin_m: float = 6.0) -> tuple[float, float, float, float]:
    """(left, right, bottom, top) of a lane graph's centre lines, `margin_m` around."""
    pts = np.concatenate([lane.centerline_P2 for lane in graph.lanes.values()])
    lo, hi = pts.min(0) - margin_m, pts.max(0) + margin_m
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def trajectory_rows(grouped: dict[str, list[Evaluation]], outcome: str | None) -> list[dict[str, object]]:
    """One table row per method: episodes, those drawn, and their mean duration (first to
    last logged decision), path length and speed."""
    rows = []
    for label, evals in grouped.items():
        episodes = sum(len(e.episodes()) for e in evals)
        trajs = [t for e in evals for t in e.trajectories(outcome)]
        times = [t.t_s[-1] - t.t_s[0] for t in trajs]
        lengths = [t.distance_m[-1] for t in trajs]
        speeds = np.concatenate([t.speed for t in trajs]) if trajs else np.zeros(0)
        rows.append({
            "method": label,
            "evaluations": len(evals),
            "episodes": episodes,
            "drawn": len(trajs),
            "outcome": outcome or "all",
            "mean_duration_s": float(np.mean(times)) if trajs else math.nan,
            "mean_length_m": float(np.mean(lengths)) if trajs else math.nan,
            "mean_speed_mps": float(np.mean(speeds)) if len(speeds) else math.nan,
        })
    return rows


def plot_trajectories(paths: Sequence[Path], scenario: str, out: Path, split: str = "test",
                      labels: Sequence[str] | None = None, outcome: str | None = "success") -> list[Path]:
    """Write trajectories.png, trajectories.csv and trajectories.md into `out`; return their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    grouped = methods(load_evaluations(paths, scenario, split, labels))
    out.mkdir(parents=True, exist_ok=True)
    roads: dict[str, SceneRenderer] = {}
    data: dict[str, tuple[SceneRenderer, list]] = {}
    for label, evals in grouped.items():
        key = evals[0].summary.get("backend", "highway")
        if key not in roads:
            graph, mission = road_of(evals[0].summary, split)
            roads[key] = SceneRenderer(graph, mission, RenderConfig(max_size=1400, max_px_per_m=8.0))
        data[label] = (roads[key], [t for e in evals for t in e.trajectories(outcome)])
    vmax = max([float(t.speed.max()) for _, ts in data.values() for t in ts] + [1.0])
    left, right, bottom, top = map_bounds(next(iter(roads.values())).graph)
    wide = (right - left) / (top - bottom) > 1.6
    n = len(data)
    panel_w = 6.0 if not wide else 10.0
    panel_h = panel_w * (top - bottom) / (right - left)
    rows, cols = (n, 1) if wide else (1, n)
    fig, axes = plt.subplots(rows, cols, figsize=(panel_w * cols, panel_h * rows + 1.6), squeeze=False,
                             layout="constrained")
    norm = matplotlib.colors.Normalize(0.0, vmax)
    cmap = matplotlib.colormaps["viridis"]
    for ax, (label, (renderer, trajs)) in zip(axes.ravel(), data.items()):
        ax.imshow(renderer.static[: renderer.map_height], extent=renderer.extent(), interpolation="bilinear")
        for t in trajs:
            if len(t.xy) < 2:
                continue
            seg = np.stack([t.xy[:-1], t.xy[1:]], 1)
            lc = LineCollection(seg, cmap=cmap, norm=norm, linewidths=1.4, alpha=0.85)
            lc.set_array(0.5 * (t.speed[:-1] + t.speed[1:]))
            ax.add_collection(lc)
        total = sum(len(e.episodes()) for e in grouped[label])
        what = "successful" if outcome == "success" else (outcome or "all")
        ax.set_title(f"{label}: {len(trajs)} {what} of {total} test episodes", fontsize=10)
        ax.set_xlim(left, right)
        ax.set_ylim(bottom, top)
        ax.set_aspect("equal")
        ax.set_axis_off()
    fig.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes.ravel().tolist(),
                 orientation="horizontal", fraction=0.05, aspect=40, label="speed (m/s)")
    fig.suptitle(f"Trajectories on {scenario} ({split})", fontsize=11)
    png = out / "trajectories.png"
    fig.savefig(png, dpi=130)
    plt.close(fig)
    rows_ = trajectory_rows(grouped, outcome)
    write_csv(rows_, out / "trajectories.csv")
    write_markdown(rows_, out / "trajectories.md", f"Trajectories drawn in trajectories.png ({scenario}, {split} split)")
    return [png, out / "trajectories.csv", out / "trajectories.md"]
