"""SMARTS backend: builds, lane graph, held lane change, determinism, faults, no orphan sumo.

Skipped where the optional extra is not installed (`pip install -c constraints-smarts.txt
-e '.[smarts]'`). Scenarios are built once into the cache (`SCENEREP_SMARTS_CACHE`, default
~/.cache/scenerep/smarts), so a first run takes ~30 s longer.
"""

from __future__ import annotations

import csv
import json
import time

import numpy as np
import pytest

pytest.importorskip("smarts", reason="SMARTS is not installed (optional extra: pip install -e '.[smarts]')")
pytest.importorskip("sumo", reason="eclipse-sumo is not installed (optional extra: pip install -e '.[smarts]')")

from scenerep.backends.smarts.runtime import SYSTEM_PACKAGES, missing_system_libraries  # noqa: E402

if missing_system_libraries():
    pytest.skip(f"sumo lacks system libraries {missing_system_libraries()}: apt-get install {SYSTEM_PACKAGES}",
                allow_module_level=True)

from scenerep.backends.base import SimError  # noqa: E402
from scenerep.backends.smarts.backend import SmartsBackend  # noqa: E402
from scenerep.backends.smarts.runtime import live_sumos, process_stat, sumo_children  # noqa: E402
from scenerep.envs.scenario_env import ScenarioEnv  # noqa: E402
from scenerep.registry import make_rule_based  # noqa: E402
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


# ---------------------------------------------------------------- outcomes map
def test_outcomes_collision_and_off_route_map_to_env_outcome_and_reward():
    """Double merge, train episode 0. (1) The nearest car ahead on m_1 is stopped through
    TraCI and the ego drives into it at full speed: SMARTS' collision event (with that car)
    ends the episode as `collision`, reward -1. (2) Keeping the lane from `a` (which feeds
    m_1, the lane that leads to exit d) at full speed leaves the target's viable lanes:
    `off_route`, reward -1."""
    env = ScenarioEnv("double_merge", split="train", backend="smarts")
    full = np.array([1.0, 0.0], np.float32)
    try:
        env.reset(seed=0)
        conn = env.backend._sumo[0]._traci_conn
        ahead = [(conn.vehicle.getLanePosition(v), v) for v in conn.vehicle.getIDList()
                 if conn.vehicle.getLaneID(v) == "m_1"]
        assert ahead, "no car ahead on m_1 to stop"
        blocker = min(ahead)[1]
        conn.vehicle.setSpeedMode(blocker, 0)
        conn.vehicle.setLaneChangeMode(blocker, 0)
        conn.vehicle.setSpeed(blocker, 0.0)
        for _ in range(150):
            _, r, term, trunc, info = env.step(full)
            if term or trunc:
                break
        assert info["outcome"] == "collision" and r == -1.0 and term and not trunc
        assert blocker in {c.collidee_id for c in env.backend._obs.events.collisions}

        env.reset(seed=0)
        lanes = []
        for _ in range(400):
            _, r, term, trunc, info = env.step(full)
            lanes.append(info["ego_lane"])
            if term or trunc:
                break
        assert info["outcome"] == "off_route" and r == -1.0 and term and not trunc, (info["outcome"], lanes[-5:])
        assert "m_1" in lanes and "m_0" not in lanes
    finally:
        env.close()
    assert sumo_children() == []


# ------------------------------------------------- same spaces as the highway backend
def test_observation_space_and_observations_match_the_highway_backend():
    smarts_env = ScenarioEnv("left_turn", split="test", backend="smarts")
    highway_env = ScenarioEnv("left_turn", split="test", backend="highway")
    try:
        a, b = smarts_env.observation_space, highway_env.observation_space
        assert set(a.spaces) == set(b.spaces)
        for key in a.spaces:
            assert a[key].shape == b[key].shape, key
            assert a[key].dtype == b[key].dtype, key
            assert type(a[key]) is type(b[key]), key
        assert a == b
        assert smarts_env.action_space == highway_env.action_space
        obs_s, _ = smarts_env.reset(seed=1)
        obs_h, _ = highway_env.reset(seed=1)
        for _ in range(5):
            obs_s, *_ = smarts_env.step(np.array([0.5, 0.0], np.float32))
            obs_h, *_ = highway_env.step(np.array([0.5, 0.0], np.float32))
        for obs in (obs_s, obs_h):
            assert set(obs) == set(a.spaces)
            assert a.contains(obs) and b.contains(obs)
            for key, value in obs.items():
                assert value.shape == a[key].shape and value.dtype == a[key].dtype, key
    finally:
        smarts_env.close()
        highway_env.close()
    assert sumo_children() == []


