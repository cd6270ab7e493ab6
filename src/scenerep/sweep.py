"""`scenerep sweep`: a grid of trials (agents x scenarios x seeds x variants) from one TOML
spec, each trained and evaluated as a Ray Tune trial, on this machine or a Ray cluster.

A trial's work is the project's own training (`registry.make_trainer`, resumed from its
last checkpoint when its folder holds one) and evaluation (`evaluation.evaluate_run`), so a
sweep started again after a crash, or after its machine was replaced by one with the same
folder, resumes every unfinished trial and skips the finished ones (`DONE`). Layout:

    OUT/sweep.json                          the spec as read, and the trials
    OUT/trials/<trial>/run/                 the run folder (config.json, progress.csv, policy.pt, checkpoints/)
    OUT/trials/<trial>/eval_<split>_<ckpt>/ eval.json, episodes.csv, trajectories/
    OUT/trials/<trial>/DONE                 written last: what the trial did
    OUT/trials/dt_<scenario>_s<seed>/       a Decision Transformer trial: source.json (the run it
                                            learns from), data.npz (its collected episodes), run/, eval_*/

A spec (see experiments/*.toml):

    name = "smoke"
    [grid]       agents, scenarios, seeds (lists)
    [[variants]] name + settings (optional: another axis of the grid)
    [train]      TrainConfig fields of every trial (steps, frame_skip, backend, backend_kwargs, ...);
                 [train.<scenario>] for one scenario only (its traffic, say), over [train];
                 [train.<agent>] for one agent only (`compile`, say), over both
    [settings]   agent settings applied to every agent whose config has the field;
                 [settings.<agent>] for one agent only
    [evaluate]   checkpoints (best, last), split, episodes
    [dt]         the Decision Transformer (optional): sources (agents of the grid), seeds,
                 episodes (successful ones to collect), steps (its updates), max_attempts,
                 give_up_after (attempts without one success that end the collection, 1000);
                 its settings under [settings.dt]. Its trials run after the others: each
                 collects from the best-testing finished source trial of its scenario
    [resources]  cpus_per_trial, gpus_per_trial
    [estimate]   steps_per_s per agent, or per `agent/variant` (measured figures, for --dry-run);
                 scenario_cost: how many times a step of a scenario costs a step of the one
                 the rates were measured on (default 1)
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scenerep.evaluation import evaluate_rule_based, evaluate_run
from scenerep.files import atomic_write
from scenerep.registry import (
    CONFIG_CLASSES,
    LEARNED,
    check_agent,
    check_compile,
    config_class,
    default_config,
    make_trainer,
)
from scenerep.scenarios.catalog import get_scenario
from scenerep.training.checkpoint import Checkpoint, load_checkpoint
from scenerep.training.config import TrainConfig
from scenerep.training.run_folder import CHECKPOINTS, has_last_checkpoint, last_checkpoint_dir, rows_rate

SPEC_SECTIONS = ("name", "description", "grid", "variants", "train", "settings", "evaluate", "dt",
                 "resources", "estimate")
DT_KEYS = ("sources", "seeds", "episodes", "steps", "max_attempts", "give_up_after")


@dataclass(frozen=True)
class EvalSpec:
    """The evaluations run after a trial's training."""

    checkpoints: tuple[str, ...] = CHECKPOINTS
    split: str = "test"
    episodes: int = 50


@dataclass(frozen=True)
class Trial:
    """One cell of the grid: what to train and how to evaluate it."""

    id: str
    agent: str
    scenario: str
    seed: int
    variant: str | None
    train: dict[str, Any]
    """TrainConfig fields (agent, scenario and seed included)."""
    settings: dict[str, Any]
    """The agent's own settings (its config class's fields)."""
    evaluate: EvalSpec
    offline: dict[str, Any] | None = None
    """A Decision Transformer trial's data: `sources` (agents whose finished trials of its
    scenario it may learn from), `episodes` (successful ones to collect), `max_attempts`,
    `give_up_after`: the [dt] section but its seeds and steps (a trial has its own)."""

    @property
    def learned(self) -> bool:
        return self.agent in LEARNED

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Trial:
        ev = data["evaluate"]
        return cls(**{**data, "evaluate": EvalSpec(tuple(ev["checkpoints"]), ev["split"], int(ev["episodes"]))})


@dataclass
class Sweep:
    """A spec read from TOML, expanded into its trials."""

    name: str
    path: Path
    trials: list[Trial]
    cpus_per_trial: float = 1.0
    gpus_per_trial: float = 0.0
    steps_per_s: dict[str, float] = field(default_factory=dict)
    spec: dict[str, Any] = field(default_factory=dict)
    scenario_cost: dict[str, float] = field(default_factory=dict)
    """Scenario -> a step's cost relative to the scenario `steps_per_s` was measured on (a
    longer road, more traffic: roundabout C steps at about half the left turn's rate)."""


