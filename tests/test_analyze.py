"""`scenerep analyze`: every analysis on one tiny trained run (and a rule-based evaluation,
for successful episodes), through the CLI; and the separability measure on synthetic
points with a known answer."""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from scenerep.agents.sac import SACConfig
from scenerep.analysis.evals import find_evaluation
from scenerep.analysis.pca import pca_plane, separability
from scenerep.cli import main
from scenerep.registry import make_trainer
from scenerep.training.config import TrainConfig


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[str, Path]:
    """A 150-step scenerep run on overtake evaluated on 3 test episodes, and the RDM's evaluation."""
    base = tmp_path_factory.mktemp("analyze")
    run = base / "run"
    make_trainer(TrainConfig(agent="scenerep", scenario="overtake", steps=150, frame_skip=3, overlap=False,
                             log_every=50, checkpoint_every=1),
                 SACConfig(warmup_steps=20, batch_size=8, buffer_size=300, width=16, heads=2, critic_hidden=(16,),
                           actor_hidden=(16,)), run).train()
    assert main(["evaluate", "--run", str(run), "--episodes", "3", "--out", str(run / "eval_test_best")]) == 0
    rdm = base / "rdm"
    assert main(["evaluate", "--agent", "rdm", "--scenario", "overtake", "--frame-skip", "3", "--episodes", "3",
                 "--out", str(rdm)]) == 0
    return {"base": base, "run": run, "rdm": rdm}


def successes(eval_dir: Path) -> int:
    return sum(r["outcome"] == "success" for r in rows(eval_dir / "episodes.csv"))


