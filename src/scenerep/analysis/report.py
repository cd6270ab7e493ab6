"""`scenerep report`: the paper's result tables and figures from run folders and evaluations.

Every eval.json and every run folder (a folder with config.json and progress.csv) under
the folders given is read, whatever the layout: RUN/eval_<split>_<checkpoint>/eval.json
(the README's commands), results/rule_based/AGENT/SCENARIO/eval.json, and the sweep
engine's DIR/trials/ID/run/ beside DIR/trials/ID/eval_<split>_<checkpoint>/eval.json.
REPORT/report.md then holds, with a CSV per table and the PNG figures:

- Table III: test results (the paper's `tab:tab2`): success / collision / stagnation % per
  method and scenario, mean ± std over training seeds, with a Wilson interval over the
  pooled episodes and (rliable) a stratified-bootstrap interval over seeds; best and last
  checkpoints in two tables;
- Table IV: completion time (`table_4`) and Table V: ablations (`table_5`, when runs of
  the ablation presets exist), the paper's numbers beside ours;
- test success against the SLT horizon T_G, the training curves per scenario (Fig. 8),
  and (rliable) the interquartile mean and the probability of improvement over scenarios;
- every run found, and what was skipped or set aside as a duplicate, with the reason:
  nothing is counted silently.

A method is an agent plus the settings that tell its runs apart (`seeds.variant_labels`),
the traffic settings of the backend (`junctions`, `arrivals`, ...) among them; each
backend gets its own tables, since the paper's numbers are SMARTS's.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import re
import statistics
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from scenerep.analysis.curves import (
    curve_on_grid,
    differing_settings,
    mean_curve,
    plot_mean_curves,
    read_progress,
)
from scenerep.analysis.seeds import (
    RATES,
    SeedResult,
    evaluation_result,
    group_methods,
    settings_with_defaults,
    variant_labels,
)
from scenerep.runs import flat_settings, read_json
from scenerep.training.run_folder import CHECKPOINTS, kept_weights

if TYPE_CHECKING:
    from scenerep.sweep import Sweep, Trial

PAPER_FILE = Path(__file__).with_name("paper_results.json")
#: Training seeds per method and scenario in the paper ("each experiment is conducted 5 times").
PAPER_SEEDS = 5
#: The paper's scenarios, in its column order; others found come after them.
SCENARIO_ORDER = ("left_turn", "double_merge", "roundabout_a", "roundabout_b", "roundabout_c")
#: Row order: the random floor, the paper's (RDM, PPO, SAC, DrQ, DT, MST, Proposed), ours
#: beside, then the ablations.
AGENT_ORDER = ("random", "rdm", "careful", "ppo", "sac-lstm", "drq", "dt", "mst", "scenerep",
               "mst-no-ego-routes", "slt-no-routes", "mst-no-routes")
ABLATIONS = ("mst-no-ego-routes", "slt-no-routes", "mst-no-routes")
#: Table V's columns in the paper's order (Proposed, MST, Ego, N-SLT, N, SAC).
TABLE5_AGENTS = ("scenerep", "mst", "mst-no-ego-routes", "slt-no-routes", "mst-no-routes", "sac-lstm")
#: The paper's headline comparison (its Tables III and V: Proposed against MST): the MST
#: agent with the SLT (any preset that has one) and without it.
SLT_QUESTION_AGENTS = ("mst", "scenerep", "scenerep-authors")
#: The SLT settings a row of that comparison shows (agents without the SLT show none; the
#: critic's rotation, `augment`, and the n-step return have columns of their own).
SLT_COLUMNS = (("slt_target", "targets"), ("slt_horizon", "T_G"), ("slt_target_augment", "target rotation"))
#: Titles of report.md's sections that the README's SLT block copies.
SLT_TITLE = "## The SLT question"
TG_TITLE = "## Test success vs the SLT horizon T_G"
#: Folders that hold no eval.json or run folder of their own (walking them is slow).
_SKIP_DIRS = {"trajectories", "videos", "tensorboard", "checkpoints", "__pycache__"}
_RATE_NAMES = {"success_rate": "success", "collision_rate": "collision", "stagnation_rate": "stagnation"}
#: The files a report writes: removed from REPORT first, so no stale figure stays behind.
_OUTPUT_GLOBS = ("report.md", "table3_*.csv", "table4_*.csv", "table5_*.csv", "tg_*.csv", "tg_*.png",
                 "curves_*.png", "curves_*.csv", "aggregate_*.csv", "slt_question.csv", "runs.csv", "skipped.csv",
                 "duplicates.csv", "plan_*.csv", "ordering_*.csv")


# ----------------------------------------------------------------------------- reading

@dataclass(frozen=True)
class Problem:
    """A file or folder left out of every table, and why."""

    path: Path
    reason: str


@dataclass
class RunInfo:
    """A run folder: what trained, how far, which weights it kept, its evaluations."""

    path: Path
    agent: str
    scenario: str
    backend: str
    seed: int
    settings: dict[str, object]
    traffic: dict[str, object]
    steps: float
    progress: dict[str, list[float]]
    weights: list[str]
    evaluations: list[SeedResult] = field(default_factory=list)
    method: str = ""
    commits: tuple[str, ...] = ()  # config.json's git_commit and each resume's: the code that trained it

    @property
    def has_curve(self) -> bool:
        """Whether progress.csv logs the training success rate (dt, offline, does not)."""
        return any(not math.isnan(v) for v in self.progress.get("success_rate", []))


@dataclass
class Found:
    """Everything read under the report's folders."""

    roots: list[Path]
    evaluations: list[SeedResult]
    runs: list[RunInfo]
    problems: list[Problem]
    traffic: dict[Path, dict[str, object]]  # eval.json -> the traffic settings it was evaluated on
    methods: dict[Path, str] = field(default_factory=dict)  # eval.json -> method name
    differing: dict[str, list[str]] = field(default_factory=dict)  # agent -> settings telling its runs apart


def _walk(root: Path) -> Iterator[tuple[Path, set[str]]]:
    """(folder, its file names) under `root`, hidden folders and bulky outputs left out."""
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and d not in _SKIP_DIRS)
        yield Path(dirpath), set(filenames)


def _traffic(backend_kwargs: Any) -> dict[str, object]:
    """The backend settings an env ran with (junction model, arrivals, flow scale), flat."""
    if not isinstance(backend_kwargs, dict):
        return {}
    return {k: v if isinstance(v, (str, int, float, bool)) else json.dumps(v, sort_keys=True)
            for k, v in sorted(backend_kwargs.items())}


def _read_run(path: Path, files: set[str]) -> RunInfo | Problem | None:
    """A run folder, the problem that keeps it out, or None where `path` is no run at all
    (a config.json of something else, with no progress.csv)."""
    has_progress = "progress.csv" in files
    if "config.json" not in files:
        return Problem(path, "run folder without config.json (progress.csv only): agent, scenario and seed "
                             "unknown") if has_progress else None
    try:
        config = read_json(path / "config.json")
    except ValueError as exc:
        return Problem(path, str(exc)) if has_progress else None
    train = config.get("train") if isinstance(config, dict) else None
    if not isinstance(train, dict):
        return Problem(path, "config.json is not a run config (no \"train\" section)") if has_progress else None
    if not has_progress:
        return Problem(path, "partial run folder: config.json but no progress.csv (training logged no row)")
    bad = [k for k, kind in (("agent", str), ("scenario", str), ("seed", int))
           if not isinstance(train.get(k), kind) or isinstance(train.get(k), bool)]
    if bad:
        return Problem(path, f"config.json: train.{', train.'.join(bad)} missing or of the wrong type")
    try:
        progress = read_progress(path)
    except (ValueError, TypeError) as exc:
        return Problem(path, f"progress.csv: {exc}")
    steps = [s for s in progress.get("step", []) if not math.isnan(s)]
    if not steps:
        return Problem(path, "progress.csv has no step column")
    settings = settings_with_defaults(flat_settings(config))
    env = config.get("env") if isinstance(config.get("env"), dict) else {}
    return RunInfo(path=path, agent=train["agent"], scenario=train["scenario"],
                   backend=str(env.get("backend") or settings.get("backend", "highway")), seed=train["seed"],
                   settings=settings, traffic=_traffic(env.get("backend_kwargs", train.get("backend_kwargs"))),
                   steps=max(steps), progress=progress, weights=kept_weights(path),
                   commits=_commits(config))


def _commits(config: dict) -> tuple[str, ...]:
    """The commits that trained a run: config.json's `git_commit` (where it started) and each
    of its `resumes`' (`training.run_folder.resumed_config`)."""
    resumes = config.get("resumes") if isinstance(config.get("resumes"), list) else []
    found = [config.get("git_commit"), *(r.get("git_commit") for r in resumes if isinstance(r, dict))]
    return tuple(dict.fromkeys(c for c in found if isinstance(c, str) and c))


def _check_summary(summary: Any) -> str | None:
    """Why an eval.json cannot be counted (missing keys, 0 episodes, a rate off [0, 1]), or None."""
    if not isinstance(summary, dict):
        return "eval.json is not a JSON object"
    kinds = {"agent": str, "scenario": str, "split": str, "backend": str, "episodes": int,
             **{r: (int, float) for r in RATES}}
    missing = [k for k in kinds if k not in summary]
    if missing:
        return f"eval.json lacks {', '.join(missing)}"
    wrong = [k for k, kind in kinds.items() if not isinstance(summary[k], kind) or isinstance(summary[k], bool)]
    if wrong:
        return f"eval.json: {', '.join(wrong)} of the wrong type"
    if summary["episodes"] <= 0:
        return f"eval.json has {summary['episodes']} episodes"
    sim_errors = summary.get("sim_errors", 0)
    if not isinstance(sim_errors, int) or not 0 <= sim_errors < summary["episodes"]:
        return f"eval.json: sim_errors {sim_errors!r} of {summary['episodes']} episodes leaves none to count"
    off = [r for r in RATES if not 0.0 <= summary[r] <= 1.0]
    if off:
        return f"eval.json: {', '.join(off)} outside [0, 1]"
    ct = summary.get("completion_time_s")
    if ct is not None and not (isinstance(ct, dict) and isinstance(ct.get("mean"), (int, float))):
        return "eval.json: completion_time_s is neither null nor {mean, std}"
    run = summary.get("run")
    if run is not None and not (isinstance(run, dict) and isinstance(run.get("seed"), int)):
        return "eval.json: its run block has no integer seed"
    return None


def _owner(file: Path, candidates: set[Path]) -> Path | None:
    """The run folder an eval.json belongs to: RUN/eval.json, RUN/eval_x/eval.json, or
    TRIAL/run beside TRIAL/eval_x/eval.json (the sweep engine's layout)."""
    for d in (file.parent, file.parent.parent, file.parent.parent / "run"):
        if d in candidates:
            return d
    return None