def _list(spec: dict, key: str, path: Path) -> list:
    value = spec.get(key)
    if not isinstance(value, list) or not value:
        raise ValueError(f"{path}: [grid] {key} must be a non-empty list")
    return value


def load_sweep(path: str | Path) -> Sweep:
    """Read and check a sweep spec: every agent, scenario, option and value is validated
    here, before any trial starts (each trial's configs are built once as a check)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"sweep spec {path} does not exist")
    try:
        spec = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None
    unknown = sorted(set(spec) - set(SPEC_SECTIONS))
    if unknown:
        raise ValueError(f"{path}: unknown section(s) {unknown}; valid: {', '.join(SPEC_SECTIONS)}")
    grid = spec.get("grid") or {}
    agents = [check_agent(a) for a in _list(grid, "agents", path)]
    if "dt" in agents:
        raise ValueError(f"{path}: agent 'dt' learns offline from episodes of a trained run: give it a "
                         f"[dt] section (sources = agents of the grid to collect from), not a place in "
                         f"[grid] agents")
    scenarios = [get_scenario(s).name for s in _list(grid, "scenarios", path)]
    seeds = [int(s) for s in _list(grid, "seeds", path)]
    variants = [(v.get("name"), dict(v.get("settings") or {})) for v in spec.get("variants") or [{}]]
    if len(variants) > 1 or variants[0][0] is not None:
        names = [n for n, _ in variants]
        if any(not n for n in names) or len(set(names)) != len(names):
            raise ValueError(f"{path}: every [[variants]] needs a unique name, got {names}")
    train = dict(spec.get("train") or {})
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    # A table under [train] named after a scenario or an agent holds that scenario's or
    # agent's own fields (an agent's go last); a dict valued TrainConfig field
    # (backend_kwargs, raster) is a field, not a table.
    tables = {k: train.pop(k) for k in list(train) if isinstance(train[k], dict) and k not in train_fields}
    agent_names = [*agents, *(["dt"] if spec.get("dt") else [])]
    for name in tables:
        if name not in scenarios and name not in agent_names:
            raise ValueError(f"{path}: [train.{name}] names no scenario of [grid] scenarios {scenarios}, no agent of "
                             f"{agent_names} and is no [train] field")
    per_scenario = {k: v for k, v in tables.items() if k in scenarios}
    per_agent_train = {k: v for k, v in tables.items() if k not in scenarios}
    for where, fields_ in (("[train]", train), *((f"[train.{k}]", v) for k, v in tables.items())):
        for key in ("agent", "scenario", "seed"):
            if key in fields_:
                raise ValueError(f"{path}: {where} {key} is set by [grid]")
        bad = sorted(set(fields_) - train_fields)
        if bad:
            raise ValueError(f"{path}: {where} has no field(s) {bad}; valid: {', '.join(sorted(train_fields))}")
    settings = dict(spec.get("settings") or {})
    per_agent = {k: settings.pop(k) for k in list(settings) if isinstance(settings[k], dict)}
    known = {f.name for cls in CONFIG_CLASSES for f in dataclasses.fields(cls)}
    for key in {*settings, *(k for v in variants for k in v[1])}:
        if key not in known:
            raise ValueError(f"{path}: {key!r} is no agent setting; see `scenerep train --help`")
    dt = _dt_section(spec, agents, seeds, path)
    for agent in per_agent:
        if agent not in agents and not (agent == "dt" and dt):
            raise ValueError(f"{path}: [settings.{agent}] names an agent not in [grid] agents {agents}"
                             + ("" if dt else " (the Decision Transformer's needs a [dt] section)"))
    ev = spec.get("evaluate") or {}
    evaluate = EvalSpec(tuple(ev.get("checkpoints", EvalSpec.checkpoints)), ev.get("split", "test"),
                        int(ev.get("episodes", 50)))
    if not set(evaluate.checkpoints) <= set(CHECKPOINTS) or not evaluate.checkpoints:
        raise ValueError(f"{path}: [evaluate] checkpoints must be some of {CHECKPOINTS}")
    if evaluate.episodes < 1:
        raise ValueError(f"{path}: [evaluate] episodes must be >= 1, got {evaluate.episodes}")

    trials = []
    for agent in agents:
        for scenario in scenarios:
            # A rule-based driver has no training seed: one evaluation per scenario.
            for seed in seeds if agent in LEARNED else seeds[:1]:
                for variant, overrides in variants:
                    trial_id = (f"{agent}_{scenario}" + (f"_s{seed}" if agent in LEARNED else "")
                                + (f"_{variant}" if variant else ""))
                    own: dict[str, Any] = {}
                    if agent in LEARNED:
                        fields_ = {f.name for f in dataclasses.fields(config_class(agent))}
                        own = {k: v for k, v in {**settings, **overrides}.items() if k in fields_}
                        own.update(per_agent.get(agent, {}))
                        missing = sorted(set(per_agent.get(agent, {})) - fields_)
                        if missing:
                            raise ValueError(f"{path}: [settings.{agent}] has no field(s) {missing}")
                    trial = Trial(trial_id, agent, scenario, seed, variant,
                                  {**train, **per_scenario.get(scenario, {}), **per_agent_train.get(agent, {}),
                                   "agent": agent, "scenario": scenario, "seed": seed}, own, evaluate)
                    if trial.learned:
                        trial_configs(trial)  # a bad value fails now, not hours into the sweep
                    trials.append(trial)
    if dt:
        fields_ = {f.name for f in dataclasses.fields(config_class("dt"))}
        own = {**{k: v for k, v in settings.items() if k in fields_}, **per_agent.get("dt", {})}
        missing = sorted(set(per_agent.get("dt", {})) - fields_)
        if missing:
            raise ValueError(f"{path}: [settings.dt] has no field(s) {missing}")
        for scenario in scenarios:
            # Its frame skip is its data's (the collector records the source run's), so the
            # grid's is not a setting of the DT run.
            fields_of = {**train, **per_scenario.get(scenario, {}), **per_agent_train.get("dt", {})}
            base = {k: v for k, v in fields_of.items() if k != "frame_skip"}
            for seed in dt["seeds"]:
                trial = Trial(f"dt_{scenario}_s{seed}", "dt", scenario, seed, None,
                              {**base, "agent": "dt", "scenario": scenario, "seed": seed,
                               "steps": dt["steps"]},
                              own, EvalSpec(("best",), evaluate.split, evaluate.episodes),
                              {k: v for k, v in dt.items() if k not in ("seeds", "steps")})
                trial_configs(trial)
                trials.append(trial)
    resources = spec.get("resources") or {}
    estimate = spec.get("estimate") or {}
    rates = {k: float(v) for k, v in estimate.get("steps_per_s", {}).items()}
    keys = {t.agent for t in trials} | {rate_key(t) for t in trials}
    if set(rates) - keys:
        raise ValueError(f"{path}: [estimate] steps_per_s names no agent or agent/variant of the grid: "
                         f"{sorted(set(rates) - keys)}; valid: {', '.join(sorted(keys))}")
    costs = {k: float(v) for k, v in estimate.get("scenario_cost", {}).items()}
    scenarios = sorted({t.scenario for t in trials})
    if set(costs) - set(scenarios):
        raise ValueError(f"{path}: [estimate] scenario_cost names no scenario of the grid: "
                         f"{sorted(set(costs) - set(scenarios))}; valid: {', '.join(scenarios)}")
    if any(not c > 0 for c in costs.values()):
        raise ValueError(f"{path}: [estimate] scenario_cost must be > 0, got {costs}")
    return Sweep(spec.get("name") or path.stem, path, trials, float(resources.get("cpus_per_trial", 1.0)),
                 float(resources.get("gpus_per_trial", 0.0)), rates, spec, costs)


def _dt_section(spec: dict, agents: list[str], seeds: list[int], path: Path) -> dict[str, Any] | None:
    """The checked [dt] section (None without one): its sources must be learned agents of
    the grid; seeds default to the grid's first."""
    section = spec.get("dt")
    if section is None:
        return None
    bad = sorted(set(section) - set(DT_KEYS))
    if bad:
        raise ValueError(f"{path}: [dt] has no key(s) {bad}; valid: {', '.join(DT_KEYS)}")
    sources = section.get("sources")
    learned = [a for a in agents if a in LEARNED]
    if not isinstance(sources, list) or not sources or any(s not in learned for s in sources):
        raise ValueError(f"{path}: [dt] sources must be a non-empty list of learned agents of [grid] agents "
                         f"({', '.join(learned) or 'none'}), got {sources!r}")
    out = {"sources": list(sources), "seeds": [int(s) for s in section.get("seeds", seeds[:1])],
           "episodes": int(section.get("episodes", 500)), "steps": int(section.get("steps", 2500))}
    out["max_attempts"] = int(section.get("max_attempts", 20 * out["episodes"]))
    out["give_up_after"] = int(section.get("give_up_after", 1000))
    for key in ("episodes", "steps", "max_attempts", "give_up_after"):
        if out[key] < 1:
            raise ValueError(f"{path}: [dt] {key} must be >= 1, got {out[key]}")
    if not out["seeds"]:
        raise ValueError(f"{path}: [dt] seeds must be a non-empty list")
    return out