def test_attention(trained, tmp_path, capsys):
    out = tmp_path / "attention"
    assert main(["analyze", "attention", "--run", str(trained["run"]), "--scenario", "overtake", "--episode", "0",
                 "--steps", "0,5,9999", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "skipped --steps beyond the episode: 9999" in printed
    import imageio.v3 as iio

    stills = sorted(p.name for p in out.glob("attention_step_*.png"))
    assert stills == ["attention_step_0000.png", "attention_step_0005.png"]
    still = iio.imread(out / stills[0])
    assert still.ndim == 3 and still.shape[1] > 3 * still.shape[0] / 2  # three level panels side by side
    assert len(list(out.glob("attention_episode_0000_*.*"))) == 1  # the video
    weights = rows(out / "attention.csv")
    assert {r["level"] for r in weights} == {"aggregation", "cross", "output"}
    sums: dict[tuple, float] = defaultdict(float)
    for r in weights:
        w = float(r["weight"])
        assert 0.0 <= w <= 1.0
        sums[(r["step"], r["level"], r["query"], r["head"])] += w
    # Each query's softmax over its valid keys: the weights drawn and written sum to one.
    assert sums and all(s == pytest.approx(1.0, abs=1e-5) for s in sums.values())
    steps = {int(r["step"]) for r in weights}
    assert steps == set(range(len(steps)))  # every decision of the episode
    assert "| step | time_s | level |" in (out / "attention.md").read_text()


def test_trajectories_and_speed(trained, tmp_path):
    run, rdm = trained["run"], trained["rdm"]
    assert successes(rdm) >= 1
    out = tmp_path / "traj"
    assert main(["analyze", "trajectories", str(run), str(rdm), "--scenario", "overtake", "--out", str(out)]) == 0
    assert (out / "trajectories.png").stat().st_size > 0
    table = {r["method"]: r for r in rows(out / "trajectories.csv")}
    assert set(table) == {"scenerep", "rdm"}
    assert int(table["scenerep"]["drawn"]) == successes(run / "eval_test_best")
    assert int(table["rdm"]["drawn"]) == successes(rdm) and int(table["rdm"]["episodes"]) == 3
    assert 30.0 < float(table["rdm"]["mean_length_m"]) < 200.0  # the overtake road is 90 m long
    assert "| rdm |" in (out / "trajectories.md").read_text()

    out = tmp_path / "speed"
    assert main(["analyze", "speed", str(run), str(rdm), "--scenario", "overtake", "--out", str(out)]) == 0
    assert (out / "speed.png").stat().st_size > 0
    prof = [r for r in rows(out / "speed_profiles.csv") if r["method"] == "rdm"]
    assert {r["axis"] for r in prof} == {"time_s", "distance_m"}
    for r in prof:
        q25, med, q75 = float(r["q25"]), float(r["median"]), float(r["q75"])
        assert 0.0 <= q25 <= med <= q75 <= 20.0
        assert 1 <= int(r["episodes"]) <= successes(rdm)
    times = [float(r["x"]) for r in prof if r["axis"] == "time_s"]
    assert times[0] == 0.0 and times == sorted(times)
    summary = {r["method"]: r for r in rows(out / "speed.csv")}
    assert int(summary["rdm"]["profiles"]) == successes(rdm)
    assert float(summary["rdm"]["max_speed_mps"]) <= 20.0
    # An input evaluated on another scenario is refused, naming it.
    assert main(["analyze", "speed", str(rdm), "--scenario", "left_turn", "--out", str(out)]) == 2


def test_pca_and_separability_table(trained, tmp_path):
    out = tmp_path / "pca"
    assert main(["analyze", "pca", str(trained["run"]), "--scenario", "overtake", "--episodes", "2", "--actions", "4",
                 "--out", str(out)]) == 0
    assert (out / "pca.png").stat().st_size > 0
    table = {r["actions"]: r for r in rows(out / "separability.csv")}
    assert set(table) == {"all", "policy", "uniform"}
    states = int(table["all"]["states"])
    assert states > 0 and int(table["all"]["points"]) == states * 2 * 4
    for r in table.values():
        assert 0.0 <= float(r["norm_l2"]) <= 1.0 and float(r["min_q"]) <= float(r["max_q"])
        assert int(r["n_top"]) >= 1 and int(r["n_bottom"]) >= 1 and int(r["n_middle"]) >= int(r["points"]) // 2 - 1
    # The table's number is the measure of the points it wrote (pca_points.csv).
    pts = rows(out / "pca_points.csv")
    plane = np.array([[float(p["pc1"]), float(p["pc2"])] for p in pts])
    q = np.array([float(p["q_mean"]) for p in pts])
    assert plane.min() >= 0.0 and plane.max() <= 1.0
    assert separability(plane, q).norm_l2 == pytest.approx(float(table["all"]["norm_l2"]), abs=1e-4)
    assert "| Methods | Scenario | Norm L2 | maxQ | minQ |" in (out / "separability.md").read_text()


def test_pca_only_for_sac_runs(trained, tmp_path, capsys):
    ppo = tmp_path / "ppo_run"
    ppo.mkdir()
    config = json.loads((trained["run"] / "config.json").read_text())
    config["train"]["agent"], config["agent"] = "ppo", {}
    (ppo / "config.json").write_text(json.dumps(config))
    assert main(["analyze", "pca", str(ppo), "--scenario", "overtake", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "'ppo' has no double-Q critic" in err and "scenerep" in err and "drq" in err
    assert main(["analyze", "pca", str(trained["rdm"]), "--scenario", "overtake", "--out", str(tmp_path / "x")]) == 2
    assert "not a training run" in capsys.readouterr().err
    assert find_evaluation(trained["run"], "overtake", "test") == trained["run"] / "eval_test_best"


def known_case() -> tuple[np.ndarray, np.ndarray]:
    """100 points with Q = 0..99: bottom 5 at (0, 0), the next 20 at (2.5, 0), the middle 50
    at (5, 1), the next 20 at (7.5, 0), top 5 at (10, 0). Mirror-symmetric about x = 5, so
    x and y are uncorrelated and the principal axes are x then y; normalised to the unit
    square the centroids are middle (0.5, 1), top (1, 0), bottom (0, 0), each sqrt(1.25)
    from the middle: Norm L2 = sqrt(1.25) / sqrt(2) = sqrt(0.625)."""
    q = np.arange(100.0)
    xy = np.zeros((100, 2))
    xy[5:25] = (2.5, 0.0)
    xy[25:75] = (5.0, 1.0)
    xy[75:95] = (7.5, 0.0)
    xy[95:] = (10.0, 0.0)
    return xy, q


def test_separability_known_answer():
    xy, q = known_case()
    plane = xy / np.array([10.0, 1.0])
    s = separability(plane, q)
    assert (s.n_bottom, s.n_middle, s.n_top) == (5, 50, 5)
    assert s.norm_l2 == pytest.approx(math.sqrt(0.625))
    assert s.d_top == pytest.approx(math.sqrt(1.25)) and s.d_bottom == pytest.approx(math.sqrt(1.25))
    assert (s.max_q, s.min_q) == (99.0, 0.0)
    # The whole pipeline: the same points rotated into 6-D and shifted give the same answer.
    rng = np.random.default_rng(0)
    basis, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    x6 = np.concatenate([xy, np.zeros((100, 4))], 1) @ basis.T + rng.normal(size=6)
    plane6, explained = pca_plane(x6)
    assert explained.sum() == pytest.approx(1.0) and explained[0] > explained[1]
    assert plane6.min() == pytest.approx(0.0) and plane6.max() == pytest.approx(1.0)
    assert separability(plane6, q).norm_l2 == pytest.approx(math.sqrt(0.625))
    # Q unrelated to position (every group at one place): no separation.
    assert separability(np.full((100, 2), 0.5), q).norm_l2 == 0.0
    # The extremes' definition matters: with e = 20 the groups are Q 0..19 and 80..99, which
    # take in 15 of the points at x = 2.5 (7.5) each: centroids (0.1875, 0) and (0.8125, 0).
    wide = separability(plane, q, extreme=20.0)
    assert (wide.n_bottom, wide.n_top) == (20, 20)
    assert wide.norm_l2 == pytest.approx(math.hypot(0.3125, 1.0) / math.sqrt(2.0))
