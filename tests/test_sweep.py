"""`scenerep sweep`: specs are checked before anything runs, and a sweep killed mid-way
(its machine gone: every process, Ray's included, SIGKILLed) finishes on a restart, each
unfinished trial resumed from its checkpoint and the finished one not run again."""

from __future__ import annotations

import csv
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scenerep.sweep import (
    done_records,
    dt_source,
    estimate_hours,
    export_name,
    export_trials,
    load_sweep,
    plan,
    run_rate,
    select,
    trial_dir,
    trial_status,
)

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = ROOT / "experiments"

SMOKE = EXPERIMENTS / "smoke.toml"


@pytest.mark.parametrize("spec", sorted(EXPERIMENTS.glob("*.toml")), ids=lambda p: p.name)
def test_shipped_specs_load(spec):
    sweep = load_sweep(spec)
    assert sweep.trials and len({t.id for t in sweep.trials}) == len(sweep.trials)


def test_the_paper_grids():
    table2 = load_sweep(EXPERIMENTS / "table2.toml")
    assert {t.scenario for t in table2.trials} == {"left_turn", "double_merge", "roundabout_a", "roundabout_b",
                                                  "roundabout_c"}
    assert {t.seed for t in table2.trials} == set(range(5))
    assert all(t.train["steps"] == 100_000 for t in table2.trials if t.learned and not t.offline)
    dt = [t for t in table2.trials if t.offline]  # the paper's DT: 500 episodes of the best scenerep or mst run
    assert [(t.scenario, t.seed, t.train["steps"]) for t in dt] == [(s, 0, 2500) for s in sorted(
        {t.scenario for t in table2.trials}, key=[t.scenario for t in table2.trials].index)]
    assert all(t.offline["sources"] == ["scenerep", "mst"] and t.offline["episodes"] == 500 for t in dt)
    tg = load_sweep(EXPERIMENTS / "tg_sweep.toml")
    assert sorted({t.settings["slt_horizon"] for t in tg.trials}) == [0, 3, 5, 10, 20]
    # [train.left_turn] gives the left turn the committed runs' traffic, and only the left turn
    assert {t.scenario: t.train.get("backend_kwargs") for t in tg.trials} == {
        "left_turn": {"junctions": "straight"}, "roundabout_c": None}
    assert all(t.train["steps"] == 100_000 for t in tg.trials)
    assert [t.id for t in select(table2.trials, ["agent=rdm", "scenario=left_turn"])] == ["rdm_left_turn"]
    ppo = select(table2.trials, ["agent=ppo", "scenario=left_turn", "seed=0"])
    assert len(ppo) == 1 and "init_alpha" not in ppo[0].settings  # a SAC setting is not given to PPO
    # one key's values are alternatives, different keys must all hold
    two = select(table2.trials, ["agent=mst", "scenario=left_turn", "seed=0", "seed=2", "agent=ppo"])
    assert sorted(t.id for t in two) == ["mst_left_turn_s0", "mst_left_turn_s2", "ppo_left_turn_s0", "ppo_left_turn_s2"]
    assert select(table2.trials, ["agent=mst", "seed=7"]) == []