def trial_configs(trial: Trial) -> tuple[TrainConfig, Any]:
    """The TrainConfig and agent config of a learned trial."""
    train = TrainConfig(**trial.train)
    check_compile(train)
    return train, default_config(trial.agent, **trial.settings)


def select(trials: Sequence[Trial], only: Iterable[str]) -> list[Trial]:
    """Trials matching the `key=value` filters (keys: id, agent, scenario, seed, variant): a
    trial must match every key given, and any one of the values given for a key, so
    `seed=0 seed=1` picks both seeds."""
    wanted: dict[str, set[str]] = {}
    for item in only:
        key, sep, value = item.partition("=")
        if not sep or key not in ("id", "agent", "scenario", "seed", "variant"):
            raise ValueError(f"--only takes KEY=VALUE with KEY one of id, agent, scenario, seed, variant; got {item!r}")
        wanted.setdefault(key, set()).add(value)
    return [t for t in trials if all(str(getattr(t, key)) in values for key, values in wanted.items())]


# ---------------------------------------------------------------------- trial folders
def trial_dir(root: Path, trial: Trial | str) -> Path:
    """A trial's folder in sweep folder `root` (`trial`: the trial, or its id)."""
    return Path(root) / "trials" / (trial if isinstance(trial, str) else trial.id)