def discover(dirs: list[Path]) -> Found:
    """Every eval.json and run folder under `dirs`, checked; what cannot be counted is a
    `Problem`. An evaluation of a skipped run folder is skipped too, and a trained agent's
    evaluation must name its seed and checkpoint. Errors: no folder exists, nothing found."""
    roots, problems = [], []
    for d in map(Path, dirs):
        if d.is_dir():
            roots.append(d.resolve())
        else:
            problems.append(Problem(d, "no such folder" if not d.exists() else "not a folder"))
    if not roots:
        raise ValueError(f"none of the folders exists: {', '.join(map(str, dirs))}")
    eval_files: set[Path] = set()
    run_dirs: dict[Path, set[str]] = {}
    for root in roots:
        for folder, files in _walk(root):
            if "eval.json" in files:
                eval_files.add(folder / "eval.json")
            if "config.json" in files or "progress.csv" in files:
                run_dirs[folder] = files
    runs: dict[Path, RunInfo] = {}
    bad_runs: dict[Path, str] = {}
    for path in sorted(run_dirs):
        got = _read_run(path, run_dirs[path])
        if isinstance(got, RunInfo):
            runs[path] = got
        elif isinstance(got, Problem):
            problems.append(got)
            bad_runs[path] = got.reason
    candidates = set(runs) | set(bad_runs)
    from scenerep.registry import LEARNED

    evaluations, traffic = [], {}
    with_skipped: set[Path] = set()  # run folders with an evaluation that is skipped
    for file in sorted(eval_files):
        owner = _owner(file, candidates)
        try:
            summary = read_json(file)
        except ValueError as exc:
            problems.append(Problem(file, str(exc)))
            with_skipped.add(owner)
            continue
        reason = _check_summary(summary)
        if reason is None and owner in bad_runs:
            reason = f"its run folder {owner.name} is skipped ({bad_runs[owner]})"
        if reason is not None:
            problems.append(Problem(file, reason))
            with_skipped.add(owner)
            continue
        r = evaluation_result(file, summary, owner)
        trained = r.seed is not None or summary["agent"] in LEARNED
        if trained and r.seed is None:
            reason = ("a trained agent's evaluation that names no run (no run block in eval.json, no run folder "
                      "above it): its training seed is unknown")
        elif trained and r.checkpoint not in CHECKPOINTS:
            reason = (f"checkpoint unknown ({r.checkpoint!r}): eval.json does not record it and its folder is "
                      "not named eval_<split>_<best|last>")
        if reason is not None:
            problems.append(Problem(file, reason))
            with_skipped.add(owner)
            continue
        evaluations.append(r)
        # A run is evaluated on its own traffic settings plus any override (`evaluate_run`), so
        # its config fills in what an older eval.json did not record (`junctions` before 52a6693).
        traffic[file] = {**(runs[owner].traffic if owner in runs else {}),
                         **_traffic((summary.get("env") or {}).get("backend_kwargs"))}
        if owner in runs:
            runs[owner].evaluations.append(r)
    for run in runs.values():
        if not run.evaluations:
            what = ("its evaluations are skipped (below)" if run.path in with_skipped else
                    "no evaluation beside it")
            problems.append(Problem(run.path, f"{what}: in no table" +
                                    (" (its training curve is drawn)" if run.has_curve else "")))
    if not evaluations and not runs:
        raise ValueError(f"no eval.json and no run folder (config.json + progress.csv) under "
                         f"{', '.join(map(str, dirs))}" + (f"; {len(problems)} skipped" if problems else ""))
    found = Found(roots, evaluations, list(runs.values()), problems, traffic)
    _name_methods(found)
    return found


def _name_methods(found: Found) -> None:
    """Method names for every evaluation and run: per agent, the settings (traffic
    included, a missing traffic key counting as `default`) that differ between them."""
    items: dict[str, list[tuple[object, dict[str, object]]]] = {}
    for r in found.evaluations:
        items.setdefault(r.summary["agent"], []).append((r, {**r.settings, **found.traffic[r.path]}))
    for run in found.runs:
        items.setdefault(run.agent, []).append((run, {**run.settings, **run.traffic}))
    for agent, pairs in items.items():
        keys = sorted({k for r in found.evaluations if r.summary["agent"] == agent for k in found.traffic[r.path]} |
                      {k for run in found.runs if run.agent == agent for k in run.traffic})
        dicts = [{**{k: "default" for k in keys}, **s} for _, s in pairs]
        labels = variant_labels(agent, dicts, defaults={k: "default" for k in keys})
        found.differing[agent] = [k for k in differing_settings(dicts) if k != "backend"]
        for (obj, _), label in zip(pairs, labels):
            if isinstance(obj, RunInfo):
                obj.method = label
            else:
                found.methods[obj.path] = label


# ----------------------------------------------------------------------------- the plan
# Which planned cells the folders hold (`--plan SPEC`): every trial of a sweep spec matched
# against the runs and evaluations found, so the report can say which seeds of which cells
# are done (trained, evaluated, weights kept), which lack weights or evaluations, which
# stopped early, which are missing, and how many CPU-hours the rest needs.

#: A run that logged this share of its planned steps counts as trained (its last row may
#: fall a logging interval short of the end).
TRAINED_SHARE = 0.99


def trained_to(run: RunInfo, steps: float) -> bool:
    """Whether `run` trained its planned `steps`: its last progress row is within
    `TRAINED_SHARE` of them, or within one logging interval (a DT's 2 500 updates logged
    every 200 end on a row at 2 400)."""
    logged = sorted(x for x in run.progress.get("step", []) if not math.isnan(x))
    interval = logged[-1] - logged[-2] if len(logged) >= 2 else 0.0  # progress.csv's row spacing
    return run.steps >= TRAINED_SHARE * steps or run.steps + interval > steps


@dataclass
class PlannedCell:
    """One planned cell of a sweep (agent, variant, scenario) and how far its seeds are."""

    agent: str
    variant: str | None
    scenario: str
    backend: str
    steps: int
    seeds: list[int]
    """Planned training seeds (a rule-based driver's cell: none)."""
    done: list[int] = field(default_factory=list)
    trained_only: list[int] = field(default_factory=list)
    """Trained, but without every planned evaluation."""
    no_weights: list[int] = field(default_factory=list)
    """Trained and evaluated, but no weights kept: reported, not re-evaluable."""
    partial: dict[int, float] = field(default_factory=dict)
    """Seed -> steps reached, for runs that stopped early."""
    evaluated: bool = False
    """A rule-based cell: its evaluation is there."""
    steps_per_s: float | None = None

    @property
    def learned(self) -> bool:
        return bool(self.seeds)

    @property
    def complete(self) -> bool:
        return len(self.done) == len(self.seeds) if self.learned else self.evaluated

    @property
    def missing(self) -> list[int]:
        started = {*self.done, *self.trained_only, *self.no_weights, *self.partial}
        return [s for s in self.seeds if s not in started]

    @property
    def remaining_steps(self) -> float:
        """Training steps still to run: the missing seeds', those without weights (to train
        again, so the cell can be re-evaluated) and the stopped runs' rest."""
        rest = sum(max(self.steps - reached, 0.0) for s, reached in self.partial.items() if s not in self.done)
        return (len(self.missing) + len(self.no_weights)) * self.steps + rest

    @property
    def hours(self) -> float | None:
        """Single-run CPU-hours for the rest at the cell's steps/s (None: no estimate)."""
        if not self.remaining_steps:
            return 0.0
        return self.remaining_steps / self.steps_per_s / 3600 if self.steps_per_s else None


def _trial_settings(trial: Trial) -> dict[str, object]:
    """The flat settings a run of `trial` records (as `report` reads them from config.json)."""
    from scenerep.sweep import trial_configs

    train, agent = trial_configs(trial)
    return settings_with_defaults(flat_settings({"train": asdict(train), "agent": asdict(agent)}))


def _traffic_of(trial: Trial) -> dict[str, object]:
    return _traffic(trial.train.get("backend_kwargs") or {})


def _same_method(run: RunInfo, want: dict[str, object], traffic: dict[str, object]) -> bool:
    """The run trained what the trial asks for: the same value of every setting both record
    (the seed and the planned steps included) and the same traffic."""
    if run.traffic != traffic:
        return False
    return all(repr(run.settings[k]) == repr(v) for k, v in want.items() if k in run.settings)


def _evaluated(run: RunInfo, trial: Trial) -> bool:
    ev = trial.evaluate
    return all(any(r.checkpoint == c and r.summary["split"] == ev.split and r.summary["episodes"] >= ev.episodes
                   for r in run.evaluations) for c in ev.checkpoints)


def plan_cells(found: Found, sweep: Sweep) -> list[PlannedCell]:
    """The sweep's cells in its order, each with the seeds `found` holds done or started, and
    its steps/s as the sweep prices it (`scenerep.sweep.trial_rate`), from the rates of the
    runs `found` holds of the sweep's trials in place of the sweep folder's own."""
    from scenerep.sweep import pooled_rates, rate_key, trial_rate

    cells: dict[tuple, PlannedCell] = {}
    first: dict[tuple, Trial] = {}
    measured: dict[tuple[str, str], dict[Path, float]] = {}
    for trial in sweep.trials:
        backend = str(trial.train.get("backend", "highway"))
        key = (trial.agent, trial.variant, trial.scenario)
        cell = cells.get(key)
        if cell is None:
            cell = cells[key] = PlannedCell(trial.agent, trial.variant, trial.scenario, backend, 0, [])
            first[key] = trial
        traffic = _traffic_of(trial)
        if not trial.learned:
            cell.evaluated = cell.evaluated or any(
                r.seed is None and r.summary["agent"] == trial.agent and r.summary["scenario"] == trial.scenario
                and r.summary.get("backend", "highway") == backend and r.summary["split"] == trial.evaluate.split
                and r.summary["episodes"] >= trial.evaluate.episodes and found.traffic.get(r.path, {}) == traffic
                for r in found.evaluations)
            continue
        want = _trial_settings(trial)
        cell.steps = int(want["steps"])
        cell.seeds.append(trial.seed)
        twin = _without_slt(trial.agent) if want.get("slt_horizon") == 0 else None  # T_G 0: no SLT

        def trains_it(run: RunInfo) -> bool:
            if run.agent == trial.agent:
                return _same_method(run, want, traffic)
            return run.agent == twin and run.traffic == traffic and _trains_alike(want, run.settings)

        matches = [run for run in found.runs if run.scenario == trial.scenario and run.backend == backend
                   and run.seed == trial.seed and trains_it(run)]
        for run in matches:
            if rate := committed_rate(run.path, trial.offline):
                measured.setdefault((rate_key(trial), trial.scenario), {})[run.path] = rate
        trained = [run for run in matches if trained_to(run, cell.steps)]
        evaluated = [run for run in trained if _evaluated(run, trial)]
        if any(run.weights for run in evaluated):
            cell.done.append(trial.seed)
        elif evaluated:
            cell.no_weights.append(trial.seed)
        elif trained:
            cell.trained_only.append(trial.seed)
        elif matches:
            cell.partial[trial.seed] = max(run.steps for run in matches)
    rates, own = pooled_rates(sweep, {k: list(v.values()) for k, v in measured.items()})
    for key, cell in cells.items():
        cell.steps_per_s = trial_rate(rates, first[key], sweep.scenario_cost, own)
    return list(cells.values())