@pytest.mark.parametrize("text, match", [
    ("[grid]\nagents=['nope']\nscenarios=['overtake']\nseeds=[0]\n", "unknown agent 'nope'"),
    ("[grid]\nagents=['mst']\nscenarios=['nowhere']\nseeds=[0]\n", "nowhere"),
    ("[grid]\nagents=['mst']\nscenarios=['overtake']\nseeds=[0]\n[settings]\nlearning_rate=1\n", "learning_rate"),
    ("[grid]\nagents=['mst']\nscenarios=['overtake']\nseeds=[0]\n[train]\nstep=5\n", r"\[train\] has no field"),
    ("[grid]\nagents=['mst']\nscenarios=['overtake']\nseeds=[0]\n[gird]\n", "unknown section"),
    ("[grid]\nagents=['dt']\nscenarios=['overtake']\nseeds=[0]\n", r"offline.*\[dt\] section"),
    ("[grid]\nagents=['mst']\nscenarios=['overtake']\nseeds=[0]\n[dt]\nsources=['rdm']\n", "learned agents of"),
    ("[grid]\nagents=['mst']\nscenarios=['overtake']\nseeds=[0]\n[dt]\nsources=['mst']\nepisode=5\n",
     r"\[dt\] has no key\(s\) \['episode'\]"),
    ("[grid]\nagents=['mst']\nscenarios=['overtake']\nseeds=[0]\n[dt]\nsources=['mst']\nsteps=0\n", "steps must be >= 1"),
    ("[grid]\nagents=['mst']\nscenarios=['overtake']\nseeds=[0]\n[settings.dt]\ncontext=5\n", r"needs a \[dt\] section"),
    ("[grid]\nagents=['mst']\nscenarios=['overtake']\nseeds=[0]\n[dt]\nsources=['mst']\n[settings.dt]\nwidth=5\n",
     r"\[settings.dt\] has no field"),
    ("[grid]\nagents=['mst']\nscenarios=['overtake']\nseeds=[0]\n[settings]\nwidth=15\nheads=2\n", "divisible"),
    ("[grid]\nagents=['mst']\nscenarios=['overtake']\n", "seeds must be a non-empty list"),
    ("[grid\n", "not valid TOML"),
    ("[grid]\nagents=['mst']\nscenarios=['overtake']\nseeds=[0]\n[train.left_turn]\nsteps=5\n",
     r"\[train.left_turn\] names no scenario of \[grid\]"),
    ("[grid]\nagents=['mst']\nscenarios=['overtake']\nseeds=[0]\n[train.ppo]\ncompile=true\n",
     r"\[train.ppo\] names no scenario of \[grid\] scenarios \['overtake'\], no agent of \['mst'\]"),
    ("[grid]\nagents=['ppo']\nscenarios=['overtake']\nseeds=[0]\n[train.ppo]\ncompile=true\n",
     r"--compile: agent 'ppo' has no encoders to compile"),
    ("[grid]\nagents=['mst']\nscenarios=['overtake']\nseeds=[0]\n[train.overtake]\nstep=5\n",
     r"\[train.overtake\] has no field"),
    ("[grid]\nagents=['mst']\nscenarios=['overtake']\nseeds=[0]\n[train.overtake]\nseed=5\n",
     r"\[train.overtake\] seed is set by \[grid\]"),
])
def test_bad_specs_fail_before_anything_runs(tmp_path, text, match):
    spec = tmp_path / "bad.toml"
    spec.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_sweep(spec)


