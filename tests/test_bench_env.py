"""`bench_env`: one row per scenario with sane numbers; `flow_scale` really adds traffic."""

import pytest

from scenerep.bench.env import bench_env


def test_bench_env_rows_and_flow_scale(capsys):
    base = bench_env(["left_turn"], steps=15)["left_turn"]
    dense = bench_env(["left_turn"], steps=15, flow_scale=2.0)["left_turn"]
    for row in (base, dense):
        assert row["env_steps_per_s"] > 0 and row["sim_steps_per_s"] > 0
        assert 0.0 < row["state_share_of_step"] < 1.0
    assert (base["flow_scale"], dense["flow_scale"]) == (1.0, 2.0)
    assert dense["vehicles_mean"] > base["vehicles_mean"] + 2
    assert "left_turn" in capsys.readouterr().out


def test_bench_env_rejects_bad_flow_scale():
    with pytest.raises(ValueError, match="flow_scale"):
        bench_env(["left_turn"], steps=1, flow_scale=0.0)