def eval_dir(root: Path, trial: Trial, checkpoint: str | None) -> Path:
    name = f"eval_{trial.evaluate.split}" + (f"_{checkpoint}" if checkpoint else "")
    return trial_dir(root, trial) / name


def _last_checkpoint(run: Path) -> Checkpoint | None:
    """A run folder's last checkpoint (None when it has none)."""
    d = last_checkpoint_dir(run / "checkpoints")
    return load_checkpoint(d / "agent.pt") if (d / "agent.pt").exists() else None


def trained_steps(run: Path) -> int:
    """Agent steps of a run folder's last checkpoint (0 when it has none)."""
    ck = _last_checkpoint(run)
    return int(ck.meta["counters"]["step"]) if ck else 0


def trial_wall_s(root: Path, trial: Trial) -> float:
    """Seconds a trial has worked over all its sittings: its training (the last
    checkpoint's running wall, which a resumed run carries on), a DT trial's collection
    (its dataset's running wall, as the checkpoint's config records it) and its test
    evaluations. A sitting's own clock would count only the last sitting of a resumed trial."""
    ck = _last_checkpoint(trial_dir(root, trial) / "run")
    wall = 0.0
    if ck:
        wall += float(ck.meta["counters"].get("wall_s", 0.0))
        if trial.offline:
            wall += float(ck.config["dataset"]["meta"].get("wall_s", 0.0))
    if not trial.learned:
        return wall + _eval_wall_s(eval_dir(root, trial, None))
    return wall + sum(_eval_wall_s(eval_dir(root, trial, c)) for c in trial.evaluate.checkpoints)


def _eval_wall_s(out: Path) -> float:
    """An evaluation folder's episodes' wall seconds (0 before it has run)."""
    p = out / "eval.json"
    return float(json.loads(p.read_text()).get("wall_s", 0.0)) if p.exists() else 0.0


def trial_status(root: Path, trial: Trial) -> str:
    """done, partial (N steps), collecting (a DT trial gathering its episodes) or new."""
    d = trial_dir(root, trial)
    if (d / "DONE").exists():
        return "done"
    steps = trained_steps(d / "run") if trial.learned else 0
    if not steps and trial.offline and (d / "source.json").exists():
        return "collecting"
    return f"partial ({steps} steps)" if steps else "new"