def test_dry_run_lists_trials_and_hours(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text(SMOKE.read_text().replace("mst = 60", "mst = 0.1"))
    sweep = load_sweep(spec)
    text = plan(tmp_path / "out", sweep, sweep.trials)
    assert "mst_overtake_s0" in text and "mst_overtake_s1" in text and "new" in text
    assert f"{2 * 300 / 0.1 / 3600:.1f} CPU-hours" in text
    with pytest.raises(ValueError, match="--only"):
        select(sweep.trials, ["colour=red"])


def test_a_variant_can_have_its_own_steps_per_s(tmp_path):
    """A longer SLT horizon costs more per step: `agent/variant` rates price each variant's
    trials, the agent's the rest; a key naming neither is an error."""
    spec = tmp_path / "s.toml"
    head = ("[grid]\nagents=['scenerep']\nscenarios=['overtake']\nseeds=[0]\n[train]\nsteps=3600\n"
            "[[variants]]\nname='short'\nsettings={slt_horizon=1}\n"
            "[[variants]]\nname='long'\nsettings={slt_horizon=5}\n")
    spec.write_text(head + "[estimate]\nsteps_per_s={scenerep=1, 'scenerep/long'=0.5}\n")
    sweep = load_sweep(spec)
    assert "expected: 3.0 CPU-hours" in plan(tmp_path / "out", sweep, sweep.trials)  # 1 h + 2 h
    spec.write_text(head + "[estimate]\nsteps_per_s={'scenerep/lnog'=0.5}\n")
    with pytest.raises(ValueError, match=r"names no agent or agent/variant.*lnog.*valid: scenerep, scenerep/long"):
        load_sweep(spec)


def test_a_scenario_can_cost_more_per_step(tmp_path):
    """`scenario_cost` divides a rate for that scenario's trials (roundabout C steps at about
    half the left turn's rate), and a finished trial's measured rate is scaled back by it
    for the agent's rate; where the sweep's own trials have run on a scenario, their rate
    there prices its other trials, unscaled."""
    spec = tmp_path / "s.toml"
    head = "[grid]\nagents=['mst']\nscenarios=['overtake', 'left_turn']\nseeds=[0, 1]\n[train]\nsteps=3600\n"
    spec.write_text(head + "[estimate]\nsteps_per_s={mst=1}\nscenario_cost={left_turn=2}\n")
    sweep = load_sweep(spec)
    text = plan(tmp_path / "out", sweep, sweep.trials)
    assert "expected: 6.0 CPU-hours" in text and "left_turn x2 per step" in text  # 2 x (1 h + 2 h)
    # seed 0 measured on both: the left turn at 4 steps/s (8 on the rates' scenario), overtake
    # at 2: the agent's rate is their median, 5, but each scenario's trials take their own
    # (no checkpoints, so every trial has all its 3600 steps still to train)
    for scenario, rate in (("overtake", 2), ("left_turn", 4)):
        t = next(t for t in sweep.trials if t.scenario == scenario and t.seed == 0)
        run = tmp_path / "out" / "trials" / t.id / "run"
        run.mkdir(parents=True)
        (run / "progress.csv").write_text(f"step,steps_per_s\n1800,{rate}\n3600,{rate}\n")
    hours, rates, own = estimate_hours(tmp_path / "out", sweep, sweep.trials)
    assert rates["mst"] == 5 and own == {("mst", "overtake"): 2, ("mst", "left_turn"): 4}
    assert hours == pytest.approx(2 * (3600 / 2 + 3600 / 4) / 3600)
    assert "mst on left_turn 4 (its trials); mst on overtake 2 (its trials)" in plan(tmp_path / "out", sweep,
                                                                                     sweep.trials)
    for bad, match in (("{lefturn=2}", r"scenario_cost names no scenario.*lefturn.*valid: left_turn, overtake"),
                       ("{left_turn=0}", "must be > 0")):
        spec.write_text(head + f"[estimate]\nscenario_cost={bad}\n")
        with pytest.raises(ValueError, match=match):
            load_sweep(spec)


def test_a_runs_rate_is_its_steps_over_its_wall_not_its_rows_median(tmp_path):
    """PPO logs fast rollout rows and slow update rows: over the later half of its rows the
    rate is their steps over their wall (here 10 steps/s), not their median row (100). The
    warm-up half does not count; a log without wall_s falls back to the median."""
    rows, step, wall = ["step,steps_per_s,wall_s"], 0, 0.0
    for _ in range(3):  # the warm-up: the simulator's speed
        step, wall = step + 200, wall + 0.4
        rows.append(f"{step},500,{wall}")
    for i in range(9):  # then 600 steps a minute: two rollout rows of 2 s, an update row of 56 s
        seconds = 56.0 if i % 3 == 2 else 2.0
        step, wall = step + 200, wall + seconds
        rows.append(f"{step},{200 / seconds},{wall}")
    (tmp_path / "progress.csv").write_text("\n".join(rows) + "\n")
    later = rows[1 + (len(rows) - 1) // 2:]
    assert statistics.median(float(r.split(",")[1]) for r in later) == 100
    assert run_rate(tmp_path / "progress.csv") == pytest.approx(10)
    (tmp_path / "progress.csv").write_text("step,steps_per_s\n1800,4\n3600,6\n5400,8\n")
    assert run_rate(tmp_path / "progress.csv") == 7  # no wall_s: the median of the later half
    (tmp_path / "progress.csv").write_text("step,steps_per_s,wall_s\n")
    assert run_rate(tmp_path / "progress.csv") is None


def test_a_stopped_sweep_names_its_unfinished_trials(tmp_path):
    """Stopped mid-run, Ray Tune returns without a trial error: the sweep says which trials
    are unfinished and how to resume them, not that a DONE file is missing."""
    sweep = load_sweep(SMOKE)
    first, *rest = sweep.trials
    (tmp_path / "trials" / first.id).mkdir(parents=True)
    (tmp_path / "trials" / first.id / "DONE").write_text('{"trial": "x"}')
    with pytest.raises(RuntimeError, match=rf"{len(rest)} trial\(s\) unfinished \({rest[0].id}.*the same command resumes"):
        done_records(tmp_path, sweep.trials)
    assert done_records(tmp_path, [first]) == [{"trial": "x"}]


def _descendants(pid: int) -> list[int]:
    import psutil  # comes with ray

    try:
        return [p.pid for p in psutil.Process(pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def _rows(run: Path) -> list[dict]:
    with open(run / "progress.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_killed_sweep_resumes_unfinished_trials_and_skips_finished(tmp_path):
    pytest.importorskip("ray")
    spec = SMOKE
    out = tmp_path / "sweep"
    sweep = load_sweep(spec)
    first, second = (trial_dir(out, t) for t in sweep.trials)
    cmd = [sys.executable, "-m", "scenerep.cli", "sweep", str(spec), "--out", str(out), "--max-concurrent", "1"]
    env = {**os.environ, "RAY_DEDUP_LOGS": "0"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    victims: set[int] = set()
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline:  # one trial done, the other part-way with a checkpoint
            victims.update(_descendants(proc.pid))
            done = [d for d in (first, second) if (d / "DONE").exists()]
            running = [d for d in (first, second) if not (d / "DONE").exists()
                       and (d / "run" / "checkpoints" / "last" / "agent.pt").exists()]
            if len(done) == 1 and running and len(_rows(running[0] / "run")) >= 2:
                break
            assert proc.poll() is None, proc.stdout.read().decode()
            time.sleep(0.05)
        else:
            pytest.fail("the sweep did not reach one finished and one part-trained trial in time")
    finally:
        victims.update(_descendants(proc.pid))
        for pid in [proc.pid, *victims]:  # the machine dies: every process of the sweep at once
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        proc.wait()
    finished, cut = done[0], running[0]
    before = (finished / "DONE").read_text(), (finished / "DONE").stat().st_mtime_ns
    finished_rows = _rows(finished / "run")
    time.sleep(1)  # let the killed processes' file handles go

    # Generous: on a machine loaded by a training run, the resumed sweep once took over 300 s.
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert again.returncode == 0, again.stdout + again.stderr
    assert f"[{finished.name}] done already: skipped" in again.stdout
    assert ((finished / "DONE").read_text(), (finished / "DONE").stat().st_mtime_ns) == before
    assert _rows(finished / "run") == finished_rows
    record = json.loads((cut / "DONE").read_text())
    assert record["resumed_from_step"] > 0  # continued from its checkpoint, not from scratch
    steps = [int(r["step"]) for r in _rows(cut / "run")]
    assert steps == list(range(50, 301, 50))  # every row once: nothing repeated or lost
    assert (cut / "eval_test_best" / "eval.json").exists() and (cut / "eval_test_last" / "eval.json").exists()

    # The finished sweep's small files, exported as results/ holds them, load as a run.
    from scenerep.runs import load_agent

    results = tmp_path / "results"
    rows = export_trials(sweep, out, sweep.trials, results)
    assert [status for *_, status in rows] == ["exported", "exported"]
    for trial, (_, folder, _) in zip(sweep.trials, rows):
        assert folder == results / trial.scenario / export_name(sweep, trial)
        files = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
        assert files == ["config.json", "eval_test_best/episodes.csv", "eval_test_best/eval.json",
                         "eval_test_last/episodes.csv", "eval_test_last/eval.json", "policy.pt", "progress.csv"]
        agent, config = load_agent(folder, "last", device="cpu")
        assert config["checkpoint"]["which"] == "last" and config["checkpoint"]["step"] == 300


def test_a_scenario_table_overrides_train_for_that_scenario_only(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text("[grid]\nagents=['mst']\nscenarios=['overtake', 'left_turn']\nseeds=[0]\n"
                    "[train]\nsteps=300\nframe_skip=3\n[train.left_turn]\nsteps=500\n"
                    "backend_kwargs={ junctions = 'straight' }\n")
    trials = {t.scenario: t.train for t in load_sweep(spec).trials}
    assert trials["left_turn"]["steps"] == 500 and trials["left_turn"]["backend_kwargs"] == {"junctions": "straight"}
    assert trials["overtake"]["steps"] == 300 and "backend_kwargs" not in trials["overtake"]
    assert trials["left_turn"]["frame_skip"] == trials["overtake"]["frame_skip"] == 3


def test_an_agent_table_overrides_train_for_that_agent_only(tmp_path):
    """[train.mst] compile = true: the mst trials compile, PPO's (it cannot) and the DT's do not;
    an agent's table goes over its scenario's."""
    spec = tmp_path / "s.toml"
    spec.write_text("[grid]\nagents=['mst', 'ppo']\nscenarios=['overtake', 'left_turn']\nseeds=[0]\n"
                    "[train]\nsteps=300\n[train.left_turn]\nsteps=500\n[train.mst]\ncompile=true\n"
                    "[train.dt]\nthreads=2\n[dt]\nsources=['mst']\nepisodes=5\nsteps=10\n")
    trials = {(t.agent, t.scenario): t.train for t in load_sweep(spec).trials}
    assert trials["mst", "left_turn"]["compile"] and trials["mst", "overtake"]["compile"]
    assert "compile" not in trials["ppo", "left_turn"] and "compile" not in trials["dt", "left_turn"]
    assert trials["mst", "left_turn"]["steps"] == trials["ppo", "left_turn"]["steps"] == 500
    assert trials["dt", "overtake"]["threads"] == 2 and "threads" not in trials["mst", "overtake"]


def _finished_trial(root: Path, trial, text: str) -> None:
    d = trial_dir(root, trial)
    (d / "run" / "checkpoints" / "last").mkdir(parents=True)
    (d / "eval_test_best" / "trajectories").mkdir(parents=True)
    for name in ("config.json", "progress.csv", "policy.pt", "checkpoints/last/agent.pt"):
        (d / "run" / name).write_text(f"{text} {name}")
    for name in ("eval.json", "episodes.csv", "trajectories/0.npz"):
        (d / "eval_test_best" / name).write_text(f"{text} {name}")
    (d / "DONE").write_text("{}")


def test_export_copies_finished_trials_small_files_and_never_overwrites(tmp_path):
    """Only finished trials go; only what is worth committing (no checkpoints or
    trajectories); exporting again changes nothing; a different file of the same name in
    the destination stops the export before anything is copied."""
    sweep = load_sweep(SMOKE)
    first, second = sweep.trials
    root, dest = tmp_path / "sweep", tmp_path / "results"
    _finished_trial(root, first, "one")
    rows = export_trials(sweep, root, sweep.trials, dest)
    assert [(r[0], r[2]) for r in rows] == [(first.id, "exported"), (second.id, "not done")]
    folder = dest / first.scenario / f"{first.agent}_{sweep.name}_s{first.seed}"
    assert rows[0][1] == folder
    assert sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()) == [
        "config.json", "eval_test_best/episodes.csv", "eval_test_best/eval.json", "policy.pt", "progress.csv"]
    assert (folder / "policy.pt").read_text() == "one policy.pt"
    assert export_trials(sweep, root, [first], dest)[0][2] == "up to date"
    _finished_trial(root, second, "two")
    (dest / second.scenario / export_name(sweep, second)).mkdir(parents=True)
    (dest / second.scenario / export_name(sweep, second) / "progress.csv").write_text("an earlier run")
    with pytest.raises(ValueError, match="progress.csv.*move them away"):
        export_trials(sweep, root, sweep.trials, dest)
    assert not (dest / second.scenario / export_name(sweep, second) / "config.json").exists()


# ---------------------------------------------------------------------- the Decision Transformer
DT_SPEC = """
name = "dtsmoke"
[grid]
agents = ["mst", "rdm"]
scenarios = ["overtake"]
seeds = [0]
[train]
steps = 60
frame_skip = 3
log_every = 20
checkpoint_every = 1
overlap = false
[settings]
warmup_steps = 20
batch_size = 4
buffer_size = 200
width = 16
heads = 2
[settings.dt]
context = 5
[dt]
sources = ["mst"]
episodes = 2
max_attempts = 12
steps = 20
[evaluate]
checkpoints = ["best", "last"]
episodes = 1
"""


def test_dt_trials_learn_from_the_best_finished_source_run(tmp_path, monkeypatch):
    """A [dt] section adds one trial per scenario (and DT seed), after the grid's: it collects
    from the best-testing finished source trial, trains offline and is tested once; a second
    run of it does nothing again."""
    from scenerep.data.episodes import EpisodeDataset
    from scenerep.runs import load_agent
    from scenerep.sweep import run_trial

    spec = tmp_path / "dt.toml"
    spec.write_text(DT_SPEC)
    sweep = load_sweep(spec)
    assert [t.id for t in sweep.trials] == ["mst_overtake_s0", "rdm_overtake", "dt_overtake_s0"]
    src, _, dt = sweep.trials
    assert dt.offline == {"sources": ["mst"], "episodes": 2, "max_attempts": 12, "give_up_after": 1000}
    # [settings] where DT has the field, then [settings.dt]
    assert dt.settings == {"warmup_steps": 20, "batch_size": 4, "heads": 2, "context": 5}
    assert dt.train["steps"] == 20 and "frame_skip" not in dt.train  # its frame skip is its data's
    assert dt.evaluate.checkpoints == ("best",)  # offline training keeps one policy
    monkeypatch.chdir(tmp_path)  # paths recorded relative to it, as from a repository's root
    root = Path("out")
    with pytest.raises(RuntimeError, match="no finished trial of mst on overtake"):
        dt_source(root, dt)
    run_trial(root, src, device="cpu", progress=False)
    assert trial_status(root, dt) == "new"
    record = run_trial(root, dt, device="cpu", progress=False)
    assert trial_status(root, dt) == "done"
    best = max(("best", "last"), key=lambda c: (json.loads((trial_dir(root, src) / "DONE").read_text())
                                                ["evaluations"][c], c == "best"))
    assert record["source"]["trial"] == "mst_overtake_s0" and record["source"]["checkpoint"] == best
    assert record["steps"] == 20 and set(record["evaluations"]) == {"best"}
    d = trial_dir(root, dt)
    config = json.loads((d / "run" / "config.json").read_text())
    assert config["dataset"]["path"] == "out/trials/dt_overtake_s0/data.npz"
    assert config["dataset"]["meta"]["source_run"] == "out/trials/mst_overtake_s0/run"
    # the checkpoint the source's `best` loads (its last, where it never had a best window)
    _, src_config = load_agent(trial_dir(root, src) / "run", best, device="cpu")
    assert config["dataset"]["meta"]["source_checkpoint"] == src_config["checkpoint"]
    assert config["env"]["frame_skip"] == 3 and config["agent"]["context"] == 5
    assert json.loads((d / "eval_test_best" / "eval.json").read_text())["agent"] == "dt"
    mtimes = [p.stat().st_mtime_ns for p in (d / "data.npz", d / "run" / "policy.pt")]
    (d / "DONE").unlink()  # a trial stopped after its work: nothing is collected or trained again
    assert trial_status(root, dt) == "partial (20 steps)"
    again = run_trial(root, dt, device="cpu", progress=False)
    assert again["source"] == record["source"]
    assert [p.stat().st_mtime_ns for p in (d / "data.npz", d / "run" / "policy.pt")] == mtimes
    # its wall is the work of every sitting (collecting, training, testing), not this sitting's
    collected = EpisodeDataset.load(d / "data.npz").meta["wall_s"]
    tested = json.loads((d / "eval_test_best" / "eval.json").read_text())["wall_s"]
    assert collected > 0 and tested > 0
    assert record["wall_s"] > collected + tested
    assert again["wall_s"] == record["wall_s"] > again["sitting_wall_s"]


def test_the_dt_source_is_the_best_testing_checkpoint(tmp_path):
    spec = tmp_path / "dt.toml"
    spec.write_text(DT_SPEC.replace('sources = ["mst"]', 'sources = ["mst", "scenerep"]')
                    .replace('agents = ["mst", "rdm"]', 'agents = ["mst", "scenerep", "rdm"]')
                    .replace("seeds = [0]", "seeds = [0, 1]"))
    dt = select(load_sweep(spec).trials, ["agent=dt", "seed=0"])
    assert [t.id for t in dt] == ["dt_overtake_s0"]  # DT seeds default to the grid's first

    def done(trial_id, agent, seed, scenario="overtake", **evals):
        (tmp_path / "trials" / trial_id).mkdir(parents=True)
        (tmp_path / "trials" / trial_id / "DONE").write_text(json.dumps(
            {"trial": trial_id, "agent": agent, "scenario": scenario, "seed": seed, "evaluations": evals}))

    done("mst_overtake_s0", "mst", 0, best=0.6, last=0.7)
    done("mst_overtake_s1", "mst", 1, best=0.8, last=0.5)
    done("mst_left_turn_s0", "mst", 0, scenario="left_turn", best=1.0)  # another scenario
    done("rdm_overtake", "rdm", None, rule_based=0.9)  # not a source
    assert dt_source(tmp_path, dt[0]) == {"trial": "mst_overtake_s1", "checkpoint": "best", "test_success": 0.8}
    done("scenerep_overtake_s1", "scenerep", 1, best=0.7, last=0.8)  # a tie: best checkpoints first, then seed
    done("scenerep_overtake_s0", "scenerep", 0, best=0.5, last=0.8)
    assert dt_source(tmp_path, dt[0])["trial"] == "mst_overtake_s1"
    (tmp_path / "trials" / "dt_overtake_s0").mkdir()
    (tmp_path / "trials" / "dt_overtake_s0" / "source.json").write_text("{}")
    assert trial_status(tmp_path, dt[0]) == "collecting"  # its source chosen, nothing trained yet


def test_dt_trials_go_after_the_grids_and_not_after_a_stopped_first_phase(tmp_path, monkeypatch):
    """run_sweep fits the grid's trials first and the DT trials second; when the first phase
    stops short (Ctrl-C: Ray returns without an error) the DT trials do not start."""
    import scenerep.sweep as sweep_mod

    spec = tmp_path / "dt.toml"
    spec.write_text(DT_SPEC)
    sweep = load_sweep(spec)
    phases: list[list[str]] = []

    def fit(sweep_, root, pending, *args):  # stands in for Ray Tune: finishes all but `skip`
        phases.append([t.id for t in pending])
        for t in pending:
            if t.id not in skip:
                trial_dir(root, t).mkdir(parents=True, exist_ok=True)
                (trial_dir(root, t) / "DONE").write_text(json.dumps({"trial": t.id}))

    monkeypatch.setattr(sweep_mod, "_fit", fit)
    skip = {"rdm_overtake"}
    with pytest.raises(RuntimeError, match=r"1 trial\(s\) unfinished \(rdm_overtake\)"):
        sweep_mod.run_sweep(sweep, tmp_path / "a", sweep.trials)
    assert phases == [["mst_overtake_s0", "rdm_overtake"]]
    skip = set()
    phases.clear()
    records = sweep_mod.run_sweep(sweep, tmp_path / "a", sweep.trials)
    assert phases == [["rdm_overtake"], ["dt_overtake_s0"]]  # the finished one is not fitted again
    assert [r["trial"] for r in records] == ["mst_overtake_s0", "rdm_overtake", "dt_overtake_s0"]