# ------------------------------------------------------------ training smoke test
def _live(pid: int) -> bool:
    """The process exists and is not a zombie."""
    st = process_stat(pid)
    return st is not None and st[1] != "Z"


def _orphan_sumos() -> set[int]:
    """Live sumo processes whose parent is init (or gone): what an unreaped backend leaves."""
    return {pid for pid, parent in live_sumos().items() if parent == 1 or not _live(parent)}


@pytest.mark.timeout(240)
@pytest.mark.parametrize("overlap", [False, True], ids=["in_process", "overlap"])
def test_train_smoke_and_evaluate_run(tmp_path, overlap):
    """`scenerep train --backend smarts` (a few hundred steps on left_turn) writes a run whose
    last checkpoint evaluates on SMARTS; with `overlap` the simulator runs in a worker
    process, and its sumo (seen as the worker's child during training) is gone after close."""
    from scenerep.agents.sac import SACConfig
    from scenerep.cli import main
    from scenerep.registry import make_trainer
    from scenerep.training.config import TrainConfig

    orphans_before = _orphan_sumos()
    cfg = TrainConfig(agent="scenerep", scenario="left_turn", backend="smarts", steps=200, frame_skip=3,
                      log_every=100, checkpoint_every=1, overlap=overlap, threads=1)
    run = tmp_path / "run"
    trainer = make_trainer(cfg, SACConfig(warmup_steps=100, batch_size=8, buffer_size=400, width=16, heads=2), run,
                      progress=False)
    worker_sumos: set[int] = set()
    if overlap:
        worker = trainer.env._proc.pid
        step_wait = trainer.env.step_wait

        def watching_step_wait():
            worker_sumos.update(sumo_children(worker))
            return step_wait()

        trainer.env.step_wait = watching_step_wait
    c = trainer.train()
    assert c.step == 200
    rows = list(csv.DictReader(open(run / "progress.csv")))
    assert [int(r["step"]) for r in rows] == [100, 200]
    assert np.isfinite(float(rows[-1]["loss_critic"]))
    assert (run / "checkpoints" / "last" / "agent.pt").exists()
    assert json.loads((run / "config.json").read_text())["train"]["backend"] == "smarts"
    if overlap:
        assert worker_sumos, "never saw the worker's sumo"
        assert not trainer.env._proc.is_alive()
        deadline = time.monotonic() + 10
        while any(_live(p) for p in worker_sumos) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_live(p) for p in worker_sumos), "the worker's sumo outlived the trainer"
    assert sumo_children() == []
    assert _orphan_sumos() - orphans_before == set()

    out = tmp_path / "eval"
    assert main(["evaluate", "--run", str(run), "--episodes", "1", "--checkpoint", "last", "--backend", "smarts",
                 "--out", str(out)]) == 0
    summary = json.loads((out / "eval.json").read_text())
    assert summary["backend"] == "smarts" and summary["episodes"] == 1 and summary["scenario"] == "left_turn"
    assert sumo_children() == []


def test_traffic_cleared_at_entry_is_gone_from_smarts_physics_too():
    """Double merge, train episode 4: a car close behind the ego at entry is removed. Removed
    through TraCI alone it stayed in SMARTS' physics for one more step and hit the ego at
    step 1 (8 of 50 RDM test episodes); torn down in SMARTS, there is no such collision."""
    b = SmartsBackend(get_scenario("double_merge"), "train")
    try:
        b.reset(4)
        social = b._env.smarts.vehicle_index.social_vehicle_ids()
        ego = np.asarray(b._obs.ego_vehicle_state.position[:2])
        near = [v for v in social
                if np.hypot(*(np.asarray(b._env.smarts.vehicle_index.vehicle_position(v)[:2]) - ego)) < 8.0]
        assert near == []
        for _ in range(3):
            b.act(10.0, 0)
            b.step()
            assert not b.ego_collided(), b._obs.events.collisions
    finally:
        b.close()
    assert sumo_children() == []


def test_traffic_ignores_junction_foes_with_its_foe_probability():
    """Every traffic vType carries jmIgnoreJunctionFoeProb = its jmIgnoreFoeProb: without it
    SUMO traffic with right of way brakes for any ego already in the junction."""
    import xml.etree.ElementTree as ET

    from scenerep.backends.smarts import scenarios

    root = scenarios.ensure_built(get_scenario("left_turn"))
    files = sorted((root / "build" / "traffic").glob("*.rou.xml"))
    assert files, "no route files built"
    vtypes = [v for f in files for v in ET.parse(f).getroot().iter("vType")]
    assert vtypes
    probs = [float(v.get("jmIgnoreJunctionFoeProb")) for v in vtypes]
    assert probs == [float(v.get("jmIgnoreFoeProb")) for v in vtypes]
    assert 0.0 <= min(probs) < max(probs) <= 1.0