def run_trial(root: Path, trial: Trial, device: str | None = None, progress: bool = True) -> dict[str, Any]:
    """Train (or resume) and evaluate one trial; skips what is already done. Returns the
    DONE record (also written to OUT/trials/<trial>/DONE)."""
    d = trial_dir(root, trial)
    done = d / "DONE"
    if done.exists():
        return json.loads(done.read_text())
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    record: dict[str, Any] = {"trial": trial.id, "agent": trial.agent, "scenario": trial.scenario,
                              "seed": trial.seed, "variant": trial.variant, "evaluations": {}}
    if trial.offline:
        run = d / "run"
        record["source"] = _train_dt(root, trial, device, progress)
        record["steps"] = trained_steps(run)
        for ckpt in trial.evaluate.checkpoints:
            record["evaluations"][ckpt] = _evaluate(root, trial, run, ckpt, device)
    elif trial.learned:
        run = d / "run"
        train, agent_cfg = trial_configs(trial)
        if device is not None:
            train.device = device
        resumed_from = trained_steps(run)
        record["resumed_from_step"] = resumed_from
        if resumed_from < train.steps:
            if progress:
                print(f"[{trial.id}] {'resuming at step ' + str(resumed_from) if resumed_from else 'starting'}"
                      f" ({train.steps} steps)", flush=True)
            counters = make_trainer(train, agent_cfg, run, resume=has_last_checkpoint(run / "checkpoints"),
                                    progress=progress, label=trial.id).train()
            record["best_success"] = counters.best_success
            record["steps"] = counters.step
        for ckpt in trial.evaluate.checkpoints:
            record["evaluations"][ckpt] = _evaluate(root, trial, run, ckpt, device)
    else:
        out = eval_dir(root, trial, None)
        if not (out / "eval.json").exists():
            evaluate_rule_based(trial.agent, trial.scenario, backend=trial.train.get("backend", "highway"),
                                split=trial.evaluate.split, episodes=trial.evaluate.episodes, out_dir=out,
                                frame_skip=int(trial.train.get("frame_skip", 1)),
                                backend_kwargs=trial.train.get("backend_kwargs"), progress=False)
        record["evaluations"]["rule_based"] = json.loads((out / "eval.json").read_text())["success_rate"]
    record["sitting_wall_s"] = time.time() - t0
    record["wall_s"] = trial_wall_s(root, trial)
    if progress:
        print(f"[{trial.id}] done: test success " + ", ".join(f"{k} {v:.2f}" for k, v in record["evaluations"].items()),
              flush=True)
    atomic_write(done, lambda f: f.write(json.dumps(record, indent=2).encode()))
    return record


def _evaluate(root: Path, trial: Trial, run: Path, checkpoint: str, device: str | None) -> float:
    """Test success of a trained trial's checkpoint (evaluated once, then read back)."""
    out = eval_dir(root, trial, checkpoint)
    if not (out / "eval.json").exists():
        evaluate_run(run, checkpoint, split=trial.evaluate.split, episodes=trial.evaluate.episodes,
                     out_dir=out, device=device or "auto", progress=False)
    return json.loads((out / "eval.json").read_text())["success_rate"]


# ---------------------------------------------------------------------- the Decision Transformer
def dt_source(root: Path, trial: Trial) -> dict[str, Any]:
    """The finished trial a DT trial learns from: among the sweep folder's finished trials
    of its scenario by one of its source agents, the checkpoint with the highest test
    success (ties: a `best` checkpoint, then the lower seed, then the trial id)."""
    candidates = []
    for done in sorted((Path(root) / "trials").glob("*/DONE")):
        rec = json.loads(done.read_text())
        if rec.get("agent") not in trial.offline["sources"] or rec.get("scenario") != trial.scenario:
            continue
        for ckpt, success in rec.get("evaluations", {}).items():
            if ckpt in CHECKPOINTS:
                rank = (-float(success), ckpt != "best", int(rec["seed"]), rec["trial"])
                candidates.append((rank, {"trial": rec["trial"], "checkpoint": ckpt,
                                          "test_success": float(success)}))
    if not candidates:
        raise RuntimeError(f"[{trial.id}] no finished trial of {', '.join(trial.offline['sources'])} on "
                           f"{trial.scenario} in {root}: the Decision Transformer needs one to collect from")
    return min(candidates, key=lambda c: c[0])[1]


