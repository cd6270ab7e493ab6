"""Decision Transformer baseline: dataset format, windows, model causality, learning,
policy bookkeeping and the dataset collector (end to end on a tiny real run)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from scenerep.agents.dt import DTAgent, DTConfig, DTPolicy
from scenerep.agents.sac import SACConfig
from scenerep.collect import COLLECT_EPISODE_OFFSET, collect_dataset
from scenerep.data.episodes import Episode, EpisodeDataset
from scenerep.models.decision_transformer import DecisionTransformer
from scenerep.registry import make_trainer
from scenerep.scene.spaces import (
    CANDIDATE_ROUTES,
    MOTION_HISTORY,
    MOTION_MASK,
    OBS_KEYS,
    ROUTE_MASK,
    StateConfig,
    observation_space,
)
from scenerep.training.config import TrainConfig

SMALL = StateConfig(n_neighbours=2, history_steps=4, num_routes=2, route_points=3)


def _obs(rng: np.random.Generator, n: int, cfg: StateConfig = SMALL) -> dict[str, np.ndarray]:
    motion = (n, cfg.n_neighbours + 1, cfg.history_steps)
    routes = (n, cfg.n_neighbours + 1, cfg.num_routes, cfg.route_points)
    return {
        MOTION_HISTORY: rng.normal(size=(*motion, 5)).astype(np.float32) * 5,
        MOTION_MASK: (rng.random(motion) < 0.8).astype(np.int8),
        CANDIDATE_ROUTES: rng.normal(size=(*routes, 3)).astype(np.float32) * 5,
        ROUTE_MASK: (rng.random(routes) < 0.8).astype(np.int8),
    }


def _dataset(lengths=(3, 5), rewards=None, seed=0) -> EpisodeDataset:
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    obs = _obs(rng, n)
    obs[MOTION_HISTORY][:, 0, 0, 0] = np.arange(n)  # row id, to check which steps a window holds
    starts = np.concatenate(([0], np.cumsum(lengths)[:-1]))
    r = np.zeros(n, np.float32) if rewards is None else np.asarray(rewards, np.float32)
    return EpisodeDataset(obs, rng.uniform(-1, 1, (n, 2)), r, starts, meta={"scenario": "test", "kept": 2})


def _window(ds: EpisodeDataset, K: int, seed=0):
    return ds.sample_windows(4, K, np.random.default_rng(seed))


# ---------------------------------------------------------------------- dataset
def test_returns_to_go_by_hand():
    ds = _dataset((3, 2), rewards=[0, 0, 1, 0, -1])
    np.testing.assert_allclose(ds.returns_to_go(), [1, 1, 1, -1, -1])
    np.testing.assert_allclose(ds.returns_to_go(0.5), [0.25, 0.5, 1, -0.5, -1])
    assert len(ds) == 2 and ds.num_steps == 5
    eps = list(ds.episodes())
    assert [len(e.rewards) for e in eps] == [3, 2] and eps[1].rewards.tolist() == [0, -1]


def test_save_load_round_trip_and_bad_files(tmp_path):
    ds = _dataset()
    path = ds.save(tmp_path / "d.npz")
    back = EpisodeDataset.load(path)
    for k in OBS_KEYS:
        assert back.obs[k].dtype == ds.obs[k].dtype and np.array_equal(back.obs[k], ds.obs[k])
    assert np.array_equal(back.actions, ds.actions) and np.array_equal(back.rewards, ds.rewards)
    assert np.array_equal(back.episode_starts, ds.episode_starts) and back.meta == ds.meta

    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, x=np.zeros(3))
    text = tmp_path / "text.npz"
    text.write_text("hello")
    npy = tmp_path / "plain.npy"
    np.save(npy, np.zeros(3))
    bad_shape = tmp_path / "bad_shape.npz"
    with np.load(path) as z:
        arrays = {n: z[n] for n in z.files}
    arrays["actions"] = arrays["actions"][:, :1]
    np.savez(bad_shape, **arrays)
    for p in (truncated, foreign, text, npy, bad_shape, tmp_path / "missing.npz"):
        with pytest.raises(ValueError, match="episode dataset"):
            EpisodeDataset.load(p)


def test_empty_dataset_round_trips(tmp_path):
    ds = EpisodeDataset.from_episodes([], {"kept": 0}, obs_space=observation_space(SMALL))
    back = EpisodeDataset.load(ds.save(tmp_path / "e.npz"))
    assert len(back) == 0 and back.num_steps == 0 and back.meta == {"kept": 0}
    with pytest.raises(ValueError):
        back.sample_windows(2, 3, np.random.default_rng(0))


def test_windows_left_padded_and_within_one_episode():
    ds = _dataset((3, 5), rewards=[0, 0, 1, 0, 0, 0, 0, -1])
    rtg, starts = ds.returns_to_go(), [0, 0, 0, 3, 3, 3, 3, 3]
    K = 4
    b = ds.sample_windows(256, K, np.random.default_rng(1))
    assert b.states[MOTION_HISTORY].shape == (256, K, 3, 4, 5) and b.actions.shape == (256, K, 2)
    assert b.rtg.shape == (256, K, 1) and b.timesteps.dtype == torch.int64 and b.mask.shape == (256, K)
    padded = 0
    for i in range(256):
        m = b.mask[i].numpy()
        n_real = int(m.sum())
        assert n_real >= 1 and m.tolist() == [False] * (K - n_real) + [True] * n_real  # left padding
        padded += n_real < K
        rows = b.states[MOTION_HISTORY][i, :, 0, 0, 0].numpy().astype(int)[m]
        assert np.all(np.diff(rows) == 1) and len({starts[r] for r in rows}) == 1  # one episode, in order
        if n_real < K:
            assert rows[0] == starts[rows[0]]  # padded only when the window reaches the episode start
            for k in OBS_KEYS:
                assert not b.states[k][i, ~torch.from_numpy(m)].any()
            assert not b.actions[i, ~torch.from_numpy(m)].any()
        assert b.timesteps[i, m].tolist() == [r - starts[r] for r in rows]
        np.testing.assert_allclose(b.rtg[i, m, 0].numpy(), rtg[rows])
        np.testing.assert_allclose(b.actions[i, m].numpy(), ds.actions[rows])
    assert padded > 0


# ---------------------------------------------------------------------- model
def _model_inputs(B=2, K=5, seed=0):
    rng = np.random.default_rng(seed)
    states = {k: torch.from_numpy(v.reshape(B, K, *v.shape[1:])) for k, v in _obs(rng, B * K).items()}
    return (states, torch.from_numpy(rng.uniform(-1, 1, (B, K, 2)).astype(np.float32)),
            torch.from_numpy(rng.normal(size=(B, K, 1)).astype(np.float32)),
            torch.arange(K).expand(B, K).clone())


@pytest.mark.parametrize("encoder", ["flat", "mst"])
def test_model_is_causal_and_uses_its_own_state(encoder):
    torch.manual_seed(0)
    model = DecisionTransformer(SMALL, embed_dim=32, layers=2, heads=2, state_encoder=encoder).eval()
    states, actions, rtg, ts = _model_inputs()
    t = 2
    with torch.no_grad():
        base = model(states, actions, rtg, ts)
        a2 = actions.clone()
        a2[:, t] = -a2[:, t]  # a_t comes after s_t: no prediction up to t may change
        s2 = {k: v.clone() for k, v in states.items()}
        s2[MOTION_HISTORY][:, t + 1] += 3.0
        r2 = rtg.clone()
        r2[:, t + 1] += 2.0
        for out in (model(states, a2, rtg, ts), model(s2, actions, rtg, ts), model(states, actions, r2, ts)):
            torch.testing.assert_close(out[:, : t + 1], base[:, : t + 1])
        assert not torch.allclose(model(states, a2, rtg, ts)[:, t + 1], base[:, t + 1])
        s3 = {k: v.clone() for k, v in states.items()}
        s3[MOTION_HISTORY][:, t] += 3.0  # the state of step t itself
        out = model(s3, actions, rtg, ts)
        torch.testing.assert_close(out[:, :t], base[:, :t])
        assert (out[:, t] - base[:, t]).abs().max() > 1e-4


def test_padding_does_not_change_real_predictions():
    torch.manual_seed(0)
    model = DecisionTransformer(SMALL, embed_dim=32, layers=2, heads=2).eval()
    states, actions, rtg, ts = _model_inputs(B=1, K=5)
    mask = torch.tensor([[False, False, True, True, True]])
    with torch.no_grad():
        full = model(states, actions, rtg, ts, mask)
        garbage = {k: v.clone() for k, v in states.items()}
        garbage[MOTION_HISTORY][:, :2] = 99.0
        a2, r2 = actions.clone(), rtg.clone()
        a2[:, :2], r2[:, :2] = -a2[:, :2], r2[:, :2] + 5
        other = model(garbage, a2, r2, ts, mask)
        short = model({k: v[:, 2:] for k, v in states.items()}, actions[:, 2:], rtg[:, 2:], ts[:, 2:])
    assert torch.isfinite(full).all()
    torch.testing.assert_close(other[:, 2:], full[:, 2:])
    torch.testing.assert_close(short, full[:, 2:], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("encoder", ["flat", "mst"])
def test_update_learns_action_from_state(encoder):
    """A tiny dataset where a_t = tanh(f(s_t)): 50 updates cut the action MSE."""
    rng = np.random.default_rng(0)
    n = 120
    obs = _obs(rng, n)
    obs[MOTION_MASK][:] = 1
    ego = obs[MOTION_HISTORY][:, 0, -1]
    actions = np.tanh(np.stack((ego[:, 0] / 5, -ego[:, 1] / 5), 1)).astype(np.float32)
    ds = EpisodeDataset(obs, actions, np.zeros(n, np.float32), np.array([0, 30, 70]), {})
    cfg = DTConfig(context=4, embed_dim=32, layers=1, heads=1, dropout=0.0, lr=3e-3, warmup_steps=5,
                   batch_size=16, state_encoder=encoder)
    agent = DTAgent(SMALL, cfg, "cpu", seed=0)
    eval_batch = ds.sample_windows(64, cfg.context, np.random.default_rng(99))

    def eval_loss() -> float:
        with torch.no_grad():
            return float(agent.loss(eval_batch))

    before = eval_loss()
    sample_rng = np.random.default_rng(1)
    for _ in range(50):
        stats = agent.update(ds.sample_windows(cfg.batch_size, cfg.context, sample_rng))
    assert set(stats) == {"loss_action", "grad_norm", "lr"} and stats["lr"] == pytest.approx(3e-3)
    after = eval_loss()
    assert after < 0.6 * before, (before, after)
    assert agent.num_updates == 50


def test_warmup_state_dict_and_nan(tmp_path):
    cfg = DTConfig(context=3, embed_dim=16, layers=1, warmup_steps=4, lr=1e-3)
    agent = DTAgent(SMALL, cfg, "cpu", seed=0)
    ds = _dataset((6, 6))
    lrs = [agent.update(ds.sample_windows(4, 3, np.random.default_rng(i)))["lr"] for i in range(5)]
    np.testing.assert_allclose(lrs, [2.5e-4, 5e-4, 7.5e-4, 1e-3, 1e-3])
    torch.save(agent.state_dict(), tmp_path / "dt.pt")
    back = DTAgent.from_state(torch.load(tmp_path / "dt.pt", weights_only=True))
    w = _window(ds, 3)
    with torch.no_grad():
        agent.model.eval()
        back.model.eval()
        torch.testing.assert_close(back.model(*w[:4], w.mask), agent.model(*w[:4], w.mask))
    assert back.num_updates == 5 and back.scheduler.last_epoch == agent.scheduler.last_epoch
    same_seed = DTAgent(SMALL, cfg, "cpu", seed=0)
    other_seed = DTAgent(SMALL, cfg, "cpu", seed=1)
    p0 = next(DTAgent(SMALL, cfg, "cpu", seed=0).model.parameters())
    assert torch.equal(p0, next(same_seed.model.parameters()))
    assert not torch.equal(p0, next(other_seed.model.parameters()))
    with torch.no_grad():
        next(agent.model.parameters()).fill_(float("nan"))
    from scenerep.agents.common import NonFiniteLossError

    with pytest.raises(NonFiniteLossError, match="loss_action"):
        agent.update(w)
    with pytest.raises(ValueError, match="unknown DTConfig"):
        DTConfig.from_dict({"context": 3, "nosuch": 1})
    assert DTConfig.from_dict(cfg.to_dict()) == cfg
    defaults = DTConfig()
    got = {k: getattr(defaults, k) for k in ("context", "embed_dim", "layers", "heads", "lr", "weight_decay",
                                             "warmup_steps", "batch_size", "target_return", "state_encoder",
                                             "grad_clip", "max_timestep", "dropout")}
    assert got == dict(context=20, embed_dim=128, layers=3, heads=1, lr=1e-4, weight_decay=1e-4,
                       warmup_steps=10_000, batch_size=64, target_return=1.0, state_encoder="flat",
                       grad_clip=0.25, max_timestep=1024, dropout=0.1)


# ---------------------------------------------------------------------- policy
def test_policy_keeps_context_and_return_to_go():
    agent = DTAgent(SMALL, DTConfig(context=3, embed_dim=16, layers=1), "cpu", seed=0)
    calls = []
    real_act = agent.act

    def spy(states, actions, rtg, timesteps):
        calls.append(({k: v.copy() for k, v in states.items()}, actions.copy(), rtg.copy(), timesteps.copy()))
        return real_act(states, actions, rtg, timesteps)

    agent.act = spy
    policy = DTPolicy(agent)
    rng = np.random.default_rng(0)
    obs_seq = [{k: v[0] for k, v in _obs(rng, 1).items()} for _ in range(5)]
    rewards = [None, 0.0, 0.25, 0.0, 0.5]
    taken = []
    for obs, r in zip(obs_seq, rewards):
        info = {} if r is None else {"reward": r}
        a = policy.act(obs, info)
        assert a.shape == (2,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
        taken.append(a)
    assert [len(c[3]) for c in calls] == [1, 2, 3, 3, 3]
    states, actions, rtg, ts = calls[-1]
    assert ts.tolist() == [2, 3, 4]
    np.testing.assert_allclose(rtg, [0.75, 0.75, 0.25])  # 1 - 0.25, then - 0.5
    np.testing.assert_allclose(actions[:2], np.stack(taken[2:4]))
    assert not actions[2].any()  # the current action is a placeholder
    for j, i in enumerate((2, 3, 4)):
        assert np.array_equal(states[MOTION_HISTORY][j], obs_seq[i][MOTION_HISTORY])
    policy.reset()
    policy.act(obs_seq[0], {"reward": 1.0})  # the first step's info carries no reward of ours
    assert calls[-1][3].tolist() == [0] and calls[-1][2].tolist() == [1.0]


# ---------------------------------------------------------------------- collector
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("dt") / "run"
    make_trainer(TrainConfig(agent="mst-no-routes", scenario="overtake", steps=60, frame_skip=3, log_every=20,
                        checkpoint_every=1, overlap=False),
            SACConfig(warmup_steps=20, batch_size=8, buffer_size=200, width=16, heads=2), run,
            progress=False).train()
    return run


def test_collect_with_the_trained_agent(tiny_run, tmp_path):
    out = tmp_path / "data.npz"
    ds = collect_dataset(tiny_run, 5, out=out, max_attempts=2, device="cpu", progress=False)
    m = ds.meta
    assert m["episodes_attempted"] == 2 and m["episodes_kept"] == len(ds) <= 2
    assert m["success_ratio"] == pytest.approx(len(ds) / 2) and sum(m["outcomes"].values()) == 2
    assert m["stochastic"] is True and m["agent"] == "mst-no-routes" and m["scenario"] == "overtake"
    assert m["split"] == "train" and m["source_run"] == str(tiny_run.resolve()) and m["frame_skip"] == 3
    assert m["episode_index_offset"] == COLLECT_EPISODE_OFFSET and "created" in m
    assert "source_git_commit" in m and m["backend_kwargs"] == {}  # the run's traffic settings
    json.dumps(m)
    back = EpisodeDataset.load(out)
    assert back.meta == m and len(back) == len(ds) and back.num_steps == ds.num_steps


def test_an_interrupted_collection_resumes_to_the_same_dataset(tiny_run, tmp_path, monkeypatch):
    """Episodes so far are saved every `save_every` episodes; a resumed collection (the
    action noise is seeded per episode) ends with exactly the uninterrupted one's data."""
    from scenerep import collect as dt

    whole = collect_dataset(tiny_run, 10, out=tmp_path / "whole.npz", max_attempts=4, device="cpu",
                            progress=False, save_every=1)
    assert not (tmp_path / "whole.npz.partial.npz").exists()  # removed once finished
    real, calls = dt.record_episode, []

    def dies_on_the_third(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    out = tmp_path / "cut.npz"
    monkeypatch.setattr(dt, "record_episode", dies_on_the_third)
    with pytest.raises(KeyboardInterrupt):
        collect_dataset(tiny_run, 10, out=out, max_attempts=4, device="cpu", progress=False, save_every=1)
    monkeypatch.setattr(dt, "record_episode", real)
    partial = tmp_path / "cut.npz.partial.npz"
    assert EpisodeDataset.load(partial).meta["episodes_attempted"] == 2
    with pytest.raises(ValueError, match="--resume"):
        collect_dataset(tiny_run, 10, out=out, max_attempts=4, device="cpu", progress=False)
    resumed = collect_dataset(tiny_run, 10, out=out, max_attempts=4, device="cpu", progress=False,
                              resume=True, save_every=1)
    assert resumed.meta["episodes_attempted"] == 4 and resumed.meta["outcomes"] == whole.meta["outcomes"]
    assert resumed.num_steps == whole.num_steps and len(resumed) == len(whole)
    np.testing.assert_array_equal(resumed.actions, whole.actions)
    for k in OBS_KEYS:
        np.testing.assert_array_equal(resumed.obs[k], whole.obs[k])
    assert not partial.exists()


def test_the_source_run_is_recorded_relative_to_the_working_directory(tiny_run, monkeypatch):
    """From the directory above the run (as from a repository's root) the dataset names the
    run relatively, and a partial collection so recorded still resumes."""
    monkeypatch.chdir(tiny_run.parent)
    out = tiny_run.parent / "rel.npz"
    collect_dataset("run", 5, out=out, max_attempts=1, device="cpu", progress=False, save_every=1)
    meta = EpisodeDataset.load(out).meta
    assert meta["source_run"] == "run"
    out.rename(tiny_run.parent / "rel.npz.partial.npz")
    more = collect_dataset(tiny_run, 5, out=out, max_attempts=2, device="cpu", progress=False, resume=True)
    assert more.meta["episodes_attempted"] == 2 and more.meta["source_run"] == "run"


def test_the_last_checkpoint_can_drive_the_collector(tiny_run, tmp_path):
    """`checkpoint='last'` loads the run's end (for a run whose best window tested worse);
    the dataset's record says so, a partial collection from another checkpoint is refused
    on resume, and an unknown checkpoint is an error naming the choices."""
    out = tmp_path / "d.npz"
    ds = collect_dataset(tiny_run, 5, out=out, max_attempts=1, device="cpu", progress=False,
                         checkpoint="last")
    assert ds.meta["source_checkpoint"]["which"] == "last" and ds.meta["source_checkpoint"]["step"] == 60
    # The same data, as if cut short while the best checkpoint drove.
    meta = {**ds.meta, "source_checkpoint": {**ds.meta["source_checkpoint"], "which": "best"}}
    space = observation_space(StateConfig(**ds.meta["state"]))
    EpisodeDataset.from_episodes(list(ds.episodes()), meta, space).save(tmp_path / "d.npz.partial.npz")
    with pytest.raises(ValueError, match=r"\(best checkpoint\).*not .*\(last checkpoint\)"):
        collect_dataset(tiny_run, 5, out=out, max_attempts=2, device="cpu", progress=False, resume=True,
                        checkpoint="last")
    with pytest.raises(ValueError, match="expected one of best, last"):
        collect_dataset(tiny_run, 5, out=None, max_attempts=1, device="cpu", progress=False, checkpoint="first")


def test_a_collection_without_one_success_gives_up(tiny_run, tmp_path):
    """A policy that never reaches the goal (full speed into the slow car ahead) stops after
    `give_up_after` attempts, not `max_attempts`; one that succeeds goes on to what it wants."""
    def crash(obs):
        return np.array([1.0, 0.0], np.float32)

    ds = collect_dataset(tiny_run, 2, out=None, max_attempts=20, give_up_after=3, device="cpu", progress=False,
                         policy_fn=crash)
    assert len(ds) == 0 and ds.meta["episodes_attempted"] == 3 and ds.meta["outcomes"] == {"collision": 3}
    ds = collect_dataset(tiny_run, 2, out=None, max_attempts=20, give_up_after=1, device="cpu", progress=False,
                         policy_fn=lambda obs: np.array([1.0, 1.0], np.float32))  # passes on the left
    assert len(ds) == 2 and ds.meta["episodes_attempted"] == 2


def test_collector_stores_the_states_that_occurred(tiny_run, tmp_path):
    """A scripted policy (full speed, change left: passes the slow car) logs the observation
    it is shown at each step; the dataset must hold exactly those, all distinct."""
    seen = []

    def pass_left(obs):
        seen.append({k: np.array(v) for k, v in obs.items()})
        return np.array([1.0, 1.0], np.float32)

    ds = collect_dataset(tiny_run, 2, out=tmp_path / "d.npz", max_attempts=4, device="cpu", progress=False,
                         policy_fn=pass_left)
    assert len(ds) == 2 and ds.meta["episodes_kept"] == 2 and ds.meta["stochastic"] is False
    assert ds.num_steps == len(seen)  # every attempt succeeded, so every step is stored
    for k in OBS_KEYS:
        np.testing.assert_array_equal(ds.obs[k], np.stack([s[k] for s in seen]))
    mh = ds.obs[MOTION_HISTORY]
    for ep_start, ep_len in zip(ds.episode_starts, ds.episode_lengths):
        assert ep_len > 2
        ep = mh[ep_start: ep_start + ep_len]
        assert all(not np.array_equal(ep[i], ep[i + 1]) for i in range(ep_len - 1))
    assert np.all(ds.actions == 1.0)
    rtg = ds.returns_to_go()
    np.testing.assert_allclose(rtg, 1.0)  # sparse terminal +1 on every kept episode
    assert all(e.rewards[-1] == 1.0 and not e.rewards[:-1].any() for e in ds.episodes())
    assert isinstance(next(ds.episodes()), Episode)