def committed_rate(run: Path, offline: bool = False) -> float | None:
    """A run folder's training steps/s as the sweep measures its trial's (`measured_rates`):
    an online run's `run_rate`; an offline (DT) run's updates over the wall of collecting its
    dataset (its config's `dataset.meta.wall_s`) and of training, None without both."""
    from scenerep.sweep import run_rate

    progress = run / "progress.csv"
    if not progress.exists():
        return None
    if not offline:
        return run_rate(progress)
    try:
        collected = float(json.loads((run / "config.json").read_text())["dataset"]["meta"]["wall_s"])
        with open(progress, newline="") as f:
            last = list(csv.DictReader(f))[-1]
        return int(last["step"]) / (collected + float(last["wall_s"]))
    except (OSError, ValueError, KeyError, IndexError, TypeError):
        return None


# ----------------------------------------------------------------------------- statistics

def _rliable():
    """rliable's library and metrics modules, or None where it cannot be imported."""
    try:
        from rliable import library, metrics
    except Exception:  # noqa: BLE001 - not installed, or a dependency (arch, pandas) that fails to import
        return None
    return library, metrics


@contextlib.contextmanager
def _seeded(seed: int = 0) -> Iterator[None]:
    """numpy's global random state seeded (rliable's bootstrap draws from it), then restored,
    so a report's intervals are the same every time."""
    import numpy as np

    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _counted(r: SeedResult) -> int:
    """Episodes an evaluation's rates are over (those without a simulator error)."""
    return r.summary["episodes"] - r.summary.get("sim_errors", 0)


def _mean_std(values: list[float]) -> tuple[float, float | None]:
    """Mean and sample std (None for one value)."""
    return statistics.mean(values), statistics.stdev(values) if len(values) > 1 else None


@dataclass
class Cell:
    """One method on one scenario (split, checkpoint): its evaluations over seeds."""

    key: dict[str, object]
    results: list[SeedResult]
    trained: bool
    rates: dict[str, tuple[float, float | None]] = field(default_factory=dict)
    wilson: tuple[float, float] = (0.0, 1.0)
    bootstrap: tuple[float, float] | None = None
    time: tuple[float, float | None] | None = None  # mean, std over seeds of each seed's mean
    time_episode_std: float | None = None  # one seed: the std over its successful episodes
    time_seeds: int = 0
    off_route: float | None = None  # mean over seeds (None where an older eval.json lacks it)

    @property
    def seeds(self) -> int:
        return len(self.results)

    @property
    def interval(self) -> tuple[float, float]:
        """The success interval comparisons use: the Wilson interval over the pooled episodes,
        widened to cover the bootstrap interval over seeds where there is one, so that seeds
        which disagree (0, 0 and 62%) are not read as resolved on their pooled episodes alone."""
        if self.bootstrap is None:
            return self.wilson
        return min(self.wilson[0], self.bootstrap[0]), max(self.wilson[1], self.bootstrap[1])

    def resolved_from(self, other: Cell) -> bool:
        """Whether this cell's success and `other`'s are told apart: disjoint intervals."""
        (lo, hi), (other_lo, other_hi) = self.interval, other.interval
        return lo > other_hi or other_lo > hi

    @property
    def few_seeds(self) -> bool:
        """Fewer training seeds than the paper's 5 (rule-based drivers have none)."""
        return self.trained and self.seeds < PAPER_SEEDS


def make_cell(key: dict[str, object], results: list[SeedResult], rl: tuple[Any, Any] | None, reps: int) -> Cell:
    """A cell's statistics: each rate's mean ± std over seeds, the Wilson interval of success
    over the pooled episodes, rliable's stratified-bootstrap interval of the mean success
    over seeds (two seeds or more; `rl` None: skipped), and the completion time."""
    from scenerep.evaluation import wilson_interval

    cell = Cell(key, results, trained=any(r.seed is not None for r in results))
    cell.rates = {name: _mean_std([r.summary[name] for r in results]) for name in RATES}
    successes = sum(round(r.summary["success_rate"] * _counted(r)) for r in results)
    cell.wilson = wilson_interval(successes, sum(_counted(r) for r in results))
    if rl is not None and cell.trained and len(results) >= 2:
        import numpy as np

        scores = np.array([[r.summary["success_rate"]] for r in results])
        with _seeded():
            _, ci = rl[0].get_interval_estimates({"m": scores}, lambda s: np.array([s.mean()]), reps=reps)
        cell.bootstrap = (float(ci["m"][0][0]), float(ci["m"][1][0]))
    off = [r.summary.get("off_route_rate") for r in results]
    if all(isinstance(v, (int, float)) for v in off):
        cell.off_route = statistics.mean(off)
    times = [r.summary["completion_time_s"] for r in results if r.summary.get("completion_time_s")]
    if times:
        cell.time = _mean_std([t["mean"] for t in times])
        cell.time_seeds = len(times)
        if len(times) == 1 and isinstance(times[0].get("std"), (int, float)):
            cell.time_episode_std = float(times[0]["std"])
    return cell


# ----------------------------------------------------------------------------- formatting

def _pct(x: float | None, digits: int = 0) -> str:
    return "" if x is None else f"{100 * x:.{digits}f}"


def _pm(mean: float, std: float | None) -> str:
    """`56 ± 4` (percent), or `56` for one seed."""
    return _pct(mean) if std is None else f"{_pct(mean)} ± {_pct(std)}"


def _interval(ci: tuple[float, float] | None) -> str:
    return "" if ci is None else f"[{_pct(ci[0])}, {_pct(ci[1])}]"


def _md(head: list[str], rows: list[list[str]]) -> str:
    """A markdown table (a `|` inside a cell escaped)."""
    esc = [[c.replace("|", "\\|") for c in row] for row in rows]
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] +
                     ["| " + " | ".join(row) + " |" for row in esc])


