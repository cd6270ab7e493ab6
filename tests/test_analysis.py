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


def _config(run, **agent):
    import json

    cfg = {"train": {"agent": "mst", "scenario": "left_turn", "seed": 0, "steps": 100, "out": str(run)},
           "agent": {"lr": 1e-4, "init_alpha": 1.0, **agent}}
    (run / "config.json").write_text(json.dumps(cfg))


def test_labels_name_the_settings_that_differ(tmp_path):
    from scenerep.analysis.curves import run_labels

    a, b = _run(tmp_path, "a"), _run(tmp_path, "b")
    _config(a)
    _config(b, init_alpha=0.1)
    assert run_labels([a, b]) == ["mst left_turn s0 init_alpha=1.0", "mst left_turn s0 init_alpha=0.1"]
    _config(b)
    assert run_labels([a, b]) == ["mst left_turn s0", "mst left_turn s0"]  # the folder `out` is not a setting
    out = plot_progress([a, b], tmp_path / "e.png", ("success_rate", "loss_critic"), labels=["x", "y"])
    assert out.exists()
    rows = list(csv.reader((b / "progress.csv").read_text().splitlines()))  # give b alone an alpha column
    with open(b / "progress.csv", "w", newline="") as f:
        csv.writer(f).writerows([rows[0] + ["alpha"]] + [r + ["0.5"] for r in rows[1:]])
    assert plot_progress([a, b], tmp_path / "g.png", ("success_rate", "alpha")).exists()
    with pytest.raises(ValueError, match="no column 'q_mean'"):
        plot_progress([a, b], tmp_path / "h.png", ("q_mean",))
    with pytest.raises(ValueError, match="2 runs"):
        plot_progress([a, b], tmp_path / "f.png", labels=["x"])


def test_labels_leave_out_slt_settings_of_an_agent_without_slt(tmp_path):
    import json

    from scenerep.analysis.curves import run_labels

    a, b = _run(tmp_path, "a"), _run(tmp_path, "b")
    _config(a, slt_horizon=3)  # mst: carries the field, has no SLT
    _config(b, slt_horizon=10)
    cfg = json.loads((b / "config.json").read_text())
    cfg["train"]["agent"] = "scenerep-authors"
    (b / "config.json").write_text(json.dumps(cfg))
    assert run_labels([a, b]) == ["mst left_turn s0", "scenerep-authors left_turn s0 slt_horizon=10"]


def test_window_table_compares_runs_at_equal_steps(tmp_path):
    from scenerep.analysis.curves import run_labels, window_table

    a, b = _run(tmp_path, "a"), _run(tmp_path, "b")
    _config(a)
    _config(b, init_alpha=0.1, lstm_hidden=256)  # lstm_hidden: a setting a's older config lacks
    assert run_labels([a, b])[1] == "mst left_turn s0 init_alpha=0.1"
    table = window_table([a, b], window=1000).splitlines()
    assert len(table) == 2 + 2  # header, rule, 0-1k, 1-2k
    # steps 200..1000 have success 0.1..0.5 -> mean 30%; collision 70%
    assert table[2].startswith("| 0-1k | 30 / 70 / 0, alpha nan")
    assert table[3].startswith("| 1-2k | 80 / 20 / 0")
    with pytest.raises(ValueError, match="positive"):
        window_table([a], window=0)
    assert main(["progress", str(a), str(b), "--window", "1000"]) == 0


def _evaluation(tmp_path, name, seed, success, which="best", record_run=True, **agent):
    """A run folder with config.json and one evaluation of it (eval.json)."""
    import json

    from scenerep.runs import flat_settings

    run = tmp_path / name
    run.mkdir()
    _config(run, **agent)
    cfg = json.loads((run / "config.json").read_text())
    cfg["train"]["seed"] = seed
    (run / "config.json").write_text(json.dumps(cfg))
    summary = {"agent": "mst", "scenario": "left_turn", "split": "test", "episodes": 50,
               "success_rate": success, "collision_rate": 1 - success, "stagnation_rate": 0.0}
    if record_run:
        summary["run"] = {"seed": seed, "checkpoint": {"which": which, "step": 100}, "settings": flat_settings(cfg)}
    ev = run / f"eval_test_{which}"
    ev.mkdir()
    (ev / "eval.json").write_text(json.dumps(summary))
    return ev


def test_seed_table_averages_over_seeds_and_keeps_variants_apart(tmp_path):
    from scenerep.analysis.seeds import seed_table

    evals = [_evaluation(tmp_path, "a0", 0, 0.8, init_alpha=0.1), _evaluation(tmp_path, "a1", 1, 0.6, init_alpha=0.1),
             _evaluation(tmp_path, "b0", 0, 0.5, init_alpha=1.0)]
    rows = seed_table(evals).splitlines()
    assert "init_alpha" in rows[0] and len(rows) == 4  # header, rule, two variants
    assert "| mst | left_turn | test | best | 0.1 | 0, 1 | 50 | 70 ± 14 | 80, 60 | 30 ± 14 | 0 ± 0 |" in rows
    assert "| mst | left_turn | test | best | 1.0 | 0 | 50 | 50 | 50 | 50 | 0 |" in rows  # one seed: no std
    assert main(["table", "--over-seeds", *map(str, evals)]) == 0


def test_seed_table_refuses_a_seed_twice_and_reads_older_evaluations(tmp_path):
    from scenerep.analysis.seeds import read_seed_result, seed_table

    best = _evaluation(tmp_path, "a0", 0, 0.8)
    last = _evaluation(tmp_path, "a0b", 0, 0.7, which="last")
    assert len(seed_table([best, last]).splitlines()) == 4  # best and last are two rows
    twin = _evaluation(tmp_path, "again", 0, 0.6)
    with pytest.raises(ValueError, match="two evaluations of seed 0"):
        seed_table([best, twin])
    # An eval.json from before it named its run: seed and settings from the run folder above it.
    old = read_seed_result(_evaluation(tmp_path, "old", 3, 0.5, record_run=False, init_alpha=0.1))
    assert old.seed == 3 and old.checkpoint is None and old.settings["init_alpha"] == 0.1
    # An option the older config lacks counts at its default: the same variant as a newer run.
    newer = _evaluation(tmp_path, "new", 4, 0.9, init_alpha=0.1, slt_projector_batchnorm=False)
    assert len(seed_table([old.path, newer]).splitlines()) == 4  # checkpoint '-' and 'best': two rows
    assert "slt_projector_batchnorm" not in seed_table([old.path, newer])
    with pytest.raises(ValueError, match="no eval.json"):
        seed_table([tmp_path / "nowhere"])
