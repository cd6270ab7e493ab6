"""SMARTS backend: builds, lane graph, held lane change, determinism, faults, no orphan sumo.

Skipped where the optional extra is not installed (`pip install -c constraints-smarts.txt
-e '.[smarts]'`). Scenarios are built once into the cache (`SCENEREP_SMARTS_CACHE`, default
~/.cache/scenerep/smarts), so a first run takes ~30 s longer.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("smarts", reason="SMARTS is not installed (optional extra: pip install -e '.[smarts]')")
pytest.importorskip("sumo", reason="eclipse-sumo is not installed (optional extra: pip install -e '.[smarts]')")

from scenerep.backends.smarts.runtime import SYSTEM_PACKAGES, missing_system_libraries  # noqa: E402

if missing_system_libraries():
    pytest.skip(f"sumo lacks system libraries {missing_system_libraries()}: apt-get install {SYSTEM_PACKAGES}",
                allow_module_level=True)

from scenerep.agents.registry import make_rule_based  # noqa: E402
from scenerep.backends.base import SimError  # noqa: E402
from scenerep.backends.smarts.backend import SmartsBackend  # noqa: E402
from scenerep.backends.smarts.runtime import sumo_children  # noqa: E402
from scenerep.envs.scenario_env import ScenarioEnv  # noqa: E402
from scenerep.scenarios.catalog import PAPER_SCENARIOS, get_scenario  # noqa: E402

pytestmark = pytest.mark.timeout(120)


@pytest.mark.parametrize("name", PAPER_SCENARIOS)
def test_scenario_builds_and_runs_rdm(name):
    env = ScenarioEnv(name, split="test", backend="smarts")
    try:
        graph, mission = env.backend.lane_graph, env.backend.mission
        reach = graph.can_reach(set(mission.target_lanes))
        assert set(mission.start_lanes) <= reach, "target lanes not reachable from the start lanes"
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        assert info["ego_lane"] in mission.start_lanes
        agent = make_rule_based("rdm", env)
        agent.reset()
        for _ in range(20):
            obs, r, term, trunc, info = env.step(agent.act(obs, info))
            assert env.observation_space.contains(obs)
            if term or trunc:
                break
        assert info["outcome"] != "sim_error"
        vs = env.backend.vehicles()
        assert vs.ids[0] == 0 and vs.position_N2.shape == (len(vs.ids), 2)
    finally:
        env.close()
    assert sumo_children() == []


def test_check_env_left_turn():
    from gymnasium.utils.env_checker import check_env

    env = ScenarioEnv("left_turn", split="train", backend="smarts")
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()
    assert sumo_children() == []


def _drive(backend, actions):
    lanes = []
    for speed, lc in actions:
        backend.act(speed, lc)
        backend.step()
        el = backend.ego_lane()
        lanes.append(el[0] if el else None)
    return lanes


def test_lane_change_is_held_not_latched_and_seeded():
    """Double merge: the ego enters on the segment's left lane m_1. Keeping the lane stays
    there (SMARTS' own route-following paths would move it to m_0, the route's lane); a
    short -1 released early steers back; -1 held goes to m_0; +1 on the leftmost lane is
    ignored. Same seed, same first observation."""
    b = SmartsBackend(get_scenario("double_merge"), "train")
    try:
        b.reset(4)
        v0 = b.vehicles()
        b.reset(4)
        v1 = b.vehicles()
        np.testing.assert_allclose(v0.position_N2, v1.position_N2)
        np.testing.assert_allclose(v0.heading_N, v1.heading_N)
        # into the segment, keeping the lane, with a +1 (no lane to the left) at the end
        lanes = _drive(b, [(8.0, 0)] * 45 + [(8.0, +1)] * 15)
        assert "m_1" in lanes and lanes[-1] == "m_1"
        assert "m_0" not in lanes
        # a short tap of -1, released: back to m_1
        lanes = _drive(b, [(8.0, -1)] * 3 + [(8.0, 0)] * 25)
        assert lanes[-1] == "m_1"
        # -1 held: over to m_0, and it stays there once released
        lanes = _drive(b, [(8.0, -1)] * 25 + [(8.0, 0)] * 10)
        assert lanes[-1] == "m_0"
        frame = b.render()
        assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    finally:
        b.close()
    assert sumo_children() == []


def test_fault_in_step_ends_episode_with_sim_error_and_env_recovers(monkeypatch):
    env = ScenarioEnv("roundabout_a", split="train", backend="smarts")
    try:
        obs, info = env.reset(seed=2)
        old = env.backend

        def broken_step(action):
            raise AssertionError("no waypoints found.  not near lane?")

        monkeypatch.setattr(old._env, "step", broken_step)
        with pytest.raises(SimError):
            old.step()
        obs2, r, term, trunc, info = env.step(env.action_space.sample())
        assert info["outcome"] == "sim_error" and trunc and not term and r == 0.0
        assert env.backend is not old and old._closed
        assert all(p.poll() is not None for p in old._procs)
        obs, info = env.reset(seed=2)
        assert env.observation_space.contains(obs)
        obs, *_ = env.step(np.zeros(2, np.float32))
        assert len(sumo_children()) == 1
    finally:
        env.close()
    assert sumo_children() == []