def _write_csv(path: Path, head: list[str], rows: list[list[object]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        w.writerows([["" if v is None else (round(v, 4) if isinstance(v, float) else v) for v in row]
                     for row in rows])


def _pct_pair(pair: tuple[float, float] | None) -> list[float | None]:
    """An interval as two CSV percent columns (empty when there is none)."""
    return [None, None] if pair is None else [100 * pair[0], 100 * pair[1]]


def _rate_columns(cell: Cell, names: tuple[str, ...] = RATES) -> list[float | None]:
    """Mean and std (percent) of each rate, for a CSV row."""
    return [v for name in names for v in (100 * cell.rates[name][0],
                                          None if cell.rates[name][1] is None else 100 * cell.rates[name][1])]


def _paper_columns(pv: dict | None, keys: tuple[str, ...]) -> list[object]:
    return [pv[k] if pv else None for k in keys]


def _scenario_rank(scenario: str) -> tuple[int, str]:
    return (SCENARIO_ORDER.index(scenario) if scenario in SCENARIO_ORDER else len(SCENARIO_ORDER), scenario)


def _seeds_text(cell: Cell) -> str:
    if not cell.trained:
        return "rule-based"
    return f"{cell.seeds} seed{'s' if cell.seeds != 1 else ''}{'†' if cell.few_seeds else ''}"


# ----------------------------------------------------------------------------- the report

@dataclass
class ReportSummary:
    """What `build_report` wrote, for the CLI's one line."""

    path: Path
    cells: int
    runs: int
    skipped: int
    duplicates: int
    files: list[Path]


def load_paper() -> dict[str, Any]:
    """The paper's typed tables (paper_results.json), with `agent_to_paper`: our agent -> its name."""
    paper = json.loads(PAPER_FILE.read_text())
    paper["agent_to_paper"] = {agent: name for name, agent in paper["methods"].items()}
    return paper


def _paper_cell(paper: dict, table: str, agent: str, scenario: str) -> tuple[str | None, dict | None]:
    """(the paper's method name, its numbers) for one of our agents on a scenario in a table."""
    name = paper["agent_to_paper"].get(agent)
    if name is None:
        return None, None
    return name, paper["tables"][table]["rows"].get(name, {}).get(scenario)


def _scenario_order(names: set[str]) -> list[str]:
    return [s for s in SCENARIO_ORDER if s in names] + sorted(names - set(SCENARIO_ORDER))


def _method_order(methods: dict[str, str]) -> list[str]:
    """Method names (-> agent) in row order: by agent as the paper lists them, then by name."""
    rank = {a: i for i, a in enumerate(AGENT_ORDER)}
    return sorted(methods, key=lambda m: (rank.get(methods[m], len(rank)), methods[m], m != methods[m], m))


def _has_slt(agent: str) -> bool:
    from scenerep.registry import has_slt  # lazy: the registry imports the whole stack

    return has_slt(agent)


def _without_slt(agent: str) -> str | None:
    from scenerep.registry import without_slt  # lazy, as above

    return without_slt(agent)


def _trains_alike(with_slt: dict[str, object], plain: dict[str, object]) -> bool:
    """Flat settings of an SLT preset's run and of its no-SLT twin's (`_without_slt`) that
    train alike once the SLT is off: equal in everything but the agent, the seed and the
    SLT's own settings."""
    def rest(s: dict[str, object]) -> dict[str, str]:
        return {k: repr(v) for k, v in s.items() if k not in ("agent", "seed") and not k.startswith("slt_")}

    return rest(with_slt) == rest(plain)


def _seed_count(n: int) -> str:
    return f"{n} seed{'s' if n != 1 else ''}"


def _success_curves(groups: dict[str, list[RunInfo]]) -> tuple[Any, dict[str, tuple]]:
    """A step grid of 200 points over the longest run, and per label the `mean_curve` of its
    runs' training success on it (Fig. 8 and the T_G figure's curves)."""
    import numpy as np

    grid = np.linspace(0, max(r.steps for runs in groups.values() for r in runs), 201)[1:]
    return grid, {label: mean_curve([curve_on_grid(r.progress, "success_rate", grid) for r in runs])
                  for label, runs in groups.items()}


class _Report:
    """Builds report.md section by section from what `discover` found."""

    def __init__(self, found: Found, out: Path, split: str, checkpoint: str, reps: int,
                 plans: list[Sweep] | None = None):
        self.found, self.out, self.split, self.checkpoint, self.reps = found, out, split, checkpoint, reps
        self.plans = list(plans or [])
        self.other = "last" if checkpoint == "best" else "best"
        self.paper = load_paper()
        self.rl = _rliable()
        self.groups, self.duplicates = group_methods(found.evaluations, lambda r: found.methods[r.path])
        self.cells: dict[tuple, Cell] = {}
        for key, results in self.groups:
            if key["split"] != split:
                continue
            if key["checkpoint"] in (checkpoint, self.other, "-"):
                self.cells[tuple(key.values())] = make_cell(key, results, self.rl, reps)
        self.backends = sorted({k["backend"] for k in (c.key for c in self.cells.values())} |
                               {run.backend for run in found.runs}, key=lambda b: (b != "highway", b))
        self.files: list[Path] = []
        self.lines: list[str] = []
        self.run_of = {r.path: run for run in found.runs for r in run.evaluations}  # eval.json -> its run

    # -- helpers

    def table_cells(self, backend: str, checkpoint: str) -> dict[tuple[str, str], Cell]:
        """(method, scenario) -> cell of one backend's table; rule-based cells (no
        checkpoint) appear in the tables of both checkpoints."""
        return {(c.key["method"], c.key["scenario"]): c for c in self.cells.values()
                if c.key["backend"] == backend and c.key["checkpoint"] in (checkpoint, "-")}

    def show(self, path: Path) -> str:
        """A path relative to the folder given that holds it (its name first)."""
        path = Path(path)
        for root in sorted(self.found.roots, key=lambda r: len(r.parts)):
            try:
                return str(Path(root.name) / path.resolve().relative_to(root))
            except ValueError:
                continue
        return str(path)

    def stopped(self, cell: Cell) -> tuple[list[RunInfo], float | None]:
        """The runs behind a cell that stopped short of their planned steps (config.json's
        `steps`; a run whose last progress row is within a logging interval of it, or within
        `TRAINED_SHARE`, counts as finished), and the planned steps."""
        runs = [self.run_of[r.path] for r in cell.results if r.path in self.run_of]
        short, planned = [], None
        for run in runs:
            steps = run.settings.get("steps")
            if isinstance(steps, (int, float)) and not isinstance(steps, bool) and steps > 0:
                planned = steps if planned is None else max(planned, steps)
                if not trained_to(run, steps):
                    short.append(run)  # short by more than its last row's logging interval
        return short, planned

    def stopped_text(self, cell: Cell, short: list[RunInfo], planned: float | None) -> str:
        """`stopped at 38k of 100k steps` (one seed) or `2 of 3 seeds stopped early (38-78k of
        100k steps)`, from `stopped(cell)`; "" where every run behind the cell trained its
        planned steps."""
        if not short or planned is None:
            return ""
        k = lambda x: f"{x / 1000:.0f}k" if x >= 1000 else f"{x:.0f}"  # noqa: E731
        reached = sorted(run.steps for run in short)
        span = k(reached[0]) if len(reached) == 1 else f"{k(reached[0])}-{k(reached[-1])}"
        if cell.seeds == 1:
            return f"stopped at {span} of {k(planned)} steps"
        return f"{len(short)} of {cell.seeds} seeds stopped early ({span} of {k(planned)} steps)"

    def result_text(self, c: Cell, agent: str, scenario: str, note: str = "") -> str:
        """A Table III cell: **success** / collision / stagnation % (off-route where not 0),
        then `note`, the seeds and intervals, how far short runs got, and the paper's numbers."""
        _, pv = _paper_cell(self.paper, "test_results", agent, scenario)
        paper = f"<br>paper {pv['success']} / {pv['collision']} / {pv['stagnation']}" if pv else ""
        rt = c.rates
        off = f" (off-route {_pct(c.off_route)})" if c.off_route and round(100 * c.off_route) else ""
        stopped = self.stopped_text(c, *self.stopped(c))
        return (f"**{_pm(*rt['success_rate'])}** / {_pm(*rt['collision_rate'])} / "
                f"{_pm(*rt['stagnation_rate'])}{off}{note}<br>{_seeds_text(c)} · W {_interval(c.wilson)}"
                + (f" · B {_interval(c.bootstrap)}" if c.bootstrap else "")
                + (f"<br>{stopped}" if stopped else "") + paper)

    def csv(self, name: str, head: list[str], rows: list[list[object]]) -> str:
        path = self.out / name
        _write_csv(path, head, rows)
        self.files.append(path)
        return name

    def add(self, *text: str) -> None:
        self.lines.extend(text)

    # -- sections

    def header(self) -> None:
        f = self.found
        other_splits = sorted({r.summary["split"] for r in f.evaluations} - {self.split})
        self.add("# Results report", "",
                 f"Read from {', '.join(f'`{self.show(r)}`' for r in f.roots)}: {len(f.evaluations)} evaluations, "
                 f"{len(f.runs)} run folders; {len(f.problems)} skipped and {len(self.duplicates)} duplicate "
                 "evaluations set aside (sections at the end)."
                 + (f" Evaluations on the {', '.join(other_splits)} split are listed under Runs only."
                    if other_splits else ""), "",
                 f"Protocol (the paper's): the {self.split} split, the **{self.checkpoint}** checkpoint of each "
                 f"training run; the {self.other} checkpoint gets a second Table III. Each cell is a mean ± "
                 "sample std over training seeds of each seed's rate; a rule-based driver (no training seed) is "
                 f"one evaluation. † marks fewer seeds than the paper's {PAPER_SEEDS}. W: the Wilson 95% "
                 "interval of success over the pooled episodes of all seeds. B: rliable's stratified-bootstrap "
                 f"95% interval of the mean success over seeds ({self.reps} resamples; two seeds or more). "
                 "`paper`: the paper's number for that method and scenario (SMARTS; one number, no spread).", "")
        if self.rl is None:
            self.add("**rliable could not be imported**: the bootstrap intervals (B), the interquartile mean "
                     "and the probability of improvement are skipped, and the order check and the SLT verdicts "
                     "use the Wilson intervals alone (`pip install rliable`).", "")
        differing = [f"{agent}: {', '.join(keys)}" for agent, keys in
                     sorted(self.found.differing.items(), key=lambda kv: AGENT_ORDER.index(kv[0])
                            if kv[0] in AGENT_ORDER else len(AGENT_ORDER)) if keys]
        if differing:
            self.add("Methods: an agent, plus the settings that tell its runs apart where they are off today's "
                     "default (a traffic setting reads `default` where a run set none). Settings that differ "
                     f"between an agent's runs: {'; '.join(differing)}.", "")

    def table3(self, checkpoint: str) -> int:
        """Table III for one checkpoint, a table per backend; returns its cell count."""
        title = "test results" if self.split == "test" else f"{self.split} results"
        self.add(f"## Table III: {title} ({checkpoint} checkpoint)", "",
                 "The paper's `tab:tab2`. Per cell: **success** / collision / stagnation % (and off-route, where "
                 "not 0: the rest), the seeds, W and B intervals of success, how far its runs got where one "
                 "stopped short of its planned steps, and the paper's success / collision / stagnation where it "
                 "has that method and scenario (all its numbers: last section).", "")
        rows_csv: list[list] = []

        def cell_text(backend: str, m: str, agent: str, s: str, c) -> str:
            pname, pv = _paper_cell(self.paper, "test_results", agent, s)
            short, planned = self.stopped(c)
            rows_csv.append([backend, m, agent, s, self.split, c.key["checkpoint"], c.seeds,
                             " ".join("-" if r.seed is None else str(r.seed) for r in c.results),
                             sum(_counted(r) for r in c.results), *_rate_columns(c),
                             None if c.off_route is None else 100 * c.off_route,
                             *_pct_pair(c.wilson), *_pct_pair(c.bootstrap), c.few_seeds,
                             pname if pv else None,
                             *_paper_columns(pv, ("success", "collision", "stagnation")),
                             " ".join(self.show(r.path) for r in c.results), len(short),
                             min((run.steps for run in short), default=None), planned])
            return self.result_text(c, agent, s)

        self.method_grids(checkpoint, cell_text)
        count = len(rows_csv)
        name = self.csv(f"table3_{self.split}_{checkpoint}.csv",
                        ["backend", "method", "agent", "scenario", "split", "checkpoint", "seeds", "seed_list",
                         "episodes", "success_mean", "success_std", "collision_mean", "collision_std",
                         "stagnation_mean", "stagnation_std", "off_route_mean", "success_wilson_lo", "success_wilson_hi",
                         "success_bootstrap_lo", "success_bootstrap_hi", "fewer_seeds_than_paper", "paper_method",
                         "paper_success", "paper_collision", "paper_stagnation", "evaluations",
                         "seeds_stopped_early", "min_steps_reached_stopped", "planned_steps"], rows_csv)
        if not rows_csv:
            self.add(f"No {self.split} evaluation of a {checkpoint} checkpoint was found.", "")
        self.add(f"CSV (percent): `{name}`.", "")
        return count

    def method_grids(self, checkpoint: str, cell_text) -> None:
        """Per backend, a markdown grid of methods x scenarios (Tables III and IV):
        `cell_text(backend, method, agent, scenario, cell)` writes each cell that has
        results (and records its CSV row); an empty cell reads `–`."""
        for backend in self.backends:
            cells = self.table_cells(backend, checkpoint)
            if not cells:
                continue
            scenarios = _scenario_order({s for _, s in cells})
            agents = {m: c.key["agent"] for (m, _), c in cells.items()}
            rows = [[f"`{m}`", *(cell_text(backend, m, agents[m], s, cells[(m, s)]) if (m, s) in cells else "–"
                                 for s in scenarios)] for m in _method_order(agents)]
            self.add(f"### {backend} backend", "", _md(["method", *scenarios], rows), "")

    def representative(self, backend: str, checkpoint: str) -> dict[tuple[str, str], Cell]:
        """(agent, scenario) -> the one cell standing for that agent in comparisons with the
        paper: its method with the most seeds (then the most test episodes, then the name
        closest to the plain agent)."""
        def rank(c: Cell) -> tuple[int, int, int]:
            return c.seeds, sum(_counted(r) for r in c.results), -len(str(c.key["method"]))

        best: dict[tuple[str, str], Cell] = {}
        for (_, sc), c in self.table_cells(backend, checkpoint).items():
            key = (str(c.key["agent"]), sc)
            if key not in best or rank(c) > rank(best[key]):
                best[key] = c
        return best

    def table3_by_agent(self) -> None:
        """Table III with one row per agent (the README's table): in each scenario the agent's
        representative method, as the paper's order below compares them; a method off the
        agent's plain defaults is named by a note under the table. The mean over the five
        scenarios, where an agent has all five, with the paper's beside it."""
        self.add(f"{BY_AGENT_TITLE} ({self.checkpoint} checkpoint)", "",
                 "One row per agent. Each cell is the agent's method with the most seeds on that scenario "
                 "(then the most test episodes), the one the paper's order of methods compares; a number names "
                 "its settings below the table. The full Table III of the report has a row per method. "
                 "Per cell: **success** / collision / stagnation % (and off-route, where not 0: the rest), the "
                 "seeds (†: fewer than the paper's 5), W (Wilson, pooled episodes) and B (bootstrap over seeds) "
                 "95% intervals of success, how far its runs got where one stopped short, and the paper's "
                 "success / collision / stagnation. "
                 f"Mean: success over the {len(SCENARIO_ORDER)} scenarios where the agent has all of them, "
                 "the paper's beside it.", "")
        for backend in self.backends:
            cells = self.representative(backend, self.checkpoint)
            if not cells:
                continue
            scenarios = _scenario_order({s for _, s in cells})
            agents = _method_order({a: a for a, _ in cells})
            notes: dict[str, int] = {}
            rows = []
            for agent in agents:
                row = [f"`{agent}`"]
                for sc in scenarios:
                    c = cells.get((agent, sc))
                    if c is None:
                        row.append("–")
                        continue
                    method = str(c.key["method"])
                    note = f" <sup>{notes.setdefault(method, len(notes) + 1)}</sup>" if method != agent else ""
                    row.append(self.result_text(c, agent, sc, note))
                row.append(self._five_mean(agent, cells))
                rows.append(row)
            self.add(f"### {backend} backend", "", _md(["agent", *scenarios, "mean"], rows), "")
            if notes:
                self.add("Settings: " + "; ".join(f"<sup>{n}</sup> `{m}`" for m, n in notes.items()) + ".", "")

    def _five_mean(self, agent: str, cells: dict[tuple[str, str], Cell]) -> str:
        """Mean test success over the paper's five scenarios (and the paper's), or `–`."""
        if not all((agent, sc) in cells for sc in SCENARIO_ORDER):
            return "–"
        ours = statistics.mean(cells[(agent, sc)].rates["success_rate"][0] for sc in SCENARIO_ORDER)
        papers = [_paper_cell(self.paper, "test_results", agent, sc)[1] for sc in SCENARIO_ORDER]
        paper = (f"<br>paper {statistics.mean(float(pv['success']) for pv in papers):.1f}"
                 if all(papers) else "")
        return f"**{100 * ours:.1f}**{paper}"

    def ordering(self) -> None:
        """Where the paper's order of methods holds on our scenarios: every pair of agents
        the paper ranks on a scenario, ours beside it, with each cell's interval of success
        (`Cell.interval`; disjoint intervals: a difference these runs resolve)."""
        self.add(f"{ORDERING_TITLE} ({self.checkpoint} checkpoint)", "",
                 "For every pair of our agents that the paper ranks on a scenario (its Table III success), "
                 "our success with its interval: the Wilson 95% interval over the pooled test episodes, "
                 "widened to cover the bootstrap interval over seeds (B) where the cell has two seeds or more, "
                 "so it carries the spread between seeds as well as the episodes' noise. **holds**: ours in "
                 "the paper's order with disjoint intervals; *holds, within noise*: in its order, intervals "
                 "overlapping; *reversed, within noise*; **reversed**: the other order, disjoint intervals. "
                 "Each agent is represented by its method with the most seeds (named in the row).", "")
        rows_csv, tables, bullets = [], [], []
        for backend in self.backends:
            cells = self.representative(backend, self.checkpoint)
            rows, against = [], []
            for sc in _scenario_order({s for _, s in cells}):
                ranked = []
                for (agent, s), c in cells.items():
                    _, pv = _paper_cell(self.paper, "test_results", agent, sc)
                    if s == sc and pv:
                        ranked.append((float(pv["success"]), agent, c))
                ranked.sort(key=lambda t: (-t[0], t[1]))
                for i, (pa, a, ca) in enumerate(ranked):
                    for pb, b, cb in ranked[i + 1:]:
                        if pa == pb:
                            continue
                        ma, mb = ca.rates["success_rate"][0], cb.rates["success_rate"][0]
                        ia, ib = ca.interval, cb.interval
                        apart = ca.resolved_from(cb)
                        verdict = ("**holds**" if apart else "*holds, within noise*") if ma > mb else \
                            ("**reversed**" if apart else "*reversed, within noise*")
                        if ma == mb:
                            verdict = "*tied*"
                        if verdict == "**reversed**":
                            against.append(f"{sc}: `{a}` {_pct(ma)} {_interval(ia)} below `{b}` {_pct(mb)} "
                                           f"{_interval(ib)} (paper {pa:.0f} > {pb:.0f})")
                        rows.append([sc, f"`{a}` > `{b}` ({pa:.0f} > {pb:.0f})",
                                     f"`{ca.key['method']}` {_pct(ma)} {_interval(ia)}, {_seeds_text(ca)}",
                                     f"`{cb.key['method']}` {_pct(mb)} {_interval(ib)}, {_seeds_text(cb)}", verdict])
                        rows_csv.append([backend, sc, a, b, pa, pb, ca.key["method"], cb.key["method"],
                                         100 * ma, 100 * mb, *_pct_pair(ca.wilson), *_pct_pair(cb.wilson),
                                         *_pct_pair(ia), *_pct_pair(ib), verdict.strip("*")])
            if rows:
                held = sum("holds" in r[-1] for r in rows)
                resolved = sum(r[-1] == "**holds**" for r in rows)
                bullets.append(f"- **{backend}**: {held} of {len(rows)} pairs in the paper's order, {resolved} of "
                               f"them resolved; {len(against)} resolved against it"
                               + (": " + "; ".join(against) + "." if against else "."))
                tables += [f"### {backend} backend", "",
                           _md(["scenario", "paper", "higher in the paper (ours)", "lower in the paper (ours)",
                                "on our runs"], rows), ""]
        if not rows_csv:
            self.add("No scenario has two of our agents that the paper ranks.", "")
            return
        self.add(*bullets, "", *tables)
        name = self.csv(f"ordering_{self.split}_{self.checkpoint}.csv",
                        ["backend", "scenario", "agent_a", "agent_b", "paper_a", "paper_b", "method_a", "method_b",
                         "success_a", "success_b", "wilson_a_lo", "wilson_a_hi", "wilson_b_lo", "wilson_b_hi",
                         "interval_a_lo", "interval_a_hi", "interval_b_lo", "interval_b_hi", "verdict"], rows_csv)
        self.add(f"CSV (percent): `{name}`.", "")

    def table4(self) -> None:
        """Table IV: completion time of the successful episodes, mean ± std over seeds."""
        self.add(f"## Table IV: completion time ({self.checkpoint} checkpoint)", "",
                 "The paper's `table_4`: seconds to the goal over the successful test episodes. Ours: mean ± std "
                 "over seeds of each seed's mean (one seed: its mean, and the std over its episodes).", "")
        rows_csv: list[list] = []

        def cell_text(backend: str, m: str, agent: str, s: str, c) -> str:
            _, pv = _paper_cell(self.paper, "completion_time", agent, s)
            paper = f"<br>paper {pv['mean']:.1f} ± {pv['std']:.1f}" if pv else ""
            rows_csv.append([backend, m, agent, s, self.split, c.key["checkpoint"], c.seeds, c.time_seeds,
                             *(c.time or (None, None)), c.time_episode_std,
                             *_paper_columns(pv, ("mean", "std"))])
            if c.time is None:
                return f"no success<br>{_seeds_text(c)}" + paper
            mean, std = c.time
            t = f"{mean:.1f}" + (f" ± {std:.1f}" if std is not None else
                                 f" (episodes' std {c.time_episode_std:.1f})"
                                 if c.time_episode_std is not None else "")
            with_success = f" ({c.time_seeds} with a success)" if c.trained and c.time_seeds < c.seeds else ""
            return f"{t}<br>{_seeds_text(c)}{with_success}" + paper

        self.method_grids(self.checkpoint, cell_text)
        name = self.csv(f"table4_{self.split}_{self.checkpoint}.csv",
                        ["backend", "method", "agent", "scenario", "split", "checkpoint", "seeds",
                         "seeds_with_success", "time_mean_s", "time_std_over_seeds_s", "time_std_over_episodes_s",
                         "paper_mean_s", "paper_std_s"], rows_csv)
        self.add(f"CSV: `{name}`.", "")

    def table5(self) -> None:
        """Table V: the ablation presets beside scenerep, mst and sac-lstm, on the scenarios
        where an ablation preset has an evaluation."""
        rows_csv, blocks = [], []
        for backend in self.backends:
            cells = self.table_cells(backend, self.checkpoint)
            scenarios = _scenario_order({s for (_, s), c in cells.items() if c.key["agent"] in ABLATIONS})
            for s in scenarios:
                rows = []
                for agent in TABLE5_AGENTS:
                    pname, pv = _paper_cell(self.paper, "ablations", agent, s)
                    here = {m: c for (m, sc), c in cells.items() if sc == s and c.key["agent"] == agent}
                    for m in _method_order({m: agent for m in here}) or [None]:
                        c = here.get(m) if m else None
                        rt = c.rates if c else None
                        rows.append([pname or agent, f"`{m}`" if m else "–", _seeds_text(c) if c else "",
                                     _pm(*rt["success_rate"]) if c else "", _pm(*rt["collision_rate"]) if c else "",
                                     str(pv["success"]) if pv else "", str(pv["collision"]) if pv else ""])
                        if c:
                            rows_csv.append([backend, s, pname, m, agent, c.seeds,
                                             *_rate_columns(c, ("success_rate", "collision_rate")),
                                             *_paper_columns(pv, ("success", "collision"))])
                blocks.append((backend, s, rows))
        if not blocks:
            return
        self.add(f"## Table V: ablations ({self.checkpoint} checkpoint)", "",
                 "The paper's `table_5` (its columns Proposed, MST, Ego, N-SLT, N, SAC are our scenerep, mst, "
                 "mst-no-ego-routes, slt-no-routes, mst-no-routes, sac-lstm), on the scenarios where an ablation "
                 "preset was evaluated. Success and collision %, mean ± std over seeds.", "")
        for backend, s, rows in blocks:
            self.add(f"### {s} ({backend} backend)", "",
                     _md(["paper column", "method", "seeds", "success %", "collision %", "paper success %",
                          "paper collision %"], rows), "")
        name = self.csv(f"table5_{self.split}_{self.checkpoint}.csv",
                        ["backend", "scenario", "paper_column", "method", "agent", "seeds", "success_mean",
                         "success_std", "collision_mean", "collision_std", "paper_success", "paper_collision"],
                        rows_csv)
        self.add(f"CSV: `{name}`.", "")

    def no_slt_twin(self, c: Cell) -> Cell | None:
        """The cell of `c`'s preset without the SLT (`_without_slt`) on `c`'s scenario and
        checkpoint whose runs train alike at T_G 0 (`_trains_alike`, the same traffic)."""
        twin = _without_slt(str(c.key["agent"]))
        for d in self.cells.values():
            if (d.key["agent"] == twin and all(d.key[k] == c.key[k] for k in ("backend", "scenario", "checkpoint"))
                    and self.found.traffic[d.results[0].path] == self.found.traffic[c.results[0].path]
                    and _trains_alike(c.results[0].settings, d.results[0].settings)):
                return d
        return None

    def planned_tg(self, c: Cell) -> bool:
        """Whether `c`'s runs train a trial of a plan's T_G sweep: a trial that sets
        `slt_horizon` (as experiments/tg_sweep.toml's variants do), with the same settings and traffic."""
        for sweep in self.plans:
            for trial in sweep.trials:
                if (trial.agent != c.key["agent"] or trial.scenario != c.key["scenario"]
                        or str(trial.train.get("backend", "highway")) != c.key["backend"]
                        or "slt_horizon" not in trial.settings):
                    continue
                want, traffic = _trial_settings(trial), _traffic_of(trial)
                if any((run := self.run_of.get(r.path)) is not None and _same_method(run, want, traffic)
                       for r in c.results):
                    return True
        return False

    def tg_curves(self, line: int, scenario: str, backend: str, points: dict[int, Cell]) -> tuple[str, str | None]:
        """One T_G line's training success curves, a curve per T_G: (alt text, PNG name), or no
        PNG where none of its runs logs a training curve."""
        groups = {}
        for x in sorted(points):
            runs = [run for r in points[x].results if (run := self.run_of.get(r.path)) and run.has_curve]
            if runs:
                groups[f"T_G {x}, {points[x].key['agent']} ({_seed_count(len(runs))})"] = runs
        alt = f"training curves of T_G line {line}"
        if not groups:
            return alt, None
        grid, curves = _success_curves(groups)
        png = self.out / f"tg_curves_line{line}.png"
        plot_mean_curves(grid, curves, png, f"T_G line {line}: {scenario} ({backend} backend)")
        self.files.append(png)
        return alt, png.name

    def tg(self) -> None:
        """Test success against the SLT horizon T_G (the paper's T_G figure), where runs of an
        agent with the SLT (scenerep, scenerep-authors) differing in `slt_horizon` were
        evaluated; one line per scenario, agent and the other settings that tell its runs apart."""
        series: dict[tuple, dict[int, Cell]] = {}
        for c in self.cells.values():
            agent = str(c.key["agent"])
            if not _has_slt(agent) or c.key["checkpoint"] != self.checkpoint:
                continue
            others = [k for k in self.found.differing.get(agent, []) if k != "slt_horizon"]
            s = {**c.results[0].settings, **self.found.traffic[c.results[0].path]}
            if "slt_horizon" in s:
                rest = (agent, *(repr(s.get(k)) for k in others))  # the same agent and other settings: one line
                series.setdefault((c.key["backend"], c.key["scenario"], rest), {})[int(s["slt_horizon"])] = c
        # A line needs two horizons of its own, or one that a T_G sweep of a plan (`--plan`) asks for
        series = {k: v for k, v in series.items() if len(v) >= 2 or any(map(self.planned_tg, v.values()))}
        for points in series.values():  # T_G 0 is the no-SLT preset on the same settings, where that was run
            twin = None if 0 in points else self.no_slt_twin(next(iter(points.values())))
            if twin is not None:
                points[0] = twin
        series = {k: v for k, v in series.items() if len(v) >= 2}
        if not series:
            return
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.0, 3.8))
        rows, rows_csv, curve_links = [], [], []
        for i, ((backend, scenario, rest), points) in enumerate(sorted(series.items(), key=lambda kv: (
                self.backends.index(kv[0][0]), _scenario_rank(kv[0][1]), kv[0][2]))):
            xs = sorted(points)
            curve_links.append(self.tg_curves(i + 1, scenario, backend, points))
            means = [100 * points[x].rates["success_rate"][0] for x in xs]
            stds = [100 * (points[x].rates["success_rate"][1] or 0.0) for x in xs]
            label = f"line {i + 1}: {scenario} ({backend}), {rest[0]}"  # rest[0]: the agent
            ax.errorbar(xs, means, yerr=stds, marker="o", capsize=3, label=label)
            for x in xs:
                c = points[x]
                rows.append([str(i + 1), scenario, backend, str(x), f"`{c.key['method']}`", _seeds_text(c),
                             _pm(*c.rates["success_rate"])])
                rows_csv.append([i + 1, backend, scenario, x, c.key["method"], c.seeds,
                                 *_rate_columns(c, ("success_rate",))])
        ax.set_xticks(sorted({0, 3, 5, 10, 20}.union(*(p.keys() for p in series.values()))))  # the paper's T_G
        ax.set_xlabel("SLT horizon T_G (steps)")
        ax.set_ylabel(f"{self.split} success % ({self.checkpoint})")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        png = self.out / "tg_success.png"
        fig.savefig(png, dpi=110)
        plt.close(fig)
        self.files.append(png)
        name = self.csv("tg_success.csv", ["line", "backend", "scenario", "slt_horizon", "method", "seeds",
                                           "success_mean", "success_std"], rows_csv)
        self.add(TG_TITLE, "",
                 f"The paper's T_G figure (it tries T_G = 0, 3, 5, 10, 20; Table II's is 3; its numbers are not "
                 f"in the tex). Mean ± std over seeds of the {self.split} success ({self.checkpoint} "
                 "checkpoint) of an agent with the SLT, one line per scenario, agent and setting of the other "
                 "options that differ. At T_G 0 an SLT preset has no SLT and trains exactly as its preset "
                 "without one on the same settings; where it was not run at T_G 0, that preset's runs are the "
                 "point (the method column names them).", "",
                 _md(["line", "scenario", "backend", "T_G", "method", "seeds", "success %"], rows), "",
                 "![test success vs T_G](tg_success.png)", "", f"CSV: `{name}`.", "",
                 "Training curves of each line's runs, one curve per T_G (the mean over its seeds, as in the "
                 "training curves below):", "", *[f"![{alt}]({png})" for alt, png in curve_links if png], "")

    def slt_question(self) -> None:
        """With the SLT and without it (the paper's Proposed against MST): per scenario where
        both were evaluated, each setting's success at the main and the other checkpoint, its
        SLT settings, seeds and the commits that trained it; then one line comparing the
        best-measured setting with the SLT against the best without it."""
        run_of = self.run_of  # eval.json -> its run
        rows_csv, blocks = [], []
        for backend in self.backends:
            main, other = self.table_cells(backend, self.checkpoint), self.table_cells(backend, self.other)
            both = {**other, **main}
            for s in _scenario_order({sc for (_, sc), c in both.items() if c.key["agent"] in SLT_QUESTION_AGENTS}):
                methods = {m: str(c.key["agent"]) for (m, sc), c in both.items()
                           if sc == s and c.key["agent"] in SLT_QUESTION_AGENTS}
                if len({_has_slt(a) for a in methods.values()}) < 2:
                    continue  # one side only: nothing to compare
                rows, ranked = [], []
                for m in _method_order(methods):
                    a, b = main.get((m, s)), other.get((m, s))
                    first = a or b
                    st = first.results[0].settings
                    slt = (", ".join(f"{label} {st.get(k)}" for k, label in SLT_COLUMNS)
                           if _has_slt(methods[m]) else "none")
                    commits = sorted({commit[:7] for c in (a, b) if c for r in c.results if r.path in run_of
                                      for commit in run_of[r.path].commits})
                    stopped = self.stopped_text(a, *self.stopped(a)) if a else ""
                    rows.append([f"`{m}`", slt, str(st.get("augment")), str(st.get("n_step", 1)),
                                 (_seeds_text(a) + (f", {stopped}" if stopped else "")) if a else "–",
                                 f"**{_pm(*a.rates['success_rate'])}** {_interval(a.wilson)}" if a else "–",
                                 f"{_pm(*b.rates['success_rate'])} {_interval(b.wilson)}" if b else "–",
                                 " ".join(commits) or "–"])
                    rows_csv.append([backend, s, m, methods[m], _has_slt(methods[m]), st.get("slt_target"),
                                     st.get("slt_horizon"), st.get("augment"), st.get("slt_target_augment"),
                                     st.get("n_step", 1), a.seeds if a else None,
                                     *(_rate_columns(a, ("success_rate",)) if a else [None, None]),
                                     *(_pct_pair(a.wilson) if a else [None, None]), b.seeds if b else None,
                                     *(_rate_columns(b, ("success_rate",)) if b else [None, None]),
                                     " ".join(commits)])
                    if a:
                        ranked.append((m, methods[m], a))
                blocks.append((backend, s, rows, self._slt_verdict(s, ranked)))
        if not blocks:
            return
        self.add(f"{SLT_TITLE}: with the SLT and without it", "",
                 "The paper's headline claim: the SLT lifts the MST agent (Proposed 94 against MST 88% on the "
                 "left turn). Every setting of the MST agents with the SLT (`scenerep`, `scenerep-authors`) and "
                 f"without it (`mst`), on each scenario where both were evaluated: {self.split} success % at the "
                 f"**{self.checkpoint}** and the {self.other} checkpoints (mean ± std over seeds, the Wilson "
                 "interval over the pooled episodes), the SLT's targets, horizon T_G and target rotation, the "
                 "critic's rotation, the n-step return, and the commits that trained the runs. The verdicts "
                 "below each table compare settings on the same traffic only.", "")
        for backend, s, rows, verdict in blocks:
            self.add(f"### {s} ({backend} backend)", "",
                     _md(["method", "SLT", "rotation", "n-step", "seeds", f"{self.checkpoint} success %",
                          f"{self.other} success %", "commits"], rows), "", verdict, "")
        name = self.csv("slt_question.csv",
                        ["backend", "scenario", "method", "agent", "slt", "slt_target", "slt_horizon", "augment",
                         "slt_target_augment", "n_step", f"{self.checkpoint}_seeds",
                         f"{self.checkpoint}_success_mean", f"{self.checkpoint}_success_std",
                         f"{self.checkpoint}_success_wilson_lo", f"{self.checkpoint}_success_wilson_hi",
                         f"{self.other}_seeds", f"{self.other}_success_mean", f"{self.other}_success_std",
                         "commits"], rows_csv)
        self.add(f"CSV (percent): `{name}`.", "")

    def _slt_verdict(self, scenario: str, ranked: list[tuple[str, str, Cell]]) -> str:
        """One sentence per traffic setting that has runs on both sides: the highest mean
        success with the SLT against the highest without it on the same traffic (each side's
        settings with two seeds or more, where it has any), and whether their intervals
        (`Cell.interval`) are disjoint. Runs on other traffic are not compared: the traffic moves
        success as much as the SLT does (the left turn's `junctions straight` against its
        default)."""
        groups: dict[tuple[tuple[str, object], ...], list[tuple[str, str, Cell]]] = {}
        for m, a, c in ranked:
            traffic = tuple(sorted(self.found.traffic[c.results[0].path].items()))
            groups.setdefault(traffic, []).append((m, a, c))
        _, p1 = _paper_cell(self.paper, "test_results", "scenerep", scenario)
        _, p2 = _paper_cell(self.paper, "test_results", "mst", scenario)
        paper = f" The paper: Proposed {p1['success']}, MST {p2['success']}." if p1 and p2 else ""
        lines = []
        # the default traffic (no settings) first; repr, since a setting's values may mix types
        for traffic in sorted(groups, key=lambda t: (len(t), repr(t))):
            line = self._slt_verdict_on(groups[traffic], traffic)
            if line:
                lines.append(line + paper)
        if not lines:
            return (f"No traffic setting has {self.checkpoint}-checkpoint evaluations both with the SLT and "
                    "without it, so nothing is compared.")
        return "\n\n".join(lines)

    def _slt_verdict_on(self, ranked: list[tuple[str, str, Cell]],
                        traffic: tuple[tuple[str, object], ...]) -> str | None:
        """The verdict sentence of one traffic setting, or None where one side has no runs."""
        def pick(slt: bool) -> tuple[str, Cell] | None:
            side = [(m, c) for m, a, c in ranked if _has_slt(a) == slt]
            several = [(m, c) for m, c in side if c.seeds >= 2]
            side = several or side
            return max(side, key=lambda mc: mc[1].rates["success_rate"][0]) if side else None

        w, wo = pick(True), pick(False)
        if w is None or wo is None:
            return None
        where = ("the default traffic" if not traffic else
                 "traffic " + ", ".join(f"`{k} {v}`" for k, v in traffic))
        seeds = "two seeds or more" if w[1].seeds >= 2 and wo[1].seeds >= 2 else "any seed count"
        (m1, c1), (m2, c2) = w, wo
        d = 100 * (c1.rates["success_rate"][0] - c2.rates["success_rate"][0])
        gap = f"{abs(d):.0f} points {'above' if d > 0 else 'below'}" if round(d) else "level with"
        i1, i2 = c1.interval, c2.interval
        disjoint = c1.resolved_from(c2)
        return (f"**Verdict ({self.checkpoint} checkpoint, {where}, settings with {seeds}):** the best setting "
                f"with the SLT, `{m1}` {_pm(*c1.rates['success_rate'])} {_interval(i1)} "
                f"({_seeds_text(c1)}), is {gap} the best without it, `{m2}` {_pm(*c2.rates['success_rate'])} "
                f"{_interval(i2)} ({_seeds_text(c2)}); the intervals (Wilson over the pooled episodes, widened "
                "to the bootstrap over seeds where there are two or more) "
                f"{'are disjoint' if disjoint else 'overlap, so the difference is not resolved'}.")

    def curves(self) -> None:
        """Training success per scenario (Fig. 8): mean and standard error over seeds of each
        method's 20-episode training window, interpolated on a common step grid."""
        self.add("## Training curves (Fig. 8)", "",
                 "Training success rate (progress.csv `success_rate`: the last 20 training episodes) against "
                 "agent steps; per method the mean over its seeds and a ±1 standard-error band (two seeds or "
                 "more), interpolated on 200 steps of a common grid, no further smoothing (the paper's curves "
                 "are EMA-smoothed). A method's line ends where its shortest seed stopped.", "")
        by_scene: dict[tuple[str, str], list[RunInfo]] = {}
        for run in self.found.runs:
            if run.has_curve:
                by_scene.setdefault((run.backend, run.scenario), []).append(run)
        no_curve = sorted(self.show(run.path) for run in self.found.runs if not run.has_curve)
        for backend, scenario in sorted(by_scene, key=lambda k: (self.backends.index(k[0]), _scenario_rank(k[1]))):
            runs = by_scene[(backend, scenario)]
            methods = {r.method: r.agent for r in runs}
            groups, label_of = {}, {}
            for m in _method_order(methods):
                members = sorted((r for r in runs if r.method == m), key=lambda r: r.seed)
                label_of[m] = f"{m} ({_seed_count(len(members))})"
                groups[label_of[m]] = members
            grid, curves = _success_curves(groups)
            rows = []
            for m, label in label_of.items():
                mean, se, n = curves[label]
                rows += [[m, int(g), int(k), float(a), None if math.isnan(b) else float(b)]
                         for g, a, b, k in zip(grid, mean, se, n) if not math.isnan(a)]
            png = self.out / f"curves_{backend}_{scenario}.png"
            plot_mean_curves(grid, curves, png, f"{scenario} ({backend} backend)")
            self.files.append(png)
            name = self.csv(f"curves_{backend}_{scenario}.csv", ["method", "step", "seeds", "success_mean",
                                                                 "success_se"], rows)
            self.add(f"### {scenario} ({backend} backend)", "", f"![training curves {scenario}]({png.name})", "",
                     f"Data: `{name}`.", "")
        if not by_scene:
            self.add("No run folder logs a training success rate.", "")
        if no_curve:
            self.add(f"Not drawn (progress.csv logs no training success; dt trains offline): "
                     f"{', '.join(f'`{p}`' for p in no_curve)}.", "")

    def aggregate(self) -> None:
        """rliable over scenarios: the interquartile mean of each method's test success, and
        the probability that the reference scenerep method beats each other method, over
        the scenarios both have."""
        self.add(f"## Aggregate over scenarios (rliable, {self.checkpoint} checkpoint)", "")
        if self.rl is None:
            self.add("Skipped: rliable could not be imported (`pip install rliable`); no numbers are given.", "")
            return
        import numpy as np

        library, metrics = self.rl
        self.add("IQM: the interquartile mean of the per-seed test success over the method's scenarios; its "
                 "interval is rliable's stratified bootstrap (seeds resampled within each scenario). P(ref > "
                 "X): rliable's probability of improvement (Mann-Whitney, averaged over the scenarios both "
                 "have). An interval needs two seeds or more on every scenario of a trained method (a rule-based "
                 "driver's one evaluation is taken as exact); with fewer only the point estimate is given.", "")
        iqm_rows, poi_rows = [], []

        def enough(cells: list[Cell]) -> bool:
            return all(c.seeds >= 2 or not c.trained for c in cells)

        def arrays(cells: list[Cell]) -> list:
            return [np.array([[r.summary["success_rate"]] for r in c.results]) for c in cells]

        for backend in self.backends:
            cells = self.table_cells(backend, self.checkpoint)
            if not cells:
                continue
            agents = {m: c.key["agent"] for (m, _), c in cells.items()}
            methods = _method_order(agents)
            per: dict[str, dict[str, Cell]] = {m: {s: c for (mm, s), c in cells.items() if mm == m} for m in methods}
            table = []
            for m in methods:
                scs = _scenario_order(set(per[m]))
                cs = [per[m][s] for s in scs]
                data = arrays(cs)
                point = float(metrics.aggregate_iqm(np.concatenate([a.ravel() for a in data])))
                ci = None
                if enough(cs) and any(c.trained for c in cs):  # rule-based only: exact, nothing to resample
                    with _seeded():
                        _, est = library.get_interval_estimates(
                            {"m": data}, lambda *a: np.array([metrics.aggregate_iqm(np.concatenate(
                                [x.ravel() for x in a]))]), reps=self.reps)
                    ci = (float(est["m"][0][0]), float(est["m"][1][0]))
                seeds = ", ".join(str(c.seeds) if c.trained else "rule" for c in cs)
                table.append([f"`{m}`", ", ".join(scs), seeds, _pct(point),
                              _interval(ci) or ("exact (rule-based)" if not any(c.trained for c in cs) else "–")])
                iqm_rows.append([backend, m, " ".join(scs), seeds, 100 * point, *_pct_pair(ci)])
            self.add(f"### {backend} backend: IQM of {self.split} success", "",
                     _md(["method", "scenarios", "seeds per scenario", "IQM success %", "95% interval"], table), "")
            refs = [m for m in methods if agents[m] == "scenerep"]
            if not refs:
                self.add("No scenerep evaluation on this backend: no probability of improvement.", "")
                continue
            ref = max(refs, key=lambda m: (sum(c.seeds for c in per[m].values()), -refs.index(m)))
            table = []
            for m in methods:
                common = _scenario_order(set(per[ref]) & set(per[m]))
                if m == ref or not common:
                    continue
                xs, ys = [per[ref][s] for s in common], [per[m][s] for s in common]

                def poi(*a: Any) -> Any:
                    k = len(a) // 2
                    return np.array([np.mean([metrics.probability_of_improvement(a[i], a[k + i]) for i in range(k)])])

                point = float(poi(*arrays(xs), *arrays(ys))[0])
                ci = None
                if enough(xs) and enough(ys):
                    with _seeded():
                        _, est = library.get_interval_estimates({"p": [*arrays(xs), *arrays(ys)]}, poi,
                                                                reps=self.reps)
                    ci = (float(est["p"][0][0]), float(est["p"][1][0]))
                table.append([f"`{m}`", ", ".join(common), ", ".join(f"{x.seeds} vs {y.seeds}" for x, y in zip(xs, ys)),
                              f"{point:.2f}", "–" if ci is None else f"[{ci[0]:.2f}, {ci[1]:.2f}]"])
                poi_rows.append([backend, ref, m, " ".join(common), point, *(ci or (None, None))])
            without = [m for m in methods if m != ref and not set(per[ref]) & set(per[m])]
            self.add(f"### {backend} backend: probability that `{ref}` beats each method", "",
                     "The reference is the scenerep method with the most evaluations on this backend. "
                     + (f"No scenario in common (left out): {', '.join(f'`{m}`' for m in without)}." if without
                        else ""), "",
                     _md(["method X", "scenarios (both have runs)", "seeds (ref vs X)", "P(ref > X)",
                          "95% interval"], table) if table else "No other method shares a scenario with it.", "")
        self.csv(f"aggregate_iqm_{self.split}_{self.checkpoint}.csv",
                 ["backend", "method", "scenarios", "seeds_per_scenario", "iqm_success", "iqm_lo", "iqm_hi"], iqm_rows)
        self.csv(f"aggregate_improvement_{self.split}_{self.checkpoint}.csv",
                 ["backend", "reference", "method", "scenarios", "p_improvement", "p_lo", "p_hi"], poi_rows)
        self.add(f"CSV: `aggregate_iqm_{self.split}_{self.checkpoint}.csv`, "
                 f"`aggregate_improvement_{self.split}_{self.checkpoint}.csv`.", "")

    def plan(self) -> None:
        """Per sweep spec given (`--plan`): its cells, which seeds are done, started or
        missing, and the single-run CPU-hours the rest needs at the spec's steps/s."""
        if not self.plans:
            return
        self.add("## The plan: cells done and missing", "",
                 "Each sweep spec's trials matched against the runs found: a seed is done when a run with the "
                 "trial's settings and traffic trained its planned steps, has every planned evaluation and kept "
                 "its weights "
                 "(runs on other settings or traffic, e.g. `junctions straight`, count in the tables above, "
                 "not here). CPU-hours: the rest's steps, one run per core, at the steps/s the sweep would "
                 "price them at (`scenerep sweep --dry-run`) with these runs for its trials: the median "
                 "rate of the cell's runs, else of its agent's runs on every scenario (scaled by the "
                 "spec's `scenario_cost`), else the spec's `[estimate] steps_per_s`.", "")
        for sweep in self.plans:
            cells = plan_cells(self.found, sweep)
            rows, rows_csv = [], []
            for c in cells:
                name = c.agent + (f" ({c.variant})" if c.variant else "")
                if c.learned:
                    partial = ", ".join(f"{s} ({r / 1000:.0f}k)" for s, r in sorted(c.partial.items()))
                    hours = "?" if c.hours is None else f"{c.hours:.1f}"
                    rows.append([f"`{name}`", c.scenario, f"{len(c.done)} of {len(c.seeds)}",
                                 " ".join(map(str, c.done)) or "-",
                                 " ".join(map(str, c.no_weights)) or "-",
                                 " ".join(map(str, c.trained_only)) or "-", partial or "-",
                                 " ".join(map(str, c.missing)) or "-", hours])
                else:
                    rows.append([f"`{name}`", c.scenario, "done" if c.evaluated else "missing",
                                 "", "", "", "", "", "0.0"])
                # a rule-based cell has no seeds: its one evaluation is done or missing
                done = " ".join(map(str, c.done)) if c.learned else ("evaluated" if c.evaluated else "")
                missing = " ".join(map(str, c.missing)) if c.learned else ("" if c.evaluated else "evaluation")
                rows_csv.append([sweep.name, c.agent, c.variant or "", c.scenario, c.backend,
                                 " ".join(map(str, c.seeds)), done,
                                 " ".join(map(str, c.no_weights)), " ".join(map(str, c.trained_only)),
                                 " ".join(f"{s}:{int(r)}" for s, r in sorted(c.partial.items())),
                                 missing, int(c.learned and c.remaining_steps),
                                 "" if c.hours is None else round(c.hours, 2)])
            learned = [c for c in cells if c.learned]
            n_done = sum(len(c.done) for c in learned) + sum(c.evaluated for c in cells if not c.learned)
            n_all = sum(len(c.seeds) for c in learned) + sum(1 for c in cells if not c.learned)
            known = [c.hours for c in learned if c.hours is not None]
            unknown = sorted({c.agent for c in learned if c.hours is None})
            hours = f"about {sum(known):.0f} CPU-hours" + (
                f" plus the runs of {', '.join(unknown)} (no steps/s estimate)" if unknown else "")
            head = ["sweep", "agent", "variant", "scenario", "backend", "seeds", "done", "no_weights",
                    "trained_not_evaluated", "partial_steps", "missing", "remaining_steps", "cpu_hours"]
            name = self.csv(f"plan_{sweep.name}.csv", head, rows_csv)
            self.add(f"### `{self.show(sweep.path)}` ({sweep.name}): {n_done} of {n_all} trials done", "",
                     f"The rest needs {hours}.", "",
                     _md(["cell", "scenario", "seeds done", "done", "no weights kept", "trained, not evaluated",
                          "stopped early",
                          "missing", "CPU-h for the rest"], rows), "", f"CSV: `{name}`.", "")

    def runs(self) -> None:
        """Every run folder found: what trained, how far, its weights and evaluations."""
        rows, rows_csv = [], []
        order = {a: i for i, a in enumerate(AGENT_ORDER)}
        for run in sorted(self.found.runs, key=lambda r: (self.backends.index(r.backend), _scenario_rank(r.scenario),
                                                          order.get(r.agent, 99), r.method, r.seed)):
            evals = ", ".join(sorted(f"{r.summary['split']}/{r.checkpoint}" for r in run.evaluations)) or "none"
            weights = ", ".join(run.weights) or "none (no weights kept)"
            steps = f"{run.steps:,.0f}".replace(",", " ") + (" updates (offline)" if run.agent == "dt" else "")
            rows.append([f"`{self.show(run.path)}`", f"`{run.method}`", run.scenario, run.backend, str(run.seed),
                         steps, weights, evals])
            rows_csv.append([self.show(run.path), run.agent, run.method, run.scenario, run.backend, run.seed,
                             int(run.steps), " ".join(w.replace(" ", "_") for w in run.weights),
                             " ".join(sorted(f"{r.summary['split']}/{r.checkpoint}" for r in run.evaluations))])
        self.add("## Runs", "",
                 "Every run folder found. Steps: the last progress.csv row. Weights: `policy.pt` (the sweep "
                 "engine's compact policy) or the checkpoints; a run without weights can be reported, not "
                 "re-evaluated.", "")
        self.add(_md(["run", "method", "scenario", "backend", "seed", "steps", "weights", "evaluations"], rows)
                 if rows else "No run folder.", "")
        self.csv("runs.csv", ["run", "agent", "method", "scenario", "backend", "seed", "steps", "weights",
                              "evaluations"], rows_csv)

    def problems(self) -> None:
        """What was skipped, and the duplicates set aside."""
        probs = sorted(self.found.problems, key=lambda p: str(p.path))
        self.add("## Skipped", "")
        self.add(_md(["path", "reason"], [[f"`{self.show(p.path)}`", p.reason] for p in probs])
                 if probs else "Nothing.", "")
        self.csv("skipped.csv", ["path", "reason"], [[self.show(p.path), p.reason] for p in probs])
        self.add("## Duplicates", "",
                 "Two evaluations of one method's seed on one scenario, split and checkpoint: only one is counted, "
                 "the one with more episodes (on a tie, the first by path).", "")
        rows = [[f"`{self.show(k.path)}`", f"`{self.show(d.path)}`",
                 f"{k.summary['episodes']} vs {d.summary['episodes']} episodes"] for k, d in self.duplicates]
        self.add(_md(["counted", "set aside", "why this one"], rows) if rows else "None.", "")
        self.csv("duplicates.csv", ["counted", "set_aside"],
                 [[self.show(k.path), self.show(d.path)] for k, d in self.duplicates])

    def paper_notes(self) -> None:
        p = self.paper
        names = ", ".join(f"{name} = `{agent}`" for name, agent in p["methods"].items())
        self.add("## The paper's numbers", "",
                 f"From `{PAPER_FILE.name}` (typed from the tex): Table III = `tab:tab2`, Table IV = `table_4`, "
                 f"Table V = `table_5`. Methods: {names}.", "")
        self.add(*[f"- {n}" for n in p["notes"]], "")
        rows = p["tables"]["test_results"]["rows"]
        scenarios = list(p["scenarios"].values())
        self.add("The paper's Table III (success / collision / stagnation %) and Table IV (s):", "",
                 _md(["paper method", "our agent", *scenarios],
                     [[name, f"`{p['methods'][name]}`", *[" / ".join(str(rows[name][s][k]) for k in
                                                           ("success", "collision", "stagnation")) for s in scenarios]]
                      for name in rows]), "",
                 _md(["paper method", "our agent", *scenarios],
                     [[name, f"`{p['methods'][name]}`", *[f"{t[s]['mean']:.1f} ± {t[s]['std']:.1f}" for s in scenarios]]
                      for name, t in p["tables"]["completion_time"]["rows"].items()]), "")

    def write(self) -> ReportSummary:
        self.out.mkdir(parents=True, exist_ok=True)
        for pattern in _OUTPUT_GLOBS:
            for old in self.out.glob(pattern):
                if old.is_file():
                    old.unlink()
        self.header()
        self.table3_by_agent()
        cells = self.table3(self.checkpoint)
        self.ordering()
        self.table3(self.other)
        self.table4()
        self.table5()
        self.tg()
        self.slt_question()
        self.curves()
        self.aggregate()
        self.plan()
        self.runs()
        self.problems()
        self.paper_notes()
        path = self.out / "report.md"
        path.write_text("\n".join(self.lines).rstrip() + "\n")
        self.files.insert(0, path)
        return ReportSummary(path, cells, len(self.found.runs), len(self.found.problems), len(self.duplicates),
                             self.files)


