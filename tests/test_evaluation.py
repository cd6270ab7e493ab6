"""Evaluation end to end: the RDM through the CLI, the files it writes, the statistics."""

from __future__ import annotations

import csv
import json

import pytest

from scenerep.cli import main
from scenerep.evaluation import EpisodeResult, summarise, wilson_interval

KEYS = {
    "scenario", "backend", "agent", "split", "episodes", "seed", "success_rate", "collision_rate",
    "stagnation_rate", "off_route_rate", "sim_errors", "success_ci95", "completion_time_s",
    "mean_return", "scenerep_version", "git_commit",
}


def test_rdm_evaluation_end_to_end(tmp_path, capsys):
    out = tmp_path / "rdm"
    assert main(["evaluate", "--agent", "rdm", "--scenario", "overtake", "--split", "test", "--episodes", "2",
                 "--render", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "rdm" in printed and "succ%" in printed
    summary = json.loads((out / "eval.json").read_text())
    assert KEYS <= set(summary)
    assert summary["agent"] == "rdm" and summary["episodes"] == 2 and summary["split"] == "test"
    rates = [summary[k] for k in ("success_rate", "collision_rate", "stagnation_rate", "off_route_rate")]
    assert all(0.0 <= r <= 1.0 for r in rates) and sum(rates) == pytest.approx(1.0)
    rows = list(csv.DictReader(open(out / "episodes.csv")))
    assert [r["seed"] for r in rows] == ["1", "3"]  # test-split episodes 0 and 1
    for r in rows:
        traj = list(csv.DictReader(open(out / r["trajectory"])))
        assert len(traj) == int(r["steps"]) and {"x", "y", "speed", "action_speed"} <= set(traj[0])
    assert len([p for p in (out / "videos").glob("episode_0000_*") if p.suffix in (".gif", ".mp4")]) == 1
    capsys.readouterr()
    assert main(["table", str(out)]) == 0
    assert "| rdm | overtake | test | 2 |" in capsys.readouterr().out


def test_same_episodes_for_every_agent(tmp_path):
    for agent in ("rdm", "careful"):
        assert main(["evaluate", "--agent", agent, "--scenario", "overtake", "--episodes", "2",
                     "--out", str(tmp_path / agent)]) == 0
    seeds = [[r["seed"] for r in csv.DictReader(open(tmp_path / a / "episodes.csv"))] for a in ("rdm", "careful")]
    assert seeds[0] == seeds[1]
    # Each driver observes its own number of neighbours: the RDM Table II's 5, careful 12.
    n = {a: json.loads((tmp_path / a / "eval.json").read_text())["env"]["state"]["n_neighbours"]
         for a in ("rdm", "careful")}
    assert n == {"rdm": 5, "careful": 12}


def test_random_driver_is_uniform_and_seeded_per_episode(tmp_path):
    """`random`: actions fill [-1, 1]^2; an episode's draws depend on the seed and the episode,
    not on which episodes ran before it."""
    import numpy as np

    from scenerep.agents.rule_based import RandomDriver

    def actions(driver, episode_seed, n=200):
        driver.reset()
        return np.stack([driver.act({}, {"episode_seed": episode_seed}) for _ in range(n)])

    a = RandomDriver(0)
    first, second = actions(a, 5), actions(a, 7)
    assert first.shape == (200, 2) and first.dtype == np.float32
    assert first.min() >= -1.0 and first.max() <= 1.0 and first.min() < -0.9 and first.max() > 0.9
    assert np.array_equal(actions(RandomDriver(0), 7), second)  # same episode, fresh driver
    assert not np.array_equal(first, second)
    assert not np.array_equal(actions(RandomDriver(1), 5), first)  # the seed matters

    for run in ("a", "b"):
        assert main(["evaluate", "--agent", "random", "--scenario", "overtake", "--episodes", "2",
                     "--out", str(tmp_path / run)]) == 0
    rows = [list(csv.DictReader(open(tmp_path / r / "episodes.csv"))) for r in ("a", "b")]
    assert [(r["outcome"], r["steps"]) for r in rows[0]] == [(r["outcome"], r["steps"]) for r in rows[1]]


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(47, 50)  # 94%
    assert lo == pytest.approx(0.8378, abs=1e-3) and hi == pytest.approx(0.9794, abs=1e-3)
    assert wilson_interval(0, 50)[0] == 0.0 and wilson_interval(50, 50)[1] == 1.0


def test_sim_errors_are_excluded_from_rates():
    def ep(outcome, t=None):
        return EpisodeResult(0, 0, outcome, 10, t, 1.0 if outcome == "success" else -1.0, "", 0.1)

    s = summarise([ep("success", 4.0), ep("collision"), ep("sim_error")], {"agent": "x"})
    assert s["sim_errors"] == 1 and s["success_rate"] == 0.5 and s["collision_rate"] == 0.5
    assert s["completion_time_s"] == {"mean": 4.0, "std": 0.0}