def _train_dt(root: Path, trial: Trial, device: str | None, progress: bool) -> dict[str, Any]:
    """Collect the DT trial's episodes from its source (chosen once, kept in source.json, so
    a resumed trial keeps its source when more trials have finished since), then train it
    offline (both resume where they stopped). Returns the source."""
    from scenerep.collect import collect_dataset
    from scenerep.training.offline import train_offline

    d = trial_dir(root, trial)
    chosen = d / "source.json"
    if not chosen.exists():
        source = dt_source(root, trial)
        atomic_write(chosen, lambda f: f.write(json.dumps(source, indent=2).encode()))
    source = json.loads(chosen.read_text())
    data = d / "data.npz"
    if not data.exists():
        if progress:
            print(f"[{trial.id}] collecting {trial.offline['episodes']} successful episodes from "
                  f"{source['trial']} ({source['checkpoint']}: {source['test_success']:.0%} at test)",
                  flush=True)
        dataset = collect_dataset(trial_dir(root, source["trial"]) / "run", trial.offline["episodes"],
                                  out=data, max_attempts=trial.offline["max_attempts"],
                                  give_up_after=trial.offline["give_up_after"],
                                  checkpoint=source["checkpoint"], device=device or "auto", progress=progress,
                                  resume=True, label=f"[{trial.id}] collect")
        if len(dataset) == 0:
            data.unlink()
            raise RuntimeError(f"[{trial.id}] {source['trial']} succeeded in none of "
                               f"{dataset.meta['episodes_attempted']} collected episodes: nothing for the "
                               f"Decision Transformer to learn from")
    train, cfg = trial_configs(trial)
    if device is not None:
        train.device = device
    run = d / "run"
    if trained_steps(run) < train.steps:
        train_offline(train, cfg, run, dataset=data, resume=has_last_checkpoint(run / "checkpoints"),
                      progress=progress)
    return source


# ---------------------------------------------------------------------- planning
def rate_key(trial: Trial) -> str:
    """The [estimate] steps_per_s key of a trial's own rate: `agent/variant` (a variant can
    cost more per step, e.g. a longer SLT horizon), else the agent."""
    return f"{trial.agent}/{trial.variant}" if trial.variant else trial.agent


def trial_rate(rates: Mapping[str, float], trial: Trial,
               scenario_cost: Mapping[str, float] | None = None,
               measured: Mapping[tuple[str, str], float] | None = None) -> float | None:
    """A trial's steps/s: the rate `measured` for its variant (`rate_key`) on its scenario,
    unscaled, where there is one; else its variant's where known, else its agent's, divided
    by its scenario's cost (`Sweep.scenario_cost`, default 1)."""
    if own := (measured or {}).get((rate_key(trial), trial.scenario)):
        return own
    rate = rates.get(rate_key(trial)) or rates.get(trial.agent)
    return rate / (scenario_cost or {}).get(trial.scenario, 1.0) if rate else None


def run_rate(progress_csv: Path) -> float | None:
    """A run's training steps/s over the later half of its progress.csv rows (past its
    warm-up, which runs at the simulator's speed): their steps over their wall, from the
    row before them. Not the rows' own `steps_per_s`: PPO's alternate between fast
    rollouts and slow updates, so their median is about 3 times its real rate. Falls back
    to that median for a log without `wall_s`; None for one without rows."""
    import csv
    import statistics

    with open(progress_csv, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("steps_per_s")]
    if not rows:
        return None
    h = len(rows) // 2
    if h > 0 and (rate := rows_rate(rows[h - 1:])):
        return rate
    return statistics.median(float(r["steps_per_s"]) for r in rows[h:])


def measured_rates(root: Path, sweep: Sweep) -> dict[tuple[str, str], list[float]]:
    """Steps/s of this sweep's own trials, by (`rate_key`, scenario): a trained trial's
    `run_rate`; a DT trial's, once finished, its updates over its whole wall (collecting its
    episodes, training, testing, over all its sittings: its updates are the quick part)."""
    measured: dict[tuple[str, str], list[float]] = {}
    for t in sweep.trials:
        rate = None
        if t.offline:
            done = trial_dir(root, t) / "DONE"
            if done.exists():
                rec = json.loads(done.read_text())
                if rec.get("steps") and rec.get("wall_s"):
                    rate = rec["steps"] / rec["wall_s"]
        elif (p := trial_dir(root, t) / "run" / "progress.csv").exists():
            rate = run_rate(p)
        if rate:
            measured.setdefault((rate_key(t), t.scenario), []).append(rate)
    return measured


def pooled_rates(sweep: Sweep, measured: Mapping[tuple[str, str], Sequence[float]]
                 ) -> tuple[dict[str, float], dict[tuple[str, str], float]]:
    """The rates `trial_rate` takes from `measured` steps/s (by `rate_key` and scenario): each
    agent's (or variant's), the median over every scenario of its rates times the scenario's
    cost, else the spec's [estimate]; and the median on each (agent, scenario)."""
    import statistics

    scaled: dict[str, list[float]] = {}
    for (key, scenario), values in measured.items():
        # times its scenario's cost: the rate on the scenario the others are given for
        scaled.setdefault(key, []).extend(r * sweep.scenario_cost.get(scenario, 1.0) for r in values)
    rates = {**sweep.steps_per_s, **{a: statistics.median(v) for a, v in scaled.items()}}
    return rates, {k: statistics.median(v) for k, v in measured.items() if v}


