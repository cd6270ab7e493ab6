"""Training runs end to end: every preset, run-folder outputs, resume exactness, safety."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from scenerep.agents.rule_based import map_driver
from scenerep.agents.sac import SACConfig
from scenerep.cli import main
from scenerep.envs.scenario_env import ScenarioEnv
from scenerep.registry import PRESETS, make_trainer
from scenerep.runs import load_agent
from scenerep.training import trainer as trainer_module
from scenerep.training.checkpoint import CheckpointError
from scenerep.training.config import TrainConfig
from scenerep.training.trainer import EPISODES_PER_SEED, obs_digest

TINY = dict(warmup_steps=40, batch_size=8, buffer_size=600)


def _train(tmp_path, name="run", steps=120, agent="scenerep", **kw):
    cfg = TrainConfig(agent=agent, scenario="overtake", steps=steps, seed=kw.pop("seed", 0), log_every=40,
                      checkpoint_every=1, threads=1, **kw)
    trainer = make_trainer(cfg, SACConfig(**TINY), tmp_path / name, progress=False)
    return trainer, trainer.train()


@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_trains_and_writes_a_run(tmp_path, preset):
    """Every SAC-family agent (Scene-Rep, ablations, SAC-LSTM, DrQ) trains and writes a run."""
    trainer, c = _train(tmp_path, agent=preset)
    run = tmp_path / "run"
    assert c.step == 120
    config = json.loads((run / "config.json").read_text())
    assert config["train"]["agent"] == preset and config["agent"]["warmup_steps"] == 40
    rows = list(csv.DictReader(open(run / "progress.csv")))
    assert [int(r["step"]) for r in rows] == [40, 80, 120]
    assert np.isfinite(float(rows[-1]["loss_critic"]))  # updates really happened
    has_slt = PRESETS[preset]["use_slt"]
    assert has_slt == np.isfinite(float(rows[-1]["loss_slt"]))
    assert float(rows[-1]["latent_std"]) > 0.0  # the collapse diagnostic is logged, and no collapse yet
    assert has_slt == (rows[-1]["slt_z_std"] not in ("", "nan"))  # target spread: only with an SLT
    if has_slt:
        assert float(rows[-1]["slt_z_std"]) > 0.0
    assert (run / "checkpoints" / "last" / "agent.pt").exists()
    assert any((run / "tensorboard").iterdir())


def test_resume_is_exact(tmp_path):
    """A run killed right after a checkpoint and resumed ends with the parameters of an
    uninterrupted run (one torch thread, CPU)."""
    torch.set_num_threads(1)
    _, full = _train(tmp_path, "full", steps=260)
    cfg = TrainConfig(agent="scenerep", scenario="overtake", steps=260, seed=0, log_every=40,
                      checkpoint_every=1, threads=1)
    first = make_trainer(cfg, SACConfig(**TINY), tmp_path / "cut", progress=False)
    c = first.train(stop_after_episodes=2)
    assert c.episodes == 2 and 40 < c.step < 260  # killed mid-run, after learning started
    del first
    config_path = tmp_path / "cut" / "config.json"
    started = json.loads(config_path.read_text())
    assert "resumes" not in started
    config_path.write_text(json.dumps({**started, "git_commit": "0ld5tart"}))  # as if started at older code
    second = make_trainer(cfg, SACConfig(**TINY), tmp_path / "cut", resume=True, progress=False)
    assert second.counters.step == c.step
    resumed_cfg = json.loads(config_path.read_text())  # where it started, and each resume's step and code
    assert resumed_cfg["git_commit"] == "0ld5tart"
    assert resumed_cfg["resumes"] == [{"step": c.step, "git_commit": started["git_commit"]}]
    resumed = second.train()
    assert resumed.step == full.step == 260 and resumed.outcomes == full.outcomes
    a, _ = load_agent(tmp_path / "full", "last", "cpu")
    b, _ = load_agent(tmp_path / "cut", "last", "cpu")
    for (name, p), q in zip(a.encoder.named_parameters(), b.encoder.parameters()):
        assert torch.equal(p, q), name
    for p, q in zip(a.actor.parameters(), b.actor.parameters()):
        assert torch.equal(p, q)
    assert torch.equal(a.log_alpha, b.log_alpha)


def test_resume_drops_rows_after_the_checkpoint_and_keeps_old_columns(tmp_path):
    """progress.csv after a resume has each step once, in order, in the columns the run
    began with (here: a run begun by code that did not log `latent_std`)."""
    torch.set_num_threads(1)
    cfg = TrainConfig(agent="mst", scenario="overtake", steps=200, seed=0, log_every=40,
                      checkpoint_every=1, threads=1)
    c = make_trainer(cfg, SACConfig(**TINY), tmp_path / "cut", progress=False).train(stop_after_episodes=2)
    path = tmp_path / "cut" / "progress.csv"
    rows = list(csv.DictReader(path.read_text().splitlines()))
    old_fields = [k for k in rows[0] if k != "latent_std"]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, old_fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
        w.writerow({**rows[-1], "step": str(c.step + 1)})  # logged after the checkpoint, before the kill
    make_trainer(cfg, SACConfig(**TINY), tmp_path / "cut", resume=True, progress=False).train()
    lines = path.read_text().splitlines()
    header = next(csv.reader(lines))
    steps = [int(r["step"]) for r in csv.DictReader(lines)]
    assert header == old_fields
    assert steps == list(range(40, 201, 40))


def test_seeded_runs_are_identical_and_seeds_differ(tmp_path):
    torch.set_num_threads(1)
    _train(tmp_path, "a", steps=80)
    _train(tmp_path, "b", steps=80)
    _train(tmp_path, "c", steps=80, seed=1)
    a, b, c = (load_agent(tmp_path / n, "last", "cpu")[0] for n in "abc")
    pa, pb, pc = (torch.cat([p.flatten() for p in x.critic.parameters()]) for x in (a, b, c))
    assert torch.equal(pa, pb) and not torch.equal(pa, pc)


def test_existing_run_needs_resume_and_corrupt_checkpoint_is_refused(tmp_path):
    _train(tmp_path, steps=60)
    with pytest.raises(ValueError, match="--resume"):
        _train(tmp_path, steps=60)
    agent_pt = tmp_path / "run" / "checkpoints" / "last" / "agent.pt"
    agent_pt.write_bytes(agent_pt.read_bytes()[:1000])  # truncated
    with pytest.raises(CheckpointError):
        load_agent(tmp_path / "run", "last", "cpu")


def test_nan_loss_stops_the_run_naming_step_and_loss(tmp_path):
    cfg = TrainConfig(agent="mst", scenario="overtake", steps=100, seed=0, checkpoint_every=1, threads=1)
    trainer = make_trainer(cfg, SACConfig(**TINY), tmp_path / "nan", progress=False)
    with torch.no_grad():
        next(trainer.agent.critic.parameters()).fill_(float("nan"))
    with pytest.raises(RuntimeError, match=r"agent step \d+.*loss_critic"):
        trainer.train()


def test_cli_train_evaluate_and_errors(tmp_path, capsys):
    run = tmp_path / "cli"
    assert main(["train", "--agent", "mst", "--scenario", "overtake", "--steps", "60", "--warmup-steps", "30",
                 "--batch-size", "8", "--buffer-size", "300", "--out", str(run), "--log-every", "30",
                 "--frame-skip", "2", "--flow-scale", "0.5", "--junctions", "straight"]) == 0
    assert main(["evaluate", "--run", str(run), "--checkpoint", "last", "--episodes", "2", "--out",
                 str(tmp_path / "ev")]) == 0
    summary = json.loads((tmp_path / "ev" / "eval.json").read_text())
    assert summary["agent"] == "mst" and summary["scenario"] == "overtake" and summary["episodes"] == 2
    # evaluated on the env the run trained on: its frame skip and its traffic settings
    assert summary["env"]["frame_skip"] == 2
    assert summary["env"]["backend_kwargs"] == {"flow_scale": 0.5, "junctions": "straight"}
    # which run, seed and checkpoint it evaluated, for tables over seeds
    assert summary["run"]["seed"] == 0 and summary["run"]["checkpoint"]["which"] == "last"
    assert summary["run"]["checkpoint"]["step"] == 60 and summary["run"]["settings"]["frame_skip"] == 2
    # an option given to evaluate overrides the run's setting
    assert main(["evaluate", "--run", str(run), "--checkpoint", "last", "--episodes", "1", "--junctions", "route",
                 "--out", str(tmp_path / "ev2")]) == 0
    again = json.loads((tmp_path / "ev2" / "eval.json").read_text())
    assert again["env"]["backend_kwargs"] == {"flow_scale": 0.5, "junctions": "route"}
    assert main(["evaluate", "--run", str(run), "--n-neighbours", "8"]) == 2  # the model fixes the state
    # a rule-based driver can be given a wider view and other traffic
    assert main(["evaluate", "--agent", "careful", "--scenario", "overtake", "--episodes", "1", "--n-neighbours", "8",
                 "--flow-scale", "0.5", "--out", str(tmp_path / "ev3")]) == 0
    wide = json.loads((tmp_path / "ev3" / "eval.json").read_text())["env"]
    assert wide["state"]["n_neighbours"] == 8 and wide["backend_kwargs"] == {"flow_scale": 0.5}
    assert main(["train", "--agent", "mst", "--steps", "80", "--out", str(run), "--resume"]) == 0
    assert json.loads((run / "config.json").read_text())["train"]["steps"] == 80
    with pytest.raises(SystemExit):
        main(["evaluate", "--agent", "nosuch"])
    assert "valid agents: random, rdm, careful" in capsys.readouterr().err


def test_best_checkpoint_ignores_random_warm_up_episodes(tmp_path):
    """Warm-up actions are random: a window of lucky warm-up episodes must not crown the
    untrained network as `best` (it did on SMARTS' left turn: 80% by luck, 0% at test)."""
    cfg = TrainConfig(agent="mst", scenario="overtake", steps=200, seed=0, log_every=40, checkpoint_every=1,
                      threads=1, overlap=False)
    trainer = make_trainer(cfg, SACConfig(**{**TINY, "warmup_steps": 10_000}), tmp_path / "w", progress=False)
    c = trainer.train()
    assert c.episodes > 0 and c.policy_episodes == 0  # every episode began in the warm-up
    best = tmp_path / "w" / "checkpoints" / "best"
    c.outcomes = ["success"] * 20  # a perfect window of warm-up episodes
    trainer._maybe_save_best()
    assert not best.exists()
    c.policy_episodes = 20  # the same window, driven by the policy
    trainer._maybe_save_best()
    assert (best / "agent.pt").exists() and c.best_success == 1.0


def test_simulator_worker_ends_quietly_when_the_trainer_is_gone():
    """A killed trainer closes its end of the pipe: the worker must return, not raise
    (it used to print an EOFError / ConnectionResetError traceback on every kill)."""
    import multiprocessing as mp

    from scenerep.training.env_process import _worker

    trainer_end, worker_end = mp.Pipe()
    trainer_end.close()
    assert _worker(worker_end, {"scenario": "left_turn"}) is None
    trainer_end, worker_end = mp.Pipe()  # gone after asking: the reply cannot be sent
    trainer_end.send(("describe", ()))
    trainer_end.close()
    assert _worker(worker_end, {"scenario": "left_turn"}) is None


@pytest.mark.parametrize("every, mode, updates, batch", [(1, "batch", 80, 8), (4, "batch", 20, 32),
                                                         (4, "gradient_steps", 80, 8)])
def test_update_every_sets_how_many_updates_on_how_large_batches(tmp_path, every, mode, updates, batch):
    """The speed option `update_every` K: every K-th step after the warm-up, one update on
    a K-times batch, or K updates; K = 1 is one update per step (Algorithm 1)."""
    cfg = TrainConfig(agent="mst", scenario="overtake", steps=120, seed=0, log_every=40, checkpoint_every=1,
                      threads=1, overlap=False)
    trainer = make_trainer(cfg, SACConfig(**TINY, update_every=every, update_every_mode=mode), tmp_path / "run",
                           progress=False)
    sizes, update = [], trainer.agent.update

    def recording_update(b):
        sizes.append(b.action.shape[0])
        return update(b)

    trainer.agent.update = recording_update
    trainer.train()
    assert trainer.agent.num_updates == updates and set(sizes) == {batch}
    with pytest.raises(ValueError, match="update_every_mode"):
        SACConfig(update_every_mode="sometimes")


@pytest.mark.parametrize("policy", ["rdm", "mixed"])
def test_warm_up_driver_drives_the_warm_up_and_the_policy_takes_over(tmp_path, policy):
    """`warmup_policy` rdm stores the RDM driver's actions (those it takes on the same
    episodes in a separate env) for the warm-up steps, through the simulator worker;
    `mixed` only on even-numbered episodes; the learned policy acts after the warm-up."""
    warmup = 250  # RDM drives overtake's first episode to its 150-step limit
    cfg = TrainConfig(agent="mst", scenario="overtake", steps=300, seed=1, log_every=50, checkpoint_every=1,
                      threads=1)
    trainer = make_trainer(cfg, SACConfig(**{**TINY, "warmup_steps": warmup, "warmup_policy": policy}),
                           tmp_path / "w", progress=False)
    trainer.train()
    buf = trainer.learner.buffer
    rows = np.flatnonzero(buf.is_transition)
    rows = rows[np.lexsort((buf.step[rows], buf.episode[rows]))]
    env = ScenarioEnv(scenario="overtake", split="train", frame_skip=1)
    driver_steps = policy_steps = 0
    try:
        for episode in np.unique(buf.episode[rows]):
            ep_rows = rows[buf.episode[rows] == episode]
            obs, info = env.reset(seed=1 * EPISODES_PER_SEED + int(episode))
            driver = map_driver("rdm", *env.scene_map())
            for row in ep_rows:
                expected = driver.act(obs, info)
                agent_step = int(np.sum(buf.episode[rows] < episode)) + int(buf.step[row])
                driven = agent_step < warmup and (policy == "rdm" or episode % 2 == 0)
                if driven:
                    assert np.array_equal(buf.action[row], expected), (episode, buf.step[row])
                    driver_steps += 1
                elif agent_step >= warmup:
                    policy_steps += 1
                obs, _, term, trunc, info = env.step(buf.action[row])
                if term or trunc:
                    break
    finally:
        env.close()
    assert driver_steps > 20 and policy_steps > 20
    lane = buf.action[rows[:warmup], 1]
    on_bins = np.isclose(lane[:, None], [-2 / 3, 0.0, 2 / 3]).any(1)
    if policy == "rdm":
        assert on_bins.all()  # the driver's lane commands, never a uniform draw
    else:
        assert 0 < on_bins.mean() < 1  # uniform draws on the odd episodes


def test_resume_in_a_driven_warm_up_episode_is_exact(tmp_path, monkeypatch):
    """Stopped in an episode the RDM driver drives (episode 1 of seed 0 on the left turn,
    where it commits to the turn at agent steps 55-59), a run resumes, its new driver sees
    the replayed states again, so it is in the state it was in, and the run ends as the
    uninterrupted one."""
    torch.set_num_threads(1)
    seen: dict[str, list[list[str]]] = {}

    def recording(run: str):
        def make(name, lane_graph, mission):
            driver, states = map_driver(name, lane_graph, mission), []
            seen.setdefault(run, []).append(states)
            act = driver.act
            driver.act = lambda obs, info: (states.append(obs_digest(obs)), act(obs, info))[1]
            return driver
        return make

    cfg = TrainConfig(agent="mst", scenario="left_turn", steps=110, seed=0, frame_skip=3, log_every=10,
                      checkpoint_every=1000, threads=1)
    agent_cfg = {**TINY, "warmup_steps": 90, "warmup_policy": "rdm"}
    monkeypatch.setattr(trainer_module, "map_driver", recording("full"))
    make_trainer(cfg, SACConfig(**agent_cfg), tmp_path / "full", progress=False).train()
    monkeypatch.setattr(trainer_module, "map_driver", recording("cut"))
    first = make_trainer(cfg, SACConfig(**agent_cfg), tmp_path / "cut", progress=False)
    c = first.train(stop_at_step=57)
    assert c.step == 57 and c.episodes == 1 and c.partial_episode is not None  # in episode 1
    del first
    resumed = make_trainer(cfg, SACConfig(**agent_cfg), tmp_path / "cut", resume=True, progress=False)
    assert resumed.train().step == 110
    full, cut = seen["full"], seen["cut"]
    assert len(cut) == len(full) + 1  # episode 1 had two drivers: before the stop and after it
    assert cut[2] == full[1] and cut[1] == full[1][:len(cut[1])]  # the second saw all of episode 1
    a, _ = load_agent(tmp_path / "full", "last", "cpu")
    b, _ = load_agent(tmp_path / "cut", "last", "cpu")
    for (name, p), q in zip(a.encoder.named_parameters(), b.encoder.parameters()):
        assert torch.equal(p, q), name
    rows_a = [r.split(",")[:4] for r in (tmp_path / "full" / "progress.csv").read_text().splitlines()]
    rows_b = [r.split(",")[:4] for r in (tmp_path / "cut" / "progress.csv").read_text().splitlines()]
    assert rows_a == rows_b


def test_warm_up_policy_choices_are_checked():
    with pytest.raises(ValueError, match="warmup_policy.*uniform.*rdm.*mixed"):
        SACConfig(warmup_policy="careful")


def test_an_slt_preset_at_horizon_zero_trains_exactly_as_mst(tmp_path):
    """T_G 0 of the T_G sweep is its no-SLT point: `scenerep-authors` at slt_horizon 0 trains
    the very parameters `mst` trains on the same settings, which is why the report may plot
    such `mst` runs at T_G 0 (`analysis.report`, `registry.without_slt`)."""
    torch.set_num_threads(1)
    for name, agent, horizon in (("tg0", "scenerep-authors", 0), ("mst", "mst", 3)):
        cfg = TrainConfig(agent=agent, scenario="overtake", steps=100, seed=0, log_every=40, checkpoint_every=1,
                          threads=1)
        agent_cfg = SACConfig(**TINY, augment=False, n_step=2, slt_horizon=horizon, slt_target="momentum",
                              slt_target_augment=False)
        make_trainer(cfg, agent_cfg, tmp_path / name, progress=False).train()
    a, b = (load_agent(tmp_path / n, "last", "cpu")[0] for n in ("tg0", "mst"))
    assert a.slt is None
    for part in ("encoder", "critic", "actor", "target_encoder"):
        sa, sb = getattr(a, part).state_dict(), getattr(b, part).state_dict()
        assert sa.keys() == sb.keys()
        for k in sa:
            assert torch.equal(sa[k], sb[k]), f"{part}.{k}"
    assert torch.equal(a.log_alpha, b.log_alpha)


@pytest.mark.parametrize("timeout, stored", [("truncate", (False, True)), ("terminal", (True, False))])
def test_a_time_out_is_stored_as_a_truncation_or_as_the_authors_terminal_end(tmp_path, timeout, stored):
    """`TrainConfig.timeout`: by default a time-out is a truncation (the learner bootstraps);
    `terminal` stores it as an end worth 0, as the authors' training did. Other steps are untouched."""
    cfg = TrainConfig(agent="mst", scenario="overtake", steps=70, seed=0, frame_skip=5, log_every=40,
                      checkpoint_every=1, threads=1, overlap=False, timeout=timeout)
    trainer = make_trainer(cfg, SACConfig(**{**TINY, "warmup_steps": 10_000}), tmp_path / "run", progress=False)
    trainer.learner.act = lambda obs, step: np.array([-1.0, 0.0], np.float32)  # stand still until the limit
    calls, store = [], trainer.learner.store

    def recording_store(obs, action, reward, next_obs, terminated, truncated):
        calls.append((terminated, truncated))
        return store(obs, action, reward, next_obs, terminated, truncated)

    trainer.learner.store = recording_store
    trainer.train()
    ends = [c for c in calls if any(c)]
    assert len(ends) == 2 and set(ends) == {stored}  # 150 sim steps / 5 = 30 decisions per episode
    buffer = trainer.learner.buffer
    assert int(buffer.terminated.sum()) == (2 if timeout == "terminal" else 0)
    with pytest.raises(ValueError, match="timeout"):
        TrainConfig(timeout="sometimes")
