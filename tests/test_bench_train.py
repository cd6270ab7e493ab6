"""`scenerep bench train`: the end-to-end speed table (env alone, SB3 SAC, our agents) is
measured and printed; no timing is asserted (benchmarks print ratios, tests check they run)."""

from __future__ import annotations

import math

import pytest

from scenerep.bench.train import bench_train
from scenerep.cli import main


def test_bench_train_times_sb3_and_ours(capsys):
    pytest.importorskip("stable_baselines3")
    result = bench_train(["mst"], "overtake", steps=60, warmup=40, batch_size=8)
    assert result["env_alone_steps_per_s"] > 0 and result["sb3_sac_steps_per_s"] > 0
    row = result["agents"]["mst"]
    assert row["steps_per_s"] > 0 and math.isclose(row["ratio_to_sb3_sac"],
                                                   row["steps_per_s"] / result["sb3_sac_steps_per_s"])
    out = capsys.readouterr().out
    assert "SB3 SAC" in out and "env alone" in out and "mst" in out


def test_bench_train_times_ppo_by_its_steps_over_its_wall(monkeypatch):
    """PPO's progress rows alternate fast rollouts and slow updates: the bench's rate is the
    timed rows' steps over their wall (rows_rate), so it is at most the mean of their rates."""
    import scenerep.bench.train as bench
    from scenerep.training.run_folder import rows_rate

    seen: list[list[dict]] = []
    monkeypatch.setattr(bench, "rows_rate", lambda rows: seen.append(rows) or rows_rate(rows))
    result = bench.bench_train(["ppo"], "overtake", steps=120, warmup=60, sb3=False)
    (rows,) = seen  # rows every 30 steps; timed from the end of the first window after the warm-up
    assert int(rows[0]["step"]) == 60 + 30 and int(rows[-1]["step"]) == 180
    rate = result["agents"]["ppo"]["steps_per_s"]
    assert rate == pytest.approx((180 - 90) / (float(rows[-1]["wall_s"]) - float(rows[0]["wall_s"])))
    assert rate <= sum(float(r["steps_per_s"]) for r in rows[1:]) / (len(rows) - 1) * 1.001


def test_bench_train_refuses_what_it_cannot_time(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["bench", "train", "--agent", "dt"])
    assert exit_.value.code == 2 and "invalid choice: 'dt'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="not an online learned agent"):
        bench_train(["rdm"], "overtake", steps=10, warmup=0, sb3=False)