def estimate_hours(root: Path, sweep: Sweep, trials: Sequence[Trial]
                   ) -> tuple[float, dict[str, float], dict[tuple[str, str], float]]:
    """CPU-hours still to train, at `trial_rate` with the `pooled_rates` of this sweep's own
    trials (`measured_rates`). Returns the hours, the agents' rates and the (agent, scenario)
    rates measured."""
    rates, own = pooled_rates(sweep, measured_rates(root, sweep))
    hours = 0.0
    for t in trials:
        if not t.learned or trial_status(root, t) == "done":
            continue
        remaining = int(t.train.get("steps", TrainConfig.steps)) - trained_steps(trial_dir(root, t) / "run")
        rate = trial_rate(rates, t, sweep.scenario_cost, own)
        if rate:
            hours += remaining / rate / 3600 * sweep.cpus_per_trial
    return hours, rates, own


def plan(root: Path, sweep: Sweep, trials: Sequence[Trial]) -> str:
    """The --dry-run listing: each trial with its status, then the expected CPU-hours."""
    lines = [f"sweep {sweep.name}: {len(trials)} trial(s) in {root}"]
    for t in trials:
        steps = t.train.get("steps", TrainConfig.steps) if t.learned else "-"
        lines.append(f"  {t.id:<40} {trial_status(root, t):<22} steps {steps}")
    hours, rates, own = estimate_hours(root, sweep, trials)
    unknown = sorted({t.agent for t in trials if t.learned and trial_rate(rates, t) is None})
    costs = "".join(f", {s} x{c:.3g} per step" for s, c in sorted(sweep.scenario_cost.items()))
    listed = {(rate_key(t), t.scenario) for t in trials}
    measured = "".join(f"; {a} on {s} {r:.3g} (its trials)" for (a, s), r in sorted(own.items()) if (a, s) in listed)
    lines.append(f"expected: {hours:.1f} CPU-hours of training at steps/s " +
                 (", ".join(f"{a} {r:.3g}" for a, r in sorted(rates.items())) or "(none measured)") + costs +
                 measured +
                 (f"; no steps/s known for {', '.join(unknown)} (add [estimate] steps_per_s)" if unknown else ""))
    return "\n".join(lines)


# ---------------------------------------------------------------------- Ray Tune
def _tune_trial(config: dict[str, Any]) -> dict[str, Any]:
    """A Ray Tune function trainable: one trial of the grid."""
    trial = Trial.from_dict(json.loads(config["trial"]))
    if os.path.isdir(config.get("cwd") or ""):
        os.chdir(config["cwd"])  # Ray starts a trial in its own folder: record paths as the CLI would
    record = run_trial(Path(config["root"]), trial, device=config.get("device"))
    return {"best_success": record.get("best_success", float("nan")),
            **{f"test_success_{k}": v for k, v in record["evaluations"].items()}}