def build_report(dirs: list[Path], out: Path, split: str = "test", checkpoint: str = "best",
                 reps: int = 2000, plans: list[Path] | None = None) -> ReportSummary:
    """Read every evaluation and run folder under `dirs`; write REPORT `out`/report.md, a
    CSV per table and the figures. `reps`: bootstrap resamples per interval. `plans`: sweep
    specs whose cells the report checks off (done, started, missing, CPU-hours left)."""
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint must be best or last, got {checkpoint!r}")
    if reps < 100:
        raise ValueError(f"reps must be at least 100 bootstrap resamples, got {reps}")
    from scenerep.sweep import load_sweep

    sweeps = [load_sweep(p) for p in plans or []]  # a bad spec fails before any reading
    found = discover([Path(d) for d in dirs])
    return _Report(found, Path(out), split, checkpoint, reps, sweeps).write()


ORDERING_TITLE = "## The paper's order of methods"
BY_AGENT_TITLE = "## Table III by agent"
README_BEGIN = "<!-- scenerep report: Table III (best checkpoint); generated, do not edit -->"
README_END = "<!-- end of scenerep report -->"


def _section(report_md: str, title: str) -> str | None:
    """A `## ` section of report.md without its title line, or None where it has none."""
    if title not in report_md:
        return None
    start = report_md.index(title)
    end = report_md.find("\n## ", start + 1)
    return report_md[start:end if end >= 0 else None].strip().split("\n", 1)[1].strip()


