"""Which planned cells a report's folders hold: every trial of a sweep spec (`scenerep
sweep`'s TOML) matched against the runs and evaluations `report.discover` found, so a
report can say which seeds of which cells are done (trained, evaluated, weights kept), which
lack weights or evaluations, which stopped early, which are missing,
and how many CPU-hours the rest needs (`scenerep report ... --plan SPEC`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

from scenerep.analysis.seeds import settings_with_defaults
from scenerep.runs import flat_settings

if TYPE_CHECKING:
    from scenerep.analysis.report import Found, RunInfo
    from scenerep.sweep import Sweep, Trial

#: A run that logged this share of its planned steps counts as trained (its last row may
#: fall a logging interval short of the end).
TRAINED_SHARE = 0.99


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
        """Single-run CPU-hours for the rest at the spec's steps/s (None: no estimate)."""
        if not self.remaining_steps:
            return 0.0
        return self.remaining_steps / self.steps_per_s / 3600 if self.steps_per_s else None


def _trial_settings(trial: Trial) -> dict[str, object]:
    """The flat settings a run of `trial` records (as `report` reads them from config.json)."""
    from scenerep.sweep import trial_configs

    train, agent = trial_configs(trial)
    return settings_with_defaults(flat_settings({"train": asdict(train), "agent": asdict(agent)}))


def _traffic_of(trial: Trial) -> dict[str, object]:
    from scenerep.analysis.report import _traffic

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
    """The sweep's cells in its order, each with the seeds `found` holds done or started."""
    cells: dict[tuple, PlannedCell] = {}
    for trial in sweep.trials:
        backend = str(trial.train.get("backend", "highway"))
        key = (trial.agent, trial.variant, trial.scenario)
        cell = cells.get(key)
        if cell is None:
            cell = cells[key] = PlannedCell(trial.agent, trial.variant, trial.scenario, backend, 0, [],
                                            steps_per_s=sweep.steps_per_s.get(trial.agent))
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
        matches = [run for run in found.runs if run.agent == trial.agent and run.scenario == trial.scenario
                   and run.backend == backend and run.seed == trial.seed and _same_method(run, want, traffic)]
        trained = [run for run in matches if run.steps >= TRAINED_SHARE * cell.steps]
        evaluated = [run for run in trained if _evaluated(run, trial)]
        if any(run.weights for run in evaluated):
            cell.done.append(trial.seed)
        elif evaluated:
            cell.no_weights.append(trial.seed)
        elif trained:
            cell.trained_only.append(trial.seed)
        elif matches:
            cell.partial[trial.seed] = max(run.steps for run in matches)
    return list(cells.values())
