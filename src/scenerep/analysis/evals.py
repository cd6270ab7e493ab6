"""Evaluations read back for the analysis figures: which evaluation folder a path means,
its episodes and their per-step trajectories (`evaluate` writes them; nothing is
re-simulated), the road map it ran on, and the CSV + Markdown tables the analyses write."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scenerep.backends import make_backend
from scenerep.runs import read_json
from scenerep.scenarios.catalog import SIM_DT, get_scenario
from scenerep.scene.lane_graph import LaneGraph
from scenerep.scene.world import Mission


@dataclass
class Trajectory:
    """One episode's ego trajectory, one row per decision (the state the action was chosen in)."""

    episode: int
    outcome: str
    t_s: np.ndarray
    """Time of each row (simulation step x 0.1 s)."""
    xy: np.ndarray
    """World positions [P, 2]."""
    speed: np.ndarray
    """Ego speed (m/s)."""

    @property
    def distance_m(self) -> np.ndarray:
        """Path length travelled up to each row."""
        step = np.hypot(*np.diff(self.xy, axis=0).T) if len(self.xy) > 1 else np.zeros(0)
        return np.concatenate([[0.0], np.cumsum(step)])


@dataclass
class Evaluation:
    """One evaluation folder (eval.json, episodes.csv, trajectories/) and the method name it is shown under."""

    path: Path
    summary: dict[str, Any]
    label: str

    def episodes(self) -> list[dict[str, str]]:
        """The rows of episodes.csv."""
        with open(self.path / "episodes.csv", newline="") as f:
            return list(csv.DictReader(f))

    def trajectories(self, outcome: str | None = "success") -> list[Trajectory]:
        """The trajectories of the episodes that ended in `outcome` (None: every episode)."""
        out = []
        for row in self.episodes():
            if outcome is not None and row["outcome"] != outcome:
                continue
            file = self.path / row["trajectory"]
            if not file.is_file():
                raise ValueError(f"{self.path}: episode {row['episode']}'s trajectory {file} is missing "
                                 "(evaluate writes them under trajectories/; re-run it with --out)")
            data = np.loadtxt(file, delimiter=",", skiprows=1, ndmin=2)
            if data.shape[0] == 0:
                continue
            out.append(Trajectory(int(row["episode"]), row["outcome"], data[:, 0] * SIM_DT, data[:, 1:3],
                                  data[:, 4]))
        return out


def find_evaluation(path: Path, scenario: str, split: str) -> Path:
    """The evaluation folder `path` means: itself if it holds eval.json; for a run folder,
    its `eval_<split>_best` or, failing that, its one `eval_*` folder of `scenario` and `split`."""
    path = Path(path)
    if (path / "eval.json").is_file():
        return path
    if not path.is_dir():
        raise ValueError(f"{path}: no such folder (give an evaluation folder, with eval.json, or a run folder)")
    preferred = path / f"eval_{split}_best"
    if (preferred / "eval.json").is_file():
        return preferred
    found = []
    for sub in sorted(path.glob("eval_*")):
        if (sub / "eval.json").is_file():
            s = read_json(sub / "eval.json")
            if s.get("scenario") == scenario and s.get("split") == split:
                found.append(sub)
    if len(found) == 1:
        return found[0]
    if not found:
        raise ValueError(f"{path}: no evaluation of {scenario}/{split} in it (no eval_*/eval.json); run "
                         f"`scenerep evaluate --run {path} --split {split} --out {path}/eval_{split}_best` first")
    raise ValueError(f"{path}: several evaluations of {scenario}/{split} ({', '.join(p.name for p in found)}); "
                     "give the one to use")


def load_evaluations(paths: Sequence[Path], scenario: str, split: str = "test",
                     labels: Sequence[str] | None = None) -> list[Evaluation]:
    """The evaluations of `scenario`/`split` that `paths` mean, each under its label (default:
    its agent's name; evaluations with one label are pooled into one method)."""
    if labels and len(labels) != len(paths):
        raise ValueError(f"--label is given {len(labels)} times for {len(paths)} inputs: give it once per input, "
                         "in order, or not at all")
    out = []
    for i, p in enumerate(paths):
        folder = find_evaluation(Path(p), scenario, split)
        summary = read_json(folder / "eval.json")
        if summary.get("scenario") != scenario:
            raise ValueError(f"{folder}: an evaluation of {summary.get('scenario')!r}, not of --scenario {scenario}")
        if summary.get("split") != split:
            raise ValueError(f"{folder}: an evaluation of the {summary.get('split')!r} split, not {split!r}")
        if not (folder / "episodes.csv").is_file():
            raise ValueError(f"{folder}: no episodes.csv")
        out.append(Evaluation(folder, summary, labels[i] if labels else str(summary.get("agent", folder.name))))
    return out


def methods(evaluations: Sequence[Evaluation]) -> dict[str, list[Evaluation]]:
    """Evaluations grouped by label, in the order the labels first appear."""
    grouped: dict[str, list[Evaluation]] = {}
    for e in evaluations:
        grouped.setdefault(e.label, []).append(e)
    return grouped


def road_of(summary: dict[str, Any], split: str = "test") -> tuple[LaneGraph, Mission]:
    """The lane graph and mission an evaluation ran on (its backend, with its backend settings)."""
    scenario = get_scenario(summary["scenario"])
    kwargs = dict((summary.get("env") or {}).get("backend_kwargs") or {})
    backend = make_backend(summary.get("backend", "highway"), scenario, split, **kwargs)
    try:
        return backend.lane_graph, backend.mission
    finally:
        backend.close()


def _cell(value: object) -> str:
    if isinstance(value, float):
        return "-" if not np.isfinite(value) else f"{value:.3f}"
    return str(value)


def write_csv(rows: Sequence[dict[str, object]], path: Path, columns: Sequence[str] | None = None) -> None:
    """Write rows (dicts with the keys `columns`, default the first row's) as a CSV."""
    if columns is None:
        if not rows:
            raise ValueError(f"no rows to write to {path} and no columns given")
        columns = list(rows[0])
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns))
        w.writeheader()
        w.writerows(rows)


def write_markdown(rows: Sequence[dict[str, object]], path: Path, title: str = "") -> None:
    """Write rows (dicts with the same keys) as a Markdown table (floats to 3 decimals)
    under a `title` line."""
    if not rows:
        raise ValueError(f"no rows to write to {path}")
    columns = list(rows[0])
    lines = ([title, ""] if title else []) + ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(r[c]) for c in columns) + " |" for r in rows]
    path.write_text("\n".join(lines) + "\n")
