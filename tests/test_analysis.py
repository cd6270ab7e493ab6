"""Training-curve plots from progress.csv."""

from __future__ import annotations

import csv

import pytest

from scenerep.analysis.curves import plot_progress, read_progress
from scenerep.cli import main


def _run(tmp_path, name="r"):
    run = tmp_path / name
    run.mkdir()
    with open(run / "progress.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "episodes", "success_rate", "collision_rate", "stagnation_rate", "loss_critic"])
        for i in range(1, 11):
            w.writerow([200 * i, i, i / 10, 1 - i / 10, 0.0, ""])
    return run


def test_plot_writes_a_png_and_reads_columns(tmp_path):
    run = _run(tmp_path)
    data = read_progress(run)
    assert data["step"][-1] == 2000 and data["success_rate"][4] == 0.5
    out = plot_progress([run], tmp_path / "c.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["plot", str(run), "--out", str(tmp_path / "d.png")]) == 0


def test_plot_names_a_missing_column_and_a_missing_run(tmp_path):
    run = _run(tmp_path)
    with pytest.raises(ValueError, match="no column 'q_mean'"):
        plot_progress([run], tmp_path / "x.png", ("q_mean",))
    with pytest.raises(ValueError, match="no progress.csv"):
        read_progress(tmp_path / "nothing")