def readme_block(report_md: str, report_dir: str, plans: list[str] | None = None) -> str:
    """The report's Table III by agent (else its first Table III: the best checkpoint's, every
    backend), for the README, with the command that made it (`plans`: its `--plan` specs) and
    a link to the whole report (every method's row, the plan's missing cells)."""
    table = _section(report_md, BY_AGENT_TITLE) or _section(report_md, "## Table III")
    if table is None:
        raise ValueError("the report has no Table III")
    body = table.replace("### ", "#### ")  # under a README ###
    ordering = _section(report_md, ORDERING_TITLE)
    if ordering:  # its summary: where the paper's order holds, where not
        bullets = [line for line in ordering.splitlines() if line.startswith("- **")]
        if bullets:
            body += ("\n\n#### The paper's order of methods\n\nPairs of our agents the paper ranks, with "
                     "intervals resolved or not (disjoint Wilson 95% intervals over the pooled episodes, each widened "
                     "to its bootstrap interval over seeds where a cell has two or more); every pair is in the "
                     "report.\n\n"
                     + "\n".join(bullets))
    command = f"scenerep report results --out {report_dir}" + "".join(f" --plan {p}" for p in plans or [])
    missing = ", the cells of the plan still missing" if plans else ""
    return "\n".join([README_BEGIN, "", f"Generated by `{command} --readme README.md` "
                      "(the whole report, Table III with a row per method, Tables IV-V, curves, the runs behind "
                      f"each cell{missing}: "
                      f"[{report_dir}/report.md]({report_dir}/report.md)).", "", body, "", README_END])


