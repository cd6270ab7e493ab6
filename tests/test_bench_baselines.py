"""`bench_baselines`: a tiny run gives a sane row per agent (times, bytes, JSON)."""

import json
import math

from scenerep.bench.baselines import bench_baselines


def test_bench_baselines_quick(tmp_path, capsys):
    path = tmp_path / "baselines.json"
    agents = ("mst", "drq", "ppo", "dt")
    result = bench_baselines(agents, iters=1, warmup=0, json_path=path, quick=True)
    rows = {r["agent"]: r for r in result["rows"]}
    assert tuple(rows) == agents
    assert result["mlp_sac"]["update_ms"] > 0 and result["threads"] == 1 and result["torch"]
    for name, r in rows.items():
        assert r["timed"] == 1, name
        assert math.isfinite(r["update_ms"]) and r["update_ms"] > 0, name
        assert math.isfinite(r["ratio_to_mlp_sac"]) and r["ratio_to_mlp_sac"] > 0, name
        assert r["bytes_per_transition"] > 0, name
    assert rows["drq"]["bytes_per_transition"] > 90_000  # 15 x 80 x 80 uint8 frames per row
    assert rows["mst"]["bytes_per_transition"] < 10_000
    assert rows["ppo"]["bytes_per_transition"] > 90_000
    assert math.isclose(rows["mst"]["agent_step_ms"], rows["mst"]["update_ms"], abs_tol=1e-3)
    assert rows["ppo"]["rollout_steps"] == 64
    assert math.isclose(rows["ppo"]["agent_step_ms"], rows["ppo"]["update_ms"] / 64, rel_tol=1e-2)
    assert rows["dt"]["agent_step_ms"] is None
    assert json.loads(path.read_text())["rows"][0]["agent"] == "mst"
    table = capsys.readouterr().out
    assert "| agent | batch | ms per update |" in table and "| drq |" in table
