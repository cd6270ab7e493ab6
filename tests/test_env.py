"""The scenarios as gymnasium environments: API, determinism, frames, outcomes, actions."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import scenerep  # noqa: F401  (registers the ids)
from scenerep.envs.action import decode_action, encode_action
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.scenarios.catalog import PAPER_SCENARIOS, SCENARIOS, get_scenario
from scenerep.scene.spaces import MOTION_HISTORY, MOTION_MASK

IDS = [SCENARIOS[n].gym_id for n in PAPER_SCENARIOS]


@pytest.mark.parametrize("gym_id", IDS)
def test_check_env_every_id(gym_id):
    env = gym.make(gym_id, split="test")
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_ids_take_state_sizes_and_split():
    env = gym.make("scenerep/RoundaboutA-v0", split="test", n_neighbours=3, history_steps=4)
    obs, _ = env.reset(seed=0)
    assert obs[MOTION_HISTORY].shape == (4, 4, 5)
    assert env.unwrapped.split == "test"


def _rollout(env, seed, n=40):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    out = [obs[MOTION_HISTORY].copy()]
    for _ in range(n):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        out.append(obs[MOTION_HISTORY].copy())
        if term or trunc:
            break
    return np.stack(out)


def test_seeded_determinism_and_distinct_episodes():
    env = ScenarioEnv("left_turn")
    a, b = _rollout(env, 3), _rollout(env, 3)
    np.testing.assert_array_equal(a, b)
    c = _rollout(ScenarioEnv("left_turn"), 3)  # a fresh process-level object too
    np.testing.assert_array_equal(a, c)
    d = _rollout(env, 4)
    assert a.shape != d.shape or not np.array_equal(a, d)


def test_splits_never_share_seeds():
    spec = get_scenario("left_turn")
    train = {spec.episode_seed("train", i) for i in range(1000)}
    test = {spec.episode_seed("test", i) for i in range(1000)}
    assert not train & test
    with pytest.raises(ValueError, match="valid splits"):
        spec.episode_seed("val", 0)


def test_render_rgb_array_is_the_scene_renderers_frame():
    """`render()` draws with the project's scene renderer: a frame of its size on its
    static road layer; the frame changes as the traffic moves; without reset it refuses."""
    env = ScenarioEnv("roundabout_a", render_mode="rgb_array")
    with pytest.raises(RuntimeError, match="before reset"):
        env.render()
    env.reset(seed=0)
    first = env.render()
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3
    assert first.shape[:2] == env._renderer.shape and first.std() > 0
    for _ in range(5):
        env.step(np.array([1.0, 0.0], np.float32))
    later = env.render()
    assert later.shape == first.shape and not np.array_equal(later, first)
    assert ScenarioEnv("roundabout_a").render() is None  # no render_mode: nothing drawn


def test_vector_env():
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("scenerep/DoubleMerge-v0") for _ in range(2)])
    obs, _ = envs.reset(seed=[0, 1])
    assert obs[MOTION_HISTORY].shape[0] == 2
    obs, r, term, trunc, info = envs.step(np.zeros((2, 2), np.float32))
    assert r.shape == (2,)
    envs.close()


def test_action_decoding_bins_and_errors():
    assert decode_action(np.array([-1.0, 0.0])) == (0.0, 0)
    assert decode_action(np.array([1.0, 0.9])) == (10.0, 1)
    assert decode_action(np.array([0.0, -0.5])) == (5.0, -1)
    assert decode_action(np.array([0.0, 1 / 3]))[1] == 0
    for speed, lane in [(0.0, -1), (7.5, 0), (10.0, 1)]:
        assert decode_action(encode_action(speed, lane)) == pytest.approx((speed, lane))
    with pytest.raises(ValueError, match="NaN"):
        decode_action(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="out of range"):
        decode_action(np.array([1.5, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        decode_action(np.array([0.0]))


def test_unknown_names_list_valid_choices():
    with pytest.raises(ValueError, match="valid scenarios: left_turn"):
        ScenarioEnv("left_trun")
    with pytest.raises(ValueError, match="valid backends: highway"):
        ScenarioEnv("left_turn", backend="carla")


def _drive(env, policy, seed=0):
    obs, info = env.reset(seed=seed)
    while True:
        obs, r, term, trunc, info = env.step(policy(info))
        if term or trunc:
            return r, term, trunc, info


def test_outcome_collision():
    env = ScenarioEnv("overtake")  # full speed into the slow car ahead
    r, term, trunc, info = _drive(env, lambda info: np.array([1.0, 0.0], np.float32))
    assert info["outcome"] == "collision" and r == -1.0 and term and not trunc


def test_outcome_success_after_overtaking():
    env = ScenarioEnv("overtake")
    r, term, trunc, info = _drive(env, lambda info: np.array([1.0, 1.0 if info["sim_steps"] < 25 else 0.0], np.float32))
    assert info["outcome"] == "success" and r == 1.0 and term
    assert info["completion_time_s"] == pytest.approx(info["sim_steps"] * 0.1)


def test_outcome_wrong_exit_is_off_route():
    # Empty double merge: staying in the left lane leads onto the wrong (left) exit.
    env = ScenarioEnv("double_merge", backend_kwargs={"flow_scale": 0.0})
    r, term, trunc, info = _drive(env, lambda info: np.array([0.6, 0.0], np.float32))
    assert info["outcome"] == "off_route" and r == -1.0 and term


def test_outcome_success_double_merge_after_lane_change():
    env = ScenarioEnv("double_merge", backend_kwargs={"flow_scale": 0.0})
    r, term, trunc, info = _drive(env, lambda info: np.array([0.6, -1.0], np.float32))
    assert info["outcome"] == "success" and r == 1.0


def test_outcome_timeout_truncates():
    env = ScenarioEnv("roundabout_a", backend_kwargs={"flow_scale": 0.0})
    r, term, trunc, info = _drive(env, lambda info: np.array([-1.0, 0.0], np.float32))
    assert info["outcome"] == "timeout" and trunc and not term and r == 0.0
    assert info["sim_steps"] == get_scenario("roundabout_a").max_steps


@pytest.mark.parametrize("name", ["roundabout_a", "roundabout_b", "roundabout_c", "left_turn"])
def test_each_paper_scenario_is_reachable_without_traffic(name):
    env = ScenarioEnv(name, backend_kwargs={"flow_scale": 0.0})
    from scenerep.registry import make_rule_based

    pol = make_rule_based("rdm", env)
    obs, info = env.reset(seed=0)
    pol.reset()
    while True:
        obs, r, term, trunc, info = env.step(pol.act(obs, info))
        if term or trunc:
            break
    assert info["outcome"] == "success", info


def test_frame_skip_counts_simulation_steps():
    env = ScenarioEnv("roundabout_a", frame_skip=3)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.0, 0.0], np.float32))
    assert info["sim_steps"] == 3


def test_ego_row_valid_and_car_on_left_at_positive_y():
    """A vehicle on the ego's left (next lane, same direction) is at y > 0 in the ego frame."""
    env = ScenarioEnv("overtake")
    env.reset(seed=0)
    backend = env.backend
    from scenerep.backends.highway.traffic import TrafficVehicle

    ego = backend.ego
    left_lane = ego.side_lanes[ego.lane_index][0]
    lane = backend.layout.network.get_lane(left_lane)
    s, _ = lane.local_coordinates(ego.position)
    v = TrafficVehicle(backend.road, lane.position(s + 2.0, 0.0), lane.heading_at(s), ego.speed,
                       target_lane_index=left_lane, enable_lane_change=False)
    v.cruise_speed = ego.speed
    backend.road.vehicles.append(v)
    obs, *_ = env.step(np.array([0.0, 0.0], np.float32))
    hist, mask = obs[MOTION_HISTORY], obs[MOTION_MASK]
    assert mask[0, -1] == 1
    rows = [i for i in range(1, hist.shape[0]) if mask[i, -1]]
    lateral = [hist[i, -1, 1] for i in rows]
    assert any(2.0 < y < 4.5 for y in lateral), lateral