def run_sweep(sweep: Sweep, root: Path, trials: Sequence[Trial], *, address: str | None = None,
              max_concurrent: int | None = None, device: str | None = None) -> list[dict[str, Any]]:
    """Run the unfinished `trials` as Ray Tune trials (local Ray unless `address`); returns
    the DONE records of all `trials`."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    (root / "sweep.json").write_text(json.dumps({"name": sweep.name, "spec_path": str(sweep.path), "spec": sweep.spec,
                                                 "trials": [t.id for t in sweep.trials]}, indent=2) + "\n")
    pending = [t for t in trials if trial_status(root, t) != "done"]
    for t in trials:
        if t not in pending:
            print(f"[{t.id}] done already: skipped", flush=True)
    # The Decision Transformer's trials learn from the others' finished runs: they go second.
    # A stopped first phase (Ctrl-C) stops there: done_records names its unfinished trials.
    for phase in ([t for t in pending if not t.offline], [t for t in pending if t.offline]):
        if phase:
            _fit(sweep, root, phase, address, max_concurrent, device)
            done_records(root, phase)
    return done_records(root, trials)


def _fit(sweep: Sweep, root: Path, pending: Sequence[Trial], address: str | None, max_concurrent: int | None,
         device: str | None) -> None:
    """Run `pending` as one Ray Tune grid; an error if any trial failed."""
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")  # every trial's progress lines, not "repeated 4x"
    # Ray raises its workers' niceness by 15: beside other work on the machine (a plain
    # `scenerep train`), trials got 7% of a core. A local Ray's trials run at the sweep's
    # own niceness instead (`nice scenerep sweep ...` still applies); a cluster's is set
    # where `ray start` runs.
    os.environ.setdefault("RAY_worker_niceness", "0")
    import ray
    from ray import tune

    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=True)
    gpus = sweep.gpus_per_trial if device == "cuda" else 0.0
    if device == "cuda" and not gpus:
        gpus = 1.0
    trainable = tune.with_resources(_tune_trial, {"cpu": sweep.cpus_per_trial, "gpu": gpus})
    tuner = tune.Tuner(
        trainable,
        param_space={"trial": tune.grid_search([json.dumps(t.to_dict()) for t in pending]), "root": str(root.resolve()),
                     "device": device, "cwd": os.getcwd()},
        tune_config=tune.TuneConfig(max_concurrent_trials=max_concurrent or 0),
        run_config=tune.RunConfig(name=f"{sweep.name}_{time.strftime('%Y%m%d-%H%M%S')}",
                                  storage_path=str((root / "ray").resolve()), verbose=0,
                                  failure_config=tune.FailureConfig(max_failures=0)),
    )
    results = tuner.fit()
    errors = [r.error for r in results if r.error is not None]
    if errors:
        raise RuntimeError(f"{len(errors)} trial(s) failed; first: {errors[0]}")


def done_records(root: Path, trials: Sequence[Trial]) -> list[dict[str, Any]]:
    """The DONE records of `trials`; an error naming the unfinished ones if any has none (a
    sweep stopped with Ctrl-C or SIGTERM: Ray Tune returns without a trial error)."""
    unfinished = [t.id for t in trials if not (trial_dir(root, t) / "DONE").exists()]
    if unfinished:
        raise RuntimeError(f"sweep stopped with {len(unfinished)} trial(s) unfinished ({', '.join(unfinished)}); "
                           f"the same command resumes them from their checkpoints")
    return [json.loads((trial_dir(root, t) / "DONE").read_text()) for t in trials]


# ---------------------------------------------------------------------- export
#: What of a finished trial is worth committing: the run's config, its training log and its
#: compact policy, and each evaluation's summary and per-episode rows (not checkpoints,
#: replay buffers, TensorBoard events or trajectories).
EXPORT_RUN_FILES = ("config.json", "progress.csv", "policy.pt")
EXPORT_EVAL_FILES = ("eval.json", "episodes.csv")


def export_name(sweep: Sweep, trial: Trial) -> str:
    """The exported folder's name under its scenario: `<agent>[_<variant>]_<sweep>_s<seed>`
    (the sweep's name keeps it apart from earlier runs of the same agent and seed)."""
    return "_".join([trial.agent, *([trial.variant] if trial.variant else []), sweep.name, f"s{trial.seed}"])


def export_trials(sweep: Sweep, root: Path, trials: Sequence[Trial], dest: Path) -> list[tuple[str, Path, str]]:
    """Copy each finished trial's small files (`EXPORT_RUN_FILES` of its run folder, the
    `EXPORT_EVAL_FILES` of each eval_*/) to `dest/<scenario>/<export_name>/`, the layout
    `scenerep report` and `scenerep evaluate --run` read. Unfinished trials are skipped;
    a file already there with other content is an error (nothing is overwritten), the same
    content is left as it is. Returns (trial id, folder, 'exported' | 'up to date' | 'not done')."""
    import filecmp

    root, dest = Path(root), Path(dest)
    planned: list[tuple[Trial, Path, list[tuple[Path, Path]] | None]] = []
    for trial in trials:
        d = trial_dir(root, trial)
        target = dest / trial.scenario / export_name(sweep, trial)
        if not (d / "DONE").exists():
            planned.append((trial, target, None))
            continue
        pairs = [(d / "run" / name, target / name) for name in EXPORT_RUN_FILES if (d / "run" / name).exists()]
        for ev in sorted(d.glob("eval_*")):
            pairs += [(ev / name, target / ev.name / name) for name in EXPORT_EVAL_FILES if (ev / name).exists()]
        clash = [str(t) for s, t in pairs if t.exists() and not filecmp.cmp(s, t, shallow=False)]
        if clash:
            raise ValueError(f"{target} holds other files of the same name ({', '.join(clash)}): "
                             f"move them away, or export to another folder")
        planned.append((trial, target, pairs))
    out: list[tuple[str, Path, str]] = []
    for trial, target, pairs in planned:
        if pairs is None:
            out.append((trial.id, target, "not done"))
            continue
        todo = [(s, t) for s, t in pairs if not t.exists()]
        for src, dst in todo:
            dst.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(dst, lambda f, src=src: f.write(src.read_bytes()))
        out.append((trial.id, target, "exported" if todo else "up to date"))
    return out