def test_pair_ego_ignoring_marks_each_car_once_with_its_types_probability(tmp_path):
    """`ego_ignoring="pair"`: a car ignores the ego (SUMO's junctionModel.ignoreIDs = the
    ego's id) with its type's jmIgnoreFoeProb, drawn once per car and the same on every
    build; `step` keeps the build key of the scenarios built before the option existed."""
    import xml.etree.ElementTree as ET

    from scenerep.backends.smarts import scenarios

    cars = "".join(f'<vehicle id="{t}-{i}" type="{t}" depart="{i}"><route edges="a b"/></vehicle>'
                   for t in ("never", "half", "always") for i in range(400))
    xml = ('<routes><vType id="never" jmIgnoreFoeProb="0.0"/><vType id="half" jmIgnoreFoeProb="0.5"/>'
           f'<vType id="always" jmIgnoreFoeProb="1.0"/>{cars}</routes>')
    files = [tmp_path / "a.rou.xml", tmp_path / "b.rou.xml"]
    for f in files:
        f.write_text(xml)
        assert scenarios.mark_ego_ignoring(f, seed=20_000)[0] == 1200
    assert files[0].read_text() == files[1].read_text()  # seeded by the variant and the car's id

    def ignoring(vehicle) -> bool:
        params = [(p.get("key"), p.get("value")) for p in vehicle.iter("param")]
        assert len(params) <= 1
        return params == [("junctionModel.ignoreIDs", "ego")]  # the ego's id in SUMO

    marked: dict[str, list[bool]] = {}
    for v in ET.parse(files[0]).getroot().iter("vehicle"):
        marked.setdefault(v.get("type"), []).append(ignoring(v))
        assert v.find("route") is not None  # the car's own route stays
    assert not any(marked["never"]) and all(marked["always"])
    assert 0.4 < np.mean(marked["half"]) < 0.6

    spec = get_scenario("left_turn")
    assert scenarios.build_key(spec, 1.0) == scenarios.build_key(spec, 1.0, "step")
    assert scenarios.build_key(spec, 1.0, "pair") != scenarios.build_key(spec, 1.0)
    with pytest.raises(ValueError, match="unknown ego_ignoring 'once'; valid: step, pair"):
        scenarios.build_key(spec, 1.0, "once")


def test_only_the_smarts_backend_has_ego_ignoring():
    from scenerep.backends import make_backend

    with pytest.raises(ValueError, match="ego_ignoring"):
        make_backend("highway", get_scenario("left_turn"), "test", ego_ignoring="pair")


def test_the_cli_gives_ego_ignoring_to_the_backend_only_when_set():
    import argparse

    from scenerep.cli.options import add_traffic_arguments, backend_kwargs_from_args

    parser = argparse.ArgumentParser()
    add_traffic_arguments(parser)
    assert backend_kwargs_from_args(parser.parse_args(["--ego-ignoring", "pair"])) == {"ego_ignoring": "pair"}
    assert backend_kwargs_from_args(parser.parse_args([])) == {}  # the default's runs record nothing new


def test_pair_ego_ignoring_reaches_sumo_for_the_egos_twin(tmp_path):
    """In SUMO the ego's twin has the id the built parameter names, and the cars drawn to
    ignore it carry that parameter (SUMO gives the twin a type of its own, so the build
    names its id, not its type)."""
    from scenerep.backends.smarts import EGO

    b = SmartsBackend(get_scenario("left_turn"), "test", ego_ignoring="pair", cache_dir=str(tmp_path / "cache"))
    try:
        b.reset(seed=1)
        for _ in range(20):
            b.act(5.0, 0)
            b.step()
        conn = b._env.smarts.traffic_sims[0]._traci_conn
        cars = [v for v in conn.vehicle.getIDList() if v != EGO]
        assert EGO in conn.vehicle.getIDList() and conn.vehicle.getTypeID(EGO) != "DEFAULT_VEHTYPE"
        marks = [conn.vehicle.getParameter(v, "junctionModel.ignoreIDs") for v in cars]
        assert set(marks) == {"", EGO}, marks  # some cars ignore the ego, some do not
    finally:
        b.close()
