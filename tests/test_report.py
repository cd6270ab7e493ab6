"""`scenerep report`: the paper's tables from run folders and eval.json files written here."""

from __future__ import annotations

import argparse
import csv
import json
from dataclasses import asdict
from pathlib import Path

import pytest

from scenerep.analysis.report import build_report, discover, load_paper
from scenerep.cli.report import add_parser
from scenerep.evaluation import wilson_interval
from scenerep.registry import LEARNED, default_config
from scenerep.runs import flat_settings

REPS = 200  # bootstrap resamples: enough to test, fast


def _rliable_imports() -> bool:
    try:
        from rliable import library, metrics  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure means the report runs without it
        return False
    return True


def _agent_defaults(agent: str) -> dict:
    """The agent section a run of `agent` at its defaults saves (its preset's own included)."""
    return json.loads(json.dumps(asdict(default_config(agent)))) if agent in LEARNED else {}


def _run(root: Path, agent: str, scenario: str, seed: int, steps: int = 1000, success: float = 0.5,
         traffic: dict | None = None, layout: str = "run", **agent_settings) -> Path:
    """A run folder: config.json and progress.csv (success rate `success` at every row).
    layout "run": ROOT/NAME; "trial": ROOT/trials/NAME/run (the sweep engine's)."""
    name = f"{agent}_{scenario}_s{seed}_{'_'.join(f'{k}{v}' for k, v in agent_settings.items())}"
    run = root / "trials" / name / "run" if layout == "trial" else root / name
    run.mkdir(parents=True)
    cfg = {"train": {"agent": agent, "scenario": scenario, "backend": "highway", "seed": seed, "steps": steps,
                     "out": str(run), "backend_kwargs": dict(traffic or {})},
           "agent": {**_agent_defaults(agent), "lr": 1e-4, "init_alpha": 1.0, **agent_settings},
           "env": {"scenario": scenario, "backend": "highway", "backend_kwargs": dict(traffic or {})}}
    (run / "config.json").write_text(json.dumps(cfg))
    with open(run / "progress.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "episodes", "success_rate", "collision_rate", "stagnation_rate"])
        for step in range(200, steps + 1, 200):
            w.writerow([step, step // 40, success, 1 - success, 0.0])
    return run


def _evaluate(run: Path | None, successes: int, episodes: int = 50, split: str = "test", which: str = "best",
              record_run: bool = True, folder: Path | None = None, agent: str | None = None,
              scenario: str | None = None, collisions: int | None = None, time_s: float = 12.0) -> Path:
    """An eval.json as `scenerep evaluate` writes it: RUN/eval_<split>_<which>/ (a trial's:
    TRIAL/eval_<split>_<which>/ beside TRIAL/run), or `folder` for a rule-based driver."""
    cfg = json.loads((run / "config.json").read_text()) if run is not None else None
    collisions = episodes - successes if collisions is None else collisions
    summary = {"agent": agent or cfg["train"]["agent"], "scenario": scenario or cfg["train"]["scenario"],
               "backend": "highway", "split": split, "seed": 0, "episodes": episodes,
               "success_rate": successes / episodes, "collision_rate": collisions / episodes,
               "stagnation_rate": (episodes - successes - collisions) / episodes, "off_route_rate": 0.0,
               "sim_errors": 0, "success_ci95": list(wilson_interval(successes, episodes)),
               "completion_time_s": {"mean": time_s, "std": 1.0} if successes else None,
               "env": {"backend_kwargs": (cfg or {}).get("env", {}).get("backend_kwargs", {})}}
    if record_run and cfg is not None:
        summary["run"] = {"seed": cfg["train"]["seed"], "checkpoint": {"which": which, "step": 1000},
                          "settings": flat_settings(cfg)}
    if folder is None:
        base = run.parent if run.name == "run" else run
        folder = base / f"eval_{split}_{which}"
    folder.mkdir(parents=True)
    (folder / "eval.json").write_text(json.dumps(summary))
    return folder / "eval.json"


#: drq's own defaults (`PRESET_DEFAULTS`), as its runs' configs record them
DRQ = dict(augment=False, batch_size=128, tau=0.01, init_alpha=0.1, lr=1e-4)


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_cells_average_seeds_with_the_pooled_wilson_interval_and_the_papers_numbers(tmp_path):
    root = tmp_path / "runs"
    for seed, successes in ((0, 40), (1, 30)):
        run = _run(root, "scenerep", "left_turn", seed)
        _evaluate(run, successes)
        _evaluate(run, successes - 10, which="last")
    _evaluate(_run(root, "mst", "left_turn", 0), 25)
    rdm = _evaluate(None, 1, agent="rdm", scenario="left_turn", folder=root / "rule_based" / "rdm" / "left_turn")
    _evaluate(None, 20, agent="careful", scenario="overtake", folder=root / "rule_based" / "careful" / "overtake")
    summary = build_report([root], tmp_path / "report", reps=REPS)

    rows = {(r["method"], r["scenario"]): r for r in _rows(tmp_path / "report" / "table3_test_best.csv")}
    assert set(rows) == {("scenerep", "left_turn"), ("mst", "left_turn"), ("rdm", "left_turn"),
                         ("careful", "overtake")}
    assert summary.cells == 4 and summary.runs == 3 and summary.skipped == 0
    sr = rows[("scenerep", "left_turn")]
    assert sr["seeds"] == "2" and sr["seed_list"] == "0 1" and sr["episodes"] == "100"
    assert float(sr["success_mean"]) == pytest.approx(70) and float(sr["success_std"]) == pytest.approx(14.1421, 1e-3)
    lo, hi = wilson_interval(70, 100)  # the pooled episodes of both seeds
    assert float(sr["success_wilson_lo"]) == pytest.approx(100 * lo, abs=1e-3)
    assert float(sr["success_wilson_hi"]) == pytest.approx(100 * hi, abs=1e-3)
    assert sr["fewer_seeds_than_paper"] == "True" and sr["paper_method"] == "Proposed" and sr["paper_success"] == "94"
    if _rliable_imports():  # the bootstrap mean of two seeds lies between them
        assert 60 <= float(sr["success_bootstrap_lo"]) <= float(sr["success_bootstrap_hi"]) <= 80
    else:
        assert sr["success_bootstrap_lo"] == ""
    assert rows[("mst", "left_turn")]["seeds"] == "1" and rows[("mst", "left_turn")]["success_std"] == ""
    assert rows[("rdm", "left_turn")]["paper_success"] == "2"  # the paper's RDM
    assert rows[("careful", "overtake")]["paper_method"] == ""  # neither in the paper
    last = {(r["method"], r["scenario"]): r for r in _rows(tmp_path / "report" / "table3_test_last.csv")}
    assert float(last[("scenerep", "left_turn")]["success_mean"]) == pytest.approx(50)
    assert last[("rdm", "left_turn")]["evaluations"] == str(Path(*rdm.parts[-5:]))  # in both tables

    md = summary.path.read_text()
    assert "**70 ± 14** / 30 ± 14 / 0 ± 0<br>2 seeds† · W [" in md
    assert "paper 94 / 4 / 0" in md and "paper 2 / 54 / 44" in md
    assert "Table V" not in md.split("## The paper's numbers")[0]  # no ablation run: no Table V
    assert not list((tmp_path / "report").glob("table5_*.csv"))
    times = {r["method"]: r for r in _rows(tmp_path / "report" / "table4_test_best.csv")}
    assert float(times["scenerep"]["time_mean_s"]) == 12.0 and times["scenerep"]["paper_mean_s"] == "12.5"
    # The training curves: both scenerep seeds log 0.5 at every row, mst too; one PNG per scenario.
    assert (tmp_path / "report" / "curves_highway_left_turn.png").read_bytes()[:4] == b"\x89PNG"
    curve = [r for r in _rows(tmp_path / "report" / "curves_highway_left_turn.csv") if r["method"] == "scenerep"]
    assert curve and all(float(r["success_mean"]) == 0.5 and r["seeds"] == "2" for r in curve)


def test_variants_ablations_tg_and_the_aggregate(tmp_path):
    root = tmp_path / "runs"
    for seed, (a, b) in enumerate(((40, 45), (30, 35))):
        _evaluate(_run(root, "scenerep", "left_turn", seed, init_alpha=0.1), a)
        _evaluate(_run(root, "scenerep", "left_turn", seed, init_alpha=0.1, slt_horizon=5), b)
        _evaluate(_run(root, "mst", "left_turn", seed, success=0.2 + 0.2 * seed), 20 + seed)
    _evaluate(_run(root, "mst-no-routes", "left_turn", 0), 10)
    summary = build_report([root], tmp_path / "report", reps=REPS)
    md = summary.path.read_text()
    methods = {r["method"] for r in _rows(tmp_path / "report" / "table3_test_best.csv")}
    # init_alpha 0.1 is every scenerep run's: only slt_horizon tells them apart (5 is off its default, 10)
    assert methods == {"scenerep", "scenerep (slt_horizon 5)", "mst", "mst-no-routes"}
    ablation = {r["method"]: r for r in _rows(tmp_path / "report" / "table5_test_best.csv")}
    assert ablation["mst-no-routes"]["paper_column"] == "N" and ablation["mst-no-routes"]["paper_success"] == "56"
    assert ablation["mst"]["paper_column"] == "MST" and "## Table V: ablations" in md
    tg = _rows(tmp_path / "report" / "tg_success.csv")
    assert [(r["slt_horizon"], float(r["success_mean"])) for r in tg] == [("5", 80.0), ("10", 70.0)]
    assert (tmp_path / "report" / "tg_success.png").exists()
    assert (tmp_path / "report" / "tg_curves_line1.png").exists() and "](tg_curves_line1.png)" in md
    from scenerep.analysis.report import slt_readme_block

    block = slt_readme_block(md, "results/report")  # the SLT question, then the T_G figure linked into the report
    assert block.index("#### left_turn (highway backend)") < block.index("#### Test success vs the SLT horizon T_G")
    assert "](results/report/tg_success.png)" in block and "CSV: " not in block
    assert "tg_curves_line1.png" not in block  # the curves stay in the report
    curve = [r for r in _rows(tmp_path / "report" / "curves_highway_left_turn.csv") if r["method"] == "mst"]
    # mst's seeds log 0.2 and 0.4: mean 0.3, standard error std / sqrt(2) = 0.1
    assert float(curve[0]["success_mean"]) == pytest.approx(0.3) and float(curve[0]["success_se"]) == pytest.approx(0.1)
    if not _rliable_imports():
        assert "rliable could not be imported" in md and not list((tmp_path / "report").glob("aggregate_*"))
        return
    poi = {r["method"]: r for r in _rows(tmp_path / "report" / "aggregate_improvement_test_best.csv")}
    ref = "scenerep"  # tied on evaluations with the slt_horizon 5 one: the first
    assert all(r["reference"] == ref for r in poi.values())
    assert float(poi["mst"]["p_improvement"]) == 1.0 and poi["mst"]["p_lo"] != ""  # 80, 60 against 42, 40
    # 80 > 70 is the one win of four pairs against 90, 70
    assert float(poi["scenerep (slt_horizon 5)"]["p_improvement"]) == 0.25
    assert poi["mst-no-routes"]["p_lo"] == ""  # one seed: no interval
    iqm = {r["method"]: r for r in _rows(tmp_path / "report" / "aggregate_iqm_test_best.csv")}
    assert float(iqm["mst"]["iqm_success"]) == pytest.approx(41.0)


def test_broken_files_are_skipped_with_a_reason_and_not_counted(tmp_path):
    root = tmp_path / "runs"
    good = _run(root, "scenerep", "left_turn", 0)
    _evaluate(good, 40)
    bad_json = _evaluate(_run(root, "scenerep", "left_turn", 1), 30)
    bad_json.write_text('{"agent": "scenerep", ')
    empty = _evaluate(_run(root, "scenerep", "left_turn", 2), 0, episodes=1)
    data = json.loads(empty.read_text())
    data["episodes"] = 0
    empty.write_text(json.dumps(data))
    no_key = _evaluate(_run(root, "scenerep", "left_turn", 3), 30)
    data = json.loads(no_key.read_text())
    del data["collision_rate"]
    no_key.write_text(json.dumps(data))
    no_config = _run(root, "scenerep", "left_turn", 4)
    no_config_eval = _evaluate(no_config, 50)  # its run block would say seed 4
    (no_config / "config.json").unlink()
    partial = _run(root, "mst", "left_turn", 0)
    (partial / "progress.csv").unlink()
    not_evaluated = _run(root, "mst", "left_turn", 1)
    unnamed = _evaluate(_run(root, "mst", "left_turn", 2), 30, record_run=False, folder=root / "somewhere")
    summary = build_report([root], tmp_path / "report", reps=REPS)

    skipped = {r["path"]: r["reason"] for r in _rows(tmp_path / "report" / "skipped.csv")}

    def reason(path: Path) -> str:  # paths show as relative to the folder given, its name first
        return skipped[str(Path(root.name) / path.relative_to(root))]

    assert "not valid JSON" in reason(bad_json)
    assert "0 episodes" in reason(empty)
    assert "lacks collision_rate" in reason(no_key)
    assert "without config.json" in reason(no_config)
    assert "is skipped" in reason(no_config_eval)  # its run folder is
    assert "no progress.csv" in reason(partial)
    assert "no evaluation beside it" in reason(not_evaluated)
    assert "seed is unknown" in reason(unnamed)
    assert "its evaluations are skipped" in reason(bad_json.parent.parent)  # in no table either
    assert summary.skipped == 8 + 4  # and the runs of bad_json, empty, no_key and unnamed (evaluated elsewhere)
    rows = _rows(tmp_path / "report" / "table3_test_best.csv")
    assert [(r["method"], r["seeds"], r["seed_list"]) for r in rows] == [("scenerep", "1", "0")]  # only the good one
    md = summary.path.read_text()
    assert "## Skipped" in md and "not valid JSON" in md


def test_a_run_without_a_best_window_has_its_last_policy_as_its_best_checkpoint(tmp_path):
    """A request for `best` of a run that never had a best window loads its last policy
    (`run_folder.preference`): that evaluation is the run's best checkpoint too, in Table III
    (best) and not set aside as a second evaluation of its last one. A `last` evaluation in a
    folder named best, of a run that had a best window, stays a last one."""
    root = tmp_path / "runs"

    def evaluated(run, folder, best_success):  # an evaluation that loaded the run's last policy
        file = _evaluate(run, 0, which="last", folder=run / folder)
        summary = json.loads(file.read_text())
        summary["run"]["checkpoint"] = {"which": "last", "step": 1000, "best_success": best_success}
        file.write_text(json.dumps(summary))

    never = _run(root, "ppo", "double_merge", 0, success=0.0)
    evaluated(never, "eval_test_best", -1.0)  # asked for best: there is none
    evaluated(never, "eval_test_last", -1.0)
    had = _run(root, "ppo", "left_turn", 0)
    evaluated(had, "eval_test_best", 0.4)  # its best window exists: this is a last evaluation, misfiled
    report = build_report([root], tmp_path / "report", reps=REPS)
    best = {r["scenario"]: r for r in _rows(tmp_path / "report" / "table3_test_best.csv")}
    last = {r["scenario"]: r for r in _rows(tmp_path / "report" / "table3_test_last.csv")}
    assert set(best) == {"double_merge"} and best["double_merge"]["seeds"] == "1"
    assert set(last) == {"double_merge", "left_turn"}
    assert report.duplicates == 0


def test_of_two_evaluations_of_one_seed_the_one_with_weights_counts(tmp_path):
    """Equal episodes: the evaluation whose run kept its policy is counted (a re-run of an
    earlier cell that had no weights), whatever the order of their paths."""
    earlier = _run(tmp_path / "a", "mst", "left_turn", 0, lr=3e-4)
    again = _run(tmp_path / "b", "mst", "left_turn", 0, lr=3e-4)
    (again / "policy.pt").write_bytes(b"weights")
    _evaluate(earlier, 45)
    kept = _evaluate(again, 40)
    build_report([tmp_path / "a", tmp_path / "b"], tmp_path / "report", reps=REPS)
    rows = _rows(tmp_path / "report" / "table3_test_best.csv")
    assert float(rows[0]["success_mean"]) == pytest.approx(80)
    dup = _rows(tmp_path / "report" / "duplicates.csv")
    assert len(dup) == 1 and dup[0]["counted"].endswith(str(Path(*kept.parts[-3:])))


def test_sweep_layout_duplicates_and_older_eval_json(tmp_path):
    root = tmp_path / "sweep"
    a = _run(root, "mst", "left_turn", 0, layout="trial", lr=3e-4)
    (a / "policy.pt").write_bytes(b"weights")
    kept = _evaluate(a, 40, episodes=100)
    twin = _evaluate(_run(root / "again", "mst", "left_turn", 0, layout="trial", lr=3e-4), 10)  # seed 0 again
    old = _run(root, "mst", "left_turn", 1, lr=3e-4)
    _evaluate(old, 30, record_run=False)  # before eval.json named its run: from the folder above and its name
    _evaluate(old, 30, record_run=False, folder=old / "eval_other")  # no checkpoint in its name
    summary = build_report([root], tmp_path / "report", reps=REPS)

    rows = _rows(tmp_path / "report" / "table3_test_best.csv")
    assert [(r["method"], r["seed_list"], r["episodes"]) for r in rows] == [("mst", "0 1", "150")]
    assert float(rows[0]["success_mean"]) == pytest.approx(50)  # 40% of 100 and 60% of 50
    dup = _rows(tmp_path / "report" / "duplicates.csv")
    assert len(dup) == 1 and summary.duplicates == 1
    assert dup[0]["counted"].endswith(str(Path(*kept.parts[-4:]))) and dup[0]["set_aside"].endswith(
        str(Path(*twin.parts[-4:])))
    runs = {Path(r["run"]).parent.name if Path(r["run"]).name == "run" else Path(r["run"]).name: r
            for r in _rows(tmp_path / "report" / "runs.csv")}
    assert runs[a.parent.name]["weights"] == "policy.pt" and runs[a.parent.name]["evaluations"] == "test/best"
    assert runs[old.name]["weights"] == "" and runs[old.name]["steps"] == "1000"
    skipped = _rows(tmp_path / "report" / "skipped.csv")
    assert len(skipped) == 1 and "checkpoint unknown" in skipped[0]["reason"]


def test_cli_writes_the_report_and_names_errors(tmp_path, capsys):
    root = tmp_path / "runs"
    _evaluate(_run(root, "scenerep", "left_turn", 0), 40)
    parser = argparse.ArgumentParser(prog="scenerep")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["report", str(root), "--out", str(tmp_path / "rep"), "--reps", str(REPS)])
    assert args.func(args) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == [str(tmp_path / "rep" / "report.md"), "1 cells, 1 runs, 0 skipped, 0 duplicates set aside"]
    for name in ("report.md", "table3_test_best.csv", "table3_test_last.csv", "table4_test_best.csv", "runs.csv",
                 "skipped.csv", "duplicates.csv", "curves_highway_left_turn.png"):
        assert (tmp_path / "rep" / name).is_file(), name
    with pytest.raises(ValueError, match="none of the folders exists"):
        build_report([tmp_path / "nowhere"], tmp_path / "x")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no eval.json and no run folder"):
        discover([tmp_path / "empty"])


def test_paper_numbers_map_to_our_agents():
    paper = load_paper()
    assert paper["methods"]["SAC"] == "sac-lstm" and paper["agent_to_paper"]["scenerep"] == "Proposed"
    rows = paper["tables"]["test_results"]["rows"]
    assert rows["MST"]["roundabout_c"] == {"success": 66, "collision": 34, "stagnation": 0}
    assert paper["tables"]["completion_time"]["rows"]["DT"]["roundabout_c"] == {"mean": 50.1, "std": 6.7}
    assert paper["tables"]["ablations"]["rows"]["N-SLT"]["double_merge"] == {"success": 80, "collision": 20}
    from scenerep.registry import AGENTS

    assert set(paper["methods"].values()) <= set(AGENTS)


def test_without_rliable_the_report_says_what_it_skipped(tmp_path, monkeypatch):
    from scenerep.analysis import report

    monkeypatch.setattr(report, "_rliable", lambda: None)  # as where rliable is not installed
    root = tmp_path / "runs"
    for seed, successes in ((0, 40), (1, 30)):
        _evaluate(_run(root, "scenerep", "left_turn", seed), successes)
    summary = build_report([root], tmp_path / "report", reps=REPS)
    md = summary.path.read_text()
    assert "rliable could not be imported" in md and "Skipped: rliable could not be imported" in md
    (row,) = _rows(tmp_path / "report" / "table3_test_best.csv")
    assert row["success_bootstrap_lo"] == "" and row["success_wilson_lo"] != ""
    assert " · B [" not in md and not list((tmp_path / "report").glob("aggregate_*"))


def test_readme_block_is_replaced_between_its_markers(tmp_path):
    from scenerep.analysis.report import README_BEGIN, README_END, readme_block, update_readme

    report = "# Results report\n\n## Table III: test results (best checkpoint)\n\nintro\n\n### highway backend\n\n" \
             "| method | left_turn |\n|---|---|\n| `mst` | **78** |\n\n## Table III: test results (last checkpoint)\n"
    block = readme_block(report, "results/report")
    assert block.startswith(README_BEGIN) and block.endswith(README_END)
    assert "#### highway backend" in block and "**78**" in block and "last checkpoint" not in block
    assert "`scenerep report results --out results/report --readme README.md`" in block
    planned = readme_block(report, "results/report", ["experiments/table2.toml"])
    assert "`scenerep report results --out results/report --plan experiments/table2.toml --readme README.md`" in planned
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\nbefore\n{README_BEGIN}\nstale table\n{README_END}\nafter\n")
    update_readme(readme, block)
    text = readme.read_text()
    assert "stale table" not in text and "**78**" in text and text.startswith("# x\n\nbefore\n")
    assert text.endswith("after\n") and text.count(README_BEGIN) == 1
    readme.write_text("no markers\n")
    with pytest.raises(ValueError, match="no generated report block"):
        update_readme(readme, block)


def test_compiled_and_eager_runs_are_one_method():
    """`--compile` gives the same losses (tested in test_training), so it does not split a cell."""
    eager = {"train": {"agent": "mst", "seed": 0, "compile": False}, "agent": {"augment": True}}
    compiled = {"train": {"agent": "mst", "seed": 1, "compile": True}, "agent": {"augment": True}}
    assert "compile" not in flat_settings(compiled)
    assert {k: v for k, v in flat_settings(eager).items() if k != "seed"} == \
        {k: v for k, v in flat_settings(compiled).items() if k != "seed"}


def test_the_plan_lists_done_started_and_missing_seeds_with_the_hours_left(tmp_path):
    """`--plan SPEC`: a seed is done with the trial's settings and traffic, its planned steps,
    every planned evaluation and its weights; the rest is listed with its CPU-hours."""
    spec = tmp_path / "plan.toml"
    spec.write_text('name = "mini"\n[grid]\nagents = ["mst", "rdm"]\nscenarios = ["left_turn"]\n'
                    'seeds = [0, 1, 2, 3, 4]\n[train]\nsteps = 1000\n[settings]\nlr = 1e-4\ninit_alpha = 0.1\n'
                    '[evaluate]\ncheckpoints = ["best", "last"]\n[estimate]\nsteps_per_s = { mst = 10 }\n')
    root = tmp_path / "runs"
    done = _run(root, "mst", "left_turn", 0, init_alpha=0.1)
    (done / "policy.pt").write_bytes(b"weights")
    best_only = _run(root, "mst", "left_turn", 1, init_alpha=0.1)
    (best_only / "policy.pt").write_bytes(b"weights")
    stopped = _run(root, "mst", "left_turn", 2, init_alpha=0.1)
    with open(stopped / "progress.csv") as f:  # stopped at step 400 of 1000
        rows = f.read().splitlines()[:3]
    (stopped / "progress.csv").write_text("\n".join(rows) + "\n")
    no_weights = _run(root, "mst", "left_turn", 3, init_alpha=0.1)
    other_traffic = _run(root, "mst", "left_turn", 4, init_alpha=0.1, traffic={"junctions": "straight"})
    (other_traffic / "policy.pt").write_bytes(b"weights")
    other_setting = _run(root / "b", "mst", "left_turn", 4, init_alpha=1.0)
    (other_setting / "policy.pt").write_bytes(b"weights")
    for run in (done, no_weights, other_traffic, other_setting):
        for which in ("best", "last"):
            _evaluate(run, 30, which=which)
    _evaluate(best_only, 30, which="best")
    _evaluate(stopped, 20, which="best")
    summary = build_report([root], tmp_path / "report", reps=REPS, plans=[spec])
    row = next(r for r in _rows(tmp_path / "report" / "plan_mini.csv") if r["agent"] == "mst")
    assert (row["done"], row["trained_not_evaluated"], row["no_weights"], row["partial_steps"], row["missing"]) == \
        ("0", "1", "3", "2:400", "4")
    assert int(row["remaining_steps"]) == 600 + 1000 + 1000  # seed 2's rest, seed 3 again, seed 4
    assert float(row["cpu_hours"]) == pytest.approx(2600 / 10 / 3600, abs=0.01)
    rdm = next(r for r in _rows(tmp_path / "report" / "plan_mini.csv") if r["agent"] == "rdm")
    assert (rdm["done"], rdm["missing"]) == ("", "evaluation")
    text = summary.path.read_text()
    assert "## The plan: cells done and missing" in text and "1 of 6 trials done" in text
    _evaluate(None, 25, folder=root / "rdm_left_turn", agent="rdm", scenario="left_turn")
    build_report([root], tmp_path / "report", reps=REPS, plans=[spec])
    rdm = next(r for r in _rows(tmp_path / "report" / "plan_mini.csv") if r["agent"] == "rdm")
    assert (rdm["done"], rdm["missing"]) == ("evaluated", "")
    assert "2 of 6 trials done" in (tmp_path / "report" / "report.md").read_text()
    with pytest.raises(ValueError, match="does not exist"):
        build_report([root], tmp_path / "report", reps=REPS, plans=[tmp_path / "none.toml"])


def test_the_plan_prices_a_cell_at_the_rate_its_committed_runs_trained_at(tmp_path):
    """The plan's CPU-hours take the steps/s of the runs found for a sweep's trials, as the
    sweep's --dry-run takes its own trials': a cell's runs price its rest; a cell with none,
    its agent's rate scaled by its scenario's cost; the spec's estimate only without runs."""
    from scenerep.analysis.report import committed_rate

    spec = tmp_path / "plan.toml"
    spec.write_text('name = "mini"\n[grid]\nagents = ["mst", "ppo"]\nscenarios = ["left_turn", "roundabout_c"]\n'
                    'seeds = [0, 1]\n[train]\nsteps = 36000\n[settings]\nlr = 1e-4\ninit_alpha = 0.1\n'
                    '[evaluate]\ncheckpoints = ["best"]\n[estimate]\nsteps_per_s = { mst = 10, ppo = 5 }\n'
                    'scenario_cost = { roundabout_c = 2.0 }\n')
    root = tmp_path / "runs"
    run = _run(root, "mst", "left_turn", 0, steps=36_000, init_alpha=0.1)
    (run / "policy.pt").write_bytes(b"weights")
    _evaluate(run, 30)
    with open(run / "progress.csv", "w", newline="") as f:  # 40 steps/s: 200 steps every 5 s
        w = csv.writer(f)
        w.writerow(["step", "episodes", "success_rate", "collision_rate", "stagnation_rate", "steps_per_s", "wall_s"])
        for step in range(200, 36_001, 200):
            w.writerow([step, step // 40, 0.5, 0.5, 0.0, 99.0, step / 40])
    assert committed_rate(run) == pytest.approx(40.0)
    build_report([root], tmp_path / "report", reps=REPS, plans=[spec])
    rows = {(r["agent"], r["scenario"]): r for r in _rows(tmp_path / "report" / "plan_mini.csv")}
    assert rows["mst", "left_turn"]["done"] == "0"
    assert float(rows["mst", "left_turn"]["cpu_hours"]) == pytest.approx(36_000 / 40 / 3600, abs=0.01)
    assert float(rows["mst", "roundabout_c"]["cpu_hours"]) == pytest.approx(72_000 / 20 / 3600, abs=0.01)
    assert float(rows["ppo", "left_turn"]["cpu_hours"]) == pytest.approx(72_000 / 5 / 3600, abs=0.01)
    # a DT run: its updates over the wall of collecting and of training
    dt = tmp_path / "dt"
    dt.mkdir()
    (dt / "config.json").write_text(json.dumps({"dataset": {"meta": {"wall_s": 300.0}}}))
    (dt / "progress.csv").write_text("step,loss_action,steps_per_s,wall_s\n200,0.1,2.0,100\n400,0.1,2.0,200\n")
    assert committed_rate(dt, offline=True) == pytest.approx(400 / 500)
    assert committed_rate(tmp_path / "none", offline=True) is None


def test_a_run_whose_last_row_is_within_a_logging_interval_of_its_steps_is_done(tmp_path):
    """Progress rows every 200 of 1 100 steps end at 1 000 (a DT's 2 500 updates end on a row
    at 2 400): trained. A run whose rows stop at 800 stopped early."""
    spec = tmp_path / "plan.toml"
    spec.write_text('name = "mini"\n[grid]\nagents = ["mst"]\nscenarios = ["left_turn"]\nseeds = [0, 1]\n'
                    '[train]\nsteps = 1100\n[settings]\nlr = 1e-4\ninit_alpha = 1.0\n'
                    '[evaluate]\ncheckpoints = ["best"]\n')
    root = tmp_path / "runs"
    for seed in (0, 1):
        run = _run(root, "mst", "left_turn", seed, steps=1100)
        (run / "policy.pt").write_bytes(b"weights")
        _evaluate(run, 30, which="best")
    with open(run / "progress.csv") as f:  # seed 1: rows up to 800
        rows = f.read().splitlines()[:5]
    (run / "progress.csv").write_text("\n".join(rows) + "\n")
    build_report([root], tmp_path / "report", reps=REPS, plans=[spec])
    row = next(r for r in _rows(tmp_path / "report" / "plan_mini.csv") if r["agent"] == "mst")
    assert (row["done"], row["partial_steps"]) == ("0", "1:800")


def test_the_papers_order_is_checked_pair_by_pair_with_the_intervals(tmp_path):
    """Paper, left turn: scenerep 94 > mst 88 > RDM 2. Ours: mst 90% > RDM 40% > scenerep 20%;
    a pair is resolved where the Wilson intervals are disjoint; the README gets the summary."""
    from scenerep.analysis.report import readme_block

    root = tmp_path / "runs"
    _evaluate(_run(root, "scenerep", "left_turn", 0), 10)
    _evaluate(_run(root, "mst", "left_turn", 0), 45)
    _evaluate(None, 20, folder=root / "rdm_left_turn", agent="rdm", scenario="left_turn")
    summary = build_report([root], tmp_path / "report", reps=REPS)
    verdicts = {(r["agent_a"], r["agent_b"]): r["verdict"]
                for r in _rows(tmp_path / "report" / "ordering_test_best.csv")}
    assert verdicts == {("scenerep", "mst"): "reversed", ("mst", "rdm"): "holds",
                        ("scenerep", "rdm"): "reversed, within noise"}
    block = readme_block(summary.path.read_text(), "results/report")
    assert "**highway**: 1 of 3 pairs in the paper's order, 1 of them resolved; 1 resolved against it" in block
    assert "left_turn: `scenerep` 20 [11, 33] below `mst` 90 [79, 96] (paper 94 > 88)" in block


def test_seeds_that_disagree_do_not_resolve_a_pair_on_their_pooled_episodes(tmp_path):
    """The double merge as it stands: mst seeds at 0, 0 and 62% pool to 21% with a Wilson
    interval of [15, 28], disjoint from scenerep's one seed at 0% [0, 7]; the bootstrap over
    mst's seeds reaches 0, so the pair is within noise, not resolved against the paper."""
    pytest.importorskip("rliable")
    root = tmp_path / "runs"
    _evaluate(_run(root, "scenerep", "double_merge", 0), 0)
    for seed, successes in enumerate((0, 0, 31)):
        _evaluate(_run(root, "mst", "double_merge", seed), successes)
    summary = build_report([root], tmp_path / "report", reps=REPS)
    row = next(r for r in _rows(tmp_path / "report" / "ordering_test_best.csv")
               if (r["agent_a"], r["agent_b"]) == ("scenerep", "mst"))
    lo, hi = wilson_interval(31, 150)
    assert float(row["wilson_b_lo"]) == pytest.approx(100 * lo, abs=1e-3) and float(row["wilson_b_lo"]) > float(
        row["wilson_a_hi"])  # the pooled episodes alone would resolve it
    assert float(row["interval_b_lo"]) == pytest.approx(0) and float(row["interval_b_hi"]) >= 100 * hi
    assert (row["interval_a_lo"], row["interval_a_hi"]) == (row["wilson_a_lo"], row["wilson_a_hi"])  # one seed
    assert row["verdict"] == "reversed, within noise"
    assert "0 of 1 pairs in the paper's order, 0 of them resolved; 0 resolved against it." in (
        summary.path.read_text())


def test_the_slt_verdict_compares_settings_on_the_same_traffic_only(tmp_path):
    root = tmp_path / "runs"
    straight = {"junctions": "straight"}
    _evaluate(_run(root, "scenerep", "left_turn", 0), 30)  # 60% on the default traffic
    _evaluate(_run(root, "mst", "left_turn", 0), 40)  # 80%
    _evaluate(_run(root, "scenerep", "left_turn", 1, traffic=straight), 20)  # 40% on straight junctions
    _evaluate(_run(root, "mst", "left_turn", 1, traffic=straight), 10)  # 20%
    _evaluate(_run(root, "scenerep", "roundabout_a", 0), 45)  # each side on its own traffic only
    _evaluate(_run(root, "mst", "roundabout_a", 0, traffic=straight), 5)
    md = build_report([root], tmp_path / "report", reps=REPS).path.read_text()
    slt = md.split("## The SLT question")[1].split("\n## ")[0]
    left, rounda = slt.split("### roundabout_a")
    verdicts = [line for line in left.splitlines() if line.startswith("**Verdict")]
    assert len(verdicts) == 2  # one per traffic setting, the default first
    assert "the default traffic" in verdicts[0] and "20 points below the best without it" in verdicts[0]
    assert "traffic `junctions straight`" in verdicts[1] and "20 points above the best without it" in verdicts[1]
    assert all("The paper: Proposed 94, MST 88." in v for v in verdicts)
    # the old cross-traffic comparison (60 against 80 straight, or 40 against 80) is gone
    assert not [line for line in rounda.splitlines() if line.startswith("**Verdict")]
    assert "No traffic setting has best-checkpoint evaluations both with the SLT and without it" in rounda


def test_the_slt_question_compares_settings_with_and_without_the_slt(tmp_path):
    from scenerep.analysis.report import SLT_README_BEGIN, SLT_README_END, slt_readme_block, update_readme

    root = tmp_path / "runs"
    for seed, (best, last) in enumerate(((40, 35), (30, 25))):
        run = _run(root, "scenerep", "left_turn", seed)
        _evaluate(run, best)
        _evaluate(run, last, which="last")
        cfg = json.loads((run / "config.json").read_text())
        (run / "config.json").write_text(json.dumps({**cfg, "git_commit": "abcdef0123456789"}))
    for seed, best in enumerate((45, 41)):
        _evaluate(_run(root, "mst", "left_turn", seed), best)  # no last checkpoint evaluated
    for seed, best in enumerate((20, 30)):  # 10 and 15 of 20 episodes
        _evaluate(_run(root, "scenerep-authors", "left_turn", seed, slt_target="momentum", slt_horizon=10,
                       augment=False, slt_target_augment=False), best // 2, episodes=20)  # as its config says
    _evaluate(_run(root, "mst", "roundabout_a", 0), 40)  # no SLT run there: no table
    summary = build_report([root], tmp_path / "report", reps=REPS)
    rows = {r["method"]: r for r in _rows(tmp_path / "report" / "slt_question.csv")}
    assert set(rows) == {"scenerep", "mst", "scenerep-authors"} and {r["scenario"] for r in rows.values()} == {
        "left_turn"}
    sr, ms, au = rows["scenerep"], rows["mst"], rows["scenerep-authors"]
    # scenerep at its defaults: the authors' setting, the best measured (registry.PRESET_DEFAULTS)
    assert (sr["slt"], sr["slt_target"], sr["slt_horizon"], sr["augment"]) == ("True", "momentum", "10", "False")
    assert float(sr["best_success_mean"]) == pytest.approx(70) and float(sr["last_success_mean"]) == pytest.approx(60)
    assert sr["commits"] == "abcdef0" and ms["commits"] == ""  # config.json's git_commit, short
    assert ms["slt"] == "False" and ms["last_seeds"] == "" and float(ms["best_success_mean"]) == pytest.approx(86)
    # the authors' preset: momentum targets, T_G 10, neither view rotated
    assert (au["slt_target"], au["slt_horizon"], au["augment"], au["slt_target_augment"]) == (
        "momentum", "10", "False", "False")
    md = summary.path.read_text()
    verdict = next(line for line in md.splitlines() if line.startswith("**Verdict"))
    # the highest SLT mean (scenerep 70) against mst 86: 16 points below, the widened intervals
    assert "`scenerep` 70 ± 14" in verdict and "16 points below the best without it, `mst` 86 ± 6" in verdict
    rows_b = {r["method"]: r for r in _rows(tmp_path / "report" / "table3_test_best.csv")
              if r["scenario"] == "left_turn"}

    def widened(method: str, successes: int) -> tuple[float, float]:
        """The pooled Wilson interval widened to the cell's bootstrap over its two seeds."""
        lo, hi = wilson_interval(successes, 100)
        row = rows_b[method]
        return (min(lo, float(row["success_bootstrap_lo"]) / 100),
                max(hi, float(row["success_bootstrap_hi"]) / 100))

    (lo_s, hi_s), (lo_m, hi_m) = widened("scenerep", 70), widened("mst", 86)
    assert f"[{100 * lo_s:.0f}, {100 * hi_s:.0f}]" in verdict and f"[{100 * lo_m:.0f}, {100 * hi_m:.0f}]" in verdict
    assert ("are disjoint" in verdict) == (hi_s < lo_m or hi_m < lo_s)
    assert "The paper: Proposed 94, MST 88." in verdict
    assert "### roundabout_a" not in md.split("## The SLT question")[1].split("\n## ")[0]
    # the README's own block: replaced between its markers, the main block beside it untouched
    from scenerep.analysis.report import README_BEGIN, README_END, readme_block

    readme = tmp_path / "README.md"
    readme.write_text(f"{README_BEGIN}\nOLD TABLE\n{README_END}\ntext\n{SLT_README_BEGIN}\nSTALE\n{SLT_README_END}\nend\n")
    update_readme(readme, readme_block(md, "results/report"), slt_readme_block(md))
    text = readme.read_text()
    assert "STALE" not in text and "OLD TABLE" not in text and "#### left_turn (highway backend)" in text
    assert text.index(SLT_README_BEGIN) > text.index("\ntext\n") and text.endswith(f"{SLT_README_END}\nend\n")
    assert "No scenario has evaluated runs both with" in slt_readme_block("# Results report\n\n## Table III\n")


#: `scenerep` as Table II and Algorithm 1 read (its defaults before the SLT issue settled them):
#: online targets, both views rotated.
TABLE2_SLT = dict(slt_target="online", augment=True, slt_target_augment=True)


def test_each_agent_with_the_slt_gets_its_own_tg_line(tmp_path):
    root = tmp_path / "runs"
    authors = dict(slt_target="momentum", augment=False, slt_target_augment=False)  # as its config says
    for horizon, successes in ((3, 30), (10, 40)):
        _evaluate(_run(root, "scenerep-authors", "roundabout_c", 0, slt_horizon=horizon, **authors), successes)
        _evaluate(_run(root, "scenerep", "roundabout_c", 0, slt_horizon=horizon, **TABLE2_SLT), successes - 20)
    # No SLT, so no line of their own; each is T_G 0 of the SLT preset it trains alike with
    _evaluate(_run(root, "mst", "roundabout_c", 0), 5)  # the Table II scenerep's settings (rotation on)
    _evaluate(_run(root, "mst", "roundabout_c", 0, augment=False), 10)  # scenerep-authors' (rotation off)
    _evaluate(_run(root, "mst", "roundabout_c", 0, augment=False, n_step=4), 45)  # neither's
    build_report([root], tmp_path / "report", reps=REPS)
    lines: dict[str, list[tuple[str, str, float]]] = {}
    for r in _rows(tmp_path / "report" / "tg_success.csv"):
        lines.setdefault(r["line"], []).append((r["slt_horizon"], r["method"], float(r["success_mean"])))
    assert sorted(lines.values()) == [
        [("0", "mst", 10.0),
         ("3", "scenerep (slt_horizon 3, slt_target online, augment True, slt_target_augment True)", 20.0),
         ("10", "scenerep (slt_target online, augment True, slt_target_augment True)", 40.0)],
        [("0", "mst (augment False)", 20.0), ("3", "scenerep-authors (slt_horizon 3)", 60.0),
         ("10", "scenerep-authors", 80.0)]]


def test_a_plans_tg_sweep_draws_its_line_from_one_horizon_and_the_no_slt_twin(tmp_path):
    """One SLT horizon is a T_G line only where a plan's T_G sweep asks for it: then its
    T_G 0 is the no-SLT twin's run; the other SLT runs at one horizon stay out of the figure."""
    spec = tmp_path / "plan.toml"
    spec.write_text('name = "tg"\n[grid]\nagents = ["scenerep-authors"]\nscenarios = ["left_turn"]\nseeds = [0]\n'
                    '[[variants]]\nname = "tg0"\nsettings = { slt_horizon = 0 }\n'
                    '[[variants]]\nname = "tg3"\nsettings = { slt_horizon = 3 }\n'
                    '[train]\nsteps = 1000\n[settings]\nlr = 1e-4\ninit_alpha = 1.0\nn_step = 4\n'
                    '[evaluate]\ncheckpoints = ["best"]\n')
    root = tmp_path / "runs"
    authors = dict(slt_target="momentum", augment=False, slt_target_augment=False)
    _evaluate(_run(root, "scenerep-authors", "left_turn", 0, slt_horizon=3, n_step=4, **authors), 30)
    _evaluate(_run(root, "mst", "left_turn", 0, augment=False, n_step=4), 40)  # its T_G 0
    _evaluate(_run(root, "scenerep", "left_turn", 0, slt_horizon=3, **TABLE2_SLT), 20)  # no plan asks for it
    _evaluate(_run(root, "mst", "left_turn", 0), 25)
    build_report([root], tmp_path / "without", reps=REPS)
    assert not (tmp_path / "without" / "tg_success.csv").exists()  # one horizon each: no line
    build_report([root], tmp_path / "report", reps=REPS, plans=[spec])
    rows = _rows(tmp_path / "report" / "tg_success.csv")
    assert [(r["line"], r["slt_horizon"], r["method"], float(r["success_mean"])) for r in rows] == [
        ("1", "0", "mst (augment False, n_step 4)", 80.0),
        ("1", "3", "scenerep-authors (slt_horizon 3)", 60.0)]
    assert (tmp_path / "report" / "tg_success.png").exists()


def test_a_planned_tg0_trial_is_done_by_the_no_slt_presets_run_on_its_settings(tmp_path):
    """T_G 0 of an SLT preset trains exactly as its preset without the SLT (`test_training`), so
    the plan counts such a run, with the same settings otherwise, as that trial's."""
    spec = tmp_path / "plan.toml"
    spec.write_text('name = "tg"\n[grid]\nagents = ["scenerep-authors"]\nscenarios = ["left_turn"]\nseeds = [0]\n'
                    '[[variants]]\nname = "tg0"\nsettings = { slt_horizon = 0 }\n'
                    '[[variants]]\nname = "tg3"\nsettings = { slt_horizon = 3 }\n'
                    '[train]\nsteps = 1000\n[settings]\nlr = 1e-4\ninit_alpha = 1.0\n'
                    '[evaluate]\ncheckpoints = ["best"]\n[estimate]\nsteps_per_s = { scenerep-authors = 10 }\n')
    root = tmp_path / "runs"
    for settings in (dict(augment=False, n_step=4), dict(augment=True), dict(augment=False)):
        run = _run(root, "mst", "left_turn", 0, **settings)  # only the last has the trial's settings
        (run / "policy.pt").write_bytes(b"weights")
        _evaluate(run, 30)
    build_report([root], tmp_path / "report", reps=REPS, plans=[spec])
    rows = {r["variant"]: r for r in _rows(tmp_path / "report" / "plan_tg.csv")}
    assert (rows["tg0"]["done"], rows["tg0"]["missing"]) == ("0", "")
    assert (rows["tg3"]["done"], rows["tg3"]["missing"]) == ("", "0")


def test_cells_say_how_far_runs_that_stopped_early_got(tmp_path):
    root = tmp_path / "runs"

    def planned(run: Path, steps: int) -> Path:
        cfg = json.loads((run / "config.json").read_text())
        cfg["train"]["steps"] = steps
        (run / "config.json").write_text(json.dumps(cfg))
        return run

    _evaluate(planned(_run(root, "drq", "left_turn", 0, steps=38_000, **DRQ), 100_000), 20)  # stopped at 38k
    _evaluate(planned(_run(root, "mst", "left_turn", 0, steps=2_400), 2_500), 30)  # last row a logging interval short
    _evaluate(planned(_run(root, "scenerep", "left_turn", 0, steps=2_000), 2_000), 30)
    _evaluate(planned(_run(root, "scenerep", "left_turn", 1, steps=1_200), 2_000), 30)  # one of two seeds short
    summary = build_report([root], tmp_path / "report", reps=REPS)
    md = summary.path.read_text()
    rows = {r["method"]: r for r in _rows(tmp_path / "report" / "table3_test_best.csv")}
    assert (rows["drq"]["seeds_stopped_early"], rows["drq"]["min_steps_reached_stopped"],
            rows["drq"]["planned_steps"]) == ("1", "38000.0", "100000")
    assert rows["mst"]["seeds_stopped_early"] == "0" and rows["mst"]["min_steps_reached_stopped"] == ""
    assert rows["scenerep"]["seeds_stopped_early"] == "1"
    table = md.split("## Table III: test results (best checkpoint)")[1].split("\n## ")[0]
    assert "1 seed† · W [" in table and "<br>stopped at 38k of 100k steps" in table
    assert "1 of 2 seeds stopped early (1k of 2k steps)" in table
    assert table.count("<br>stopped at") + table.count("seeds stopped early") == 2  # not mst's 2 500 steps


def test_a_run_off_its_presets_own_defaults_says_so_even_alone(tmp_path):
    """A preset's own defaults (`PRESET_DEFAULTS`) name it, so a lone run off one is labelled
    by it: the small-CNN DrQ run, and an SLT preset's runs from before its defaults changed."""
    root = tmp_path / "runs"
    _evaluate(_run(root, "drq", "left_turn", 0, **{**DRQ, "batch_size": 32, "cnn_channels": [16, 32, 32, 64]}), 20)
    authors = dict(slt_target="momentum", augment=False, slt_target_augment=False)  # its defaults but T_G
    _evaluate(_run(root, "scenerep-authors", "left_turn", 0, slt_horizon=3, **authors), 20)
    _evaluate(_run(root, "mst", "left_turn", 0, batch_size=32), 20)  # not mst's own: one run, no label
    build_report([root], tmp_path / "report", reps=REPS)
    methods = {r["method"] for r in _rows(tmp_path / "report" / "table3_test_best.csv")}
    assert methods == {"drq (batch_size 32, cnn_channels 16/32/32/64)", "scenerep-authors (slt_horizon 3)", "mst"}


def test_the_readme_table_has_one_row_per_agent_with_its_settings_noted(tmp_path):
    """The README's Table III: per agent and scenario the method with the most seeds, its
    settings in a note; the mean over the five scenarios only where an agent has all five,
    the paper's beside it. The full Table III keeps a row per method."""
    from scenerep.analysis.report import readme_block

    root = tmp_path / "runs"
    for seed in (0, 1):
        _evaluate(_run(root, "mst", "left_turn", seed, augment=False), 40)
    _evaluate(_run(root, "mst", "left_turn", 0), 10)  # one seed at the defaults: not the representative
    for i, sc in enumerate(("left_turn", "double_merge", "roundabout_a", "roundabout_b", "roundabout_c")):
        _evaluate(None, 5 * i, agent="rdm", scenario=sc, folder=root / "rdm" / sc)
    summary = build_report([root], tmp_path / "report", reps=REPS)
    md = summary.path.read_text()
    block = readme_block(md, "results/report")
    rows = {line.split(" | ")[0]: line for line in block.splitlines() if line.startswith("| `")}
    assert set(rows) == {"| `rdm`", "| `mst`"}  # one row per agent
    assert "**80 ± 0** / 20 ± 0 / 0 ± 0 <sup>1</sup><br>2 seeds†" in rows["| `mst`"]
    assert "Settings: <sup>1</sup> `mst (augment False)`." in block
    assert rows["| `mst`"].endswith("| – |")  # not on all five scenarios: no mean
    assert rows["| `rdm`"].endswith("| **20.0**<br>paper 14.4 |")  # (0 + 10 + 20 + 30 + 40) / 5; paper 2, 0, 68, 2, 0
    full = md.split("## Table III: test results (best checkpoint)")[1].split("\n## ")[0]
    assert "| `mst` | **20** / 80 / 0" in full and "| `mst (augment False)` | **80 ± 0**" in full
