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


def test_bench_env_frame_skip_times_k_simulation_steps_per_env_step():
    """With frame skip 3 an env step holds 3 simulation steps: fewer env steps/s than at 1,
    and the bare simulation is timed over the same 3 steps, so the ratio stays below 1."""
    one = bench_env(["left_turn"], steps=15)["left_turn"]
    three = bench_env(["left_turn"], steps=15, frame_skip=3)["left_turn"]
    assert three["frame_skip"] == 3 and one["frame_skip"] == 1
    assert three["env_steps_per_s"] < one["env_steps_per_s"]
    assert 0.0 < three["ratio_env_over_sim"] < 1.0 and 0.0 < three["state_share_of_step"] < 1.0
    with pytest.raises(ValueError, match="frame_skip"):
        bench_env(["left_turn"], steps=1, frame_skip=0)