SLT_README_BEGIN = "<!-- scenerep report: the SLT question; generated, do not edit -->"
SLT_README_END = "<!-- end of the SLT question -->"


def slt_readme_block(report_md: str, report_dir: str = "results/report") -> str:
    """The report's SLT-question section (its tables and verdicts) and, where it has one,
    its T_G figure, for the README's own block (figures linked into `report_dir`); a line
    saying there is none where no scenario has runs with and without the SLT."""
    body = _section(report_md, SLT_TITLE)
    parts = [body.replace("### ", "#### ") if body else
             "No scenario has evaluated runs both with the SLT and without it."]
    tg = _section(report_md, TG_TITLE)
    if tg:
        tg = re.sub(r"\]\((tg_[^)]+\.png)\)", lambda m: f"]({report_dir}/{m.group(1)})", tg)
        parts.append("#### Test success vs the SLT horizon T_G\n\n" + tg.split("\n\nCSV: ")[0])
    return "\n".join([SLT_README_BEGIN, "", "\n\n".join(parts), "", SLT_README_END])


def update_readme(readme: Path, block: str, slt_block: str | None = None) -> None:
    """Replace the README's generated block (between the markers) with `block`, and its
    SLT-question block with `slt_block` where the README has those markers."""
    text = readme.read_text()
    if README_BEGIN not in text or README_END not in text:
        raise ValueError(f"{readme} has no generated report block: add the two lines\n{README_BEGIN}\n{README_END}\n"
                         f"where the table belongs")
    def replaced(text: str, begin: str, end: str, new: str) -> str:
        a, b = text.index(begin), text.index(end) + len(end)
        return text[:a] + new + text[b:]

    text = replaced(text, README_BEGIN, README_END, block)
    if slt_block is not None and SLT_README_BEGIN in text and SLT_README_END in text:
        text = replaced(text, SLT_README_BEGIN, SLT_README_END, slt_block)
    readme.write_text(text)
