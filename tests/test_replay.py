"""Replay buffer: windows gathered by index, episode ends masked, no crossing, no T_f copies."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scenerep.bench.learner import random_scene
from scenerep.data.replay import ReplayBatch, ReplayBuffer
from scenerep.scene.spaces import MOTION_HISTORY, MOTION_MASK, OBS_KEYS, StateConfig

CFG = StateConfig(n_neighbours=2, history_steps=3, num_routes=2, route_points=3)
RNG = np.random.default_rng(0)
_BASE = random_scene(RNG, CFG)


def obs_of(episode: int, step: int) -> dict[str, np.ndarray]:
    """A scene whose ego current x encodes (episode, step)."""
    obs = {k: v.copy() for k, v in _BASE.items()}
    obs[MOTION_HISTORY][0, -1, 0] = 1000 * episode + step + 1  # +1: never zero
    obs[MOTION_MASK][0, -1] = 1
    return obs


def marker(obs_batch: dict[str, torch.Tensor]) -> np.ndarray:
    return obs_batch[MOTION_HISTORY][..., 0, -1, 0].numpy()


def add_episode(buf: ReplayBuffer, episode: int, length: int, terminated: bool = True) -> None:
    for t in range(length):
        last = t == length - 1
        buf.add(
            obs_of(episode, t),
            np.array([episode, t], np.float32) / 1000,
            float(t),
            obs_of(episode, t + 1),
            terminated=last and terminated,
            truncated=last and not terminated,
        )


def check_windows(batch: ReplayBatch) -> None:
    """Every valid slot k holds the same episode at step t+k; invalid slots are zero."""
    m = marker(batch.future_obs)  # [B, T_f+1]
    mask = batch.future_mask.numpy()
    start = m[:, 0]
    assert mask[:, 0].all() and mask[:, 1].all()
    for k in range(m.shape[1]):
        assert np.all(m[mask[:, k], k] == start[mask[:, k]] + k)
        assert np.all(m[~mask[:, k], k] == 0)
        for key in OBS_KEYS:
            assert torch.count_nonzero(batch.future_obs[key][~batch.future_mask[:, k], k]) == 0
    assert np.array_equal(marker(batch.next_obs), m[:, 1])
    assert np.array_equal(marker(batch.obs), m[:, 0])
    # Masks are prefix-shaped: once the episode has ended, every later slot is masked.
    assert np.all(np.diff(mask.astype(int), axis=1) <= 0)


def test_window_by_index_and_episode_end():
    buf = ReplayBuffer(CFG, capacity=50, future_horizon=3)
    add_episode(buf, 0, 5, terminated=True)
    add_episode(buf, 1, 4, terminated=False)  # truncated
    assert len(buf) == 9
    b = buf.sample(1, idx=np.array([0]))
    assert marker(b.future_obs).tolist() == [[1, 2, 3, 4]]
    assert b.future_mask.tolist() == [[True, True, True, True]]
    # Last transition of episode 0: s_{t+1} is its final observation, then masked.
    b = buf.sample(1, idx=np.array([4]))
    assert marker(b.future_obs).tolist() == [[5, 6, 0, 0]]
    assert b.future_mask.tolist() == [[True, True, False, False]]
    assert b.done.tolist() == [1.0]
    assert torch.count_nonzero(b.future_action[0, 1:]) == 0  # no action at the final observation
    # Episode 1 starts after the final-observation row (row 6); truncation bootstraps.
    b = buf.sample(2, idx=np.array([6, 9]))
    assert marker(b.obs).tolist() == [1001, 1004]
    assert b.done.tolist() == [0.0, 0.0]
    assert b.future_mask[1].tolist() == [True, True, False, False]
    assert b.future_action[0, :3, 1].numpy() * 1000 == pytest.approx([0, 1, 2])
    check_windows(buf.sample(64))


def test_each_observation_stored_once():
    buf = ReplayBuffer(CFG, capacity=100, future_horizon=5)
    add_episode(buf, 0, 7)
    add_episode(buf, 1, 3)
    rows_used = int((buf.episode >= 0).sum())
    assert rows_used == 7 + 3 + 2  # one row per transition + one final row per episode
    stored = sorted(buf.obs[MOTION_HISTORY][buf.episode >= 0, 0, -1, 0].tolist())
    assert len(stored) == len(set(stored))


def test_never_crosses_episodes_or_the_wrap():
    buf = ReplayBuffer(CFG, capacity=23, future_horizon=4, seed=1)
    rng = np.random.default_rng(2)
    for ep in range(40):
        add_episode(buf, ep, int(rng.integers(1, 9)), terminated=bool(rng.random() < 0.5))
        if len(buf):
            check_windows(buf.sample(32))
    sampled_rows = np.flatnonzero(buf.sampleable())
    b = buf.sample(len(sampled_rows), idx=sampled_rows)
    check_windows(b)
    # The oldest surviving transitions right after the write pointer are still whole.
    assert np.all(b.future_mask.numpy()[:, 1])


def test_long_episode_overwriting_itself():
    buf = ReplayBuffer(CFG, capacity=11, future_horizon=3)
    add_episode(buf, 0, 30, terminated=False)
    b = buf.sample(200)
    check_windows(b)
    # Nothing older than the ring can appear: every sampled step is recent.
    assert marker(b.obs).min() >= 30 - 11


def test_new_episode_detected_without_end_flag():
    buf = ReplayBuffer(CFG, capacity=30, future_horizon=2)
    buf.add(obs_of(0, 0), np.zeros(2), 0.0, obs_of(0, 1), False, False)
    buf.add(obs_of(5, 0), np.zeros(2), 0.0, obs_of(5, 1), False, False)  # a reset without an end flag
    b = buf.sample(2, idx=np.array([0, 2]))
    assert b.future_mask.tolist() == [[True, True, False], [True, True, False]]
    assert buf.truncated[0] and not buf.terminated[0]
    assert marker(b.next_obs).tolist() == [2, 5002]


def test_memory_per_transition_does_not_scale_with_horizon():
    sizes = {tf: ReplayBuffer(CFG, capacity=64, future_horizon=tf) for tf in (0, 3, 10)}
    assert len({b.bytes_per_transition for b in sizes.values()}) == 1
    assert len({b.nbytes for b in sizes.values()}) == 1
    b = sizes[3]
    assert b.nbytes == b.capacity * b.bytes_per_transition
    obs_bytes = sum(v.nbytes for v in _BASE.values())
    assert obs_bytes < b.bytes_per_transition < obs_bytes + 64
    full = ReplayBuffer(StateConfig(), capacity=10, future_horizon=3)
    assert full.bytes_per_transition < 3_000


def test_sample_types_and_shapes():
    buf = ReplayBuffer(CFG, capacity=40, future_horizon=3)
    add_episode(buf, 0, 12)
    b = buf.sample(5)
    assert isinstance(b, ReplayBatch)
    assert b.obs[MOTION_HISTORY].shape == (5, 3, 3, 5)
    assert b.future_obs[MOTION_HISTORY].shape == (5, 4, 3, 3, 5)
    assert b.future_obs[MOTION_MASK].dtype == torch.int8
    assert b.action.shape == (5, 2) and b.future_action.shape == (5, 4, 2)
    assert b.reward.shape == (5,) and b.done.dtype == torch.float32
    assert b.future_mask.dtype == torch.bool
    b0 = ReplayBuffer(CFG, capacity=40, future_horizon=0)
    add_episode(b0, 0, 3)
    s = b0.sample(4)
    assert s.future_obs[MOTION_HISTORY].shape[1] == 1 and s.next_obs[MOTION_HISTORY].shape[0] == 4


def test_save_load_roundtrip(tmp_path):
    buf = ReplayBuffer(CFG, capacity=25, future_horizon=3, seed=3)
    for ep in range(6):
        add_episode(buf, ep, 5, terminated=ep % 2 == 0)
    buf.add(obs_of(9, 0), np.zeros(2), 0.0, obs_of(9, 1), False, False)  # mid-episode
    buf.save(tmp_path / "rb")
    loaded = ReplayBuffer.load(tmp_path / "rb")
    a, b = buf.sample(16), loaded.sample(16)
    for x, y in zip(a, b):
        if x is None:
            assert y is None
        elif isinstance(x, dict):
            assert all(torch.equal(x[k], y[k]) for k in x)
        else:
            assert torch.equal(x, y)
    # Writing continues the pending episode in both.
    for r in (buf, loaded):
        r.add(obs_of(9, 1), np.zeros(2), 0.0, obs_of(9, 2), True, False)
    assert all(np.array_equal(u, v) for u, v in zip(buf._row_arrays().values(), loaded._row_arrays().values()))
    npz = tmp_path / "rb" / "replay.npz"
    npz.write_bytes(npz.read_bytes()[:1000])
    with pytest.raises(ValueError, match="damaged"):
        ReplayBuffer.load(tmp_path / "rb")
    (tmp_path / "rb" / "replay.json").write_text("{}")
    with pytest.raises(ValueError, match="not a"):
        ReplayBuffer.load(tmp_path / "rb")


def test_save_load_roundtrip_with_raster_frames(tmp_path):
    """A buffer of uint8 raster frames (drq) loads back: before, its integer Box could not
    take the unbounded limits and a DrQ run could never be resumed."""
    import gymnasium as gym

    from scenerep.scene.spaces import BEV, observation_space

    space = gym.spaces.Dict({**observation_space(CFG).spaces, BEV: gym.spaces.Box(0, 255, (6, 8, 8), np.uint8)})
    buf = ReplayBuffer(space, capacity=20, future_horizon=0, seed=1)
    rng = np.random.default_rng(1)
    for t in range(8):
        obs = {**obs_of(0, t), BEV: rng.integers(0, 256, (6, 8, 8), dtype=np.uint8)}
        nxt = {**obs_of(0, t + 1), BEV: rng.integers(0, 256, (6, 8, 8), dtype=np.uint8)}
        buf.add(obs, np.zeros(2), 0.0, nxt, t == 7, False)
    buf.save(tmp_path / "rb")
    loaded = ReplayBuffer.load(tmp_path / "rb")
    assert loaded.obs[BEV].dtype == np.uint8
    assert torch.equal(buf.sample(4).obs[BEV], loaded.sample(4).obs[BEV])


def test_nstep_targets_sum_rewards_within_the_episode_and_never_cross_its_end():
    """Hand-computed n-step fields: R = sum_{k<m} gamma^k r_{t+k}, s_{t+m}, done and the
    bootstrap discount gamma^m (or gamma), with m cut at the episode's end."""
    gamma = 0.9
    buf = ReplayBuffer(CFG, capacity=40, future_horizon=0, seed=0)
    add_episode(buf, 0, 5, terminated=True)  # rewards 0, 1, 2, 3, 4 (add_episode: r_t = t)
    add_episode(buf, 1, 3, terminated=False)  # truncated at its end: bootstraps
    rows = {(int(buf.episode[r]), int(buf.step[r])): r for r in np.flatnonzero(buf.sampleable())}
    idx = np.array([rows[(0, 0)], rows[(0, 3)], rows[(0, 4)], rows[(1, 1)]])
    b = buf.sample(4, idx, n_step=3, gamma=gamma)
    expected_R = [0 + 0.9 * 1 + 0.81 * 2, 3 + 0.9 * 4, 4, 1 + 0.9 * 2]
    np.testing.assert_allclose(b.nstep_reward.numpy(), expected_R, rtol=1e-6)
    # s_{t+m}: episode 0 steps 3, 5 (terminal), 5; episode 1 step 3 (its final observation)
    np.testing.assert_array_equal(marker(b.nstep_next_obs), [1000 * 0 + 3 + 1, 5 + 1, 5 + 1, 1000 + 3 + 1])
    np.testing.assert_array_equal(b.nstep_done.numpy(), [0, 1, 1, 0])  # truncation bootstraps
    np.testing.assert_allclose(b.nstep_discount.numpy(), [0.9 ** 3, 0.9 ** 2, 0.9, 0.9 ** 2], rtol=1e-6)
    authors = buf.sample(4, idx, n_step=3, gamma=gamma, bootstrap="gamma")
    np.testing.assert_allclose(authors.nstep_discount.numpy(), [0.9] * 4, rtol=1e-6)
    torch.testing.assert_close(authors.nstep_reward, b.nstep_reward)
    one = buf.sample(4, idx)
    assert one.nstep_reward is None and one.nstep_next_obs is None
    with pytest.raises(ValueError, match="bootstrap"):
        buf.sample(4, idx, n_step=3, bootstrap="gamma_squared")


def test_nstep_targets_stop_at_overwritten_rows():
    """A window reaching rows the ring has overwritten (another episode now) stops there."""
    buf = ReplayBuffer(CFG, capacity=8, future_horizon=0, seed=0)
    add_episode(buf, 0, 6, terminated=True)  # rows 0..6
    add_episode(buf, 1, 3, terminated=True)  # wraps: overwrites the oldest rows
    for r in np.flatnonzero(buf.sampleable()):
        b = buf.sample(1, np.array([r]), n_step=4, gamma=0.5)
        ep, st = int(buf.episode[r]), int(buf.step[r])
        m = round(np.log(b.nstep_discount.item()) / np.log(0.5))
        nxt = int(marker(b.nstep_next_obs)[0]) - 1
        assert nxt == 1000 * ep + st + m  # s_{t+m} of the same episode
